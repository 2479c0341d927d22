"""``dmpc scenario office``: every building it makes passes ``dmpc check``, its geometry is the
plan's (every edge of every room is facade or an inner wall, doors fit, corridors and cores have no
facade), its energy balance closes over a few plant steps, and the same arguments give the same file.
Bad arguments are a user error (exit status 2)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from collections import defaultdict

import numpy as np
import pytest

from dmpc.cli import main
from dmpc.scenarios.generate import FACADES, generate_office, office_floor_plan, validate
from test_floorplans import balance_errors, simulate

# (floors, rooms per floor, cca, seed): the three plans (no corridor, a hall, a ring around a core), both circuit layouts
CASES = [(1, 4, "floor", 0), (2, 10, "facade", 3), (4, 24, "floor", 0), (1, 12, "facade", 7)]
IDS = [f"{f}x{n}-{cca}-seed{seed}" for f, n, cca, seed in CASES]


@pytest.fixture(scope="module", params=CASES, ids=IDS)
def case(request):
    floors, rooms, cca, seed = request.param
    text = generate_office(floors, rooms, seed=seed, cca=cca)
    return request.param, text, validate(text)


def test_the_schema_takes_it(case):
    (floors, rooms, cca, _), text, sc = case
    assert len(sc.rooms) == floors * rooms and len(set(sc.room_ids)) == floors * rooms
    assert sc.weather.format == "tmy3" and sc.resolve_weather_file().is_file()  # pvlib's year: works on a fresh machine
    circuits = [c.id for c in sc.cca_circuits]
    if cca == "floor":
        assert circuits == [f"floor{f}" for f in range(1, floors + 1)]
    else:
        assert set(circuits) <= {*FACADES, "interior"} and {"north", "south", "east", "west"} <= set(circuits)
    assert text.startswith("# ") and f"--floors {floors} --rooms-per-floor {rooms}" in text  # says how it was made


def test_the_geometry_is_the_plans(case):
    """Every room's perimeter is its facade plus its inner walls (doors included); the facades add up to
    the floor plate's; corridors and cores are interior; offices face all four orientations."""
    (floors, rooms, _, _), _, sc = case
    plan = office_floor_plan(rooms)
    h = 3.0
    spaces = {f"f{f}_{s.name}": s for f in range(1, floors + 1) for s in plan.spaces}
    edges = defaultdict(float)
    for c in sc.couplings:
        assert c.rooms[0].split("_")[0] == c.rooms[1].split("_")[0]  # walls within one floor
        length = (c.wall_area_m2 + (c.door.area_m2 if c.door else 0.0)) / h
        for rid in c.rooms:
            edges[rid] += length
    for r in sc.rooms:
        s = spaces[r.id]
        assert r.floor_area_m2 == pytest.approx(s.area, abs=1e-3) and r.height_m == h
        facade = (r.external_wall_area_m2 + r.window.area_m2) / h
        assert facade + edges[r.id] == pytest.approx(2 * (s.x1 - s.x0 + s.y1 - s.y0), abs=1e-2), r.id
        if s.kind == "office":
            assert r.window.area_m2 > 0 and r.external_wall_area_m2 > 0
        else:
            assert r.external_wall_area_m2 == 0 and r.window.area_m2 == 0 and r.occupants == 0 and r.infiltration_ach == 0
    floor1 = [r for r in sc.rooms if r.id.startswith("f1_")]
    assert sum(r.floor_area_m2 for r in floor1) == pytest.approx(plan.length_m * plan.width_m, abs=1e-2)
    assert sum(r.external_wall_area_m2 + r.window.area_m2 for r in floor1) == pytest.approx(2 * (plan.length_m + plan.width_m) * h, abs=1e-2)
    assert {r.facade_azimuth_deg for r in floor1 if r.window.area_m2 > 0} == {0.0, 90.0, 180.0, 270.0}


