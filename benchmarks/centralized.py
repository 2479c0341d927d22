"""Benchmark of the centralized MPC's per-step solve (prints figures; a script, not a test).

    .venv/bin/python benchmarks/centralized.py --steps 40                  # closed loop from Monday 8 a.m.
    .venv/bin/python benchmarks/centralized.py --steps 40 --check 8        # and every 8th step a cold tol-1e-8 solve
    .venv/bin/python benchmarks/centralized.py --steps 40 --save-states s.npz
    .venv/bin/python benchmarks/centralized.py --replay s.npz --options '{"ipopt.mu_init": 1e-8}'
    .venv/bin/python benchmarks/centralized.py --replay s.npz --start 56 --steps 12   # the evening steps alone
    .venv/bin/python benchmarks/centralized.py --smoke                     # seconds: an 8-interval horizon, 3 steps, one check

Results: benchmarks/results/centralized.json (the summary and every step's row), stamped (benchmarks/provenance.py).

It steps ``CentralizedStrategy`` on the scenario's plant (or, with ``--replay``, from the states a
previous run recorded, so variants solve the same sequence of problems; ``--start S`` replays from
the S-th of them, the first solve cold, so a stretch of slow steps can be compared alone) and prints, per step, the
solve's wall time, IPOPT iterations and status, and where the time went (IPOPT's own linear algebra
against function evaluations, from ``nlpsol.stats()``); then median and p90 of the solve time, the
iterations, and the status counts. ``--check K`` re-solves every K-th step cold with tol 1e-8 from
the same state and prints the objective's and the first step's inputs' differences. ``--options``
(JSON) adds IPOPT options to the warm-started solver, ``--duals on|off`` switches the primal-dual
warm start, ``--resimulate on|off`` the simulation of its states from the new state; without them
the benchmark measures ``CentralizedProblem`` as it is.
"""

from __future__ import annotations

import argparse
import collections
import json
import time

import numpy as np
from provenance import smoke_scenario, write_results

from dmpc.coordinator.closed_loop import CentralizedStrategy
from dmpc.coordinator.centralized import CentralizedProblem
from dmpc.model.physics import BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.plant.simulator import BuildingSimulator
from dmpc.scenarios.schema import load_scenario

FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l", "nlp_grad")


def timings(stats: dict, wall_s: float) -> tuple[float, float]:
    """(wall time in function evaluations, wall time in the rest of IPOPT: mostly the linear solver)."""
    evaluations = sum(float(stats.get(f"t_wall_{name}", 0.0)) for name in FUNCTIONS)
    return evaluations, wall_s - evaluations


