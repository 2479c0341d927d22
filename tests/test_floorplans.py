"""Real floor plans: interior rooms with no facade and no window, rooms with a facade and no window,
fully glazed facades, rooms with many neighbours, a room alone on its own CCA circuit, circuits of one
to many rooms, doors always open or never.

Two buildings: the shipped example ``scenarios/examples/corridor_offices.toml`` and a second one built
here (``long_corridor``: a hall with nine neighbours, three circuits), so nothing is tuned to one file.
For each: the network has a node exactly where a surface is, the energy balance closes, the zone
models are the building model, and every strategy runs (a few steps here; a full day of the example,
marked slow). What makes no physical sense is refused by ``dmpc check`` and ``dmpc run``, one line per
field, exit status 2.
"""

from __future__ import annotations

import fnmatch
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

import dmpc.api as api
from dmpc.cli import main
from dmpc.coordinator.closed_loop import run_closed_loop
from dmpc.coordinator.strategies import STRATEGIES
from dmpc.output.kpis import compute_kpis
from dmpc.model.physics import DISTURBANCE_NAMES, HEAT_CATEGORIES, INPUT_NAMES, BuildingPhysics
from dmpc.plant.simulator import BuildingSimulator, plant_disturbances
from dmpc.plant.disturbances import disturbances_for
from dmpc.scenarios.schema import SCENARIO_DIR, Scenario, load_scenario, scenario_from_dict

EXAMPLE = SCENARIO_DIR / "examples" / "corridor_offices.toml"
CAT = {c: i for i, c in enumerate(HEAT_CATEGORIES)}
EXTERNAL = ("convector", "cca", "solar", "people", "light", "outdoor")
NU, ND = len(INPUT_NAMES), len(DISTURBANCE_NAMES)
DOOR_AREA = 0.9 * 2.1


# -- building a floor plan in code ---------------------------------------------------------------


def room(room_id: str, floor: float = 20.0, facade: float = 9.0, window: float = 6.0, azimuth: float = 180.0, occupants: int = 2, **extra) -> dict:
    """A room as a scenario table: ``facade`` opaque external wall, ``window`` glazing, m2."""
    return {
        "id": room_id,
        "floor_area_m2": floor,
        "facade_azimuth_deg": azimuth,
        "external_wall_area_m2": facade,
        "window": {"area_m2": window},
        "occupants": occupants,
        **extra,
    }


def coupling(a: str, b: str, wall: float, door: str | None = None) -> dict:
    """An inner wall of ``wall`` m2 (door excluded) with a 0.9 x 2.1 m door open ``door`` (None: no door)."""
    out = {"rooms": [a, b], "wall_area_m2": wall}
    if door is not None:
        out["door"] = {"width_m": 0.9, "height_m": 2.1, "open": door}
    return out


def building(name: str, rooms: list[dict], couplings: list[dict], circuits: dict[str, list[str]], **settings) -> Scenario:
    """A complete scenario (a January Monday at 8 a.m., pvlib's TMY3 year) from rooms, walls, circuits."""
    data = {
        "name": name,
        "start": "1999-01-04T08:00:00",
        "duration_days": 1.0,
        "sampling_s": 900.0,
        "horizon_steps": 8,
        "collocation_points": 2,
        "weather": {"format": "tmy3", "file": "723170TYA.CSV"},
        "rooms": rooms,
        "couplings": couplings,
        "cca_circuits": [{"id": cid, "rooms": members} for cid, members in circuits.items()],
        **settings,
    }
    return scenario_from_dict(data, source=name)


