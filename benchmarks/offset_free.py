"""Closed-loop table of MPC on buildings that are not its model (prints figures; a script, not a test).

    .venv/bin/python benchmarks/offset_free.py                 # five days, three plants, three MPC strategies and the baseline
    .venv/bin/python benchmarks/offset_free.py --days 1 --jobs 2
    .venv/bin/python benchmarks/offset_free.py --smoke         # a minute: one plant, five steps, distributed and the baseline

Three plants for six_rooms' controllers: their own model, the stated mismatch
(scenarios/examples/six_rooms_mismatch.toml) and a heavier, leakier building
(scenarios/examples/six_rooms_heavy_leaky.toml). On each, every MPC strategy runs with no
disturbance model, with the offset-free estimator, and (on the two mismatched plants) on models
identified by ``dmpc identify`` from ``--excite-days`` of ``dmpc excite`` on that plant, with the
offset-free estimator; the rule-based baseline runs once per plant. It prints each row's energy,
discomfort, closed-loop cost and solver failures, and writes them to
``benchmarks/results/offset_free.json``, stamped (benchmarks/provenance.py). ``--work`` keeps the
scenario files, the excitation data, the identification reports and every run directory; a second
run with the same ``--work`` reuses the fits it finds there.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import tempfile
import time
from pathlib import Path

from provenance import code_version, write_results

from dmpc.scenarios.schema import SCENARIO_DIR

PLANTS = {
    "own_model": SCENARIO_DIR / "six_rooms.toml",
    "stated_mismatch": SCENARIO_DIR / "examples" / "six_rooms_mismatch.toml",
    "heavy_leaky": SCENARIO_DIR / "examples" / "six_rooms_heavy_leaky.toml",
}
"""The plants, each a scenario file whose controllers keep six_rooms' model."""
MPC_STRATEGIES = ("centralized", "distributed", "decentralized")
RUN_ORDER = ("distributed", "rule-based", "centralized", "decentralized")
KPI_KEYS = ("energy_kJ", "discomfort_Kh", "closed_loop_cost", "solver_failures", "iterations_mean", "computation_s", "consensus_mae")


def variant_file(work: Path, label: str, base: Path, disturbance_model: str, horizon_steps: int | None = None) -> Path:
    """A scenario that extends ``base`` with the estimator's disturbance model stated (and a shorter horizon, for a smoke run)."""
    path = work / f"{label}.toml"
    horizon = f"horizon_steps = {horizon_steps}\n" if horizon_steps else ""
    path.write_text(f'extends = "{base.resolve()}"\n{horizon}\n[estimator]\ndisturbance_model = "{disturbance_model}"\n', encoding="utf-8")
    return path


def identified_file(work: Path, plant: str, base: Path, excite_days: float, rooms: list[str] | None) -> tuple[Path, dict]:
    """Excite ``base``'s plant, identify its rooms from the data; return the fitted scenario and a summary of the fit."""
    from dmpc.identify import identify
    from dmpc.identify.excite import write_experiment
    from dmpc.scenarios.schema import load_scenario

    fitted, report = work / f"{plant}_identified.toml", work / f"{plant}_identify.json"
    if fitted.exists() and report.exists():  # a --work directory of an earlier run: its fit, made from the same plant
        print(f"{plant}: the fit in {fitted} reused", flush=True)
        rooms = json.loads(report.read_text())["rooms"]
        errors = {room: {k: None if v is None else round(v, 4) for k, v in fit["prediction_24h_rmse_K"].items()} for room, fit in rooms.items()}
        return fitted, {"excite_days": excite_days, "wall_s": None, "reused": True, "prediction_24h_rmse_K": errors}
    started = time.perf_counter()
    data = write_experiment(load_scenario(base), excite_days, work / f"{plant}_excite.csv", command=f"dmpc excite {base} --days {excite_days:g}")
    result = identify(base, data, out=fitted, report=report, rooms=rooms)
    print(result.table(), flush=True)
    summary = {
        "excite_days": excite_days,
        "wall_s": round(time.perf_counter() - started, 1),
        "prediction_24h_rmse_K": {r.room: {k: None if v is None else round(v, 4) for k, v in r.prediction_24h_rmse_K.items()} for r in result.rooms},
    }
    return fitted, summary


