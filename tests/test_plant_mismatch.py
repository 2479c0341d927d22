"""Model mismatch ([plant.multipliers]): the plant simulates a changed building, the controllers keep the nominal one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dmpc.model.physics import INPUT, INPUT_NAMES, DISTURBANCE, DISTURBANCE_NAMES, BuildingPhysics, air_node
from dmpc.plant.mismatch import plant_physics, plant_scenario
from dmpc.plant.simulator import BuildingSimulator
from dmpc.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict


def with_plant(scenario, plant: dict):
    return scenario_from_dict({**scenario.model_dump(mode="json"), "plant": plant}, source="test", source_dir=scenario.source_dir)


def one_step(physics: BuildingPhysics, sampling_s: float):
    """One period from the initial state, every convector fully open on a cold day; the air temperatures at its end."""
    rooms = len(physics.room_ids)
    inputs = np.zeros((rooms, len(INPUT_NAMES)))
    inputs[:, INPUT.convector_mass_flow_kg_s] = 0.1
    disturbances = np.zeros((rooms, len(DISTURBANCE_NAMES)))
    disturbances[:, DISTURBANCE.outdoor_temperature_K] = 268.15
    simulator = BuildingSimulator(physics, sampling_s)
    start = simulator.initial_state
    doors = np.ones(len(physics.scenario.couplings))
    outcome = simulator.step(start, inputs, disturbances, doors, np.full(rooms, 293.0), np.full(rooms, 296.0))
    model = physics.building_model
    return np.array([outcome.state[model.index(air_node(r))] for r in physics.room_ids]), outcome


def test_multipliers_of_one_give_the_nominal_plant_exactly(scenario):
    ones = with_plant(scenario, {"multipliers": {"air_heat_capacity": 1.0, "construction_heat_capacity": {"slab": 1.0}, "door_discharge_coefficient": 1.0}})
    assert ones.plant.multipliers.nominal
    copied = plant_scenario(ones)
    assert copied.model_dump(mode="json") == scenario.model_dump(mode="json")
    nominal_air, nominal = one_step(BuildingPhysics(scenario), scenario.sampling_s)
    copied_air, outcome = one_step(BuildingPhysics(copied), scenario.sampling_s)
    np.testing.assert_array_equal(copied_air, nominal_air)
    np.testing.assert_array_equal(outcome.heat_J, nominal.heat_J)


def test_a_larger_air_capacity_slows_the_plant_and_leaves_the_controllers_model_alone(scenario):
    heavier = with_plant(scenario, {"multipliers": {"air_heat_capacity": 3.0, "construction_u_value": {"external_wall": 2.0}}})
    physics = plant_physics(heavier)
    simulated = physics.scenario
    assert simulated.rooms[0].air_capacity_factor == 3.0 * scenario.rooms[0].air_capacity_factor
    assert simulated.constructions["external_wall"].u_value_W_m2K == 2.0 * scenario.constructions["external_wall"].u_value_W_m2K
    assert simulated.plant.multipliers.nominal, "applied once: the copy carries factors of 1"
    nominal_air, _ = one_step(BuildingPhysics(scenario), scenario.sampling_s)
    heavier_air, _ = one_step(physics, scenario.sampling_s)
    start = np.array([r.initial_temperature_K for r in scenario.rooms])
    assert (nominal_air - start > 0.2).all(), "the convectors heat every room"
    assert ((heavier_air - start) < 0.75 * (nominal_air - start)).all(), "three times the air capacity: a slower rise"
    # the controllers build from the scenario itself: its capacities are the nominal ones
    controller = BuildingPhysics(heavier).zone_model("room1")
    np.testing.assert_array_equal(controller.capacities, BuildingPhysics(scenario).zone_model("room1").capacities)
    assert heavier.model_dump(mode="json")["plant"]["multipliers"]["air_heat_capacity"] == 3.0, "the table travels with the scenario (record header)"
    assert "plant" not in scenario.model_dump(mode="json"), "a scenario without the table dumps as before it existed"
    assert heavier.plant.summary == "the scenario's model, with air_heat_capacity x3, construction_u_value.external_wall x2"  # dmpc inspect's line
    assert scenario.plant.summary == "the scenario's model (the controllers' own)"


def test_the_plant_process_and_the_closed_loop_simulate_the_mismatched_building(scenario):
    from dmpc.coordinator import closed_loop
    from dmpc.plant.process import Plant

    heavier = with_plant(scenario, {"multipliers": {"cca_ua": 0.5}})
    plant = Plant(heavier, steps=1)
    assert plant.building.simulator.physics.scenario.cca_circuits[0].ua_W_m2K == 0.5 * scenario.cca_circuits[0].ua_W_m2K
    assert plant.physics.scenario.cca_circuits[0].ua_W_m2K == scenario.cca_circuits[0].ua_W_m2K, "the fallback controller keeps the nominal model"
    nominal = closed_loop.run_closed_loop(scenario, "rule-based", steps=2)
    mismatched = closed_loop.run_closed_loop(heavier, "rule-based", steps=2)
    cca = [c for c in nominal.timeseries.columns if c.endswith(".heat_cca_W")]
    assert (nominal.timeseries[cca].to_numpy() > 0).any(), "the CCA runs"
    assert (mismatched.timeseries[cca].to_numpy() < nominal.timeseries[cca].to_numpy() - 1.0).any(), "half the UA: less CCA heat"


@pytest.mark.parametrize(
    "plant, message",
    [
        ({"multipliers": {"construction_heat_capacity": {"concrete": 2.0}}}, "plant.multipliers.construction_heat_capacity.concrete: unknown construction"),
        ({"multipliers": {"air_heat_capacity": 0.1}}, "plant.multipliers.air_heat_capacity: 0.1 leaves room 'room1' less air heat capacity"),
        ({"multipliers": {"door_discharge_coefficient": 2.0}}, "plant.multipliers.door_discharge_coefficient: 2 takes couplings[0].door's"),
        ({"multipliers": {"infiltration": 0.0}}, "plant.multipliers.infiltration: Input should be greater than 0"),
        ({"kind": "fmu"}, 'plant.fmu: kind = "fmu" needs a [plant.fmu] table'),
        ({"multipliers": {"convector_ua": 2}, "kind": "fmu", "fmu": {"file": "x.fmu", "rooms": {}}}, "plant.multipliers: only for kind"),
    ],
)
def test_a_bad_plant_table_is_refused_naming_the_field(scenario, plant, message):
    with pytest.raises(ScenarioError) as error:
        with_plant(scenario, plant)
    assert message in str(error.value)


def test_twice_the_occupants_heat_is_twice_the_people_heat_booked(scenario):
    """``occupant_heat`` scales each person's sensible heat in the plant alone: the people heat the
    plant books in an occupied step doubles; the controllers' model keeps the nominal value."""
    crowded = with_plant(scenario, {"multipliers": {"occupant_heat": 2.0}})
    assert plant_physics(crowded).scenario.rooms[0].occupant_heat_W == 2.0 * scenario.rooms[0].occupant_heat_W
    assert crowded.rooms[0].occupant_heat_W == scenario.rooms[0].occupant_heat_W
    assert crowded.plant.summary == "the scenario's model, with occupant_heat x2"