def long_corridor(**settings) -> Scenario:
    """An 18 m hall (no facade, no window) with six cellular offices on its south side and, on its
    north side, a windowless WC, an interior copy room (no facade: it backs onto a stair core) and a
    fully glazed meeting room (no opaque facade); a kiosk stands apart, alone on its own circuit."""
    offices = [room(f"o{k}", floor=12.0, facade=6.0, window=3.0, azimuth=180.0, occupants=1) for k in range(1, 7)]
    rooms = offices + [
        room("wc", floor=12.0, facade=9.0, window=0.0, azimuth=0.0, occupants=0, illuminance_setpoint_lux=200.0),
        room("copy", floor=12.0, facade=0.0, window=0.0, azimuth=0.0, occupants=0, illuminance_setpoint_lux=300.0, infiltration_ach=0.0),
        room("meeting", floor=24.0, facade=0.0, window=18.0, azimuth=0.0, occupants=4),
        room("hall", floor=36.0, facade=0.0, window=0.0, azimuth=0.0, occupants=0, illuminance_setpoint_lux=100.0, infiltration_ach=0.1),
        room("kiosk", floor=9.0, facade=30.0, window=6.0, azimuth=90.0, occupants=1),
    ]
    doors = {"o1": "occupied", "o2": "occupied", "o3": "always", "o4": "occupied", "o5": "never", "o6": "occupied"}
    couplings = [coupling(o, "hall", 9.0 - DOOR_AREA, door) for o, door in doors.items()]
    couplings += [coupling(f"o{k}", f"o{k + 1}", 12.0) for k in range(1, 6)]
    couplings += [
        coupling("wc", "hall", 9.0 - DOOR_AREA, "occupied"),
        coupling("copy", "hall", 9.0 - DOOR_AREA, "always"),
        coupling("meeting", "hall", 18.0 - DOOR_AREA, "occupied"),
        coupling("wc", "copy", 12.0),
        coupling("copy", "meeting", 12.0),
    ]
    circuits = {"south": [f"o{k}" for k in range(1, 7)], "north": ["wc", "copy", "meeting", "hall"], "kiosk": ["kiosk"]}
    return building("long_corridor", rooms, couplings, circuits, **settings)


def corridor_example(horizon_steps: int | None = None) -> Scenario:
    scenario = load_scenario(EXAMPLE)
    if horizon_steps is not None:
        scenario.horizon_steps = horizon_steps
    return scenario


PLANS = {"corridor_offices": corridor_example, "long_corridor": long_corridor}


@pytest.fixture(scope="module", params=sorted(PLANS))
def plan(request) -> Scenario:
    return PLANS[request.param]()


# -- simulating with admissible inputs -------------------------------------------------------------


