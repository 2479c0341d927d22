"""Replaying a scenario from measured data: the CSV format, its errors, the generator and the example."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dmpc import api
from dmpc.cli import main as dmpc_main
from dmpc.coordinator.closed_loop import run_closed_loop
from dmpc.plant.measured import MeasurementError
from dmpc.plant.measurements_from_run import main as measured_main, measurements_from_run
from dmpc.plant.disturbances import disturbances_for
from dmpc.plant.weather import TYPICAL_YEAR_S, read_hourly_weather, seconds_into_typical_year
from dmpc.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict

EXAMPLES = Path(__file__).resolve().parents[1] / "scenarios" / "examples"
EXAMPLE = EXAMPLES / "six_rooms_measured.toml"
EXAMPLE_CSV = EXAMPLES / "measured_week.csv"
ARRAYS = (
    "outdoor_temperature_K",
    "facade_irradiance_W_m2",
    "occupants",
    "illuminance_setpoint_lux",
    "comfort_lower_K",
    "comfort_upper_K",
    "door_open",
    "occupied",
)


@pytest.fixture(scope="module")
def example():
    return load_scenario(EXAMPLE)


@pytest.fixture(scope="module")
def six_rooms():
    return load_scenario("six_rooms")


@pytest.fixture(scope="module")
def example_rows() -> pd.DataFrame:
    """The first 13 rows of the example CSV (08:00 to 09:30 on 4 Jan 1999, six intervals), as text."""
    return pd.read_csv(EXAMPLE_CSV, comment="#", dtype=str, keep_default_na=False).iloc[:13].reset_index(drop=True)


def scenario_with(tmp_path: Path, rows: pd.DataFrame | str, base=None, **changes):
    """The six-room scenario replaying ``rows`` (written to a CSV in tmp_path); ``changes``: top-level
    fields, or ``weather_<field>`` for [weather] fields."""
    path = tmp_path / "measurements.csv"
    path.write_text(rows if isinstance(rows, str) else rows.to_csv(index=False), encoding="utf-8")
    data = (base or load_scenario("six_rooms")).model_dump(mode="json")
    data["weather"] = {"format": "measurements", "file": path.name}
    for name, value in changes.items():
        if name.startswith("weather_"):
            data["weather"][name[len("weather_") :]] = value
        else:
            data[name] = value
    return scenario_from_dict(data, source="test", source_dir=str(tmp_path))


def problems_of(scenario, steps: int = 4) -> list[str]:
    with pytest.raises(MeasurementError) as info:
        disturbances_for(scenario, steps)
    assert isinstance(info.value, ScenarioError)
    return info.value.problems


def the_problem(scenario, starts: str, steps: int = 4) -> str:
    problems = problems_of(scenario, steps)
    matching = [p for p in problems if p.startswith(starts)]
    assert matching, problems
    return matching[0]


# -- the example -------------------------------------------------------------------------------


def test_example_csv_is_small_and_covers_the_run_plus_the_horizon(example):
    assert EXAMPLE_CSV.stat().st_size < 300_000
    assert example.weather.format == "measurements"
    assert example.resolve_weather_file() == EXAMPLE_CSV
    disturbances_for(example, example.steps + example.horizon_steps)  # no error: the data cover it
    with pytest.raises(MeasurementError, match="missing 1999-01-07T08:00:00 to 1999-01-07T08:15:00"):
        disturbances_for(example, example.steps + example.horizon_steps + 1)


def test_example_replays_the_weather_file_runs_disturbances(example, six_rooms):
    """The example is made from a rule-based run of six_rooms: the same interval means, door states, schedule."""
    steps = example.steps + example.horizon_steps
    measured, weather = disturbances_for(example, steps), disturbances_for(six_rooms, steps)
    np.testing.assert_allclose(measured.outdoor_temperature_K, weather.outdoor_temperature_K, rtol=1e-9)  # written in degC
    np.testing.assert_allclose(measured.facade_irradiance_W_m2, weather.facade_irradiance_W_m2, rtol=1e-6, atol=1e-6)
    for name in ARRAYS[2:]:
        np.testing.assert_array_equal(getattr(measured, name), getattr(weather, name), err_msg=name)


def test_example_runs_rule_based(example):
    result = run_closed_loop(example, "rule-based", steps=4)
    assert len(result.timeseries) == 4
    assert result.timeseries["outdoor_temperature_K"].iloc[0] == pytest.approx(273.225)
    assert np.isfinite(result.timeseries.filter(regex=r"^room\d\.air_temperature_K$").to_numpy()).all()


@pytest.mark.slow  # six NLPs per step, like the MPC runs of test_closed_loop
def test_example_runs_decentralized(example):
    short = example.model_copy(deep=True)
    short.horizon_steps = 24  # 6 h: the measured weather is read all the same, the solves three times faster
    result = run_closed_loop(short, "decentralized", steps=2)
    assert len(result.timeseries) == 2
    assert not any(e["event"] == "solver_failure" for e in result.events)
    assert np.isfinite(result.timeseries.filter(regex=r"^room\d\.air_temperature_K$").to_numpy()).all()


def test_weather_file_scenarios_dump_as_before(six_rooms, example):
    assert six_rooms.model_dump(mode="json")["weather"] == {"format": "tmy3", "file": "723170TYA.CSV"}
    assert example.model_dump(mode="json")["weather"] == {"format": "measurements", "file": "measured_week.csv"}


# -- the generator: a CSV made from a weather-file run gives back that run ----------------------


@pytest.fixture(scope="module")
def weather_run(tmp_path_factory, six_rooms):
    steps = 8
    out = tmp_path_factory.mktemp("run")
    run = api.run(six_rooms, "rule-based", days=(steps + six_rooms.horizon_steps) * six_rooms.sampling_s / 86400.0, out=out, plots=False)
    return out, run.timeseries, steps


def test_generator_writes_a_csv_that_replays_the_run(weather_run, tmp_path, six_rooms, capsys):
    run_dir, timeseries, steps = weather_run
    csv_path = tmp_path / "from_run.csv"
    assert measured_main(["--from-run", str(run_dir), "--out", str(csv_path)]) == 0
    assert "wrote" in capsys.readouterr().out
    header = [line for line in csv_path.read_text().splitlines() if not line.startswith("#")][0].split(",")
    assert header == (
        ["timestamp", "outdoor_temperature_K"] + [f"room{i}.facade_irradiance_W_m2" for i in range(1, 7)] + [f"room{i}.occupants" for i in range(1, 7)]
    )
    replay = scenario_with(tmp_path, csv_path.read_text(), duration_days=steps * 900.0 / 86400.0)
    n = len(timeseries)
    measured = disturbances_for(replay, n)
    np.testing.assert_allclose(measured.outdoor_temperature_K, timeseries["outdoor_temperature_K"], rtol=1e-6)
    for r, room in enumerate(replay.room_ids):
        np.testing.assert_allclose(measured.facade_irradiance_W_m2[r], timeseries[f"{room}.facade_irradiance_W_m2"], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(measured.occupants[r], timeseries[f"{room}.occupants"], rtol=1e-12)
    weather = disturbances_for(six_rooms, n)
    np.testing.assert_array_equal(measured.illuminance_setpoint_lux, weather.illuminance_setpoint_lux)
    np.testing.assert_array_equal(measured.door_open, weather.door_open)
    # and the replayed closed loop is the recorded one
    replayed = run_closed_loop(replay, "rule-based", steps=steps).timeseries
    for column in ("outdoor_temperature_K", "room4.facade_irradiance_W_m2", "room4.air_temperature_K", "room4.heat_convector_W"):
        np.testing.assert_allclose(replayed[column], timeseries[column].iloc[:steps], rtol=1e-6, atol=1e-6, err_msg=column)


def test_generator_celsius_and_doors(weather_run, six_rooms):
    _, timeseries, _ = weather_run
    table = measurements_from_run(timeseries, six_rooms, celsius=True, doors=True)
    assert "outdoor_temperature_C" in table and "outdoor_temperature_K" not in table
    assert table["outdoor_temperature_C"].iloc[0] == pytest.approx(timeseries["outdoor_temperature_K"].iloc[0] - 273.15)
    doors = [c for c in table if c.startswith("door_open:")]
    assert doors == ["door_open:room1-room2", "door_open:room3-room4", "door_open:room5-room6", "door_open:room1-room3", "door_open:room4-room6"]
    # each interval held: its start and 1 s before its end, then the end of the run
    assert list(table["timestamp"].iloc[:3]) == ["1999-01-04T08:00:00", "1999-01-04T08:14:59", "1999-01-04T08:15:00"]
    assert len(table) == 2 * len(timeseries) + 1


def test_generator_refuses_a_directory_without_a_run(tmp_path, capsys):
    assert measured_main(["--from-run", str(tmp_path), "--out", str(tmp_path / "x.csv")]) == 2
    assert "no timeseries.csv" in capsys.readouterr().err


# -- units, GHI/DNI/DHI, UTC offsets, measured occupants and doors ------------------------------


def test_celsius_is_converted(tmp_path, example_rows):
    in_kelvin = example_rows.rename(columns={"outdoor_temperature_C": "outdoor_temperature_K"})
    in_kelvin["outdoor_temperature_K"] = (example_rows["outdoor_temperature_C"].astype(float) + 273.15).map(repr)
    (tmp_path / "c").mkdir(), (tmp_path / "k").mkdir()
    celsius = disturbances_for(scenario_with(tmp_path / "c", example_rows), 6)
    kelvin = disturbances_for(scenario_with(tmp_path / "k", in_kelvin), 6)
    np.testing.assert_allclose(celsius.outdoor_temperature_K, kelvin.outdoor_temperature_K, rtol=1e-14)
    assert celsius.outdoor_temperature_K[0] == pytest.approx(0.075 + 273.15)


def test_samples_of_any_spacing_are_interpolated_linearly(tmp_path, example_rows):
    rows = pd.DataFrame(
        {
            "timestamp": ["1999-01-04T08:00:00", "1999-01-04T08:10:00", "1999-01-04T09:00:00"],
            "outdoor_temperature_K": ["270", "272", "282"],
            **{f"room{i}.facade_irradiance_W_m2": ["0", "0", "0"] for i in range(1, 7)},
        }
    )
    d = disturbances_for(scenario_with(tmp_path, rows), 4)
    # 08:00-08:10 ramps 270 -> 272, then 0.2 K/min: exact means of the piecewise-linear signal
    expected = [(10 * 271 + 5 * 272.5) / 15, 274.5, 277.5, 280.5]
    np.testing.assert_allclose(d.outdoor_temperature_K, expected, rtol=1e-12)


def test_ghi_dni_dhi_are_transposed_like_the_weather_path(tmp_path, six_rooms):
    """Half-hourly GHI/DNI/DHI and temperature on the TMY3 file's own interpolation reproduce its facades."""
    start = dt.datetime(2001, 1, 1, 8, 0)  # a Monday; the weather path's solar position uses 2001 too
    scenario = six_rooms.model_copy(update={"start": start})
    weather = read_hourly_weather(scenario.resolve_weather_file(), "tmy3")
    stamps = pd.date_range("2001-01-01 07:00", "2001-01-02 09:00", freq="30min")
    typical_s = np.array([seconds_into_typical_year(t.to_pydatetime()) for t in stamps])
    mid_hour_s = weather.hour_end_s - 1800.0
    rows = pd.DataFrame(
        {
            "timestamp": [t.isoformat() for t in stamps],
            "outdoor_temperature_C": np.interp(typical_s, weather.hour_end_s, weather.temperature_C, period=TYPICAL_YEAR_S),
            **{f"{name}_W_m2": np.interp(typical_s, mid_hour_s, getattr(weather, f"{name}_W_m2"), period=TYPICAL_YEAR_S) for name in ("ghi", "dni", "dhi")},
        }
    )
    rows["room4.facade_irradiance_W_m2"] = 0.0  # a measured facade beside transposed ones
    replay = scenario_with(
        tmp_path,
        rows.to_csv(index=False, float_format="%.17g"),
        base=scenario,
        weather_latitude_deg=weather.latitude_deg,
        weather_longitude_deg=weather.longitude_deg,
        weather_altitude_m=weather.altitude_m,
        weather_utc_offset_h=weather.utc_offset_h,
    )
    measured, expected = disturbances_for(replay, 96), disturbances_for(scenario, 96)
    np.testing.assert_allclose(measured.outdoor_temperature_K, expected.outdoor_temperature_K, rtol=1e-12)
    others = [0, 1, 2, 4, 5]
    np.testing.assert_allclose(measured.facade_irradiance_W_m2[others], expected.facade_irradiance_W_m2[others], rtol=1e-6, atol=1e-6)
    assert expected.facade_irradiance_W_m2[3].max() > 100.0 and measured.facade_irradiance_W_m2[3].max() == 0.0


