"""The ``dmpc`` command line: a thin layer over ``dmpc.api`` and the process entry points.

User errors (a bad scenario file, an unknown zone, an endpoint in use) print one line per problem
and exit with status 2, never a traceback. A run that started and cannot go on (a process of it
failed, the plant fell silent) ends with one line and exit status 1.

Over 400 lines because every subcommand's arguments and its thin handler sit together, one screen
each; the work is done in the modules they call.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import sys
import time

from zenoh import ZError

from .coordinator.strategies import STRATEGIES, ZONE_STRATEGIES
from .interrupts import Interrupted, exits_soon_after_a_signal
from .interrupts import install as install_interrupts
from .errors import PlantLost
from .runtime import RunAborted
from .scenarios.schema import ScenarioError

EXIT_USER_ERROR = 2
EXIT_RUN_FAILED = 1  # the run started and could not go on (a process died, the plant fell silent)
EXIT_DAMAGED_RECORD = 1
"""inspect: the record had damage other than a torn tail (skipped, reported). replay --check exits 1
as well at a difference, at damage, or when it compared fewer steps than the header planned."""


class UserError(Exception):
    """A problem the user can fix; printed without a traceback, exit status 2."""


class Progress:
    """One status line: MPC step, iterations and residuals of the last step, elapsed and remaining time."""

    def __init__(self, label: str, stream=None, lines: bool = False):
        """``lines``: a new line every 10 s even on a terminal (runs side by side share it)."""
        self.label, self.stream = label, stream if stream is not None else sys.stderr
        self.started = time.monotonic()
        self.tty = self.stream.isatty() and not lines
        self._last_line = -1.0

    def __call__(self, step: int, steps: int, report) -> None:
        done = step + 1
        elapsed = time.monotonic() - self.started
        remaining = elapsed / done * (steps - done)
        width = 24
        filled = int(width * done / steps)
        residuals = ""
        if report.primal_residual == report.primal_residual:  # not NaN
            residuals = f" primal {report.primal_residual:.4f} dual {report.dual_residual:.4f} nash {report.nash_residual:.3f}"
        line = (
            f"{self.label} step {done}/{steps} [{'#' * filled}{'.' * (width - filled)}] it {report.iterations}{residuals}"
            f" | {_clock(elapsed)} elapsed, {_clock(remaining)} left"
        )
        if self.tty:
            self.stream.write("\r" + line[:160].ljust(160) + ("\n" if done == steps else ""))
            self.stream.flush()
        elif done == steps or elapsed - self._last_line >= 10.0:
            self._last_line = elapsed
            self.stream.write(line + "\n")
            self.stream.flush()


def _clock(seconds: float) -> str:
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def _strategy_list(text: str) -> tuple[str, ...]:
    """``--strategies distributed,rule-based``: known names, each once, at least one."""
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in STRATEGIES]
    if unknown or not names or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(
            f"{text!r}: give one or more of {', '.join(STRATEGIES)}, comma-separated, each once" + (f" (unknown: {', '.join(unknown)})" if unknown else "")
        )
    return tuple(names)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}")
    return value


PLANT_TIMEOUT_HELP = (
    "s the coordinator waits for a live plant's answer to a trigger (with no plant alive: the scenario's faults.plant_wait_s); "
    "longer, the run stops in one line and dmpc coordinator --resume RUN_DIR continues it (default 120)"
)


def _positive_seconds(text: str) -> float:
    """A timeout: a finite number of seconds above 0 (``inf``, ``nan`` and ``0`` are not one)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds above 0, got {text!r}")
    return value


def _add_run_arguments(p: argparse.ArgumentParser, strategy: bool = True):
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML file or packaged name (default: six_rooms)")
    if strategy:
        p.add_argument("--strategy", default="distributed", choices=["distributed", *[s for s in STRATEGIES if s != "distributed"]])
    p.add_argument("--days", type=float, default=None, help="simulated days, may be fractional (default: the scenario's duration)")
    p.add_argument("--out", default=None, help="run directory to write (default: runs/<scenario>-<strategy>-<time>)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")


