"""Benchmark: the memory estimate that refuses a scenario too large (dmpc.model.memory) against what is used (a script, not a test).

    python benchmarks/memory_estimate.py          # six_rooms: room3's and the centralized NLP at 24, 96 and 192 intervals;
                                                  # the series of a week, a month and a year
    python benchmarks/memory_estimate.py --smoke  # seconds: an 8- and a 16-interval horizon, the series of a day

Results: benchmarks/results/memory_estimate.json, stamped (benchmarks/provenance.py).

Each measurement runs in a child process of its own, which reports its peak resident set (VmHWM)
before and after the work: building one NLP (its SX graph) and its solvers (``build_solvers``:
the exact-Hessian, Jacobian and gradient functions, the cold and warm solvers), or computing the
disturbance series of a number of steps (``disturbances_for``). The increase per decision variable
(and between two horizons, the marginal one: a problem has a fixed part of some megabytes, the
model's functions, which a large horizon makes negligible) and per step is printed beside the
constants the estimate uses (BYTES_PER_DECISION_VARIABLE,
BYTES_PER_SERIES_STEP and BYTES_PER_ROOM_STEP); IPOPT's workspace, taken by the first solve, is not
in the NLP figure here (benchmarks/memory.py measures it as its 'first solve' stage).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CHILD_FLAG = "--child"


def _peak_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def child(kind: str, size: int) -> None:
    """Measure one thing in this process and print it as JSON: an NLP ('zone' is room3's, 'centralized'
    the building's) at a horizon of ``size`` intervals, or ('series') the disturbances of ``size`` steps."""
    from dmpc.scenarios.schema import load_scenario

    scenario = load_scenario("six_rooms")
    if kind == "series":
        from dmpc.plant.disturbances import disturbances_for

        disturbances_for(scenario, 1)  # the weather file read and cached, pvlib imported
        before = _peak_bytes()
        disturbances_for(scenario, size)
        print(json.dumps({"kind": kind, "steps": size, "rooms": len(scenario.rooms), "peak_increase_bytes": _peak_bytes() - before}))
        return
    from dmpc.agents.ocp import ZoneProblem
    from dmpc.coordinator.centralized import CentralizedProblem
    from dmpc.model.physics import BuildingPhysics

    scenario.horizon_steps = size
    physics = BuildingPhysics(scenario)
    before = _peak_bytes()
    problem = ZoneProblem(physics, "room3") if kind == "zone" else CentralizedProblem(physics)
    problem.build_solvers()
    print(json.dumps({"kind": kind, "horizon_steps": size, "decision_variables": problem.n_w, "peak_increase_bytes": _peak_bytes() - before}))


def measure(kind: str, size: int) -> dict:
    done = subprocess.run([sys.executable, __file__, CHILD_FLAG, kind, str(size)], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--smoke", action="store_true", help="seconds: an 8- and a 16-interval horizon, the series of a day")
    parser.add_argument("--out", default=None, help="results file (default: benchmarks/results/memory_estimate.json)")
    args = parser.parse_args()

    from dmpc.model.memory import BYTES_PER_DECISION_VARIABLE, BYTES_PER_ROOM_STEP, BYTES_PER_SERIES_STEP

    horizons = [8, 16] if args.smoke else [24, 96, 192]
    series_steps = [96] if args.smoke else [672, 2976, 35040]
    nlps = [measure(kind, n) for kind in ("zone", "centralized") for n in horizons]
    for row in nlps:
        row["bytes_per_decision_variable"] = row["peak_increase_bytes"] / row["decision_variables"]
        print(
            f"{row['kind']:12s} horizon {row['horizon_steps']:4d}: {row['decision_variables']:6d} decision variables, "
            f"{row['peak_increase_bytes'] / 1e6:7.1f} MB, {row['bytes_per_decision_variable'] / 1e3:5.1f} kB each "
            f"(the estimate: {BYTES_PER_DECISION_VARIABLE / 1e3:g} kB)",
            flush=True,
        )
    for kind in ("zone", "centralized"):
        rows = [row for row in nlps if row["kind"] == kind]
        for small, large in zip(rows, rows[1:]):
            marginal = (large["peak_increase_bytes"] - small["peak_increase_bytes"]) / (large["decision_variables"] - small["decision_variables"])
            large["marginal_bytes_per_decision_variable"] = marginal
            print(f"{kind:12s} horizon {small['horizon_steps']} to {large['horizon_steps']}: {marginal / 1e3:5.1f} kB per added decision variable", flush=True)
    series = [measure("series", n) for n in series_steps]
    for row in series:
        row["bytes_per_step"] = row["peak_increase_bytes"] / row["steps"]
        estimate = BYTES_PER_SERIES_STEP + BYTES_PER_ROOM_STEP * row["rooms"]
        print(
            f"series {row['steps']:6d} steps: {row['peak_increase_bytes'] / 1e6:7.1f} MB, {row['bytes_per_step'] / 1e3:5.1f} kB a step "
            f"(the estimate: {estimate / 1e3:g} kB)",
            flush=True,
        )

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from provenance import write_results

    constants = {
        "BYTES_PER_DECISION_VARIABLE": BYTES_PER_DECISION_VARIABLE,
        "BYTES_PER_SERIES_STEP": BYTES_PER_SERIES_STEP,
        "BYTES_PER_ROOM_STEP": BYTES_PER_ROOM_STEP,
    }
    write_results("memory_estimate", {"scenario": "six_rooms", "constants": constants, "nlps": nlps, "series": series}, args.smoke, args.out)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == CHILD_FLAG:
        child(sys.argv[2], int(sys.argv[3]))
    else:
        main()
