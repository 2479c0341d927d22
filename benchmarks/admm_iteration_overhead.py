"""Benchmark: the framework's own time per ADMM iteration, with the solves taken out (a script, not a test).

    python benchmarks/admm_iteration_overhead.py              # six zones, 20 steps of 7 iterations each
    python benchmarks/admm_iteration_overhead.py --agents 2   # two zones (the other rooms under the fallback controller)
    python benchmarks/admm_iteration_overhead.py --zones-per-process 3   # the six zones in two zone hosts
    python benchmarks/admm_iteration_overhead.py --smoke      # seconds: two zones, an 8-interval horizon, 3 steps

Results: benchmarks/results/admm_iteration_overhead.json, stamped (benchmarks/provenance.py).

``benchmarks/solve_and_run_times.py`` measures the overhead of real runs: an iteration's wall time minus its
slowest solve. With six zones on two cores that figure also holds the time a zone waits for a core
while the others solve. Here each zone agent answers from its first real solution: every later solve
returns it again (solve time 0) through the unchanged agent, bus and coordinator. The ADMM
thresholds are set unreachably small, so every step runs all K = 7 iterations. What is left of an
iteration is the framework: publish, route, decode, the coordinator's Eq. 10-13 and Eq. 1, encode,
publish back.

The zones are patched by a ``sitecustomize`` module put on the children's PYTHONPATH; the
coordinator, in this process, is not patched.

It also prints the CPU time each process spends per iteration from the end of step 0 to the end
of the run (every thread: Zenoh's, zenoh-python's callback threads, the inbox, the agent, and each
step's own work shared out over its iterations): each zone process's (a zone host's: all its agents'), and this process's (the
coordinator with its recorder and the launcher's threads). Where the processes outnumber the
cores, that CPU, not waiting, is what an iteration's time is made of.

And it splits each iteration's wall time along the path of its messages, read from the run's record
(every process runs on this machine, so their ``time.time()`` clocks agree): from the coordinator
building its iteration message (its ``sent_at``) to a zone building its CCA copy for the next
iteration (the zone's ``sent_at``: routing, decode, hand-off to the agent's thread, its neighbours'
trajectories, the answer built), from there to the recorder's receipt in the coordinator's process
(encode, publish, routing, the callback), and from the last zone's receipt to the coordinator's
next iteration message (the coordinator's decodes, Eq. 10-13 and Eq. 1, the message built).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import textwrap
import time
from pathlib import Path

import pandas as pd

from provenance import smoke_scenario, write_results

from dmpc.launcher import run_distributed
from dmpc.messages import CoordinatorIteration, ZoneCca
from dmpc.records.record import read_record
from dmpc.scenarios.schema import load_scenario, scenario_from_dict

INSTANT_SOLVES = textwrap.dedent('''
    """Zone agents of benchmarks/admm_iteration_overhead.py: every solve after the first returns the first's outcome."""
    import dataclasses
    import sys

    if "zone" in sys.argv:
        from dmpc.agents.zone import ZoneController

        real_solve = ZoneController.solve
        first = {}

        def solve_once(self, *args, **kwargs):
            if self.room_id not in first:
                first[self.room_id] = real_solve(self, *args, **kwargs)
                return first[self.room_id]
            return dataclasses.replace(first[self.room_id], solve_s=0.0)

        ZoneController.solve = solve_once

        import os
        import time

        from dmpc.agents.process import ZoneAgent

        real_run_step = ZoneAgent.run_step
        cpu_at_step_1 = []

        def run_step(self):
            if not cpu_at_step_1 and self.step_start.step >= 1:
                cpu_at_step_1.append(time.process_time())
            real_run_step(self)
            if cpu_at_step_1:  # after every step: the launcher stops the zones with SIGTERM, no atexit
                with open(os.path.join(os.environ["OVERHEAD_CPU_DIR"], f"zone-{os.getpid()}.txt"), "w") as f:
                    f.write(repr(time.process_time() - cpu_at_step_1[0]))

        ZoneAgent.run_step = run_step