def cmd_run(args) -> int:
    from . import api
    from .output.rundir import format_kpi_summary

    scenario = api.load_scenario(args.scenario)
    steps = api.steps_for(scenario, args.days, args.strategy)
    out = args.out or api.default_out_dir(scenario, args.strategy)
    if not args.in_process and (args.strategy in ZONE_STRATEGIES or args.bus or api.needs_bus(scenario)):
        from .launcher import run_distributed

        from .coordinator.process import Settings

        settings = Settings(iteration_timeout_s=args.iteration_timeout, plant_timeout_s=args.plant_timeout, strategy=args.strategy)
        observer = None
        if args.dashboard:
            from .dashboard.launch import beside_run

            observer, url = beside_run(args.dashboard, steps * scenario.sampling_s / 86400.0)
            print(f"dmpc: dashboard at {url} (it stops with the run; afterwards: dmpc dashboard {out})", file=sys.stderr, flush=True)
        kpis = run_distributed(
            scenario,
            steps,
            out,
            progress=Progress(args.strategy),
            settings=settings,
            plots=not args.no_plots,
            observer=observer,
            zones_per_process=args.zones_per_process,
        )
    else:
        if args.dashboard:
            raise UserError("--dashboard watches a run's bus: a run without --in-process (rule-based and centralized on the built-in plant: with --bus)")
        if args.zones_per_process != 1:
            raise UserError("--zones-per-process groups zone processes: the distributed or decentralized strategy without --in-process")
        with exits_soon_after_a_signal():  # nothing to save: an in-process run writes its directory when it has ended
            kpis = api.run(scenario, args.strategy, args.days, out, progress=Progress(args.strategy), plots=not args.no_plots, bus=False).kpis
    print(format_kpi_summary(kpis))
    print(f"results: {out}")
    return 0


def _bus_config(args, lease_ms: int | None = None):
    import json

    from .bus import config_from_args

    try:
        config = config_from_args(args, lease_ms=lease_ms)
    except Exception as exc:  # zenoh raises its own ZError for a bad config file or key
        raise UserError(f"zenoh configuration: {exc}") from None
    if json.loads(config.get_json("connect/timeout_ms")) == -1:
        print(
            f"dmpc: connecting to {', '.join(args.connect) or 'the configured router'} (waiting until the router is up; Ctrl-C to give up)",
            file=sys.stderr,
            flush=True,
        )
    return config


def cmd_zone(args) -> int:
    from .agents.host import check_zone_ids, main_host
    from .scenarios.schema import load_scenario

    if args.join:
        bus = _read_bus_file(args.join)
        args.scenario, args.run_id = args.scenario or bus["scenario"], args.run_id or bus["run_id"]
        args.connect = args.connect or [bus["endpoint"]]
        args.strategy = args.strategy or bus.get("strategy", "distributed")
        _join_as_its_zones_do(args, bus)
    key = _run_key(args, args.join)
    scenario = load_scenario(args.scenario)
    try:
        check_zone_ids(scenario, args.zone)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    _say_if_unkeyed(f"zone {', '.join(args.zone)}", key)
    config = _bus_config(args, lease_ms=args.lease_ms)
    _terminate_at_once()
    try:
        return main_host(scenario, args.zone, config, run_id=args.run_id, strategy=args.strategy or "distributed")
    except TimeoutError as exc:
        raise UserError(str(exc)) from None


def _read_bus_file(run_dir: str) -> dict:
    import json
    from pathlib import Path

    path = Path(run_dir) / "bus.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"--join {run_dir}: cannot read {path} ({exc}); is it the directory of a run started by 'dmpc run'?") from None


def _join_as_its_zones_do(args, bus: dict) -> None:
    """A run whose launcher is its router (bus.json topology "hub") is joined as a client of it."""
    if bus.get("topology") == "hub":
        args.mode = args.mode or "client"


def _run_key(args, run_dir: str | None = None) -> str | None:
    """The run key of a process started by hand: ``--key-file``'s, else ``run_dir``'s (``--join``,
    ``--resume``: the key ``dmpc run`` left there), else ``DMPC_RUN_KEY``'s. It goes into this
    process's environment, where the process and its children read it (dmpc.run_control)."""
    from pathlib import Path

    from .run_control import RUN_KEY_ENV, RUN_KEY_FILE, RunKeyError, read_key_file, run_key_from_env

    left = Path(run_dir) / RUN_KEY_FILE if run_dir else None
    try:
        if args.key_file:
            key = read_key_file(args.key_file)
        elif left is not None and left.exists():
            key = read_key_file(left)
        else:
            key = run_key_from_env()
    except RunKeyError as exc:
        raise UserError(str(exc)) from None
    if key is not None:
        os.environ[RUN_KEY_ENV] = key
    return key


def _say_if_unkeyed(who: str, key: str | None) -> None:
    """Just before a process started by hand opens its bus: one warning line when it has no run key."""
    import logging

    from .run_control import say_if_unkeyed

    say_if_unkeyed(who, key, logging.getLogger("dmpc"))


def cmd_key(args) -> int:
    from .run_control import write_key_file

    try:
        write_key_file(args.out)
    except FileExistsError:
        raise UserError(f"--out {args.out}: the file exists; a run's processes may be using its key (remove it first, or choose another path)") from None
    except OSError as exc:
        raise UserError(f"--out {args.out}: cannot write it ({exc.strerror or exc})") from None
    print(f"run key written to {args.out} (mode 0600): give it to every process of the run with --key-file {args.out}")
    return 0


