"""Benchmark: a zone's solve times and whole runs' wall times (a script, not a test).

    python benchmarks/solve_and_run_times.py                 # zone solves + a 1-day distributed run over Zenoh
    python benchmarks/solve_and_run_times.py --days 1 5      # also the 5-day run
    python benchmarks/solve_and_run_times.py --centralized   # the same days for the centralized MPC (slow)
    python benchmarks/solve_and_run_times.py --compare 5     # only `dmpc compare` over 5 days: its wall time, and each
                                                             # strategy's controller time per MPC step (median, p90)
    python benchmarks/solve_and_run_times.py --smoke         # seconds: an 8-interval horizon, two solves, a 2-step run

Results: benchmarks/results/solve_and_run_times.json, stamped (benchmarks/provenance.py).

Figures: per-zone solve time cold and warm (IPOPT iterations too) and, beside it, the state
estimator's time per step (the zone's EKF, and the centralized building-wide one), wall time per ADMM iteration
minus the slowest zone's solve (the framework's own overhead: bus, codec, coordinator), iterations
per step, wall time and time ratio of whole runs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd

from provenance import smoke_scenario, write_results

from dmpc.agents.ocp import ZoneProblem
from dmpc.launcher import run_distributed
from dmpc.model.physics import INPUT_NAMES, BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.scenarios.schema import load_scenario


def zone_solve_times(scenario, room_id: str = "room3", repeats: int = 5) -> dict:
    physics = BuildingPhysics(scenario)
    disturbances = disturbances_for(scenario, scenario.horizon_steps + max(repeats, 12) + 1)
    problem = ZoneProblem(physics, room_id)
    x0 = physics.initial_state(problem.model.nodes)
    neighbours = np.full((scenario.horizon_steps, scenario.collocation_points, len(problem.neighbours)), 293.0)
    N = scenario.horizon_steps
    window = disturbances.window(0, N)
    build_started = time.perf_counter()
    problem.build_solvers()
    build_s = time.perf_counter() - build_started
    cold = problem.solve(problem.parameters(x0, window, neighbours, np.zeros(N), np.zeros(N), scenario.admm.rho), problem.cold_guess(x0, window))
    warm_admm, warm_shift = [], []
    for k in range(repeats):
        sol = problem.solve(problem.parameters(x0, window, neighbours + 0.05 * k, np.full(N, 0.01 * k), np.full(N, 0.2 * k), scenario.admm.rho))
        warm_admm.append((sol.solve_s, sol.iterations, sol.status))
    for k in range(1, repeats + 1):
        problem.begin_step()
        sol = problem.solve(problem.parameters(x0, disturbances.window(k, N), neighbours, np.zeros(N), np.zeros(N), scenario.admm.rho))
        warm_shift.append((sol.solve_s, sol.iterations, sol.status))
    return {
        "room": room_id,
        "variables": problem.n_w,
        "constraints": problem.n_g,
        "states": problem.nx,
        "solver_build_s": build_s,
        "cold_s": cold.solve_s,
        "cold_iterations": cold.iterations,
        "cold_status": cold.status,
        "warm_admm_median_s": statistics.median(t for t, _, _ in warm_admm),
        "warm_admm_iterations": [i for _, i, _ in warm_admm],
        "warm_shifted_median_s": statistics.median(t for t, _, _ in warm_shift),
        "warm_shifted_iterations": [i for _, i, _ in warm_shift],
        "statuses": sorted({s for _, _, s in warm_admm + warm_shift} | {cold.status}),
        **estimator_update_times(scenario, physics, problem, room_id, disturbances),
    }


def estimator_update_times(scenario, physics, problem, room_id: str, disturbances, steps: int = 12) -> dict:
    """The state estimators' time per MPC step, beside the solve: the zone's EKF (on the problem's own
    model) and the centralized building-wide one, each update folding in one step's signals of the
    plant run under zero inputs."""
    from dmpc.agents.estimator import building_estimator, zone_estimator
    from dmpc.plant.sensors import Sensors
    from dmpc.plant.simulator import BuildingSimulator, plant_disturbances

    built = time.perf_counter()
    zone = zone_estimator(physics, room_id, problem.model)
    zone_build_s = time.perf_counter() - built
    building = building_estimator(physics)
    sensors, simulator = Sensors(physics), BuildingSimulator(physics, scenario.sampling_s)
    zone.start_of_run()
    building.start_of_run()
    state = simulator.initial_state
    inputs = np.zeros((len(physics.room_ids), len(INPUT_NAMES)))
    zone_s, building_s = [], []
    for step in range(steps):
        state = simulator.step_through(state, inputs, disturbances, step).state
        rooms = sensors.read(step, state, inputs, plant_disturbances(disturbances, step), disturbances.door_open[:, step])
        zone.observe(step, rooms)
        building.observe(step, rooms)
        zone_s.append(zone.update_s)
        building_s.append(building.update_s)
    return {
        "estimator_build_s": zone_build_s,
        "estimator_update_median_s": statistics.median(zone_s),
        "building_estimator_states": len(building.node_names),
        "building_estimator_update_median_s": statistics.median(building_s),
    }


class ZoneMemory(threading.Thread):
    """Samples the resident memory of the run's zone processes (VmRSS) while the run goes on."""

    def __init__(self, run_dir: Path):
        super().__init__(daemon=True)
        self.run_dir, self.peak_kB, self.stop = str(run_dir), 0, threading.Event()

    def run(self):
        while not self.stop.wait(1.0):
            for entry in Path("/proc").iterdir():
                try:
                    cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
                    if self.run_dir in cmdline and " zone " in cmdline:
                        rss = next(int(line.split()[1]) for line in (entry / "status").read_text().splitlines() if line.startswith("VmRSS"))
                        self.peak_kB = max(self.peak_kB, rss)
                except (OSError, ValueError, StopIteration):
                    continue


