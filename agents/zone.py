"""A zone's controller, independent of how it is carried (in-process or as a Zenoh agent): it builds
its problem and its state estimator once, solves from the estimate, and does the zone's side of a
step the same way for both: its neighbours' air (their shifted trajectories, or their measured air),
the plan it falls back on when a solve fails, and the count of failures that makes it degraded."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..model.horizon import shift_horizon
from ..model.physics import INPUT, BuildingPhysics, air_node
from .estimator import zone_estimator
from .ocp import Solution, ZoneProblem

if TYPE_CHECKING:  # zone processes never load pvlib/pandas: forecasts come over the bus
    from ..plant.signals import Disturbances

DEGRADED_AFTER_FAILURES = 3
"""After this many failed solves in a row a zone reports itself degraded (its status starts so)."""
DEGRADED_PREFIX = "degraded: "


@dataclass
class ZoneOutcome:
    """What a zone has to offer after one iteration."""

    solution: Solution | None  # None when the solve failed and no plan was usable
    inputs: np.ndarray  # (N, len(INPUT)) inputs over the horizon (from the solve, or the shifted previous plan)
    cca_local: np.ndarray  # (N,) kg/s
    air_trajectory: np.ndarray  # (N, collocation points) K
    failed: bool
    solve_s: float
    status: str  # the solver's
    ipopt_iterations: int
    degraded: bool = False  # this solve ended a run of DEGRADED_AFTER_FAILURES or more failed ones
    cost_gradient: dict[str, np.ndarray] | None = None  # cooperative: neighbour -> d(own optimal objective)/d(its air) (N, points), per K; None if failed
    neighbour_cost_gradient: np.ndarray | None = None  # cooperative: the gradient on its own air the solve used (N, points), per K

    @property
    def reported_status(self) -> str:
        """The status the zone reports (iterations.csv, ZoneCca): the solver's, marked when degraded."""
        return f"{DEGRADED_PREFIX}{self.status}" if self.degraded else str(self.status)


