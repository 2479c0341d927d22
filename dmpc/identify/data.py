"""The data ``dmpc identify`` fits: a run's ``timeseries.csv``, or a CSV of measurements.

Identification CSV (what ``dmpc excite`` writes). One header line, then one row per sample; lines
starting with ``#`` are skipped. Row i holds what was measured at its ``timestamp`` t_i and what
acted from t_i to the next row's time (the last row's inputs and disturbances are not used). Rows
are evenly spaced.

=====================================  ===================================================
``timestamp``                          ISO 8601, local standard time, evenly spaced
``<room>.air_temperature_K`` (or _C)   the room's measured air temperature at t_i
``<room>.convector_mass_flow_kg_s``,   the inputs applied from t_i on (every input of
``<room>.cca_mass_flow_kg_s``,         ``dmpc.model.physics.INPUT_NAMES``)
``<room>.blind_position``,
``<room>.slat_angle_deg``,
``<room>.artificial_illuminance_lux``
``outdoor_temperature_K`` (or _C)      outdoor dry-bulb temperature, mean from t_i on
``<room>.facade_irradiance_W_m2``      solar irradiance on the room's facade, mean from t_i on
``<room>.occupants``                   people present, mean from t_i on
``door_open:<roomA>-<roomB>``          each door's open fraction from t_i on (either room
                                       order); a door whose ``open`` rule is ``always`` or
                                       ``never`` may leave it out
=====================================  ===================================================

Every room of the scenario needs these columns (a fitted room reads its neighbours' air); other
columns are ignored. A run's ``timeseries.csv`` has them under the same names, with ``datetime``
the start of each step and the air at its end; it is read shifted by one row to the same meaning
(its doors follow the scenario's door rules, which the run applied).

Refused, in one line naming the file, the column and the row: a missing column, a cell that is not
a number (NaN, empty), times that do not increase, and a gap (a step longer than the file's first).
"""

from __future__ import annotations

import csv
import datetime as dt
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.physics import INPUT_NAMES, door_series_name
from ..plant.signals import office_hours_fraction
from ..scenarios.schema import Scenario

STEP_TOLERANCE_S = 1.0
"""Rows more than this far from the file's step apart are a gap (or out of order), s."""
CELSIUS_OFFSET_K = 273.15


class IdentificationDataError(ValueError):
    """A data file that cannot be fitted: one line naming the file, the column and the row."""


@dataclass(frozen=True, eq=False)
class IdentificationData:
    """n sampling intervals of data: samples at t_0..t_n, inputs and disturbances over each interval."""

    path: str
    start: dt.datetime
    """t_0, local standard time"""
    step_s: float
    air_K: dict[str, np.ndarray]
    """room -> (n + 1,) measured air temperature at t_0..t_n, K"""
    inputs: dict[str, np.ndarray]
    """room -> (n, len(INPUT_NAMES)) inputs applied over each interval"""
    outdoor_temperature_K: np.ndarray
    """(n,) K"""
    facade_irradiance_W_m2: dict[str, np.ndarray]
    """room -> (n,) W/m2"""
    occupants: dict[str, np.ndarray]
    """room -> (n,) people"""
    door_open: np.ndarray
    """(couplings, n) open fraction of each coupling's door (0 without a door)"""

    @property
    def intervals(self) -> int:
        return self.outdoor_temperature_K.shape[0]

    def part(self, first: int, last: int) -> IdentificationData:
        """Intervals ``[first, last)`` (samples first..last)."""
        return IdentificationData(
            path=self.path,
            start=self.start + dt.timedelta(seconds=first * self.step_s),
            step_s=self.step_s,
            air_K={r: v[first : last + 1] for r, v in self.air_K.items()},
            inputs={r: v[first:last] for r, v in self.inputs.items()},
            outdoor_temperature_K=self.outdoor_temperature_K[first:last],
            facade_irradiance_W_m2={r: v[first:last] for r, v in self.facade_irradiance_W_m2.items()},
            occupants={r: v[first:last] for r, v in self.occupants.items()},
            door_open=self.door_open[:, first:last],
        )


def _refuse(path: str, column: str, where: str, what: str) -> IdentificationDataError:
    return IdentificationDataError(f"{path}: column {column!r}, {where}: {what}")