def test_ghi_without_the_site_names_the_missing_fields(tmp_path, example_rows):
    rows = example_rows.drop(columns=[f"room{i}.facade_irradiance_W_m2" for i in (2, 5)])
    for name in ("ghi_W_m2", "dni_W_m2", "dhi_W_m2"):
        rows[name] = "100"
    problem = the_problem(scenario_with(tmp_path, rows, weather_latitude_deg=36.1), "weather.longitude_deg")
    assert "weather.utc_offset_h" in problem and "latitude" not in problem


def test_timestamps_with_utc_offsets_are_placed_on_local_standard_time(tmp_path, example_rows):
    standard = [dt.datetime.fromisoformat(t) for t in example_rows["timestamp"]]
    winter, summer = (dt.timezone(dt.timedelta(hours=h)) for h in (1, 2))
    shifted = example_rows.copy()
    # first half in standard time (+01:00), second half as a summer-time clock would write it (+02:00)
    shifted["timestamp"] = [
        (t.replace(tzinfo=winter) if i < 6 else (t + dt.timedelta(hours=1)).replace(tzinfo=summer)).isoformat() for i, t in enumerate(standard)
    ]
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    naive = disturbances_for(scenario_with(tmp_path / "a", example_rows), 6)
    aware = disturbances_for(scenario_with(tmp_path / "b", shifted, weather_utc_offset_h=1.0), 6)
    np.testing.assert_array_equal(aware.outdoor_temperature_K, naive.outdoor_temperature_K)
    assert "weather.utc_offset_h" in the_problem(scenario_with(tmp_path / "b", shifted), "weather.utc_offset_h")


