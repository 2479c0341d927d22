"""A zone's controller, independent of how it is carried (in-process or as a Zenoh agent): it builds
its problem and its state estimator once, solves from the estimate, and keeps a plan to fall back
on when a solve fails."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..model.physics import INPUT, BuildingPhysics, air_node
from .estimator import zone_estimator
from .ocp import Solution, ZoneProblem

if TYPE_CHECKING:  # zone processes never load pvlib/pandas: forecasts come over the bus
    from ..plant.signals import Disturbances


@dataclass
class ZoneOutcome:
    """What a zone has to offer after one iteration."""

    solution: Solution | None  # None when the solve failed and no plan was usable
    inputs: np.ndarray  # (N, len(INPUT)) inputs over the horizon (from the solve, or the shifted previous plan)
    cca_local: np.ndarray  # (N,) kg/s
    air_trajectory: np.ndarray  # (N, collocation points) K
    failed: bool
    solve_s: float
    status: str
    ipopt_iterations: int


class ZoneController:
    """The controller of one room. ``mode`` is "distributed" (Nash + ADMM) or "decentralized"."""

    def __init__(self, physics: BuildingPhysics, room_id: str, mode: str = "distributed"):
        if mode not in ("distributed", "decentralized"):
            raise ValueError(f"unknown zone mode {mode!r}")
        self.physics, self.room_id, self.mode = physics, room_id, mode
        coupled = mode == "distributed"
        self.problem = ZoneProblem(physics, room_id, coupled=coupled, admm=coupled)
        self.neighbours = self.problem.neighbours
        self.state_names = self.problem.model.node_names
        building_names = [n.name for n in physics.building_nodes]
        self._state_index = np.array([building_names.index(n) for n in self.state_names])
        # what the zone knows of its state: an EKF on its own model, fed the building's signals
        self.estimator = zone_estimator(physics, room_id, self.problem.model)
        self.estimator.start_of_run()
        self._plan: tuple[int, Solution] | None = None  # (step it was made at, solution)
        self.horizon = self.problem.N
        self.degree = self.problem.degree

    def state_from_building(self, building_state: np.ndarray) -> np.ndarray:
        """The zone's nodes of a building state (a what-if decision from a given state)."""
        return np.asarray(building_state, float)[self._state_index]

    def begin_step(self):
        self.problem.begin_step()

    def solve(
        self,
        step: int,
        zone_state: np.ndarray,
        window: Disturbances,
        neighbour_air: np.ndarray | None = None,
        cca_global: np.ndarray | None = None,
        cca_dual: np.ndarray | None = None,
        rho: float = 0.0,
    ) -> ZoneOutcome:
        """Solve for MPC step ``step``; ``neighbour_air`` is (N, collocation points, neighbours) K."""
        p = self.problem.parameters(zone_state, window, neighbour_air, cca_global, cca_dual, rho, self.estimator.heat_gain_W)
        cold_guess = self.problem.cold_guess(zone_state, window) if self.problem.needs_cold_start else None  # not on the hot path
        solution = self.problem.solve(p, cold_guess)
        if solution.success:
            self._plan = (step, solution)
            return ZoneOutcome(
                solution,
                solution.inputs[:, 0, :],
                solution.cca_mass_flow[:, 0],
                solution.air_temperature_K[:, :, 0],
                False,
                solution.solve_s,
                solution.status,
                solution.iterations,
            )
        inputs, air = self.fallback_plan(step, zone_state)
        return ZoneOutcome(None, inputs, inputs[:, INPUT.cca_mass_flow_kg_s], air, True, solution.solve_s, solution.status, solution.iterations)

    def fallback_plan(self, step: int, zone_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The previous successful plan shifted to ``step`` (last interval repeated), or, with none,
        zero heating and the measured air temperature held."""
        N, dc = self.horizon, self.degree
        if self._plan is not None:
            made_at, plan = self._plan
            offset = min(step - made_at, N - 1)
            idx = np.minimum(np.arange(N) + offset, N - 1)
            return plan.inputs[idx, 0, :], plan.air_temperature_K[idx, :, 0]
        inputs = np.zeros((N, len(INPUT)))
        air = np.full((N, dc), zone_state[self.state_names.index(air_node(self.room_id))])
        return inputs, air
