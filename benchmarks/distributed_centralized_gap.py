"""Where distributed MPC's closed-loop cost differs from centralized MPC's: a script that prints
figures, not a test.

    python benchmarks/distributed_centralized_gap.py six_rooms_san_francisco --days 5 --every 8
    python benchmarks/distributed_centralized_gap.py --smoke     # seconds: an 8-interval horizon, 2 steps compared

Results: benchmarks/results/distributed_centralized_gap.json, stamped (benchmarks/provenance.py).

Runs the distributed MPC in this process over the scenario's plant and, every ``--every`` steps,
from that very plant state:
- solves the centralized problem (the optimum of the coupled building, same model and cost);
- prices the distributed step's plan (each room's inputs, the shared CCA at the rooms' mean) on the
  same coupled problem, with its inputs fixed: the open-loop suboptimality of the distributed step;
- repeats the distributed step with tight ADMM settings (25 iterations, thresholds 1e-4 kg/s and
  1e-3 K) from a fresh start and prices that plan too: how much of the gap the thresholds and the
  iteration cap leave, and how much the Nash exchange's fixed point itself;
- repeats it once more with the same tight settings and the cooperative thermal coupling
  (``[admm] thermal_coupling = "cooperative"``) and prices that plan: how much of the Nash point's
  gap the neighbours' cost gradients close.
The gaps are open-loop costs over the whole horizon (kWh-weighted energy + comfort penalty), so
they add up to more than the closed-loop difference, which only pays for the applied first steps.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from provenance import smoke_scenario, write_results

from dmpc.coordinator.centralized import CentralizedProblem
from dmpc.coordinator.closed_loop import ZoneStrategy
from dmpc.model.physics import BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.plant.simulator import BuildingSimulator
from dmpc.scenarios.schema import load_scenario, scenario_from_dict

TIGHT_ADMM = {"max_iterations": 25, "primal_threshold": 1e-4, "dual_threshold": 1e-4, "nash_threshold": 1e-3}


def plan_of(strategy: ZoneStrategy, physics: BuildingPhysics) -> np.ndarray:
    """(N, rooms, inputs): each room's planned inputs of the step just decided."""
    return np.stack([strategy.last_outcomes[r].inputs for r in physics.room_ids], axis=1)


def priced(central: CentralizedProblem, p: np.ndarray, state, window, plan: np.ndarray) -> float:
    central.reset()
    solution = central.solve(p, central.cold_guess(state, window), bounds=central.bounds_with_inputs_fixed(plan))
    return solution.objective if solution.success else float("nan")


