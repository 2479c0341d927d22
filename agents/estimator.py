"""State estimation: an extended Kalman filter on a controller's own model, from what the building
measures (``PlantSignals``: the ``[measurement]`` signals, the applied inputs and the disturbances of
the step that ended).

Why an EKF rather than moving-horizon estimation: the thermal network is nearly linear (only the
convection coefficients, the σT⁴ exchange and the door flow bend it), its states are unconstrained
in practice, and the noise is Gaussian by construction, where the EKF is close to optimal. One
update is a CasADi-compiled one-period discretisation and its Jacobian plus a few 14x14 matrix
products: about a millisecond, next to a solve's tenths of a second, where an MHE would be a
second NLP per step.

The discretisation: the model's ODE over one sampling period with the inputs and disturbances held,
by classical Runge-Kutta (fixed steps, no more than a quarter of the network's fastest time
constant at the initial state, at least six), and its Jacobian with respect to the state, both
one ``casadi.Function`` built once per process. The measurements are linear in the state
(``dmpc.model.sensors``), so the correction is the exact linear one (Joseph form).

A zone's filter takes its neighbours' air temperatures over the step as known inputs: the mean of
their measured air at the step's start and end. The centralized controller runs one filter on the
building model instead (every room's signals at once, the walls between rooms estimated from both
sides): it has the whole model and all measurements, and a building-wide filter keeps the
correlations that zone filters, which share each inner wall, would drop.

Cold start: at the start of a run every node starts at the scenario's initial temperatures (as the
plant does), with ``initial_std_K`` on each; a filter that starts later (a zone that joins late or
restarts) starts from the first measurement it is given, every node of a room at that room's
measured air (an inner wall at the mean of its two rooms'), with the same spread; see
``ZoneAgent.estimate_to`` for the steps it runs forward through before its first solve.
Under ``[measurement] full_state`` the filter does not run: the estimate is the plant's state.

Offset-free estimation (``[estimator] disturbance_model = "air_heat_gain"``): the state is augmented
with one unmeasured heat gain per room on its air node, W, an integrating disturbance (a random walk
of ``heat_gain_walk_W_m2`` per period and m2 of floor). With each room's air measured the augmented
model stays detectable (one integrator per measured output), and the gain absorbs what the model
gets wrong about the room's heat balance: a leakier facade, more occupants, a plant that is not the
model. The controllers hold the estimated gain over their horizon, so their predictions, and the
closed loop, carry no steady offset (Pannocchia and Rawlings 2003).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import casadi as ca
import numpy as np

from ..messages import RoomSignals
from ..model.physics import DISTURBANCE_NAMES, INPUT_NAMES, BuildingPhysics, Model, air_node, door_series_name
from ..model.sensors import measurement_matrix

RK4_MIN_STEPS = 6
RK4_STEPS_PER_TIME_CONSTANT = 4
COLD_START_NEWTON_STEPS = 4


class StateEstimator:
    """An EKF of ``model``'s state (a zone's or the building's) from the signals of ``rooms``.

    ``estimate`` is the state at the end of step ``step`` (at the start of ``step + 1``); ``step``
    is -1 before the first step of a run and None before the filter started."""

    def __init__(self, physics: BuildingPhysics, model: Model, rooms: list[str], neighbours: list[str], couplings: list[int]):
        sc = physics.scenario
        self.physics, self.model, self.rooms, self.neighbours, self.couplings = physics, model, rooms, neighbours, couplings
        self.settings, self.full_state = sc.estimator, sc.measurement.full_state
        self.signals = list(sc.measurement.signals)
        self.node_names = model.node_names
        self._air_nodes = {air_node(r) for r in sc.room_ids}
        facade = {n.name for r in rooms for n in physics.room_nodes(r) if ".ext_wall_" in n.name or n.name.endswith(".window")}
        self._envelope = np.array([name in facade for name in self.node_names])  # the facade and window nodes
        self.H = measurement_matrix(physics, [(r, s) for r in rooms for s in self.signals], self.node_names)
        self.R = np.eye(self.H.shape[0]) * self.settings.measurement_noise_K**2
        self.Q = np.diag([self._process_std(name) ** 2 for name in self.node_names])
        self.initial_state = physics.initial_state(model.nodes)
        self.nx = len(self.node_names)
        self.offset_free = self.settings.disturbance_model == "air_heat_gain" and not self.full_state
        self.n_gains = len(rooms) if self.offset_free else 0
        floor_m2 = np.array([sc.room(r).floor_area_m2 for r in rooms])
        self._gain_walk_W = self.settings.heat_gain_walk_W_m2 * floor_m2[: self.n_gains]
        self._gain_initial_std_W = self.settings.heat_gain_initial_std_W_m2 * floor_m2[: self.n_gains]
        self.Q = np.diag(np.concatenate([np.diag(self.Q), self._gain_walk_W**2]))
        self.H = np.hstack([self.H, np.zeros((self.H.shape[0], self.n_gains))])
        self._period = self._discretisation(sc.sampling_s)
        self._x: np.ndarray | None = None  # the filter's state: the model's nodes, then the rooms' heat gains
        self.covariance: np.ndarray | None = None
        self.step: int | None = None
        self._air_at_start: dict[str, float] = {}  # every room's measured air at the start of the next step
        self.update_s = 0.0  # wall time of the last update

    def _process_std(self, node_name: str) -> float:
        s = self.settings
        if node_name in self._air_nodes:
            return s.process_noise_air_K
        if ".slab_" in node_name:
            return s.process_noise_slab_K
        return s.process_noise_envelope_K

    @property
    def estimate(self) -> np.ndarray | None:
        """The estimated node temperatures (the model's state), K."""
        return None if self._x is None else self._x[: self.nx]

    @estimate.setter
    def estimate(self, state) -> None:
        state = np.asarray(state, float)
        if self._x is None or len(self._x) != self.nx + self.n_gains:
            self._x = np.concatenate([state, np.zeros(self.n_gains)])
        else:
            self._x[: self.nx] = state

    @property
    def heat_gain_W(self) -> np.ndarray:
        """Each room's estimated unmeasured heat gain on its air node, W (zeros without offset-free estimation)."""
        if self._x is None or not self.n_gains:
            return np.zeros(len(self.rooms))
        return self._x[self.nx :].copy()

    def _discretisation(self, sampling_s: float) -> ca.Function:
        model = self.model
        p = ca.vertcat(*model.parameters)
        ode = ca.Function("ode", [model.x, p], [model.xdot])
        self._ode = ca.Function("ode_and_jacobian", [model.x, p], [model.xdot, ca.jacobian(model.xdot, model.x)])
        if self.n_gains:  # the augmented ODE: each gain heats its room's air node and stays as it is
            gain = ca.SX.sym("heat_gain", self.n_gains)
            rate = gain_rate_matrix(model, self.rooms) @ gain
            augmented = ca.vertcat(model.x, gain)
            ode = ca.Function("ode_augmented", [augmented, p], [ca.vertcat(ode(model.x, p) + rate, ca.SX.zeros(self.n_gains))])
        # the fastest time constant at the initial state, nominal parameters: it sets the step
        eigenvalues = np.linalg.eigvals(np.array(self._ode(self.initial_state, self._nominal_parameters(p.shape[0]))[1]))
        fastest_s = 1.0 / max(float(np.max(-eigenvalues.real)), 1e-12)
        steps = max(RK4_MIN_STEPS, math.ceil(RK4_STEPS_PER_TIME_CONSTANT * sampling_s / fastest_s))
        h = sampling_s / steps
        x = ca.SX.sym("x", model.x.shape[0] + self.n_gains)
        q = ca.SX.sym("p", p.shape[0])
        xk = x
        for _ in range(steps):
            k1 = ode(xk, q)
            k2 = ode(xk + h / 2 * k1, q)
            k3 = ode(xk + h / 2 * k2, q)
            k4 = ode(xk + h * k3, q)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("period", [x, q], [xk, ca.jacobian(xk, x)])

    def _nominal_parameters(self, n: int) -> np.ndarray:
        """Parameters for the step-size estimate: no inputs, the rooms' initial temperatures as neighbours."""
        values = np.zeros(n)
        if self.model.neighbour_air is not None:
            values[n - len(self.neighbours) :] = [self.physics.scenario.room(nb).initial_temperature_K for nb in self.neighbours]
        return values

    # -- starting ----------------------------------------------------------------------------
    def start_of_run(self) -> None:
        """Before step 0: the scenario's initial state, ``initial_std_K`` on every node."""
        sc = self.physics.scenario
        self._start(self.initial_state.copy(), -1)
        self._air_at_start = {r.id: float(r.initial_temperature_K) for r in sc.rooms}

    def forget(self) -> None:
        """Drop the estimate: the next signals observed start the filter anew (a cold start)."""
        self._x = self.covariance = self.step = None

    def _start(self, state: np.ndarray, step: int) -> None:
        self._x = np.concatenate([np.asarray(state, float), np.zeros(self.n_gains)])
        self.covariance = np.diag(np.concatenate([np.full(len(state), self.settings.initial_std_K**2), self._gain_initial_std_W**2]))
        self.step = step

    def _start_from(self, step: int, rooms: Mapping[str, RoomSignals]) -> None:
        """A cold start from the measurements of ``step``: each room's air as measured, its slab and
        inner walls at its measured air (an inner wall at the mean of its two rooms'), its facade and
        window where they would settle between that air and the outdoors under the step's weather
        (their steady state with every other node held: a few Newton steps), ``initial_std_K`` on
        every node. Measured on six_rooms: the facade's outer layer starts within about 2 K instead of
        15 K off on a winter night; the slab's masses are far from any steady state (under a running
        CCA its steady core is several K too warm), so they start at the air."""
        sc = self.physics.scenario
        air = {r.id: float(rooms[r.id].measured["air_temperature_K"]) if r.id in rooms else float(r.initial_temperature_K) for r in sc.rooms}
        self._air_at_start = air
        start = {}
        for rid in sc.room_ids:
            start.update({n.name: air[rid] for n in self.physics.room_nodes(rid)})
        for i, c in enumerate(sc.couplings):
            start.update({n.name: 0.5 * (air[c.rooms[0]] + air[c.rooms[1]]) for n in self.physics.wall_nodes(i)})
        x = np.array([start[name] for name in self.node_names])
        if self._envelope.any():
            p = self._parameters(rooms)
            for _ in range(COLD_START_NEWTON_STEPS):
                xdot, J = (np.array(v) for v in self._ode(x, p))
                x[self._envelope] -= np.linalg.solve(J[np.ix_(self._envelope, self._envelope)], xdot.ravel()[self._envelope])
        self._start(x, step)

    # -- one step ----------------------------------------------------------------------------
    def observe(self, step: int, rooms: Mapping[str, RoomSignals]) -> None:
        """Fold in the signals measured at the end of ``step``: the next step predicts and corrects,
        a filter not started (or one that missed steps) starts from them, an old step is ignored."""
        started = time.perf_counter()
        if self.full_state:
            self._x = self._state_of(self.rooms[0], rooms[self.rooms[0]]) if len(self.rooms) == 1 else self._building_state(rooms)
            self.covariance = np.zeros((len(self._x), len(self._x)))
            self.step = step
        elif self.step is None or step > self.step + 1:
            self._start_from(step, rooms)
        elif step == self.step + 1:
            self._predict_correct(rooms)
            self.step = step
        self._air_at_start.update({rid: float(room.measured["air_temperature_K"]) for rid, room in rooms.items()})
        self.update_s = time.perf_counter() - started

    def _state_of(self, room_id: str, room: RoomSignals) -> np.ndarray:
        if room.state_K is None:
            raise ValueError(
                f"[measurement] full_state: the plant sent no state of {room_id}; a plant without the controllers' states needs full_state = false"
            )
        return np.asarray(room.state_K, float)

    def _building_state(self, rooms: Mapping[str, RoomSignals]) -> np.ndarray:
        """Every room's reported nodes in place (a wall is reported by both its rooms, identically)."""
        column = {name: j for j, name in enumerate(self.node_names)}
        state = np.array(self.initial_state, float)
        for rid in self.rooms:
            for node, value in zip(self.physics.zone_nodes(rid), self._state_of(rid, rooms[rid])):
                state[column[node.name]] = value
        return state

    def _parameters(self, rooms: Mapping[str, RoomSignals]) -> np.ndarray:
        """The model's parameters over the step that ended, in ``Model.parameters`` order."""
        sc = self.physics.scenario
        u = [rooms[rid].applied_inputs[name] for rid in self.rooms for name in INPUT_NAMES]
        d = [rooms[rid].disturbances[name] for rid in self.rooms for name in DISTURBANCE_NAMES]
        doors = []
        for i in self.couplings:
            c = sc.couplings[i]
            side = c.rooms[0] if c.rooms[0] in rooms else c.rooms[1]
            doors.append(rooms[side].disturbances.get(door_series_name(c.rooms), 0.0))
        values = u + d + (doors or [0.0])
        if self.model.neighbour_air is not None:
            values += [0.5 * (self._air_at_start[nb] + rooms[nb].measured["air_temperature_K"]) for nb in self.neighbours]
        return np.array(values, float)

    def _predict_correct(self, rooms: Mapping[str, RoomSignals]) -> None:
        predicted, A = self._period(self._x, self._parameters(rooms))
        x = np.array(predicted).ravel()
        A = np.array(A)
        P = A @ self.covariance @ A.T + self.Q
        z = np.array([rooms[rid].measured[s] for rid in self.rooms for s in self.signals])
        H = self.H
        S = H @ P @ H.T + self.R
        K = np.linalg.solve(S, H @ P).T  # P H' S^-1 (P and S symmetric)
        self._x = x + K @ (z - H @ x)
        I_KH = np.eye(len(x)) - K @ H
        self.covariance = I_KH @ P @ I_KH.T + K @ self.R @ K.T

    def predicted_air_K(self, rooms: Mapping[str, RoomSignals]) -> float:
        """The air temperature of the filter's (first) room that the model predicts for the end of the
        step whose signals are ``rooms``, before they correct it (the one-step prediction), K."""
        predicted, _ = self._period(self._x, self._parameters(rooms))
        return float(np.array(predicted).ravel()[self.node_names.index(air_node(self.rooms[0]))])

    @property
    def air_K(self) -> float:
        """The estimated air temperature of the filter's (first) room."""
        return float(self.estimate[self.node_names.index(air_node(self.rooms[0]))])


def gain_rate_matrix(model: Model, rooms: list[str]) -> np.ndarray:
    """(nodes, rooms): the rate of change of each node, K/s, per W of heat gain on each room's air node."""
    E = np.zeros((len(model.nodes), len(rooms)))
    capacities = model.capacities
    for r, rid in enumerate(rooms):
        i = model.index(air_node(rid))
        E[i, r] = 1.0 / capacities[i]
    return E


def zone_estimator(physics: BuildingPhysics, room_id: str, model: Model) -> StateEstimator:
    """The filter of one zone on its controller's model (``ZoneProblem.model``): its neighbours' measured
    air as inputs when the model has them (distributed), none when it ignores them (decentralized)."""
    sc = physics.scenario
    neighbours = sc.neighbours_of(room_id) if model.neighbour_air is not None else []
    return StateEstimator(physics, model, [room_id], neighbours, sc.couplings_of(room_id))


def building_estimator(physics: BuildingPhysics) -> StateEstimator:
    """One filter on the building model, from every room's signals (the centralized controller's)."""
    return StateEstimator(physics, physics.building_model, list(physics.room_ids), [], list(range(len(physics.scenario.couplings))))
