"""Grey-box fit of each room's physical parameters to measured data (CasADi + IPOPT, multiple shooting).

Rooms are fitted zone by zone, each with its neighbours' measured air temperatures as inputs: the
neighbours' air is measured at every sample, so it carries all the coupling a room sees and the
problems separate with no loss of information into one small NLP per room, whose cost grows
linearly with the rooms (a joint fit would put every room's states and factors into one NLP, for
nothing the data do not already say). What this gives up is one value for what rooms share: a
coupling's inner wall and door are fitted by both its rooms and written as the mean of their two
factors, a CCA circuit's UA as its rooms' floor-area-weighted mean.

The fit. Per room, the unknowns are the factors of ``dmpc.identify.model`` and every node
temperature at every sample (multiple shooting: the slab, facade, window and inner-wall nodes
are never measured and are free, tied only by the model). Each interval is integrated by Radau
collocation (``COLLOCATION_DEGREE`` points, the neighbours' air linear between samples); the open-loop
simulations use RK4 (``RK4_SUBSTEP_S`` sub-steps). The objective is the
squared air misfit over the noise squared, plus the prior ``(factor - 1)^2 / PRIOR_STD**2`` on
every factor, which pulls towards the scenario's values what the data leave open. The noise is
first taken as ``MEASUREMENT_STD_K``; when the fit leaves less (its air RMSE, at least
``SENSOR_FLOOR_K``), the fit is repeated with that, so the data weigh against the prior as much
as they deserve.

Identifiability. At the fit, the sensitivity of the predicted air over the fit part to the initial
state and the factors (the Fisher information, with the noise taken as what the fit leaves: its
air RMSE, at least ``SENSOR_FLOOR_K``) gives each factor's standard error from the data alone, the initial state
free. The rule: a factor is identifiable when that error is at most ``IDENTIFIABLE_STD`` (so a
recovery within 10 % is two standard errors); otherwise the prior holds it and the report says so.

Validation. The last ``validation_fraction`` of the data is held out. For the original and the
fitted factors alike, the states at its start are estimated from the last day of the fit part
(the same NLP with the factors fixed), and the model is run open loop from there: the RMSE over
the first 24 h is the 24 h-ahead prediction error, over the whole held-out part the validation RMSE.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..interrupts import raise_if_interrupted
from ..scenarios.schema import Scenario
from .data import IdentificationData
from .model import ParametricZoneModel

RK4_SUBSTEP_S = 300.0
"""Longest RK4 sub-step of the open-loop simulations, s (a fifth or less of the fastest node's time constant in the scenarios here)."""
COLLOCATION_DEGREE = 3
"""Radau collocation points per sampling interval in the fit (order 5)."""
MEASUREMENT_STD_K = 0.1
"""The air misfit's scale in the first fit's objective (a room sensor's accuracy), K."""
PRIOR_STD = 0.5
"""Prior standard deviation of every factor around 1 (the scenario's value), -."""
SENSOR_FLOOR_K = 0.003
"""Smallest noise the identifiability rule assumes: the quantisation of a sensor reading to 0.01 K (0.01 / sqrt(12)), K."""
IDENTIFIABLE_STD = 0.05
"""A factor whose standard error from the data alone is larger is reported not identifiable, -."""
PREDICTION_HORIZON_S = 86400.0
"""The open-loop prediction error is taken over this long from the held-out part's start, s."""
STATE_ESTIMATION_S = 86400.0
"""The states at the held-out part's start are fitted over this much of the fit part before it, s."""
REFERENCE_K = 293.15
"""States are optimised as deviations from this temperature (scaling), K."""
IPOPT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": 500, "ipopt.tol": 1e-8, "ipopt.sb": "yes"}


@dataclass
class RoomFit:
    """What the fit found for one room."""

    room: str
    parameters: list[str]
    factors: dict[str, float]
    standard_error: dict[str, float]
    """from the data alone, -"""
    identifiable: dict[str, bool]
    confounded_with: dict[str, tuple[str, float]]
    """parameter -> (the factor or initial state it is most correlated with, the correlation), for the unidentifiable ones"""
    fit_rmse_K: float
    validation_rmse_K: float | None
    prediction_24h_rmse_K: dict[str, float | None] = field(default_factory=dict)
    """'before' (the scenario's values) and 'after' (the fitted ones)"""
    solver_status: str = ""
    iterations: int = 0
    wall_s: float = 0.0


def _inputs_of(model: ParametricZoneModel, data: IdentificationData) -> dict[str, np.ndarray]:
    """The room's input arrays over the data's intervals, each (dimension, n)."""
    rid = model.room_id
    n = data.intervals
    d = np.stack([data.outdoor_temperature_K, data.facade_irradiance_W_m2[rid], data.occupants[rid]])
    doors = data.door_open[model.couplings] if model.couplings else np.zeros((1, n))
    neighbours = np.array([data.air_K[nb] for nb in model.neighbours]) if model.neighbours else np.zeros((0, n + 1))
    return {
        "u": data.inputs[rid].T,
        "d": d,
        "doors": doors.reshape(-1, n),
        "nb0": neighbours[:, :-1],
        "nb1": neighbours[:, 1:],
        "y": data.air_K[rid],
    }


class RoomProblem:
    """The discretised model of one room and the NLPs on it."""

    def __init__(self, scenario: Scenario, room_id: str, step_s: float):
        self.model = ParametricZoneModel(scenario, room_id)
        m = self.model
        ode = m.function()
        nx, npar = m.nx, len(m.parameters)
        x = ca.MX.sym("x", nx)
        u = ca.MX.sym("u", m.model.u.shape[0])
        d = ca.MX.sym("d", m.model.d.shape[0])
        doors = ca.MX.sym("doors", m.model.doors.shape[0])
        nb0 = ca.MX.sym("nb0", m.neighbour_air().shape[0])
        nb1 = ca.MX.sym("nb1", m.neighbour_air().shape[0])
        p = ca.MX.sym("p", npar)
        substeps = max(1, math.ceil(step_s / RK4_SUBSTEP_S))
        h = step_s / substeps
        xk = x
        for s in range(substeps):
            a, b = s / substeps, (s + 0.5) / substeps
            c = (s + 1) / substeps

            def nb(share):
                return nb0 + (nb1 - nb0) * share

            k1 = ode(xk, u, d, doors, nb(a), p)
            k2 = ode(xk + h / 2 * k1, u, d, doors, nb(b), p)
            k3 = ode(xk + h / 2 * k2, u, d, doors, nb(b), p)
            k4 = ode(xk + h * k3, u, d, doors, nb(c), p)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.step = ca.Function("step", [x, u, d, doors, nb0, nb1, p], [xk]).expand()
        self.step_s = step_s
        self.nx, self.npar = nx, npar
        self._solvers: dict[tuple, ca.Function] = {}
        self._simulators: dict[int, ca.Function] = {}

    def simulate(self, x0: np.ndarray, arrays: dict[str, np.ndarray], factors: np.ndarray) -> np.ndarray:
        """(nx, n + 1) states from ``x0`` over the intervals of ``arrays``."""
        n = arrays["u"].shape[1]
        if n not in self._simulators:
            self._simulators[n] = self.step.mapaccum(n)
        X = np.array(
            self._simulators[n](x0, arrays["u"], arrays["d"], arrays["doors"], arrays["nb0"], arrays["nb1"], np.repeat(np.reshape(factors, (-1, 1)), n, axis=1))
        )
        return np.concatenate([np.reshape(x0, (-1, 1)), X], axis=1)

    def initial_state(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        """Every node at the first measured air (a guess the fit then frees)."""
        return np.full(self.nx, float(arrays["y"][0]))

    def _collocation(self) -> ca.Function:
        """``residual(x_k, Z_k, x_k+1, u, d, doors, nb0, nb1, p)``: Radau collocation of one interval (``COLLOCATION_DEGREE``
        points; Z_k the (nx, degree) states at the points), zero where the interval is integrated exactly enough."""
        m = self.model
        ode = m.function()
        degree = COLLOCATION_DEGREE
        tau = [0.0] + ca.collocation_points(degree, "radau")
        C = np.zeros((degree + 1, degree + 1))
        for j in range(degree + 1):
            basis = np.poly1d([1.0])
            for r in range(degree + 1):
                if r != j:
                    basis *= np.poly1d([1.0, -tau[r]]) / (tau[j] - tau[r])
            derivative = np.polyder(basis)
            for r in range(degree + 1):
                C[j, r] = derivative(tau[r])
        x = ca.SX.sym("x", self.nx)
        Z = ca.SX.sym("Z", self.nx, degree)
        x_next = ca.SX.sym("x_next", self.nx)
        u = ca.SX.sym("u", m.model.u.shape[0])
        d = ca.SX.sym("d", m.model.d.shape[0])
        doors = ca.SX.sym("doors", m.model.doors.shape[0])
        nb0 = ca.SX.sym("nb0", m.neighbour_air().shape[0])
        nb1 = ca.SX.sym("nb1", m.neighbour_air().shape[0])
        p = ca.SX.sym("p", self.npar)
        points = ca.horzcat(x, Z)
        residuals = []
        for j in range(1, degree + 1):
            slope = points @ C[:, j]
            residuals.append(self.step_s * ode(Z[:, j - 1], u, d, doors, nb0 + (nb1 - nb0) * tau[j], p) - slope)
        residuals.append(Z[:, -1] - x_next)  # Radau: the last point is the interval's end
        return ca.Function("collocation", [x, Z, x_next, u, d, doors, nb0, nb1, p], [ca.vertcat(*residuals)])

    def solve(
        self,
        arrays: dict[str, np.ndarray],
        fixed_factors: np.ndarray | None = None,
        guess: np.ndarray | None = None,
        guess_factors: np.ndarray | None = None,
        noise_K: float = MEASUREMENT_STD_K,
    ):
        """Multiple-shooting fit over the intervals of ``arrays`` (each interval by collocation): the factors
        and all states, or the states alone when ``fixed_factors`` are given; the air misfit weighed by
        ``noise_K`` against the prior. Returns (states (nx, n + 1), factors, solver stats)."""
        m = self.model
        n = arrays["u"].shape[1]
        nx, npar, degree = self.nx, self.npar, COLLOCATION_DEGREE
        X = ca.SX.sym("X", nx, n + 1)
        Z = ca.SX.sym("Z", nx, degree * n)
        free_factors = fixed_factors is None
        P = ca.SX.sym("P", npar)
        collocation = self._collocation().map(n, "serial")
        residuals = collocation(
            X[:, :-1] + REFERENCE_K,
            Z + REFERENCE_K,
            X[:, 1:] + REFERENCE_K,
            arrays["u"],
            arrays["d"],
            arrays["doors"],
            arrays["nb0"],
            arrays["nb1"],
            ca.repmat(P, 1, n),
        )
        misfit = X[m.air_index, :] + REFERENCE_K - arrays["y"].reshape(1, -1)
        weight = ca.SX.sym("weight")  # 1 / noise_K**2
        objective = ca.sumsqr(misfit) * weight
        variables = [ca.vec(X), ca.vec(Z)]
        size = nx * (n + 1) + nx * degree * n
        lbx, ubx = [np.full(size, 250.0 - REFERENCE_K)], [np.full(size, 340.0 - REFERENCE_K)]
        if guess is None:
            guess = self.simulate(self.initial_state(arrays), arrays, np.ones(npar) if free_factors else fixed_factors)
            guess[m.air_index] = arrays["y"]
        inner = np.repeat(guess[:, 1:], degree, axis=1)
        x0 = [np.ravel(guess - REFERENCE_K, order="F"), np.ravel(inner - REFERENCE_K, order="F")]
        if free_factors:
            objective += ca.sumsqr(P - 1.0) / PRIOR_STD**2
            variables.append(P)
            lbx.append(np.array([m.bounds[name][0] for name in m.parameters]))
            ubx.append(np.array([m.bounds[name][1] for name in m.parameters]))
            x0.append(np.ones(npar) if guess_factors is None else np.asarray(guess_factors, float))
        nlp = {"x": ca.vertcat(*variables), "f": objective, "g": ca.vec(residuals), "p": weight if free_factors else ca.vertcat(weight, P)}
        key = (n, free_factors, hash((arrays["u"].tobytes(), arrays["d"].tobytes(), arrays["y"].tobytes())))
        if key not in self._solvers:  # the states-only NLP is solved once with the scenario's factors and once with the fitted ones
            self._solvers[key] = ca.nlpsol(f"identify_{m.room_id}", "ipopt", nlp, IPOPT_OPTIONS)
        solver = self._solvers[key]
        res = solver(
            x0=np.concatenate(x0),
            lbx=np.concatenate(lbx),
            ubx=np.concatenate(ubx),
            lbg=0.0,
            ubg=0.0,
            p=np.concatenate([[1.0 / noise_K**2], [] if free_factors else np.asarray(fixed_factors, float)]),
        )
        raise_if_interrupted()  # CasADi turns Ctrl-C in a solve into a failed solve
        w = np.array(res["x"]).ravel()
        states = w[: nx * (n + 1)].reshape((nx, n + 1), order="F") + REFERENCE_K
        factors = w[size:] if free_factors else np.asarray(fixed_factors, float)
        return states, factors, solver.stats()

    def sensitivity(self, x0: np.ndarray, arrays: dict[str, np.ndarray], factors: np.ndarray) -> np.ndarray:
        """(n + 1, nx + npar) derivative of the simulated air at every sample by the initial state and the
        factors (central differences of the open-loop simulation: ``nx + npar`` pairs of runs)."""
        theta = np.concatenate([x0, factors])
        steps = np.concatenate([np.full(self.nx, 1e-3), np.full(self.npar, 1e-4)])
        columns = []
        for k in range(theta.size):
            up, down = theta.copy(), theta.copy()
            up[k] += steps[k]
            down[k] -= steps[k]
            air_up = self.simulate(up[: self.nx], arrays, up[self.nx :])[self.model.air_index]
            air_down = self.simulate(down[: self.nx], arrays, down[self.nx :])[self.model.air_index]
            columns.append((air_up - air_down) / (2 * steps[k]))
        return np.stack(columns, axis=1)


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def held_out_prediction(problem: RoomProblem, data: IdentificationData, fit_n: int, factors: np.ndarray) -> tuple[float, float]:
    """The model's open-loop air error on the intervals after ``fit_n``, from the states estimated on the
    day before them with the factors fixed: (RMSE over the first 24 h, RMSE over all of them), K."""
    m = problem.model
    n = data.intervals
    window = min(fit_n, max(1, int(round(STATE_ESTIMATION_S / data.step_s))))
    estimate_arrays = _inputs_of(m, data.part(fit_n - window, fit_n))
    held_arrays = _inputs_of(m, data.part(fit_n, n))
    horizon = min(n - fit_n, max(1, int(round(PREDICTION_HORIZON_S / data.step_s))))
    estimated, _, _ = problem.solve(estimate_arrays, fixed_factors=factors)
    predicted = problem.simulate(estimated[:, -1], held_arrays, factors)[m.air_index]
    return _rmse(predicted[: horizon + 1], held_arrays["y"][: horizon + 1]), _rmse(predicted, held_arrays["y"])


def held_out_split(data: IdentificationData, validation_fraction: float) -> int:
    """The number of intervals fitted; the rest, at the end, are held out."""
    return data.intervals - int(round(data.intervals * validation_fraction))


def fit_room(scenario: Scenario, room_id: str, data: IdentificationData, validation_fraction: float) -> RoomFit:
    """Fit one room on the first part of ``data``, validate on the held-out rest."""
    started = time.perf_counter()
    n = data.intervals
    fit_n = held_out_split(data, validation_fraction)
    held_out = n - fit_n
    problem = RoomProblem(scenario, room_id, data.step_s)
    m = problem.model
    fit_arrays = _inputs_of(m, data.part(0, fit_n))
    states, factors, stats = problem.solve(fit_arrays)
    fit_rmse = _rmse(states[m.air_index], fit_arrays["y"])
    noise = max(fit_rmse, SENSOR_FLOOR_K)
    iterations = int(stats.get("iter_count", 0))
    if noise < MEASUREMENT_STD_K:
        # the data are better than the first guess of their noise: weigh them as they are against the prior, and fit again from there
        states, factors, stats = problem.solve(fit_arrays, guess=states, guess_factors=factors, noise_K=noise)
        fit_rmse = _rmse(states[m.air_index], fit_arrays["y"])
        noise = max(fit_rmse, SENSOR_FLOOR_K)
        iterations += int(stats.get("iter_count", 0))

    # identifiability: standard errors of the factors from the data alone
    J = problem.sensitivity(states[:, 0], fit_arrays, factors)
    information = J.T @ J / noise**2
    ridge = 1e-12 * max(np.trace(information), 1.0)
    covariance = np.linalg.inv(information + ridge * np.eye(information.shape[0]))
    std = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
    names = [f"initial {node}" for node in m.node_names] + list(m.parameters)
    scale = np.where(std > 0.0, std, np.inf)  # a zero standard error correlates with nothing (not 0/0)
    correlation = covariance / np.outer(scale, scale)
    standard_error, identifiable, confounded = {}, {}, {}
    for j, name in enumerate(m.parameters):
        k = problem.nx + j
        standard_error[name] = float(std[k])
        identifiable[name] = bool(std[k] <= IDENTIFIABLE_STD)
        if not identifiable[name]:
            others = np.abs(correlation[k]).copy()
            others[k] = -1.0
            partner = int(np.argmax(others))
            confounded[name] = (names[partner], float(correlation[k, partner]))

    validation_rmse, prediction = None, {"before": None, "after": None}
    if held_out > 0:
        prediction["before"], _ = held_out_prediction(problem, data, fit_n, np.ones(problem.npar))
        prediction["after"], validation_rmse = held_out_prediction(problem, data, fit_n, factors)
    return RoomFit(
        room=room_id,
        parameters=list(m.parameters),
        factors={name: float(v) for name, v in zip(m.parameters, factors)},
        standard_error=standard_error,
        identifiable=identifiable,
        confounded_with=confounded,
        fit_rmse_K=fit_rmse,
        validation_rmse_K=validation_rmse,
        prediction_24h_rmse_K=prediction,
        solver_status=stats.get("return_status", ""),
        iterations=iterations,
        wall_s=time.perf_counter() - started,
    )
