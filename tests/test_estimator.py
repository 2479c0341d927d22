"""The measurement contract and the state estimators (agents/estimator.py), in one process: what
the plant's sensors read, the zones' and the building's extended Kalman filters converging on the
plant's state from a wrong start, full_state, and bad [measurement]/[estimator] settings."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from dmpc.agents.estimator import building_estimator, zone_estimator
from dmpc.messages import BusKeys, PlantTrigger, new_incarnation
from dmpc.messages.roles import zone_role
from dmpc.model.physics import BuildingPhysics, air_node
from dmpc.model.sensors import signal_weights
from dmpc.plant.process import Plant
from dmpc.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict

INCARNATION = new_incarnation()
STEPS = 24


def plant_run(scenario, steps: int = STEPS):
    """The plant under fixed inputs (CCA and convector on, blinds half down): (plant, signals per step, building state after each)."""
    plant = Plant(scenario, steps + 1)
    inputs = {"convector_mass_flow_kg_s": 0.01, "cca_mass_flow_kg_s": 0.05, "blind_position": 0.5, "slat_angle_deg": 30.0, "artificial_illuminance_lux": 100.0}
    signals, states = [], []
    for step in range(steps):
        trigger = PlantTrigger(
            sender="coordinator",
            incarnation=INCARNATION,
            step=step,
            iteration=0,
            zone_inputs={r: dict(inputs) for r in scenario.room_ids},
            cca_mass_flow_kg_s={c.id: 0.05 for c in scenario.cca_circuits},
        )
        _, rooms = plant.simulate(trigger)
        signals.append(rooms)
        states.append(np.array(plant.state, float))
    return plant, signals, states


@pytest.fixture(scope="module")
def air_only():
    scenario = load_scenario("six_rooms")
    return (scenario, *plant_run(scenario))


@pytest.mark.parametrize("disturbance_model, core_bound_K", [("none", 0.5), ("air_heat_gain", 0.6)])
def test_a_zone_filter_from_3_K_off_on_every_node_finds_the_air_at_once_and_the_slab_core_within_a_few_hours(air_only, disturbance_model, core_bound_K):
    """Air-only measurement, no noise, the plant on the controllers' own physics, room2 (facade,
    window, two inner walls): started 3 K above the truth on all 12 nodes, the filter's air error is
    below 0.1 K after the first step and stays there; the slab core's shrinks below 0.5 K within
    24 steps (six hours), below 0.6 K with the heat-gain state, which at first takes a share of what
    the wrong start explains."""
    scenario, plant, signals, states = air_only
    room = "room2"
    settings = scenario.model_copy(deep=True)
    settings.estimator.disturbance_model = disturbance_model
    estimator = zone_estimator(BuildingPhysics(settings), room, plant.physics.zone_model(room))
    estimator.start_of_run()
    estimator.estimate = estimator.estimate + 3.0
    names = estimator.node_names
    air, core = names.index(air_node(room)), names.index(plant.physics.slab_node(room, "core"))
    air_error, core_error = [], []
    for step, rooms in enumerate(signals):
        assert rooms[room].state_K is None, "air-only: the zone gets no states"
        estimator.observe(step, rooms)
        error = estimator.estimate - states[step][plant.zone_state_index[room]]
        air_error.append(abs(error[air]))
        core_error.append(abs(error[core]))
    assert max(air_error) < 0.1, air_error
    assert core_error[-1] < core_bound_K and core_error[-1] < core_error[0] / 4, core_error
    assert estimator.update_s < 0.05, "an update costs far less than a solve"


def test_the_centralized_filter_on_the_building_finds_every_rooms_air(air_only):
    scenario, plant, signals, states = air_only
    estimator = building_estimator(plant.physics)
    estimator.start_of_run()
    estimator.estimate = estimator.estimate + 3.0
    for step, rooms in enumerate(signals):
        estimator.observe(step, rooms)
    air = [estimator.node_names.index(air_node(r)) for r in scenario.room_ids]
    assert np.max(np.abs(estimator.estimate[air] - states[-1][air])) < 0.1
    assert np.mean(np.abs(estimator.estimate - states[-1])) < 3.0 / 2, "the unmeasured nodes too, on average"


def test_noisy_measurements_repeat_by_seed_and_step_and_the_filter_averages_them():
    """0.2 K of noise on air and slab surface: the same seed and step give the same noise (a replay,
    a restarted plant), another step other noise; the filter's air error stays below the noise."""
    scenario = load_scenario("six_rooms")
    scenario.measurement.signals = ["air_temperature_K", "slab_surface_temperature_K"]
    scenario.measurement.noise_std_K = 0.2
    scenario.estimator.measurement_noise_K = 0.2
    plant, signals, states = plant_run(scenario)
    again = Plant(scenario, 2).sensors
    assert np.array_equal(again.noise(5), plant.sensors.noise(5)) and not np.array_equal(again.noise(5), again.noise(6))
    room = "room1"
    estimator = zone_estimator(plant.physics, room, plant.physics.zone_model(room))
    estimator.start_of_run()
    air = estimator.node_names.index(air_node(room))
    errors, noise = [], []
    for step, rooms in enumerate(signals):
        estimator.observe(step, rooms)
        truth = states[step][plant.zone_state_index[room]]
        errors.append(estimator.estimate[air] - truth[air])
        noise.append(rooms[room].measured["air_temperature_K"] - truth[air])
    assert set(signals[0][room].measured) == {"air_temperature_K", "slab_surface_temperature_K"}
    assert np.sqrt(np.mean(np.square(errors[4:]))) < np.sqrt(np.mean(np.square(noise[4:]))), (errors, noise)


