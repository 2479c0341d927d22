"""Disturbances from a CSV of measurements, and such a CSV made from a run directory.

A scenario with ``[weather] format = "measurements"`` and ``file = "week.csv"`` takes its outdoor
temperature, solar irradiance and, where given, occupants and door states from that file instead of
a weather file, the schedule and the door rules; every strategy then replays the recorded period.

The CSV. One header line, then one row per time; lines starting with ``#`` and blank lines are
skipped. Column names carry their unit:

==================================  ==========================================================
``timestamp``                       ISO 8601 (``1999-01-04T08:00:00``, ``1999-01-04 08:00``);
                                    local standard time of the site (no daylight saving), or
                                    every stamp with its UTC offset (``...+01:00``, ``Z``), which
                                    needs ``weather.utc_offset_h`` and is converted to it
``outdoor_temperature_K``           outdoor dry-bulb temperature, K; or ``outdoor_temperature_C``,
                                    degC (converted)
``<room>.facade_irradiance_W_m2``   total solar irradiance on the room's vertical facade, W/m2
``ghi_W_m2``, ``dni_W_m2``,         global horizontal, direct normal and diffuse horizontal
``dhi_W_m2``                        irradiance, W/m2, for the rooms without a facade column:
                                    transposed onto each facade with pvlib as in the weather path
                                    (needs ``weather.latitude_deg``, ``longitude_deg`` and
                                    ``utc_offset_h``; ``altitude_m`` defaults to 0)
``<room>.occupants``                optional: people present in the room, - (else the schedule)
``door_open:<roomA>-<roomB>``       optional: 1 open, 0 shut, fractions allowed, - (else the
                                    door's ``open`` rule); either room order
==================================  ==========================================================

Other columns are an error unless listed in ``weather.ignore_columns``.

Time axis. Unlike a typical-year weather file, the data are matched by their full date: the
intervals ``[start, start + steps * sampling_s]`` (the run plus its prediction horizon) must lie
within the first and last timestamp. Rows need not be evenly spaced; timestamps must increase
strictly, and within the replayed period no two consecutive rows may lie further apart than
``weather.max_gap_s`` (default ``MAX_GAP_SPACINGS`` times the larger of the sampling period and the
rows' median spacing there): a longer gap is missing data, not something to interpolate across.

Values. Each value is the signal at its timestamp; between rows the signals are interpolated
linearly and then averaged over each sampling interval with the weather path's midpoint rule
(sub-intervals of at most ``SUBSTEP_S``). Irradiance readings slightly below zero (a pyranometer's
night offset) count as zero. Measured occupants replace the schedule's for their room, and such a
room requires its illuminance set-point where more than half a person is present on average;
comfort bounds follow the schedule (the building's operating hours) in every case.

Errors. Every problem found is reported at once in a :class:`MeasurementError` (a ScenarioError),
one line per problem, each starting with the column it concerns (``timestamp`` for the time axis)
and naming the rows: missing or non-numeric values within the replayed period, unsorted or
duplicate timestamps, columns without a unit or with an unknown unit, columns of unknown rooms or
doors, implausible values (a unit mix-up), and the period the data do not cover.

The file is read by ``dmpc.plant.measurement_table``; ``dmpc.plant.measurements_from_run`` writes
such a file from a run directory.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from dmpc.scenarios.schema import Scenario

from ..model.physics import DOOR_SERIES_PREFIX
from .measurement_table import EPOCH, MeasurementError, MeasurementTable, counted, iso, listed, read_measurement_table
from .signals import interval_means, quadrature, transpose_to_facades

__all__ = ["MeasuredSignals", "MeasurementError", "measured_signals", "read_measurement_table"]

TEMPERATURE_UNITS = {"K": 0.0, "C": 273.15}
"""Units of ``outdoor_temperature_<unit>`` and the offset that converts them to K."""
IRRADIANCE_UNITS = {"W_m2": 1.0}
"""Units of irradiance columns and the factor that converts them to W/m2."""
PLAUSIBLE_TEMPERATURE_K = (200.0, 340.0)
"""Outdoor temperatures outside this range are reported (a unit mix-up, most likely), K."""
PLAUSIBLE_IRRADIANCE_W_m2 = (-50.0, 1500.0)
"""Irradiances outside this range are reported, W/m2 (values in [-50, 0) count as zero)."""

_ROOM_QUANTITIES = ("facade_irradiance_W_m2", "occupants")
_KNOWN_COLUMNS = (
    "timestamp, outdoor_temperature_K or _C, <room>.facade_irradiance_W_m2, ghi_W_m2, dni_W_m2, dhi_W_m2, <room>.occupants, door_open:<roomA>-<roomB>"
)


@dataclass(frozen=True, eq=False)
class MeasuredSignals:
    """Interval means from measurements, ready for ``signals.assemble_disturbances``."""

    outdoor_temperature_K: np.ndarray
    """(steps,) K"""
    facade_irradiance_W_m2: np.ndarray
    """(rooms, steps) W/m2"""
    occupants: dict[str, np.ndarray]
    """room -> (steps,) measured people (rooms with an occupants column only)"""
    door_open: dict[int, np.ndarray]
    """coupling index -> (steps,) open fraction (doors with a column only)"""


@dataclass
class _Plan:
    """Which column feeds which signal."""

    temperature: tuple[str, float] | None = None  # column, offset to K
    facade: dict[str, str] | None = None  # room -> column
    horizontal: dict[str, str] | None = None  # ghi/dni/dhi -> column
    occupants: dict[str, str] | None = None  # room -> column
    doors: dict[int, str] | None = None  # coupling index -> column


def _plan_columns(table: MeasurementTable, scenario: Scenario, problems: list[str]) -> _Plan:
    plan = _Plan(facade={}, horizontal={}, occupants={}, doors={})
    rooms = scenario.room_ids
    ignored = set(scenario.weather.ignore_columns or [])
    for name in sorted(ignored - set(table.columns) - {"timestamp"}):
        problems.append(f"weather.ignore_columns: no column {name!r} in the file")
    temperatures = []
    misnamed: set[str] = set()
    for name in table.columns:
        if name in ignored:
            continue
        if not name:
            problems.append("(unnamed column): a column has no name")
        elif name.startswith(DOOR_SERIES_PREFIX):
            index = _coupling_of(name, scenario, problems)
            if index is not None:
                plan.doors[index] = name
        elif "." in name:
            room, quantity = name.split(".", 1)
            if room not in rooms:
                problems.append(f"{name}: unknown room {room!r} (the scenario has {', '.join(rooms)})")
            elif quantity == "occupants":
                plan.occupants[room] = name
            elif quantity.startswith("occupants_"):
                problems.append(f"{name}: occupants are a count of people and take no unit; name the column {room}.occupants")
            elif _has_stem(quantity, "facade_irradiance"):
                if _unit(name, quantity, "facade_irradiance", IRRADIANCE_UNITS, problems) is not None:
                    plan.facade[room] = name
                else:
                    misnamed.add(room)  # reported; do not report the room's irradiance as absent too
            else:
                problems.append(f"{name}: unknown quantity {quantity!r} for a room (known: {', '.join(_ROOM_QUANTITIES)})")
        elif _has_stem(name, "outdoor_temperature"):
            offset = _unit(name, name, "outdoor_temperature", TEMPERATURE_UNITS, problems)
            if offset is not None:
                temperatures.append((name, offset))
            else:
                misnamed.add("outdoor_temperature")
        elif name.split("_")[0] in ("ghi", "dni", "dhi"):
            stem = name.split("_")[0]
            if _unit(name, name, stem, IRRADIANCE_UNITS, problems) is not None:
                plan.horizontal[stem] = name
            else:
                misnamed.add(stem)
        else:
            problems.append(f"{name}: unknown column (known: {_KNOWN_COLUMNS}); list it in weather.ignore_columns to skip it")
    if len(temperatures) > 1:
        problems.append(f"{temperatures[1][0]}: give one outdoor temperature column, not {' and '.join(n for n, _ in temperatures)}")
    if temperatures:
        plan.temperature = temperatures[0]
    elif "outdoor_temperature" not in misnamed:
        problems.append("outdoor_temperature_K: no outdoor temperature column (outdoor_temperature_K or outdoor_temperature_C)")
    without_facade = [r for r in rooms if r not in plan.facade]
    if without_facade and not set(without_facade) <= misnamed:
        absent = [f"{s}_W_m2" for s in ("ghi", "dni", "dhi") if s not in plan.horizontal]
        if absent and not misnamed & {"ghi", "dni", "dhi"}:
            if len(absent) == 3:
                problems.append(
                    f"{without_facade[0]}.facade_irradiance_W_m2: no irradiance for room(s) {', '.join(without_facade)}: "
                    "give <room>.facade_irradiance_W_m2, or ghi_W_m2, dni_W_m2 and dhi_W_m2"
                )
            else:
                problems.append(f"{absent[0]}: missing; transposing onto the facades of {', '.join(without_facade)} needs ghi_W_m2, dni_W_m2 and dhi_W_m2")
        if not absent:
            w = scenario.weather
            need = [f for f in ("latitude_deg", "longitude_deg", "utc_offset_h") if getattr(w, f) is None]
            if need:
                problems.append(
                    f"weather.{need[0]}: transposing {plan.horizontal['ghi']}, {plan.horizontal['dni']} and {plan.horizontal['dhi']} "
                    f"onto the facades needs weather.{', weather.'.join(need)} in the scenario (the site)"
                )
    if not without_facade:
        plan.horizontal = {}  # every facade is measured
    return plan


def _has_stem(quantity: str, stem: str) -> bool:
    return quantity == stem or quantity.startswith(stem + "_")


def _unit(name: str, quantity: str, stem: str, units: dict, problems: list[str]):
    """The unit's conversion value of ``quantity`` = ``stem_<unit>``, or None (problem noted if it is ``stem``'s)."""
    if quantity == stem:
        problems.append(f"{name}: no unit suffix; write {name}_{next(iter(units))}" + (f" (or _{'/_'.join(list(units)[1:])})" if len(units) > 1 else ""))
        return None
    if not quantity.startswith(stem + "_"):
        return None
    unit = quantity[len(stem) + 1 :]
    if unit not in units:
        problems.append(f"{name}: unknown unit {unit!r} (known: {', '.join(units)})")
        return None
    return units[unit]


def _coupling_of(name: str, scenario: Scenario, problems: list[str]) -> int | None:
    pair = name[len(DOOR_SERIES_PREFIX) :]
    rooms = set(scenario.room_ids)
    splits = [(pair[:i], pair[i + 1 :]) for i, c in enumerate(pair) if c == "-" and pair[:i] in rooms and pair[i + 1 :] in rooms]
    if not splits:
        problems.append(f"{name}: not door_open:<roomA>-<roomB> with two rooms of the scenario ({', '.join(scenario.room_ids)})")
        return None
    matches = [i for i, c in enumerate(scenario.couplings) for a, b in splits if set(c.rooms) == {a, b}]
    if not matches:
        problems.append(f"{name}: rooms {splits[0][0]!r} and {splits[0][1]!r} share no wall in the scenario")
        return None
    if len(set(matches)) > 1:
        problems.append(f"{name}: ambiguous, it names more than one coupling")
        return None
    if scenario.couplings[matches[0]].door is None:
        problems.append(f"{name}: the wall between {' and '.join(scenario.couplings[matches[0]].rooms)} has no door")
        return None
    return matches[0]


def measured_signals(scenario: Scenario, steps: int) -> MeasuredSignals:
    """Interval means of the measurements for ``steps`` sampling intervals from ``scenario.start``.

    Raises MeasurementError listing every problem of the file for this scenario and period.
    """
    path = scenario.resolve_weather_file()
    table = read_measurement_table(path)
    problems = list(table.problems)
    plan = _plan_columns(table, scenario, problems)
    weather = scenario.weather
    if table.aware.any() and weather.utc_offset_h is None:
        problems.append(
            "weather.utc_offset_h: the timestamps carry UTC offsets; give the site's standard time offset "
            "(local standard time minus UTC, h) to place them on local standard time"
        )
    if not np.isfinite(table.stamp_s).all() or any(p.startswith(("timestamp:", "weather.utc_offset_h:")) for p in problems):
        raise MeasurementError(table.path, problems)
    offset_s = 3600.0 * (weather.utc_offset_h or 0.0)
    local_s = table.stamp_s + np.where(table.aware, offset_s, 0.0)
    order_problems = _order_problems(table, local_s)
    if order_problems:
        raise MeasurementError(table.path, problems + order_problems)

    start = scenario.start
    rel_s = local_s - (start - EPOCH).total_seconds()
    end_s = steps * scenario.sampling_s
    n = len(rel_s)
    if n == 0:
        raise MeasurementError(table.path, problems + ["timestamp: the file has no data rows"])
    problems += _coverage_problems(table, rel_s, start, steps, scenario)
    first = max(0, int(np.searchsorted(rel_s, 0.0, side="right")) - 1)
    last = min(n - 1, int(np.searchsorted(rel_s, end_s, side="left")))
    used = slice(first, last + 1)
    problems += _gap_problems(table, rel_s, used, scenario)

    def column(name: str, unit_hint: bool = False, low=None, high=None, unit="") -> np.ndarray | None:
        values = table.values[name][used]
        missing = table.missing[name][used]
        stamps = table.stamps[used]
        bad = np.isnan(values) & ~missing
        ok = True
        if missing.any():
            idx = np.flatnonzero(missing)
            problems.append(
                f"{name}: {counted(idx.size, 'missing value')} within the replayed period {iso(start)} to "
                f"{iso(start + dt.timedelta(seconds=end_s))}, first at " + listed([stamps[i] for i in idx])
            )
            ok = False
        if bad.any():
            idx = np.flatnonzero(bad)
            texts = table.texts[name][used]
            problems.append(f"{name}: {counted(idx.size, 'value')} not a number: " + listed([f"{texts[i]!r} at {stamps[i]}" for i in idx]))
            ok = False
        if ok and low is not None:
            outside = np.flatnonzero((values < low) | (values > high))
            if outside.size:
                allowed = f"below {low:g}" if math.isinf(high) else f"outside {low:g} to {high:g}{unit}"
                problems.append(
                    f"{name}: {counted(outside.size, 'value')} {allowed}{' (is the unit right?)' if unit_hint else ''}: "
                    + listed([f"{values[i]:g} at {stamps[i]}" for i in outside])
                )
                ok = False
        return np.asarray(values, dtype=float) if ok else None

    temperature = None
    if plan.temperature is not None:
        name, to_K = plan.temperature
        low, high = (v - to_K for v in PLAUSIBLE_TEMPERATURE_K)
        temperature = column(name, True, low, high, f" {name.rsplit('_', 1)[1]}")
        temperature = None if temperature is None else temperature + to_K
    facade = {room: column(name, True, *PLAUSIBLE_IRRADIANCE_W_m2, " W/m2") for room, name in plan.facade.items()}
    horizontal = {stem: column(name, True, *PLAUSIBLE_IRRADIANCE_W_m2, " W/m2") for stem, name in plan.horizontal.items()}
    occupants = {room: column(name, False, 0.0, math.inf) for room, name in plan.occupants.items()}
    doors = {index: column(name, False, 0.0, 1.0) for index, name in plan.doors.items()}
    if problems:
        raise MeasurementError(table.path, problems)

    substeps, substep_s = quadrature(scenario.sampling_s)
    points_s = (np.arange(steps * substeps) + 0.5) * substep_s
    knots_s = rel_s[used]

    def at_points(values: np.ndarray) -> np.ndarray:
        return np.interp(points_s, knots_s, values)

    temperature_K = at_points(temperature)
    facade_W_m2 = np.empty((len(scenario.rooms), steps))
    transposed = [r for r in scenario.room_ids if r not in facade]
    if transposed:
        site = pd.Timestamp(start).tz_localize(dt.timezone(dt.timedelta(hours=weather.utc_offset_h)))
        times = pd.DatetimeIndex(site + pd.to_timedelta(points_s, unit="s"))
        irradiance = {stem: at_points(np.clip(v, 0.0, None)) for stem, v in horizontal.items()}
        on_facades = transpose_to_facades(
            times,
            weather.latitude_deg,
            weather.longitude_deg,
            weather.altitude_m or 0.0,
            temperature_K - 273.15,
            irradiance["ghi"],
            irradiance["dni"],
            irradiance["dhi"],
            [scenario.room(r).facade_azimuth_deg for r in transposed],
        )
        for k, room in enumerate(transposed):
            facade_W_m2[scenario.room_ids.index(room)] = interval_means(on_facades[k], steps)
    for room, values in facade.items():
        facade_W_m2[scenario.room_ids.index(room)] = interval_means(at_points(np.clip(values, 0.0, None)), steps)
    return MeasuredSignals(
        outdoor_temperature_K=interval_means(temperature_K, steps),
        facade_irradiance_W_m2=facade_W_m2,
        occupants={room: interval_means(at_points(v), steps) for room, v in occupants.items()},
        door_open={index: interval_means(at_points(v), steps) for index, v in doors.items()},
    )


def _order_problems(table: MeasurementTable, local_s: np.ndarray) -> list[str]:
    step = np.diff(local_s)
    out = []
    hint = " (daylight saving time? give local standard time, or every time with its UTC offset)"
    duplicate = np.flatnonzero(step == 0)
    if duplicate.size:
        out.append(
            f"timestamp: {counted(duplicate.size, 'duplicate time')}: "
            + listed([f"{table.stamps[i + 1]} (lines {table.lines[i]} and {table.lines[i + 1]})" for i in duplicate])
            + hint
        )
    backwards = np.flatnonzero(step < 0)
    if backwards.size:
        out.append(
            f"timestamp: not sorted, {counted(backwards.size, 'time')} before the row above: "
            + listed([f"{table.stamps[i + 1]} (line {table.lines[i + 1]}) after {table.stamps[i]} (line {table.lines[i]})" for i in backwards])
            + "; sort the rows by time"
            + hint
        )
    return out


MAX_GAP_SPACINGS = 4
"""The default longest gap between rows, in sampling periods or in the rows' median spacing, whichever is longer."""