''')


def message_path_ms(record) -> dict[str, float]:
    """Medians, over the iterations k >= 2 of steps >= 1, of the legs of an iteration's message path (ms)."""
    iteration_sent: dict[tuple[int, int], float] = {}
    answers: dict[tuple[int, int], list[tuple[float, float]]] = {}  # (step, k) -> (zone's sent_at, recorder's receipt)
    for recorded in record.recorded_messages:
        message = recorded.message
        if isinstance(message, CoordinatorIteration):
            iteration_sent[(message.step, message.iteration)] = message.sent_at
        elif isinstance(message, ZoneCca):
            answers.setdefault((message.step, message.iteration), []).append((message.sent_at, recorded.t))
    legs: dict[str, list[float]] = {"coordinator message built -> zone answer built (median zone)": [], "zone answer built -> recorded (median zone)": []}
    legs["last answer recorded -> next coordinator message built"] = []
    legs["coordinator message built -> last answer recorded"] = []
    for (step, k), sent in iteration_sent.items():
        if step < 1 or k < 1 or (step, k + 1) not in answers:
            continue
        built = [zone_sent for zone_sent, _ in answers[(step, k + 1)]]
        received = [receipt for _, receipt in answers[(step, k + 1)]]
        legs["coordinator message built -> zone answer built (median zone)"].append(statistics.median(built) - sent)
        legs["zone answer built -> recorded (median zone)"].append(statistics.median(r - b for b, r in answers[(step, k + 1)]))
        legs["coordinator message built -> last answer recorded"].append(max(received) - sent)
        if (step, k + 1) in iteration_sent:
            legs["last answer recorded -> next coordinator message built"].append(iteration_sent[(step, k + 1)] - max(received))
    return {name: 1000 * statistics.median(values) for name, values in legs.items() if values}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", nargs="?", default=None)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--agents", type=int, default=None, help="only the first N rooms get an agent (default: every room)")
    parser.add_argument("--zones-per-process", type=int, default=1, help="zone agents per process (dmpc run --zones-per-process; default 1)")
    parser.add_argument("--smoke", action="store_true", help="seconds: two zones, an 8-interval horizon, 3 steps")
    parser.add_argument("--out", default=None, help="write the results here (default: benchmarks/results/admm_iteration_overhead.json)")
    parser.add_argument("--run-dir", default=None, help="keep the run directory here (default: a temporary one, deleted)")
    args = parser.parse_args()
    base = load_scenario(args.scenario)
    if args.smoke:
        base, args.steps = smoke_scenario(base), 3
        args.agents = 2 if args.agents is None else args.agents
    data = base.model_dump(mode="json")
    data["weather"]["file"] = str(base.resolve_weather_file())
    data["admm"].update(primal_threshold=1e-12, dual_threshold=1e-12, nash_threshold=1e-12)
    if args.agents is not None:
        data["mpc_rooms"] = base.room_ids[: args.agents]
    scenario = scenario_from_dict(data, source="overhead benchmark")
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "sitecustomize.py").write_text(INSTANT_SOLVES)
        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (tmp, os.environ.get("PYTHONPATH")) if p)
        os.environ["OVERHEAD_CPU_DIR"] = tmp
        cpu_after_step_0: list[float] = []

        def progress(step: int, steps: int, report) -> None:
            if step == 0:
                cpu_after_step_0.append(time.process_time())

        run_dir = Path(args.run_dir) if args.run_dir else Path(tmp) / "run"
        kpis = run_distributed(scenario, args.steps, run_dir, progress=progress, plots=False, zones_per_process=args.zones_per_process)
        coordinator_cpu_s = time.process_time() - cpu_after_step_0[0]
        zone_cpu_s = [float(path.read_text()) for path in Path(tmp).glob("zone-*.txt")]
        iterations = pd.read_csv(run_dir / "iterations.csv")
        path_ms = message_path_ms(read_record(run_dir))
    per_iteration = iterations.groupby(["step", "iteration"]).agg(wall=("iteration_wall_s", "first"), solve=("solve_s", "max")).reset_index()
    per_iteration = per_iteration[per_iteration["step"] >= 1]  # step 0: the real cold solves
    overhead_ms = (per_iteration["wall"] - per_iteration["solve"]) * 1000
    first = overhead_ms[per_iteration["iteration"] == 1]
    later = overhead_ms[per_iteration["iteration"] > 1]

    def figures(values: pd.Series) -> dict:
        ordered = sorted(values)
        return {"count": len(ordered), "median_ms": statistics.median(ordered), "p90_ms": ordered[int(0.9 * (len(ordered) - 1))], "max_ms": ordered[-1]}

    result = {
        "zones": len(scenario.agent_rooms),
        "zones_per_process": args.zones_per_process,
        "steps": args.steps,
        "iterations_mean": kpis["iterations_mean"],
        "iteration_1": figures(first),
        "iterations_2_on": figures(later),
        "all": figures(overhead_ms),
    }
    counted = len(per_iteration)  # the iterations of steps 1 on
    result["cpu_ms_per_iteration"] = {
        "coordinator_process": coordinator_cpu_s / counted * 1000,
        "zone_processes": sorted(cpu / counted * 1000 for cpu in zone_cpu_s),
    }
    print(f"framework overhead per ADMM iteration, {result['zones']} zones, solves taken out, steps 1-{args.steps - 1}:")
    for name in ("iteration_1", "iterations_2_on", "all"):
        f = result[name]
        print(f"  {name:16s} n={f['count']:4d}  median {f['median_ms']:.2f} ms  p90 {f['p90_ms']:.2f} ms  max {f['max_ms']:.2f} ms")
    cpu = result["cpu_ms_per_iteration"]
    zones_cpu = cpu["zone_processes"]
    print(f"  CPU per iteration: coordinator process {cpu['coordinator_process']:.2f} ms", end="")
    print(f", zone processes {zones_cpu[0]:.2f}-{zones_cpu[-1]:.2f} ms (median {statistics.median(zones_cpu):.2f})" if zones_cpu else "")
    result["message_path_ms"] = path_ms
    print("  where an iteration's time goes (medians over iterations 2 on of steps 1 on, ms):")
    for name, value in path_ms.items():
        print(f"    {name:58s} {value:.2f}")
    write_results("admm_iteration_overhead", result, args.smoke, args.out)


if __name__ == "__main__":
    main()
