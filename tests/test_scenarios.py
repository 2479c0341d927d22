"""The scenario format: the packaged six-room building, `extends`, whole-file validation, schema export, `dmpc check`."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import pytest

from dmpc.cli import main
from dmpc.scenarios.schema import SCENARIO_DIR, Scenario, ScenarioError, load_scenario, scenario_from_dict, scenario_json_schema

SHARED_WEATHER_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "weather"  # ../shared beside the project
SAN_FRANCISCO_EPW = "USA_CA_San.Francisco.Intl.AP.724940_TMY3.epw"

# A complete, valid two-room scenario; each broken variant below changes it in one or more places.
TINY = """\
name = "tiny"
start = 1999-01-04T08:00:00

[weather]
format = "tmy3"
file = "723170TYA.CSV"

[[rooms]]
id = "a"
floor_area_m2 = 20.0
facade_azimuth_deg = 180.0
external_wall_area_m2 = 9.0
occupants = 2
window = { area_m2 = 6.0 }

[[rooms]]
id = "b"
floor_area_m2 = 20.0
facade_azimuth_deg = 0.0
external_wall_area_m2 = 9.0
occupants = 1
window = { area_m2 = 6.0 }

[[couplings]]
rooms = ["a", "b"]
wall_area_m2 = 12.0
door = { width_m = 0.9, height_m = 2.1 }

