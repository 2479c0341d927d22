"""The disturbance signals of a run, whatever their source (a weather file or measured data).

Every signal is given per sampling interval k, covering ``[start + k*dt, start + (k+1)*dt)``, as the
mean over that interval, so the piecewise-constant signal carries the right energy: ``quadrature``
and ``interval_means`` are the midpoint rule on sub-intervals of at most ``SUBSTEP_S``.
``assemble_disturbances`` adds the schedule (occupancy, comfort bounds, illuminance) and the door
rules to the outdoor temperature and facade irradiance; ``transpose_to_facades`` turns GHI/DNI/DHI
into irradiance on each vertical facade (pvlib, Hay-Davies).

The readers, ``dmpc.plant.weather`` (hourly weather files) and ``dmpc.plant.measured`` (measured
CSVs), both import this module and neither imports the other; ``dmpc.plant.disturbances`` picks one.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, fields

import numpy as np
import pandas as pd
import pvlib

from dmpc.scenarios.schema import Scenario

DAY_S = 86400.0
"""Length of a day, s."""
SUBSTEP_S = 60.0
"""Longest sub-interval of the midpoint rule that averages each sampling interval, s."""
GROUND_ALBEDO = 0.2
"""Ground reflectance seen by the facades, -."""
FACADE_TILT_DEG = 90.0
"""Facades are vertical, deg."""

_HOUR_S = 3600.0


@dataclass(frozen=True, eq=False)
class Disturbances:
    """Disturbance trajectories of n sampling intervals; arrays are read-only.

    Column k of every array is the mean over ``[start + k*sampling_s, start + (k+1)*sampling_s)``.
    Rows follow ``room_ids`` (rooms) or ``scenario.couplings`` (doors).
    """

    sampling_s: float
    """length of one interval, s"""
    start: dt.datetime
    """start of interval 0, local standard time: ``scenario.start``, or a window's first interval"""
    room_ids: list[str]
    outdoor_temperature_K: np.ndarray
    """(n,) outdoor dry-bulb temperature, K"""
    facade_irradiance_W_m2: np.ndarray
    """(n_rooms, n) total solar irradiance (beam + sky diffuse + ground reflected) on the room's vertical facade, W/m2"""
    occupants: np.ndarray
    """(n_rooms, n) people present (room occupants times the occupied fraction of the interval), -"""
    illuminance_setpoint_lux: np.ndarray
    """(n_rooms, n) required illuminance: the room's setpoint when occupied, 0 otherwise, lux"""
    comfort_lower_K: np.ndarray
    """(n_rooms, n) lower comfort bound, K"""
    comfort_upper_K: np.ndarray
    """(n_rooms, n) upper comfort bound, K"""
    door_open: np.ndarray
    """(n_couplings, n) 1.0 door open, 0.0 shut or no door, -"""
    occupied: np.ndarray
    """(n,) bool: more than half of the interval falls in office hours of a working day"""

    def __post_init__(self) -> None:
        n = self.outdoor_temperature_K.shape[0]
        n_rooms = len(self.room_ids)
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, np.ndarray):
                continue
            if value.shape[-1] != n or (value.ndim == 2 and f.name != "door_open" and value.shape[0] != n_rooms):
                raise ValueError(f"Disturbances.{f.name}: shape {value.shape} does not fit {n_rooms} rooms x {n} intervals")
            value.flags.writeable = False

    @property
    def steps(self) -> int:
        """Number of sampling intervals n."""
        return self.outdoor_temperature_K.shape[0]

    def window(self, step: int, length: int) -> Disturbances:
        """The intervals ``[step, step + length)``; its ``start`` is the start of interval ``step``."""
        if step < 0 or length < 1 or step + length > self.steps:
            raise ValueError(
                f"window [{step}, {step + length}) is not inside the {self.steps} intervals computed; "
                "compute the disturbances for the run plus one prediction horizon"
            )
        interval = slice(step, step + length)
        arrays = {f.name: getattr(self, f.name)[..., interval] for f in fields(self) if isinstance(getattr(self, f.name), np.ndarray)}
        return Disturbances(sampling_s=self.sampling_s, start=self.start + dt.timedelta(seconds=step * self.sampling_s), room_ids=list(self.room_ids), **arrays)