def test_full_state_hands_the_plants_state_to_the_zones_and_the_estimate_is_that_state():
    scenario = load_scenario("six_rooms")
    scenario.measurement.full_state = True
    plant, signals, states = plant_run(scenario, 2)
    zone = zone_estimator(plant.physics, "room3", plant.physics.zone_model("room3"))
    building = building_estimator(plant.physics)
    for step, rooms in enumerate(signals):
        zone.observe(step, rooms)
        building.observe(step, rooms)
    assert np.array_equal(zone.estimate, states[-1][plant.zone_state_index["room3"]])
    assert np.array_equal(building.estimate, states[-1])


def test_the_sensors_weights_and_what_a_zone_may_receive():
    scenario = load_scenario("six_rooms")
    plant = Plant(scenario, 1)
    for room in scenario.room_ids:
        for signal in ("air_temperature_K", "slab_surface_temperature_K", "operative_temperature_K"):
            weights = signal_weights(plant.physics, room, signal)
            assert sum(weights.values()) == pytest.approx(1.0, abs=1e-12)
        assert signal_weights(plant.physics, room, "operative_temperature_K")[air_node(room)] == 0.5
    keys = BusKeys("dmpc/six_rooms/test")
    role = zone_role(keys, "room1", scenario.neighbours_of("room1"))
    assert keys.plant_signals() in role.subscribes and keys.plant_measurement() not in role.subscribes, "zones never subscribe to the plant's truth"
    assert keys.plant_history() not in role.queries and keys.coordinator_plant_state() not in role.queries


@pytest.mark.parametrize(
    "table, values, message",
    [
        ("measurement", {"signals": ["air_temperature_K", "slab_core_K"]}, "measurement.signals[1]: Input should be 'air_temperature_K'"),
        ("measurement", {"signals": ["operative_temperature_K"]}, "measurement.signals: Value error, must include 'air_temperature_K'"),
        ("measurement", {"signals": ["air_temperature_K", "air_temperature_K"]}, "each signal at most once"),
        ("measurement", {"noise_std_K": -0.1}, "measurement.noise_std_K: Input should be greater than or equal to 0"),
        ("measurement", {"noise_std_K": 0.1}, "estimator.measurement_noise_K: 0.05 K is below the measurement noise it filters"),
        ("measurement", {"full_stat": True}, "measurement.full_stat: unknown field (misspelt?)"),
        ("estimator", {"process_noise_slab_K": 0.0}, "estimator.process_noise_slab_K: Input should be greater than 0"),
        ("estimator", {"catch_up_steps": -1}, "estimator.catch_up_steps: Input should be greater than or equal to 0"),
    ],
)
def test_bad_measurement_and_estimator_settings_are_refused_naming_the_field(table, values, message):
    data = load_scenario("six_rooms").model_dump(mode="json")
    data[table] = values
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data, "six_rooms.toml")
    assert message in str(info.value), str(info.value)


