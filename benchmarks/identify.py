"""Benchmark of ``dmpc identify``'s wall time on ``dmpc excite`` data (prints figures; a script, not a test).

    .venv/bin/python benchmarks/identify.py                   # one room-week, then the six rooms of six_rooms
    .venv/bin/python benchmarks/identify.py --days 3 --rooms room1
    .venv/bin/python benchmarks/identify.py --smoke           # seconds: one room, one day, no six-room case

It runs the experiment of ``dmpc excite`` for ``--days`` on six_rooms' plant with the stated
mismatch of docs/results.md ("Measured air only, and a wrong model") (``[plant.multipliers]``), then times ``identify`` on it twice: one room (``--rooms``,
default room1) and every room of the scenario, each with the default held-out quarter. It prints each
room's wall time, IPOPT iterations, fit and 24 h-ahead errors and the factors it calls identifiable
with their error against the stated multipliers, and writes the figures to
``benchmarks/results/identify.json``, stamped (benchmarks/provenance.py).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from provenance import code_version, write_results

from dmpc.identify import identify
from dmpc.identify.excite import write_experiment
from dmpc.scenarios.schema import SCENARIO_DIR, load_scenario

MISMATCH = """
[plant.multipliers]
air_heat_capacity = 1.3
construction_heat_capacity = { slab = 0.8, external_wall = 0.8, inner_wall = 0.8 }
construction_u_value = { external_wall = 1.25, inner_wall = 1.25 }
window_u_value = 1.2
infiltration = 1.5
door_discharge_coefficient = 0.8
convector_ua = 0.9
cca_ua = 0.85
"""
"""The stated mismatch of docs/results.md ("Measured air only, and a wrong model")."""
TRUE_FACTORS = {
    "air_heat_capacity": 1.3,
    "slab_heat_capacity": 0.8,
    "external_wall_heat_capacity": 0.8,
    "external_wall_u_value": 1.25,
    "window_u_value": 1.2,
    "solar_transmittance": 1.0,
    "infiltration": 1.5,
    "convector_ua": 0.9,
    "cca_ua": 0.85,
    "occupant_heat": 1.0,
    "inner_wall_heat_capacity": 0.8,
    "inner_wall_u_value": 1.25,
    "door_discharge_coefficient": 0.8,
}


def summary(result) -> dict:
    rooms = {}
    for r in result.rooms:
        rooms[r.room] = {
            "wall_s": round(r.wall_s, 2),
            "iterations": r.iterations,
            "status": r.solver_status,
            "fit_rmse_K": round(r.fit_rmse_K, 4),
            "validation_rmse_K": None if r.validation_rmse_K is None else round(r.validation_rmse_K, 4),
            "prediction_24h_rmse_K": {k: None if v is None else round(v, 4) for k, v in r.prediction_24h_rmse_K.items()},
            "identifiable_error_vs_stated": {n: round(r.factors[n] / TRUE_FACTORS[n] - 1.0, 4) for n in r.parameters if r.identifiable[n]},
            "not_identifiable": [n for n in r.parameters if not r.identifiable[n]],
        }
    return {"wall_s": round(result.wall_s, 2), "intervals": result.intervals, "rooms": rooms}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--days", type=float, default=7.0, help="length of the excitation experiment, days (default a week)")
    parser.add_argument("--rooms", nargs="+", default=["room1"], help="the rooms of the one-room case")
    parser.add_argument("--smoke", action="store_true", help="seconds: one room, one day of data, no six-room case")
    parser.add_argument("--out", default=None, help="write the results here (default: benchmarks/results/identify.json)")
    args = parser.parse_args()
    if args.smoke:
        args.days = 1.0
    version = code_version()
    with tempfile.TemporaryDirectory() as directory:
        scenario_path = Path(directory) / "mismatch.toml"
        scenario_path.write_text(f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nname = "six_rooms_mismatch"\n{MISMATCH}', encoding="utf-8")
        scenario = load_scenario(scenario_path)
        started = time.perf_counter()
        data = write_experiment(scenario, args.days, Path(directory) / "excite.csv")
        excite_s = time.perf_counter() - started
        print(f"code {version}; excite: {args.days:g} days of six_rooms with the stated mismatch in {excite_s:.1f} s", flush=True)
        cases = {}
        for label, rooms in (("one_room", args.rooms), ("all_rooms", scenario.room_ids))[: 1 if args.smoke else 2]:
            result = identify(scenario_path, data, rooms=rooms)
            cases[label] = summary(result)
            print(result.table(), flush=True)
            print(f"{label}: {len(rooms)} room(s), {args.days:g} days: {result.wall_s:.1f} s", flush=True)
    record = {"scenario": "six_rooms with the stated mismatch of docs/results.md", "days": args.days, "excite_s": round(excite_s, 2), **cases}
    write_results("identify", record, args.smoke, args.out)


if __name__ == "__main__":
    main()
