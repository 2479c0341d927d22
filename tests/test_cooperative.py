"""The cooperative option of the thermal coupling ([admm] thermal_coupling = "cooperative"): each zone
publishes the gradient of its optimal objective with respect to its neighbours' air, and each zone
adds its neighbours' gradient on its own air to its objective (Scheu and Marquardt 2011).

On two rooms of the reference building (north room3 and south room4, a door between them) on a
winter morning, one cold and one warm: the gradient equals a finite difference of the neighbour's
optimal cost, the cooperative plan costs the building less than the Nash plan and about what the
centralized optimum costs, the messages carry the gradients and refuse bad ones, and the default
(Nash) zone problem is the one it was."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from dmpc.agents.zone import ZoneController
from dmpc.coordinator.centralized import CentralizedProblem
from dmpc.coordinator.closed_loop import ZoneStrategy
from dmpc.messages import CostGradients, MessageRejected, ZoneTemperature, decode, encode, new_incarnation, pack
from dmpc.model.physics import BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.scenarios.schema import Scenario, load_scenario, scenario_from_dict

ROOMS = ("room3", "room4")
HORIZON = 16  # 4 h: the morning's heating, a few seconds a solve


def two_rooms(thermal_coupling: str | None = "cooperative", **admm) -> Scenario:
    """room3 (north) and room4 (south) of the reference building at 6 a.m. on a January Monday,
    room3 1.5 K below the occupied band's lower bound and room4 1.5 K inside it, sharing the CCA circuit;
    ADMM and Nash thresholds tight, so one step iterates to a fixed point."""
    base = load_scenario("six_rooms")
    data = base.model_dump(mode="json")
    data["weather"]["file"] = str(base.resolve_weather_file())
    data.update(name="two_rooms", horizon_steps=HORIZON, start="1999-01-04T06:00:00")
    data["rooms"] = [r for r in data["rooms"] if r["id"] in ROOMS]
    for room, initial_K in zip(data["rooms"], (291.5, 294.5)):
        room["initial_temperature_K"] = initial_K
    data["couplings"] = [c for c in data["couplings"] if set(c["rooms"]) <= set(ROOMS)]
    data["cca_circuits"][0]["rooms"] = list(ROOMS)
    data["admm"].update({"max_iterations": 30, "primal_threshold": 1e-5, "dual_threshold": 1e-5, "nash_threshold": 1e-4, **admm})
    if thermal_coupling is not None:
        data["admm"]["thermal_coupling"] = thermal_coupling
    return scenario_from_dict(data, source="two_rooms")


def zone_solve(controller: ZoneController, window, zone_state, neighbour_air, gradient=None):
    """A cold solve of the zone's problem with the neighbour's air ``neighbour_air`` (N, points, 1)."""
    problem, N = controller.problem, controller.horizon
    problem.reset()
    p = problem.parameters(zone_state, window, neighbour_air, np.zeros(N), np.zeros(N), 1.0, neighbour_cost_gradient=gradient)
    solution = problem.solve(p, problem.cold_guess(zone_state, window))
    assert solution.success, solution.status
    return solution, p


def test_the_cost_gradient_from_the_multipliers_is_the_finite_difference_of_the_optimal_cost():
    scenario = two_rooms()
    physics = BuildingPhysics(scenario)
    window = disturbances_for(scenario, HORIZON + 1).window(0, HORIZON)
    room4 = ZoneController(physics, "room4")
    zone_state = room4.state_from_building(physics.initial_state(physics.building_nodes)) - 1.0  # room4 has to heat
    N, points = HORIZON, scenario.collocation_points
    neighbour = 292.0 + 0.3 * np.sin(np.arange(N * points) / 5.0).reshape(N, points, 1)  # room3's air, K
    solution, p = zone_solve(room4, window, zone_state, neighbour)
    gradient = room4.problem.cost_gradient(p)[:, :, 0]  # d(room4's optimal objective) / d(room3's air), per K
    assert np.abs(gradient).max() > 1e-3, "the neighbour's air matters to this room's cost: the check is not vacuous"

    # IPOPT's lam_p (a solver built with it switched on) is the same gradient, negated
    opts = {**room4.problem.solver_options(False), "calc_lam_p": True, "no_nlp_grad": False}
    full = ca.nlpsol("with_lam_p", "ipopt", room4.problem._nlp, opts)
    res = full(x0=room4.problem.cold_guess(zone_state, window), p=p, lbx=room4.problem.lbw, ubx=room4.problem.ubw, lbg=room4.problem.lbg, ubg=room4.problem.ubg)
    lam_p = -np.array(res["lam_p"]).ravel()[room4.problem.params.indices("neighbour_air").ravel()].reshape(N, points)
    np.testing.assert_allclose(gradient, lam_p, rtol=1e-4, atol=1e-7)

    # central differences of the optimal objective, re-solved cold at each perturbed neighbour trajectory;
    # IPOPT's tol 1e-8 on both solves bounds their error at about 1e-5 per K at this step
    h = 1e-3
    for k, j in [(0, 0), (0, 1), (3, 1), (8, 0), (N - 1, 1)]:
        bump = np.zeros_like(neighbour)
        bump[k, j, 0] = h
        up, down = zone_solve(room4, window, zone_state, neighbour + bump)[0], zone_solve(room4, window, zone_state, neighbour - bump)[0]
        fd = (up.objective - down.objective) / (2 * h)
        assert abs(gradient[k, j] - fd) <= 1e-5 + 1e-3 * abs(fd), (k, j, gradient[k, j], fd)
    whole = (zone_solve(room4, window, zone_state, neighbour + h)[0].objective - zone_solve(room4, window, zone_state, neighbour - h)[0].objective) / (
        2 * h
    )  # the neighbour 1 mK warmer throughout
    assert abs(gradient.sum() - whole) <= 1e-3 * abs(whole), (gradient.sum(), whole)


def one_step_plan_cost(scenario: Scenario) -> tuple[float, float, ZoneStrategy]:
    """(the building's cost of the zones' plans of step 0, the centralized optimum), both on the coupled
    building model: the zones' inputs pinned in the centralized NLP, which then only finds their states."""
    physics = BuildingPhysics(scenario)
    disturbances = disturbances_for(scenario, HORIZON + 1)
    state = physics.initial_state(physics.building_nodes)
    zones = ZoneStrategy(physics, "distributed")
    zones.decide(0, state, disturbances)
    plan = np.stack([zones.last_outcomes[r].inputs for r in physics.room_ids], axis=1)  # (N, rooms, 5)
    central = CentralizedProblem(physics)
    window = disturbances.window(0, HORIZON)
    p = central.parameters(state, window)
    optimum = central.solve(p, central.cold_guess(state, window))
    central.reset()
    cost = central.solve(p, central.cold_guess(state, window), bounds=central.bounds_with_inputs_fixed(plan))
    assert optimum.success and cost.success
    return cost.objective, optimum.objective, zones