def cold_tight(physics: BuildingPhysics, state, window, tol: float = 1e-8):
    problem = CentralizedProblem(physics)
    base = problem.solver_options

    def tight(warm: bool) -> dict:
        opts = base(warm)
        opts["ipopt.tol"] = tol
        opts.pop("ipopt.acceptable_tol", None)
        return opts

    problem.solver_options = tight
    p = problem.parameters(state, window)
    return problem.solve(p, problem.cold_guess(state, window))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="six_rooms")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--replay", help="states recorded by --save-states: solve from these instead of simulating")
    parser.add_argument("--start", type=int, default=0, help="with --replay: the first recorded step to solve (cold), the others warm-started")
    parser.add_argument("--save-states", help="write the states the closed loop met (npz)")
    parser.add_argument("--options", default=None, help="JSON: IPOPT options added to the warm-started solver")
    parser.add_argument("--cold-options", default=None, help="JSON: IPOPT options added to the cold solver")
    parser.add_argument("--duals", choices=("on", "off"), default=None, help="primal-dual warm start on or off (default: as configured)")
    parser.add_argument(
        "--resimulate", choices=("on", "off"), default=None, help="warm start: states simulated from the new state, or the shift alone (default: as configured)"
    )
    parser.add_argument("--check", type=int, default=0, help="every K-th step, compare with a cold tol-1e-8 solve from the same state")
    parser.add_argument("--smoke", action="store_true", help="seconds: an 8-interval horizon, 3 steps, a cold check of step 0")
    parser.add_argument("--out", "--json", dest="out", default=None, help="write the results here (default: benchmarks/results/centralized.json)")
    parser.add_argument("--quiet", action="store_true", help="no per-step lines")
    args = parser.parse_args()

    scenario = load_scenario(args.scenario)
    if args.smoke:
        scenario, args.steps, args.check = smoke_scenario(scenario), 3, args.check or 3
    physics = BuildingPhysics(scenario)
    replay = np.load(args.replay) if args.replay else None
    start = args.start if replay is not None else 0
    steps = args.steps if replay is None else min(args.steps, len(replay["states"]) - start)
    disturbances = disturbances_for(scenario, start + steps + scenario.horizon_steps)
    strategy = CentralizedStrategy(physics)
    problem = strategy.problem
    extra = json.loads(args.options) if args.options else {}
    cold_extra = json.loads(args.cold_options) if args.cold_options else {}
    if args.duals is not None:
        problem.policy.warm_start_duals = args.duals == "on"
    if args.resimulate is not None:
        problem.policy.resimulate = args.resimulate == "on"
    if extra or cold_extra:
        base = problem.solver_options
        duals = problem.policy.warm_start_duals
        problem.solver_options = lambda warm: {**base(warm), **(extra if warm or not duals else {}), **(cold_extra if not warm else {})}
    solutions = []
    solve = problem.solve

    def keep(*a, **k):
        solutions.append(solve(*a, **k))
        return solutions[-1]

    problem.solve = keep
    attempt_stats = []
    run = problem._run

    def run_and_keep(solver, solver_args):
        res, stats, attempt_s = run(solver, solver_args)
        attempt_stats.append((stats, attempt_s))
        return res, stats, attempt_s

    problem._run = run_and_keep
    simulator = BuildingSimulator(physics, scenario.sampling_s)
    state = simulator.initial_state
    states, rows = [], []
    started_all = time.perf_counter()
    for step in range(start, start + steps):
        if replay is not None:
            state = replay["states"][step]
        states.append(np.array(state))
        cpu_started = time.process_time()
        attempt_stats.clear()
        report = strategy.decide(step, state, disturbances)
        row = dict(report.iteration_rows[-1])
        row["cpu_s"] = time.process_time() - cpu_started
        row["attempts"] = [f"{stats.get('return_status')} ({stats.get('iter_count')} it, {attempt_s:.1f} s)" for stats, attempt_s in attempt_stats]
        evaluations = sum(timings(stats, attempt_s)[0] for stats, attempt_s in attempt_stats)
        linear_algebra = row["solve_s"] - evaluations
        row.update(evaluation_s=evaluations, ipopt_s=linear_algebra, objective=np.nan)
        hour = (8 + step * scenario.sampling_s / 3600.0) % 24
        if args.check and step % args.check == 0 and row["success"]:
            window = disturbances.window(step, scenario.horizon_steps)
            fast = solutions[-1]
            reference = cold_tight(physics, state, window)
            du = float(np.max(np.abs(fast.inputs[0] - reference.inputs[0]) / problem.input_scales))
            row.update(objective=fast.objective, check_objective=reference.objective, check_status=reference.status, check_du_scaled=du)
        rows.append(row)
        if not args.quiet:
            extra_text = ""
            if "check_objective" in row:
                extra_text = (
                    f"  check: cold tol 1e-8 f={row['check_objective']:.6f} ({row['check_status']}), this f={row['objective']:.6f}, "
                    f"first inputs max |du|/scale {row['check_du_scaled']:.1e}"
                )
            print(
                f"step {step:3d} {hour:5.2f} h  {row['solve_s']:6.2f} s (cpu {row['cpu_s']:6.2f} s)  {row['ipopt_iterations']:4d} it  "
                f"eval {row['evaluation_s']:5.2f} s ipopt {row['ipopt_s']:5.2f} s  {' -> '.join(row['attempts'])}{extra_text}",
                flush=True,
            )
        if replay is None:
            outcome = simulator.step_through(state, report.inputs, disturbances, step)
            state = outcome.state
    wall = time.perf_counter() - started_all
    solve = np.array([r["solve_s"] for r in rows])
    cpu = np.array([r["cpu_s"] for r in rows])
    iters = np.array([r["ipopt_iterations"] for r in rows])
    statuses = collections.Counter(r["status"] for r in rows)
    ev = np.array([r["evaluation_s"] for r in rows])
    ip = np.array([r["ipopt_s"] for r in rows])
    print(f"scenario {scenario.name}: {steps} steps, {problem.n_w} variables, {problem.n_g} constraints, wall {wall:.0f} s")
    print(f"solve time per step: median {np.median(solve):.2f} s, p90 {np.percentile(solve, 90):.2f} s, mean {solve.mean():.2f} s, max {solve.max():.2f} s")
    print(f"process (CPU) time per step: median {np.median(cpu):.2f} s, p90 {np.percentile(cpu, 90):.2f} s (all threads; less sensitive to other load)")
    print(f"IPOPT iterations per step: median {np.median(iters):.0f}, p90 {np.percentile(iters, 90):.0f}, mean {iters.mean():.1f}, max {iters.max()}")
    print(f"IPOPT iterations in all: {iters.sum()}")
    per_iteration = 1000 * (ev.sum() + ip.sum()) / max(iters.sum(), 1)
    print(f"wall time: evaluations {ev.sum():.1f} s, IPOPT + linear solver {ip.sum():.1f} s; per iteration {per_iteration:.0f} ms")
    print(f"status: {dict(statuses)}; steps whose primal-dual warm start fell back: {sum(len(r['attempts']) > 1 for r in rows)}")
    if args.save_states:
        np.savez(args.save_states, states=np.array(states))
    summary = {
        "scenario": scenario.name,
        "steps": steps,
        "start": start,
        "replayed": args.replay is not None,
        "variables": problem.n_w,
        "constraints": problem.n_g,
        "wall_s": wall,
        "solve_s_median": float(np.median(solve)),
        "solve_s_p90": float(np.percentile(solve, 90)),
        "cpu_s_median": float(np.median(cpu)),
        "cpu_s_p90": float(np.percentile(cpu, 90)),
        "ipopt_iterations_median": float(np.median(iters)),
        "ipopt_iterations_p90": float(np.percentile(iters, 90)),
        "ipopt_iterations_max": int(iters.max()),
        "ipopt_iterations_total": int(iters.sum()),
        "statuses": dict(statuses),
        "warm_start_fallbacks": sum(len(r["attempts"]) > 1 for r in rows),
    }
    write_results("centralized", {"summary": summary, "options": extra, "duals": problem.policy.warm_start_duals, "rows": rows}, args.smoke, args.out)


if __name__ == "__main__":
    main()
