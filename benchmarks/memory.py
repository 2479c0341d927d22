"""Benchmark: what a zone process's resident memory is made of, stage by stage (a script, not a test).

    python benchmarks/memory.py                    # room3 of six_rooms: stages, then a real 3-step run
    python benchmarks/memory.py --zone room1 --solves 12 --run-steps 0
    python benchmarks/memory.py --run-steps 3 --zones-per-process 6   # the real run's six zones in one zone host
    python benchmarks/memory.py --smoke            # seconds: an 8-interval horizon, 3 warm solves, a 1-step run

Results: benchmarks/results/memory.json, stamped (benchmarks/provenance.py).

Stages. A child process (``python -P``, as ``dmpc run`` starts a zone) goes through a zone's
start-up one stage at a time and prints, after each, its peak resident set (VmHWM of
/proc/self/status), its resident set now (VmRSS), its threads and the time since it started:

1. ``interpreter``: Python alone, before any import.
2. ``imports``: numpy, msgpack, pydantic, casadi, zenoh and the zone agent's modules (never pvlib,
   pandas or scipy: the child says so if one came in).
3. ``scenario``: the scenario file loaded and validated.
4. ``model``: the building physics and the zone's collocation NLP as CasADi SX expressions.
5. ``solvers``: the IPOPT solvers built (``build_solvers``: the exact-Hessian, Jacobian and gradient
   functions, the cold and the warm-started solver).
6. ``first solve``: the cold solve of step 0 (IPOPT's and the linear solver's workspace).
7. ``warm solves``: ``--solves`` more, three per MPC step as a zone runs them: one step on
   (shifted warm start), then two ADMM-like re-solves with the consensus target moved (step 0:
   the cold solve and two re-solves).
8. ``bus``: the Zenoh session opened (a peer, multicast off) with the zone's subscribers, liveliness
   subscribers and token declared.

The forecasts come from the plant's own code in this (parent) process, over the wire format: the
child decodes them as a zone does, so pvlib and pandas never enter it. The child's solve CPU times
and IPOPT iterations are printed too, so a cut that costs solve time (or changes a solve) shows.
RssAnon is the process's own memory; RssFile its mapped files, mostly the shared libraries' code
(casadi, zenoh, numpy), which the processes of one machine share.

Real run (``--run-steps``, 0 for none): ``dmpc run``'s own launcher runs the scenario for a few
steps with real solves, a process per zone or (``--zones-per-process K``) zone hosts of at most K
zones; every zone process logs, at exit, its peak resident set, and each zone how long after the
process's start its solvers were built and it registered with the coordinator. The script prints,
from the run's logs, each zone process's peak and its peak over the zones it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGE_PREFIX = "stage "
ADMM_ITERATIONS = 3
"""Warm solves per MPC step in the stage child: the first after a shift, two after a moved consensus target."""
CHILD_FLAG = "--child"


def _status_MB() -> dict:
    """VmHWM, VmRSS, RssAnon, RssFile (MB) and Threads of this process, from /proc/self/status."""
    fields = {}
    with open("/proc/self/status") as status:
        for line in status:
            name, _, value = line.partition(":")
            if name in ("VmHWM", "VmRSS", "RssAnon", "RssFile"):
                fields[name] = int(value.split()[0]) / 1024
            elif name == "Threads":
                fields[name] = int(value)
    return fields


def child(forecast_file: Path, scenario_path: str, zone_id: str, solves: int) -> None:
    """The stages in this (fresh) process; one ``stage {json}`` line after each."""
    started = time.perf_counter()

    def stage(name: str, **more) -> None:
        print(STAGE_PREFIX + json.dumps({"stage": name, "elapsed_s": time.perf_counter() - started, **_status_MB(), **more}), flush=True)

    stage("interpreter")
    import numpy as np

    import casadi  # noqa: F401
    import msgpack
    import pydantic  # noqa: F401
    import zenoh  # noqa: F401
    from contextlib import ExitStack

    from dmpc.agents.forecast import ForecastWindow
    from dmpc.agents.process import ZoneAgent  # noqa: F401  (the zone's whole import set)
    from dmpc.agents.zone import ZoneController
    from dmpc.bus import open_session, zenoh_config
    from dmpc.messages import BusKeys, decode, new_incarnation
    from dmpc.messages.roles import zone_role
    from dmpc.model.physics import BuildingPhysics
    from dmpc.runtime import Inbox, declare_listeners, declare_tokens
    from dmpc.scenarios.schema import load_scenario

    unwanted = sorted(m for m in ("pvlib", "pandas", "scipy", "matplotlib") if m in sys.modules)
    stage("imports", unwanted=unwanted)

    scenario = load_scenario(scenario_path)
    stage("scenario")

    physics = BuildingPhysics(scenario)
    controller = ZoneController(physics, zone_id)
    stage("model", variables=controller.problem.n_w, constraints=controller.problem.n_g)

    build_started = time.perf_counter()
    controller.problem.build_solvers()
    stage("solvers", build_s=time.perf_counter() - build_started)

    payloads = msgpack.unpackb(forecast_file.read_bytes())
    windows = [ForecastWindow.from_forecast(scenario, zone_id, decode(p, expected_kind="plant_forecast")) for p in payloads]
    N, degree = scenario.horizon_steps, scenario.collocation_points
    neighbours = controller.neighbours
    neighbour_air = np.stack([np.full((N, degree), scenario.room(nb).initial_temperature_K) for nb in neighbours], axis=2) if neighbours else None
    state = physics.initial_state(controller.problem.model.nodes)
    z, dual, rho = np.zeros(N), np.zeros(N), scenario.admm.rho
    cpu_started = time.process_time()
    outcome = controller.solve(0, state, windows[0], neighbour_air, z, dual, rho)
    stage("first solve", cpu_s=time.process_time() - cpu_started, iterations=outcome.ipopt_iterations, status=outcome.status)

    cpu_s, iterations, statuses = [], [], set()
    for k in range(solves):
        step, iteration = divmod(k + 1, ADMM_ITERATIONS)  # step 0's first iteration was the cold solve
        if iteration == 0:  # a new MPC step: from the plan's first state, warm-started from the shifted solution
            controller.begin_step()
            state = outcome.solution.states_K[0]
        cpu_started = time.process_time()
        outcome = controller.solve(step, state, windows[step], neighbour_air, z, dual, rho)
        cpu_s.append(time.process_time() - cpu_started)
        iterations.append(outcome.ipopt_iterations)
        statuses.add(outcome.status)
        # what the coordinator sends back (Eq. 10, 11 with one zone on its circuit's average)
        z = 0.5 * (z + outcome.cca_local)
        dual = dual + rho * (outcome.cca_local - z)
    figures = (
        {"cpu_s_median": statistics.median(cpu_s), "cpu_s_total": sum(cpu_s), "ipopt_iterations": iterations, "statuses": sorted(statuses)} if cpu_s else {}
    )
    stage("warm solves", solves=solves, **figures)

    keys = BusKeys(f"dmpc/memory-benchmark/{new_incarnation()}")
    incarnation = new_incarnation()
    role = zone_role(keys, zone_id, neighbours, incarnation)
    inbox = Inbox(keys)
    with open_session(zenoh_config("peer", multicast=False)) as session, ExitStack() as stack:
        declare_listeners(stack, session, role, inbox)
        declare_tokens(stack, session, role)
        stage("bus")


def forecasts(scenario_path: str, zone_id: str, steps: int) -> bytes:
    """The plant's forecasts for ``zone_id``, steps 0..steps-1, as a msgpack list of wire payloads."""
    import msgpack

    from dmpc.messages import PLANT_SENDER, PlantForecast, encode, new_incarnation
    from dmpc.plant.disturbances import disturbances_for
    from dmpc.plant.process import forecast_series
    from dmpc.scenarios.schema import load_scenario

    scenario = load_scenario(scenario_path)
    disturbances = disturbances_for(scenario, steps + scenario.horizon_steps)
    incarnation = new_incarnation()
    return msgpack.packb(
        [
            encode(
                PlantForecast(
                    sender=PLANT_SENDER,
                    incarnation=incarnation,
                    step=step,
                    iteration=0,
                    zone_id=zone_id,
                    start_time_s=step * scenario.sampling_s,
                    sampling_s=scenario.sampling_s,
                    series=forecast_series(scenario, disturbances, zone_id, step),
                )
            )
            for step in range(steps)
        ]
    )