[[cca_circuits]]
id = "floor"
rooms = ["a", "b"]
"""


def write(tmp_path: Path, text: str, name: str = "scenario.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def replaced(old: str, new: str, text: str = TINY) -> str:
    assert text.count(old) == 1, f"{old!r} must occur exactly once in the template"
    return text.replace(old, new)


def problems_of(path: Path) -> list[str]:
    """Load ``path``, which must fail; return its problems (and check nothing came back)."""
    loaded = None
    with pytest.raises(ScenarioError) as info:
        loaded = load_scenario(path)
    assert loaded is None
    problems = info.value.problems
    assert problems, "a ScenarioError must list at least one problem"
    for line in problems:
        assert "\n" not in line, f"a problem must be one line: {line!r}"
    # the exception's text carries every problem, each on a line of its own
    text_lines = str(info.value).splitlines()
    for line in problems:
        assert any(line in t for t in text_lines)
    return problems


# -- the packaged building ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def six_rooms() -> Scenario:
    return load_scenario("six_rooms")


def test_template_itself_is_valid(tmp_path):
    scenario = load_scenario(write(tmp_path, TINY))
    assert scenario.room_ids == ["a", "b"]
    assert scenario.neighbours_of("a") == ["b"]


def test_six_rooms_rooms_facades_and_occupants(six_rooms):
    assert six_rooms.name == "six_rooms"
    assert six_rooms.room_ids == [f"room{i}" for i in range(1, 7)]
    azimuth = {r.id: r.facade_azimuth_deg for r in six_rooms.rooms}
    assert azimuth == {"room1": 270.0, "room2": 270.0, "room3": 0.0, "room4": 180.0, "room5": 90.0, "room6": 90.0}
    assert [r.occupants for r in six_rooms.rooms] == [2, 3, 1, 3, 1, 2]


def test_six_rooms_couplings_and_doors(six_rooms):
    assert sorted(six_rooms.neighbours_of("room3")) == ["room1", "room4", "room5"]
    # corner rooms have two neighbours
    for corner in ("room1", "room2", "room5", "room6"):
        assert len(six_rooms.neighbours_of(corner)) == 2
    doors = [c.door for c in six_rooms.couplings if c.door is not None]
    assert len(doors) == 5
    for door in doors:
        assert (door.width_m, door.height_m) == (0.9, 2.1)
        assert door.area_m2 == pytest.approx(1.89)


def test_six_rooms_one_circuit_with_every_room(six_rooms):
    assert len(six_rooms.cca_circuits) == 1
    circuit = six_rooms.cca_circuits[0]
    assert sorted(circuit.rooms) == sorted(six_rooms.room_ids)
    assert all(six_rooms.circuit_of(r) is circuit for r in six_rooms.room_ids)


def test_six_rooms_controller_settings(six_rooms):
    assert six_rooms.horizon_steps == 96
    assert six_rooms.horizon_steps * six_rooms.sampling_s == 24 * 3600  # a day ahead
    assert six_rooms.collocation_points == 2
    admm = six_rooms.admm
    assert admm.rho == 1.0  # not the paper's 100: see docs/results.md, "The ADMM penalty"
    assert (admm.primal_threshold, admm.dual_threshold, admm.nash_threshold) == (0.01, 0.2, 0.2)
    assert admm.max_iterations == 7


def test_six_rooms_starts_on_a_january_monday_at_eight(six_rooms):
    start = six_rooms.start
    assert isinstance(start, dt.datetime)
    assert start.month == 1
    assert start.weekday() == 0  # Monday
    assert (start.hour, start.minute) == (8, 0)


def test_six_rooms_weather_is_found_in_pvlib_data(six_rooms):
    path = six_rooms.resolve_weather_file()
    assert path.is_file() and path.name == "723170TYA.CSV"


# -- extends --------------------------------------------------------------------------------


def test_san_francisco_extends_six_rooms(six_rooms):
    sf = load_scenario(SCENARIO_DIR / "six_rooms_san_francisco.toml")
    assert sf.name == "six_rooms_san_francisco"
    assert sf.weather.format == "epw"
    assert sf.weather.file == SAN_FRANCISCO_EPW
    # the building is inherited unchanged
    assert [r.model_dump() for r in sf.rooms] == [r.model_dump() for r in six_rooms.rooms]
    assert [c.model_dump() for c in sf.couplings] == [c.model_dump() for c in six_rooms.couplings]
    assert sf.admm == six_rooms.admm and sf.costs == six_rooms.costs and sf.start == six_rooms.start


def test_san_francisco_weather_resolves_through_dmpc_weather_dir(monkeypatch):
    if not (SHARED_WEATHER_DIR / SAN_FRANCISCO_EPW).is_file():
        pytest.skip(f"{SHARED_WEATHER_DIR / SAN_FRANCISCO_EPW} is absent; the San Francisco EPW is not shipped with dmpc")
    monkeypatch.setenv("DMPC_WEATHER_DIR", str(SHARED_WEATHER_DIR))
    sf = load_scenario(SCENARIO_DIR / "six_rooms_san_francisco.toml")
    assert sf.resolve_weather_file() == SHARED_WEATHER_DIR / SAN_FRANCISCO_EPW


def test_san_francisco_weather_missing_names_the_field(monkeypatch):
    if (SCENARIO_DIR / SAN_FRANCISCO_EPW).exists():
        pytest.skip("the EPW lies beside the scenario, so it is always found")
    monkeypatch.delenv("DMPC_WEATHER_DIR", raising=False)
    sf = load_scenario(SCENARIO_DIR / "six_rooms_san_francisco.toml")
    with pytest.raises(ScenarioError) as info:
        sf.resolve_weather_file()
    assert len(info.value.problems) == 1
    assert info.value.problems[0].startswith("weather.file:")
    assert "DMPC_WEATHER_DIR" in info.value.problems[0]


def test_extends_merges_tables_and_replaces_lists(tmp_path):
    base = write(tmp_path, TINY, "base.toml")
    child = write(tmp_path, 'extends = "base.toml"\nname = "child"\n[admm]\nrho = 5.0\n', "child.toml")
    scenario = load_scenario(child)
    assert scenario.name == "child"
    assert scenario.admm.rho == 5.0
    assert scenario.admm.max_iterations == 7  # the rest of the [admm] table keeps its default
    assert scenario.room_ids == load_scenario(base).room_ids


# -- broken files: every problem named, one line each, all at once -------------------------------


def test_unknown_room_in_a_coupling(tmp_path):
    problems = problems_of(write(tmp_path, replaced('rooms = ["a", "b"]\nwall_area_m2', 'rooms = ["a", "zz"]\nwall_area_m2')))
    assert len(problems) == 1
    assert problems[0].startswith("couplings[0].rooms[1]:")
    assert "'zz'" in problems[0]


def test_negative_area(tmp_path):
    problems = problems_of(write(tmp_path, replaced("floor_area_m2 = 20.0\nfacade_azimuth_deg = 180.0", "floor_area_m2 = -20.0\nfacade_azimuth_deg = 180.0")))
    assert len(problems) == 1
    assert problems[0].startswith("rooms[0].floor_area_m2:")
    assert "greater than 0" in problems[0]


def test_room_with_no_floor_area(tmp_path):
    problems = problems_of(write(tmp_path, replaced("floor_area_m2 = 20.0\nfacade_azimuth_deg = 0.0", "floor_area_m2 = 0.0\nfacade_azimuth_deg = 0.0")))
    assert problems == ["rooms[1].floor_area_m2: Input should be greater than 0"]


def test_circuit_with_no_rooms(tmp_path):
    problems = problems_of(write(tmp_path, TINY + '\n[[cca_circuits]]\nid = "empty"\nrooms = []\n'))
    assert len(problems) == 1 and problems[0].startswith("cca_circuits[1].rooms:")


def test_door_larger_than_its_wall(tmp_path):
    # 3 m rooms, a 0.9 x 2.1 m door: the wall keeps at least the 0.9 x 0.9 m strip above the door
    problems = problems_of(write(tmp_path, replaced("wall_area_m2 = 12.0", "wall_area_m2 = 0.5")))
    assert len(problems) == 1
    assert problems[0].startswith("couplings[0].door: a 0.9 m x 2.1 m door is larger than its wall")
    assert "0.81 m2" in problems[0] and "wall_area_m2" in problems[0]
    assert load_scenario(write(tmp_path, replaced("wall_area_m2 = 12.0", "wall_area_m2 = 0.81"), "fits.toml"))


def test_door_taller_than_the_rooms(tmp_path):
    text = replaced("door = { width_m = 0.9, height_m = 2.1 }", "door = { width_m = 0.9, height_m = 2.1 }".replace("2.1", "2.6"))
    text = replaced('id = "b"\n', 'id = "b"\nheight_m = 2.5\n', text)
    problems = problems_of(write(tmp_path, text))
    assert problems == ["couplings[0].door.height_m: a 2.6 m high door does not fit under the 2.5 m ceiling of room 'b'"]


def test_rooms_without_facade_or_window_are_valid(tmp_path):
    text = replaced(
        "external_wall_area_m2 = 9.0\noccupants = 1\nwindow = { area_m2 = 6.0 }", "external_wall_area_m2 = 0.0\noccupants = 1\nwindow = { area_m2 = 0.0 }"
    )
    text = replaced(
        "external_wall_area_m2 = 9.0\noccupants = 2\nwindow = { area_m2 = 6.0 }", "external_wall_area_m2 = 9.0\noccupants = 2\nwindow = { area_m2 = 0.0 }", text
    )
    scenario = load_scenario(write(tmp_path, text))
    assert [(r.external_wall_area_m2, r.window.area_m2) for r in scenario.rooms] == [(9.0, 0.0), (0.0, 0.0)]


def test_missing_required_field(tmp_path):
    problems = problems_of(write(tmp_path, replaced("occupants = 2\n", "")))
    assert problems == ["rooms[0].occupants: Field required"]


def test_door_to_itself(tmp_path):
    text = replaced('rooms = ["a", "b"]\nwall_area_m2', 'rooms = ["a", "a"]\nwall_area_m2')
    problems = problems_of(write(tmp_path, text))
    assert len(problems) == 1
    assert problems[0].startswith("couplings[0].rooms:")
    assert "itself" in problems[0] and "door" in problems[0]


def test_room_in_two_cca_circuits(tmp_path):
    text = TINY + '\n[[cca_circuits]]\nid = "second"\nrooms = ["b"]\n'
    problems = problems_of(write(tmp_path, text))
    assert len(problems) == 1
    assert problems[0].startswith("cca_circuits[1].rooms[0]:")
    assert "'b'" in problems[0] and "'floor'" in problems[0]


def test_misspelt_field(tmp_path):
    problems = problems_of(write(tmp_path, replaced("occupants = 1\n", "occupants = 1\nheigth_m = 3.0\n")))
    assert problems == ["rooms[1].heigth_m: unknown field (misspelt?)"]


def test_misspelt_top_level_table(tmp_path):
    problems = problems_of(write(tmp_path, TINY + "\n[admn]\nrho = 5.0\n"))
    assert problems == ["admn: unknown field (misspelt?)"]


def test_invalid_toml(tmp_path):
    problems = problems_of(write(tmp_path, TINY + "\nthis is = = not toml\n"))
    assert len(problems) == 1
    assert problems[0].startswith("not valid TOML")


def test_extends_to_a_missing_file(tmp_path):
    problems = problems_of(write(tmp_path, 'extends = "nowhere.toml"\nname = "child"\n'))
    assert len(problems) == 1
    assert problems[0].startswith("extends:")
    assert "nowhere.toml" in problems[0]


def test_extends_itself(tmp_path):
    problems = problems_of(write(tmp_path, 'extends = "scenario.toml"\nname = "loop"\n'))
    assert len(problems) == 1 and problems[0].startswith("extends:")


def test_missing_scenario_file(tmp_path):
    problems = problems_of(tmp_path / "absent.toml")
    assert len(problems) == 1
    assert "six_rooms" in problems[0]  # says what is packaged


def test_several_field_problems_are_all_reported(tmp_path):
    text = replaced("floor_area_m2 = 20.0\nfacade_azimuth_deg = 180.0", "floor_area_m2 = -20.0\nfacade_azimuth_deg = 180.0")
    text = replaced("occupants = 1\n", "", text)
    text = replaced('file = "723170TYA.CSV"', 'file = "723170TYA.CSV"\nfromat = "epw"', text)
    problems = problems_of(write(tmp_path, text))
    assert len(problems) == 3
    fields = sorted(p.split(":")[0] for p in problems)
    assert fields == ["rooms[0].floor_area_m2", "rooms[1].occupants", "weather.fromat"]


def test_several_reference_problems_are_all_reported(tmp_path):
    text = replaced('rooms = ["a", "b"]\nwall_area_m2', 'rooms = ["a", "zz"]\nwall_area_m2')
    text += '\n[[couplings]]\nrooms = ["b", "b"]\nwall_area_m2 = 5.0\n'
    text += '\n[[cca_circuits]]\nid = "second"\nrooms = ["a"]\n'
    problems = problems_of(write(tmp_path, text))
    assert len(problems) == 3
    assert problems[0].startswith("couplings[0].rooms[1]: unknown room 'zz'")
    assert problems[1].startswith("couplings[1].rooms: a room cannot be coupled to itself")
    assert problems[2].startswith("cca_circuits[1].rooms[0]: room 'a' is already in circuit 'floor'")


def test_scenario_from_dict_rejects_a_dict_that_only_fails_cross_checks():
    import tomllib

    data = tomllib.loads(replaced('rooms = ["a", "b"]\nwall_area_m2', 'rooms = ["a", "zz"]\nwall_area_m2'))
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data, source="dict")
    assert info.value.source == "dict"
    assert info.value.problems == ["couplings[0].rooms[1]: unknown room 'zz'"]


def test_a_failed_load_leaves_nothing_behind(tmp_path):
    good = write(tmp_path, TINY, "base.toml")
    before = load_scenario(good).model_dump()
    # a child that is valid TOML, merges with the base, then fails validation
    bad = write(tmp_path, 'extends = "base.toml"\n[[rooms]]\nid = "a"\n', "bad.toml")
    result = "untouched"
    with pytest.raises(ScenarioError):
        result = load_scenario(bad)
    assert result == "untouched"
    # neither the base file nor a later load sees any of the failed child's content
    assert load_scenario(good).model_dump() == before
    assert good.read_text(encoding="utf-8") == TINY


# -- JSON schema --------------------------------------------------------------------------------


def test_json_schema_has_descriptions_with_units():
    schema = json.loads(scenario_json_schema())
    defs = schema["$defs"]
    room = defs["Room"]["properties"]
    assert room["floor_area_m2"]["description"].endswith("m2")
    assert "degrees" in room["facade_azimuth_deg"]["description"]
    assert room["initial_temperature_K"]["description"].endswith(", K")
    assert defs["Convector"]["properties"]["mass_flow_max_kg_s"]["description"].endswith("kg/s")
    assert defs["Construction"]["properties"]["u_value_W_m2K"]["description"].endswith("W/(m2 K)")
    assert schema["properties"]["sampling_s"]["description"].endswith(", s")
    assert defs["Admm"]["properties"]["nash_threshold"]["description"].endswith(", K")
    # every leaf field whose name carries a unit has a description
    for name, model in defs.items():
        for field, spec in model["properties"].items():
            if field.endswith(("_K", "_s", "_m2", "_m", "_kg_s", "_W", "_lux", "_deg")):
                assert spec.get("description"), f"{name}.{field} has no description"
    assert schema["additionalProperties"] is False


# -- dmpc check ---------------------------------------------------------------------------------


def test_cli_check_bad_file_exits_2_one_line_per_problem(tmp_path, capsys):
    text = replaced("floor_area_m2 = 20.0\nfacade_azimuth_deg = 180.0", "floor_area_m2 = -20.0\nfacade_azimuth_deg = 180.0")
    text = replaced("occupants = 1\n", "", text)
    bad = write(tmp_path, text)
    assert main(["check", str(bad)]) == 2
    captured = capsys.readouterr()
    err = captured.err
    assert "Traceback" not in err and "Traceback" not in captured.out
    lines = [line.strip() for line in err.splitlines() if line.strip()]
    assert any(line.startswith("rooms[0].floor_area_m2:") for line in lines)
    assert any(line.startswith("rooms[1].occupants:") for line in lines)
    assert any(str(bad) in line and "2 problems" in line for line in lines)
    assert "OK" not in captured.out


def test_cli_check_packaged_scenario_exits_0(capsys):
    assert main(["check"]) == 0
    out = capsys.readouterr().out
    assert "six_rooms" in out and "6 rooms" in out and "OK" in out
