"""Disturbances of a scenario from a real hourly weather file: outdoor temperature and solar gains on each facade.

The signals themselves (the ``Disturbances`` of a run, the interval means, the schedule, the
transposition to the facades) are in ``dmpc.plant.signals``, which the measured-data reader uses too.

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
states from a CSV with a timestamp column instead (``dmpc.plant.measured``; ``dmpc.plant.disturbances`` picks one or the other): matched by full date,
year included, interpolated linearly between its rows and averaged with the same midpoint rule.
"""

from __future__ import annotations

import datetime as dt
import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pvlib

from dmpc.scenarios.schema import Scenario, ScenarioError

from .signals import DAY_S, Disturbances, assemble_disturbances, interval_means, quadrature, transpose_to_facades

TYPICAL_YEAR_S = 365 * DAY_S
"""Length of the typical year of a weather file, s."""

_HOUR_S = 3600.0
_REFERENCE_YEAR = 2001  # a non-leap year that carries the typical year's dates for solar position
_MONTH_START_DAY = np.cumsum([0, 31, 28, 31, 30, 31, 30, 31, 31, 30, 31, 30])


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
    if file_format not in ("tmy3", "epw"):
        raise ValueError(f"unknown weather file format {file_format!r} (known: tmy3, epw)")
    try:
        if file_format == "tmy3":
            data, meta = pvlib.iotools.read_tmy3(path, map_variables=True)
            dates = data["Date (MM/DD/YYYY)"].str
            month, day = dates.slice(0, 2).astype(int), dates.slice(3, 5).astype(int)
            hour = data["Time (HH:MM)"].str.slice(0, 2).astype(int)
        else:
            data, meta = pvlib.iotools.read_epw(path)
            month, day, hour = data["month"], data["day"], data["hour"]
        hour_end_s = (_MONTH_START_DAY[month.to_numpy() - 1] + day.to_numpy() - 1) * DAY_S + hour.to_numpy() * _HOUR_S
        site = {key: float(meta[key]) for key in ("latitude", "longitude", "altitude", "TZ")}
        columns = {name: data[name].to_numpy(dtype=float) for name in ("temp_air", "ghi", "dni", "dhi")}
    except (KeyError, ValueError, IndexError, TypeError, AttributeError) as exc:  # what pvlib's parsers raise on another format
        raise ValueError(f"{path}: not a readable {file_format.upper()} file ({type(exc).__name__}: {exc})") from None
    if len(data) != 8760 or len(np.unique(hour_end_s)) != 8760:
        raise ValueError(f"{path}: expected 8760 distinct hourly records of a 365-day typical year, got {len(data)}")
    for key, value in site.items():
        if not np.isfinite(value):
            raise ValueError(f"{path}: the header's {key} is {value}")
    for name, values in columns.items():
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            where = ", ".join(f"record {i + 1} ({month.iloc[i]:02d}-{day.iloc[i]:02d} hour {hour.iloc[i]})" for i in bad[:3])
            raise ValueError(f"{path}: {name}: {bad.size} value(s) not a finite number: {where}{', ...' if bad.size > 3 else ''}")
        values.flags.writeable = False
    hour_end_s.flags.writeable = False
    return HourlyWeather(
        latitude_deg=site["latitude"],
        longitude_deg=site["longitude"],
        altitude_m=site["altitude"],
        utc_offset_h=site["TZ"],
        hour_end_s=hour_end_s,
        temperature_C=columns["temp_air"],
        ghi_W_m2=columns["ghi"],
        dni_W_m2=columns["dni"],
        dhi_W_m2=columns["dhi"],
    )


def seconds_into_typical_year(moment: dt.datetime) -> float:
    """Time of ``moment``'s month, day and time of day on the 365-day typical year, s (29 Feb -> 28 Feb)."""
    day = min(moment.day, 28) if moment.month == 2 else moment.day
    return float(
        (_MONTH_START_DAY[moment.month - 1] + day - 1) * DAY_S + moment.hour * _HOUR_S + moment.minute * 60.0 + moment.second + moment.microsecond * 1e-6
    )


def weather_disturbances(scenario: Scenario, steps: int) -> Disturbances:
    """Disturbances of ``scenario`` for ``steps`` sampling intervals from ``scenario.start``, from its hourly weather file.

    ``dmpc.plant.disturbances.disturbances_for`` picks this or the measured data by ``weather.format``.
    """
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    try:
        weather = read_hourly_weather(scenario.resolve_weather_file(), scenario.weather.format)
    except ValueError as exc:
        raise ScenarioError(scenario.source, [f"weather.file: {exc}"]) from None
    substeps, substep_s = quadrature(scenario.sampling_s)
    typical_s = (seconds_into_typical_year(scenario.start) + (np.arange(steps * substeps) + 0.5) * substep_s) % TYPICAL_YEAR_S

    temperature_C = np.interp(typical_s, weather.hour_end_s, weather.temperature_C, period=TYPICAL_YEAR_S)
    facade = _facade_irradiance(weather, typical_s, temperature_C, [r.facade_azimuth_deg for r in scenario.rooms])
    return assemble_disturbances(scenario, steps, interval_means(temperature_C, steps) + 273.15, interval_means(facade, steps))


def _facade_irradiance(weather: HourlyWeather, typical_s: np.ndarray, temperature_C: np.ndarray, facade_azimuths_deg: list[float]) -> np.ndarray:
    """(n_facades, n_points) total irradiance on vertical facades at the typical-year times, W/m2."""
    mid_hour_s = weather.hour_end_s - 0.5 * _HOUR_S

    def irradiance(hourly_mean: np.ndarray) -> np.ndarray:
        return np.interp(typical_s, mid_hour_s, hourly_mean, period=TYPICAL_YEAR_S)

    year_start = pd.Timestamp(_REFERENCE_YEAR, 1, 1, tz=dt.timezone(dt.timedelta(hours=weather.utc_offset_h)))
    times = pd.DatetimeIndex(year_start + pd.to_timedelta(typical_s, unit="s"))
    return transpose_to_facades(
        times,
        weather.latitude_deg,
        weather.longitude_deg,
        weather.altitude_m,
        temperature_C,
        irradiance(weather.ghi_W_m2),
        irradiance(weather.dni_W_m2),
        irradiance(weather.dhi_W_m2),
        facade_azimuths_deg,
    )