def cmd_plant(args) -> int:
    from . import api
    from .plant.process import main as plant_main

    key = _run_key(args)
    scenario = api.load_scenario(args.scenario)
    _terminate_at_once()
    steps = api.steps_for(scenario, args.days, solves_here=False)
    _say_if_unkeyed("plant", key)
    return plant_main(scenario, _bus_config(args, lease_ms=args.lease_ms), steps, run_id=args.run_id)


def cmd_coordinator(args) -> int:
    from . import api
    from .coordinator.process import Settings
    from .coordinator.process import main as coordinator_main
    from .output.rundir import format_kpi_summary

    # a coordinator given a run's key signs what it commands and refuses the plant's messages without its tag, as dmpc run's does
    run_key = _run_key(args, args.resume)
    settings = Settings(
        iteration_timeout_s=args.iteration_timeout,
        plant_timeout_s=args.plant_timeout,
        startup_timeout_s=args.startup_timeout,
        strategy=args.strategy,
        run_key=run_key,
    )
    if args.resume:
        from .records.record import RecordError, read_record

        if args.scenario or args.days is not None or args.run_id or args.out:
            raise UserError("--resume RUN_DIR takes the scenario, steps, run id and run directory from the run's record: give none of them")
        try:
            record = read_record(args.resume)
        except RecordError as exc:
            raise UserError(f"--resume {args.resume}: {exc}") from None
        scenario, steps, run_id, out = record.scenario(), record.planned_steps, record.header["run_id"], args.resume
        settings.strategy = record.strategy
    else:
        scenario = api.load_scenario(args.scenario)
        # the coordinator's process solves only the centralized problem; the zones' NLPs are theirs, maybe on other machines
        steps, run_id = api.steps_for(scenario, args.days, settings.strategy, solves_here=settings.strategy == "centralized"), args.run_id
        out = args.out or api.default_out_dir(scenario, settings.strategy)
    from .coordinator.resume import ResumeError

    _say_if_unkeyed("coordinator", run_key)
    try:
        kpis = coordinator_main(
            scenario,
            _bus_config(args),
            steps,
            out,
            run_id=run_id,
            settings=settings,
            progress=Progress(settings.strategy),
            resume=bool(args.resume),
            plots=not args.no_plots,
        )
    except ResumeError as exc:
        raise UserError(f"--resume {args.resume}: {exc}") from None
    except PlantLost as exc:  # the zones were not stopped and the plant steps alone: the run can go on
        raise PlantLost(f"{exc}; the zones wait for a coordinator: dmpc coordinator --resume {out} continues the run") from None
    print(format_kpi_summary(kpis))
    print(f"results: {out}")
    return 0


def cmd_router(args) -> int:
    import threading

    from .bus import open_session, use_router_runtime

    use_router_runtime()
    import zenoh

    zenoh.try_init_log_from_env()  # RUST_LOG=zenoh::net::routing::interceptor=trace shows what an ACL drops
    args.mode = args.mode or "router"
    config = _bus_config(args)
    with open_session(config) as session:
        where = ", ".join(args.listen) or ("the endpoints of " + args.config if args.config else "the default endpoint (tcp/[::]:7447)")
        print(f"dmpc router {session.zid()} listening on {where}; Ctrl-C stops it", flush=True)
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            pass
    return 0


DASHBOARD_LEASE_MS = 2000
"""The dashboard's session lease: a hung dashboard's links are closed after about this long."""


def cmd_dashboard(args) -> int:
    import logging
    from pathlib import Path

    from . import api
    from .dashboard.launch import check_installed

    check_installed()
    from .dashboard import server
    from .dashboard.sources import NotARun
    from .records.record import RecordError
    from .scenarios.schema import load_scenario

    source = Path(args.source) if args.source else None
    try:
        if source is not None and not args.join and (source.is_dir() or source.name.endswith((".msgpack", ".msgpack.gz"))):
            if args.run_id or args.days is not None:
                raise UserError(f"{source} is a finished run: --run-id and --days are for a live one")
            return server.main_finished(str(source), args.host, args.port)
        if args.join:
            bus = _read_bus_file(args.join)
            args.source, args.run_id = args.source or bus["scenario"], args.run_id or bus["run_id"]
            args.connect = args.connect or [bus["endpoint"]]
            _join_as_its_zones_do(args, bus)
        scenario = load_scenario(args.source)
        steps = api.steps_for(scenario, args.days) if args.days is not None else None
        key = _run_key(args, args.join)
        if key is None:
            logging.getLogger("dmpc").warning(
                "the dashboard has no run key (--key-file FILE, or DMPC_RUN_KEY): it shows anyone's commands and plant messages as the run's"
            )
        # a dashboard that hangs is dropped by the run's processes after its lease, as a hung zone is
        return server.main(scenario, _bus_config(args, lease_ms=DASHBOARD_LEASE_MS), args.run_id, steps, args.host, args.port, args.backlog, run_key=key)
    except (NotARun, RecordError) as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:  # the web server's address
        raise UserError(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}") from None


