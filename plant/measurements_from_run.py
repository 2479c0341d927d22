"""A measurement CSV made from a run directory: ``python -m dmpc.plant.measurements_from_run
--from-run RUN_DIR --out CSV`` writes the outdoor temperature and each room's facade irradiance and
occupants the run applied (optionally its door states), from its ``timeseries.csv`` and
``scenario.json``, in the columns ``dmpc.plant.measured`` reads.

A run's disturbances are interval means, constant over each interval, so each interval's value is
written at the interval's start and ``HOLD_GAP_S`` before its end (and the last one again at the
run's end): replaying the CSV then gives back the run's interval means exactly. The CSV covers the
run only; a replay of it can last the run's duration minus one prediction horizon.
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from dmpc.scenarios.schema import Scenario, ScenarioError, load_scenario

from ..model.physics import door_series_name
from .measurement_table import iso
from .signals import office_hours_fraction

HOLD_GAP_S = 1.0
"""The generator writes each interval's value at its start and this long before its end, s."""


def measurements_from_run(timeseries: pd.DataFrame, scenario: Scenario, celsius: bool = False, doors: bool = False) -> pd.DataFrame:
    """A measurement table (the CSV's columns) that replays the run's disturbances exactly.

    ``timeseries``: the run's timeseries.csv, one row per step from step 0; ``scenario``: the run's
    scenario.json (its start, sampling period and rooms; with ``doors``, its door rules).
    """
    steps = len(timeseries)
    if steps == 0:
        raise ValueError("the run has no steps")
    if not np.array_equal(timeseries["step"].to_numpy(), np.arange(steps)):
        raise ValueError("timeseries.csv: the steps are not 0, 1, 2, ... (not a complete run)")
    needed = ["outdoor_temperature_K"] + [f"{r}.{q}" for r in scenario.room_ids for q in ("facade_irradiance_W_m2", "occupants")]
    absent = [c for c in needed if c not in timeseries.columns]
    if absent:
        raise ValueError(f"timeseries.csv: no column {', '.join(absent)} (does it belong to this scenario.json?)")
    dt_s = scenario.sampling_s
    if HOLD_GAP_S >= dt_s / 2:
        raise ValueError(f"sampling period {dt_s:g} s too short to hold values over it")
    start = pd.Timestamp(scenario.start)
    starts = start + pd.to_timedelta(np.arange(steps) * dt_s, unit="s")
    times = np.empty(2 * steps + 1, dtype=object)
    times[0:-1:2] = list(starts)
    times[1:-1:2] = list(starts + pd.Timedelta(seconds=dt_s - HOLD_GAP_S))
    times[-1] = start + pd.Timedelta(seconds=steps * dt_s)

    def held(values) -> np.ndarray:
        v = np.asarray(values, dtype=float)
        return np.concatenate([np.repeat(v, 2), v[-1:]])

    out = {"timestamp": [t.isoformat() for t in times]}
    temperature = timeseries["outdoor_temperature_K"].to_numpy(dtype=float)
    if celsius:
        out["outdoor_temperature_C"] = held(temperature - 273.15)
    else:
        out["outdoor_temperature_K"] = held(temperature)
    for room in scenario.room_ids:
        out[f"{room}.facade_irradiance_W_m2"] = held(timeseries[f"{room}.facade_irradiance_W_m2"])
    for room in scenario.room_ids:
        out[f"{room}.occupants"] = held(timeseries[f"{room}.occupants"])
    if doors:
        occupied = office_hours_fraction(scenario, steps) > 0.5
        for coupling in scenario.couplings:
            if coupling.door is not None:
                rule = {"occupied": occupied, "always": np.ones(steps, bool), "never": np.zeros(steps, bool)}[coupling.door.open]
                out[door_series_name(coupling.rooms)] = held(rule.astype(float))
    return pd.DataFrame(out)


def write_measurements_from_run(run_dir: str | Path, out: str | Path, celsius: bool = False, doors: bool = False) -> Path:
    """Write the measurement CSV of a run directory (timeseries.csv + scenario.json); return its path."""
    run_dir, out = Path(run_dir), Path(out)
    for name in ("timeseries.csv", "scenario.json"):
        if not (run_dir / name).is_file():
            raise ValueError(f"{run_dir}: no {name}; give a run directory (dmpc run --out DIR)")
    scenario = load_scenario(run_dir / "scenario.json")
    timeseries = pd.read_csv(run_dir / "timeseries.csv")
    table = measurements_from_run(timeseries, scenario, celsius=celsius, doors=doors)
    steps = len(timeseries)
    end = scenario.start + dt.timedelta(seconds=steps * scenario.sampling_s)
    replay_days = (steps - scenario.horizon_steps) * scenario.sampling_s / 86400.0
    header = [
        f"# Disturbances of a {steps}-step run of scenario {scenario.name!r}, {iso(scenario.start)} to {iso(end)} "
        '(local standard time), as measurements for [weather] format = "measurements".',
        f"# Made by: python -m dmpc.plant.measurements_from_run --from-run {run_dir}{' --celsius' if celsius else ''}{' --doors' if doors else ''}",
        f"# Each {scenario.sampling_s:g} s interval's mean is held over the interval (written at its start and {HOLD_GAP_S:g} s before its end),",
        "# so a replay gives back the run's interval means. "
        + (
            f"A replay from {iso(scenario.start)} can last up to {replay_days:g} days (the data minus one prediction horizon)."
            if replay_days > 0
            else "The data are shorter than one prediction horizon."
        ),
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    text = "\n".join(header) + "\n" + table.to_csv(index=False, float_format="%.10g", lineterminator="\n")
    out.write_text(text, encoding="utf-8")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dmpc.plant.measurements_from_run", description='Write a measurement CSV (for [weather] format = "measurements") from a run directory'
    )
    parser.add_argument("--from-run", required=True, metavar="RUN_DIR", help="run directory with timeseries.csv and scenario.json")
    parser.add_argument("--out", required=True, metavar="CSV", help="CSV file to write")
    parser.add_argument("--celsius", action="store_true", help="outdoor temperature in degC (outdoor_temperature_C) instead of K")
    parser.add_argument("--doors", action="store_true", help="also write each door's state (door_open:<roomA>-<roomB>) from the scenario's door rules")
    args = parser.parse_args(argv)
    try:
        path = write_measurements_from_run(args.from_run, args.out, celsius=args.celsius, doors=args.doors)
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    size = path.stat().st_size
    print(f"wrote {path} ({size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