def test_a_plant_building_from_another_file_is_simulated_with_that_files_multipliers(tmp_path, scenario):
    """``[plant] building``: the controllers keep this scenario's model (here with a doubled air
    capacity, as a fitted model might say), the plant simulates the other file's building with its
    multipliers; a building with other rooms is refused in one line naming it."""
    base = tmp_path / "base.toml"
    base.write_text('extends = "' + str(Path(scenario.source_dir) / "six_rooms.toml") + '"\n\n[plant.multipliers]\ninfiltration = 1.5\n')
    fitted = tmp_path / "fitted.toml"
    fitted.write_text('extends = "base.toml"\n\n[plant]\nbuilding = "base.toml"\n')
    controllers = load_scenario(fitted)
    controllers.rooms[0].air_capacity_factor *= 2.0
    physics = plant_physics(controllers)
    assert physics.scenario.rooms[0].infiltration_ach == 1.5 * scenario.rooms[0].infiltration_ach
    assert physics.scenario.rooms[0].air_capacity_factor == scenario.rooms[0].air_capacity_factor, "the building's, not the controllers'"
    assert controllers.plant.summary == "the building of base.toml"
    other = tmp_path / "other.toml"
    other.write_text('extends = "' + str(Path(scenario.source_dir) / "six_rooms.toml") + '"\n')
    data = load_scenario(other).model_dump(mode="json")
    data["rooms"] = data["rooms"][:1]
    data["couplings"], data["cca_circuits"][0]["rooms"] = [], [data["rooms"][0]["id"]]
    one_room = scenario_from_dict(data | {"plant": {"building": str(other)}}, source="one room")
    with pytest.raises(ScenarioError, match=r"\[plant\] building: .*other.toml has rooms room1, room2"):
        plant_physics(one_room)


def test_a_plant_building_is_found_from_the_file_that_names_it_when_another_extends_that_file(tmp_path, scenario):
    (tmp_path / "fitted").mkdir()
    (tmp_path / "base.toml").write_text('extends = "' + str(Path(scenario.source_dir) / "six_rooms.toml") + '"\n\n[plant.multipliers]\ninfiltration = 1.5\n')
    (tmp_path / "fitted" / "fitted.toml").write_text('extends = "../base.toml"\n\n[plant]\nbuilding = "../base.toml"\n')
    (tmp_path / "run.toml").write_text('extends = "fitted/fitted.toml"\n')
    physics = plant_physics(load_scenario(tmp_path / "run.toml"))
    assert physics.scenario.rooms[0].infiltration_ach == 1.5 * scenario.rooms[0].infiltration_ach
