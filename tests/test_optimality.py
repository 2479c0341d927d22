"""The centralized problem is the optimum of the coupled problem: no plan the distributed method
agrees on costs less on the coupled building model (the formulation check the issue asks for)."""

import numpy as np
import pytest

from dmpc.coordinator.centralized import CentralizedProblem
from dmpc.coordinator.closed_loop import ZoneStrategy
from dmpc.model.physics import BuildingPhysics
from dmpc.plant.disturbances import disturbances_for
from dmpc.scenarios import load_scenario


@pytest.mark.slow
@pytest.mark.long
def test_centralized_optimum_is_no_worse_than_the_distributed_consensus_plan():
    scenario = load_scenario()
    scenario.admm.max_iterations = 25
    scenario.admm.primal_threshold = 1e-4
    scenario.admm.dual_threshold = 1e-4
    scenario.admm.nash_threshold = 1e-3
    physics = BuildingPhysics(scenario)
    disturbances = disturbances_for(scenario, scenario.horizon_steps + 1)
    state = physics.initial_state(physics.building_nodes)
    window = disturbances.window(0, scenario.horizon_steps)

    distributed = ZoneStrategy(physics, "distributed")
    report = distributed.decide(0, state, disturbances)
    plan = np.stack([distributed.last_outcomes[r].inputs for r in physics.room_ids], axis=1)  # (N, rooms, 5)
    assert report.primal_residual < 1e-3, "the distributed iterations reached consensus"

    central = CentralizedProblem(physics)
    p = central.parameters(state, window)
    optimum = central.solve(p, central.cold_guess(state, window))
    central.reset()
    distributed_cost = central.solve(p, central.cold_guess(state, window), bounds=central.bounds_with_inputs_fixed(plan))
    assert optimum.success and distributed_cost.success
    print(
        f"coupled-model cost: centralized optimum {optimum.objective:.4f}, distributed plan {distributed_cost.objective:.4f}, "
        f"distributed iterations {report.iterations}"
    )
    assert optimum.objective <= distributed_cost.objective + 1e-6
