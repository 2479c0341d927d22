"""The optimal control problems of the paper (Eq. 2-9), declared by name, discretized by Radau
collocation (``agents/collocation.py``), solved by IPOPT through CasADi.

A problem is declared in named parts: its parameters (``CollocationProblem.params``: the initial
state, disturbances, comfort band, ...) and one sampling interval's decisions
(``CollocationProblem.decisions``: states at the collocation points, each room's inputs, comfort
slacks), each a :class:`~.layout.Layout` addressed by name. The base problem is a set of rooms with
their comfort, light and energy; a variant adds to it through a :class:`ProblemAddition`: the
ADMM consensus term of a zone (:class:`ConsensusTerm`) or the centralized problem's shared CCA
supply (``coordinator/centralized.py``). How a problem is warm-started and retried step after step
is its :class:`~dmpc.scenarios.schema.SolvePolicy` (``[solver.zone]``, ``[solver.centralized]``).

Each problem is built once as an ``nlpsol`` with parameters and re-solved with new parameters,
warm-started from the previous primal-dual point (between MPC steps shifted by one interval, its
states then simulated from the new initial state).

The comfort penalty is exact in the sense of the KPI: the band is imposed at every collocation
point, and the slacks are integrated over the interval with the Radau quadrature weights, so the
linear term (``costs.discomfort_linear_weight``, per K h) prices the same time integral of
max(0, lower - T) + max(0, T - upper) that the plant's discomfort KPI measures; the quadratic term
(``costs.discomfort_weight``, per K2 per interval) keeps large violations dear.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from ..interrupts import raise_if_interrupted
from ..model.horizon import shift_horizon
from ..model.physics import DISTURBANCE, DISTURBANCE_NAMES, HEAT, HEAT_CATEGORIES, INPUT, INPUT_NAMES, BuildingPhysics, Model, air_node
from ..scenarios.schema import ARTIFICIAL_LIGHT_MAX_LUX, SolvePolicy
from .collocation import RadauCollocation
from .estimator import gain_rate_matrix
from .layout import ConstraintRows, Layout

if TYPE_CHECKING:  # zone processes never load pvlib/pandas: forecasts come over the bus
    from ..plant.signals import Disturbances

T_REF = 293.15  # K: states enter the NLP as deviations from this
LIGHT_SCALE_LUX = 500.0
LIGHT_MAX_LUX = ARTIFICIAL_LIGHT_MAX_LUX
SLAT_SCALE_DEG = 90.0
STATE_BOUND_K = 60.0
"""States are bounded to T_REF +- this (K): far outside any building, it only keeps IPOPT's iterates physical."""
BELOW, ABOVE = 0, 1
"""The two comfort slacks of a room at a collocation point: below the band, above it."""


DERIVATIVE_FUNCTIONS = (("grad_f", "nlp_grad_f"), ("jac_g", "nlp_jac_g"), ("hess_lag", "nlp_hess_l"))
"""(nlpsol option, the function it replaces): the objective's gradient, the constraints' Jacobian and
the exact Hessian of the Lagrangian, which every solver of one problem shares (see
:meth:`CollocationProblem.solver`)."""


def ipopt_options(tol: float, max_iter: int, mumps_pivtol: float, mumps_scaling: bool = True, warm_mu_init: float | None = None) -> dict:
    """The nlpsol options of one IPOPT solver; ``warm_mu_init`` set: a primal-dual warm start at that
    initial barrier parameter."""
    opts = {
        # no "nlp_grad": CasADi builds it (f, g and the Lagrangian's gradient in x and in p) only to
        # fill in lam_p, the parameters' multipliers, which nothing reads; it is a zone's largest SX
        # function and would be evaluated after every solve. x, lam_x, lam_g and f are unchanged.
        "calc_lam_p": False,
        "no_nlp_grad": True,
        "ipopt.tol": tol,
        "ipopt.max_iter": max_iter,
        "ipopt.acceptable_iter": 0,  # never stop at "Solved To Acceptable Level"
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "print_time": False,
        "ipopt.linear_solver": "mumps",
        "ipopt.mumps_pivtol": mumps_pivtol,
    }
    if not mumps_scaling:
        opts.update({"ipopt.mumps_scaling": 0, "ipopt.mumps_permuting_scaling": 0})
    if warm_mu_init is not None:
        opts.update(
            {
                "ipopt.warm_start_init_point": "yes",
                "ipopt.mu_init": warm_mu_init,
                "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_slack_bound_push": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6,
            }
        )
    return opts