def cmd_security(args) -> int:
    from . import api
    from .security import init

    scenario = api.load_scenario(args.scenario)
    deployment = init(
        scenario,
        args.out,
        tuple(args.router_host),
        args.run_id,
        args.listen,
        args.cert_dir,
        scenario_arg=args.scenario,
        force=args.force,
        zones_per_host=args.zones_per_host,
    )
    print(deployment.summary())
    return 0


def cmd_compare(args) -> int:
    from . import api

    scenario = api.load_scenario(args.scenario)
    api.steps_for(scenario, args.days)
    out = args.out or f"runs/{scenario.name}-compare"
    jobs = args.jobs if args.jobs is not None else min(os.cpu_count() or 1, len(args.strategies))
    progress = functools.partial(Progress, lines=jobs > 1)
    in_process_here = (jobs == 1 or len(args.strategies) == 1) and not api.needs_bus(scenario)
    # runs in this process have nothing to save until they end; a worker's or a bus run's coordinator writes its run directory
    with exits_soon_after_a_signal() if in_process_here else contextlib.nullcontext():
        api.compare(scenario, args.days, out, strategies=args.strategies, progress_for=progress, plots=not args.no_plots, jobs=jobs)
    print((api.Path(out) / "comparison.md").read_text())
    print(f"results: {out}")
    return 0


def cmd_schema(args) -> int:
    from .scenarios.schema import scenario_json_schema

    print(scenario_json_schema())
    return 0


def cmd_check(args) -> int:
    with exits_soon_after_a_signal():
        return _check(args)


def _check(args) -> int:
    from .scenarios.schema import load_scenario

    from .plant.disturbances import disturbances_for

    from .model.memory import check_fits
    from .model.plausible import check_building

    scenario = load_scenario(args.scenario)
    check_fits(scenario, scenario.steps)  # before any array of the run's size exists
    check_building(scenario)
    scenario.resolve_weather_file()
    disturbances_for(scenario, scenario.steps + scenario.horizon_steps)  # reads the weather or measurement file through
    if scenario.plant.kind == "model" and (scenario.plant.building is not None or not scenario.plant.multipliers.nominal):
        from .plant.mismatch import plant_physics

        # the building the plant simulates: a fitted file's (readable, the controllers' rooms and nodes) or the multiplied one
        check_building(plant_physics(scenario).scenario)
    if scenario.plant.kind == "fmu":
        from .plant.fmu import check_fmu

        check_fmu(scenario)  # the FMU's variables against the mapping
    elif scenario.plant.kind == "energyplus":
        from .plant.energyplus import check_energyplus

        check_energyplus(scenario)  # EnergyPlus's zones, variables, actuators and meters against the mapping
    print(
        f"{scenario.name}: {len(scenario.rooms)} rooms, {len(scenario.couplings)} couplings, "
        f"{len(scenario.cca_circuits)} CCA circuit(s), {scenario.steps} steps of {scenario.sampling_s:g} s: OK"
    )
    return 0


def cmd_scenario(args) -> int:
    from pathlib import Path

    from .scenarios.generate import OfficeEnvelope, generate_office, validate

    envelope = OfficeEnvelope(
        weather_file=args.weather,
        construction_weight=args.construction,
        facade_u_value_W_m2K=args.facade_u_value,
        cca_ua_W_m2K=args.cca_ua,
        cca_mass_flow_max_kg_s=args.cca_mass_flow,
        cca_supply_temperature_K=args.cca_supply_temperature,
        cca_pump_share=args.cca_pump_share,
    )
    try:
        text = generate_office(args.floors, args.rooms_per_floor, seed=args.seed, cca=args.cca, name=args.name, envelope=envelope)
    except ValueError as exc:
        raise UserError(f"dmpc scenario office: {exc}") from None
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = Path(args.out)
    if out.exists() and not args.force:
        raise UserError(f"--out {out}: the file exists (edited?); give --force to replace it")
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UserError(f"--out {out}: cannot write: {exc.strerror}") from None
    sc = validate(text)
    print(f"{out}: {sc.name}, {len(sc.rooms)} rooms, {len(sc.couplings)} couplings, {len(sc.cca_circuits)} CCA circuit(s); dmpc check {out} validates it")
    return 0


def cmd_inspect(args) -> int:
    from .records.record import read_record
    from .records.inspection import export_run_dir, format_inspection, inspect_record

    inspection = inspect_record(read_record(args.record))
    print(format_inspection(inspection))
    if args.export:
        print(f"exported: {export_run_dir(inspection, args.export, plots=not args.no_plots)}")
    record = inspection.record
    if record.damage:  # the exit rule: a torn tail is what a killed writer leaves; anything else skipped is damage
        print(f"dmpc: error: {record.path} is damaged: {record.damage_summary()}", file=sys.stderr)
        return EXIT_DAMAGED_RECORD
    return 0


