"""The OCP declared by name: the layout of its vectors, the parts each variant adds, the consensus
term checked by hand against the NLP's own objective, and the solve policy read from the scenario."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from dmpc.agents.layout import Layout
from dmpc.agents.ocp import ZoneProblem
from dmpc.coordinator.centralized import CentralizedProblem
from dmpc.model.physics import INPUT, INPUT_NAMES, BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict


def test_a_layout_addresses_its_fields_by_name():
    layout = Layout()
    layout.add("a", 2)
    layout.add("b", (3, 2), lower=0.0, upper=[1.0, 2.0])
    assert layout.size == 8 and layout.names == ("a", "b")
    np.testing.assert_array_equal(layout.indices("b"), np.arange(2, 8).reshape(3, 2))
    vector = layout.pack({"a": [10, 11], "b": np.arange(6).reshape(3, 2)})
    np.testing.assert_array_equal(layout.view(vector, "b"), np.arange(6).reshape(3, 2))
    stacked = np.stack([vector, vector + 1])
    assert layout.view(stacked, "b").shape == (2, 3, 2) and layout.view(stacked, "a")[1, 0] == 11
    lower, upper = layout.bounds()
    np.testing.assert_array_equal(lower, [-np.inf, -np.inf] + [0.0] * 6)
    np.testing.assert_array_equal(upper, [np.inf, np.inf] + [1.0, 2.0] * 3)
    with pytest.raises(KeyError, match="no field 'c'"):
        layout.slice("c")
    with pytest.raises(ValueError, match="field 'b' has 5 entries"):
        layout.pack({"a": [0, 0], "b": np.zeros(5)})
    with pytest.raises(ValueError, match="declared twice"):
        layout.add("a", 1)


@pytest.fixture(scope="module")
def physics():
    data = load_scenario("six_rooms").model_dump(mode="json")
    data.update(horizon_steps=8)
    return BuildingPhysics(scenario_from_dict(data))


def test_each_variant_declares_its_own_parts(physics):
    sc = physics.scenario
    N, dc = sc.horizon_steps, sc.collocation_points
    zone = ZoneProblem(physics, "room3")
    decentralized = ZoneProblem(physics, "room3", coupled=False, admm=False)
    central = CentralizedProblem(physics)
    assert zone.decisions.names == ("states", "inputs", "slack") == decentralized.decisions.names
    assert central.decisions.names == ("states", "inputs", "circuit_cca", "slack")
    assert zone.own_inputs == INPUT_NAMES and "cca_mass_flow_kg_s" not in central.own_inputs
    assert {"cca_global", "cca_dual", "rho", "neighbour_air"} <= set(zone.params.names)
    assert not {"cca_global", "neighbour_air"} & set(decentralized.params.names)
    nr, nx = len(physics.room_ids), central.nx
    assert central.decisions.shape("slack") == (dc, nr, 2) and central.decisions.shape("circuit_cca") == (len(sc.cca_circuits),)
    assert len(central.constraints.rows("dynamics")) == N * dc * nx
    assert len(central.constraints.rows("comfort")) == N * nr * dc * 2
    assert len(central.constraints.rows("light")) == len(central.constraints.rows("light_cap")) == N * nr
    assert central.n_g == sum(len(central.constraints.rows(name)) for name in central.constraints.names)


def test_the_consensus_term_is_lambda_times_the_deviation_plus_half_rho_its_square(physics):
    """The NLP's objective at one point for two sets of ADMM parameters: the difference is the
    augmented Lagrangian's terms computed by hand from the point's CCA copy."""
    sc = physics.scenario
    N = sc.horizon_steps
    problem = ZoneProblem(physics, "room3")
    window = disturbances_for(sc, N).window(0, N)
    x0 = physics.initial_state(problem.model.nodes)
    neighbour_air = np.full((N, sc.collocation_points, len(problem.neighbours)), 293.0)
    rng = np.random.default_rng(3)
    w = problem.cold_guess(x0, window)
    blocks = w.reshape(N, problem.decisions.size)
    blocks[:, problem.decisions.slice("inputs")] = rng.uniform(0.0, 1.0, (N, len(problem.own_inputs)))
    u = problem.physical_inputs(blocks)[:, 0, INPUT.cca_mass_flow_kg_s]
    z, lam, rho = rng.uniform(0.0, 0.1, N), rng.normal(0.0, 2.0, N), 1.7
    objective = ca.Function("f", [problem._nlp["x"], problem._nlp["p"]], [problem._nlp["f"]])
    with_terms = float(objective(blocks.ravel(), problem.parameters(x0, window, neighbour_air, z, lam, rho)))
    without = float(objective(blocks.ravel(), problem.parameters(x0, window, neighbour_air, np.zeros(N), np.zeros(N), 0.0)))
    assert with_terms - without == pytest.approx(np.sum(lam * (u - z) + 0.5 * rho * (u - z) ** 2), rel=1e-10)


def test_the_solve_policy_comes_from_the_scenario_each_kind_keeping_its_own_defaults():
    data = load_scenario("six_rooms").model_dump(mode="json")
    data["solver"] = {"zone": {"warm_max_iter": 7}, "centralized": {"retry_mu_init": 1e-3}}
    data.update(horizon_steps=4)
    physics = BuildingPhysics(scenario_from_dict(data))
    zone, central = ZoneProblem(physics, "room1"), CentralizedProblem(physics)
    assert zone.solver_options(True)["ipopt.max_iter"] == 7 and zone.solver_options(False)["ipopt.max_iter"] == 500
    assert zone.policy.retry_mu_init == 1e-6 and not zone.policy.mumps_scaling  # the zone's defaults, not the base class's
    assert zone.solver_options(True)["ipopt.mumps_scaling"] == 0 and "ipopt.mumps_scaling" not in central.solver_options(True)
    assert central.retry_options()["ipopt.mu_init"] == 1e-3 and central.retry_options()["ipopt.warm_start_bound_push"] == 1e-4
    assert central.policy.periodic_tail_s == 86400.0 and zone.policy.periodic_tail_s is None
    zone.policy.warm_max_iter = 3  # a problem's policy is its own copy
    assert physics.scenario.solver.zone.warm_max_iter == 7
    data["solver"] = {"zone": {"warm_max_iter": 0}}
    with pytest.raises(ScenarioError, match="warm_max_iter"):
        scenario_from_dict(data)
