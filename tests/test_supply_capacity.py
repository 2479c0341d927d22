"""A CCA circuit's pump capacity (``pump_mass_flow_max_kg_s``, issue 24 item 1): the ADMM's z-update
is the constrained minimum (checked against a brute-force search), the coordinator never asks for
more, the plant never delivers more, the centralized problem keeps within it, and decentralized MPC,
which knows nothing of it, asks for more than it gets.

The closed loops run a 6-hour copy of the six-room building from midnight with the convector priced
ten times higher: with the scenario's own weights a 6-hour horizon leaves the slab idle (its heat
comes out after the horizon), here every room wants its full CCA flow, so a pump at 60 % of the
sections' summed maximum binds (``test_without_the_capacity_the_rooms_want_more_than_it`` shows it).
"""

from __future__ import annotations

import numpy as np
import pytest

from dmpc.coordinator.admm import ConsensusState, global_cca
from dmpc.coordinator.centralized import CentralizedProblem
from dmpc.coordinator.closed_loop import run_closed_loop
from dmpc.coordinator.engine import StepEngine, ZoneAnswer
from dmpc.model.physics import INPUT, INPUT_NAMES, BuildingPhysics
from dmpc.messages import PlantTrigger
from dmpc.plant.disturbances import disturbances_for
from dmpc.plant.process import Plant
from dmpc.plant.supply import deliverable_inputs
from dmpc.scenarios.schema import CcaCircuit, ScenarioError, scenario_from_dict

STEPS = 3
SHARE = 0.6  # the pump's capacity as a share of the sections' summed maximum
TOLERANCE_KG_S = 1e-9


def capacity_of(circuit) -> float:
    return SHARE * circuit.mass_flow_max_kg_s * len(circuit.rooms)


def short_copy(scenario, capacity: bool = True):
    """The 6-hour, midnight, expensive-convector copy (module docstring), with or without the pump capacity."""
    data = scenario.model_dump(mode="json")
    data.update(horizon_steps=24, start="1999-01-04T00:00:00")
    data["costs"]["convector_weight"] = 10.0 * data["costs"]["convector_weight"]
    data["admm"].update(primal_threshold=1e-5, dual_threshold=1e-5)  # every step runs its iterations: many z-updates to check
    if capacity:
        for circuit in data["cca_circuits"]:
            circuit["pump_mass_flow_max_kg_s"] = capacity_of(scenario.cca_circuits[0])
    return scenario_from_dict(data)


def eq10_objective(copies: np.ndarray, duals: np.ndarray, rho: float, z: np.ndarray) -> np.ndarray:
    """Eq. 10's objective per interval (N,): sum_i lambda_i (u_i - z) + rho/2 (u_i - z)^2, copies and duals (zones, N)."""
    deviation = copies - z
    return (duals * deviation + 0.5 * rho * deviation**2).sum(axis=0)


def test_the_section_bound_is_the_pump_capacity_shared_evenly():
    free = CcaCircuit(id="c", rooms=["a", "b", "c", "d"], mass_flow_max_kg_s=0.1)
    assert free.section_flow_max_kg_s == 0.1
    assert CcaCircuit(id="c", rooms=["a", "b", "c", "d"], mass_flow_max_kg_s=0.1, pump_mass_flow_max_kg_s=0.3).section_flow_max_kg_s == pytest.approx(0.075)
    unlimiting = CcaCircuit(id="c", rooms=["a", "b"], mass_flow_max_kg_s=0.1, pump_mass_flow_max_kg_s=0.5)  # a pump that is not the limit
    assert unlimiting.section_flow_max_kg_s == 0.1
    with pytest.raises(ValueError, match="pump_mass_flow_max_kg_s"):
        CcaCircuit(id="c", rooms=["a"], pump_mass_flow_max_kg_s=0.0)


def test_a_scenario_with_a_bad_capacity_is_refused_with_the_field_named(scenario):
    data = scenario.model_dump(mode="json")
    data["cca_circuits"][0]["pump_mass_flow_max_kg_s"] = -1.0
    with pytest.raises(ScenarioError, match="pump_mass_flow_max_kg_s"):
        scenario_from_dict(data)


