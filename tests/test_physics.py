"""Building physics: the energy balance closes, bookings are consistent, the controller model is the
plant model, and the actuators and blinds behave as physics says."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from dmpc.model.door import closed_form_heat_flow_W, fit_door
from dmpc.plant.simulator import plant_disturbances
from dmpc.model.physics import DISTURBANCE_NAMES, HEAT_CATEGORIES, INPUT_NAMES, BuildingPhysics, door_heat_flow_W
from dmpc.plant.simulator import BuildingSimulator
from dmpc.plant.disturbances import disturbances_for
from dmpc.scenarios.schema import Door

EXTERNAL = ("convector", "cca", "solar", "people", "light", "outdoor")
INTERNAL = ("walls", "doors")
CAT = {c: i for i, c in enumerate(HEAT_CATEGORIES)}
NU, ND = len(INPUT_NAMES), len(DISTURBANCE_NAMES)
DAY_STEPS = 96


@pytest.fixture(scope="module")
def physics(scenario):
    return BuildingPhysics(scenario)


@pytest.fixture(scope="module")
def building(physics):
    model = physics.building_model
    return model, model.function("building")


def varied_inputs(physics, disturbances, k: int, state: np.ndarray) -> np.ndarray:
    """(rooms, 5) realistic, time-varying inputs for interval k of a day that starts at 8:00: a
    proportional convector around 294.5 K with a ripple, the CCA charging the slab at night, blinds
    moving through their range, artificial light topping daylight up to the set-point when occupied."""
    rooms = physics.room_ids
    sc = physics.scenario
    model = physics.building_model
    phase = 2 * np.pi * k / DAY_STEPS
    hour = (8.0 + k * sc.sampling_s / 3600.0) % 24.0
    u = np.zeros((len(rooms), NU))
    cca = 0.1 * (0.15 if 8.0 <= hour < 18.0 else 0.7)  # shared circuit flow: low by day, high at night
    for r, rid in enumerate(rooms):
        room = sc.room(rid)
        air = state[model.index(f"{rid}.air")]
        m_max = room.convector.mass_flow_max_kg_s
        u[r, 0] = np.clip(0.05 * (294.5 - air) + 0.01 * (1 + np.sin(3 * phase + r)), 0.0, m_max)
        u[r, 1] = cca
        u[r, 2] = sc.blinds.position_max * 0.5 * (1 - np.cos(2 * phase + 0.3 * r))  # blinds go down and up twice
        u[r, 3] = sc.blinds.slat_angle_max_deg * ((k + r) % 8) / 8.0
        irradiance = disturbances.facade_irradiance_W_m2[r, k]
        daylight = physics.daylight_illuminance(rid, u[r, 2], u[r, 3], irradiance)
        u[r, 4] = max(0.0, disturbances.illuminance_setpoint_lux[r, k] - daylight)  # light on when occupied and dark
    return u


@pytest.fixture(scope="module")
def one_day(scenario, physics):
    """The coupled building simulated for a day (96 x 900 s) on the real disturbances."""
    assert scenario.sampling_s == 900.0
    simulator = BuildingSimulator(physics, scenario.sampling_s)
    disturbances = disturbances_for(scenario, DAY_STEPS)
    state = simulator.initial_state
    states, outcomes, inputs = [state], [], []
    for k in range(DAY_STEPS):
        u = varied_inputs(physics, disturbances, k, state)
        outcome = simulator.step(
            state, u, plant_disturbances(disturbances, k), disturbances.door_open[:, k], disturbances.comfort_lower_K[:, k], disturbances.comfort_upper_K[:, k]
        )
        outcomes.append(outcome)
        inputs.append(u)
        state = outcome.state
        states.append(state)
    return simulator, disturbances, np.array(states), outcomes, np.array(inputs)


def test_the_day_exercised_every_source(one_day, physics):
    _, disturbances, states, outcomes, inputs = one_day
    heat = np.sum([o.heat_J for o in outcomes], axis=0)  # (rooms, categories)
    for category in ("convector", "cca", "solar", "people", "light"):
        assert np.all(heat[:, CAT[category]] > 0), category
    assert np.all(heat[:, CAT["outdoor"]] < 0)  # January: the facade loses heat
    assert disturbances.door_open.any() and not disturbances.door_open.all()  # doors open during office hours only
    assert inputs[:, :, 4].max() > 0 and inputs[:, :, 4].min() == 0
    assert np.ptp(inputs[:, :, 0]) > 0.02 and np.ptp(inputs[:, :, 1]) > 0.05 and np.ptp(inputs[:, :, 2]) > 0.9
    # realistic: the rooms stay in an office's range of temperatures
    air = states[:, [physics.building_model.index(f"{r}.air") for r in physics.room_ids]]
    assert 289.0 < air.min() and air.max() < 299.0


def test_energy_balance_closes_over_a_day(one_day):
    _, _, _, outcomes, _ = one_day
    external = np.array([o.heat_J[:, [CAT[c] for c in EXTERNAL]].sum() for o in outcomes])
    stored = np.array([o.stored_J for o in outcomes])
    heat_input = sum(np.clip(o.heat_J[:, [CAT[c] for c in EXTERNAL]], 0, None).sum() for o in outcomes)
    error = abs(external.sum() - stored.sum())
    relative = error / heat_input
    print(
        f"\nenergy balance over one day: heat in {heat_input / 3.6e6:.3f} kWh, net external {external.sum() / 3.6e6:.4f} kWh, "
        f"stored {stored.sum() / 3.6e6:.4f} kWh, |error| {error:.3e} J, relative {relative:.3e}"
    )
    assert relative < 5e-3
    # step by step as well
    step_input = np.array([np.clip(o.heat_J[:, [CAT[c] for c in EXTERNAL]], 0, None).sum() for o in outcomes])
    assert np.max(np.abs(external - stored) / step_input) < 5e-3


def test_stored_J_is_the_capacity_weighted_temperature_change(one_day):
    simulator, _, states, outcomes, _ = one_day
    for k in (0, 40, 95):
        assert outcomes[k].stored_J == pytest.approx(simulator.capacities @ (states[k + 1] - states[k]), rel=1e-12)


def test_each_room_balances_with_its_walls_and_doors(one_day, physics):
    """Per room: all eight categories together are what the room's own nodes stored."""
    simulator, _, states, outcomes, _ = one_day
    names = simulator.model.node_names
    total_in = np.sum([np.abs(o.heat_J).sum() for o in outcomes])
    for r, rid in enumerate(physics.room_ids):
        own = np.array([n.startswith(f"{rid}.") for n in names])
        stored = simulator.capacities[own] @ (states[-1, own] - states[0, own])
        booked = sum(o.heat_J[r].sum() for o in outcomes)
        assert abs(booked - stored) < 1e-5 * total_in, rid