def cmd_replay(args) -> int:
    import uuid

    from .records import check, republish
    from .records.resolve import format_resolve, resolve_zone
    from .records.record import read_record

    resolve = (args.zone, args.step, args.iteration)
    if any(v is not None for v in resolve) and None in resolve:
        raise UserError("--zone, --step and --iteration go together: the zone subproblem of one recorded iteration")
    if (args.settings or args.steps is not None or args.tolerance is not None) and not args.check:
        raise UserError("--set, --steps and --tolerance go with --check")
    if args.check and args.zone is not None:
        raise UserError("--check re-runs the whole scenario; --zone re-solves one subproblem: choose one")
    record = read_record(args.record)
    if args.check:
        tolerance = check.DEFAULT_TOLERANCE if args.tolerance is None else args.tolerance
        result = check.check_record(record, tolerance, args.settings, args.steps, progress=Progress("re-run"))
        print(check.format_check(result))
        if result.shortfall:
            print(f"dmpc: error: replay --check of {record.path} incomplete: {result.shortfall}", file=sys.stderr)
        return 0 if result.passed else 1
    if args.zone is not None:
        print(format_resolve(resolve_zone(record, args.zone, args.step, args.iteration)))
        return 0
    from .bus import open_session

    prefix = args.prefix or republish.replay_prefix(record, uuid.uuid4().hex[:8])
    speed = None if args.as_fast_as_possible else args.speed
    with open_session(_bus_config(args)) as session:
        if args.connect and not (session.info.peers_zid() or session.info.routers_zid()):
            print(f"dmpc: warning: reached none of {', '.join(args.connect)}: the replay goes to no one there", file=sys.stderr)
        print(
            f"replaying {record.path} under prefix {prefix} ({'as fast as possible' if speed is None else f'speed x{speed:g}'}); subscribe to {prefix}/**",
            flush=True,
        )
        done = republish.republish(record, session, prefix, speed)
    print(
        f"replayed {done.messages} messages and {done.liveliness_changes} liveliness changes in {done.elapsed_s:.2f} s "
        f"(recorded over {done.recorded_span_s:.2f} s)"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dmpc", description="Distributed MPC for multi-zone buildings over Eclipse Zenoh")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run one strategy end to end and write a run directory")
    _add_run_arguments(p)
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--in-process",
        action="store_true",
        help="in one process, no bus (rule-based and centralized on the built-in plant are, unless --bus; an FMU or EnergyPlus plant never is)",
    )
    where.add_argument(
        "--bus",
        action="store_true",
        help="rule-based or centralized over the bus: the plant in a process of its own, the controller in the coordinator's (an FMU or EnergyPlus plant is)",
    )
    p.add_argument("--iteration-timeout", type=_positive_seconds, default=120.0, help="s a zone may take for one iteration before it is left out of the step")
    p.add_argument("--plant-timeout", type=_positive_seconds, default=120.0, help=PLANT_TIMEOUT_HELP)
    p.add_argument(
        "--zones-per-process",
        type=_positive_int,
        default=1,
        metavar="K",
        help="zone agents per process (zone hosts of at most K zones, neighbours in the scenario's order together; default 1: a process per zone)",
    )
    p.add_argument(
        "--dashboard",
        nargs="?",
        const="127.0.0.1:8765",
        default=None,
        metavar="[HOST:]PORT",
        help="serve the live dashboard beside the run (default 127.0.0.1:8765; port 0 or a taken one: a free one); needs dmpc[dashboard]",
    )
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("compare", help="run rule-based, decentralized, centralized and distributed; write comparison.md/.json")
    _add_run_arguments(p, strategy=False)
    p.add_argument(
        "--strategies", type=_strategy_list, default=STRATEGIES, help=f"comma-separated subset to run, in this order (default: {','.join(STRATEGIES)})"
    )
    p.add_argument(
        "--jobs",
        type=_positive_int,
        default=None,
        help="strategies run at once, one process and core each, slowest first (default: the cores, at most one per strategy)",
    )
    p.set_defaults(func=cmd_compare)
    from .bus import add_bus_arguments

    for role, text in (
        ("zone", "run a zone agent, or several in one process (a zone host: --zone A --zone B ...)"),
        ("plant", "run the plant (building simulation and forecasts)"),
        ("coordinator", "run the coordinator: it owns the run directory and ends the run"),
    ):
        p = sub.add_parser(role, help=text)
        p.add_argument("scenario", nargs="?", default=None, help="scenario TOML (or a run's scenario.json)")
        p.add_argument("--run-id", default=None, help="run-specific key prefix chunk; every process of a run must use the same")
        p.add_argument(
            "--key-file",
            metavar="FILE",
            default=None,
            help="the run's key (dmpc key --out FILE; or DMPC_RUN_KEY): give every process of the run the same; "
            "without one a process obeys commands from any sender on its bus",
        )
        add_bus_arguments(p)
        if role == "zone":
            p.add_argument(
                "--zone",
                action="append",
                required=True,
                metavar="ID",
                help="the room this agent controls; repeated, one process (a zone host) runs an agent for each, on one session",
            )
            p.add_argument(
                "--join",
                metavar="RUN_DIR",
                default=None,
                help="join a run started by 'dmpc run' on this machine (reads RUN_DIR/bus.json for scenario, endpoint, run id and strategy)",
            )
            p.add_argument(
                "--strategy", choices=ZONE_STRATEGIES, default=None, help="the problem this zone solves, the coordinator's (default: distributed, or --join's)"
            )
        if role in ("zone", "plant"):
            p.add_argument("--lease-ms", type=int, default=2000, help="session lease: a hung process is dropped after about this long")
        if role in ("plant", "coordinator"):
            p.add_argument("--days", type=float, default=None, help="simulated days (default: the scenario's duration)")
        if role == "coordinator":
            p.add_argument(
                "--strategy",
                choices=STRATEGIES,
                default="distributed",
                help="distributed (Nash + ADMM) or decentralized (one solve per step) with zone agents; rule-based or centralized decided here, for every room",
            )
            p.add_argument("--out", default=None, help="run directory")
            p.add_argument("--no-plots", action="store_true", help="skip the PNG figures (dmpc inspect RUN_DIR --export DIR draws them later)")
            p.add_argument("--iteration-timeout", type=_positive_seconds, default=120.0, help="s a zone may take for one iteration")
            p.add_argument("--startup-timeout", type=_positive_seconds, default=180.0, help="s to wait for every zone and the plant")
            p.add_argument("--plant-timeout", type=_positive_seconds, default=120.0, help=PLANT_TIMEOUT_HELP)
            p.add_argument(
                "--resume",
                metavar="RUN_DIR",
                default=None,
                help="continue the run recorded in RUN_DIR after its coordinator died (the plant and the zones kept running)",
            )
        p.set_defaults(func={"zone": cmd_zone, "plant": cmd_plant, "coordinator": cmd_coordinator}[role])
    p = sub.add_parser("key", help="write a new run key to a file (mode 0600), for dmpc zone/plant/coordinator --key-file")
    p.add_argument("--out", required=True, metavar="FILE", help="the key file to write (it must not exist)")
    p.set_defaults(func=cmd_key)
    p = sub.add_parser("dashboard", help="a web page of a running building (live, from its bus), a finished run directory or a record")
    p.add_argument(
        "source",
        nargs="?",
        default=None,
        help="a run directory or record.msgpack (a finished run, with a time slider), else the scenario of a live run (default: six_rooms)",
    )
    p.add_argument("--join", metavar="RUN_DIR", default=None, help="the live run started by 'dmpc run' in RUN_DIR (its bus.json: scenario, endpoint, run id)")
    p.add_argument("--run-id", default=None, help="the live run's run id")
    p.add_argument("--days", type=float, default=None, help="the live run's simulated days, for the step counter (default: not shown)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve the page on (default 127.0.0.1; 0.0.0.0 for every interface)")
    p.add_argument("--port", type=int, default=8765, help="port to serve the page on (default 8765; 0: a free one)")
    p.add_argument("--backlog", type=int, default=256, help="updates queued per page before its oldest is dropped (a slow browser never holds up the run)")
    p.add_argument(
        "--key-file",
        metavar="FILE",
        default=None,
        help="the live run's key (default: --join's run directory's, else DMPC_RUN_KEY): the coordinator's and the plant's messages "
        "without its tag are shown as rejected",
    )
    add_bus_arguments(p)
    p.set_defaults(func=cmd_dashboard)
    p = sub.add_parser("router", help="run a Zenoh router (no zenohd needed)")
    add_bus_arguments(p)
    p.set_defaults(func=cmd_router)
    p = sub.add_parser("security", help="secure deployments: a CA, a certificate per process, mutual TLS and an access-control list")
    security = p.add_subparsers(dest="security_command", required=True)
    p = security.add_parser("init", help="write the CA, the keys and certificates, router.json5 and one client config per process")
    p.add_argument("scenario", help="scenario TOML file or packaged name: its zones get certificates and ACL rules")
    p.add_argument("--out", required=True, help="directory to write")
    p.add_argument(
        "--router-host",
        action="append",
        default=[],
        metavar="HOST",
        help="name or address clients reach the router by; in its certificate, the first in the client configs (repeatable; default localhost)",
    )
    p.add_argument("--run-id", default=None, help="the run id every process will be started with: the ACL names the run's exact key prefix")
    p.add_argument("--listen", default=None, help="the router's endpoint (default tls/0.0.0.0:7447)")
    p.add_argument("--cert-dir", default=None, help="where the files will be on the machines, as the configs name them (default: --out, absolute)")
    p.add_argument("--force", action="store_true", help="replace an existing deployment in --out (a new CA: every process needs the new files)")
    p.add_argument(
        "--zones-per-host",
        type=int,
        default=1,
        metavar="K",
        help="zones per zone process (zone hosts of at most K zones in the scenario's order); each host's certificate and ACL grant exactly its zones' keys",
    )
    p.set_defaults(func=cmd_security)
    p = sub.add_parser("schema", help="print the scenario file's JSON schema")
    p.set_defaults(func=cmd_schema)
    p = sub.add_parser("check", help="validate a scenario file and find its weather file")
    p.add_argument("scenario", nargs="?", default=None)
    p.set_defaults(func=cmd_check)
    p = sub.add_parser("scenario", help="write the scenario file of a generated building, to be edited (dmpc scenario office --floors 4 --rooms-per-floor 24)")
    p.add_argument("kind", choices=["office"], help="the kind of building: offices on all four facades around corridors and a core")
    p.add_argument("--floors", type=int, default=1, help="storeys, all with the same plan (default 1)")
    p.add_argument("--rooms-per-floor", type=int, default=24, help="rooms (zones) per storey, corridors and core included; at least 4 (default 24)")
    p.add_argument("--cca", choices=["floor", "facade"], default="floor", help="one CCA circuit per floor, or per facade zone and one for the interior")
    p.add_argument("--seed", type=int, default=0, help="occupancy and office doors vary room by room with it; the same arguments give the same file")
    p.add_argument("--name", default=None, help="scenario name (default office_<floors>x<rooms per floor>)")
    p.add_argument(
        "--weather",
        default="723170TYA.CSV",
        metavar="FILE",
        help="TMY3 CSV or EPW (by its suffix); energyplus:weather/<file> names one of the EnergyPlus wheel's (default pvlib's Greensboro TMY3)",
    )
    p.add_argument(
        "--construction", choices=["light", "medium", "heavy"], default="medium", help="construction weight: ISO 13790's capacity classes (default medium)"
    )
    p.add_argument("--facade-u-value", type=float, default=None, metavar="W/m2K", help="the external wall's U-value (default 0.35, insulated)")
    p.add_argument("--cca-ua", type=float, default=None, metavar="W/m2K", help="CCA water-to-core heat transfer per m2 of floor (default the schema's 20)")
    p.add_argument("--cca-mass-flow", type=float, default=0.1, metavar="KG/S", help="CCA mass flow limit per room section (default 0.1)")
    p.add_argument("--cca-supply-temperature", type=float, default=303.15, metavar="K", help="CCA supply water temperature (default 303.15)")
    p.add_argument(
        "--cca-pump-share",
        type=float,
        default=None,
        metavar="F",
        help="each circuit's pump delivers at once this share of its sections' summed maximum flow, e.g. 0.6 (default: no limit)",
    )
    p.add_argument("--out", default=None, help="file to write (default: standard output)")
    p.add_argument("--force", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=cmd_scenario)
    p = sub.add_parser(
        "inspect", help="summarise a run record: scenario, steps, messages, events, KPIs recomputed; exit 1 when it skipped damage other than a torn tail"
    )
    p.add_argument("record", help="record.msgpack, or the run directory that holds it")
    p.add_argument("--export", metavar="DIR", default=None, help="write the run directory files recomputed from the record to DIR")
    p.add_argument("--no-plots", action="store_true", help="with --export: skip the PNG figures")
    p.set_defaults(func=cmd_inspect)
    p = sub.add_parser("identify", help="fit each room's physical parameters to data (grey box, CasADi/IPOPT); write a scenario that extends the original")
    p.add_argument("scenario", help="the scenario's TOML file (or a packaged name)")
    p.add_argument("data", help="a run's timeseries.csv or an identification CSV (columns: dmpc.identify.data; dmpc excite writes one)")
    p.add_argument("--out", default=None, metavar="TOML", help="write the fitted scenario here (it extends the original)")
    p.add_argument("--report", default=None, metavar="JSON", help="write the report here")
    p.add_argument("--validation-fraction", type=float, default=0.25, metavar="F", help="share of the data, at its end, held out for validation (default 0.25)")
    p.add_argument("--rooms", nargs="+", default=None, metavar="ROOM", help="fit these rooms only (default all; the others' air is still read)")
    p.set_defaults(func=cmd_identify)
    p = sub.add_parser(
        "excite", help="run an identification experiment (pseudo-random steps inside the comfort band) on the scenario's plant; write the CSV identify reads"
    )
    p.add_argument("scenario", help="scenario TOML file (or a packaged name)")
    p.add_argument("--days", type=float, required=True, help="length of the experiment, days")
    p.add_argument("--out", default=None, metavar="CSV", help="CSV to write (default runs/<scenario>-excite.csv)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pseudo-random steps")
    p.set_defaults(func=cmd_excite)
    p = sub.add_parser("replay", help="re-publish a run record on a bus; --check: re-run and compare; --zone: re-solve one subproblem")
    p.add_argument("record", help="record.msgpack, or the run directory that holds it")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, metavar="X", help="recorded spacing scaled by 1/X (default 1)")
    pace.add_argument("--as-fast-as-possible", action="store_true", help="no spacing: publish as fast as the bus takes it")
    p.add_argument("--prefix", default=None, help="key prefix to publish under (default: <recorded prefix>/replay-<short uuid>)")
    add_bus_arguments(p)
    p.add_argument(
        "--check",
        action="store_true",
        help="re-run the recorded scenario in this process and compare step by step; "
        "exit 1 at a difference, at damage skipped in the record, or when fewer steps than planned were compared",
    )
    p.add_argument("--tolerance", type=float, default=None, help="with --check: largest accepted difference, K and input units (default 1e-4)")
    p.add_argument(
        "--set",
        dest="settings",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="with --check: change a scenario setting before re-running, e.g. admm.rho=50 (repeatable)",
    )
    p.add_argument("--steps", type=int, default=None, help="with --check: compare only the first N steps")
    p.add_argument("--zone", default=None, help="re-solve this zone's subproblem of --step J, --iteration K from the recorded inputs")
    p.add_argument("--step", type=int, default=None, metavar="J")
    p.add_argument("--iteration", type=int, default=None, metavar="K")
    p.set_defaults(func=cmd_replay)
    return parser