@pytest.mark.parametrize("seed", range(20))
def test_the_z_update_is_the_constrained_minimum_of_eq10_found_by_brute_force(seed):
    """Random copies, duals, penalty and capacity: the z-update's objective is at most the best of a
    dense grid over the feasible set (a brute-force reference), it is within the set, and the summed
    flow of the sections never exceeds the pump's capacity."""
    rng = np.random.default_rng(seed)
    zones, N = int(rng.integers(1, 9)), int(rng.integers(1, 12))
    section_max = float(rng.uniform(0.02, 0.3))
    capacity = float(rng.uniform(0.05, 1.2)) * section_max * zones  # from far below the sections' summed maximum to above it
    circuit = CcaCircuit(id="c", rooms=[f"r{i}" for i in range(zones)], mass_flow_max_kg_s=section_max, pump_mass_flow_max_kg_s=capacity)
    rho = float(10 ** rng.uniform(-1, 2))
    copies = rng.uniform(-0.2, 1.5, (zones, N)) * section_max
    duals = rng.normal(0.0, 0.5, (zones, N)) * rho * section_max
    bound = circuit.section_flow_max_kg_s
    z = global_cca({f"r{i}": copies[i] for i in range(zones)}, {f"r{i}": duals[i] for i in range(zones)}, rho, bound)
    assert np.all(z >= 0.0) and np.all(z <= bound)
    assert np.all(zones * z <= circuit.pump_mass_flow_max_kg_s + TOLERANCE_KG_S)
    grid = np.linspace(0.0, bound, 20001)[:, None] * np.ones((1, N))  # (points, N), spacing bound / 20000
    values = np.stack([eq10_objective(copies, duals, rho, g) for g in grid])  # (points, N)
    best = values.min(axis=0)
    ours = eq10_objective(copies, duals, rho, z)
    assert np.all(ours <= best + 1e-12 * (1 + np.abs(best)))
    np.testing.assert_allclose(z, grid[values.argmin(axis=0), 0], atol=bound / 20000)


def test_the_engine_never_sends_a_z_above_the_capacity_however_hard_the_zones_ask(scenario):
    """Zones that keep asking for their full flow: every iteration's z stays at the capacity's share,
    and the duals grow, the price of the capacity the zones see in their next solves."""
    capped = short_copy(scenario)
    circuit = capped.cca_circuits[0]
    engine = StepEngine(capped)
    engine.begin_step(0, capped.room_ids)
    N = capped.horizon_steps
    full = np.full(N, circuit.mass_flow_max_kg_s)
    for k in range(1, 6):
        update = engine.iterate(k, {z: ZoneAnswer(full, None, 0.0, 1, "Solve_Succeeded", True) for z in capped.room_ids})
        assert np.all(len(circuit.rooms) * update.z[circuit.id] <= circuit.pump_mass_flow_max_kg_s + TOLERANCE_KG_S)
        np.testing.assert_allclose(update.z[circuit.id], circuit.section_flow_max_kg_s)
        for zone in capped.room_ids:
            np.testing.assert_allclose(update.duals[zone], k * capped.admm.rho * (circuit.mass_flow_max_kg_s - circuit.section_flow_max_kg_s))


def test_without_a_capacity_the_consensus_state_is_the_old_one():
    """No capacity: the bound is the section's, as before (the z-update clips to the actuator's range)."""
    state = ConsensusState(4, 1.0, CcaCircuit(id="c", rooms=["a", "b"]).section_flow_max_kg_s, 0.01, 0.2, 0.2)
    result = state.iterate({"a": np.full(4, 0.2), "b": np.full(4, 0.1)}, {}, {})
    np.testing.assert_array_equal(result.z, np.full(4, 0.1))


@pytest.mark.parametrize("seed", range(10))
def test_the_plant_scales_every_sections_flow_down_to_the_pump_in_proportion(scenario, seed):
    rng = np.random.default_rng(seed)
    capped = short_copy(scenario)
    circuit = capped.cca_circuits[0]
    inputs = rng.uniform(0.0, 1.0, (len(capped.room_ids), len(INPUT_NAMES)))
    inputs[:, INPUT.cca_mass_flow_kg_s] = rng.uniform(0.0, circuit.mass_flow_max_kg_s, len(capped.room_ids))
    delivered = deliverable_inputs(capped, capped.room_ids, inputs)
    asked, got = inputs[:, INPUT.cca_mass_flow_kg_s], delivered[:, INPUT.cca_mass_flow_kg_s]
    np.testing.assert_array_equal(np.delete(delivered, INPUT.cca_mass_flow_kg_s, axis=1), np.delete(inputs, INPUT.cca_mass_flow_kg_s, axis=1))
    if asked.sum() <= circuit.pump_mass_flow_max_kg_s:
        np.testing.assert_array_equal(got, asked)
    else:
        assert got.sum() == pytest.approx(circuit.pump_mass_flow_max_kg_s, rel=1e-12)
        np.testing.assert_allclose(got / asked, got.sum() / asked.sum(), rtol=1e-12)  # one factor for every section


def test_the_bus_plant_delivers_at_most_the_capacity_and_measures_what_it_delivered(scenario):
    """A trigger asking every section for its full flow: the plant applies and reports the capacity's share."""
    capped = short_copy(scenario)
    circuit = capped.cca_circuits[0]
    plant = Plant(capped, 2)
    inputs = {"convector_mass_flow_kg_s": 0.0, "cca_mass_flow_kg_s": 0.1, "blind_position": 0.0, "slat_angle_deg": 0.0, "artificial_illuminance_lux": 0.0}
    trigger = PlantTrigger(
        sender="coordinator",
        incarnation="0" * 32,
        step=0,
        iteration=0,
        zone_inputs={r: dict(inputs) for r in capped.room_ids},
        cca_mass_flow_kg_s={circuit.id: circuit.mass_flow_max_kg_s},
    )
    rooms, _ = plant.simulate(trigger)
    applied = np.array([rooms[r].applied_inputs["cca_mass_flow_kg_s"] for r in circuit.rooms])
    assert applied.sum() <= circuit.pump_mass_flow_max_kg_s + TOLERANCE_KG_S
    np.testing.assert_allclose(applied, circuit.section_flow_max_kg_s, rtol=1e-12)