def gaps(scenario, steps: int, every: int, sensitivity_step: float | None = None) -> list[dict]:
    physics = BuildingPhysics(scenario)
    N = scenario.horizon_steps
    simulator = BuildingSimulator(physics, scenario.sampling_s)
    disturbances = disturbances_for(scenario, steps + N)
    distributed = ZoneStrategy(physics, "distributed")
    tight_scenario = scenario_from_dict({**scenario.model_dump(mode="json"), "admm": {**scenario.admm.model_dump(), **TIGHT_ADMM}})
    tight_physics = BuildingPhysics(tight_scenario)
    cooperative_admm = {**tight_scenario.admm.model_dump(), "thermal_coupling": "cooperative"}
    if sensitivity_step is not None:
        cooperative_admm["sensitivity_step"] = sensitivity_step
    cooperative_physics = BuildingPhysics(scenario_from_dict({**tight_scenario.model_dump(mode="json"), "admm": cooperative_admm}))
    central = CentralizedProblem(physics)
    state = simulator.initial_state
    rows = []
    for step in range(steps):
        report = distributed.decide(step, state, disturbances)
        if step % every == 0:
            window = disturbances.window(step, N)
            p = central.parameters(state, window)
            central.reset()
            optimum = central.solve(p, central.cold_guess(state, window))
            distributed_cost = priced(central, p, state, window, plan_of(distributed, physics))
            tight = ZoneStrategy(tight_physics, "distributed")
            tight_report = tight.decide(step, state, disturbances)
            tight_cost = priced(central, p, state, window, plan_of(tight, tight_physics))
            cooperative = ZoneStrategy(cooperative_physics, "distributed")
            cooperative_report = cooperative.decide(step, state, disturbances)
            cooperative_cost = priced(central, p, state, window, plan_of(cooperative, cooperative_physics))
            rows.append(
                {
                    "step": step,
                    "centralized_optimum": optimum.objective if optimum.success else float("nan"),
                    "distributed_plan": distributed_cost,
                    "tight_admm_plan": tight_cost,
                    "tight_cooperative_plan": cooperative_cost,
                    "iterations": report.iterations,
                    "tight_iterations": tight_report.iterations,
                    "primal_residual": report.primal_residual,
                    "nash_residual": report.nash_residual,
                    "tight_primal_residual": tight_report.primal_residual,
                    "tight_nash_residual": tight_report.nash_residual,
                    "tight_cooperative_iterations": cooperative_report.iterations,
                    "tight_cooperative_nash_residual": cooperative_report.nash_residual,
                }
            )
            r = rows[-1]
            print(
                f"step {step:4d}: centralized {r['centralized_optimum']:9.4f}  distributed {r['distributed_plan']:9.4f} "
                f"(+{r['distributed_plan'] - r['centralized_optimum']:.4f}, {report.iterations} it)  "
                f"tight ADMM {r['tight_admm_plan']:9.4f} (+{r['tight_admm_plan'] - r['centralized_optimum']:.4f}, {tight_report.iterations} it)  "
                f"tight cooperative {cooperative_cost:9.4f} (+{cooperative_cost - r['centralized_optimum']:.4f}, {cooperative_report.iterations} it)",
                flush=True,
            )
        outcome = simulator.step_through(state, report.inputs, disturbances, step)
        state = outcome.state
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", nargs="?", default=None)
    parser.add_argument("--days", type=float, default=1.0)
    parser.add_argument("--every", type=int, default=8, help="compare every this many MPC steps")
    parser.add_argument("--sensitivity-step", type=float, default=None, help="the cooperative plan's [admm] sensitivity_step (default: the scenario's)")
    parser.add_argument("--smoke", action="store_true", help="seconds: an 8-interval horizon, 2 steps, both compared")
    parser.add_argument("--out", default=None, help="write the results here (default: benchmarks/results/distributed_centralized_gap.json)")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    steps = int(round(args.days * 86400.0 / scenario.sampling_s))
    if args.smoke:
        scenario, steps, args.every = smoke_scenario(scenario), 2, 1
    started = time.perf_counter()
    rows = gaps(scenario, steps, args.every, args.sensitivity_step)
    relative = [(r["distributed_plan"] - r["centralized_optimum"]) / abs(r["centralized_optimum"]) for r in rows if r["centralized_optimum"]]
    relative_tight = [(r["tight_admm_plan"] - r["centralized_optimum"]) / abs(r["centralized_optimum"]) for r in rows if r["centralized_optimum"]]
    print(f"{len(rows)} steps compared in {time.perf_counter() - started:.0f} s")
    print(f"open-loop gap of the distributed plan: median {statistics.median(relative):.2%}, max {max(relative):.2%}")
    relative_cooperative = [(r["tight_cooperative_plan"] - r["centralized_optimum"]) / abs(r["centralized_optimum"]) for r in rows if r["centralized_optimum"]]
    print(f"open-loop gap with tight ADMM:        median {statistics.median(relative_tight):.2%}, max {max(relative_tight):.2%}")
    print(f"  and cooperative coupling:           median {statistics.median(relative_cooperative):.2%}, max {max(relative_cooperative):.2%}")
    summary = {
        "scenario": scenario.name,
        "steps": steps,
        "every": args.every,
        "sensitivity_step": args.sensitivity_step if args.sensitivity_step is not None else scenario.admm.sensitivity_step,
        "gap_median": statistics.median(relative),
        "gap_max": max(relative),
        "tight_admm_gap_median": statistics.median(relative_tight),
        "tight_admm_gap_max": max(relative_tight),
        "tight_cooperative_gap_median": statistics.median(relative_cooperative),
        "tight_cooperative_gap_max": max(relative_cooperative),
    }
    write_results("distributed_centralized_gap", {"summary": summary, "rows": rows}, args.smoke, args.out)


if __name__ == "__main__":
    main()
