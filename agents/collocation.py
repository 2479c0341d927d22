"""The discretization of the OCPs: Radau IIA collocation of the building's ODE on each sampling
interval, the quadrature of a stage's weighted heat, and the simulation of a plan interval by
interval (the warm start's states). The problem declaration (``agents/ocp.py``) knows nothing of
collocation points beyond the number the scenario asks for."""

from __future__ import annotations

import casadi as ca
import numpy as np


def _lagrange(points: np.ndarray, j: int) -> np.poly1d:
    basis = np.poly1d([1.0])
    for r, point in enumerate(points):
        if r != j:
            basis *= np.poly1d([1.0, -point]) / (points[j] - point)
    return basis


def radau_coefficients(degree: int):
    """Times (0 and the Radau points), derivative matrix C of the state polynomial through them, and
    quadrature weights B of a function known at the collocation points (B[0] = 0): Radau IIA."""
    tau = np.append(0.0, ca.collocation_points(degree, "radau"))
    C = np.zeros((degree + 1, degree + 1))
    for j in range(degree + 1):
        derivative = np.polyder(_lagrange(tau, j))
        for r in range(degree + 1):
            C[j, r] = derivative(tau[r])
    B = np.zeros(degree + 1)
    for j in range(1, degree + 1):
        B[j] = np.polyint(_lagrange(tau[1:], j - 1))(1.0)
    return tau, C, B


class RadauCollocation:
    """Collocation of ``xdot, heat = ode(x, u, d, doors[, neighbour_air])`` over intervals of ``dt`` s.

    States enter as deviations from ``offset_K``; ``heat_weights`` (one per heat category) and
    ``n_rooms`` say how a point's heat bookings (categories x rooms) become each room's weighted
    energy, integrated over the interval with the quadrature weights, in kWh."""

    def __init__(
        self,
        ode: ca.Function,
        degree: int,
        dt: float,
        offset_K: float,
        heat_weights: np.ndarray,
        n_rooms: int,
        n_neighbours: int,
        gain_rate: np.ndarray | None = None,
    ):
        self.ode, self.degree, self.dt, self.offset_K = ode, degree, dt, offset_K
        self.gain_rate = gain_rate
        """(nodes, gains): each node's rate of change, K/s, per W of an unmeasured heat gain (offset-free MPC), or None."""
        self.heat_weights, self.n_rooms, self.n_neighbours = np.asarray(heat_weights, float), n_rooms, n_neighbours
        self.tau, self.C, self.B = radau_coefficients(degree)

    def interval(self, x_first, X, u, d, doors, neighbour_air=None, heat_gain=None):
        """One interval's collocation equations (one state vector per point, the scaled residual
        dt * xdot - slope) and its rooms' weighted energy, kWh. ``X`` holds the states at the
        collocation points as columns; ``neighbour_air`` one block of neighbours per point;
        ``heat_gain`` the unmeasured gains (W) held over the interval."""
        dc, C, B = self.degree, self.C, self.B
        points = [x_first] + [X[:, j] for j in range(dc)]
        residuals, energy = [], ca.SX.zeros(self.n_rooms)
        for j in range(1, dc + 1):
            args = [points[j] + self.offset_K, u, d, doors]
            if neighbour_air is not None:
                args.append(neighbour_air[(j - 1) * self.n_neighbours : j * self.n_neighbours])
            xdot, heat = self.ode(*args)
            if heat_gain is not None:
                xdot = xdot + ca.mtimes(ca.DM(self.gain_rate), heat_gain)
            slope = sum(C[r, j] * points[r] for r in range(dc + 1))
            residuals.append(self.dt * xdot - slope)
            heat = ca.reshape(heat, len(self.heat_weights), self.n_rooms)
            energy += B[j] * ca.mtimes(heat.T, self.heat_weights) * (self.dt / 3.6e6)
        return residuals, energy

    def quadrature_weight(self, point: int) -> float:
        """The weight of collocation point ``point`` (0-based) in an interval's integral; they sum to 1."""
        return float(self.B[point + 1])

    def horizon_simulator(self, nx: int, decisions: ca.SX, inputs: ca.SX, interval_parameters: dict[str, ca.SX], horizon: int) -> ca.Function:
        """A function of (initial state, state guesses (nx * degree, N), decisions (., N), each interval
        parameter (., N), in the order of ``interval_parameters``, named as :meth:`interval`'s
        arguments) giving the interval-end states and every point's states: each interval's
        collocation equations solved for its states by Newton from its first state (the model is nearly
        linear in the states), chained over the horizon. ``inputs`` is the ODE's input in ``decisions``."""
        dc = self.degree
        first, states = ca.SX.sym("x_first", nx), ca.SX.sym("X", nx, dc)
        dynamics, _ = self.interval(first, states, inputs, **interval_parameters)
        interval = ca.Function("interval_dynamics", [ca.vec(states), first, decisions, *interval_parameters.values()], [ca.vertcat(*dynamics)])
        solve_interval = ca.rootfinder("interval_states", "newton", interval, {"abstol": 1e-10, "max_iter": 10, "error_on_fail": False})
        guess, start = ca.MX.sym("X_guess", nx * dc), ca.MX.sym("x_first", nx)
        rest = [ca.MX.sym(solve_interval.name_in(i), solve_interval.sparsity_in(i)) for i in range(2, solve_interval.n_in())]
        solved = solve_interval(guess, start, *rest)
        step = ca.Function("interval_simulation", [start, guess, *rest], [solved[(dc - 1) * nx :], solved])
        return step.mapaccum("horizon_simulation", horizon)