def test_measured_occupants_and_doors_replace_the_schedule(tmp_path, example_rows, six_rooms):
    rows = example_rows.copy()
    rows["room1.occupants"] = ["0"] * 6 + ["4"] * 7
    rows["door_open:room2-room1"] = "0"  # either room order
    d = disturbances_for(scenario_with(tmp_path, rows), 6)
    schedule = disturbances_for(six_rooms, 6)
    assert d.occupants[0, 0] == 0.0 and d.illuminance_setpoint_lux[0, 0] == 0.0  # nobody there: no light needed
    assert d.occupants[0, 2] == 0.0  # the 1 s ramp 08:44:59-08:45:00 lies outside the interval's averaging points
    assert d.occupants[0, 3] == 4.0 and d.illuminance_setpoint_lux[0, 3] == 500.0
    assert d.door_open[0].max() == 0.0 and schedule.door_open[0].min() == 1.0
    np.testing.assert_array_equal(d.door_open[1:], schedule.door_open[1:])
    np.testing.assert_array_equal(d.occupants[1:], schedule.occupants[1:])
    np.testing.assert_array_equal(d.comfort_lower_K, schedule.comfort_lower_K)  # comfort follows the operating hours
    # without occupants columns, the schedule's
    no_people = example_rows.drop(columns=[c for c in example_rows if c.endswith(".occupants")])
    (tmp_path / "s").mkdir()
    np.testing.assert_array_equal(disturbances_for(scenario_with(tmp_path / "s", no_people), 6).occupants, schedule.occupants)


