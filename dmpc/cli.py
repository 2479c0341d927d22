"""The ``dmpc`` command line: a thin layer over ``dmpc.api`` and the process entry points.

User errors (a bad scenario file, an unknown zone, an endpoint in use) print one line per problem
and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time

from .scenarios.schema import ScenarioError

EXIT_USER_ERROR = 2


class UserError(Exception):
    """A problem the user can fix; printed without a traceback, exit status 2."""


class Progress:
    """One status line: MPC step, iterations and residuals of the last step, elapsed and remaining time."""

    def __init__(self, label: str, stream=sys.stderr):
        self.label, self.stream = label, stream
        self.started = time.monotonic()
        self.tty = stream.isatty()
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
        line = (f"{self.label} step {done}/{steps} [{'#' * filled}{'.' * (width - filled)}] it {report.iterations}{residuals}"
                f" | {_clock(elapsed)} elapsed, {_clock(remaining)} left")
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


def _add_run_arguments(p: argparse.ArgumentParser, strategy: bool = True):
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML file or packaged name (default: six_rooms)")
    if strategy:
        p.add_argument("--strategy", default="distributed", choices=["distributed", "decentralized", "centralized", "rule-based"])
    p.add_argument("--days", type=float, default=None, help="simulated days, may be fractional (default: the scenario's duration)")
    p.add_argument("--out", default=None, help="run directory to write (default: runs/<scenario>-<strategy>-<time>)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")


def cmd_run(args) -> int:
    from . import api
    from .coordinator.rundir import format_kpi_summary

    scenario = api.load_scenario(args.scenario)
    api.steps_for(scenario, args.days)
    out = args.out or api.default_out_dir(scenario, args.strategy)
    finished = api.run(scenario, args.strategy, args.days, out, progress=Progress(args.strategy), plots=not args.no_plots)
    print(format_kpi_summary(finished.kpis))
    print(f"results: {finished.out_dir}")
    return 0


def cmd_compare(args) -> int:
    from . import api

    scenario = api.load_scenario(args.scenario)
    api.steps_for(scenario, args.days)
    out = args.out or f"runs/{scenario.name}-compare"
    api.compare(scenario, args.days, out, progress_for=lambda s: Progress(s))
    print((api.Path(out) / "comparison.md").read_text())
    print(f"results: {out}")
    return 0


def cmd_schema(args) -> int:
    from .scenarios.schema import scenario_json_schema

    print(scenario_json_schema())
    return 0


def cmd_check(args) -> int:
    from .scenarios.schema import load_scenario

    scenario = load_scenario(args.scenario)
    scenario.resolve_weather_file()
    print(f"{scenario.name}: {len(scenario.rooms)} rooms, {len(scenario.couplings)} couplings, "
          f"{len(scenario.cca_circuits)} CCA circuit(s), {scenario.steps} steps of {scenario.sampling_s:g} s: OK")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dmpc", description="Distributed MPC for multi-zone buildings over Eclipse Zenoh")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run one strategy end to end and write a run directory")
    _add_run_arguments(p)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("compare", help="run rule-based, decentralized, centralized and distributed; write comparison.md/.json")
    _add_run_arguments(p, strategy=False)
    p.set_defaults(func=cmd_compare)
    p = sub.add_parser("schema", help="print the scenario file's JSON schema")
    p.set_defaults(func=cmd_schema)
    p = sub.add_parser("check", help="validate a scenario file and find its weather file")
    p.add_argument("scenario", nargs="?", default=None)
    p.set_defaults(func=cmd_check)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"dmpc: error: {exc}", file=sys.stderr)
    except (UserError, ValueError) as exc:
        print(f"dmpc: error: {exc}", file=sys.stderr)
    except KeyboardInterrupt:
        print("dmpc: interrupted", file=sys.stderr)
        return 130
    return EXIT_USER_ERROR
