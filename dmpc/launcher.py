"""Start a whole distributed run on this machine: one process per zone, the plant, and the
coordinator (this process), on a private peer network (multicast off, a fresh loopback endpoint and
a run-specific key prefix, so two runs on one machine never see each other).

Children die with this process (PR_SET_PDEATHSIG) and are stopped in ``finally``; a zone or plant
that dies on its own is seen through liveliness and handled by the coordinator. Nothing outlives
the run.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

from .bus import free_local_endpoint, zenoh_config
from .coordinator.process import Settings
from .coordinator.process import main as coordinator_main
from .scenarios.schema import Scenario, scenario_from_dict

PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM when the launching process dies, however it dies."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def child_command(role: str, scenario_file: Path, endpoint: str, run_id: str, days: float, zone: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "dmpc.cli", role, str(scenario_file), "--connect", endpoint, "--run-id", run_id]
    if role == "zone":
        cmd += ["--zone", zone]
    if role == "plant":
        cmd += ["--days", repr(days)]
    return cmd


class Children:
    """The child processes of a run; stopped (TERM, then KILL) on exit from the ``with`` block."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.processes: dict[str, subprocess.Popen] = {}

    def start(self, name: str, command: list[str], env: dict | None = None) -> subprocess.Popen:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log_dir / f"{name}.log", "wb") as log_file:
            process = subprocess.Popen(command, stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       preexec_fn=_die_with_parent, env=env)
        self.processes[name] = process
        return process

    def stop(self, timeout_s: float = 10.0) -> None:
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


def run_distributed(scenario: Scenario, steps: int, out_dir: Path, progress=None, settings: Settings | None = None,
                    zones: list[str] | None = None) -> dict:
    """Run the distributed strategy as separate processes; return the KPIs (the run directory is written)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # Every process loads this one file, the weather file by its absolute path: same problem, same hash.
    data = scenario.model_dump(mode="json")
    data["weather"]["file"] = str(scenario.resolve_weather_file())
    scenario = scenario_from_dict(data, source=str(out_dir / "scenario.json"), source_dir=str(out_dir))
    scenario_file = out_dir / "scenario.json"
    scenario_file.write_text(json.dumps(data, indent=2), encoding="utf-8")
    endpoint = free_local_endpoint()
    run_id = uuid.uuid4().hex[:12]
    days = steps * scenario.sampling_s / 86400.0
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # How to reach this run, for a zone added by hand: dmpc zone --join RUN_DIR --zone ID
    (out_dir / "bus.json").write_text(json.dumps({"endpoint": endpoint, "run_id": run_id, "scenario": str(scenario_file)}, indent=2), encoding="utf-8")
    with Children(out_dir / "logs") as children:
        config = zenoh_config("peer", listen=[endpoint], multicast=False)
        children.start("plant", child_command("plant", scenario_file, endpoint, run_id, days), env)
        for zone in zones if zones is not None else scenario.agent_rooms:
            children.start(f"zone-{zone}", child_command("zone", scenario_file, endpoint, run_id, days, zone), env)
        return coordinator_main(scenario, config, steps, out_dir, run_id=run_id, settings=settings, progress=progress)