@dataclass
class Solution:
    """One solve: trajectories in physical units, over the horizon (N intervals)."""

    rooms: list[str]
    inputs: np.ndarray  # (N, rooms, 5) per INPUT_NAMES
    air_temperature_K: np.ndarray  # (N, collocation points, rooms) at the collocation points
    states_K: np.ndarray  # (N, nx) node temperatures at interval ends
    slack_K: np.ndarray  # (N, collocation points, rooms, 2) comfort slack below, above the band
    energy_kWh: np.ndarray  # (N, rooms) weighted heat + light energy
    objective: float
    status: str
    success: bool
    iterations: int
    solve_s: float
    warm: bool

    @property
    def cca_mass_flow(self) -> np.ndarray:
        """(N, rooms) CCA mass flow each room's problem plans, kg/s."""
        return self.inputs[:, :, INPUT.cca_mass_flow_kg_s]

    def air_at_interval_ends(self) -> np.ndarray:
        return self.air_temperature_K[:, -1, :]


class ProblemAddition:
    """What a variant adds to the base problem: parameters and decisions of its own, room inputs it
    supplies in place of the rooms' own decisions, objective terms. Each hook has a do-nothing default."""

    supplied_inputs: tuple[str, ...] = ()
    """Room inputs (INPUT_NAMES) this addition supplies; the rooms then have no decision of their own for them."""

    def declare_parameters(self, problem: CollocationProblem, params: Layout) -> None:
        """Add this addition's parameter fields to ``params``."""

    def declare_decisions(self, problem: CollocationProblem, decisions: Layout) -> None:
        """Add this addition's fields to one interval's decision block (after the rooms' inputs)."""

    def parameter_values(self, problem: CollocationProblem, **values) -> dict[str, np.ndarray]:
        """This addition's parameter fields from :meth:`CollocationProblem.parameters`'s keyword values."""
        return {}

    def room_input(self, problem: CollocationProblem, name: str, room: int, W: ca.SX):
        """The scaled input ``name`` (one of ``supplied_inputs``) of room ``room`` in the interval block ``W``."""
        raise NotImplementedError

    def objective(self, problem: CollocationProblem, P: ca.SX, k: int, inputs: list[ca.SX]):
        """This addition's objective term of interval ``k`` (``inputs``: each room's physical inputs), or None."""
        return None

    def scaled_inputs(self, problem: CollocationProblem, blocks: np.ndarray) -> dict[str, np.ndarray]:
        """Each supplied input's scaled value (N, rooms) in a solution's decision blocks (N, block)."""
        return {}

    def fixed_decisions(self, problem: CollocationProblem, scaled: np.ndarray) -> dict[str, np.ndarray]:
        """This addition's decision fields (N, ...) that realise the scaled inputs ``scaled`` (N, rooms, 5)."""
        return {}

    def cold_guess(self, problem: CollocationProblem) -> dict[str, float]:
        """A cold start's value of each of this addition's decision fields."""
        return {}


class ConsensusTerm(ProblemAddition):
    """Consensus ADMM on a zone's CCA mass flow (Eq. 2's augmented terms): the global value z and the
    dual lambda per interval and the penalty rho are parameters; the objective gains
    lambda (u - z) + rho / 2 (u - z)^2 on the room's CCA input u."""

    def declare_parameters(self, problem, params):
        params.add("cca_global", problem.N)
        params.add("cca_dual", problem.N)
        params.add("rho", 1)

    def parameter_values(self, problem, cca_global=None, cca_dual=None, rho=0.0, **_):
        return {"cca_global": cca_global, "cca_dual": cca_dual, "rho": np.array([rho], float)}

    def objective(self, problem, P, k, inputs):
        z = problem.param_symbol(P, "cca_global", k)
        lam = problem.param_symbol(P, "cca_dual", k)
        rho = problem.param_symbol(P, "rho", 0)
        deviation = inputs[0][INPUT.cca_mass_flow_kg_s] - z
        return lam * deviation + 0.5 * rho * deviation**2