def test_ignore_columns_skips_other_data(tmp_path, example_rows):
    rows = example_rows.copy()
    rows["relative_humidity_percent"] = "40"
    assert "weather.ignore_columns" in the_problem(scenario_with(tmp_path, rows), "relative_humidity_percent: unknown column")
    disturbances_for(scenario_with(tmp_path, rows, weather_ignore_columns=["relative_humidity_percent"]), 4)
    assert "no column 'wind'" in the_problem(
        scenario_with(tmp_path, rows, weather_ignore_columns=["relative_humidity_percent", "wind"]), "weather.ignore_columns"
    )


# -- bad input: one clear line per problem -------------------------------------------------------


def test_missing_values_name_the_column_and_the_first_timestamps(tmp_path, example_rows):
    rows = example_rows.copy()
    rows.loc[3:7, "room3.occupants"] = ""
    rows.loc[5, "room3.occupants"] = "NaN"
    problem = the_problem(scenario_with(tmp_path, rows), "room3.occupants:")
    assert "5 missing values" in problem
    assert "first at 1999-01-04T08:29:59, 1999-01-04T08:30:00, 1999-01-04T08:44:59, ..." in problem


def test_missing_values_outside_the_replayed_period_do_not_matter(tmp_path, example_rows):
    rows = example_rows.copy()
    rows.loc[11:, "room3.occupants"] = ""  # 09:29:59 and 09:30
    disturbances_for(scenario_with(tmp_path, rows), 5)  # 08:00 to 09:15
    assert "2 missing values within" in the_problem(scenario_with(tmp_path, rows), "room3.occupants:", steps=6)


