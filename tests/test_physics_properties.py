"""Property-based tests of the physics on generated buildings (hypothesis).

Each example is a valid building of 1 to 12 rooms: random floor areas, heights and orientations;
rooms with facade and window, with a facade and no window, fully glazed (no opaque wall) or interior
(neither); random inner walls between any pairs, with or without doors that open in office hours,
always or never; one to many CCA circuits; a random start in the year. For each: the plant's energy
balance closes over a few steps, every zone model's derivatives are the building model's, and one
distributed MPC step and one rule-based step give finite inputs within their bounds.

The horizons are short (2 to 4 intervals) so that the whole module runs in well under a minute.
Counterexamples hypothesis found and shrank are kept below as regular tests, written out.
"""

from __future__ import annotations

import datetime as dt

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_floorplans import assert_zone_models_match, balance_errors, simulate

from dmpc.coordinator.closed_loop import RuleBasedStrategy, ZoneStrategy
from dmpc.model.physics import HEAT_CATEGORIES, BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.scenarios.schema import ARTIFICIAL_LIGHT_MAX_LUX, Scenario, scenario_from_dict

KINDS = ("facade and window", "facade, no window", "fully glazed", "interior")
PROPERTY = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def area(draw, low: float, high: float) -> float:
    return round(draw(st.floats(low, high, allow_nan=False, allow_infinity=False)), 2)


@st.composite
def buildings(draw, max_rooms: int = 12) -> dict:
    """A valid scenario as a dict (see the module docstring)."""
    n = draw(st.integers(1, max_rooms))
    rooms = []
    for i in range(n):
        kind = draw(st.sampled_from(KINDS))
        rooms.append(
            {
                "id": f"r{i}",
                "floor_area_m2": area(draw, 2.0, 80.0),
                "height_m": area(draw, 2.4, 4.5),
                "facade_azimuth_deg": float(draw(st.integers(0, 359))),
                "external_wall_area_m2": area(draw, 0.05, 40.0) if kind in KINDS[:2] else 0.0,
                "window": {"area_m2": area(draw, 0.05, 20.0) if kind in (KINDS[0], KINDS[2]) else 0.0},
                "occupants": draw(st.integers(0, 5)),
                "illuminance_setpoint_lux": draw(st.sampled_from([0.0, 100.0, 300.0, 500.0, 750.0])),
                "infiltration_ach": draw(st.sampled_from([0.0, 0.2, 0.5, 1.0])),
                "initial_temperature_K": draw(st.floats(292.0, 295.0)),
            }
        )
    pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
    density = draw(st.sampled_from([0.0, 15, 35, 70]))  # percent of the pairs of rooms that share a wall
    chosen = [pair for pair in pairs if draw(st.integers(0, 99)) < density]
    couplings = []
    for a, b in chosen:
        ceiling = min(rooms[a]["height_m"], rooms[b]["height_m"])
        wall = area(draw, 0.5, 30.0)
        coupling = {"rooms": [f"r{a}", f"r{b}"], "wall_area_m2": wall}
        if draw(st.booleans()):
            width = area(draw, 0.6, 2.0)
            height = min(area(draw, 1.8, 2.4), ceiling)
            coupling["door"] = {"width_m": width, "height_m": height, "open": draw(st.sampled_from(["occupied", "always", "never"]))}
            coupling["wall_area_m2"] = max(wall, round(width * (ceiling - height) + 0.01, 2))  # the door fits in its wall
        couplings.append(coupling)
    n_circuits = draw(st.integers(1, n))
    member_of = draw(st.lists(st.integers(0, n_circuits - 1), min_size=n, max_size=n))
    circuits = [
        {"id": f"c{c}", "rooms": [f"r{i}" for i in range(n) if member_of[i] == c], "mass_flow_max_kg_s": draw(st.sampled_from([0.05, 0.1, 0.2]))}
        for c in range(n_circuits)
        if c in member_of
    ]
    start = dt.datetime(1999, draw(st.integers(1, 12)), draw(st.integers(1, 28)), draw(st.integers(0, 23)))
    return {
        "name": "generated",
        "start": start,
        "duration_days": 1.0,
        "sampling_s": 900.0,
        "horizon_steps": draw(st.integers(2, 4)),
        "collocation_points": draw(st.integers(1, 2)),
        "weather": {"format": "tmy3", "file": "723170TYA.CSV"},
        "rooms": rooms,
        "couplings": couplings,
        "cca_circuits": circuits,
    }


def scenario_of(data: dict) -> Scenario:
    return scenario_from_dict(data, source="generated")


# -- the properties --------------------------------------------------------------------------------


