"""Start a whole distributed run on this machine: one process per zone (or per zone host of several
zones, ``zones_per_process``), the plant, and the coordinator (this process), on a private peer
network (multicast off, a fresh loopback endpoint and a run-specific key prefix, so two runs on one
machine never see each other).

Children die with this process (PR_SET_PDEATHSIG) and are stopped in ``finally``. A child that ends
while the run goes on is reported to the coordinator at once (:class:`~dmpc.runtime.MemberExit`,
with the last error line of its log): a zone killed from outside is a lost agent, whose room the
fallback controller takes over; a zone that fails on its own, or the plant, ends the run with one
line that says which process and why. Nothing outlives the run.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import signal
import re
import subprocess
import sys
import threading
import uuid
from pathlib import Path
from collections.abc import Callable, Sequence

from .bus import free_local_endpoint, use_router_runtime, zenoh_config
from .coordinator.process import Settings
from .coordinator.process import main as coordinator_main
from .coordinator.strategies import BUILDING_STRATEGIES
from .run_control import RUN_KEY_ENV, RUN_KEY_FILE, new_run_key, write_key_file
from .runtime import MemberExit
from .scenarios.schema import Scenario, scenario_from_dict

PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM when the launching process dies, however it dies."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def child_command(
    role: str,
    scenario_file: Path,
    endpoint: str,
    run_id: str,
    days: float,
    zone: str | Sequence[str] | None = None,
    strategy: str = "distributed",
    client: bool = False,
) -> list[str]:
    """The child runs the program this process runs: this interpreter and the installed ``dmpc``.
    ``-P`` keeps the working directory off ``sys.path``: started from a checkout's root, the
    checkout's own ``dmpc/`` folder (which lacks the subpackages the install maps in from
    ``agents/``, ``plant/``, ...) would otherwise shadow the installed package. A zone child is
    given its zone, or a zone host's zones in order (``--zone A --zone B ...``)."""
    cmd = [sys.executable, "-P", "-m", "dmpc.cli", role, str(scenario_file), "--connect", endpoint, "--run-id", run_id]
    if client:
        cmd += ["--mode", "client"]
    if role == "zone":
        for z in [zone] if isinstance(zone, str) else zone:
            cmd += ["--zone", z]
        cmd += ["--strategy", strategy]
    if role == "plant":
        cmd += ["--days", repr(days)]
    return cmd


ERROR_LINE = re.compile(r"^(dmpc: error: .*|[A-Za-z_][\w.]*(Error|Exception|Exit|Interrupt)\b.*|.* (ERROR|CRITICAL) .*)$")


def last_error_line(log_file: Path, tail_bytes: int = 64_000) -> str:
    """The last line of a child's log that states an error (an exception, ``dmpc: error: ...``, an
    ERROR log record), or its last line; "" for an empty or missing log."""
    try:
        with open(log_file, "rb") as f:
            f.seek(max(f.seek(0, os.SEEK_END) - tail_bytes, 0))
            lines = [line.strip() for line in f.read().decode("utf-8", "replace").splitlines() if line.strip()]
    except OSError:
        return ""
    for line in reversed(lines):
        if ERROR_LINE.match(line):
            return line
    return lines[-1] if lines else ""


class Children:
    """The child processes of a run; stopped (TERM, then KILL) on exit from the ``with`` block.

    A thread per child waits for it; one that ends before :meth:`stop` is reported to the
    callback given to :meth:`report_exits_to` (held until a callback is given)."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.processes: dict[str, subprocess.Popen] = {}
        self._lock = threading.Lock()
        self._stopping = False
        self._report: Callable[[MemberExit], None] | None = None
        self._unreported: list[MemberExit] = []

    def start(self, name: str, command: list[str], env: dict | None = None, role: str = "", label: str = "", watched: bool = True) -> subprocess.Popen:
        """Start a child, its output in ``<log_dir>/<name>.log``. ``watched`` False: an observer (the
        dashboard), stopped with the others but whose exit is never reported: it takes no part in the run."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "wb") as log_file:
            process = subprocess.Popen(command, stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent, env=env)
        self.processes[name] = process
        if not watched:
            return process
        threading.Thread(target=self._watch, args=(process, role or name, label or name, log_path), name=f"watch-{name}", daemon=True).start()
        return process

    def _watch(self, process: subprocess.Popen, role: str, label: str, log_path: Path) -> None:
        returncode = process.wait()
        with self._lock:
            if self._stopping:
                return
            ended = MemberExit(label, role, returncode, last_error_line(log_path), str(log_path))
            if self._report is None:
                self._unreported.append(ended)
                return
            report = self._report
        report(ended)

    def report_exits_to(self, report: Callable[[MemberExit], None]) -> None:
        """From now on, pass every child that ends on its own to ``report`` (those already gone first)."""
        with self._lock:
            self._report, pending, self._unreported = report, self._unreported, []
        for ended in pending:
            report(ended)

    def stop(self, timeout_s: float = 10.0) -> None:
        with self._lock:
            self._stopping = True
        for process in self.processes.values():
            if process.poll() is None:
                process.terminate()
        for process in self.processes.values():
            try:
                process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


