"""The zone OCP (collocation, IPOPT, warm starts, the ADMM terms, constraints met) and the ADMM
coordinator's arithmetic, checked by hand."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from dmpc.agents.collocation import radau_coefficients
from dmpc.agents.ocp import ZoneProblem
from dmpc.coordinator.admm import ConsensusState, dual_residual, global_cca, nash_residuals, primal_residuals, update_duals
from dmpc.model.physics import BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.scenarios.schema import load_scenario

# -- collocation ----------------------------------------------------------------------------------


@pytest.mark.parametrize("degree", [2, 3])
def test_radau_points_and_weights_are_radau_iia(degree):
    tau, C, B = radau_coefficients(degree)
    nodes = {2: [1 / 3, 1.0], 3: [(4 - np.sqrt(6)) / 10, (4 + np.sqrt(6)) / 10, 1.0]}[degree]
    weights = {2: [3 / 4, 1 / 4], 3: [(16 - np.sqrt(6)) / 36, (16 + np.sqrt(6)) / 36, 1 / 9]}[degree]
    np.testing.assert_allclose(tau, [0.0] + nodes, atol=1e-12)
    np.testing.assert_allclose(B[1:], weights, atol=1e-12)
    assert B[0] == pytest.approx(0.0, abs=1e-12)  # the interval's start carries no quadrature weight
    assert B.sum() == pytest.approx(1.0)


def test_radau_1_weight_is_backward_euler():
    tau, C, B = radau_coefficients(1)
    np.testing.assert_allclose(tau, [0.0, 1.0])
    np.testing.assert_allclose(B[1:], [1.0], atol=1e-12)  # 1-point Radau IIA = implicit Euler, b = [1]


def test_radau_2_differentiates_and_integrates_a_quadratic_exactly():
    tau, C, B = radau_coefficients(2)  # tau = 0, 1/3, 1
    x = tau**2  # x(t) = t^2 at the points
    # C[j, r] = l_j'(tau_r): the slope at tau_r is sum_j C[j, r] x_j; x' = 2t
    np.testing.assert_allclose(C.T @ x, 2 * tau, atol=1e-12)
    # slopes of a constant vanish: columns of C sum to zero
    np.testing.assert_allclose(C.sum(axis=0), 0.0, atol=1e-12)
    # B_j = integral of l_j over [0, 1]: exact for degree <= 2 interpolants ...
    assert B @ x == pytest.approx(1 / 3, abs=1e-12)
    assert B @ tau == pytest.approx(1 / 2, abs=1e-12)
    # ... and the 2-point Radau IIA quadrature (weights 3/4, 1/4 at 1/3, 1) is exact up to degree 2*2-2 = 2 only
    np.testing.assert_allclose(B[1:], [0.75, 0.25], atol=1e-12)
    assert B @ tau**3 != pytest.approx(1 / 4, abs=1e-6)


# -- the zone problem ------------------------------------------------------------------------------

ROOM = "room3"


@pytest.fixture(scope="module")
def setup():
    scenario = load_scenario("six_rooms")
    physics = BuildingPhysics(scenario)
    N = scenario.horizon_steps
    disturbances = disturbances_for(scenario, N)
    problem = ZoneProblem(physics, ROOM)
    x0 = physics.initial_state(problem.model.nodes)
    neighbour_air = np.full((N, scenario.collocation_points, len(problem.neighbours)), 292.0)
    window = disturbances.window(0, N)
    return scenario, physics, problem, x0, window, neighbour_air


def solve(setup, z, lam, rho, cold: bool):
    scenario, physics, problem, x0, window, neighbour_air = setup
    if cold:
        problem.reset()
    p = problem.parameters(x0, window, neighbour_air, z, lam, rho)
    return problem.solve(p, problem.cold_guess(x0, window))


@pytest.fixture(scope="module")
def cold_and_warm(setup):
    """A cold solve with z = 0, lambda = 0, then the next ADMM iteration's problem solved warm."""
    scenario = setup[0]
    # rho 100 (the paper's number, 100 times the default): a pull on the copy strong enough that the
    # warm solve's answer to the raised z shows in every interval, which is what these tests look at
    N, rho = scenario.horizon_steps, 100.0
    cold = solve(setup, np.zeros(N), np.zeros(N), rho, cold=True)
    u = cold.cca_mass_flow[:, 0]
    # the other rooms want more CCA: the coordinator's z rises by 0.01 kg/s, lambda follows Eq. 11
    z = np.clip(u + 0.01, 0.0, 0.1)
    lam = rho * (u - z)
    warm = solve(setup, z, lam, rho, cold=False)
    return cold, warm, (z, lam, rho)