def run_one(scenario_path: str, strategy: str, days: float, out: str | None) -> dict:
    """One closed-loop run in this (child) process; its KPIs of interest."""
    from dmpc.api import run

    result = run(scenario_path, strategy, days, out=out, plots=False)
    return {k: result.kpis.get(k) for k in KPI_KEYS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--days", type=float, default=5.0, help="simulated days of each closed-loop run (default 5)")
    parser.add_argument("--excite-days", type=float, default=3.0, help="days of the identification experiment on each mismatched plant (default 3)")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once, one process and core each (default 1)")
    parser.add_argument("--plants", default=",".join(PLANTS), help=f"comma-separated subset of {', '.join(PLANTS)}")
    parser.add_argument("--strategies", default=",".join(MPC_STRATEGIES), help="comma-separated MPC strategies (the baseline always runs)")
    parser.add_argument("--work", default=None, help="keep scenario files, excitation data and run directories here (default: a temporary directory)")
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="seconds: the stated mismatch, five steps of a 2 h horizon, distributed and the baseline, one room fitted to half a day",
    )
    parser.add_argument("--out", default=None, help="write the results here (default: benchmarks/results/offset_free.json)")
    args = parser.parse_args()
    plants = [p.strip() for p in args.plants.split(",") if p.strip()]
    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    identify_rooms, horizon_steps = None, None
    if args.smoke:
        args.days, args.excite_days, plants, strategies, identify_rooms = 5 * 900.0 / 86400.0, 0.5, ["stated_mismatch"], ["distributed"], ["room1"]
        horizon_steps = 8
    unknown = sorted(set(plants) - set(PLANTS)) + sorted(set(strategies) - set(MPC_STRATEGIES))
    if unknown:
        parser.error(f"unknown plant or strategy: {', '.join(unknown)}")
    version = code_version()
    with tempfile.TemporaryDirectory() as scratch:
        work = Path(args.work or scratch).resolve()
        work.mkdir(parents=True, exist_ok=True)
        identification = {}
        tasks = []  # (plant, controllers, strategy, scenario file)
        for plant in plants:
            base = PLANTS[plant]
            controllers = {"offset_free": variant_file(work, f"{plant}_offset_free", base, "air_heat_gain", horizon_steps)}
            if plant != "own_model":  # on their own model the disturbance model changes nothing worth five days (docs/results.md)
                controllers["no_disturbance_model"] = variant_file(work, f"{plant}_none", base, "none", horizon_steps)
                fitted, identification[plant] = identified_file(work, plant, base, args.excite_days, identify_rooms)
                controllers["identified_offset_free"] = variant_file(work, f"{plant}_identified_offset_free", fitted, "air_heat_gain", horizon_steps)
            tasks.append((plant, "baseline", "rule-based", base))
            tasks += [(plant, label, strategy, path) for label, path in controllers.items() for strategy in strategies]
        tasks.sort(key=lambda task: RUN_ORDER.index(task[2]))  # distributed and the baseline first: partial results are written as they come
        print(f"code {version}; {len(tasks)} runs of {args.days:g} days, {args.jobs} at once; work in {work}", flush=True)
        rows: dict[str, dict[str, dict[str, dict]]] = {}
        context = multiprocessing.get_context("spawn")  # each run in a clean interpreter, as dmpc compare does
        with concurrent.futures.ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=context) as pool:
            futures = {}
            for plant, label, strategy, path in tasks:
                out = str(work / "runs" / f"{plant}-{label}-{strategy}") if args.work else None
                futures[pool.submit(run_one, str(path), strategy, args.days, out)] = (plant, label, strategy)
            for future in concurrent.futures.as_completed(futures):
                plant, label, strategy = futures[future]
                kpis = future.result()
                rows.setdefault(plant, {}).setdefault(label, {})[strategy] = kpis
                print(
                    f"{plant:16s} {label:24s} {strategy:13s} energy {kpis['energy_kJ']:11,.0f} kJ  discomfort {kpis['discomfort_Kh']:8.3f} K h  "
                    f"cost {kpis['closed_loop_cost']:9.2f}  failures {kpis['solver_failures']}",
                    flush=True,
                )
                record = {
                    "scenario": "six_rooms' controllers on three plants",
                    "days": args.days,
                    "plants": {p: str(PLANTS[p].relative_to(SCENARIO_DIR.parent)) for p in plants},
                    "runs_done": sum(len(v) for labels in rows.values() for v in labels.values()),
                    "runs_planned": len(tasks),
                    "identification": identification,
                    "rows": rows,
                }
                write_results("offset_free", record, args.smoke, args.out)  # after every run, so a stopped benchmark keeps what it measured


if __name__ == "__main__":
    main()