def test_unsorted_timestamps_are_named(tmp_path, example_rows):
    rows = example_rows.copy()
    rows.iloc[[4, 5]] = rows.iloc[[5, 4]].to_numpy()
    problem = the_problem(scenario_with(tmp_path, rows), "timestamp: not sorted")
    assert "1999-01-04T08:30:00 (line 7) after 1999-01-04T08:44:59 (line 6)" in problem


def test_duplicate_timestamps_are_named(tmp_path, example_rows):
    rows = example_rows.copy()
    rows.loc[5, "timestamp"] = rows.loc[4, "timestamp"]
    problem = the_problem(scenario_with(tmp_path, rows), "timestamp: 1 duplicate time:")
    assert "1999-01-04T08:30:00 (lines 6 and 7)" in problem and "daylight saving" in problem


def test_unreadable_timestamps_and_values_are_named(tmp_path, example_rows):
    rows = example_rows.copy()
    rows.loc[2, "timestamp"] = "04.01.1999 08:15"
    assert "line 4 '04.01.1999 08:15'" in the_problem(scenario_with(tmp_path, rows), "timestamp: 1 value not in ISO 8601")
    rows = example_rows.copy()
    rows.loc[1, "room1.facade_irradiance_W_m2"] = "sunny"
    assert "'sunny' at 1999-01-04T08:14:59" in the_problem(scenario_with(tmp_path, rows), "room1.facade_irradiance_W_m2: 1 value not a number")


@pytest.mark.parametrize(
    "old, new, expected",
    [
        ("outdoor_temperature_C", "outdoor_temperature", "outdoor_temperature: no unit suffix; write outdoor_temperature_K (or _C)"),
        ("outdoor_temperature_C", "outdoor_temperature_F", "outdoor_temperature_F: unknown unit 'F' (known: K, C)"),
        ("room2.facade_irradiance_W_m2", "room2.facade_irradiance", "room2.facade_irradiance: no unit suffix; write room2.facade_irradiance_W_m2"),
        ("room2.facade_irradiance_W_m2", "room2.facade_irradiance_kW_m2", "room2.facade_irradiance_kW_m2: unknown unit 'kW_m2' (known: W_m2)"),
        ("room2.occupants", "room9.occupants", "room9.occupants: unknown room 'room9' (the scenario has room1, room2, room3, room4, room5, room6)"),
        ("room2.occupants", "room2.people", "room2.people: unknown quantity 'people' for a room"),
        ("door_open:room1-room2", "door_open:room3-room5", "door_open:room3-room5: the wall between room3 and room5 has no door"),
        ("door_open:room1-room2", "door_open:room1-room6", "door_open:room1-room6: rooms 'room1' and 'room6' share no wall"),
    ],
)
def test_bad_columns_are_named(tmp_path, example_rows, old, new, expected):
    problems = problems_of(scenario_with(tmp_path, example_rows.rename(columns={old: new})))
    assert any(p.startswith(expected) for p in problems), problems