class ZoneController:
    """The controller of one room. ``mode`` is "distributed" (Nash + ADMM) or "decentralized"."""

    def __init__(self, physics: BuildingPhysics, room_id: str, mode: str = "distributed"):
        if mode not in ("distributed", "decentralized"):
            raise ValueError(f"unknown zone mode {mode!r}")
        self.physics, self.room_id, self.mode = physics, room_id, mode
        coupled = mode == "distributed"
        self.cooperative = coupled and physics.scenario.admm.thermal_coupling == "cooperative"
        self.problem = ZoneProblem(physics, room_id, coupled=coupled, admm=coupled, cooperative=self.cooperative)
        self.sensitivity_step = physics.scenario.admm.sensitivity_step
        self.used_gradient: tuple[int, np.ndarray] | None = None
        """Cooperative: (step it was used at, (N, points)) the neighbours' cost gradient of the last solve, the base of the next one's damping."""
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
        self.consecutive_failures = 0

    def state_from_building(self, building_state: np.ndarray) -> np.ndarray:
        """The zone's nodes of a building state (a what-if decision from a given state)."""
        return np.asarray(building_state, float)[self._state_index]

    def begin_step(self):
        self.problem.begin_step()

    @property
    def heat_gain_W(self) -> float | None:
        """The room's estimated unmeasured heat gain on its air, W: what the zone believes its model misses
        (None without offset-free estimation)."""
        return float(self.estimator.heat_gain_W[0]) if self.problem.offset_free else None

    def solve(
        self,
        step: int,
        zone_state: np.ndarray,
        window: Disturbances,
        neighbour_air: np.ndarray | None = None,
        cca_global: np.ndarray | None = None,
        cca_dual: np.ndarray | None = None,
        rho: float = 0.0,
        heat_gain_W: float | None = None,
        neighbour_gradients: Mapping[str, tuple[int, np.ndarray]] | None = None,
    ) -> ZoneOutcome:
        """Solve for MPC step ``step``; ``neighbour_air`` is (N, collocation points, neighbours) K
        (:meth:`neighbour_air`); ``heat_gain_W`` the unmeasured gain held over the horizon (default: the
        estimator's, when offset-free); ``neighbour_gradients`` (cooperative) each neighbour's (step
        made at, gradient of its optimal objective with respect to this room's air (N, points)), combined
        by :meth:`neighbour_cost_gradient`. A failed solve offers the fallback plan and counts towards degraded."""
        gain = self.heat_gain_W if heat_gain_W is None else heat_gain_W
        used = self.neighbour_cost_gradient(step, neighbour_gradients or {}) if self.problem.cooperative else None
        p = self.problem.parameters(zone_state, window, neighbour_air, cca_global, cca_dual, rho, None if gain is None else [gain], used)
        cold_guess = self.problem.cold_guess(zone_state, window) if self.problem.needs_cold_start else None  # not on the hot path
        solution = self.problem.solve(p, cold_guess)
        if used is not None:
            self.used_gradient = (step, used)
        self.consecutive_failures = 0 if solution.success else self.consecutive_failures + 1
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
                cost_gradient=self._cost_gradient_by_neighbour(p),
                neighbour_cost_gradient=used,
            )
        inputs, air = self.fallback_plan(step, zone_state)
        degraded = self.consecutive_failures >= DEGRADED_AFTER_FAILURES
        return ZoneOutcome(
            None,
            inputs,
            inputs[:, INPUT.cca_mass_flow_kg_s],
            air,
            True,
            solution.solve_s,
            solution.status,
            solution.iterations,
            degraded,
            neighbour_cost_gradient=used,
        )

    def _cost_gradient_by_neighbour(self, p: np.ndarray) -> dict[str, np.ndarray] | None:
        """Neighbour -> the last solve's cost gradient to its air; None without one (or a non-finite one, which no message may carry)."""
        gradient = self.problem.cost_gradient(p)
        if gradient is None or not np.all(np.isfinite(gradient)):
            return None
        return {nb: np.ascontiguousarray(gradient[:, :, i]) for i, nb in enumerate(self.neighbours)}

    def gradients_on_own_air(self, published: Mapping[str, tuple[int, Mapping[str, np.ndarray] | None]]) -> dict[str, tuple[int, np.ndarray]]:
        """Neighbour -> (step made at, the gradient of its optimal objective with respect to this room's
        air), from what each room published last (room -> (step, its cost gradient by neighbour, or
        None)); a neighbour that published none for this room is left out."""
        out = {}
        for nb in self.neighbours:
            made_at, by_room = published.get(nb, (0, None))
            if by_room is not None and self.room_id in by_room:
                out[nb] = (made_at, by_room[self.room_id])
        return out

    def neighbour_cost_gradient(self, step: int, gradients: Mapping[str, tuple[int, np.ndarray]]) -> np.ndarray:
        """(N, collocation points), objective units per K: the gradient of the neighbours' optimal
        objectives with respect to this room's air that its next solve adds to its objective. The sum
        of ``gradients`` (neighbour -> (step made at, (N, points))), each shifted to ``step``, taken at
        ``sensitivity_step`` with the rest from the gradient the last solve used (:attr:`used_gradient`,
        shifted): the gradient is exact only where the neighbour linearised, and a step below 1 keeps a
        plan from overshooting a model it is moving away from, as a relaxed fixed-point iteration does.
        The first solve takes the sum whole. A neighbour without a gradient (its solve failed, or none
        heard yet) adds nothing."""
        total = np.zeros((self.horizon, self.degree))
        for nb in self.neighbours:
            if nb in gradients:
                made_at, gradient = gradients[nb]
                total += shift_horizon(np.asarray(gradient, float), max(step - made_at, 0))
        if self.used_gradient is None or self.sensitivity_step >= 1.0:
            return total
        made_at, before = self.used_gradient
        return self.sensitivity_step * total + (1.0 - self.sensitivity_step) * shift_horizon(before, max(step - made_at, 0))

    def neighbour_air(self, step: int, trajectories: Mapping[str, tuple[int, np.ndarray]], measured_air: Callable[[str], float]) -> np.ndarray | None:
        """(N, collocation points, neighbours) K, the neighbour air of a solve at ``step`` (None without
        neighbours): each neighbour's trajectory of ``trajectories`` (neighbour -> (step it was made
        at, (N, collocation points) K)) shifted to ``step``; a neighbour without one is held at
        ``measured_air(neighbour)``, its air at the step's start."""
        if not self.neighbours:
            return None
        columns = []
        for nb in self.neighbours:
            if nb in trajectories:
                made_at, trajectory = trajectories[nb]
                columns.append(shift_horizon(np.asarray(trajectory, float), max(step - made_at, 0)))
            else:
                columns.append(np.full((self.horizon, self.degree), measured_air(nb)))
        return np.stack(columns, axis=2)

    def fallback_plan(self, step: int, zone_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The previous successful plan shifted to ``step`` (last interval repeated), or, with none,
        zero heating and the measured air temperature held."""
        N, dc = self.horizon, self.degree
        if self._plan is not None:
            made_at, plan = self._plan
            return shift_horizon(plan.inputs[:, 0, :], step - made_at), shift_horizon(plan.air_temperature_K[:, :, 0], step - made_at)
        inputs = np.zeros((N, len(INPUT)))
        air = np.full((N, dc), zone_state[self.state_names.index(air_node(self.room_id))])
        return inputs, air