def test_doors_cancel_building_wide_and_walls_are_what_the_inner_walls_gave(one_day):
    simulator, _, states, outcomes, _ = one_day
    door_sum = np.array([o.heat_J[:, CAT["doors"]].sum() for o in outcomes])
    door_size = np.array([np.abs(o.heat_J[:, CAT["doors"]]).sum() for o in outcomes])
    assert door_size.max() > 1e4  # doors did exchange heat on that day (J per step)
    assert np.all(np.abs(door_sum) <= 1e-9 * door_size.max() + 1e-6)
    # heat booked as "walls" into the rooms' air is exactly what the inner walls lost
    wall = np.array([n.startswith("wall") for n in simulator.model.node_names])
    for k in (0, 30, 95):
        wall_lost = -simulator.capacities[wall] @ (states[k + 1, wall] - states[k, wall])
        walls_booked = outcomes[k].heat_J[:, CAT["walls"]].sum()
        assert walls_booked == pytest.approx(wall_lost, rel=1e-5, abs=1.0)


def building_point(model, physics, seed=0):
    """A random state near 293 K and random, admissible inputs and disturbances."""
    rng = np.random.default_rng(seed)
    n_rooms = len(physics.room_ids)
    x = 293.0 + rng.normal(0.0, 1.0, len(model.nodes))
    u = np.column_stack(
        [rng.uniform(0, 0.1, n_rooms), rng.uniform(0, 0.1, n_rooms), rng.uniform(0, 1, n_rooms), rng.uniform(0, 90, n_rooms), rng.uniform(0, 500, n_rooms)]
    ).ravel()
    d = np.column_stack([np.full(n_rooms, 275.0), rng.uniform(0, 400, n_rooms), rng.uniform(0, 3, n_rooms)]).ravel()
    doors = np.ones(int(model.doors.numel()))
    return x, u, d, doors


