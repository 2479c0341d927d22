"""Disturbances of a scenario: weather from a real hourly file, solar gains on each facade, occupancy.

Every signal is given per sampling interval k, covering ``[start + k*dt, start + (k+1)*dt)``, as the
mean over that interval, so the piecewise-constant signal carries the right energy.

Time axis. Times are local standard time of the weather file's site (no daylight saving), as in
TMY3 and EPW files. The file's year is ignored: ``scenario.start``'s month, day and time of day are
placed on the 365-day typical year (29 February is read as 28 February) and the signals wrap around
the year end. Occupancy uses the scenario's own calendar (its weekdays), not the file's.

Timestamps in the files. TMY3 and EPW records are labelled by the END of their hour (TMY3 ``01:00``
and EPW hour 1 are the first hour of 1 January, ``24:00`` / hour 24 the last). pvlib's indexes are
not used: for TMY3 it keeps the end label but moves ``02/28 24:00`` of a leap source year to
1 March 00:00 (so that file's February would end a day late), and for EPW it shifts the label back
by an hour (index = START of the hour). The records' own month, day and hour fields are read
instead, as hour ends on the typical year. Following the TMY3 user's manual (and the EPW data
dictionary), irradiances are the energy received over the 60 minutes before the label (their
hourly mean), so they are placed at the middle of their hour, label - 30 min; temperatures are
measured at the label, so they are placed at the label. Between
those points the data are interpolated linearly (periodically over the year), then averaged over
each sampling interval with the midpoint rule on sub-intervals of at most 60 s.

Solar. Solar position (pvlib, at the file's latitude, longitude and altitude) is taken at every
sub-interval point; direct normal irradiance is zero while the sun is below the horizon (the linear
interpolation would otherwise spread some of the sunrise hour's beam before sunrise). Total
irradiance on each room's vertical facade is pvlib's Hay-Davies transposition (beam + sky diffuse
+ ground reflected, albedo 0.2).

Measured data. A scenario with ``weather.format = "measurements"`` takes the outdoor temperature,
the irradiance (per facade, or GHI/DNI/DHI transposed as above) and optionally occupants and door
states from a CSV with a timestamp column instead (``dmpc.plant.measured``): matched by full date,
year included, interpolated linearly between its rows and averaged with the same midpoint rule.
"""

from __future__ import annotations

import datetime as dt
import functools
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pandas as pd
import pvlib

from dmpc.scenarios.schema import Scenario

DAY_S = 86400.0
"""Length of a day, s."""
TYPICAL_YEAR_S = 365 * DAY_S
"""Length of the typical year of a weather file, s."""
SUBSTEP_S = 60.0
"""Longest sub-interval of the midpoint rule that averages each sampling interval, s."""
GROUND_ALBEDO = 0.2
"""Ground reflectance seen by the facades, -."""
FACADE_TILT_DEG = 90.0
"""Facades are vertical, deg."""

_HOUR_S = 3600.0
_REFERENCE_YEAR = 2001  # a non-leap year that carries the typical year's dates for solar position
_MONTH_START_DAY = np.cumsum([0, 31, 28, 31, 30, 31, 30, 31, 31, 30, 31, 30])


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
            raise ValueError(f"window [{step}, {step + length}) is not inside the {self.steps} intervals computed; "
                             "compute the disturbances for the run plus one prediction horizon")
        interval = slice(step, step + length)
        arrays = {f.name: getattr(self, f.name)[..., interval] for f in fields(self)
                  if isinstance(getattr(self, f.name), np.ndarray)}
        return Disturbances(sampling_s=self.sampling_s, start=self.start + dt.timedelta(seconds=step * self.sampling_s),
                            room_ids=list(self.room_ids), **arrays)


@dataclass(frozen=True, eq=False)
class HourlyWeather:
    """An hourly weather file on the typical-year axis (seconds since 1 January 00:00 local standard time)."""

    latitude_deg: float
    """site latitude, deg north"""
    longitude_deg: float
    """site longitude, deg east"""
    altitude_m: float
    """site altitude above sea level, m"""
    utc_offset_h: float
    """local standard time minus UTC, h"""
    hour_end_s: np.ndarray
    """(8760,) end of each record's hour, s since the start of the typical year, in (0, 365 days]"""
    temperature_C: np.ndarray
    """(8760,) dry-bulb temperature at the end of the hour, degC"""
    ghi_W_m2: np.ndarray
    """(8760,) global horizontal irradiance, mean over the hour, W/m2"""
    dni_W_m2: np.ndarray
    """(8760,) direct normal irradiance, mean over the hour, W/m2"""
    dhi_W_m2: np.ndarray
    """(8760,) diffuse horizontal irradiance, mean over the hour, W/m2"""


def read_hourly_weather(path: Path, file_format: str) -> HourlyWeather:
    """Read a TMY3 or EPW file with pvlib (cached per path and modification time)."""
    return _read_hourly_weather(str(path), path.stat().st_mtime_ns, file_format)