def cmd_identify(args) -> int:
    from .identify import identify

    result = identify(args.scenario, args.data, out=args.out, report=args.report, validation_fraction=args.validation_fraction, rooms=args.rooms)
    print(result.table())
    if args.report:
        print(f"report: {args.report}")
    return 0


def cmd_excite(args) -> int:
    from . import api
    from .identify.excite import run_dir_of
    from .scenarios.schema import load_scenario

    scenario = load_scenario(args.scenario)
    out = args.out or f"runs/{scenario.name}-excite.csv"
    path = api.excite(scenario, args.days, out, seed=args.seed, command=" ".join(["dmpc", *sys.argv[1:]]))
    print(
        f"wrote {path}: {args.days:g} days of pseudo-random steps on {scenario.name}'s plant ({scenario.plant.summary}); "
        f"fit it with dmpc identify {args.scenario} {path}"
    )
    if scenario.plant.kind != "model":
        print(f"the experiment's run directory: {run_dir_of(path)}")
    return 0


def _zenoh_reason(exc: Exception) -> str:
    """Zenoh's message without the Rust source locations."""
    import re

    return re.sub(r"\s*at /\S+\.rs:\d+\.?", "", str(exc)).strip()


def _terminate_at_once() -> None:
    """Zones and the plant keep nothing worth saving (the coordinator owns the record): on SIGTERM
    they exit at once, also in the middle of a solve, where CasADi would swallow an interrupt."""
    import os
    import signal

    signal.signal(signal.SIGTERM, lambda signum, frame: os._exit(128 + signum))