def test_every_room_is_reached_through_doors(case):
    """On each floor, every room is reached from every other through doors; each office has exactly
    one door onto a corridor when the floor has corridors."""
    (floors, rooms, _, _), _, sc = case
    corridors = {r.id for r in sc.rooms if r.external_wall_area_m2 == 0}
    doors = defaultdict(set)
    for c in sc.couplings:
        if c.door is not None:
            a, b = c.rooms
            doors[a].add(b)
            doors[b].add(a)
    for f in range(1, floors + 1):
        ids = [r for r in sc.room_ids if r.startswith(f"f{f}_")]
        seen, todo = {ids[0]}, [ids[0]]
        while todo:
            for n in doors[todo.pop()] - seen:
                seen.add(n)
                todo.append(n)
        assert seen == set(ids), f"floor {f}: not reached through doors: {set(ids) - seen}"
    if corridors:
        for r in sc.rooms:
            if r.id not in corridors:
                assert len(doors[r.id] & corridors) == 1 and not doors[r.id] - corridors, r.id


def test_occupancy_varies_by_room_and_with_the_seed(case):
    (floors, rooms, cca, seed), _, sc = case
    people = [r.occupants for r in sc.rooms if r.window.area_m2 > 0]
    assert len(set(people)) >= 2 or len(people) < 5
    other = validate(generate_office(floors, rooms, seed=seed + 1, cca=cca))
    assert other.room_ids == sc.room_ids and [c.rooms for c in other.couplings] == [c.rooms for c in sc.couplings]  # the same building
    if floors * rooms >= 20:
        assert [r.occupants for r in other.rooms] != [r.occupants for r in sc.rooms]  # other people in it


def test_the_same_arguments_give_the_same_file(case, tmp_path):
    (floors, rooms, cca, seed), text, _ = case
    assert generate_office(floors, rooms, seed=seed, cca=cca) == text
    args = ["scenario", "office", "--floors", str(floors), "--rooms-per-floor", str(rooms), "--cca", cca, "--seed", str(seed)]
    assert main([*args, "--out", str(tmp_path / "a.toml")]) == 0
    assert main([*args, "--out", str(tmp_path / "b.toml")]) == 0
    assert (tmp_path / "a.toml").read_bytes() == (tmp_path / "b.toml").read_bytes() == text.encode("utf-8")
    assert tomllib.loads(text)["name"] == f"office_{floors}x{rooms}"


def test_it_passes_dmpc_check(case, tmp_path, capsys):
    (floors, rooms, _, _), text, sc = case
    path = tmp_path / "building.toml"
    path.write_text(text, encoding="utf-8")
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"{floors * rooms} rooms, {len(sc.couplings)} couplings" in out and "OK" in out


def test_the_energy_balance_closes_over_a_few_steps(case):
    """The plant alone (no MPC), on admissible inputs, four periods of 15 min."""
    _, _, sc = case
    simulator, states, outcomes = simulate(sc, 4)
    errors = balance_errors(simulator, states, outcomes)
    assert np.all(np.isfinite(states))
    assert errors["building"] < 1e-7 and errors["steps"] < 1e-7, errors
    assert errors["room"] < 1e-7 and errors["doors"] < 1e-12, errors


def test_the_command_writes_a_file_dmpc_check_takes(tmp_path):
    """The installed command line, as a user runs it: write a 96-room building, check it."""
    out = tmp_path / "big.toml"
    cmd = [sys.executable, "-m", "dmpc.cli"]
    args = ["scenario", "office", "--floors", "4", "--rooms-per-floor", "24", "--out", str(out)]
    made = subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    assert "96 rooms" in made.stdout
    checked = subprocess.run([*cmd, "check", str(out)], capture_output=True, text=True, timeout=120)
    assert checked.returncode == 0, checked.stderr
    assert "office_4x24: 96 rooms" in checked.stdout and "OK" in checked.stdout


