"""What every benchmark script shares: where its results go, stamped with the code and machine they
were measured on, and the small scenario its ``--smoke`` mode runs.

A result file is ``benchmarks/results/<script name>.json`` (a smoke run's goes to
``benchmarks/results/smoke/``, which git ignores, so a smoke run never replaces a measurement)::

    {"benchmark": "...", "smoke": false, "code_version": "<git describe --always --dirty>",
     "date": "<UTC, ISO 8601>", "command": "<the command line>",
     "machine": {"cores": 2, "cpu_model": "...", "python": "3.11.7", "platform": "...", "load_average": [...]},
     "results": {...}}

The documentation's results page is generated from these files at build time.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"
SMOKE_DIR = RESULTS_DIR / "smoke"


def code_version() -> str:
    """``git describe --always --dirty`` of the checkout the benchmarks live in ("unknown" outside git)."""
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=RESULTS_DIR.parent, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def cpu_model() -> str:
    """The processor's model name from /proc/cpuinfo (the platform's processor string elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict:
    """Cores, CPU model, Python version, platform and load average (1, 5, 15 min) of this machine."""
    return {
        "cores": os.cpu_count(),
        "cpu_model": cpu_model(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }


def stamp(smoke: bool = False) -> dict:
    """The provenance of a result measured now: code version, machine, date and command line."""
    return {
        "smoke": smoke,
        "code_version": code_version(),
        "date": datetime.datetime.now(datetime.UTC).replace(microsecond=0).isoformat(),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": machine(),
    }


def result_path(name: str, smoke: bool, out: str | None = None) -> Path:
    """Where a run of benchmark ``name`` writes: ``out`` if given, else the results folder (smoke/ for a smoke run)."""
    if out:
        return Path(out)
    return (SMOKE_DIR if smoke else RESULTS_DIR) / f"{name}.json"


def write_results(name: str, results, smoke: bool = False, out: str | None = None) -> Path:
    """Write ``results`` of benchmark ``name`` with its stamp; returns the path written."""
    path = result_path(name, smoke, out)
    path.parent.mkdir(parents=True, exist_ok=True)
    document = {"benchmark": name, **stamp(smoke), "results": results}
    path.write_text(json.dumps(document, indent=2, default=float) + "\n")
    print(f"written: {path}", flush=True)
    return path


def smoke_scenario(scenario, horizon_steps: int = 8):
    """A copy of ``scenario`` with a short horizon (``horizon_steps`` intervals), for a smoke run of seconds.

    The weather file is resolved first, so the copy finds it wherever the original was loaded from."""
    from dmpc.scenarios.schema import scenario_from_dict

    data = scenario.model_dump(mode="json")
    data["weather"]["file"] = str(scenario.resolve_weather_file())
    data["horizon_steps"] = min(horizon_steps, scenario.horizon_steps)
    return scenario_from_dict(data, source=f"{scenario.name}, horizon {data['horizon_steps']} (smoke)", source_dir=scenario.source_dir)


def smoke_scenario_file(scenario_path: str | None, directory: Path, horizon_steps: int = 8) -> str:
    """A scenario file in ``directory`` that extends ``scenario_path`` with a short horizon, for a smoke
    run whose child processes load the scenario by path; returns its path."""
    from dmpc.scenarios.schema import SCENARIO_DIR, load_scenario

    base = load_scenario(scenario_path)
    base_file = Path(scenario_path) if scenario_path and Path(scenario_path).exists() else SCENARIO_DIR / f"{scenario_path or 'six_rooms'}.toml"
    path = Path(directory) / f"{base.name}_smoke.toml"
    path.write_text(
        f"extends = {json.dumps(str(base_file.resolve()))}\n"
        f"horizon_steps = {min(horizon_steps, base.horizon_steps)}\n"
        f"[weather]\nfile = {json.dumps(str(base.resolve_weather_file()))}\n"
    )
    return str(path)