def test_the_centralized_plan_keeps_within_the_capacity_over_its_whole_horizon(scenario):
    """One centralized solve from the initial state: every interval's summed flow is within the pump's
    capacity, and it is the limit the plan runs into (the same solve without it plans more)."""
    sums = {}
    for capacity in (True, False):
        sc = short_copy(scenario, capacity)
        physics = BuildingPhysics(sc)
        problem = CentralizedProblem(physics)
        window = disturbances_for(sc, 2 * sc.horizon_steps).window(0, sc.horizon_steps)
        x0 = physics.initial_state(physics.building_model.nodes)
        problem.begin_step()
        solution = problem.solve(problem.parameters(x0, window), problem.cold_guess(x0, window))
        assert solution.success, solution.status
        sums[capacity] = solution.inputs[:, :, INPUT.cca_mass_flow_kg_s].sum(axis=1)  # (N,) over the rooms
    circuit = short_copy(scenario).cca_circuits[0]
    assert np.all(sums[True] <= circuit.pump_mass_flow_max_kg_s + 1e-6)
    assert sums[False].max() > circuit.pump_mass_flow_max_kg_s + 0.05


@pytest.fixture(scope="module")
def runs(scenario):
    cache = {}

    def get(strategy, capacity=True):
        if (strategy, capacity) not in cache:
            cache[strategy, capacity] = run_closed_loop(short_copy(scenario, capacity), strategy, STEPS)
        return cache[strategy, capacity]

    return get


def delivered_sum(result, circuit) -> np.ndarray:
    return result.timeseries[[f"{r}.cca_mass_flow_kg_s" for r in circuit.rooms]].to_numpy().sum(axis=1)


@pytest.mark.slow
def test_without_the_capacity_the_rooms_want_more_than_it(runs, scenario):
    circuit = short_copy(scenario).cca_circuits[0]
    assert np.all(delivered_sum(runs("distributed", capacity=False), circuit) > capacity_of(circuit) + 0.1)


@pytest.mark.slow
def test_the_coordinator_never_asks_more_than_the_capacity_in_a_closed_loop(runs, scenario, monkeypatch):
    """Every z the distributed coordinator sends in every iteration, and every flow it applies, is within
    the pump's capacity; the plant delivers at most it and the record shows what was delivered."""
    sent = []
    iterate = StepEngine.iterate

    def recording(self, k, answers, *args, **kwargs):
        update = iterate(self, k, answers, *args, **kwargs)
        sent.append(update.z)
        return update

    monkeypatch.setattr(StepEngine, "iterate", recording)
    result = runs("distributed")
    circuit = short_copy(scenario).cca_circuits[0]
    n = len(circuit.rooms)
    assert len(sent) > STEPS  # more than one iteration per step
    for z in sent:
        assert np.all(n * z[circuit.id] <= circuit.pump_mass_flow_max_kg_s + TOLERANCE_KG_S)
    ts = result.timeseries
    assert np.all(n * ts[f"{circuit.id}.cca_global_mass_flow_kg_s"].to_numpy() <= circuit.pump_mass_flow_max_kg_s + TOLERANCE_KG_S)
    assert np.all(delivered_sum(result, circuit) <= circuit.pump_mass_flow_max_kg_s + TOLERANCE_KG_S)
    assert delivered_sum(result, circuit).max() == pytest.approx(circuit.pump_mass_flow_max_kg_s, rel=1e-9)  # it binds


@pytest.mark.slow
def test_decentralized_asks_for_more_than_the_pump_delivers(runs, scenario):
    """Without coordination the rooms' flow is the mean of their own wishes, above the pump's share:
    the plant delivers the capacity, the shortfall is the difference, and the record shows the delivered flow."""
    result = runs("decentralized")
    circuit = short_copy(scenario).cca_circuits[0]
    ts = result.timeseries
    asked = len(circuit.rooms) * ts[f"{circuit.id}.cca_global_mass_flow_kg_s"].to_numpy()
    delivered = delivered_sum(result, circuit)
    assert np.all(delivered <= circuit.pump_mass_flow_max_kg_s + TOLERANCE_KG_S)
    assert np.all(asked - delivered > 0.1)
    heat = ts[[f"{r}.heat_cca_W" for r in circuit.rooms]].to_numpy()
    assert np.all(heat > 0)  # the delivered flow does heat the slabs


@pytest.mark.slow
def test_the_centralized_closed_loop_keeps_within_the_capacity(runs, scenario):
    result = runs("centralized")
    circuit = short_copy(scenario).cca_circuits[0]
    assert np.all(delivered_sum(result, circuit) <= circuit.pump_mass_flow_max_kg_s + 1e-6)
    assert np.all(len(circuit.rooms) * result.timeseries[f"{circuit.id}.cca_global_mass_flow_kg_s"].to_numpy() <= circuit.pump_mass_flow_max_kg_s + 1e-6)