def check_energy_balance(scenario: Scenario, steps: int = 3):
    """The network conserves heat by construction: at any state, the heat stored per second (the
    capacities times the derivatives) is what the external sources booked, to round-off. Over a few
    simulated periods the booked heat and the stored heat then agree to the integrator's accuracy
    (tolerance 1e-8; its quadratures are not error-controlled: measured up to ~1.2e-7 of the heat
    that crossed the boundary), for the building and for each room with its walls and doors; the
    doors' exchange cancels to round-off."""
    physics = BuildingPhysics(scenario)
    model = physics.building_model
    n_rooms = len(physics.room_ids)
    rng = np.random.default_rng(7)
    external = [HEAT_CATEGORIES.index(c) for c in ("convector", "cca", "solar", "people", "light", "outdoor")]
    f = model.function()
    for _ in range(3):
        x = 293.0 + rng.normal(0.0, 3.0, len(model.nodes))
        u = np.column_stack(
            [rng.uniform(0, 0.1, n_rooms), rng.uniform(0, 0.05, n_rooms), rng.uniform(0, 1, n_rooms), rng.uniform(0, 90, n_rooms), rng.uniform(0, 500, n_rooms)]
        ).ravel()
        d = np.column_stack([rng.uniform(260, 305, n_rooms), rng.uniform(0, 800, n_rooms), rng.uniform(0, 5, n_rooms)]).ravel()
        doors = rng.uniform(0, 1, int(model.doors.numel()))
        xdot, heat = (np.array(v).ravel() for v in f(x, u, d, doors))
        heat = heat.reshape(n_rooms, len(HEAT_CATEGORIES))
        assert np.all(np.isfinite(xdot)) and np.all(np.isfinite(heat))
        stored_W = model.capacities @ xdot
        assert abs(stored_W - heat[:, external].sum()) <= 1e-10 * (model.capacities @ np.abs(xdot) + np.abs(heat).sum())
    simulator, states, outcomes = simulate(scenario, steps)
    errors = balance_errors(simulator, states, outcomes)
    assert np.all(np.isfinite(states))
    assert errors["building"] < 1e-6 and errors["steps"] < 1e-6, errors
    assert errors["room"] < 1e-6 and errors["doors"] < 1e-12, errors


def check_mpc_and_rule_based_steps(scenario: Scenario):
    """One distributed MPC step (every ADMM iteration) and one rule-based step from the initial state."""
    physics = BuildingPhysics(scenario)
    disturbances = disturbances_for(scenario, 1 + scenario.horizon_steps)
    state = physics.initial_state(physics.building_nodes)
    for strategy in (ZoneStrategy(physics, "distributed"), RuleBasedStrategy(physics)):
        report = strategy.decide(0, state, disturbances)
        inputs = report.inputs
        assert inputs.shape == (len(physics.room_ids), 5) and np.all(np.isfinite(inputs)), inputs
        for r, rid in enumerate(physics.room_ids):
            # within the bounds, up to IPOPT's relaxation of them (1e-8 of the input's scale)
            upper = [
                scenario.room(rid).convector.mass_flow_max_kg_s,
                scenario.circuit_of(rid).mass_flow_max_kg_s,
                scenario.blinds.position_max,
                scenario.blinds.slat_angle_max_deg,
                ARTIFICIAL_LIGHT_MAX_LUX,
            ]
            scale = [upper[0], upper[1], 1.0, 90.0, 500.0]
            for i in range(5):
                assert -1e-7 * scale[i] <= inputs[r, i] <= upper[i] + 1e-7 * scale[i], (rid, i, inputs[r])
        if isinstance(strategy, ZoneStrategy):  # every zone's last solve succeeded (none fell back)
            assert strategy.last_outcomes and not [r for r, o in strategy.last_outcomes.items() if o.failed], report.events


@settings(PROPERTY, max_examples=50)
@given(buildings())
def test_energy_balance_closes_on_generated_buildings(data):
    check_energy_balance(scenario_of(data))


@settings(PROPERTY, max_examples=30)
@given(buildings())
def test_zone_models_are_the_building_model_on_generated_buildings(data):
    assert_zone_models_match(BuildingPhysics(scenario_of(data)), seeds=[0])


@settings(PROPERTY, max_examples=12)
@given(buildings(max_rooms=8))
def test_one_distributed_and_one_rule_based_step_give_finite_inputs(data):
    check_mpc_and_rule_based_steps(scenario_of(data))


def test_generated_buildings_cover_what_they_promise():
    """The generator reaches every kind of room, doors of every kind, isolated rooms and lone circuits."""
    seen = set()

    @settings(max_examples=200, deadline=None, database=None)
    @given(buildings())
    def collect(data):
        sc = scenario_of(data)
        for r in sc.rooms:
            kind = (r.external_wall_area_m2 > 0, r.window.area_m2 > 0)
            seen.add({(True, True): KINDS[0], (True, False): KINDS[1], (False, True): KINDS[2], (False, False): KINDS[3]}[kind])
            if not sc.couplings_of(r.id):
                seen.add("isolated room")
            if len(sc.neighbours_of(r.id)) >= 4:
                seen.add("four or more neighbours")
        seen.update(f"door {c.door.open}" for c in sc.couplings if c.door is not None)
        if any(len(c.rooms) == 1 for c in sc.cca_circuits):
            seen.add("circuit of one room")
        if any(len(c.rooms) >= 4 for c in sc.cca_circuits):
            seen.add("circuit of four or more rooms")
        if len(sc.rooms) == 12:
            seen.add("12 rooms")

    collect()
    assert seen >= {
        *KINDS,
        "isolated room",
        "four or more neighbours",
        "door occupied",
        "door always",
        "door never",
        "circuit of one room",
        "circuit of four or more rooms",
    }, seen


