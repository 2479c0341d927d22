"""The comfort penalty: the band at every collocation point, the slacks priced by the Radau
quadrature of the violation (the discomfort KPI's own time integral), checked by hand on a
two-hour zone problem; and the exact-penalty property of the linear term."""

from __future__ import annotations

import numpy as np
import pytest

from dmpc.agents.collocation import radau_coefficients
from dmpc.agents.ocp import ZoneProblem
from dmpc.model.physics import INPUT, INPUT_NAMES, BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.scenarios.schema import load_scenario, scenario_from_dict

ROOM = "room3"  # the north room: no sun to hold it up
STEPS = 8  # two hours of 15 min


def zone_case(discomfort_weight: float, linear_weight: float, initial_K: float = 293.2, back_off_K: float | None = None):
    data = load_scenario("six_rooms").model_dump(mode="json")
    data.update(horizon_steps=STEPS, duration_days=STEPS * 900.0 / 86400.0)
    if back_off_K is not None:
        data["comfort"]["mpc_back_off_K"] = back_off_K
    data["costs"].update(discomfort_weight=discomfort_weight, discomfort_linear_weight=linear_weight)
    for room in data["rooms"]:
        room["initial_temperature_K"] = initial_K
    scenario = scenario_from_dict(data)
    physics = BuildingPhysics(scenario)
    problem = ZoneProblem(physics, ROOM, coupled=False, admm=False)
    window = disturbances_for(scenario, STEPS).window(0, STEPS)
    x0 = physics.initial_state(problem.model.nodes)
    return scenario, problem, window, x0


@pytest.mark.parametrize("back_off_K", [0.0, 0.25])
def test_an_unreachable_band_costs_exactly_the_quadrature_of_its_violation(back_off_K):
    """Heating off (the inputs pinned) and the band out of reach: every slack is the violation of
    the planned band (the comfort band narrowed by the back-off) at its collocation point, and the
    objective is the energy plus, per interval, the Radau-weighted sum of
    theta * violation^2 + w * dt/3600 h * violation, added up here by hand."""
    theta, w = 3.0, 7.0
    scenario, problem, window, x0 = zone_case(theta, w, initial_K=292.0, back_off_K=back_off_K)
    inputs = np.zeros((STEPS, 1, len(INPUT_NAMES)))  # no heating, blinds up ...
    inputs[:, 0, INPUT.artificial_illuminance_lux] = window.illuminance_setpoint_lux[0, :STEPS]  # ... light at its set-point: nothing to choose but the slacks
    solution = problem.solve(problem.parameters(x0, window), problem.cold_guess(x0, window), bounds=problem.bounds_with_inputs_fixed(inputs))
    assert solution.success, solution.status
    air = solution.air_temperature_K[:, :, 0]  # (interval, point)
    lower = window.comfort_lower_K[0, :STEPS, None] + back_off_K  # the zone's window holds its own room only
    upper = window.comfort_upper_K[0, :STEPS, None] - back_off_K
    assert np.all(air < lower)  # out of reach at every point: the slack is the whole violation
    np.testing.assert_allclose(solution.slack_K[:, :, 0, 0], lower - air, atol=1e-6)
    np.testing.assert_allclose(solution.slack_K[:, :, 0, 1], 0.0, atol=1e-6)
    _, _, B = radau_coefficients(scenario.collocation_points)
    violation = lower - air
    by_hand = solution.energy_kWh.sum()
    for k in range(STEPS):
        for j in range(scenario.collocation_points):
            by_hand += B[j + 1] * (theta * violation[k, j] ** 2 + w * scenario.sampling_s / 3600.0 * violation[k, j])
    assert solution.objective == pytest.approx(by_hand, rel=1e-7)
    assert np.all(upper > air)


def test_the_linear_weight_holds_the_band_where_a_quadratic_penalty_alone_rides_below_it():
    """Exact penalty: with a linear weight above the marginal energy cost of a kelvin the optimum keeps
    every collocation point in the band (the slacks vanish); with the quadratic term alone, a small
    violation costs less than the heat that avoids it (the slope of theta*s^2 is 0 at s = 0), so
    the optimum lets the room ride below the band."""
    quadratic_only = zone_case(discomfort_weight=20.0, linear_weight=0.0)
    exact = zone_case(discomfort_weight=20.0, linear_weight=100.0)
    slacks = {}
    for name, (scenario, problem, window, x0) in (("quadratic", quadratic_only), ("exact", exact)):
        solution = problem.solve(problem.parameters(x0, window), problem.cold_guess(x0, window))
        assert solution.success, solution.status
        slacks[name] = float(solution.slack_K.max())
        air = solution.air_temperature_K[:, :, 0]
        lower = window.comfort_lower_K[0, :STEPS, None] + scenario.comfort.mpc_back_off_K  # the planned band
        assert np.all(air >= lower - solution.slack_K[:, :, 0, 0] - 1e-6)
    assert slacks["quadratic"] > 1e-3, slacks
    assert slacks["exact"] < 1e-5, slacks


def test_the_plan_holds_the_air_the_back_off_inside_the_band_and_a_narrow_band_at_its_middle():
    scenario, problem, window, x0 = zone_case(discomfort_weight=20.0, linear_weight=100.0, back_off_K=0.3)
    solution = problem.solve(problem.parameters(x0, window), problem.cold_guess(x0, window))
    assert solution.success and solution.slack_K.max() < 1e-5
    air = solution.air_temperature_K[:, :, 0]
    assert np.all(air >= window.comfort_lower_K[0, :STEPS, None] + 0.3 - 1e-6)
    assert np.all(air <= window.comfort_upper_K[0, :STEPS, None] - 0.3 + 1e-6)
    lower, upper = np.array([[293.0, 293.0]]), np.array([[293.4, 295.0]])  # 0.4 K wide: narrower than twice 0.3 K
    band = problem._planned_band(lower, upper)
    np.testing.assert_allclose(band["comfort_lower"], [[293.2, 293.3]])
    np.testing.assert_allclose(band["comfort_upper"], [[293.2, 294.7]])
