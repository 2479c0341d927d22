"""A zone whose solver fails or returns NaN sends nothing invalid: its previous plan, shifted."""

import dataclasses

import numpy as np
import pytest

from dmpc.agents.zone import ZoneController
from dmpc.model.physics import BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.scenarios import load_scenario


@pytest.fixture(scope="module")
def setting():
    scenario = load_scenario()
    physics = BuildingPhysics(scenario)
    return scenario, physics, disturbances_for(scenario, scenario.horizon_steps + 4)


def test_a_nan_solution_falls_back_to_the_previous_plan_shifted(setting, monkeypatch):
    scenario, physics, disturbances = setting
    zone = ZoneController(physics, "room1", "decentralized")
    state = physics.initial_state(zone.problem.model.nodes)
    first = zone.solve(0, state, disturbances.window(0, scenario.horizon_steps))
    assert not first.failed and first.status == "Solve_Succeeded"

    real_solve = zone.problem.solve

    def broken(p, cold_guess=None):
        solution = real_solve(p, cold_guess)
        return dataclasses.replace(solution, inputs=np.full_like(solution.inputs, np.nan), success=False, status="Invalid_Number_Detected")

    monkeypatch.setattr(zone.problem, "solve", broken)
    zone.begin_step()
    second = zone.solve(2, state, disturbances.window(2, scenario.horizon_steps))
    assert second.failed and second.solution is None
    assert np.all(np.isfinite(second.inputs)) and np.all(np.isfinite(second.air_trajectory))
    np.testing.assert_array_equal(second.inputs[0], first.inputs[2])  # made at step 0, used at step 2
    np.testing.assert_array_equal(second.inputs[-1], first.inputs[-1])  # the last interval repeated


def test_with_no_plan_yet_a_failed_zone_plans_no_heating(setting, monkeypatch):
    scenario, physics, disturbances = setting
    zone = ZoneController(physics, "room2", "decentralized")
    state = physics.initial_state(zone.problem.model.nodes)
    real_solve = zone.problem.solve
    monkeypatch.setattr(
        zone.problem, "solve", lambda p, cold_guess=None: dataclasses.replace(real_solve(p, cold_guess), success=False, status="Restoration_Failed")
    )
    outcome = zone.solve(0, state, disturbances.window(0, scenario.horizon_steps))
    assert outcome.failed
    assert np.all(outcome.inputs == 0.0)
    assert np.all(outcome.air_trajectory == state[zone.state_names.index("room2.air")])