# -- counterexamples hypothesis found, written out ---------------------------------------------------


def generated(rooms: list[dict], couplings: list[dict], start: dt.datetime = dt.datetime(1999, 1, 1)) -> Scenario:
    """A scenario like the generator's (2-interval horizon, one collocation point, one circuit)."""
    return scenario_of(
        {
            "name": "generated",
            "start": start,
            "duration_days": 1.0,
            "sampling_s": 900.0,
            "horizon_steps": 2,
            "collocation_points": 1,
            "weather": {"format": "tmy3", "file": "723170TYA.CSV"},
            "rooms": rooms,
            "couplings": couplings,
            "cca_circuits": [{"id": "c0", "rooms": [r["id"] for r in rooms], "mass_flow_max_kg_s": 0.05}],
        }
    )


def small_room(room_id: str, floor: float = 2.0, facade: float = 0.0, window: float = 0.0, height: float = 2.4) -> dict:
    return {
        "id": room_id,
        "floor_area_m2": floor,
        "height_m": height,
        "facade_azimuth_deg": 0.0,
        "external_wall_area_m2": facade,
        "window": {"area_m2": window},
        "occupants": 0,
        "illuminance_setpoint_lux": 0.0,
        "infiltration_ach": 0.0,
        "initial_temperature_K": 292.0,
    }


def test_found_a_small_heated_room_behind_an_always_open_door():
    """Found as a nine-room building (shrunk by hypothesis, then by hand to the two rooms that
    matter): a 2 m2 room whose full convector heats it by ~9 K in one period, behind an always-open
    door to an interior room. Past the door polynomial's 3 K fit range its exchange fell with the
    difference, pumping heat into the warmer room: the plant ran away (CVODES CV_TOO_MUCH_WORK).
    The closed form now continues the polynomial there (physics.door_heat_flow_W)."""
    scenario = generated(
        [small_room("r4", facade=0.05, window=0.05), small_room("r7", floor=16.66)],
        [{"rooms": ["r4", "r7"], "wall_area_m2": 0.5, "door": {"width_m": 0.6, "height_m": 1.8, "open": "always"}}],
    )
    check_energy_balance(scenario)
    simulator, states, _ = simulate(scenario, 3)
    model = simulator.model
    air = states[:, [model.index("r4.air"), model.index("r7.air")]]
    assert np.max(air[:, 0] - air[:, 1]) > 3.0  # the door did leave the polynomial's range
    assert np.all(np.diff(air[1:, 0]) < 0) and air.max() < 305.0  # no runaway: the warm room then cools towards the other
    check_mpc_and_rule_based_steps(scenario)


def test_found_a_room_balance_at_the_integrators_tolerance():
    """Found with the first tolerance of the per-room balance (1e-8 relative): nine 2 m2 rooms heated
    by 16 K in one period; each room's walls and doors are quadratures integrated beside the states,
    so its own balance closes to about 1e-8, the integrator's tolerance, not to round-off."""
    rooms = [small_room("r0", height=3.0), small_room("r1", facade=2.0, height=3.0)]
    rooms += [small_room(f"r{i}", height=3.0) for i in (2, 3)]
    rooms += [small_room(f"r{i}", facade=1.0, window=1.0, height=3.0) for i in (4, 5, 6)]
    rooms += [small_room(f"r{i}", height=3.0) for i in (7, 8)]
    scenario = generated(rooms, [{"rooms": ["r0", "r1"], "wall_area_m2": 1.0, "door": {"width_m": 0.75, "height_m": 2.0, "open": "always"}}])
    simulator, states, outcomes = simulate(scenario, 3)
    errors = balance_errors(simulator, states, outcomes)
    assert 1e-9 < errors["room"] < 1e-6, errors
    check_energy_balance(scenario)


def test_found_an_adiabatic_room_balance_at_the_integrators_accuracy():
    """Found with the first tolerance of the building's balance (1e-7 relative): an office and an
    interior room with no walls to anyone, no infiltration, heated; the balance closed to 1.06e-7 at
    the plant's tolerance, to 1e-13 at 1e-10: what remains is integration error, not lost heat."""
    office = small_room("r0", floor=20.0, facade=8.0, window=3.0, height=4.0)
    inner = small_room("r1", floor=7.0, height=3.0)
    check_energy_balance(generated([office, inner], []))