@pytest.mark.parametrize("room", ["room2", "room5"])
def test_the_offset_free_filter_finds_a_heat_gain_its_model_does_not_know(room):
    """The convector heats every room (0.01 kg/s) but the filters are told it is off: a heat gain on
    the air node their model does not know. The filter with the disturbance state estimates it
    within 15 % of the heat the plant's convector gave over the last two hours of a day, and its
    one-step air prediction loses the bias that the plain filter keeps. (With the air measured alone,
    a hidden gain and a warmer slab look alike for hours: the estimate needs most of a day.)"""
    scenario = load_scenario("six_rooms")
    assert scenario.estimator.disturbance_model == "air_heat_gain", "the default"
    plain_scenario = load_scenario("six_rooms")
    plain_scenario.estimator.disturbance_model = "none"
    steps = 96
    plant = Plant(scenario, steps + 1)
    inputs = {"convector_mass_flow_kg_s": 0.01, "cca_mass_flow_kg_s": 0.0, "blind_position": 0.5, "slat_angle_deg": 30.0, "artificial_illuminance_lux": 0.0}
    offset_free = zone_estimator(plant.physics, room, plant.physics.zone_model(room))
    plain = zone_estimator(BuildingPhysics(plain_scenario), room, plant.physics.zone_model(room))
    assert offset_free.n_gains == 1 and plain.n_gains == 0 and not plain.heat_gain_W.any()
    for estimator in (offset_free, plain):
        estimator.start_of_run()
    convector_W, prediction_error = [], {"offset_free": [], "plain": []}
    for step in range(steps):
        trigger = PlantTrigger(
            sender="coordinator",
            incarnation=INCARNATION,
            step=step,
            iteration=0,
            zone_inputs={r: dict(inputs) for r in scenario.room_ids},
            cca_mass_flow_kg_s={c.id: 0.0 for c in scenario.cca_circuits},
        )
        truth, rooms = plant.simulate(trigger)
        convector_W.append(truth[room].heat_flows_W["convector"])
        hidden = {
            rid: signals.model_copy(update={"applied_inputs": {**signals.applied_inputs, "convector_mass_flow_kg_s": 0.0}}) for rid, signals in rooms.items()
        }
        measured = rooms[room].measured["air_temperature_K"]
        for name, estimator in (("offset_free", offset_free), ("plain", plain)):
            predicted = estimator.predicted_air_K(hidden)
            estimator.observe(step, hidden)
            prediction_error[name].append(predicted - measured)
    last = slice(steps - 8, steps)
    assert np.mean(convector_W[last]) > 20.0, "the hidden gain is a real one"
    assert offset_free.heat_gain_W[0] == pytest.approx(np.mean(convector_W[last]), rel=0.15)
    bias = {name: abs(float(np.mean(errors[last]))) for name, errors in prediction_error.items()}
    assert bias["offset_free"] < 0.02 and bias["plain"] > 5 * bias["offset_free"], bias


def test_the_plants_fallback_controller_reads_the_measured_air_not_the_true_one():
    """A room without a plan runs the plant's fallback controller on what its sensor read (here with
    1 K of noise), as the zones' controllers do; the true air would give other inputs."""
    scenario = load_scenario("six_rooms")
    scenario.measurement.noise_std_K = 1.0
    plant = Plant(scenario, 3)
    inputs = {"convector_mass_flow_kg_s": 0.0, "cca_mass_flow_kg_s": 0.0, "blind_position": 0.0, "slat_angle_deg": 0.0, "artificial_illuminance_lux": 0.0}
    first = PlantTrigger(
        sender="coordinator",
        incarnation=INCARNATION,
        step=0,
        iteration=0,
        zone_inputs={r: dict(inputs) for r in scenario.room_ids},
        cca_mass_flow_kg_s={"cca": 0.0},
    )
    _, signals = plant.simulate(first)
    second = PlantTrigger(sender="coordinator", incarnation=INCARNATION, step=1, iteration=0, zone_inputs={}, cca_mass_flow_kg_s={"cca": 0.0})
    before = copy.deepcopy(plant.fallback)  # the PI loops keep state: each reading below starts from the same one
    applied, fallback = plant.inputs_for(second)
    assert fallback == set(scenario.room_ids)
    d = plant.disturbances

    def fallback_inputs(rid: str, r: int, air_K: float) -> np.ndarray:
        controller = copy.deepcopy(before)
        bound, cca = controller.setpoint_bound(d.comfort_lower_K[r], 1), controller.cca_charging(d.occupied, 1)
        args = (float(d.outdoor_temperature_K[1]), float(d.facade_irradiance_W_m2[r, 1]), bound, float(d.illuminance_setpoint_lux[r, 1]), cca)
        return np.delete(np.asarray(controller.room_inputs(rid, air_K, *args), float), 1)  # the circuit's CCA is the trigger's

    differs = 0
    for r, rid in enumerate(scenario.room_ids):
        measured, true = signals[rid].measured["air_temperature_K"], float(plant.building.air_temperature_K[r])
        assert plant.measured_air_K[rid] == measured and abs(measured - true) > 1e-3
        np.testing.assert_array_equal(np.delete(applied[r], 1), fallback_inputs(rid, r, measured))
        differs += not np.array_equal(fallback_inputs(rid, r, true), fallback_inputs(rid, r, measured))
    assert differs, "the true air would have given other inputs"
