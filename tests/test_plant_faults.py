"""The plant without a coordinator, in one process: what it applies on its own, and a restarted
plant continuing exactly where the old one's measurement left the building."""

from __future__ import annotations

import numpy as np
import pytest

from dmpc.messages import PLANT_SENDER, PlantMeasurement, PlantTrigger, new_incarnation
from dmpc.model.physics import INPUT_NAMES
from dmpc.plant.process import Plant

INCARNATION = new_incarnation()
STEPS = 4


def planned(scenario, step: int) -> PlantTrigger:
    """Every room under its agent, with inputs no fallback controller would choose."""
    inputs = {"convector_mass_flow_kg_s": 0.013, "cca_mass_flow_kg_s": 0.04, "blind_position": 0.3, "slat_angle_deg": 20.0, "artificial_illuminance_lux": 150.0}
    return PlantTrigger(
        sender="coordinator",
        incarnation=INCARNATION,
        step=step,
        iteration=0,
        zone_inputs={r: dict(inputs) for r in scenario.room_ids},
        cca_mass_flow_kg_s={c.id: 0.04 for c in scenario.cca_circuits},
    )


def measurement(plant: Plant, step: int, rooms) -> PlantMeasurement:
    return PlantMeasurement(
        sender=PLANT_SENDER, incarnation=INCARNATION, step=step, iteration=0, simulated_time_s=(step + 1) * plant.scenario.sampling_s, rooms=rooms
    )


def test_hold_applies_the_last_applied_inputs_and_says_the_coordinator_was_absent(scenario):
    plant = Plant(scenario, STEPS)
    before, _ = plant.simulate(planned(scenario, 0))
    held, _ = plant.simulate(plant.autonomous_trigger("hold", INCARNATION), coordinator_absent=True)
    for rid in scenario.room_ids:
        assert held[rid].applied_inputs == before[rid].applied_inputs
        assert held[rid].kpi_increments["fallback"] == 0.0 and held[rid].kpi_increments["coordinator_absent"] == 1.0
        assert before[rid].kpi_increments["coordinator_absent"] == 0.0
    assert plant.simulated_steps == 2


def test_fallback_runs_the_local_controller_in_every_room(scenario):
    plant = Plant(scenario, STEPS)
    plant.simulate(planned(scenario, 0))
    alone, _ = plant.simulate(plant.autonomous_trigger("fallback", INCARNATION), coordinator_absent=True)
    for rid in scenario.room_ids:
        assert alone[rid].kpi_increments["fallback"] == 1.0
        assert alone[rid].applied_inputs["convector_mass_flow_kg_s"] != pytest.approx(0.013), "not the held plan"


def test_a_plant_resumed_from_a_measurement_continues_exactly_as_the_old_one_would_have(scenario):
    old = Plant(scenario, STEPS)
    for step in range(2):
        rooms, _ = old.simulate(planned(scenario, step))
    restarted = Plant(scenario, STEPS)
    restarted.resume_from(measurement(old, 1, rooms))
    assert restarted.simulated_steps == 2
    assert np.array_equal(restarted.state, old.state), "every node of the building comes back from the rooms' states"
    continued, _ = restarted.simulate(planned(scenario, 2))
    expected, _ = old.simulate(planned(scenario, 2))
    for rid in scenario.room_ids:
        assert np.array_equal(continued[rid].state_K, expected[rid].state_K)
        assert [continued[rid].applied_inputs[n] for n in INPUT_NAMES] == [expected[rid].applied_inputs[n] for n in INPUT_NAMES]
