"""Disturbances from real weather files: energy-preserving interval means, facades, schedule, doors."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pandas as pd
import pvlib
import pytest

from dmpc.plant.disturbances import disturbances_for
from dmpc.plant.weather import DAY_S, read_hourly_weather
from dmpc.scenarios.schema import load_scenario

SAN_FRANCISCO_EPW = Path(__file__).resolve().parents[2] / "shared/data/weather/USA_CA_San.Francisco.Intl.AP.724940_TMY3.epw"
JANUARY_DAYS = 31
MONDAY = dt.datetime(1999, 1, 4)  # a Monday in January


def six_rooms(**changes):
    scenario = load_scenario("six_rooms")
    for name, value in changes.items():
        setattr(scenario, name, value)
    return scenario


def intervals(scenario, hours: float) -> int:
    return int(round(hours * 3600.0 / scenario.sampling_s))


@pytest.fixture(scope="module")
def january():
    """Greensboro (pvlib's TMY3), all of January at 15 min."""
    scenario = six_rooms(start=dt.datetime(1999, 1, 1), sampling_s=900.0)
    weather = read_hourly_weather(scenario.resolve_weather_file(), "tmy3")
    return scenario, weather, disturbances_for(scenario, intervals(scenario, 24 * JANUARY_DAYS))


def test_january_mean_temperature_matches_the_files_hourly_mean(january):
    _, weather, disturbances = january
    in_january = weather.hour_end_s <= JANUARY_DAYS * DAY_S
    assert disturbances.outdoor_temperature_K.mean() - 273.15 == pytest.approx(weather.temperature_C[in_january].mean(), abs=0.01)


def test_daily_temperature_integral_equals_the_integral_of_the_hourly_points(january):
    scenario, weather, disturbances = january
    order = np.argsort(weather.hour_end_s)
    labels_s = np.concatenate([[0.0], weather.hour_end_s[order]])
    temperature_C = np.concatenate([[weather.temperature_C[order][-1]], weather.temperature_C[order]])  # 24:00 on 31 Dec = 1 Jan 00:00
    per_day = intervals(scenario, 24)
    for day in (0, 9, 30):
        hours = slice(24 * day, 24 * day + 25)
        hourly_integral_Ks = np.trapezoid(temperature_C[hours], labels_s[hours])
        interval_integral_Ks = (disturbances.outdoor_temperature_K[day * per_day : (day + 1) * per_day] - 273.15).sum() * scenario.sampling_s
        assert interval_integral_Ks == pytest.approx(hourly_integral_Ks, rel=1e-9, abs=1e-3)


def test_interval_means_do_not_depend_on_the_sampling_period():
    quarter_hours = disturbances_for(six_rooms(sampling_s=900.0), 96)
    hours = disturbances_for(six_rooms(sampling_s=3600.0), 24)
    np.testing.assert_allclose(quarter_hours.outdoor_temperature_K.reshape(24, 4).mean(axis=1), hours.outdoor_temperature_K, rtol=1e-12)
    np.testing.assert_allclose(quarter_hours.facade_irradiance_W_m2.reshape(6, 24, 4).mean(axis=2), hours.facade_irradiance_W_m2, atol=1e-9)


def hourly_facade_irradiance(weather, facade_azimuth_deg: float, hours: int) -> np.ndarray:
    """The file's hourly means transposed at mid-hour, the first ``hours`` hours of the year, W/m2."""
    order = np.argsort(weather.hour_end_s)[:hours]
    times = pd.date_range("2001-01-01 00:30", periods=hours, freq="h", tz=dt.timezone(dt.timedelta(hours=weather.utc_offset_h)))
    sun = pvlib.solarposition.get_solarposition(times, weather.latitude_deg, weather.longitude_deg, weather.altitude_m)
    zenith_deg = sun["apparent_zenith"].to_numpy()
    total = pvlib.irradiance.get_total_irradiance(
        90.0,
        facade_azimuth_deg,
        zenith_deg,
        sun["azimuth"].to_numpy(),
        np.where(zenith_deg < 90.0, weather.dni_W_m2[order], 0.0),
        weather.ghi_W_m2[order],
        weather.dhi_W_m2[order],
        dni_extra=pvlib.irradiance.get_extra_radiation(times).to_numpy(),
        albedo=0.2,
        model="haydavies",
    )["poa_global"]
    return np.clip(np.nan_to_num(np.asarray(total, dtype=float)), 0.0, None)


def test_facade_solar_energy_matches_the_hourly_data(january):
    scenario, weather, disturbances = january
    per_day = intervals(scenario, 24)
    for i, room in enumerate(scenario.rooms):
        hourly_J_m2 = hourly_facade_irradiance(weather, room.facade_azimuth_deg, 24 * JANUARY_DAYS).reshape(JANUARY_DAYS, 24).sum(axis=1) * 3600.0
        interval_J_m2 = disturbances.facade_irradiance_W_m2[i].reshape(JANUARY_DAYS, per_day).sum(axis=1) * scenario.sampling_s
        assert interval_J_m2.sum() == pytest.approx(hourly_J_m2.sum(), rel=0.015), room.id
        if room.facade_azimuth_deg == 180.0:
            np.testing.assert_allclose(interval_J_m2, hourly_J_m2, rtol=0.03)


def test_south_facade_beats_north_at_noon_on_clear_january_days_and_north_gets_no_beam(january):
    scenario, weather, disturbances = january
    south = scenario.room_ids.index("room4")
    north = scenario.room_ids.index("room3")
    assert scenario.rooms[south].facade_azimuth_deg == 180.0 and scenario.rooms[north].facade_azimuth_deg == 0.0
    in_january = weather.hour_end_s <= JANUARY_DAYS * DAY_S
    clear_noon = in_january & (weather.hour_end_s % DAY_S == 13 * 3600.0) & (weather.dni_W_m2 > 600.0)
    clear_days = (weather.hour_end_s[clear_noon] // DAY_S).astype(int)
    assert len(clear_days) >= 5
    per_day = intervals(scenario, 24)
    for day in clear_days:
        noon = slice(day * per_day + intervals(scenario, 12), day * per_day + intervals(scenario, 13))
        assert np.all(disturbances.facade_irradiance_W_m2[south, noon] > 2.0 * disturbances.facade_irradiance_W_m2[north, noon])
    # Sky diffuse on a vertical surface is at most half the horizontal diffuse, ground reflection is albedo/2 * GHI.
    centres_s = (np.arange(disturbances.steps) + 0.5) * scenario.sampling_s
    mid_hours_s = weather.hour_end_s[in_january] - 1800.0
    near = np.abs(centres_s[:, None] - mid_hours_s[None, :]) <= 3600.0 + scenario.sampling_s / 2
    diffuse_bound_W_m2 = np.max(np.where(near, 0.5 * weather.dhi_W_m2[in_january] + 0.1 * weather.ghi_W_m2[in_january], 0.0), axis=1)
    assert np.all(disturbances.facade_irradiance_W_m2[north] <= diffuse_bound_W_m2 + 1.0)
    assert disturbances.facade_irradiance_W_m2[south].max() > 700.0


def test_office_hours_weekends_comfort_lights_and_occupants():
    scenario = six_rooms(start=MONDAY, sampling_s=900.0)
    disturbances = disturbances_for(scenario, intervals(scenario, 7 * 24))
    per_hour = intervals(scenario, 1)

    def hours(day: int, begin_h: float, end_h: float) -> slice:
        return slice(int((24 * day + begin_h) * per_hour), int((24 * day + end_h) * per_hour))

    occupants = np.array([r.occupants for r in scenario.rooms], dtype=float)[:, None]
    comfort = scenario.comfort
    for day in range(5):
        for begin_h, end_h in ((8, 12), (13, 18)):
            office = hours(day, begin_h, end_h)
            assert disturbances.occupied[office].all()
            np.testing.assert_array_equal(disturbances.occupants[:, office], np.broadcast_to(occupants, disturbances.occupants[:, office].shape))
            assert np.all(disturbances.comfort_lower_K[:, office] == comfort.occupied_lower_K)
            assert np.all(disturbances.comfort_upper_K[:, office] == comfort.occupied_upper_K)
            assert np.all(disturbances.illuminance_setpoint_lux[:, office] == 500.0)
        for begin_h, end_h in ((0, 8), (12, 13), (18, 24)):
            away = hours(day, begin_h, end_h)
            assert not disturbances.occupied[away].any()
            assert np.all(disturbances.occupants[:, away] == 0.0)
            assert np.all(disturbances.comfort_lower_K[:, away] == comfort.unoccupied_lower_K)
            assert np.all(disturbances.comfort_upper_K[:, away] == comfort.unoccupied_upper_K)
            assert np.all(disturbances.illuminance_setpoint_lux[:, away] == 0.0)
    weekend = hours(5, 0, 48)
    assert not disturbances.occupied[weekend].any() and np.all(disturbances.occupants[:, weekend] == 0.0)


def test_intervals_partly_in_office_hours_count_by_overlap():
    scenario = six_rooms(start=MONDAY.replace(hour=7, minute=30), sampling_s=3600.0)
    disturbances = disturbances_for(scenario, 6)  # 7:30-8:30, ..., 11:30-12:30, 12:30-13:30
    np.testing.assert_allclose(disturbances.occupants[scenario.room_ids.index("room2")], [1.5, 3.0, 3.0, 3.0, 1.5, 1.5])
    np.testing.assert_array_equal(disturbances.occupied, [False, True, True, True, False, False])


def test_a_presence_profile_sets_the_people_and_office_hours_still_set_the_band():
    """Occupants follow the schedule's ``presence`` shares, averaged exactly over each interval;
    the comfort band, the lights and ``occupied`` keep to office hours (8-12, 13-18)."""
    scenario = six_rooms(start=MONDAY.replace(hour=6, minute=30), sampling_s=3600.0)
    scenario.schedule.presence = [(7.0, 8.0, 0.2), (8.0, 12.0, 0.95), (12.0, 13.0, 0.5), (13.0, 17.0, 0.95), (17.0, 18.0, 0.3)]
    scenario.schedule.presence_other_days = [(9.0, 12.0, 0.1)]
    disturbances = disturbances_for(scenario, 6 * 24)  # Monday 6:30 to Sunday 6:30, hourly
    room2 = disturbances.occupants[scenario.room_ids.index("room2")] / scenario.rooms[scenario.room_ids.index("room2")].occupants
    # 6:30-7:30, 7:30-8:30, 8:30-9:30, 11:30-12:30, 12:30-13:30, 16:30-17:30, 17:30-18:30, 18:30-19:30 on Monday
    monday = {0: 0.5 * 0.2, 1: 0.5 * 0.2 + 0.5 * 0.95, 2: 0.95, 5: (0.95 + 0.5) / 2, 6: (0.5 + 0.95) / 2, 10: (0.95 + 0.3) / 2, 11: 0.5 * 0.3, 12: 0.0}
    np.testing.assert_allclose([room2[k] for k in monday], list(monday.values()), rtol=0, atol=1e-12)
    saturday = 5 * 24 - 6.5  # hours from the start to Saturday 0:00
    index = {h: int(saturday + h) for h in (8.5, 9.5, 11.5, 12.5)}  # the intervals starting 8:30, 9:30, 11:30, 12:30
    np.testing.assert_allclose([room2[index[h]] for h in index], [0.05, 0.1, 0.05, 0.0], rtol=0, atol=1e-12)
    assert disturbances.occupied[2] and not disturbances.occupied[0] and not disturbances.occupied[6]  # 8:30, 6:30, 12:30
    np.testing.assert_array_equal(disturbances.illuminance_setpoint_lux[:, 6], 0.0)  # lunch: some people, no band, no lights


def test_doors_follow_their_rule():
    scenario = six_rooms(start=MONDAY, sampling_s=900.0)
    scenario.couplings[0].door.open = "never"
    scenario.couplings[1].door.open = "always"
    assert scenario.couplings[2].door.open == "occupied" and scenario.couplings[4].door is None
    disturbances = disturbances_for(scenario, intervals(scenario, 48))
    assert disturbances.door_open.shape == (len(scenario.couplings), disturbances.steps)
    assert np.all(disturbances.door_open[0] == 0.0)
    assert np.all(disturbances.door_open[1] == 1.0)
    np.testing.assert_array_equal(disturbances.door_open[2], disturbances.occupied.astype(float))
    assert np.all(disturbances.door_open[4] == 0.0)
    night = slice(0, intervals(scenario, 8))
    assert np.all(disturbances.door_open[2, night] == 0.0)
    assert np.all(disturbances.door_open[2, intervals(scenario, 9) : intervals(scenario, 10)] == 1.0)


def test_window_slices_every_signal_and_moves_the_start():
    scenario = six_rooms()
    disturbances = disturbances_for(scenario, 200)
    window = disturbances.window(10, 96)
    assert window.steps == 96 and window.room_ids == disturbances.room_ids
    assert window.start == scenario.start + dt.timedelta(seconds=10 * scenario.sampling_s)
    for name in (
        "outdoor_temperature_K",
        "facade_irradiance_W_m2",
        "occupants",
        "illuminance_setpoint_lux",
        "comfort_lower_K",
        "comfort_upper_K",
        "door_open",
        "occupied",
    ):
        np.testing.assert_array_equal(getattr(window, name), getattr(disturbances, name)[..., 10:106], err_msg=name)
    np.testing.assert_array_equal(window.window(5, 3).outdoor_temperature_K, disturbances.outdoor_temperature_K[15:18])
    with pytest.raises(ValueError, match="not inside"):
        disturbances.window(150, 96)
    with pytest.raises(ValueError):
        disturbances.outdoor_temperature_K[0] = 0.0


def test_the_weather_wraps_around_the_year_end_and_ignores_the_year():
    scenario = six_rooms(start=dt.datetime(1999, 12, 31, 20, 0), sampling_s=900.0)
    new_years_eve = disturbances_for(scenario, 48)
    new_year = disturbances_for(six_rooms(start=dt.datetime(2000, 1, 1), sampling_s=900.0), 32)
    np.testing.assert_allclose(new_years_eve.outdoor_temperature_K[16:], new_year.outdoor_temperature_K, rtol=1e-12)
    np.testing.assert_allclose(new_years_eve.facade_irradiance_W_m2[:, 16:], new_year.facade_irradiance_W_m2, atol=1e-9)
    # The typical year splices months of different years: Greensboro's 31 Dec 24:00 (1980) is 2.2 degC,
    # 1 Jan 01:00 (1988) is 10.0 degC; the first hour of the year ramps linearly from one to the other.
    weather = read_hourly_weather(scenario.resolve_weather_file(), "tmy3")
    year_end_C = weather.temperature_C[np.argmax(weather.hour_end_s)]
    first_hour_C = weather.temperature_C[np.argmin(weather.hour_end_s)]
    ramp = year_end_C + (first_hour_C - year_end_C) * np.array([0.125, 0.375, 0.625, 0.875])
    np.testing.assert_allclose(new_years_eve.outdoor_temperature_K[16:20] - 273.15, ramp, atol=1e-9)
    other_year = disturbances_for(six_rooms(start=dt.datetime(2005, 12, 31, 20, 0), sampling_s=900.0), 48)
    np.testing.assert_array_equal(other_year.outdoor_temperature_K, new_years_eve.outdoor_temperature_K)


def test_san_francisco_epw_january(monkeypatch):
    if not SAN_FRANCISCO_EPW.is_file():
        pytest.skip(f"the paper's San Francisco EPW is not at {SAN_FRANCISCO_EPW} (it lives in shared/, not in the project)")
    monkeypatch.setenv("DMPC_WEATHER_DIR", str(SAN_FRANCISCO_EPW.parent))
    scenario = load_scenario("six_rooms_san_francisco")
    scenario.start = dt.datetime(1999, 1, 1)
    weather = read_hourly_weather(scenario.resolve_weather_file(), "epw")
    in_january = weather.hour_end_s <= JANUARY_DAYS * DAY_S
    hourly_C = weather.temperature_C[in_january]
    assert (hourly_C.min(), hourly_C.mean(), hourly_C.max()) == pytest.approx((2.2, 9.6, 16.7), abs=0.01)
    disturbances = disturbances_for(scenario, intervals(scenario, 24 * JANUARY_DAYS))
    temperature_C = disturbances.outdoor_temperature_K - 273.15
    assert temperature_C.mean() == pytest.approx(9.6, abs=0.02)
    assert 2.2 <= temperature_C.min() < 2.5 and 16.4 < temperature_C.max() <= 16.7
    south = scenario.room_ids.index("room4")
    north = scenario.room_ids.index("room3")
    assert disturbances.facade_irradiance_W_m2[south].sum() > 2.0 * disturbances.facade_irradiance_W_m2[north].sum()