def test_door_heat_zero_when_shut_and_into_the_colder_room_when_open(building, physics):
    model, f = building
    sc = physics.scenario
    x, u, d, _ = building_point(model, physics)
    i12 = next(i for i, c in enumerate(sc.couplings) if c.rooms == ("room1", "room2"))
    x = x.copy()
    x[model.index("room1.air")] = 291.0  # room1 colder by 2 K
    x[model.index("room2.air")] = 293.0
    shut = np.zeros(int(model.doors.numel()))
    _, heat = f(x, u, d, shut)
    heat = np.array(heat).reshape(len(physics.room_ids), len(HEAT_CATEGORIES))
    assert np.all(heat[:, CAT["doors"]] == 0.0)
    only_12 = shut.copy()
    only_12[i12] = 1.0
    _, heat = f(x, u, d, only_12)
    heat = np.array(heat).reshape(len(physics.room_ids), len(HEAT_CATEGORIES))
    r1, r2 = physics.room_ids.index("room1"), physics.room_ids.index("room2")
    assert heat[r1, CAT["doors"]] > 50.0  # W into the colder room: a 1.9 m2 door at 2 K moves a few hundred W
    assert heat[r2, CAT["doors"]] == pytest.approx(-heat[r1, CAT["doors"]], rel=1e-12)
    others = [r for r in range(len(physics.room_ids)) if r not in (r1, r2)]
    assert np.all(heat[others, CAT["doors"]] == 0.0)
    # reverse the gradient: the flow reverses
    x[model.index("room1.air")], x[model.index("room2.air")] = 293.0, 291.0
    _, heat = f(x, u, d, only_12)
    assert np.array(heat).reshape(len(physics.room_ids), -1)[r1, CAT["doors"]] < -50.0