def quadrature(sampling_s: float) -> tuple[int, float]:
    """Sub-intervals per sampling interval and their length, s (the midpoint rule of the interval means)."""
    substeps = max(1, math.ceil(sampling_s / SUBSTEP_S))
    return substeps, sampling_s / substeps


def interval_means(samples: np.ndarray, steps: int) -> np.ndarray:
    """Means over each sampling interval of samples taken at the midpoints of its sub-intervals (last axis)."""
    return samples.reshape(*samples.shape[:-1], steps, -1).mean(axis=-1)


def assemble_disturbances(
    scenario: Scenario,
    steps: int,
    outdoor_temperature_K: np.ndarray,
    facade_irradiance_W_m2: np.ndarray,
    occupants: dict[str, np.ndarray] | None = None,
    door_open: dict[int, np.ndarray] | None = None,
) -> Disturbances:
    """The disturbances from the interval means of the weather signals, the schedule and the door rules.

    ``occupants`` (room -> (steps,) measured people) replace the schedule's for those rooms, and such
    a room requires its illuminance where more than half a person is present on average (instead of
    in office hours); ``door_open`` (coupling index -> (steps,) open fraction) replaces those doors'
    rules. Comfort bounds and ``occupied`` always follow the schedule (the building's operating hours).
    """
    occupants = occupants or {}
    door_open = door_open or {}
    occupied = office_hours_fraction(scenario, steps) > 0.5
    room_shape = (len(scenario.rooms), steps)
    comfort = scenario.comfort
    people = np.outer([r.occupants for r in scenario.rooms], presence_fraction(scenario, steps))
    illuminance = np.outer([r.illuminance_setpoint_lux for r in scenario.rooms], occupied)
    for i, room in enumerate(scenario.rooms):
        if room.id in occupants:
            people[i] = occupants[room.id]
            illuminance[i] = np.where(people[i] > 0.5, room.illuminance_setpoint_lux, 0.0)
    doors = np.zeros((len(scenario.couplings), steps))
    for i, coupling in enumerate(scenario.couplings):
        if i in door_open:
            doors[i] = door_open[i]
        elif coupling.door is not None:
            doors[i] = {"occupied": occupied, "always": True, "never": False}[coupling.door.open]
    return Disturbances(
        sampling_s=scenario.sampling_s,
        start=scenario.start,
        room_ids=scenario.room_ids,
        outdoor_temperature_K=np.asarray(outdoor_temperature_K, dtype=float),
        facade_irradiance_W_m2=np.asarray(facade_irradiance_W_m2, dtype=float),
        occupants=people,
        illuminance_setpoint_lux=illuminance,
        comfort_lower_K=np.broadcast_to(np.where(occupied, comfort.occupied_lower_K, comfort.unoccupied_lower_K), room_shape).copy(),
        comfort_upper_K=np.broadcast_to(np.where(occupied, comfort.occupied_upper_K, comfort.unoccupied_upper_K), room_shape).copy(),
        door_open=doors,
        occupied=occupied,
    )