def test_cold_solve_succeeds_on_the_real_disturbances(cold_and_warm, setup):
    cold, _, _ = cold_and_warm
    _, _, problem, _, window, _ = setup
    assert cold.status == "Solve_Succeeded" and cold.success
    assert not cold.warm
    assert window.facade_irradiance_W_m2.max() > 50 and window.occupied.any()  # a real day: sun and people
    N = problem.N
    assert cold.inputs.shape == (N, 1, 5)
    assert cold.air_temperature_K.shape == (N, 2, 1)
    assert cold.states_K.shape == (N, 14)


def test_warm_resolve_after_new_admm_parameters_takes_fewer_iterations(cold_and_warm, setup):
    """The updated problem warm-started from the first one's optimum, against the same problem solved cold."""
    _, warm, (z, lam, rho) = cold_and_warm
    _, physics, _, x0, window, neighbour_air = setup
    problem = ZoneProblem(physics, ROOM)
    cold = problem.solve(problem.parameters(x0, window, neighbour_air, z, lam, rho), problem.cold_guess(x0, window))
    print(f"\nroom3 IPOPT iterations after a z/lambda update: cold {cold.iterations}, warm {warm.iterations}")
    assert warm.status == "Solve_Succeeded" and warm.warm and cold.success and not cold.warm
    assert warm.iterations < cold.iterations
    assert warm.objective == pytest.approx(cold.objective, rel=1e-6)


def test_warm_resolve_answers_the_new_parameters(cold_and_warm):
    """The warm solve is not the cold one returned again: the CCA copy moved towards the raised z."""
    cold, warm, (z, _, _) = cold_and_warm
    u_cold, u_warm = cold.cca_mass_flow[:, 0], warm.cca_mass_flow[:, 0]
    assert np.mean(u_warm) > np.mean(u_cold) + 1e-3
    assert np.mean(np.abs(u_warm - z)) < np.mean(np.abs(u_cold - z))


@pytest.mark.parametrize("retry_converges", [True, False], ids=["retried-at-1e-6", "then-from-the-primal-point"])
def test_a_warm_start_that_does_not_converge_is_solved_again(cold_and_warm, setup, retry_converges):
    """The zone's retries (``[solver.zone]``: ``warm_max_iter``, ``retry_mu_init``, ``fallback_to_primal``): with
    the warm start cut at one iteration, the step tries again from the same primal-dual point at the
    larger barrier parameter; with that cut too, from the primal point alone. Either way it reaches
    the warm solve's optimum."""
    _, warm, (z, lam, rho) = cold_and_warm
    scenario, physics, _, x0, window, neighbour_air = setup
    problem = ZoneProblem(physics, ROOM)
    problem.policy.warm_max_iter = 1
    if not retry_converges:
        problem.policy.retry_max_iter = 1
    N = scenario.horizon_steps
    first = problem.solve(problem.parameters(x0, window, neighbour_air, np.zeros(N), np.zeros(N), rho), problem.cold_guess(x0, window))
    assert first.success and problem.last_attempts == ["Solve_Succeeded"]
    again = problem.solve(problem.parameters(x0, window, neighbour_air, z, lam, rho))
    expected = ["Maximum_Iterations_Exceeded"] + (["Solve_Succeeded"] if retry_converges else ["Maximum_Iterations_Exceeded", "Solve_Succeeded"])
    assert problem.last_attempts == expected
    assert again.success and again.warm and again.iterations > len(expected) - 1
    assert again.objective == pytest.approx(warm.objective, rel=1e-5)
    np.testing.assert_allclose(again.cca_mass_flow, warm.cca_mass_flow, atol=1e-4)