@pytest.mark.parametrize("room_id", ["room1", "room3", "room6"])
def test_coupled_zone_model_is_the_building_model(building, physics, room_id):
    """With the neighbours' air as parameters, a zone's ODE equals the building's for its nodes."""
    model, f = building
    sc = physics.scenario
    zone = physics.zone_model(room_id, coupled=True)
    assert zone.neighbour_air is not None
    g = zone.function("zone")
    r = physics.room_ids.index(room_id)
    for seed in range(3):
        x, u, d, doors = building_point(model, physics, seed)
        doors = np.random.default_rng(seed + 10).integers(0, 2, doors.size).astype(float)
        xdot_b, heat_b = (np.array(v).ravel() for v in f(x, u, d, doors))
        idx = [model.index(n) for n in zone.node_names]
        neighbour_air = [x[model.index(f"{nb}.air")] for nb in sc.neighbours_of(room_id)]
        xdot_z, heat_z = (
            np.array(v).ravel() for v in g(x[idx], u[r * NU : (r + 1) * NU], d[r * ND : (r + 1) * ND], doors[sc.couplings_of(room_id)], neighbour_air)
        )
        assert np.abs(xdot_b[idx]).max() > 1e-4  # not a trivial equilibrium
        np.testing.assert_allclose(xdot_z, xdot_b[idx], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(heat_z, heat_b[r * len(HEAT_CATEGORIES) : (r + 1) * len(HEAT_CATEGORIES)], rtol=1e-12, atol=1e-9)


def test_isolated_zone_model_ignores_the_neighbours(building, physics):
    model, f = building
    zone = physics.zone_model("room3", coupled=False)
    assert zone.neighbour_air is None
    assert len(zone.parameters) == 3  # u, d, doors: no neighbour air
    g = zone.function("isolated")
    x, u, d, _ = building_point(model, physics)
    idx = [model.index(n) for n in zone.node_names]
    r = physics.room_ids.index("room3")
    doors_open = np.ones(int(zone.doors.numel()))
    xdot, heat = (np.array(v).ravel() for v in g(x[idx], u[r * NU : (r + 1) * NU], d[r * ND : (r + 1) * ND], doors_open))
    assert heat[CAT["doors"]] == 0.0  # the neighbour is taken at the room's own temperature: no door exchange
    # wall faces see the room's own air on both sides: moving the neighbours' air in the building
    # changes the coupled zone's wall dynamics, but the isolated model has no way to see it
    coupled = physics.zone_model("room3", coupled=True)
    own_air = x[model.index("room3.air")]
    xdot_c, _ = (np.array(v).ravel() for v in coupled.function()(x[idx], u[r * NU : (r + 1) * NU], d[r * ND : (r + 1) * ND], doors_open, [own_air] * 3))
    np.testing.assert_allclose(xdot, xdot_c, rtol=1e-12, atol=1e-15)


def actuator_heat(physics, category: str, flows):
    """Heat into room1 from the convector or the CCA at the given flows, all nodes at 293.15 K."""
    zone = physics.zone_model("room1", coupled=False)
    g = zone.function()
    x = np.full(len(zone.nodes), 293.15)
    out = []
    for m in flows:
        u = np.array([m, 0.0, 0.0, 0.0, 0.0]) if category == "convector" else np.array([0.0, m, 0.0, 0.0, 0.0])
        _, heat = g(x, u, [275.0, 0.0, 0.0], np.zeros(int(zone.doors.numel())))
        out.append(float(np.array(heat).ravel()[CAT[category]]))
    return np.array(out)


@pytest.mark.parametrize("category", ["convector", "cca"])
def test_actuator_heat_zero_at_no_flow_increasing_concave_saturating(physics, category):
    sc = physics.scenario
    room, circuit = sc.room("room1"), sc.circuit_of("room1")
    if category == "convector":
        supply, ua, m_max = room.convector.supply_temperature_K, room.convector.ua_W_K, room.convector.mass_flow_max_kg_s
    else:
        supply, ua, m_max = circuit.supply_temperature_K, circuit.ua_W_m2K * room.floor_area_m2, circuit.mass_flow_max_kg_s
    flows = np.linspace(0.0, m_max, 21)
    heat = actuator_heat(physics, category, flows)
    assert heat[0] == 0.0
    assert np.all(np.diff(heat) > 0)
    assert np.all(np.diff(heat, 2) < 0)  # concave: each extra kg/s buys less
    limit = ua * (supply - 293.15)  # infinite flow: the body sees the supply temperature through UA
    assert np.all(heat < limit)
    big = actuator_heat(physics, category, [100 * m_max])[0]
    assert big == pytest.approx(limit, rel=0.01)
    # at small flow the water leaves at the body temperature: heat ~ m cp (Ts - Tb)
    small = actuator_heat(physics, category, [1e-4])[0]
    assert small == pytest.approx(1e-4 * 4186.0 * (supply - 293.15), rel=0.01)


def test_closing_the_blinds_lowers_solar_gain_and_daylight(physics):
    zone = physics.zone_model("room4", coupled=False)
    g = zone.function()
    x = np.full(len(zone.nodes), 293.15)
    irradiance = 400.0

    def solar(position, slat):
        _, heat = g(x, [0.0, 0.0, position, slat, 0.0], [275.0, irradiance, 0.0], np.zeros(int(zone.doors.numel())))
        return float(np.array(heat).ravel()[CAT["solar"]])

    def daylight(position, slat):
        return float(physics.daylight_illuminance("room4", position, slat, irradiance))

    positions = np.linspace(0, 1, 6)
    for fn in (solar, daylight):
        values = np.array([fn(p, 45.0) for p in positions])
        assert np.all(np.diff(values) < 0), fn.__name__
        slats = np.array([fn(1.0, a) for a in np.linspace(0, 90, 7)])
        assert np.all(np.diff(slats) < 0), fn.__name__
        assert fn(0.0, 0.0) == pytest.approx(fn(0.0, 90.0))  # retracted blinds: the slat angle does not matter
    assert solar(1.0, 90.0) > 0  # the facade still absorbs sun
    assert daylight(0.0, 0.0) > 10 * daylight(1.0, 90.0)
    assert daylight(0.5, 45.0) == pytest.approx(0.5 * (daylight(0.0, 0.0) + daylight(1.0, 45.0)))  # linear in position


def test_state_counts(physics):
    assert len(physics.zone_model("room1").nodes) == 12  # air, 3 facade, window, 3 slab + 2 inner walls x 2
    assert len(physics.zone_model("room3").nodes) == 14  # ... + 3 inner walls x 2
    assert len(physics.zone_model("room3", coupled=False).nodes) == 14
    assert len(physics.building_model.nodes) == 6 * 8 + 7 * 2
    assert int(physics.building_model.u.numel()) == 6 * NU
    assert int(physics.zone_model("room3").neighbour_air.numel()) == 3


def test_door_heat_is_the_polynomial_inside_its_range_and_keeps_growing_beyond():
    """Inside the fit range the network's door exchange is the fitted polynomial, to the last bit;
    beyond it (where the polynomial turns over and would pump heat from the cold room into the warm
    one) the closed form continues it: continuous at the edge, antisymmetric, always into the colder
    room and growing with the difference, with a finite slope everywhere."""
    door = Door(width_m=0.9, height_m=2.1)
    fit = fit_door(door)
    dT = ca.SX.sym("dT")
    q = door_heat_flow_W(door, fit, dT)
    heat = ca.Function("heat", [dT], [q])
    slope = ca.Function("slope", [dT], [ca.jacobian(q, dT), ca.hessian(q, dT)[0]])
    inside = np.linspace(-fit.fit_range_K, fit.fit_range_K, 601)
    np.testing.assert_array_equal(np.array(heat(inside.reshape(1, -1))).ravel(), fit.heat_flow_W(inside))
    edge = fit.fit_range_K
    assert float(heat(edge + 1e-9)) == pytest.approx(fit.heat_flow_W(edge), rel=1e-8)
    wide = np.linspace(-20.0, 20.0, 4001)
    values = np.array(heat(wide.reshape(1, -1))).ravel()
    np.testing.assert_allclose(values[::-1], -values, rtol=0, atol=1e-9)  # antisymmetric
    assert np.all(np.diff(values[wide >= 0]) > 0)  # grows with the difference (the polynomial alone peaks at the edge)
    assert fit.heat_flow_W(2 * edge) < fit.heat_flow_W(edge)  # ... which is why
    # far out it follows the closed form, offset by the polynomial's error at the edge
    offset = closed_form_heat_flow_W(door, edge) - fit.heat_flow_W(edge)
    assert float(heat(10.0)) == pytest.approx(closed_form_heat_flow_W(door, 10.0) - offset, rel=1e-12)
    for x in (0.0, edge, -edge, 5.0, 1e-12):
        first, second = (float(v) for v in slope(x))
        assert np.isfinite(first) and first > 0 and np.isfinite(second), x