def transpose_to_facades(
    times: pd.DatetimeIndex,
    latitude_deg: float,
    longitude_deg: float,
    altitude_m: float,
    temperature_C: np.ndarray,
    ghi_W_m2: np.ndarray,
    dni_W_m2: np.ndarray,
    dhi_W_m2: np.ndarray,
    facade_azimuths_deg: list[float],
) -> np.ndarray:
    """(n_facades, n_points) total irradiance on vertical facades from GHI/DNI/DHI at ``times`` (tz-aware), W/m2.

    Hay-Davies, albedo GROUND_ALBEDO; DNI is taken as zero while the sun is below the horizon.
    """
    sun = pvlib.solarposition.get_solarposition(
        times, latitude_deg, longitude_deg, altitude_m, pressure=pvlib.atmosphere.alt2pres(altitude_m), temperature=temperature_C
    )
    zenith_deg = sun["apparent_zenith"].to_numpy()
    azimuth_deg = sun["azimuth"].to_numpy()
    dni = np.where(zenith_deg < 90.0, dni_W_m2, 0.0)
    ghi = ghi_W_m2
    dhi = dhi_W_m2
    dni_extra = pvlib.irradiance.get_extra_radiation(times).to_numpy()
    out = np.empty((len(facade_azimuths_deg), len(times)))
    for i, azimuth in enumerate(facade_azimuths_deg):
        total = pvlib.irradiance.get_total_irradiance(
            FACADE_TILT_DEG, azimuth, zenith_deg, azimuth_deg, dni, ghi, dhi, dni_extra=dni_extra, albedo=GROUND_ALBEDO, model="haydavies"
        )["poa_global"]
        out[i] = np.clip(np.nan_to_num(np.asarray(total, dtype=float), nan=0.0), 0.0, None)
    return out


def office_hours_fraction(scenario: Scenario, steps: int) -> np.ndarray:
    """(steps,) fraction of each sampling interval inside office hours of a working day, -."""
    return daily_profile_means(scenario, steps, _office_hours_profile(scenario), [])


def presence_fraction(scenario: Scenario, steps: int) -> np.ndarray:
    """(steps,) mean share of each room's occupants present over each sampling interval, -: the
    schedule's ``presence`` profiles, or all of them in office hours."""
    schedule = scenario.schedule
    working = _office_hours_profile(scenario) if schedule.presence is None else sorted(schedule.presence)
    return daily_profile_means(scenario, steps, working, sorted(schedule.presence_other_days))


def _office_hours_profile(scenario: Scenario) -> list[tuple[float, float, float]]:
    """Office hours as a profile of share 1 (periods merged: an hour in two of them counts once)."""
    return [(begin_h, end_h, 1.0) for begin_h, end_h in merged_periods(scenario.schedule.office_hours)]


def daily_profile_means(
    scenario: Scenario, steps: int, working_day: list[tuple[float, float, float]], other_day: list[tuple[float, float, float]]
) -> np.ndarray:
    """(steps,) mean over each sampling interval of a profile that is ``share`` from ``begin_h`` to
    ``end_h`` of each working day (``working_day``) or other day (``other_day``) and 0 elsewhere;
    periods sorted, not overlapping. Exact: the difference of the profile's integral at the
    interval's two ends, the integral piecewise linear between the periods' edges."""
    start = scenario.start
    start_of_day_s = start.hour * _HOUR_S + start.minute * 60.0 + start.second + start.microsecond * 1e-6
    interval_edges_s = start_of_day_s + np.arange(steps + 1) * scenario.sampling_s
    days = int(interval_edges_s[-1] // DAY_S) + 1
    working_days = set(scenario.schedule.working_days)
    knots_s = [0.0]
    integral_s = [0.0]
    for day in range(days + 1):
        periods = working_day if (start.weekday() + day) % 7 in working_days else other_day
        for begin_h, end_h, share in periods:
            knots_s += [day * DAY_S + begin_h * _HOUR_S, day * DAY_S + end_h * _HOUR_S]
            integral_s += [integral_s[-1], integral_s[-1] + share * (end_h - begin_h) * _HOUR_S]
    cumulative_s = np.interp(interval_edges_s, knots_s, integral_s)
    return np.diff(cumulative_s) / scenario.sampling_s


def merged_periods(periods_h: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Office periods of a day sorted, with overlapping ones merged, hours."""
    merged: list[tuple[float, float]] = []
    for begin_h, end_h in sorted(periods_h):
        if merged and begin_h <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], end_h))
        else:
            merged.append((begin_h, end_h))
    return merged