def _gap_problems(table: MeasurementTable, rel_s: np.ndarray, used: slice, scenario: Scenario) -> list[str]:
    """Consecutive rows of the replayed period further apart than ``weather.max_gap_s`` (or its default)."""
    spacing = np.diff(rel_s[used])
    if spacing.size == 0:
        return []
    limit = scenario.weather.max_gap_s
    setting = "weather.max_gap_s"
    if limit is None:
        limit = MAX_GAP_SPACINGS * max(scenario.sampling_s, float(np.median(spacing)))
        setting = f"the default, {MAX_GAP_SPACINGS} x the larger of sampling_s and the rows' median spacing; set weather.max_gap_s to change it"
    wide = np.flatnonzero(spacing > limit)
    if wide.size == 0:
        return []
    at = used.start + wide
    gaps = [
        f"{table.stamps[i]} (line {table.lines[i]}) to {table.stamps[i + 1]} (line {table.lines[i + 1]}), {_duration(spacing[k])}" for k, i in zip(wide, at)
    ]
    return [
        f"timestamp: {counted(wide.size, 'gap')} between rows longer than {_duration(limit)} ({setting}) within the replayed period, "
        "not interpolated across: " + listed(gaps)
    ]


def _duration(seconds: float) -> str:
    return f"{seconds / 3600:.3g} h" if seconds >= 3600 else f"{seconds:g} s"