def read_identification_data(path: str | Path, scenario: Scenario) -> IdentificationData:
    """Read and check a data file for ``scenario``'s rooms; raise IdentificationDataError at the first problem."""
    path = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise IdentificationDataError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise IdentificationDataError(f"{path}: not UTF-8 text ({exc})") from None
    numbered = [(n, line) for n, line in enumerate(text.splitlines(), start=1) if line.strip() and not line.lstrip().startswith("#")]
    if len(numbered) < 3:
        raise IdentificationDataError(f"{path}: needs a header line and at least two rows of data, has {max(0, len(numbered) - 1)} rows")
    rows = list(csv.reader(line for _, line in numbered))
    header = [name.strip() for name in rows[0]]
    lines = [n for n, _ in numbered[1:]]
    data = rows[1:]
    for line, row in zip(lines, data):
        if len(row) != len(header):
            raise IdentificationDataError(f"{path}: line {line} has {len(row)} fields, the header {len(header)}")
    run = "datetime" in header and "step" in header and "timestamp" not in header
    time_column = "datetime" if run else "timestamp"

    def where(i: int) -> str:
        return f"row {i + 1} (line {lines[i]})"

    def require(name: str, alternatives: tuple[str, ...] = ()) -> str:
        for candidate in (name, *alternatives):
            if candidate in header:
                return candidate
        also = f" or {', '.join(repr(a) for a in alternatives)}" if alternatives else ""
        raise _refuse(path, name, f"header (line {numbered[0][0]})", f"missing{also} (the columns needed are in dmpc.identify.data's docstring)")

    require(time_column)
    t = header.index(time_column)
    stamps = []
    for i, row in enumerate(data):
        try:
            moment = dt.datetime.fromisoformat(row[t].strip())
        except ValueError:
            raise _refuse(path, time_column, where(i), f"{row[t].strip()!r} is not an ISO 8601 time") from None
        if moment.tzinfo is not None:
            raise _refuse(path, time_column, where(i), f"{row[t].strip()!r} carries a UTC offset; give local standard time")
        stamps.append(moment)
    step_s = (stamps[1] - stamps[0]).total_seconds()
    for i in range(1, len(stamps)):
        gap = (stamps[i] - stamps[i - 1]).total_seconds()
        if gap <= 0:
            raise _refuse(
                path, time_column, where(i), f"{stamps[i].isoformat()} is not later than the row before ({stamps[i - 1].isoformat()}); sort the rows by time"
            )
        if abs(gap - step_s) > STEP_TOLERANCE_S:
            kind = "a gap (rows missing)" if gap > step_s else "uneven spacing"
            raise _refuse(
                path, time_column, where(i), f"{stamps[i].isoformat()} is {gap:g} s after the row before, but the file's step is {step_s:g} s: {kind}"
            )

    def column(name: str, alternatives: tuple[str, ...] = ()) -> np.ndarray:
        found = require(name, alternatives)
        j = header.index(found)
        values = np.empty(len(data))
        for i, row in enumerate(data):
            cell = row[j].strip()
            try:
                values[i] = float(cell)
            except ValueError:
                values[i] = math.nan
            if not math.isfinite(values[i]):
                raise _refuse(path, found, where(i), f"{cell!r} is not a number")
        return values + (CELSIUS_OFFSET_K if found.endswith("_C") else 0.0)

    def temperature(stem: str) -> np.ndarray:
        return column(f"{stem}_K", (f"{stem}_C",))

    rooms = scenario.room_ids
    air = {r: temperature(f"{r}.air_temperature") for r in rooms}
    inputs = {r: np.stack([column(f"{r}.{name}") for name in INPUT_NAMES], axis=1) for r in rooms}
    outdoor = temperature("outdoor_temperature")
    irradiance = {r: column(f"{r}.facade_irradiance_W_m2") for r in rooms}
    occupants = {r: column(f"{r}.occupants") for r in rooms}
    n = len(data)
    doors = np.zeros((len(scenario.couplings), n))
    occupied = None
    for i, coupling in enumerate(scenario.couplings):
        if coupling.door is None:
            continue
        a, b = coupling.rooms
        names = (door_series_name((a, b)), door_series_name((b, a)))
        present = [name for name in names if name in header]
        if present:
            doors[i] = column(present[0])
        elif run or coupling.door.open != "occupied":
            if occupied is None:
                occupied = office_hours_fraction(scenario.model_copy(update={"start": stamps[0], "sampling_s": step_s}), n) > 0.5
            doors[i] = {"occupied": occupied, "always": np.ones(n), "never": np.zeros(n)}[coupling.door.open]
        else:
            require(names[0], names[1:])
    if run:
        # timeseries.csv: row k = step k, its inputs over [t_k, t_k+1) and the air at t_k+1
        return IdentificationData(
            path=path,
            start=stamps[1],
            step_s=step_s,
            air_K={r: v for r, v in air.items()},
            inputs={r: v[1:] for r, v in inputs.items()},
            outdoor_temperature_K=outdoor[1:],
            facade_irradiance_W_m2={r: v[1:] for r, v in irradiance.items()},
            occupants={r: v[1:] for r, v in occupants.items()},
            door_open=doors[:, 1:],
        )
    return IdentificationData(
        path=path,
        start=stamps[0],
        step_s=step_s,
        air_K=air,
        inputs={r: v[:-1] for r, v in inputs.items()},
        outdoor_temperature_K=outdoor[:-1],
        facade_irradiance_W_m2={r: v[:-1] for r, v in irradiance.items()},
        occupants={r: v[:-1] for r, v in occupants.items()},
        door_open=doors[:, :-1],
    )
