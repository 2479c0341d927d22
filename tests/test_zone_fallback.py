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


def test_a_zone_reports_itself_degraded_from_its_third_failed_solve_in_a_row_until_one_succeeds(setting, monkeypatch):
    scenario, physics, disturbances = setting
    zone = ZoneController(physics, "room3", "decentralized")
    state = physics.initial_state(zone.problem.model.nodes)
    window = disturbances.window(0, scenario.horizon_steps)
    real_solve = zone.problem.solve
    fail = {"now": True}
    monkeypatch.setattr(
        zone.problem,
        "solve",
        lambda p, cold_guess=None: (
            dataclasses.replace(real_solve(p, cold_guess), success=False, status="Restoration_Failed") if fail["now"] else real_solve(p, cold_guess)
        ),
    )
    reported = [zone.solve(0, state, window).reported_status for _ in range(4)]
    assert reported == ["Restoration_Failed", "Restoration_Failed", "degraded: Restoration_Failed", "degraded: Restoration_Failed"]
    fail["now"] = False
    assert zone.solve(0, state, window).reported_status == "Solve_Succeeded"
    fail["now"] = True
    assert zone.solve(0, state, window).reported_status == "Restoration_Failed", "a success starts the count anew"


def test_neighbour_air_shifts_each_trajectory_to_the_step_and_holds_an_unheard_neighbour_at_its_measured_air(setting):
    scenario, physics, _ = setting
    zone = ZoneController(physics, "room1", "distributed")
    assert len(zone.neighbours) >= 2, zone.neighbours
    N, dc = zone.horizon, zone.degree
    heard, unheard = zone.neighbours[0], zone.neighbours[1]
    trajectory = 290.0 + np.arange(N)[:, None] + 0.1 * np.arange(dc)[None, :]
    air = zone.neighbour_air(5, {heard: (3, trajectory)}, {unheard: 293.5}.get)
    assert air.shape == (N, dc, len(zone.neighbours))
    np.testing.assert_array_equal(air[:, :, 0], trajectory[np.minimum(np.arange(N) + 2, N - 1)])  # made at step 3, used at step 5
    np.testing.assert_array_equal(air[:, :, 1], np.full((N, dc), 293.5))
    np.testing.assert_array_equal(zone.neighbour_air(3, {heard: (3, trajectory), unheard: (3, trajectory)}, {}.get)[:, :, 1], trajectory)
    assert ZoneController(physics, "room1", "decentralized").neighbour_air(5, {heard: (3, trajectory)}, {}.get) is None, "decentralized: no neighbours"