def test_the_cooperative_plan_costs_the_building_less_than_the_nash_plan_and_about_the_centralized_optimum():
    nash, centralized, _ = one_step_plan_cost(two_rooms("nash"))
    cooperative, centralized_again, zones = one_step_plan_cost(two_rooms("cooperative"))
    assert centralized == pytest.approx(centralized_again, rel=1e-9)
    print(f"building cost of step 0's plans: Nash {nash:.5f}, cooperative {cooperative:.5f}, centralized {centralized:.5f}")
    assert nash > centralized * 1.01, "a case where the Nash point is not the building's optimum"
    assert cooperative >= centralized - 1e-6, "no plan beats the optimum"
    assert cooperative <= nash
    assert cooperative - centralized < 0.1 * (nash - centralized), "the cooperative iteration closes most of the gap"
    used = {r: o.neighbour_cost_gradient for r, o in zones.last_outcomes.items()}
    assert all(np.abs(g).max() > 0 for g in used.values()), "each zone solved with its neighbour's gradient"


def test_the_undamped_step_heads_for_the_optimum_too():
    nash, centralized, _ = one_step_plan_cost(two_rooms("nash"))
    undamped, _, _ = one_step_plan_cost(two_rooms("cooperative", sensitivity_step=1.0))
    assert centralized - 1e-6 <= undamped < nash