HUB_ABOVE_ZONES = 12
"""Above this many zones ``run_distributed`` makes its own session the run's router (a star of
links) instead of a mesh of peers. Peers link every pair: with 96 zones, 98 processes held 4,753
links (13,833 established TCP connections on the machine, with their keep-alives every half
second each way); the load average passed 300, zones lost their 2-s lease while the first step's
solves ran, and after 11 minutes that step had not ended. Up to this many, the mesh saves each
neighbour message the hop through the coordinator's process."""
ZONE_STARTS_IN_FLIGHT = max(4, 2 * (os.cpu_count() or 1))
"""Zone processes ``run_distributed`` starts at once; each further one when the coordinator has
answered the registrations of every zone of an earlier one. Started all together, 96 zones building
their solvers on two cores left the coordinator's process so little CPU that registrations went
unanswered for minutes and zones gave up; in turn, the machine never holds more than this many
start-ups (a zone host builds its zones' solvers one after another)."""


def zones_of_command(words: Sequence[str]) -> list[str] | None:
    """The zones a process runs, read back from its command line as :func:`child_command` (or a user's
    ``dmpc zone``) wrote it: the ``--zone`` arguments of a ``dmpc.cli zone`` command; None for any
    other process."""
    if "dmpc.cli" not in words[:-1] or words[list(words).index("dmpc.cli") + 1] != "zone":
        return None
    return [words[i + 1] for i, word in enumerate(words[:-1]) if word == "--zone"]


def zone_hosts(zone_ids: list[str], zones_per_process: int) -> list[list[str]]:
    """The zones of each zone process: runs of at most ``zones_per_process`` in the order given (the
    scenario's, so neighbours tend to share a process)."""
    if zones_per_process < 1:
        raise ValueError(f"zones_per_process must be at least 1, got {zones_per_process}")
    return [zone_ids[i : i + zones_per_process] for i in range(0, len(zone_ids), zones_per_process)]


def zone_process_names(zones: list[str]) -> tuple[str, str]:
    """(log name, label) of a zone process: ``zone-room3``, "zone room3" for one zone; for a zone host
    ``zone-room1..room3``, "zone host room1..room3" (its log names every zone)."""
    if len(zones) == 1:
        return f"zone-{zones[0]}", f"zone {zones[0]}"
    span = f"{zones[0]}..{zones[-1]}"
    return f"zone-{span}", f"zone host {span}"