@functools.lru_cache(maxsize=8)
def _read_hourly_weather(path: str, mtime_ns: int, file_format: str) -> HourlyWeather:
    if file_format == "tmy3":
        data, meta = pvlib.iotools.read_tmy3(path, map_variables=True)
        dates = data["Date (MM/DD/YYYY)"].str
        month, day = dates.slice(0, 2).astype(int), dates.slice(3, 5).astype(int)
        hour = data["Time (HH:MM)"].str.slice(0, 2).astype(int)
    elif file_format == "epw":
        data, meta = pvlib.iotools.read_epw(path)
        month, day, hour = data["month"], data["day"], data["hour"]
    else:
        raise ValueError(f"unknown weather file format {file_format!r} (known: tmy3, epw)")
    hour_end_s = ((_MONTH_START_DAY[month.to_numpy() - 1] + day.to_numpy() - 1) * DAY_S
                  + hour.to_numpy() * _HOUR_S)
    if len(data) != 8760 or len(np.unique(hour_end_s)) != 8760:
        raise ValueError(f"{path}: expected 8760 distinct hourly records of a 365-day typical year, got {len(data)}")

    def column(name: str) -> np.ndarray:
        values = data[name].to_numpy(dtype=float)
        values.flags.writeable = False
        return values

    hour_end_s.flags.writeable = False
    return HourlyWeather(latitude_deg=float(meta["latitude"]), longitude_deg=float(meta["longitude"]),
                         altitude_m=float(meta["altitude"]), utc_offset_h=float(meta["TZ"]),
                         hour_end_s=hour_end_s, temperature_C=column("temp_air"), ghi_W_m2=column("ghi"),
                         dni_W_m2=column("dni"), dhi_W_m2=column("dhi"))


def seconds_into_typical_year(moment: dt.datetime) -> float:
    """Time of ``moment``'s month, day and time of day on the 365-day typical year, s (29 Feb -> 28 Feb)."""
    day = min(moment.day, 28) if moment.month == 2 else moment.day
    return float((_MONTH_START_DAY[moment.month - 1] + day - 1) * DAY_S
                 + moment.hour * _HOUR_S + moment.minute * 60.0 + moment.second + moment.microsecond * 1e-6)


def disturbances_for(scenario: Scenario, steps: int) -> Disturbances:
    """Disturbances of ``scenario`` for ``steps`` sampling intervals from ``scenario.start``.

    With ``weather.format = "measurements"`` they come from a CSV of measurements instead of a
    weather file (see ``dmpc.plant.measured``): the same interval means of the same signals, with the
    measured occupants and door states, where given, in place of the schedule and the door rules.
    """
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    if scenario.weather.format == "measurements":
        from .measured import measured_signals  # measured imports this module

        signals = measured_signals(scenario, steps)
        return assemble_disturbances(scenario, steps, signals.outdoor_temperature_K, signals.facade_irradiance_W_m2,
                                     signals.occupants, signals.door_open)
    weather = read_hourly_weather(scenario.resolve_weather_file(), scenario.weather.format)
    substeps, substep_s = quadrature(scenario.sampling_s)
    typical_s = (seconds_into_typical_year(scenario.start)
                 + (np.arange(steps * substeps) + 0.5) * substep_s) % TYPICAL_YEAR_S

    temperature_C = np.interp(typical_s, weather.hour_end_s, weather.temperature_C, period=TYPICAL_YEAR_S)
    facade = _facade_irradiance(weather, typical_s, temperature_C, [r.facade_azimuth_deg for r in scenario.rooms])
    return assemble_disturbances(scenario, steps, interval_means(temperature_C, steps) + 273.15, interval_means(facade, steps))


def quadrature(sampling_s: float) -> tuple[int, float]:
    """Sub-intervals per sampling interval and their length, s (the midpoint rule of the interval means)."""
    substeps = max(1, math.ceil(sampling_s / SUBSTEP_S))
    return substeps, sampling_s / substeps


def interval_means(samples: np.ndarray, steps: int) -> np.ndarray:
    """Means over each sampling interval of samples taken at the midpoints of its sub-intervals (last axis)."""
    return samples.reshape(*samples.shape[:-1], steps, -1).mean(axis=-1)


def assemble_disturbances(scenario: Scenario, steps: int, outdoor_temperature_K: np.ndarray, facade_irradiance_W_m2: np.ndarray,
                          occupants: dict[str, np.ndarray] | None = None,
                          door_open: dict[int, np.ndarray] | None = None) -> Disturbances:
    """The disturbances from the interval means of the weather signals, the schedule and the door rules.

    ``occupants`` (room -> (steps,) measured people) replace the schedule's for those rooms, and such
    a room requires its illuminance where more than half a person is present on average (instead of
    in office hours); ``door_open`` (coupling index -> (steps,) open fraction) replaces those doors'
    rules. Comfort bounds and ``occupied`` always follow the schedule (the building's operating hours).
    """
    occupants = occupants or {}
    door_open = door_open or {}
    occupied_fraction = _office_hours_fraction(scenario, steps)
    occupied = occupied_fraction > 0.5
    room_shape = (len(scenario.rooms), steps)
    comfort = scenario.comfort
    people = np.outer([r.occupants for r in scenario.rooms], occupied_fraction)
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