def test_without_out_it_prints_the_file(capsys):
    assert main(["scenario", "office", "--floors", "1", "--rooms-per-floor", "6", "--seed", "2"]) == 0
    assert capsys.readouterr().out == generate_office(1, 6, seed=2)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--floors", "0"], "floors: 0"),
        (["--rooms-per-floor", "3"], "rooms per floor: 3"),
        (["--rooms-per-floor", "0"], "rooms per floor: 0"),
        (["--rooms-per-floor", "500"], "rooms per floor: 500"),
        (["--seed", "-1"], "seed"),
    ],
)
def test_bad_arguments_are_a_user_error(args, words, capsys):
    assert main(["scenario", "office", *args]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_an_existing_file_is_replaced_only_with_force(tmp_path, capsys):
    path = tmp_path / "edited.toml"
    path.write_text("# my edits\n")
    assert main(["scenario", "office", "--rooms-per-floor", "5", "--out", str(path)]) == 2
    assert "--force" in capsys.readouterr().err and path.read_text() == "# my edits\n"
    assert main(["scenario", "office", "--rooms-per-floor", "5", "--out", str(path), "--force"]) == 0
    assert path.read_text() == generate_office(1, 5)


def test_a_malformed_argument_exits_with_status_2():
    with pytest.raises(SystemExit) as exc:
        main(["scenario", "office", "--floors", "two"])
    assert exc.value.code == 2


def test_the_envelope_options_write_what_they_say():
    from dmpc.scenarios.generate import CONSTRUCTION_WEIGHT, OfficeEnvelope
    from dmpc.scenarios.schema import Scenario

    envelope = OfficeEnvelope(
        weather_file="/data/cold.epw", construction_weight="heavy", facade_u_value_W_m2K=0.8, cca_ua_W_m2K=30.0, cca_mass_flow_max_kg_s=0.2
    )
    sc = validate(generate_office(1, 12, envelope=envelope))
    defaults = Scenario.model_fields["constructions"].default_factory()
    assert sc.weather.format == "epw" and sc.weather.file == "/data/cold.epw"
    for name, construction in defaults.items():  # ISO 13790's heavy class against its medium one: 260/165
        assert sc.constructions[name].heat_capacity_J_m2K == pytest.approx(construction.heat_capacity_J_m2K * 260.0 / 165.0, rel=1e-6)
    assert CONSTRUCTION_WEIGHT["heavy"] == pytest.approx(260.0 / 165.0)
    assert sc.constructions["external_wall"].u_value_W_m2K == 0.8
    assert sc.constructions["inner_wall"].u_value_W_m2K == defaults["inner_wall"].u_value_W_m2K
    assert all(c.ua_W_m2K == 30.0 and c.mass_flow_max_kg_s == 0.2 and c.pump_mass_flow_max_kg_s is None for c in sc.cca_circuits)
    pumped = validate(generate_office(1, 12, envelope=OfficeEnvelope(cca_pump_share=0.6)))
    assert all(c.pump_mass_flow_max_kg_s == pytest.approx(0.6 * 0.1 * len(c.rooms), abs=1e-3) for c in pumped.cca_circuits)
    assert "--construction heavy --facade-u-value 0.8 --cca-ua 30 --cca-mass-flow 0.2" in generate_office(1, 12, envelope=envelope)


def test_the_envelope_defaults_write_the_file_the_generator_always_wrote():
    from dmpc.scenarios.generate import OfficeEnvelope

    text = generate_office(1, 12, envelope=OfficeEnvelope())
    assert text == generate_office(1, 12) and "ua_W_m2K" not in text and "--construction" not in text
    assert validate(text).constructions["slab"].heat_capacity_J_m2K == 500e3


@pytest.mark.parametrize(
    "args, words", [(["--facade-u-value", "-1"], "facade U-value: give a positive number"), (["--cca-ua", "nan"], "CCA UA: give a positive number")]
)
def test_a_bad_envelope_option_is_a_user_error(args, words, capsys):
    assert main(["scenario", "office", "--rooms-per-floor", "6", *args]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