def run_distributed(
    scenario: Scenario,
    steps: int,
    out_dir: Path,
    progress=None,
    settings: Settings | None = None,
    zones: list[str] | None = None,
    plots: bool = True,
    observer: Callable[[Path], list[str]] | None = None,
    hub: bool | None = None,
    zones_per_process: int = 1,
) -> dict:
    """Run a strategy of zone agents (``settings.strategy``: distributed, or decentralized) as separate
    processes; return the KPIs (the run directory is written). A building strategy (rule-based,
    centralized) starts no zone processes: the coordinator decides for every room, the plant runs in its own. ``zones_per_process``: at most this
    many zone agents per process (zone hosts, :func:`zone_hosts`); 1, a process per zone. A zone host
    killed from outside loses all its agents: each of its zones is dropped and its room falls back. A
    zone host that exits with an error (it cannot start, a zone is refused) ends the run, as a zone
    process does; but an agent of a host of several that raises mid-run ends alone, as a lost agent
    (its room falls back, the run goes on; the host's log says why). ``observer``: the command line of a
    process that watches the run (``dmpc run --dashboard``), given the run directory once its
    bus.json is written; it is started first, stopped with the run, and its exit is nobody's concern.
    ``hub``: the launcher's session is the run's router and every child a client of it (one link
    each), instead of peers that link every pair; None: for more than HUB_ABOVE_ZONES zones."""
    settings = settings or Settings()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # Every process loads this one file, the weather file (and an FMU) by its absolute path: same problem, same hash.
    data = scenario.model_dump(mode="json")
    data["weather"]["file"] = str(scenario.resolve_weather_file())
    if scenario.plant.kind == "fmu":  # and the plant's FMU by its absolute path, its variables checked against the mapping before anything starts
        from .plant.fmu import check_fmu, fmu_path

        check_fmu(scenario)
        data["plant"]["fmu"]["file"] = str(fmu_path(scenario))
    elif scenario.plant.kind == "energyplus":  # the IDF and EPW by their absolute paths, the mapping checked against a starting EnergyPlus
        from .plant.energyplus import check_energyplus, epw_path, idf_path

        check_energyplus(scenario, steps)
        data["plant"]["energyplus"]["idf"] = str(idf_path(scenario))
        data["plant"]["energyplus"]["epw"] = str(epw_path(scenario))
    scenario = scenario_from_dict(data, source=str(out_dir / "scenario.json"), source_dir=str(out_dir))
    scenario_file = out_dir / "scenario.json"
    scenario_file.write_text(json.dumps(data, indent=2), encoding="utf-8")
    endpoint = free_local_endpoint()
    run_id = uuid.uuid4().hex[:12]
    days = steps * scenario.sampling_s / 86400.0
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    observer_env = dict(env)  # no run key in an observer's environment: it commands nothing (the dashboard reads run.key to check tags)
    run_key = new_run_key()  # the children obey only commands tagged with it (dmpc.run_control)
    env[RUN_KEY_ENV] = run_key
    key_file = out_dir / RUN_KEY_FILE  # for a zone added with --join and a coordinator --resume-d: readable by this user only
    key_file.unlink(missing_ok=True)
    write_key_file(key_file, run_key)
    settings = dataclasses.replace(settings, run_key=run_key)
    zone_ids = [] if settings.strategy in BUILDING_STRATEGIES else list(zones if zones is not None else scenario.agent_rooms)
    hosts = zone_hosts(zone_ids, zones_per_process)
    hub = len(zone_ids) > HUB_ABOVE_ZONES if hub is None else hub
    if hub:
        use_router_runtime()
    # How to reach this run, for a zone added by hand: dmpc zone --join RUN_DIR --zone ID
    (out_dir / "bus.json").write_text(
        json.dumps(
            {"endpoint": endpoint, "run_id": run_id, "scenario": str(scenario_file), "strategy": settings.strategy, "topology": "hub" if hub else "mesh"},
            indent=2,
        ),
        encoding="utf-8",
    )
    with Children(out_dir / "logs") as children:
        config = zenoh_config("router" if hub else "peer", listen=[endpoint], multicast=False)
        if observer is not None:
            children.start("dashboard", observer(out_dir), observer_env, role="observer", watched=False)
        children.start("plant", child_command("plant", scenario_file, endpoint, run_id, days, client=hub), env, role="plant", label="plant")
        waiting = list(hosts)  # zone processes not started yet, in order
        unregistered: dict[str, set[str]] = {}  # zone -> the zones of its process the coordinator has not answered yet
        lock = threading.Lock()

        def start_next_process() -> None:
            with lock:
                if not waiting:
                    return
                host_zones = waiting.pop(0)
                pending = set(host_zones)  # one set, shared by the process's zones
                unregistered.update(dict.fromkeys(host_zones, pending))
            name, label = zone_process_names(host_zones)
            command = child_command("zone", scenario_file, endpoint, run_id, days, host_zones, settings.strategy, client=hub)
            children.start(name, command, env, role="zone", label=label)

        def registered(zone: str) -> None:
            """The coordinator answered ``zone``: once it has answered every zone of a process, the next one starts."""
            with lock:
                pending = unregistered.pop(zone, None)
                if pending is None:  # a zone registering again, or one started by hand
                    return
                pending.discard(zone)
                started_up = not pending
            if started_up:
                start_next_process()

        for _ in range(ZONE_STARTS_IN_FLIGHT):
            start_next_process()
        return coordinator_main(
            scenario,
            config,
            steps,
            out_dir,
            run_id=run_id,
            settings=settings,
            progress=progress,
            member_exits=children.report_exits_to,
            plots=plots,
            member_registered=registered,
        )