ZONE_READY_LINE = re.compile(r"(?P<zone>\S+): solvers built (?P<built>[\d.]+) s after its start, registered (?P<registered>[\d.]+) s after its start")
PROCESS_EXIT_LINE = re.compile(r"(?P<zones>\S+): peak resident memory (?P<peak>[\d.]+) MB, (?P<count>\d+) zone\(s\) in this process")


def real_run(scenario_path: str, steps: int, out: Path, zones_per_process: int = 1) -> list[dict]:
    """A distributed run of ``steps`` steps through dmpc run's launcher; one row per zone process,
    from its log: its zones' start-up lines and its exit line."""
    from dmpc.launcher import run_distributed
    from dmpc.scenarios.schema import load_scenario

    run_distributed(load_scenario(scenario_path), steps, out, plots=False, zones_per_process=zones_per_process)
    rows = []
    for log_file in sorted((out / "logs").glob("zone-*.log")):
        text = log_file.read_text(errors="replace")
        ready, ended = list(ZONE_READY_LINE.finditer(text)), PROCESS_EXIT_LINE.search(text)
        if not ready or ended is None:
            raise RuntimeError(f"{log_file}: no 'solvers built' or 'peak resident memory' line (did the zone process end normally?)")
        rows.append(
            {
                "zones": ended["zones"].split(","),
                "peak_MB": float(ended["peak"]),
                "MB_per_zone": float(ended["peak"]) / int(ended["count"]),
                "built_after_s": {m["zone"]: float(m["built"]) for m in ready},
                "registered_after_s": {m["zone"]: float(m["registered"]) for m in ready},
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", nargs="?", default="six_rooms")
    parser.add_argument("--zone", default="room3")
    parser.add_argument("--solves", type=int, default=12, help="warm solves after the first, three per MPC step (default 12)")
    parser.add_argument("--run-steps", type=int, default=3, help="steps of the real run (0: none; default 3)")
    parser.add_argument("--zones-per-process", type=int, default=1, metavar="K", help="the real run's zone agents per process (default 1)")
    parser.add_argument("--smoke", action="store_true", help="seconds: an 8-interval horizon, 3 warm solves, a 1-step run")
    parser.add_argument("--out", default=None, help="write the figures here (default: benchmarks/results/memory.json)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        if args.smoke:
            from provenance import smoke_scenario_file

            args.scenario, args.solves, args.run_steps = smoke_scenario_file(args.scenario, Path(tmp)), 3, 1
        forecast_file = Path(tmp) / "forecasts.msgpack"
        forecast_file.write_bytes(forecasts(args.scenario, args.zone, (args.solves + 1) // ADMM_ITERATIONS + 1))
        command = [sys.executable, "-P", str(Path(__file__).resolve()), CHILD_FLAG, str(forecast_file), args.scenario, args.zone, str(args.solves)]
        result = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        if result.returncode != 0:
            sys.exit(f"stage child failed ({result.returncode}):\n{result.stderr[-4000:]}")
        stages = [json.loads(line[len(STAGE_PREFIX) :]) for line in result.stdout.splitlines() if line.startswith(STAGE_PREFIX)]
        print(f"zone {args.zone} of {args.scenario}, stage by stage (peak = VmHWM, MB):")
        print(f"  {'stage':12s} {'peak':>7s} {'+peak':>7s} {'rss':>7s} {'anon':>7s} {'file':>7s} {'threads':>7s} {'at':>7s}  notes")
        previous = 0.0
        for s in stages:
            notes = {
                k: round(v, 3) if isinstance(v, float) else v
                for k, v in s.items()
                if k not in ("stage", "elapsed_s", "VmHWM", "VmRSS", "RssAnon", "RssFile", "Threads")
            }
            print(
                f"  {s['stage']:12s} {s['VmHWM']:7.1f} {s['VmHWM'] - previous:+7.1f} {s['VmRSS']:7.1f} {s['RssAnon']:7.1f} {s['RssFile']:7.1f}"
                f" {s['Threads']:7d} {s['elapsed_s']:6.2f}s  {json.dumps(notes) if notes else ''}"
            )
            previous = s["VmHWM"]
        processes = []
        if args.run_steps > 0:
            processes = real_run(args.scenario, args.run_steps, Path(tmp) / "run", args.zones_per_process)
            print(f"real run, {args.run_steps} steps, every zone process (dmpc run's launcher, at most {args.zones_per_process} zone(s) a process):")
            for p in processes:
                print(f"  {','.join(p['zones'])}: peak {p['peak_MB']:6.1f} MB, {p['MB_per_zone']:6.1f} MB a zone")
                for zone, built in p["built_after_s"].items():
                    print(f"    {zone:10s} after the process's start: solvers built {built:5.2f} s, registered {p['registered_after_s'][zone]:5.2f} s")
    from provenance import write_results

    write_results("memory", {"scenario": Path(args.scenario).stem, "zone": args.zone, "stages": stages, "run_processes": processes}, args.smoke, args.out)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == CHILD_FLAG:
        child(Path(sys.argv[2]), sys.argv[3], sys.argv[4], int(sys.argv[5]))
    else:
        main()