def _coverage_problems(table: MeasurementTable, rel_s: np.ndarray, start: dt.datetime, steps: int, scenario: Scenario) -> list[str]:
    end_s = steps * scenario.sampling_s
    end = start + dt.timedelta(seconds=end_s)
    first = start + dt.timedelta(seconds=float(rel_s[0]))
    last = start + dt.timedelta(seconds=float(rel_s[-1]))
    need = (
        f"{steps} sampling intervals of {scenario.sampling_s:g} s from start = {iso(start)} "
        f"(a run needs its steps plus the {scenario.horizon_steps}-step prediction horizon) need data from {iso(start)} to {iso(end)}"
    )
    gaps = []
    if rel_s[0] > 0.0:
        gaps.append(f"{iso(start)} to {iso(min(first, end))} (the run's start lies before the first timestamp)")
    if rel_s[-1] < end_s:
        gaps.append(f"{iso(max(last, start))} to {iso(end)}")
    if not gaps:
        return []
    apart = (
        "; the data and the run do not overlap (measurements are matched by their full date, year included)" if rel_s[-1] <= 0.0 or rel_s[0] >= end_s else ""
    )
    return [f"timestamp: the data cover {iso(first)} to {iso(last)}, but {need}: missing {' and '.join(gaps)}{apart}"]