def admissible_inputs(physics: BuildingPhysics, disturbances, k: int, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(rooms, 5) inputs within their bounds: a proportional convector with noise, one CCA flow per
    circuit, random blinds, light topping daylight up to the set-point."""
    sc = physics.scenario
    model = physics.building_model
    u = np.zeros((len(physics.room_ids), NU))
    cca = {c.id: rng.uniform(0.0, c.mass_flow_max_kg_s) for c in sc.cca_circuits}
    for r, rid in enumerate(physics.room_ids):
        room = sc.room(rid)
        air = state[model.index(f"{rid}.air")]
        m_max = room.convector.mass_flow_max_kg_s
        u[r, 0] = np.clip(0.05 * (294.0 - air) + rng.uniform(0.0, 0.02), 0.0, m_max)
        u[r, 1] = cca[sc.circuit_of(rid).id]
        u[r, 2] = rng.uniform(0.0, sc.blinds.position_max)
        u[r, 3] = rng.uniform(0.0, sc.blinds.slat_angle_max_deg)
        daylight = float(physics.daylight_illuminance(rid, u[r, 2], u[r, 3], disturbances.facade_irradiance_W_m2[r, k]))
        u[r, 4] = max(0.0, disturbances.illuminance_setpoint_lux[r, k] - daylight)
    return u


def simulate(scenario: Scenario, steps: int, seed: int = 0):
    """The plant run for ``steps`` periods on admissible inputs: (simulator, states, outcomes)."""
    physics = BuildingPhysics(scenario)
    simulator = BuildingSimulator(physics, scenario.sampling_s)
    disturbances = disturbances_for(scenario, steps)
    rng = np.random.default_rng(seed)
    state = simulator.initial_state
    states, outcomes = [state], []
    for k in range(steps):
        u = admissible_inputs(physics, disturbances, k, state, rng)
        outcome = simulator.step(
            state, u, plant_disturbances(disturbances, k), disturbances.door_open[:, k], disturbances.comfort_lower_K[:, k], disturbances.comfort_upper_K[:, k]
        )
        outcomes.append(outcome)
        state = outcome.state
        states.append(state)
    return simulator, np.array(states), outcomes


def balance_errors(simulator: BuildingSimulator, states: np.ndarray, outcomes) -> dict[str, float]:
    """Relative errors of the energy balance: the building's (external heat in = heat stored), each
    room's (its eight categories = what its own nodes stored), and the doors' (they cancel)."""
    external = np.array([o.heat_J[:, [CAT[c] for c in EXTERNAL]].sum() for o in outcomes])
    stored = np.array([o.stored_J for o in outcomes])
    scale = sum(np.abs(o.heat_J[:, [CAT[c] for c in EXTERNAL]]).sum() for o in outcomes)
    names = simulator.model.node_names
    rooms = simulator.physics.room_ids
    room_error = 0.0
    for r, rid in enumerate(rooms):
        own = np.array([n.startswith(f"{rid}.") for n in names])
        room_stored = simulator.capacities[own] @ (states[-1, own] - states[0, own])
        room_error = max(room_error, abs(sum(o.heat_J[r].sum() for o in outcomes) - room_stored))
    door_error = max(abs(o.heat_J[:, CAT["doors"]].sum()) for o in outcomes)
    return {
        "building": abs(external.sum() - stored.sum()) / scale,
        "steps": float(np.max(np.abs(external - stored)) / scale),
        "room": room_error / scale,
        "doors": door_error / scale,
    }


# -- the example ------------------------------------------------------------------------------------


def test_the_corridor_example_passes_dmpc_check(capsys):
    assert main(["check", str(EXAMPLE)]) == 0
    out = capsys.readouterr().out
    assert "corridor_offices" in out and "7 rooms" in out and "OK" in out
    assert load_scenario("examples/corridor_offices").name == "corridor_offices"  # also by its packaged name


def test_the_corridor_example_is_shipped():
    pyproject = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text(encoding="utf-8"))
    patterns = pyproject["tool"]["setuptools"]["package-data"]["dmpc.scenarios"]
    assert any(fnmatch.fnmatch("examples/corridor_offices.toml", p) for p in patterns)


def test_the_corridor_example_has_the_rooms_it_promises():
    sc = corridor_example()
    interior = [r for r in sc.rooms if r.external_wall_area_m2 == 0 and r.window.area_m2 == 0]
    assert [r.id for r in interior] == ["corridor"]
    doors = [sc.couplings[i].door for i in sc.couplings_of("corridor") if sc.couplings[i].door is not None]
    assert len(sc.neighbours_of("corridor")) >= 4 and len([d for d in doors if d.open != "never"]) >= 4
    assert [r.id for r in sc.rooms if r.external_wall_area_m2 > 0 and r.window.area_m2 == 0] == ["store"]
    assert sc.couplings_of("annex") == [] and sc.circuit_of("annex").rooms == ["annex"]
    assert {c.door.open for c in sc.couplings if c.door is not None} == {"occupied", "always", "never"}


# -- the network --------------------------------------------------------------------------------------


def test_a_room_has_a_node_exactly_where_it_has_a_surface(plan):
    physics = BuildingPhysics(plan)
    for r in plan.rooms:
        names = [n.name for n in physics.room_nodes(r.id)]
        facade_nodes = [n for n in names if ".ext_wall_" in n]
        assert len(facade_nodes) == (plan.constructions[r.external_wall_construction].nodes if r.external_wall_area_m2 > 0 else 0), r.id
        assert (f"{r.id}.window" in names) == (r.window.area_m2 > 0), r.id
        assert f"{r.id}.air" in names and sum(".slab_" in n for n in names) == plan.constructions[r.slab_construction].nodes
    capacities = physics.building_model.capacities
    assert np.all(capacities > 0) and np.all(np.isfinite(capacities))


def test_interior_room_states(plan):
    """A room with no facade and no window: its air and slab, then the walls it shares."""
    physics = BuildingPhysics(plan)
    interior = max((r.id for r in plan.rooms if r.external_wall_area_m2 == 0 and r.window.area_m2 == 0), key=lambda r: len(plan.neighbours_of(r)))
    walls = sum(plan.constructions[plan.couplings[i].wall_construction].nodes for i in plan.couplings_of(interior))
    slab = plan.constructions[plan.room(interior).slab_construction].nodes
    assert len(physics.zone_model(interior).nodes) == 1 + slab + walls
    assert int(physics.zone_model(interior).neighbour_air.numel()) == len(plan.neighbours_of(interior)) >= 4


def test_energy_balance_closes(plan):
    simulator, states, outcomes = simulate(plan, 16)
    errors = balance_errors(simulator, states, outcomes)
    print(f"\n{plan.name}: relative balance errors {errors}")
    assert errors["building"] < 1e-7 and errors["steps"] < 1e-7
    assert errors["room"] < 1e-7 and errors["doors"] < 1e-12
    air = states[:, [simulator.model.index(f"{r}.air") for r in plan.room_ids]]
    assert np.all(np.isfinite(states)) and 285.0 < air.min() and air.max() < 305.0
    heat = np.sum([o.heat_J for o in outcomes], axis=0)
    for r, room_ in enumerate(plan.rooms):
        sealed = room_.external_wall_area_m2 == 0 and room_.window.area_m2 == 0
        if sealed:
            assert heat[r, CAT["solar"]] == 0.0, room_.id  # no facade, no window: no sun
        if sealed and room_.infiltration_ach == 0:
            assert heat[r, CAT["outdoor"]] == 0.0, room_.id  # and no loss to outdoors either
        if room_.window.area_m2 == 0:
            assert heat[r, CAT["light"]] > 0 or room_.illuminance_setpoint_lux == 0, room_.id


def test_zone_models_are_the_building_model(plan):
    """As in test_physics, for every room: the coupled zone model's derivatives and heat bookings
    equal the building model's, with the neighbours' air as parameters."""
    physics = BuildingPhysics(plan)
    assert_zone_models_match(physics, seeds=range(2))


def assert_zone_models_match(physics: BuildingPhysics, seeds=range(2)):
    sc = physics.scenario
    model = physics.building_model
    f = model.function()
    n_rooms = len(physics.room_ids)
    zones = {rid: physics.zone_model(rid, coupled=True) for rid in physics.room_ids}
    functions = {rid: zone.function() for rid, zone in zones.items()}
    for seed in seeds:
        rng = np.random.default_rng(seed)
        x = 293.0 + rng.normal(0.0, 1.0, len(model.nodes))
        u = np.column_stack(
            [rng.uniform(0, 0.1, n_rooms), rng.uniform(0, 0.1, n_rooms), rng.uniform(0, 1, n_rooms), rng.uniform(0, 90, n_rooms), rng.uniform(0, 500, n_rooms)]
        ).ravel()
        d = np.column_stack([np.full(n_rooms, 275.0), rng.uniform(0, 400, n_rooms), rng.uniform(0, 3, n_rooms)]).ravel()
        doors = rng.integers(0, 2, int(model.doors.numel())).astype(float)
        xdot_b, heat_b = (np.array(v).ravel() for v in f(x, u, d, doors))
        for r, rid in enumerate(physics.room_ids):
            zone = zones[rid]
            idx = [model.index(n) for n in zone.node_names]
            args = [x[idx], u[r * NU : (r + 1) * NU], d[r * ND : (r + 1) * ND], doors[sc.couplings_of(rid)] if sc.couplings_of(rid) else [0.0]]
            if zone.neighbour_air is not None:
                args.append([x[model.index(f"{nb}.air")] for nb in sc.neighbours_of(rid)])
            xdot_z, heat_z = (np.array(v).ravel() for v in functions[rid](*args))
            np.testing.assert_allclose(xdot_z, xdot_b[idx], rtol=1e-12, atol=1e-15, err_msg=rid)
            np.testing.assert_allclose(heat_z, heat_b[r * len(HEAT_CATEGORIES) : (r + 1) * len(HEAT_CATEGORIES)], rtol=1e-12, atol=1e-9, err_msg=rid)


# -- every strategy -----------------------------------------------------------------------------------

SHORT_STEPS = 3


def check_run(scenario: Scenario, timeseries, kpis, steps: int):
    """What every run of every strategy on a floor plan must show."""
    assert len(timeseries) == steps and kpis["solver_failures"] == 0
    for rid in scenario.room_ids:
        room_ = scenario.room(rid)
        for name in INPUT_NAMES:
            assert np.all(np.isfinite(timeseries[f"{rid}.{name}"])), (rid, name)
        air = timeseries[f"{rid}.air_temperature_K"]
        assert np.all(np.isfinite(air)) and air.between(285.0, 305.0).all(), rid
        if room_.window.area_m2 == 0:  # no window: nothing to shade, no daylight
            assert (timeseries[f"{rid}.blind_position"] == 0).all() and (timeseries[f"{rid}.slat_angle_deg"] == 0).all(), rid
            assert (timeseries[f"{rid}.daylight_illuminance_lux"] == 0).all(), rid
    for circuit in scenario.cca_circuits:  # every room of a circuit receives that circuit's flow
        flows = np.array([timeseries[f"{r}.cca_mass_flow_kg_s"] for r in circuit.rooms])
        assert np.all(flows == flows[0]) and np.all(flows >= 0) and np.all(flows <= circuit.mass_flow_max_kg_s + 1e-9), circuit.id


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize("name", sorted(PLANS))
def test_every_strategy_runs_a_few_steps(name, strategy):
    scenario = PLANS[name]() if name != "corridor_offices" else corridor_example(horizon_steps=8)
    result = run_closed_loop(scenario, strategy, SHORT_STEPS)
    kpis = compute_kpis(result.timeseries, result.iterations, scenario, strategy, result.computation_s)
    check_run(scenario, result.timeseries, kpis, SHORT_STEPS)


def test_dmpc_run_writes_the_run_directory_of_the_corridor_example(tmp_path, capsys):
    """`dmpc run` on the example, in-process (rule-based): KPIs for every room and the plots."""
    out = tmp_path / "run"
    assert main(["run", str(EXAMPLE), "--strategy", "rule-based", "--days", "0.05", "--out", str(out)]) == 0
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["zones"] == 7 and set(kpis["discomfort_Kh_by_zone"]) == set(corridor_example().room_ids)
    assert all(np.isfinite(v) for v in kpis["energy_kJ_by_source"].values())
    assert {p.name for p in (out / "plots").glob("*.png")} >= {"overview.png", "temperatures.png", "blinds.png", "interzone_heat.png"}
    assert "7 zones" in capsys.readouterr().out


DAY_HORIZON_STEPS = {"centralized": 8, "distributed": 16, "decentralized": 16}
"""Horizons (intervals of 15 min) for the day test, so that the default suite stays within its
time budget: the centralized NLP of the whole wing at the example's 12 h horizon took 36 min of
computation for the simulated day here (two shared cores), 161 s at 4 h; the zone problems about a
minute each at 12 h. What the test checks (every strategy runs the plan for a day, finite, with the
band held and the corridor lit) does not depend on the horizon's length."""


@pytest.mark.slow
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_every_strategy_runs_a_day_on_the_corridor_example(strategy):
    """The example (see DAY_HORIZON_STEPS) from its start at 8:00 to 20:00, the occupied day and the evening, through the public API."""
    scenario = corridor_example(DAY_HORIZON_STEPS.get(strategy))
    run = api.run(scenario, strategy, days=0.5)
    check_run(scenario, run.timeseries, run.kpis, 48)
    ts = run.timeseries
    occupied = ts["corridor.comfort_lower_K"] == scenario.comfort.occupied_lower_K
    assert occupied.any() and (~occupied).any()
    # the corridor has no daylight: its light is all artificial, exactly the set-point when occupied
    lit = ts.loc[occupied, "corridor.artificial_illuminance_lux"]
    np.testing.assert_allclose(lit, 100.0, atol=1e-3)
    assert run.kpis["discomfort_Kh_per_zone"] < 1.0
    print(f"\n{strategy}: energy {run.kpis['energy_kJ']:,.0f} kJ, discomfort {run.kpis['discomfort_Kh']:.3f} Kh, computation {run.kpis['computation_s']:.1f} s")


# -- what makes no physical sense ---------------------------------------------------------------------


def example_with(old: str, new: str) -> str:
    text = EXAMPLE.read_text(encoding="utf-8")
    assert text.count(old) == 1, f"{old!r} must occur exactly once in the example"
    return text.replace(old, new)


STORE_DOOR = 'wall_area_m2 = 4.11           # 2 m x 3 m minus the door\ndoor = { width_m = 0.9, height_m = 2.1, open = "never" }'
NONSENSE = {
    # name: (old, new, the field the one line must name, a word it must say)
    "no floor area": ("floor_area_m2 = 24.0", "floor_area_m2 = 0.0", "rooms[3].floor_area_m2:", "greater than 0"),
    "negative floor area": ("floor_area_m2 = 24.0", "floor_area_m2 = -24.0", "rooms[3].floor_area_m2:", "greater than 0"),
    "negative facade": ("external_wall_area_m2 = 6.0 ", "external_wall_area_m2 = -6.0 ", "rooms[2].external_wall_area_m2:", "greater than or equal to 0"),
    "negative window": (
        'id = "s1"\nfloor_area_m2 = 20.0\nfacade_azimuth_deg = 180.0\nexternal_wall_area_m2 = 9.0\nwindow = { area_m2 = 6.0',
        'id = "s1"\nfloor_area_m2 = 20.0\nfacade_azimuth_deg = 180.0\nexternal_wall_area_m2 = 9.0\nwindow = { area_m2 = -6.0',
        "rooms[4].window.area_m2:",
        "greater than or equal to 0",
    ),
    "no room height": ('id = "annex"\nfloor_area_m2', 'id = "annex"\nheight_m = 0.0\nfloor_area_m2', "rooms[6].height_m:", "greater than 0"),
    "circuit with no rooms": ('rooms = ["annex"]', "rooms = []", "cca_circuits[1].rooms:", "at least 1"),
    "no wall": ("wall_area_m2 = 19.11", "wall_area_m2 = 0.0", "couplings[4].wall_area_m2:", "greater than 0"),
    "door larger than its wall": (
        STORE_DOOR,
        'wall_area_m2 = 1.0\ndoor = { width_m = 2.0, height_m = 2.1, open = "never" }',
        "couplings[2].door:",
        "larger than its wall",
    ),
    "door taller than the rooms": (
        STORE_DOOR,
        'wall_area_m2 = 4.11\ndoor = { width_m = 0.9, height_m = 3.2, open = "never" }',
        "couplings[2].door.height_m:",
        "ceiling",
    ),
    "door of no width": (
        STORE_DOOR,
        'wall_area_m2 = 4.11\ndoor = { width_m = 0.0, height_m = 2.1, open = "never" }',
        "couplings[2].door.width_m:",
        "greater than 0",
    ),
    "more light than the lamps give": ("illuminance_setpoint_lux = 100.0", "illuminance_setpoint_lux = 5000.0", "rooms[3].illuminance_setpoint_lux:", "2000"),
}


def error_lines(err: str) -> list[str]:
    return [line.strip() for line in err.splitlines() if line.strip()]


@pytest.mark.parametrize("case", sorted(NONSENSE))
def test_nonsense_is_refused_by_dmpc_check_one_line_naming_the_field(tmp_path, capsys, case):
    old, new, field, word = NONSENSE[case]
    path = tmp_path / "plan.toml"
    path.write_text(example_with(old, new), encoding="utf-8")
    assert main(["check", str(path)]) == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "OK" not in captured.out
    lines = error_lines(captured.err)
    assert len(lines) == 1, lines
    assert f": {field} " in lines[0] + " " and word in lines[0], lines[0]


def test_several_nonsense_fields_each_get_their_line(tmp_path, capsys):
    text = example_with("floor_area_m2 = 24.0", "floor_area_m2 = 0.0")
    text = text.replace("external_wall_area_m2 = 6.0 ", "external_wall_area_m2 = -6.0 ")
    path = tmp_path / "plan.toml"
    path.write_text(text, encoding="utf-8")
    assert main(["check", str(path)]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert lines[0].endswith("2 problems")
    assert sorted(line.split(":")[0] for line in lines[1:]) == ["rooms[2].external_wall_area_m2", "rooms[3].floor_area_m2"]


def test_a_door_too_large_is_refused_with_the_other_cross_checks(tmp_path, capsys):
    text = example_with(STORE_DOOR, 'wall_area_m2 = 1.0\ndoor = { width_m = 2.0, height_m = 2.1, open = "never" }')
    text = text.replace('rooms = ["s1", "s2"]', 'rooms = ["s1", "s9"]')
    path = tmp_path / "plan.toml"
    path.write_text(text, encoding="utf-8")
    assert main(["check", str(path)]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert [line.split(":")[0] for line in lines[1:]] == ["couplings[2].door", "couplings[7].rooms[1]"]


@pytest.mark.parametrize("strategy", ["rule-based", "distributed"])
def test_nonsense_is_refused_by_dmpc_run(tmp_path, capsys, strategy):
    old, new, field, _ = NONSENSE["door larger than its wall"]
    path = tmp_path / "plan.toml"
    path.write_text(example_with(old, new), encoding="utf-8")
    assert main(["run", str(path), "--strategy", strategy, "--days", "0.02", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(error_lines(err)) == 1 and f": {field}" in err
    assert not (tmp_path / "run").exists()


def test_what_does_make_sense_is_accepted():
    """The edge cases a real building has are valid: a fully glazed facade (no opaque wall), a window
    larger than the opaque wall, a door as tall as the room, a wide opening in a short wall."""
    rooms = [room("glass", facade=0.0, window=14.0), room("big_window", facade=3.0, window=12.0), room("inner", facade=0.0, window=0.0)]
    couplings = [
        {"rooms": ["glass", "inner"], "wall_area_m2": 0.3, "door": {"width_m": 2.0, "height_m": 2.9}},
        {"rooms": ["big_window", "inner"], "wall_area_m2": 1.0, "door": {"width_m": 0.9, "height_m": 3.0, "open": "always"}},
    ]
    scenario = building("edge_cases", rooms, couplings, {"one": ["glass", "big_window", "inner"]})
    assert scenario.room_ids == ["glass", "big_window", "inner"]
