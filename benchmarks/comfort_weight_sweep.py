"""The comfort penalty's linear weight against energy and discomfort: a sweep that prints a table,
not a test.

    python benchmarks/comfort_weight_sweep.py six_rooms --days 5 --weights 0 1 3 10 30 --jobs 2
    python benchmarks/comfort_weight_sweep.py --smoke       # seconds: weights 0 and 10, an 8-interval horizon, 2 steps

Results: benchmarks/results/comfort_weight_sweep.json, stamped (benchmarks/provenance.py).

Each weight is one closed-loop run of ``--strategy`` (default distributed, in one process) with
``costs.discomfort_linear_weight`` set to it, the rest of the scenario as it is; runs go side by
side, one process and core each.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import time
from pathlib import Path

from provenance import smoke_scenario, write_results

from dmpc.api import run
from dmpc.scenarios.schema import load_scenario, scenario_from_dict


def one_run(scenario_data: dict, source_dir: str, strategy: str, weight: float, days: float) -> dict:
    data = {**scenario_data, "costs": {**scenario_data["costs"], "discomfort_linear_weight": weight}}
    scenario = scenario_from_dict(data, source=f"linear weight {weight:g}", source_dir=source_dir)
    started = time.perf_counter()
    k = run(scenario, strategy, days).kpis
    return {
        "discomfort_linear_weight": weight,
        "energy_kJ": k["energy_kJ"],
        "discomfort_Kh": k["discomfort_Kh"],
        "closed_loop_cost": k["closed_loop_cost"],
        "cca_heat_share": k["cca_heat_share"],
        "solver_failures": k["solver_failures"],
        "wall_s": time.perf_counter() - started,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", nargs="?", default=None)
    parser.add_argument("--days", type=float, default=5.0)
    parser.add_argument("--weights", type=float, nargs="+", default=[0.0, 1.0, 3.0, 10.0, 30.0])
    parser.add_argument("--strategy", default="distributed")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--smoke", action="store_true", help="seconds: weights 0 and 10, an 8-interval horizon, 2 steps, one job")
    parser.add_argument("--out", default=None, help="write the results here (default: benchmarks/results/comfort_weight_sweep.json)")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    if args.smoke:
        scenario, args.weights, args.jobs = smoke_scenario(scenario), [0.0, 10.0], 1
        args.days = 2 * scenario.sampling_s / 86400.0
    data = scenario.model_dump(mode="json")
    data["weather"]["file"] = str(scenario.resolve_weather_file())
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=args.jobs, mp_context=context) as pool:
        futures = [pool.submit(one_run, data, str(Path.cwd()), args.strategy, w, args.days) for w in args.weights]
        rows = [f.result() for f in futures]
    print(f"{scenario.name}, {args.strategy}, {args.days:g} days, quadratic weight {scenario.costs.discomfort_weight:g} per K2 per interval")
    print("| linear weight per K h | energy kJ | discomfort K h | closed-loop cost | CCA share of heat | solver failures | wall s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        share = "-" if r["cca_heat_share"] is None else f"{r['cca_heat_share']:.0%}"
        print(
            f"| {r['discomfort_linear_weight']:g} | {r['energy_kJ']:,.0f} | {r['discomfort_Kh']:.2f} | {r['closed_loop_cost']:.2f} | "
            f"{share} | {r['solver_failures']} | {r['wall_s']:.0f} |"
        )
    settings = {"scenario": scenario.name, "strategy": args.strategy, "days": args.days, "discomfort_weight": scenario.costs.discomfort_weight}
    write_results("comfort_weight_sweep", {"settings": settings, "rows": rows}, args.smoke, args.out)


if __name__ == "__main__":
    main()