def _facade_irradiance(weather: HourlyWeather, typical_s: np.ndarray, temperature_C: np.ndarray,
                       facade_azimuths_deg: list[float]) -> np.ndarray:
    """(n_facades, n_points) total irradiance on vertical facades at the typical-year times, W/m2."""
    mid_hour_s = weather.hour_end_s - 0.5 * _HOUR_S

    def irradiance(hourly_mean: np.ndarray) -> np.ndarray:
        return np.interp(typical_s, mid_hour_s, hourly_mean, period=TYPICAL_YEAR_S)

    year_start = pd.Timestamp(_REFERENCE_YEAR, 1, 1, tz=dt.timezone(dt.timedelta(hours=weather.utc_offset_h)))
    times = pd.DatetimeIndex(year_start + pd.to_timedelta(typical_s, unit="s"))
    return transpose_to_facades(times, weather.latitude_deg, weather.longitude_deg, weather.altitude_m, temperature_C,
                                irradiance(weather.ghi_W_m2), irradiance(weather.dni_W_m2), irradiance(weather.dhi_W_m2),
                                facade_azimuths_deg)


def transpose_to_facades(times: pd.DatetimeIndex, latitude_deg: float, longitude_deg: float, altitude_m: float,
                         temperature_C: np.ndarray, ghi_W_m2: np.ndarray, dni_W_m2: np.ndarray, dhi_W_m2: np.ndarray,
                         facade_azimuths_deg: list[float]) -> np.ndarray:
    """(n_facades, n_points) total irradiance on vertical facades from GHI/DNI/DHI at ``times`` (tz-aware), W/m2.

    Hay-Davies, albedo GROUND_ALBEDO; DNI is taken as zero while the sun is below the horizon.
    """
    sun = pvlib.solarposition.get_solarposition(times, latitude_deg, longitude_deg, altitude_m,
                                                pressure=pvlib.atmosphere.alt2pres(altitude_m),
                                                temperature=temperature_C)
    zenith_deg = sun["apparent_zenith"].to_numpy()
    azimuth_deg = sun["azimuth"].to_numpy()
    dni = np.where(zenith_deg < 90.0, dni_W_m2, 0.0)
    ghi = ghi_W_m2
    dhi = dhi_W_m2
    dni_extra = pvlib.irradiance.get_extra_radiation(times).to_numpy()
    out = np.empty((len(facade_azimuths_deg), len(times)))
    for i, azimuth in enumerate(facade_azimuths_deg):
        total = pvlib.irradiance.get_total_irradiance(
            FACADE_TILT_DEG, azimuth, zenith_deg, azimuth_deg, dni, ghi, dhi,
            dni_extra=dni_extra, albedo=GROUND_ALBEDO, model="haydavies")["poa_global"]
        out[i] = np.clip(np.nan_to_num(np.asarray(total, dtype=float), nan=0.0), 0.0, None)
    return out


def _office_hours_fraction(scenario: Scenario, steps: int) -> np.ndarray:
    """(steps,) fraction of each sampling interval inside office hours of a working day, -.

    Exact: the difference of the cumulative office time at the interval's two ends.
    """
    start = scenario.start
    start_of_day_s = start.hour * _HOUR_S + start.minute * 60.0 + start.second + start.microsecond * 1e-6
    interval_edges_s = start_of_day_s + np.arange(steps + 1) * scenario.sampling_s
    days = int(interval_edges_s[-1] // DAY_S) + 1
    periods_h = _merged_periods(scenario.schedule.office_hours)
    working_days = set(scenario.schedule.working_days)
    knots_s = [0.0]
    office_s = [0.0]
    for day in range(days + 1):
        if (start.weekday() + day) % 7 not in working_days:
            continue
        for begin_h, end_h in periods_h:
            knots_s += [day * DAY_S + begin_h * _HOUR_S, day * DAY_S + end_h * _HOUR_S]
            office_s += [office_s[-1], office_s[-1] + (end_h - begin_h) * _HOUR_S]
    cumulative_office_s = np.interp(interval_edges_s, knots_s, office_s)
    return np.diff(cumulative_office_s) / scenario.sampling_s


def _merged_periods(periods_h: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Office periods of a day sorted, with overlapping ones merged, hours."""
    merged: list[tuple[float, float]] = []
    for begin_h, end_h in sorted(periods_h):
        if merged and begin_h <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], end_h))
        else:
            merged.append((begin_h, end_h))
    return merged