def test_a_room_without_irradiance_is_named(tmp_path, example_rows):
    rows = example_rows.drop(columns=["room2.facade_irradiance_W_m2"])
    problem = the_problem(scenario_with(tmp_path, rows), "room2.facade_irradiance_W_m2: no irradiance for room(s) room2")
    assert "ghi_W_m2, dni_W_m2 and dhi_W_m2" in problem


def test_implausible_values_suggest_a_unit_mix_up(tmp_path, example_rows):
    rows = example_rows.copy()
    rows["outdoor_temperature_C"] = "273.2"  # kelvin under a Celsius name
    assert "(is the unit right?)" in the_problem(scenario_with(tmp_path, rows), "outdoor_temperature_C: 9 values outside -73.15 to 66.85 C")
    rows = example_rows.copy()
    rows["door_open:room1-room2"] = "2"
    the_problem(scenario_with(tmp_path, rows), "door_open:room1-room2: 9 values outside 0 to 1:")


def test_data_not_covering_the_run_says_which_period_is_missing(tmp_path, example_rows):
    problem = the_problem(scenario_with(tmp_path, example_rows), "timestamp: the data cover", steps=8)
    assert "1999-01-04T08:00:00 to 1999-01-04T09:30:00" in problem
    assert "96-step prediction horizon" in problem
    assert problem.endswith("missing 1999-01-04T09:30:00 to 1999-01-04T10:00:00")
    early = scenario_with(tmp_path, example_rows, start="1999-01-04T07:30:00")
    assert the_problem(early, "timestamp:").endswith("missing 1999-01-04T07:30:00 to 1999-01-04T08:00:00 (the run's start lies before the first timestamp)")


def test_the_year_is_not_ignored(tmp_path, example_rows):
    next_year = scenario_with(tmp_path, example_rows, start="2000-01-04T08:00:00")
    problem = the_problem(next_year, "timestamp: the data cover 1999-01-04T08:00:00 to 1999-01-04T09:30:00")
    assert problem.endswith(
        "missing 2000-01-04T08:00:00 to 2000-01-04T09:00:00; the data and the run do not overlap (measurements are matched by their full date, year included)"
    )


def test_every_problem_is_reported_at_once(tmp_path, example_rows):
    rows = example_rows.rename(columns={"outdoor_temperature_C": "outdoor_temperature", "room1.occupants": "room7.occupants"})
    rows.loc[2, "room3.occupants"] = ""
    with pytest.raises(ScenarioError) as info:
        disturbances_for(scenario_with(tmp_path, rows), 4)
    fields = [p.split(":")[0] for p in info.value.problems]
    assert fields == ["outdoor_temperature", "room7.occupants", "room3.occupants"], info.value.problems
    assert "3 problems\n  outdoor_temperature" in str(info.value)


def test_measurement_fields_belong_to_measurements_only(six_rooms):
    data = six_rooms.model_dump(mode="json")
    data["weather"]["latitude_deg"] = 36.1
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data)
    assert info.value.problems == ['weather.latitude_deg: only for format = "measurements" (a TMY3 file carries its own site and columns)']
    data["weather"].update(format="measurements", latitude_deg=120.0)
    with pytest.raises(ScenarioError, match=r"weather.latitude_deg: Input should be less than or equal to 90"):
        scenario_from_dict(data)


def test_dmpc_run_prints_the_problems_and_exits_2(tmp_path, example_rows, capsys):
    rows = example_rows.copy()
    rows.loc[5, "timestamp"] = rows.loc[4, "timestamp"]
    scenario = scenario_with(tmp_path, rows)
    (tmp_path / "bad.toml").write_text(f'extends = "{EXAMPLE}"\n[weather]\nfile = "measurements.csv"\n', encoding="utf-8")
    assert scenario.weather.file == "measurements.csv"
    assert dmpc_main(["run", str(tmp_path / "bad.toml"), "--strategy", "rule-based", "--days", "0.05", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "measurements.csv" in err and "timestamp: 1 duplicate time: 1999-01-04T08:30:00" in err