def test_nash_stays_the_default_and_its_zone_problem_and_messages_have_no_cooperative_part():
    scenario = two_rooms(thermal_coupling=None)
    assert scenario.admm.thermal_coupling == "nash"
    physics = BuildingPhysics(scenario)
    nash = ZoneController(physics, "room4")
    assert not nash.cooperative and "neighbour_cost_gradient" not in nash.problem.params.names
    cooperative = ZoneController(BuildingPhysics(two_rooms("cooperative")), "room4")
    assert cooperative.problem.params.names == (*nash.problem.params.names, "neighbour_cost_gradient")
    assert cooperative.problem.decisions.names == nash.problem.decisions.names
    # with a zero gradient the cooperative problem is the Nash one: the same optimum
    window = disturbances_for(scenario, HORIZON + 1).window(0, HORIZON)
    zone_state = nash.state_from_building(physics.initial_state(physics.building_nodes))
    neighbour = np.full((HORIZON, scenario.collocation_points, 1), 292.0)
    a, _ = zone_solve(nash, window, zone_state, neighbour)
    b, _ = zone_solve(cooperative, window, zone_state, neighbour, np.zeros((HORIZON, scenario.collocation_points)))
    assert a.objective == pytest.approx(b.objective, rel=1e-7)
    np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-5)
    # and a gradient changes it: warmer air is dear to the neighbour, so the room heats less
    c, _ = zone_solve(cooperative, window, zone_state, neighbour, np.full((HORIZON, scenario.collocation_points), 0.05))
    assert c.air_temperature_K.mean() < b.air_temperature_K.mean() - 1e-3
    outcome = nash.solve(0, zone_state, window, neighbour, np.zeros(HORIZON), np.zeros(HORIZON), 1.0)
    assert outcome.cost_gradient is None and outcome.neighbour_cost_gradient is None


def temperature(**fields) -> ZoneTemperature:
    N, points = HORIZON, 2
    base = dict(sender="room4", incarnation=new_incarnation(), step=0, iteration=1, zone_id="room4", initial_K=293.0, trajectory_K=np.full((N, points), 293.0))
    return ZoneTemperature(**(base | fields))


def test_a_zone_temperature_carries_the_gradients_and_refuses_bad_ones():
    gradient = np.linspace(-0.01, 0.01, HORIZON * 2).reshape(HORIZON, 2)
    message = temperature(cost_gradients=CostGradients(to_neighbours_per_K={"room3": gradient}, on_own_air_per_K=-gradient))
    back = decode(encode(message), expected_kind="zone_temperature")
    np.testing.assert_array_equal(back.cost_gradients.to_neighbours_per_K["room3"], gradient)
    np.testing.assert_array_equal(back.cost_gradients.on_own_air_per_K, -gradient)
    assert decode(encode(temperature()), expected_kind="zone_temperature").cost_gradients is None  # Nash: none
    after_failure = temperature(cost_gradients=CostGradients(to_neighbours_per_K=None, on_own_air_per_K=gradient))
    assert decode(encode(after_failure), expected_kind="zone_temperature").cost_gradients.to_neighbours_per_K is None
    bad = gradient.copy()
    bad[3, 1] = np.nan
    for gradients, reason in (
        ({"to_neighbours_per_K": {"room3": bad}, "on_own_air_per_K": gradient}, "non_finite"),
        ({"to_neighbours_per_K": {"room3": gradient.ravel()}, "on_own_air_per_K": gradient}, "invalid_field"),  # one dimension, not (horizon, points)
        ({"to_neighbours_per_K": {"room/3": gradient}, "on_own_air_per_K": gradient}, "invalid_field"),  # not a zone id
        ({"to_neighbours_per_K": None, "on_own_air_per_K": bad}, "non_finite"),
        ({"to_neighbours_per_K": None}, "invalid_field"),  # what the solve used is always said
    ):
        with pytest.raises(MessageRejected) as rejected:
            decode(pack(temperature().model_dump() | {"cost_gradients": gradients}), expected_kind="zone_temperature")
        assert rejected.value.reason_kind == reason, (gradients, rejected.value)


def test_the_gradient_a_zone_uses_is_its_neighbours_shifted_to_the_step_and_damped_by_the_step_factor():
    scenario = two_rooms("cooperative", sensitivity_step=0.25)
    room4 = ZoneController(BuildingPhysics(scenario), "room4")
    N, points = HORIZON, scenario.collocation_points
    ramp = np.arange(N * points, dtype=float).reshape(N, points)
    # what room3 published: a gradient for room4 (made at step 2), and nothing after a failed solve
    assert room4.gradients_on_own_air({"room3": (2, {"room4": ramp})}) == {"room3": (2, ramp)}
    assert room4.gradients_on_own_air({"room3": (2, None)}) == {} and room4.gradients_on_own_air({}) == {}
    first = room4.neighbour_cost_gradient(3, {"room3": (2, ramp)})
    np.testing.assert_array_equal(first, np.vstack([ramp[1:], ramp[-1:]]))  # shifted one interval, last repeated; the first taken whole
    room4.used_gradient = (3, first)
    later = room4.neighbour_cost_gradient(3, {"room3": (3, np.ones((N, points)))})
    np.testing.assert_allclose(later, 0.25 * 1.0 + 0.75 * first)
    assert np.all(room4.neighbour_cost_gradient(3, {}) == 0.75 * first), "a neighbour without a gradient adds nothing"
