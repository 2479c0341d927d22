"""The fast centralized solve (the primal-dual warm start ``CentralizedProblem`` adopts, over a few
closed-loop steps) reaches the same optimum as a cold, tight (tol 1e-8) solve from the same state,
on the six-room building with a two-hour horizon: with the interval a shift brings in started from
one period before (``periodic_tail_s``, here the horizon, in the scenario a day), and when every warm
start and its retry fall back to the primal point alone (both capped at one iteration). How fast it is:
``benchmarks/centralized.py``."""

from __future__ import annotations

import numpy as np
import pytest

from dmpc.agents.ocp import ZoneProblem
from dmpc.coordinator.centralized import CentralizedProblem
from dmpc.coordinator.closed_loop import CentralizedStrategy
from dmpc.model.physics import INPUT, BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.plant.simulator import BuildingSimulator
from dmpc.scenarios.schema import load_scenario, scenario_from_dict

HORIZON = 8
STEPS = 3
OBJECTIVE_ATOL = 1e-4
"""What IPOPT's tol 1e-6 leaves in the objective (its complementarity, summed over a few hundred bounds):
measured 4e-5 here, for the cold solve as for the warm ones."""


@pytest.fixture(scope="module")
def physics():
    data = load_scenario("six_rooms").model_dump(mode="json")
    data.update(horizon_steps=HORIZON, duration_days=(STEPS + HORIZON) * 900.0 / 86400.0)
    return BuildingPhysics(scenario_from_dict(data))


def tight_cold(physics: BuildingPhysics, state, window):
    """The reference: a cold solve to tol 1e-8, MUMPS pivoting at IPOPT's own tolerance (1e-6): at the
    scenario's 1e-4 the tight cold solve from the fallback case's third state ended Restoration_Failed,
    though it converged from a state 5e-8 K away (to the same objective as with 1e-6)."""
    problem = CentralizedProblem(physics)
    problem.solver_options = lambda warm: {**CentralizedProblem.solver_options(problem, warm), "ipopt.tol": 1e-8, "ipopt.mumps_pivtol": 1e-6}
    return problem.solve(problem.parameters(state, window), problem.cold_guess(state, window))


@pytest.mark.parametrize(
    "overrides",
    [{"periodic_tail_s": HORIZON * 900.0}, {"warm_max_iter": 1, "retry_max_iter": 1}],
    ids=["warm-start", "fallback"],
)
def test_the_warm_started_centralized_solve_reaches_the_cold_tight_optimum(physics, overrides):
    scenario = physics.scenario
    disturbances = disturbances_for(scenario, STEPS + HORIZON)
    strategy = CentralizedStrategy(physics)
    problem = strategy.problem
    for name, value in overrides.items():
        setattr(problem.policy, name, value)
    assert problem.policy.warm_start_duals and problem.policy.fallback_to_primal
    solutions = []
    solve = problem.solve
    problem.solve = lambda *a, **k: solutions.append(solve(*a, **k)) or solutions[-1]
    simulator = BuildingSimulator(physics, scenario.sampling_s)
    state = simulator.initial_state
    for step in range(STEPS):
        report = strategy.decide(step, state, disturbances)
        fast = solutions[-1]
        assert fast.success, fast.status
        assert step == 0 or fast.warm
        if overrides.get("warm_max_iter") == 1 and step > 0:
            assert problem.last_attempts == ["Maximum_Iterations_Exceeded", "Maximum_Iterations_Exceeded", "Solve_Succeeded"]
        reference = tight_cold(physics, state, disturbances.window(step, HORIZON))
        assert reference.success, reference.status
        assert fast.objective == pytest.approx(reference.objective, abs=OBJECTIVE_ATOL)
        scaled_fast, scaled_reference = fast.inputs[0] / problem.input_scales, reference.inputs[0] / problem.input_scales
        heat_and_light = [INPUT.convector_mass_flow_kg_s, INPUT.cca_mass_flow_kg_s, INPUT.artificial_illuminance_lux]
        np.testing.assert_allclose(scaled_fast[:, heat_and_light], scaled_reference[:, heat_and_light], atol=1e-3)
        # the blinds barely move the cost (no sun on the facade at 8 a.m. in January): loosely determined at any tol
        np.testing.assert_allclose(scaled_fast, scaled_reference, atol=0.05)
        outcome = simulator.step_through(state, report.inputs, disturbances, step)
        state = outcome.state


def test_every_solver_pivots_mumps_at_the_scenarios_tolerance(physics):
    # at 1e-6 (IPOPT's default) MUMPS misjudged the inertia of the night steps' warm starts, and IPOPT
    # regularized the Hessian in almost every iteration (benchmarks/centralized.py --replay, 22:30)
    assert physics.scenario.solver.mumps_pivtol == 1e-4
    data = physics.scenario.model_dump(mode="json")
    data["solver"]["mumps_pivtol"] = 1e-3
    other = BuildingPhysics(scenario_from_dict(data))
    for phys, pivtol in ((physics, 1e-4), (other, 1e-3)):
        for problem in (CentralizedProblem(phys), ZoneProblem(phys, "room3")):
            assert all(problem.solver_options(warm)["ipopt.mumps_pivtol"] == pivtol for warm in (False, True))
    with pytest.raises(ValueError, match="mumps_pivtol"):
        data["solver"]["mumps_pivtol"] = 0.0
        scenario_from_dict(data)