def main(argv: list[str] | None = None) -> int:
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    install_interrupts()  # SIGTERM ends a process like Ctrl-C: sessions closed, run directory written, the signal's exit status
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError:  # the reader of the output went (``dmpc inspect RUN | head``): quiet, as a Unix tool
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except ScenarioError as exc:
        print(f"dmpc: error: {exc}", file=sys.stderr)
    except (UserError, ValueError) as exc:
        print(f"dmpc: error: {exc}", file=sys.stderr)
    except ZError as exc:  # the bus could not be opened: endpoint in use, unreachable, bad certificate
        if isinstance(exc.__context__, Exception) and not isinstance(exc.__context__, ZError):
            # closing the session failed ("close operation timed out") while another error ended the
            # process: that one is what to fix, and it would be lost behind this one
            print(f"dmpc: error: {exc.__context__} (closing the Zenoh session then failed too: {_zenoh_reason(exc)})", file=sys.stderr)
        else:
            print(f"dmpc: error: cannot open the Zenoh session: {_zenoh_reason(exc)}", file=sys.stderr)
    except RunAborted as exc:  # a member of the run is gone and nothing covers for it; the run directory is written
        from .output.rundir import RunDirectoryUnwritable

        cause = exc.__context__
        if isinstance(exc, RunDirectoryUnwritable) and isinstance(cause, RunAborted) and str(cause) != str(exc):
            # the run stopped for ``cause``, then its run directory could not be written either: one line for both
            print(f"\ndmpc: error: run stopped: {cause}; then its run directory: {exc.error.strerror or exc.error}{exc.outcome}", file=sys.stderr)
        else:
            print(f"\ndmpc: error: run stopped: {exc}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except KeyboardInterrupt as exc:
        name = f" ({exc})" if isinstance(exc, Interrupted) else ""
        print(f"\ndmpc: interrupted{name}", file=sys.stderr)
        return exc.exit_status if isinstance(exc, Interrupted) else 130
    return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