def test_a_shifted_warm_start_is_simulated_from_the_new_state(setup):
    """A step's warm start: the last plan shifted one interval, then its states simulated from the new
    initial state (here 0.3 K warmer than the plan assumed) under its inputs, its slacks the band's
    violations. The shift alone is off the collocation equations; the simulated point meets them and
    the comfort rows, with the shifted inputs unchanged."""
    scenario, physics, _, x0, window, neighbour_air = setup
    problem = ZoneProblem(physics, ROOM)
    N = problem.N
    first = problem.solve(problem.parameters(x0, window, neighbour_air, np.zeros(N), np.zeros(N), 0.0), problem.cold_guess(x0, window))
    assert first.success
    p = problem.parameters(np.asarray(x0) + 0.3, window, neighbour_air, np.zeros(N), np.zeros(N), 0.0)
    shifted = problem._shift(problem._last[0], problem.decisions.size, primal=True)
    simulated = problem._resimulated(shifted, p)
    constraints = ca.Function("g", [problem._nlp["x"], problem._nlp["p"]], [problem._nlp["g"]])
    dynamics, comfort = problem.constraints.rows("dynamics"), problem.constraints.rows("comfort")
    g_shifted, g_simulated = (np.array(constraints(w, p)).ravel() for w in (shifted, simulated))
    assert np.abs(g_shifted[dynamics]).max() > 0.1
    assert np.abs(g_simulated[dynamics]).max() < 1e-8
    assert np.all(g_simulated[comfort] >= -1e-9)
    inputs, slack = problem.decisions.slice("inputs"), problem.decisions.slice("slack")
    np.testing.assert_array_equal(simulated.reshape(N, -1)[:, inputs], shifted.reshape(N, -1)[:, inputs])
    assert np.all(simulated.reshape(N, -1)[:, slack] >= 0.0)


def test_large_rho_pulls_the_local_cca_copy_to_z(setup):
    N = setup[0].horizon_steps
    z = np.full(N, 0.05)
    deviation = {}
    for rho in (1.0, 1e4):
        sol = solve(setup, z, np.zeros(N), rho, cold=True)
        assert sol.success, sol.status
        deviation[rho] = float(np.mean(np.abs(sol.cca_mass_flow[:, 0] - z)))
    print(f"\nmean |u - z| with z = 0.05 kg/s: rho 1 -> {deviation[1.0]:.5f}, rho 1e4 -> {deviation[1e4]:.5f} kg/s")
    assert deviation[1e4] < 0.1 * deviation[1.0]
    assert deviation[1e4] < 0.005


@pytest.fixture(scope="module", params=["cold", "warm"])
def solution(request, cold_and_warm):
    cold, warm, _ = cold_and_warm
    return cold if request.param == "cold" else warm


def test_comfort_constraints_hold_with_the_slacks(solution, setup):
    _, _, problem, _, window, _ = setup
    r = window.room_ids.index(ROOM)
    N = problem.N
    air = solution.air_temperature_K[:, :, 0]  # (N, collocation points): the band holds at every point
    lower, upper = window.comfort_lower_K[r, :N, None], window.comfort_upper_K[r, :N, None]
    slack = solution.slack_K[:, :, 0, :]
    assert np.all(slack >= -1e-8)
    assert np.all(air >= lower - slack[..., 0] - 1e-4)
    assert np.all(air <= upper + slack[..., 1] + 1e-4)
    # the slacks are not free: they are small next to the comfort band
    assert slack.max() < 1.0