def distributed_run(scenario, days: float) -> dict:
    steps = int(round(days * 86400 / scenario.sampling_s))
    with tempfile.TemporaryDirectory() as tmp:
        memory = ZoneMemory(Path(tmp) / "run")
        memory.start()
        started = time.perf_counter()
        kpis = run_distributed(scenario, steps, Path(tmp) / "run")
        wall = time.perf_counter() - started
        memory.stop.set()
        iterations = pd.read_csv(Path(tmp) / "run" / "iterations.csv")
    per_iteration = iterations.groupby(["step", "iteration"]).agg(wall=("iteration_wall_s", "first"), slowest=("solve_s", "max"))
    overhead_ms = (per_iteration.wall - per_iteration.slowest) * 1000.0
    steady = overhead_ms[overhead_ms.index.get_level_values("step") > 0]
    return {
        "days": days,
        "steps": steps,
        "wall_s": wall,
        "computation_s": kpis["computation_s"],
        "time_ratio": kpis["time_ratio"],
        "iterations_mean": kpis["iterations_mean"],
        "iterations_max": kpis["iterations_max"],
        "steps_at_cap": kpis["steps_at_iteration_cap"],
        "overhead_ms_median": float(steady.median()) if len(steady) else None,
        "overhead_ms_p90": float(steady.quantile(0.9)) if len(steady) else None,
        "energy_kJ": kpis["energy_kJ"],
        "discomfort_Kh": kpis["discomfort_Kh"],
        "consensus_mae": kpis["consensus_mae"],
        "solver_failures": kpis["solver_failures"],
        "zone_process_peak_rss_MB": memory.peak_kB / 1024.0,
    }


def centralized_run(scenario, days: float) -> dict:
    from dmpc.api import run

    started = time.perf_counter()
    result = run(scenario, "centralized", days)
    return {
        "days": days,
        "wall_s": time.perf_counter() - started,
        "computation_s": result.kpis["computation_s"],
        "time_ratio": result.kpis["time_ratio"],
        "energy_kJ": result.kpis["energy_kJ"],
        "discomfort_Kh": result.kpis["discomfort_Kh"],
    }


def comparison(scenario, days: float) -> dict:
    """`dmpc compare` (all four strategies, in this process, one after the other): its wall time,
    and per strategy the controller's time per MPC step, median and p90, with the KPIs beside."""
    from dmpc.api import compare

    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        runs = compare(scenario, days, out=Path(tmp) / "compare", plots=False)
        wall = time.perf_counter() - started
    table = {}
    for strategy, run in runs.items():
        k = run.kpis
        table[strategy] = {
            key: k[key]
            for key in (
                "computation_s_per_step_median",
                "computation_s_per_step_p90",
                "computation_s",
                "time_ratio",
                "iterations_mean",
                "energy_kJ",
                "discomfort_Kh",
                "closed_loop_cost",
                "cca_heat_share",
                "cca_peak_mass_flow_kg_s",
                "solver_failures",
            )
        }
        table[strategy]["ipopt_iterations_median"] = float(run.iterations["ipopt_iterations"].median()) if len(run.iterations) else None
    return {"days": days, "wall_s": wall, "strategies": table}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", nargs="?", default=None)
    parser.add_argument("--days", type=float, nargs="*", default=[1.0])
    parser.add_argument("--centralized", action="store_true")
    parser.add_argument("--compare", type=float, default=None, metavar="DAYS", help="only time `dmpc compare` over DAYS")
    parser.add_argument("--smoke", action="store_true", help="seconds, not minutes: an 8-interval horizon, two warm solves each way, a 2-step run")
    parser.add_argument("--out", default=None, help="write the results here (default: benchmarks/results/solve_and_run_times.json)")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    repeats = 5
    if args.smoke:
        scenario, repeats = smoke_scenario(scenario), 2
        args.days = [2 * scenario.sampling_s / 86400.0]
        if args.compare is not None:
            args.compare = args.days[0]
    results = {}
    if args.compare is not None:
        results["compare"] = comparison(scenario, args.compare)
        print(f"dmpc compare, {args.compare:g} days of {scenario.name}: {results['compare']['wall_s']:.0f} s wall")
        print(f"{'strategy':<14} {'s/step median':>14} {'p90':>8} {'IPOPT it median':>16} {'energy kJ':>11} {'Kh':>7} {'CCA share':>10}")
        for strategy, row in results["compare"]["strategies"].items():
            share = "-" if row["cca_heat_share"] is None else f"{row['cca_heat_share']:.0%}"
            ipopt = "-" if row["ipopt_iterations_median"] is None else f"{row['ipopt_iterations_median']:.0f}"
            print(
                f"{strategy:<14} {row['computation_s_per_step_median']:>14.3f} {row['computation_s_per_step_p90']:>8.3f} {ipopt:>16} "
                f"{row['energy_kJ']:>11,.0f} {row['discomfort_Kh']:>7.2f} {share:>10}"
            )
        write_results("solve_and_run_times", results, args.smoke, args.out)
        return
    results["zone_solve"] = zone_solve_times(scenario, repeats=repeats)
    print(json.dumps(results["zone_solve"], indent=2), flush=True)
    results["distributed"] = []
    for days in args.days:
        results["distributed"].append(distributed_run(scenario, days))
        print(json.dumps(results["distributed"][-1], indent=2), flush=True)
    if args.centralized:
        results["centralized"] = [centralized_run(scenario, d) for d in args.days]
        print(json.dumps(results["centralized"], indent=2), flush=True)
    write_results("solve_and_run_times", results, args.smoke, args.out)


if __name__ == "__main__":
    main()