class CollocationProblem:
    """The NLP of one controller (a zone, or the whole building): the rooms ``rooms`` of ``model``,
    their comfort band, light and weighted energy, plus what ``additions`` declare."""

    def __init__(self, physics: BuildingPhysics, model: Model, rooms: list[str], policy: SolvePolicy, additions: tuple[ProblemAddition, ...] = ()):
        sc = physics.scenario
        self.physics, self.model, self.rooms = physics, model, rooms
        self.policy = policy.model_copy()
        """How this problem is warm-started and retried (a copy: changing it changes this problem only, before its first solve)."""
        self.additions = tuple(additions)
        self.N, self.degree, self.dt = sc.horizon_steps, sc.collocation_points, sc.sampling_s
        self.nx = len(model.nodes)
        self.n_rooms = len(rooms)
        self.n_doors = int(model.doors.numel())
        self.n_neighbours = int(model.neighbour_air.numel()) if model.neighbour_air is not None else 0
        self.air_index = [model.index(air_node(r)) for r in rooms]
        supplied = {name for part in self.additions for name in part.supplied_inputs}
        self.own_inputs = tuple(n for n in INPUT_NAMES if n not in supplied)
        """A room's own input decisions, in the order of its row in the ``inputs`` field."""
        self._own_columns = [INPUT[name] for name in self.own_inputs]  # their columns in a room's INPUT_NAMES row
        self.input_scales = self._input_scales()
        """(rooms, 5): each input's physical value per unit of its decision."""
        weights = np.zeros(len(HEAT_CATEGORIES))
        weights[HEAT.convector] = sc.costs.convector_weight
        weights[HEAT.cca] = sc.costs.cca_weight
        weights[HEAT.light] = sc.costs.light_weight
        self.back_off_K = sc.comfort.mpc_back_off_K
        """How far inside the comfort band the plan holds the air, K (:meth:`_planned_band`)."""
        self.offset_free = sc.estimator.disturbance_model == "air_heat_gain" and not sc.measurement.full_state
        """Whether the rooms' estimated unmeasured heat gains (``air_heat_gain_W``) enter the model, held over the horizon."""
        gain_rate = gain_rate_matrix(model, rooms) if self.offset_free else None
        self.collocation = RadauCollocation(model.function(), self.degree, self.dt, T_REF, weights, self.n_rooms, self.n_neighbours, gain_rate)
        self.params = self._declare_parameters()
        """The parameter vector's fields by name (see :meth:`parameters`)."""
        self.decisions = self._declare_decisions()
        """One interval's block of the decision vector, by name; the vector is N such blocks."""
        self._build()
        self._solvers: dict[tuple[bool, bool], ca.Function] = {}
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._shift_pending = False
        self.last_stats: dict = {}
        """The IPOPT statistics of the last solve (``nlpsol.stats()``: iterations, t_wall_* timings)."""
        self.last_attempts: list[str] = []
        """The IPOPT return status of each solve the last step took (two when a warm start fell back)."""

    # -- declaration -------------------------------------------------------------------------
    def _input_scales(self) -> np.ndarray:
        scales = []
        for r in self.rooms:
            room = self.physics.scenario.room(r)
            circuit = self.physics.scenario.circuit_of(r)
            scale = {
                "convector_mass_flow_kg_s": room.convector.mass_flow_max_kg_s,
                "cca_mass_flow_kg_s": 1.0 if circuit is None else circuit.mass_flow_max_kg_s,  # no circuit: the input is fixed at 0
                "blind_position": 1.0,
                "slat_angle_deg": SLAT_SCALE_DEG,
                "artificial_illuminance_lux": LIGHT_SCALE_LUX,
            }
            scales.append([scale[name] for name in INPUT_NAMES])
        return np.array(scales)

    def _declare_parameters(self) -> Layout:
        N, nr = self.N, self.n_rooms
        params = Layout()
        params.add("x0", self.nx)
        params.add("disturbances", (N, nr, len(DISTURBANCE)))
        params.add("door_open", (N, self.n_doors))
        params.add("comfort_lower", (N, nr))
        params.add("comfort_upper", (N, nr))
        params.add("illuminance_setpoint", (N, nr))
        if self.n_neighbours:
            params.add("neighbour_air", (N, self.degree, self.n_neighbours))
        if self.offset_free:
            params.add("air_heat_gain_W", (N, nr))
        for part in self.additions:
            part.declare_parameters(self, params)
        return params

    def _input_upper_bounds(self) -> np.ndarray:
        """(rooms, own inputs): each own decision's upper bound in scaled units (lower bounds are 0)."""
        blinds = self.physics.scenario.blinds
        rows = []
        for rid in self.rooms:
            upper = {
                "convector_mass_flow_kg_s": 1.0,
                "cca_mass_flow_kg_s": 1.0,
                "blind_position": blinds.position_max,
                "slat_angle_deg": blinds.slat_angle_max_deg / SLAT_SCALE_DEG,
                "artificial_illuminance_lux": LIGHT_MAX_LUX / LIGHT_SCALE_LUX,
            }
            if not self.physics.has_window(rid):
                upper["blind_position"] = upper["slat_angle_deg"] = 0.0  # no window, no blinds: nothing they could change, so fixed at 0
            if self.physics.scenario.circuit_of(rid) is None:
                upper["cca_mass_flow_kg_s"] = 0.0  # in no CCA circuit: no CCA to run
            rows.append([upper[name] for name in self.own_inputs])
        return np.array(rows, float)

    def _declare_decisions(self) -> Layout:
        block = Layout()
        block.add("states", (self.degree, self.nx), lower=-STATE_BOUND_K, upper=STATE_BOUND_K)
        block.add("inputs", (self.n_rooms, len(self.own_inputs)), lower=0.0, upper=self._input_upper_bounds())
        for part in self.additions:
            part.declare_decisions(self, block)
        block.add("slack", (self.degree, self.n_rooms, 2), lower=0.0, upper=np.inf)
        return block

    def param_symbol(self, P: ca.SX, name: str, *index) -> ca.SX:
        """The entries of parameter field ``name`` at ``index`` (e.g. an interval) in the symbolic vector ``P``."""
        return P[self.params.indices(name)[index].ravel().tolist()]

    def _decision_symbol(self, W: ca.SX, name: str, *index) -> ca.SX:
        return W[self.decisions.indices(name)[index].ravel().tolist()]

    # -- the problem, one named part after another ----------------------------------------------
    def _room_inputs(self, W: ca.SX) -> list[ca.SX]:
        """Each room's inputs (INPUT_NAMES order, physical units) from an interval's decision block."""
        supplier = {name: part for part in self.additions for name in part.supplied_inputs}
        own = self.decisions.indices("inputs")
        rows = []
        for r in range(self.n_rooms):
            scaled = []
            for name in INPUT_NAMES:
                if name in supplier:
                    scaled.append(supplier[name].room_input(self, name, r, W))
                else:
                    scaled.append(W[int(own[r, self.own_inputs.index(name)])])
            rows.append(ca.vertcat(*[scaled[i] * self.input_scales[r, i] for i in range(len(INPUT_NAMES))]))
        return rows

    def _interval_parameters(self, P: ca.SX, k: int) -> dict[str, ca.SX]:
        """The ODE's parameters in interval ``k``: disturbances, door openings, neighbours' air when
        coupled, the unmeasured heat gains when offset-free."""
        values = {"d": self.param_symbol(P, "disturbances", k), "doors": self.param_symbol(P, "door_open", k)}
        if self.n_neighbours:
            values["neighbour_air"] = self.param_symbol(P, "neighbour_air", k)
        if self.offset_free:
            values["heat_gain"] = self.param_symbol(P, "air_heat_gain_W", k)
        return values

    def _comfort(self, rows: ConstraintRows, P: ca.SX, W: ca.SX, X: ca.SX, k: int, r: int):
        """Room ``r``'s comfort band at each collocation point of interval ``k`` (softened by its slacks)
        and the slacks' cost: quadratic and, integrated over the interval, linear in K h."""
        costs = self.physics.scenario.costs
        lower, upper = self.param_symbol(P, "comfort_lower", k, r), self.param_symbol(P, "comfort_upper", k, r)
        cost = 0
        for j in range(self.degree):
            t_air = X[self.air_index[r], j] + T_REF
            below, above = self._decision_symbol(W, "slack", j, r, BELOW), self._decision_symbol(W, "slack", j, r, ABOVE)
            rows.add("comfort", [t_air + below - lower, upper + above - t_air], 0.0, ca.inf)
            cost += self.collocation.quadrature_weight(j) * (
                costs.discomfort_weight * (below**2 + above**2) + costs.discomfort_linear_weight * (self.dt / 3600.0) * (below + above)
            )
        return cost

    def _light(self, rows: ConstraintRows, P: ca.SX, inputs: list[ca.SX], k: int, r: int) -> None:
        """Room ``r``'s illuminance set-point met by daylight and artificial light, the lamps never beyond it."""
        u = inputs[r]
        setpoint = self.param_symbol(P, "illuminance_setpoint", k, r)
        light = u[INPUT.artificial_illuminance_lux]
        irradiance = self.param_symbol(P, "disturbances", k, r, DISTURBANCE.facade_irradiance_W_m2)
        daylight = self.physics.daylight_illuminance(self.rooms[r], u[INPUT.blind_position], u[INPUT.slat_angle_deg], irradiance)
        rows.add("light", [(daylight + light - setpoint) / LIGHT_SCALE_LUX], 0.0, ca.inf)
        # artificial light serves the set-point, never more: lamps are not heaters
        rows.add("light_cap", [(light - setpoint) / LIGHT_SCALE_LUX], -ca.inf, 0.0)

    def _build(self):
        N, dc, nx = self.N, self.degree, self.nx
        P = ca.SX.sym("p", self.params.size)
        rows = ConstraintRows()
        w, energy_terms, objective = [], [], 0
        x_start = self.param_symbol(P, "x0") - T_REF
        for k in range(N):
            W = ca.SX.sym(f"w_{k}", self.decisions.size)
            w.append(W)
            X = ca.reshape(W[self.decisions.indices("states").ravel().tolist()], nx, dc)  # column j: the states at point j
            inputs = self._room_inputs(W)
            dynamics, energy_k = self.collocation.interval(x_start, X, ca.vertcat(*inputs), **self._interval_parameters(P, k))
            rows.add("dynamics", dynamics, 0.0, 0.0)
            for r in range(self.n_rooms):
                discomfort_cost = self._comfort(rows, P, W, X, k, r)
                self._light(rows, P, inputs, k, r)
                objective += energy_k[r] + discomfort_cost
            for part in self.additions:
                term = part.objective(self, P, k, inputs)
                if term is not None:
                    objective += term
            energy_terms.append(energy_k)
            x_start = X[:, dc - 1]
        self.constraints = rows
        """The constraint rows by name (``dynamics``, ``comfort``, ``light``, ``light_cap``), over the whole horizon."""
        self.g_block = len(rows) // N
        lower, upper = self.decisions.bounds()
        self.lbw, self.ubw = np.tile(lower, N), np.tile(upper, N)
        self.lbg, self.ubg = np.array(rows.lower, float), np.array(rows.upper, float)
        self._nlp = {"x": ca.vertcat(*w), "p": P, "f": objective, "g": ca.vertcat(*rows.expressions)}
        self._energy = ca.Function("energy", [self._nlp["x"], self._nlp["p"]], [ca.horzcat(*energy_terms).T])
        self.n_w, self.n_g, self.n_params = int(self._nlp["x"].numel()), int(self._nlp["g"].numel()), self.params.size
        self._simulate_horizon = self._horizon_simulator()

    def _horizon_simulator(self) -> ca.Function:
        """The warm start's simulation: a plan's states from its initial state under its inputs."""
        W = ca.SX.sym("w", self.decisions.size)
        interval = {"d": ca.SX.sym("disturbances", self.n_rooms * len(DISTURBANCE)), "doors": ca.SX.sym("door_open", self.n_doors)}
        if self.n_neighbours:
            interval["neighbour_air"] = ca.SX.sym("neighbour_air", self.n_neighbours * self.degree)
        if self.offset_free:
            interval["heat_gain"] = ca.SX.sym("heat_gain", self.n_rooms)
        return self.collocation.horizon_simulator(self.nx, W, ca.vertcat(*self._room_inputs(W)), interval, self.N)

    # -- solvers ------------------------------------------------------------------------------
    def build_solvers(self) -> None:
        """Build every solver this problem will use (cold, and warm with multipliers when enabled).
        A process calls this before it joins a run, so no ADMM iteration waits for a build."""
        self.solver(False)
        if self.physics.scenario.solver.warm_start and self.policy.warm_start_duals:
            self.solver(True)
            if self.policy.retry_mu_init is not None:
                self.solver(True, retry=True)

    def solver(self, warm: bool, retry: bool = False) -> ca.Function:
        """The IPOPT solver (``retry``: the policy's retry), built on first use and kept for the life of the problem."""
        key = (warm, retry)
        if key not in self._solvers:
            opts = self.solver_options(warm)
            if retry:
                opts = {**opts, **self.retry_options()}
            if self._solvers:
                # One NLP, so one set of derivative functions: the first solver's serve the others,
                # which differ only in IPOPT's options (warm start, barrier).
                built = next(iter(self._solvers.values()))
                opts.update({option: built.get_function(name) for option, name in DERIVATIVE_FUNCTIONS})
            self._solvers[key] = ca.nlpsol(f"mpc_{'_'.join(self.rooms)}", "ipopt", self._nlp, opts)
        return self._solvers[key]

    def solver_options(self, warm: bool) -> dict:
        """The nlpsol options of the cold (``warm=False``) or the primal-dual warm-started solver."""
        sc, policy = self.physics.scenario, self.policy
        max_iter = min(sc.solver.max_iter, policy.warm_max_iter) if warm and policy.warm_max_iter else sc.solver.max_iter
        return ipopt_options(sc.solver.tol, max_iter, sc.solver.mumps_pivtol, policy.mumps_scaling, policy.warm_mu_init if warm else None)

    def retry_options(self) -> dict:
        """The IPOPT options the retry changes on top of the warm solver's."""
        policy = self.policy
        opts = {"ipopt.max_iter": policy.retry_max_iter, "ipopt.mu_init": policy.retry_mu_init}
        if policy.retry_bound_push is not None:
            for push in ("warm_start_bound_push", "warm_start_slack_bound_push", "warm_start_mult_bound_push"):
                opts[f"ipopt.{push}"] = policy.retry_bound_push
        return opts

    # -- parameters and guesses --------------------------------------------------------------
    def parameters(self, x0, window: Disturbances, neighbour_air=None, cca_global=None, cca_dual=None, rho=0.0, air_heat_gain_W=None) -> np.ndarray:
        """The parameter vector of a solve: the initial state, the forecast ``window`` from now on,
        the neighbours' air (N, points, neighbours) when coupled, the rooms' estimated heat gains (W,
        held over the horizon; none: zero) when offset-free, and the additions' values."""
        N = self.N
        idx = [window.room_ids.index(r) for r in self.rooms]
        coupling_ids = self._coupling_ids()
        rows = {
            "outdoor_temperature_K": np.broadcast_to(window.outdoor_temperature_K[:N], (len(idx), N)),
            "facade_irradiance_W_m2": window.facade_irradiance_W_m2[idx, :N],
            "occupants": window.occupants[idx, :N],
        }
        values = {
            "x0": np.asarray(x0, float),
            "disturbances": np.stack([rows[name] for name in DISTURBANCE_NAMES], axis=2).transpose(1, 0, 2),  # (N, rooms, disturbances)
            "door_open": window.door_open[coupling_ids, :N].T if coupling_ids else np.zeros((N, 1)),
            **self._planned_band(window.comfort_lower_K[idx, :N].T, window.comfort_upper_K[idx, :N].T),
            "illuminance_setpoint": window.illuminance_setpoint_lux[idx, :N].T,
        }
        if self.n_neighbours:
            values["neighbour_air"] = np.asarray(neighbour_air, float)
        if self.offset_free:
            gain = np.zeros(self.n_rooms) if air_heat_gain_W is None else np.asarray(air_heat_gain_W, float)
            values["air_heat_gain_W"] = np.broadcast_to(gain, (N, self.n_rooms))
        for part in self.additions:
            values.update(part.parameter_values(self, cca_global=cca_global, cca_dual=cca_dual, rho=rho))
        return self.params.pack(values)

    def _coupling_ids(self) -> list[int]:
        sc = self.physics.scenario
        if len(self.rooms) == len(sc.rooms):
            return list(range(len(sc.couplings)))
        return sc.couplings_of(self.rooms[0])

    def cold_guess(self, x0, window: Disturbances) -> np.ndarray:
        """A start without a previous solution: every state at ``x0``, moderate heating, the lights on."""
        blocks = np.zeros((self.N, self.decisions.size))
        blocks[:, self.decisions.slice("states")] = np.tile(np.asarray(x0, float) - T_REF, self.degree)
        guess = {"convector_mass_flow_kg_s": 0.2, "cca_mass_flow_kg_s": 0.2, "artificial_illuminance_lux": 1.0}
        own = np.array([guess.get(name, 0.0) for name in self.own_inputs])
        blocks[:, self.decisions.slice("inputs")] = np.tile(own, self.n_rooms)
        for part in self.additions:
            for name, value in part.cold_guess(self).items():
                blocks[:, self.decisions.slice(name)] = value
        return blocks.ravel()

    # -- warm start --------------------------------------------------------------------------
    @property
    def needs_cold_start(self) -> bool:
        """Whether the next solve starts from a cold guess (no previous solution to warm-start from)."""
        return self._last is None or not self.physics.scenario.solver.warm_start

    def begin_step(self):
        """A new MPC step: the next solve starts from the previous solution shifted one interval."""
        self._shift_pending = True

    def reset(self):
        self._last = None
        self._shift_pending = False

    def _shift(self, vector: np.ndarray, block: int, primal: bool = False) -> np.ndarray:
        """``vector`` (decisions, or multipliers of decisions or of constraints: interval-major blocks
        of ``block`` entries) one interval on; the new last interval a copy of the last one (for the
        primal point with the policy's ``periodic_tail_s``: its decisions but the states from one period before)."""
        blocks = vector.reshape(-1, block)
        shifted = shift_horizon(blocks)
        period_s = self.policy.periodic_tail_s
        if primal and period_s:
            period = period_s / self.dt
            source = self.N - round(period)  # the previous solution's interval one period before the new last one
            if abs(period - round(period)) < 1e-9 and 0 <= source < self.N:
                for name in self.decisions.names:
                    if name != "states":
                        sl = self.decisions.slice(name)
                        shifted[-1, sl] = blocks[source, sl]
        return shifted.ravel()

    def _planned_band(self, lower_K: np.ndarray, upper_K: np.ndarray) -> dict[str, np.ndarray]:
        """The band the plan holds: the comfort band narrowed by the scenario's back-off on each side, to its middle where it is narrower than that."""
        middle = 0.5 * (lower_K + upper_K)
        return {"comfort_lower": np.minimum(lower_K + self.back_off_K, middle), "comfort_upper": np.maximum(upper_K - self.back_off_K, middle)}

    def parameter_value(self, p: np.ndarray, name: str) -> np.ndarray:
        """Parameter field ``name`` of the vector ``p``, in its shape."""
        return self.params.view(p, name)

    def _resimulated(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        """``w`` with its states simulated from ``p``'s initial state under ``w``'s inputs (each interval's
        collocation equations solved) and its slacks the comfort band's violations by those states, so
        a shifted warm start meets the dynamics from the state actually estimated instead of the one the
        last solve predicted, and IPOPT does not spend its first iterations on that infeasibility."""
        N, dc, nx = self.N, self.degree, self.nx
        blocks = w.reshape(N, self.decisions.size).copy()
        states = self.decisions.slice("states")
        interval = [self.parameter_value(p, "disturbances").reshape(N, -1).T, self.parameter_value(p, "door_open").reshape(N, -1).T]
        if self.n_neighbours:
            interval.append(self.parameter_value(p, "neighbour_air").reshape(N, -1).T)
        if self.offset_free:
            interval.append(self.parameter_value(p, "air_heat_gain_W").reshape(N, -1).T)
        simulated = np.array(self._simulate_horizon(self.parameter_value(p, "x0") - T_REF, blocks[:, states].T, blocks.T, *interval)[1]).T
        if not np.all(np.isfinite(simulated)):
            return w
        blocks[:, states] = simulated
        air = simulated.reshape(N, dc, nx)[:, :, self.air_index] + T_REF  # (N, points, rooms)
        lower, upper = self.parameter_value(p, "comfort_lower")[:, None, :], self.parameter_value(p, "comfort_upper")[:, None, :]
        slack = np.stack([np.maximum(0.0, lower - air), np.maximum(0.0, air - upper)], axis=-1)  # (N, points, rooms, below/above)
        blocks[:, self.decisions.slice("slack")] = slack.reshape(N, -1)
        return blocks.ravel()

    # -- solve -------------------------------------------------------------------------------
    def bounds_with_inputs_fixed(self, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Decision bounds that pin every input to ``inputs`` (N, rooms, 5) (a shared supply to its
        rooms' mean): the NLP then only finds the states and slacks of that plan, i.e. its cost."""
        N = self.N
        scaled = np.asarray(inputs, float) / self.input_scales[None, :, :]
        fixed = {"inputs": scaled[:, :, self._own_columns]}
        for part in self.additions:
            fixed.update(part.fixed_decisions(self, scaled))
        lbw = self.lbw.reshape(N, self.decisions.size).copy()
        ubw = self.ubw.reshape(N, self.decisions.size).copy()
        for name, value in fixed.items():
            sl = self.decisions.slice(name)
            lbw[:, sl] = ubw[:, sl] = value.reshape(N, -1)
        return lbw.ravel(), ubw.ravel()

    def solve(self, p: np.ndarray, cold_guess: np.ndarray | None = None, bounds: tuple[np.ndarray, np.ndarray] | None = None) -> Solution:
        """Solve for the parameters ``p``: warm from the last solution when there is one (shifted when a
        step began), else from ``cold_guess``; then the policy's retry and fallback when it does not converge."""
        policy = self.policy
        warm = self._last is not None and self.physics.scenario.solver.warm_start
        lbx, ubx = bounds if bounds is not None else (self.lbw, self.ubw)
        args = {"p": p, "lbx": lbx, "ubx": ubx, "lbg": self.lbg, "ubg": self.ubg}
        dual_warm = warm and policy.warm_start_duals
        if warm:
            w0, lam_x, lam_g = self._last
            if self._shift_pending:
                block = self.decisions.size
                w0, lam_x, lam_g = self._shift(w0, block, primal=True), self._shift(lam_x, block), self._shift(lam_g, self.g_block)
                if policy.resimulate:
                    w0 = self._resimulated(w0, p)
            args["x0"] = w0
            if dual_warm:
                args.update(lam_x0=lam_x, lam_g0=lam_g)
        else:
            args["x0"] = cold_guess if cold_guess is not None else np.zeros(self.n_w)
        self._shift_pending = False
        attempts = [((dual_warm, False), args)]  # (solver, its arguments), the next tried only when one does not converge
        if dual_warm and policy.retry_mu_init is not None:
            attempts.append(((True, True), args))
        if dual_warm and policy.fallback_to_primal:
            attempts.append(((False, False), {k: v for k, v in args.items() if k not in ("lam_x0", "lam_g0")}))
        elapsed, iterations, self.last_attempts = 0.0, 0, []
        for (solver_warm, retry), attempt_args in attempts:
            res, stats, attempt_s = self._run(self.solver(solver_warm, retry=retry), attempt_args)
            elapsed += attempt_s
            iterations += int(stats.get("iter_count", -1))
            self.last_attempts.append(stats.get("return_status", "unknown"))
            if stats.get("success", False):
                break
        self.last_stats = stats
        w = np.array(res["x"]).ravel()
        finite = bool(np.all(np.isfinite(w)))
        success = bool(stats.get("success", False)) and finite
        if finite:
            self._last = (w, np.array(res["lam_x"]).ravel(), np.array(res["lam_g"]).ravel())
        return self._decode(w, p, float(res["f"]), stats.get("return_status", "unknown"), success, iterations, elapsed, warm)

    @staticmethod
    def _run(solver: ca.Function, args: dict) -> tuple[dict, dict, float]:
        started = time.perf_counter()
        res = solver(**args)
        raise_if_interrupted()  # CasADi turns Ctrl-C or SIGTERM in a solve into a failed solve: it stops the process here
        return res, solver.stats(), time.perf_counter() - started

    def physical_inputs(self, blocks: np.ndarray) -> np.ndarray:
        """(N, rooms, 5) inputs in physical units from decision blocks (N, block)."""
        scaled = np.zeros((len(blocks), self.n_rooms, len(INPUT_NAMES)))
        scaled[:, :, self._own_columns] = self.decisions.view(blocks, "inputs")
        for part in self.additions:
            for name, value in part.scaled_inputs(self, blocks).items():
                scaled[:, :, INPUT[name]] = value
        return scaled * self.input_scales[None, :, :]

    def _decode(self, w, p, objective, status, success, iterations, elapsed, warm) -> Solution:
        blocks = w.reshape(self.N, self.decisions.size)
        states = self.decisions.view(blocks, "states") + T_REF  # (N, points, nx)
        slack = self.decisions.view(blocks, "slack")
        air = states[:, :, self.air_index]
        energy = np.array(self._energy(w, p)) if np.all(np.isfinite(w)) else np.full((self.N, self.n_rooms), np.nan)
        return Solution(self.rooms, self.physical_inputs(blocks), air, states[:, -1, :], slack, energy, objective, status, success, iterations, elapsed, warm)


class ZoneProblem(CollocationProblem):
    """A room's local problem (Eq. 2-9): coupled to neighbours by parameters (their air trajectories);
    with ``admm`` the consensus term on its CCA copy (:class:`ConsensusTerm`), if the room is in a CCA circuit."""

    def __init__(self, physics: BuildingPhysics, room_id: str, *, coupled: bool = True, admm: bool = True):
        self.room_id = room_id
        self.neighbours = physics.scenario.neighbours_of(room_id) if coupled else []
        additions = (ConsensusTerm(),) if admm and physics.scenario.circuit_of(room_id) is not None else ()
        super().__init__(physics, physics.zone_model(room_id, coupled=coupled), [room_id], physics.scenario.solver.zone, additions)