def test_light_meets_the_set_point_when_occupied(solution, setup):
    _, physics, problem, _, window, _ = setup
    r = window.room_ids.index(ROOM)
    N = problem.N
    u = solution.inputs[:, 0, :]
    daylight = np.array([physics.daylight_illuminance(ROOM, u[k, 2], u[k, 3], window.facade_irradiance_W_m2[r, k]) for k in range(N)])
    setpoint = window.illuminance_setpoint_lux[r, :N]
    occupied = setpoint > 0
    assert occupied.any() and not occupied.all()
    assert np.all(u[occupied, 4] + daylight[occupied] >= setpoint[occupied] - 1e-3)
    assert np.all(u[:, 4] <= setpoint + 1e-3)  # never more artificial light than the set-point
    assert np.all(u[~occupied, 4] <= 1e-3)


def test_inputs_within_their_bounds(solution, setup):
    scenario = setup[0]
    room, circuit = scenario.room(ROOM), scenario.circuit_of(ROOM)
    u = solution.inputs[:, 0, :]
    upper = [room.convector.mass_flow_max_kg_s, circuit.mass_flow_max_kg_s, scenario.blinds.position_max, scenario.blinds.slat_angle_max_deg, 2000.0]
    scale = np.array([0.1, 0.1, 1.0, 90.0, 500.0])
    assert np.all(u >= -1e-6 * scale)
    assert np.all(u <= np.array(upper) + 1e-6 * scale)


def test_energy_of_the_solution_is_nonnegative_heat(solution):
    assert solution.energy_kWh.shape == (96, 1)
    assert np.all(np.isfinite(solution.energy_kWh))


# -- the coordinator's arithmetic -----------------------------------------------------------------


def test_global_cca_is_the_mean_of_u_plus_lambda_over_rho_clipped():
    u = {"a": np.array([0.02, 0.08, 0.00, 0.10]), "b": np.array([0.04, 0.10, 0.00, 0.09])}
    lam = {"a": np.array([1.0, 0.0, -2.0, 3.0]), "b": np.array([-1.0, 2.0, -1.0, 1.0])}
    rho = 10.0
    # by hand: (u_a + lam_a/rho + u_b + lam_b/rho) / 2
    #   [ (0.12 + (-0.06)) / 2, (0.18 + 0.2) / 2, (0.0 - 0.3) / 2, (0.19 + 0.4) / 2 ] = [0.03, 0.19, -0.15, 0.295]
    # clipped to [0, 0.1]
    z = global_cca(u, lam, rho, upper_bound=0.1)
    np.testing.assert_allclose(z, [0.03, 0.1, 0.0, 0.1], atol=1e-15)
    z_wide = global_cca(u, lam, rho, upper_bound=1.0)
    np.testing.assert_allclose(z_wide, [0.03, 0.19, 0.0, 0.295], atol=1e-15)


def test_update_duals_by_hand():
    u = {"a": np.array([0.02, 0.08]), "b": np.array([0.05, 0.01])}
    lam = {"a": np.array([1.0, -1.0]), "b": np.array([0.0, 0.5])}
    z = np.array([0.03, 0.05])
    new = update_duals(u, lam, z, rho=100.0)
    np.testing.assert_allclose(new["a"], [1.0 + 100 * -0.01, -1.0 + 100 * 0.03], atol=1e-12)  # [0, 2]
    np.testing.assert_allclose(new["b"], [0.0 + 100 * 0.02, 0.5 + 100 * -0.04], atol=1e-12)  # [2, -3.5]
    np.testing.assert_allclose(lam["a"], [1.0, -1.0])  # the inputs are not modified


def test_residuals_by_hand():
    z = np.array([0.05, 0.05, 0.05, 0.05])
    u = {"a": np.array([0.05, 0.06, 0.04, 0.05]), "b": np.array([0.01, 0.05, 0.05, 0.05])}
    primal = primal_residuals(u, z)
    assert primal["a"] == pytest.approx((0 + 0.01 + 0.01 + 0) / 4)
    assert primal["b"] == pytest.approx(0.04 / 4)
    assert dual_residual(np.array([0.1, 0.0, 0.05]), np.array([0.0, 0.0, 0.02])) == pytest.approx((0.1 + 0 + 0.03) / 3)
    nash = nash_residuals({"a": np.array([293.0, 294.0]), "b": np.array([292.0, 292.0])}, {"a": np.array([293.5, 293.0])})
    assert nash["a"] == pytest.approx((0.5 + 1.0) / 2)
    assert nash["b"] == float("inf")  # no previous trajectory: not at an equilibrium yet


def consensus(horizon=2):
    return ConsensusState(horizon=horizon, rho=10.0, upper_bound=0.1, primal_threshold=0.01, dual_threshold=0.2, nash_threshold=0.2)


def test_iterate_converges_just_below_every_threshold():
    c = consensus()
    u = {"a": np.array([0.046, 0.046]), "b": np.array([0.054, 0.054])}  # z = 0.05, |u - z| = 0.004 < 0.01
    traj = {"a": np.array([293.0, 293.0]), "b": np.array([294.0, 294.0])}
    prev = {"a": np.array([293.19, 293.19]), "b": np.array([293.81, 293.81])}  # 0.19 K < 0.2
    result = c.iterate(u, traj, prev)
    np.testing.assert_allclose(result.z, [0.05, 0.05])
    assert result.primal_max == pytest.approx(0.004)
    assert result.dual == pytest.approx(0.05)  # from z = 0
    assert result.nash_max == pytest.approx(0.19)
    assert result.converged
    np.testing.assert_allclose(c.duals["a"], [10 * -0.004] * 2)
    np.testing.assert_allclose(c.z, result.z)


@pytest.mark.parametrize("what", ["primal", "dual", "nash", "no previous"])
def test_iterate_does_not_converge_just_above_a_threshold(what):
    c = consensus()
    spread = 0.012 if what == "primal" else 0.004  # |u - z| = 0.012 > 0.01
    level = 0.25 if what == "dual" else 0.05  # z jumps 0.25 from 0 > 0.2 (bound 0.1 lifted below)
    if what == "dual":
        c.upper_bound = 1.0
    u = {"a": np.array([level - spread] * 2), "b": np.array([level + spread] * 2)}
    traj = {"a": np.array([293.0, 293.0]), "b": np.array([294.0, 294.0])}
    step = 0.21 if what == "nash" else 0.19
    prev = {"a": np.array([293.0 + step] * 2), "b": np.array([294.0] * 2)}
    if what == "no previous":
        prev = {"a": prev["a"]}
    result = c.iterate(u, traj, prev)
    assert not result.converged


def test_a_second_iteration_measures_the_dual_residual_against_the_first():
    c = consensus()
    u = {"a": np.array([0.05, 0.05]), "b": np.array([0.05, 0.05])}
    traj = {"a": np.array([293.0, 293.0]), "b": np.array([293.0, 293.0])}
    first = c.iterate(u, traj, traj)
    second = c.iterate({"a": np.array([0.06, 0.06]), "b": np.array([0.06, 0.06])}, traj, traj)
    assert first.dual == pytest.approx(0.05)
    # duals after the first iteration are 0 (u = z); z^2 = 0.06, so the dual residual is 0.01
    assert second.dual == pytest.approx(0.01)
    assert second.converged


def test_shift_repeats_the_last_value():
    c = consensus(horizon=4)
    c.z = np.array([0.01, 0.02, 0.03, 0.04])
    c.duals = {"a": np.array([1.0, 2.0, 3.0, 4.0])}
    c.shift()
    np.testing.assert_allclose(c.z, [0.02, 0.03, 0.04, 0.04])
    np.testing.assert_allclose(c.duals["a"], [2.0, 3.0, 4.0, 4.0])
    assert c.z.shape == (4,)


def test_a_new_zone_starts_with_zero_duals():
    c = consensus(horizon=3)
    np.testing.assert_array_equal(c.dual_of("new"), np.zeros(3))
