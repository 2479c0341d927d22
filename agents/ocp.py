"""The optimal control problems of the paper (Eq. 2-9), direct collocation, CasADi + IPOPT.

One builder serves every MPC strategy: a zone's problem (its room and the walls it shares, the
neighbours' air temperature trajectories and the ADMM terms as parameters), the decentralized
variant (same, coupling ignored, no ADMM terms), and the centralized problem (the coupled building,
one shared CCA mass flow per circuit: ``coordinator/centralized.py``, since no agent solves it).
Each is built once as an ``nlpsol`` with parameters and
re-solved with new parameters, warm-started from the previous primal-dual point (between MPC steps
shifted by one interval, its states then simulated from the new initial state).

Layout: the decision vector is interval-major, each block holding the Radau collocation states
(deviations from T_REF, K), the scaled inputs and two comfort slacks (below, above the band) per room
at every collocation point; constraints are interval-major too, so a warm start shifts by whole blocks.

The comfort penalty is exact in the sense of the KPI: the band is imposed at every collocation
point, and the slacks are integrated over the interval with the Radau quadrature weights, so the
linear term (``costs.discomfort_linear_weight``, per K h) prices the same time integral of
max(0, lower - T) + max(0, T - upper) that the plant's discomfort KPI measures; the quadratic term
(``costs.discomfort_weight``, per K2 per interval) keeps large violations dear.

Over 400 lines because the collocation builder and the zone problem share one decision layout, and
splitting them would put the layout's index arithmetic in two places.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from ..model.physics import DISTURBANCE, DISTURBANCE_NAMES, HEAT, HEAT_CATEGORIES, INPUT, INPUT_NAMES, BuildingPhysics, Model, NamedIndex, air_node
from ..scenarios.schema import ARTIFICIAL_LIGHT_MAX_LUX

if TYPE_CHECKING:  # zone processes never load pvlib/pandas: forecasts come over the bus
    from ..plant.signals import Disturbances

T_REF = 293.15  # K: states enter the NLP as deviations from this
LIGHT_SCALE_LUX = 500.0
LIGHT_MAX_LUX = ARTIFICIAL_LIGHT_MAX_LUX
SLAT_SCALE_DEG = 90.0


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


DERIVATIVE_FUNCTIONS = (("grad_f", "nlp_grad_f"), ("jac_g", "nlp_jac_g"), ("hess_lag", "nlp_hess_l"))
"""(nlpsol option, the function it replaces): the objective's gradient, the constraints' Jacobian and
the exact Hessian of the Lagrangian, which every solver of one problem shares (see
:meth:`CollocationProblem.solver`)."""


WARM_MU_INIT = 1e-7
"""IPOPT's initial barrier parameter for a warm-started solve. Below ``tol`` (1e-6), so a warm start
near the optimum ends without a barrier reduction: at 1e-6 each solve spent its last two iterations
on the reduction to 1e-7 (replayed half days, iterations per solve: six_rooms zones 9.18 -> 6.32
distributed and 10.26 -> 7.58 decentralized, corridor_offices 6.26 -> 1.77, a generated 12-room
office 8.03 -> 2.96 and 8.49 -> 4.13, the centralized six_rooms 13.09 -> 10.66; 1e-8 was worse,
9.18 -> 7.09). The few warm starts that converge slowly at it try again at the former 1e-6
(``ZoneProblem.dual_warm_max_iter``, ``ZoneProblem.dual_warm_retry``)."""


def ipopt_options(tol: float, max_iter: int, warm: bool, mumps_pivtol: float, mumps_scaling: bool = True) -> dict:
    opts = {
        # no "nlp_grad": CasADi builds it (f, g and the Lagrangian's gradient in x and in p) only to
        # fill in lam_p, the parameters' multipliers, which nothing reads. For a zone it is the
        # largest SX function of all (218k instructions): 11 MB and 0.3 s of build per solver, and
        # an evaluation after every solve. x, lam_x, lam_g and f are IPOPT's and unchanged.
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
    if warm:
        opts.update(
            {
                "ipopt.warm_start_init_point": "yes",
                "ipopt.mu_init": WARM_MU_INIT,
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


class CollocationProblem:
    """The NLP of one controller (a zone, or the whole building). See the module docstring."""

    warm_start_duals = True
    """Re-solve from the previous primal-dual point with IPOPT's warm-start options; when False,
    only the primal point is reused. (The centralized problem's shifted multipliers once cost more
    iterations than a plain start from the shifted primal: the copied last interval left the lights
    off where the new one needs them, and IPOPT, started at a small barrier parameter, went into
    restoration; ``periodic_tail_s`` and ``dual_warm_fallback`` are the cure.)"""
    periodic_tail_s: float | None = None
    """When set (a period of the schedules, s: a day), the interval a shift brings in at the end of
    the horizon starts from the inputs and slacks the previous solution planned one period before
    it (the same time of day: the same occupancy, set-points and comfort band), not from a copy of
    the last interval's, whose lights and slacks suit the time of day the horizon ended at before;
    its states and every multiplier still come from the copy. Used when the horizon holds at least
    one whole period."""
    resimulate_warm_start = True
    """A shifted warm start's states are simulated from the new initial state under its inputs (see
    :meth:`_resimulated`); the multipliers stay the shifted ones."""
    dual_warm_retry: dict | None = None
    """IPOPT options (on top of the warm solver's) for a second primal-dual warm-started attempt at a
    step whose first one did not converge within its ``max_iter`` (see :meth:`solver_options`)."""
    dual_warm_fallback = False
    """When the primal-dual warm-started attempts do not converge, solve the step again from the
    shifted primal point alone: the last solve's result is the step's, and the solves' iterations
    and times add up."""
    dual_warm_max_iter: int | None = None
    """When set, the iterations the primal-dual warm-started solve gets (at most the scenario's
    ``max_iter``) before the step tries again: a warm start that has not converged by then rarely
    does, and the fallback from the primal point converges in far fewer iterations."""

    mumps_scaling = True
    """Whether MUMPS scales (and permutes for) the KKT matrix before each factorization (its defaults).
    The zones' problems do without (see ``ZoneProblem.mumps_scaling``); the centralized one does not."""

    def __init__(self, physics: BuildingPhysics, model: Model, rooms: list[str], *, shared_cca: bool, admm: bool):
        sc = physics.scenario
        self.physics, self.model, self.rooms = physics, model, rooms
        self.shared_cca, self.admm = shared_cca, admm
        self.N, self.degree, self.dt = sc.horizon_steps, sc.collocation_points, sc.sampling_s
        self.nx = len(model.nodes)
        self.n_rooms = len(rooms)
        self.n_doors = int(model.doors.numel())
        self.n_neighbours = int(model.neighbour_air.numel()) if model.neighbour_air is not None else 0
        self.circuits = [c for c in sc.cca_circuits if any(r in c.rooms for r in rooms)] if shared_cca else []
        self.air_index = [model.index(air_node(r)) for r in rooms]
        self.decision = NamedIndex(tuple(n for n in INPUT_NAMES if not (shared_cca and n == "cca_mass_flow_kg_s")))
        """A room's own input decisions, in the order of its block (the shared CCA flows follow the rooms')."""
        self._build()
        self._solvers: dict[tuple[bool, bool], ca.Function] = {}
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._shift_pending = False
        self.last_stats: dict = {}
        """The IPOPT statistics of the last solve (``nlpsol.stats()``: iterations, t_wall_* timings)."""
        self.last_attempts: list[str] = []
        """The IPOPT return status of each solve the last step took (two when a warm start fell back)."""

    # -- construction ------------------------------------------------------------------------
    def _input_scales(self) -> np.ndarray:
        scales = []
        for r in self.rooms:
            room = self.physics.scenario.room(r)
            circuit = self.physics.scenario.circuit_of(r)
            scale = {
                "convector_mass_flow_kg_s": room.convector.mass_flow_max_kg_s,
                "cca_mass_flow_kg_s": circuit.mass_flow_max_kg_s,
                "blind_position": 1.0,
                "slat_angle_deg": SLAT_SCALE_DEG,
                "artificial_illuminance_lux": LIGHT_SCALE_LUX,
            }
            scales.append([scale[name] for name in INPUT_NAMES])
        return np.array(scales)

    def _build(self):
        sc = self.physics.scenario
        N, dc, nx, nr = self.N, self.degree, self.nx, self.n_rooms
        tau, C, B = radau_coefficients(dc)
        self.tau = tau
        f = self.model.function()
        nu_room = len(INPUT)
        per_room_inputs = len(self.decision)
        self.n_udec = nr * per_room_inputs + len(self.circuits)
        self.n_slack = 2 * nr * dc  # (point, room, below/above)
        self.block = dc * nx + self.n_udec + self.n_slack
        self.g_block = dc * nx + (2 * dc + 2) * nr
        scales = self._input_scales()
        self.input_scales = scales
        nd = len(DISTURBANCE)

        x0 = ca.SX.sym("x0", nx)
        D = ca.SX.sym("disturbances", nr * nd, N)
        doors = ca.SX.sym("door_open", self.n_doors, N)
        lower = ca.SX.sym("comfort_lower", nr, N)
        upper = ca.SX.sym("comfort_upper", nr, N)
        eset = ca.SX.sym("illuminance_setpoint", nr, N)
        named = {"x0": x0, "disturbances": D, "door_open": doors, "comfort_lower": lower, "comfort_upper": upper, "illuminance_setpoint": eset}
        nb = None
        if self.n_neighbours:
            nb = named["neighbour_air"] = ca.SX.sym("neighbour_air", self.n_neighbours * dc, N)
        if self.admm:
            z = named["cca_global"] = ca.SX.sym("cca_global", N)
            lam = named["cca_dual"] = ca.SX.sym("cca_dual", N)
            rho = named["rho"] = ca.SX.sym("rho")
        params = list(named.values())
        self.n_params = sum(int(p.numel()) for p in params)
        offsets = np.cumsum([0] + [int(p.numel()) for p in params])
        self._param_layout = {name: (int(offset), symbol.shape) for (name, symbol), offset in zip(named.items(), offsets)}
        """Parameter name -> (its offset in the parameter vector, the shape it is the column-major vector of)."""

        costs = sc.costs
        weights = np.zeros(len(HEAT_CATEGORIES))
        weights[HEAT.convector] = costs.convector_weight
        weights[HEAT.cca] = costs.cca_weight
        weights[HEAT.light] = costs.light_weight

        def room_inputs(Ud):
            """Each room's inputs (INPUT_NAMES order, physical units) from an interval's scaled decisions."""
            rows = []
            for r, rid in enumerate(self.rooms):
                scaled = [Ud[r * per_room_inputs + i] for i in range(per_room_inputs)]
                if self.shared_cca:
                    circuit_pos = next(i for i, c in enumerate(self.circuits) if rid in c.rooms)
                    scaled.insert(INPUT.cca_mass_flow_kg_s, Ud[nr * per_room_inputs + circuit_pos])
                rows.append(ca.vertcat(*[scaled[i] * scales[r, i] for i in range(nu_room)]))
            return rows

        def collocation(x_first, Xc, u_k, D_k, doors_k, nb_k):
            """One interval's collocation equations (one nx-vector per point) and its rooms' weighted energy, kWh."""
            X = [x_first] + [Xc[:, j] for j in range(dc)]
            residuals, energy_k = [], ca.SX.zeros(nr)
            for j in range(1, dc + 1):
                args = [X[j] + T_REF, u_k, D_k, doors_k]
                if nb_k is not None:
                    args.append(nb_k[(j - 1) * self.n_neighbours : j * self.n_neighbours])
                xdot, heat = f(*args)
                slope = sum(C[r, j] * X[r] for r in range(dc + 1))
                residuals.append(self.dt * xdot - slope)
                heat = ca.reshape(heat, len(HEAT_CATEGORIES), nr)
                energy_k += B[j] * ca.mtimes(heat.T, weights) * (self.dt / 3.6e6)
            return residuals, energy_k

        w, lbw, ubw, g, lbg, ubg = [], [], [], [], [], []
        objective = 0
        energy_terms = []
        x_start = x0 - T_REF
        for k in range(N):
            Xc = ca.SX.sym(f"X_{k}", nx, dc)
            Ud = ca.SX.sym(f"U_{k}", self.n_udec)
            S = ca.SX.sym(f"S_{k}", self.n_slack)
            w += [ca.vec(Xc), Ud, S]
            lbw += [-60.0] * (nx * dc)
            ubw += [60.0] * (nx * dc)
            u_rows = room_inputs(Ud)
            for rid in self.rooms:
                upper_scaled = {
                    "convector_mass_flow_kg_s": 1.0,
                    "cca_mass_flow_kg_s": 1.0,
                    "blind_position": sc.blinds.position_max,
                    "slat_angle_deg": sc.blinds.slat_angle_max_deg / SLAT_SCALE_DEG,
                    "artificial_illuminance_lux": LIGHT_MAX_LUX / LIGHT_SCALE_LUX,
                }
                if not self.physics.has_window(rid):
                    upper_scaled["blind_position"] = upper_scaled["slat_angle_deg"] = 0.0  # no window, no blinds: nothing they could change, so fixed at 0
                ub_room = [upper_scaled[name] for name in self.decision]
                lbw += [0.0] * per_room_inputs
                ubw += ub_room
            if self.shared_cca:
                lbw += [0.0] * len(self.circuits)
                ubw += [1.0] * len(self.circuits)
            lbw += [0.0] * self.n_slack
            ubw += [ca.inf] * self.n_slack
            dynamics, energy_k = collocation(x_start, Xc, ca.vertcat(*u_rows), D[:, k], doors[:, k], nb[:, k] if nb is not None else None)
            g += dynamics
            lbg += [0.0] * (nx * dc)
            ubg += [0.0] * (nx * dc)
            x_end = Xc[:, dc - 1]
            for r in range(nr):
                discomfort_cost = 0
                for j in range(dc):
                    t_air = Xc[self.air_index[r], j] + T_REF
                    below, above = S[2 * (j * nr + r)], S[2 * (j * nr + r) + 1]
                    g.append(t_air + below - lower[r, k])
                    g.append(upper[r, k] + above - t_air)
                    lbg += [0.0, 0.0]
                    ubg += [ca.inf, ca.inf]
                    # B[j + 1]: the quadrature weight of point j; B sums to 1 over the interval
                    discomfort_cost += B[j + 1] * (
                        costs.discomfort_weight * (below**2 + above**2) + costs.discomfort_linear_weight * (self.dt / 3600.0) * (below + above)
                    )
                light = u_rows[r][INPUT.artificial_illuminance_lux]
                daylight = self.physics.daylight_illuminance(
                    self.rooms[r], u_rows[r][INPUT.blind_position], u_rows[r][INPUT.slat_angle_deg], D[r * nd + DISTURBANCE.facade_irradiance_W_m2, k]
                )
                g.append((daylight + light - eset[r, k]) / LIGHT_SCALE_LUX)
                # artificial light serves the set-point, never more: lamps are not heaters
                g.append((light - eset[r, k]) / LIGHT_SCALE_LUX)
                lbg += [0.0, -ca.inf]
                ubg += [ca.inf, 0.0]
                objective += energy_k[r] + discomfort_cost
            if self.admm:
                deviation = u_rows[0][INPUT.cca_mass_flow_kg_s] - z[k]
                objective += lam[k] * deviation + 0.5 * rho * deviation**2
            energy_terms.append(energy_k)
            x_start = x_end

        # the warm start's states: one interval's collocation equations solved for its states, from its
        # first state, decisions and parameters (Newton; the model is nearly linear in the states), then
        # chained over the horizon
        first, states, decisions = ca.SX.sym("x_first", nx), ca.SX.sym("X", nx, dc), ca.SX.sym("U", self.n_udec)
        D_k, doors_k = ca.SX.sym("disturbances", nr * nd), ca.SX.sym("door_open", self.n_doors)
        nb_k = ca.SX.sym("neighbour_air", self.n_neighbours * dc) if nb is not None else None
        interval_params = [D_k, doors_k] + ([nb_k] if nb_k is not None else [])
        dynamics, _ = collocation(first, states, ca.vertcat(*room_inputs(decisions)), D_k, doors_k, nb_k)
        interval = ca.Function("interval_dynamics", [ca.vec(states), first, decisions, *interval_params], [ca.vertcat(*dynamics)])
        solve_interval = ca.rootfinder("interval_states", "newton", interval, {"abstol": 1e-10, "max_iter": 10, "error_on_fail": False})
        guess, start = ca.MX.sym("X_guess", nx * dc), ca.MX.sym("x_first", nx)
        rest = [ca.MX.sym(solve_interval.name_in(i), solve_interval.sparsity_in(i)) for i in range(2, solve_interval.n_in())]
        solved = solve_interval(guess, start, *rest)
        step = ca.Function("interval_simulation", [start, guess, *rest], [solved[(dc - 1) * nx :], solved])
        self._simulate_horizon = step.mapaccum("horizon_simulation", N)

        self.lbw, self.ubw = np.array(lbw, float), np.array(ubw, float)
        self.lbg, self.ubg = np.array(lbg, float), np.array(ubg, float)
        self._nlp = {"x": ca.vertcat(*w), "p": ca.vertcat(*[ca.vec(p) for p in params]), "f": objective, "g": ca.vertcat(*g)}
        self._energy = ca.Function("energy", [self._nlp["x"], self._nlp["p"]], [ca.horzcat(*energy_terms).T])
        self.n_w = int(self._nlp["x"].numel())
        self.n_g = int(self._nlp["g"].numel())

    def build_solvers(self) -> None:
        """Build every solver this problem will use (cold, and warm with multipliers when enabled).
        A process calls this before it joins a run: each build takes about a second (several under
        load), which inside an ADMM iteration would count against its deadline."""
        self.solver(False)
        if self.physics.scenario.solver.warm_start and self.warm_start_duals:
            self.solver(True)
            if self.dual_warm_retry:
                self.solver(True, retry=True)

    def solver(self, warm: bool, retry: bool = False) -> ca.Function:
        """The IPOPT solver (``retry``: with ``dual_warm_retry``'s options), built on first use and kept for the life of the problem."""
        key = (warm, retry)
        if key not in self._solvers:
            opts = self.solver_options(warm)
            if retry:
                opts = {**opts, **(self.dual_warm_retry or {})}
            if self._solvers:
                # One NLP, so one set of derivative functions: the first solver's serve the others,
                # which differ only in IPOPT's options (warm start, barrier). Each would otherwise
                # build its own, identical ones: for a zone 400k SX instructions, 20 MB and 0.5 s.
                built = next(iter(self._solvers.values()))
                opts.update({option: built.get_function(name) for option, name in DERIVATIVE_FUNCTIONS})
            self._solvers[key] = ca.nlpsol(f"mpc_{'_'.join(self.rooms)}", "ipopt", self._nlp, opts)
        return self._solvers[key]

    def solver_options(self, warm: bool) -> dict:
        """The nlpsol options of the cold (``warm=False``) or the primal-dual warm-started solver."""
        sc = self.physics.scenario
        max_iter = min(sc.solver.max_iter, self.dual_warm_max_iter) if warm and self.dual_warm_max_iter else sc.solver.max_iter
        return ipopt_options(sc.solver.tol, max_iter, warm, sc.solver.mumps_pivtol, self.mumps_scaling)

    # -- parameters and guesses --------------------------------------------------------------
    def parameters(self, x0, window: Disturbances, neighbour_air=None, cca_global=None, cca_dual=None, rho=0.0) -> np.ndarray:
        N = self.N
        idx = [window.room_ids.index(r) for r in self.rooms]
        coupling_ids = self._coupling_ids()
        parts = [np.asarray(x0, float)]
        rows = {
            "outdoor_temperature_K": np.broadcast_to(window.outdoor_temperature_K[:N], (len(idx), N)),
            "facade_irradiance_W_m2": window.facade_irradiance_W_m2[idx, :N],
            "occupants": window.occupants[idx, :N],
        }
        dist = np.stack([rows[name] for name in DISTURBANCE_NAMES], axis=2)  # (rooms, N, len(DISTURBANCE))
        parts.append(dist.transpose(1, 0, 2).ravel())
        doors = window.door_open[coupling_ids, :N].T if coupling_ids else np.zeros((N, 1))
        parts.append(np.ascontiguousarray(doors).ravel())
        for arr in (window.comfort_lower_K, window.comfort_upper_K, window.illuminance_setpoint_lux):
            parts.append(np.ascontiguousarray(arr[idx, :N].T).ravel())
        if self.n_neighbours:
            parts.append(np.asarray(neighbour_air, float).reshape(N, self.degree, self.n_neighbours).ravel())
        if self.admm:
            parts += [np.asarray(cca_global, float).ravel(), np.asarray(cca_dual, float).ravel(), np.array([rho], float)]
        p = np.concatenate(parts)
        if p.size != self.n_params:
            raise ValueError(f"parameter vector has {p.size} entries, the problem expects {self.n_params}")
        return p

    def _coupling_ids(self) -> list[int]:
        sc = self.physics.scenario
        if len(self.rooms) == len(sc.rooms):
            return list(range(len(sc.couplings)))
        return sc.couplings_of(self.rooms[0])

    def cold_guess(self, x0, window: Disturbances) -> np.ndarray:
        block = np.zeros((self.N, self.block))
        dev = np.asarray(x0, float) - T_REF
        block[:, : self.degree * self.nx] = np.tile(dev, self.degree)
        u0 = np.zeros(self.n_udec)
        per_room, own = len(self.decision), self.decision
        for r in range(self.n_rooms):
            u0[r * per_room + own.convector_mass_flow_kg_s] = 0.2
            if "cca_mass_flow_kg_s" in own:
                u0[r * per_room + own.cca_mass_flow_kg_s] = 0.2
            u0[r * per_room + own.artificial_illuminance_lux] = 1.0
        if self.shared_cca:
            u0[self.n_rooms * per_room :] = 0.2
        block[:, self.degree * self.nx : self.degree * self.nx + self.n_udec] = u0
        return block.ravel()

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
        primal point, see ``periodic_tail_s``: the inputs and slacks of one period before)."""
        blocks = vector.reshape(-1, block)
        shifted = np.vstack([blocks[1:], blocks[-1:]])
        if primal and self.periodic_tail_s:
            period = self.periodic_tail_s / self.dt
            source = self.N - round(period)  # the previous solution's interval one period before the new last one
            if abs(period - round(period)) < 1e-9 and 0 <= source < self.N:
                states = self.degree * self.nx  # a block opens with its collocation states
                shifted[-1, states:] = blocks[source, states:]
        return shifted.ravel()

    def _parameter(self, p: np.ndarray, name: str) -> np.ndarray:
        """One parameter of the vector ``p``, in its symbol's shape (a (rows, N) matrix: a column per interval)."""
        offset, (rows, cols) = self._param_layout[name]
        return p[offset : offset + rows * cols].reshape(cols, rows).T

    def _resimulated(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        """``w`` with its states simulated from ``p``'s initial state under ``w``'s inputs (each interval's
        collocation equations solved) and its slacks the comfort band's violations by those states, so
        a shifted warm start satisfies the dynamics from the state actually measured: the shift alone
        leaves the first interval starting from the state the last solve predicted (in decentralized
        MPC, which ignores the coupling, 0.2-0.4 K from the estimate) and the copied last interval
        off its own dynamics (0.2-0.6 K), and IPOPT spends its first iterations on that infeasibility."""
        N, dc, nx = self.N, self.degree, self.nx
        states = dc * nx
        blocks = w.reshape(N, self.block).copy()
        args = [self._parameter(p, "x0").ravel() - T_REF, blocks[:, :states].T, blocks[:, states : states + self.n_udec].T]
        args += [self._parameter(p, name) for name in ("disturbances", "door_open", "neighbour_air") if name in self._param_layout]
        simulated = np.array(self._simulate_horizon(*args)[1]).T
        if not np.all(np.isfinite(simulated)):
            return w
        blocks[:, :states] = simulated
        air = simulated.reshape(N, dc, nx)[:, :, self.air_index] + T_REF  # (N, points, rooms)
        lower, upper = self._parameter(p, "comfort_lower").T[:, None, :], self._parameter(p, "comfort_upper").T[:, None, :]
        blocks[:, states + self.n_udec :] = np.stack([np.maximum(0.0, lower - air), np.maximum(0.0, air - upper)], axis=-1).reshape(N, -1)
        return blocks.ravel()

    # -- solve -------------------------------------------------------------------------------
    def bounds_with_inputs_fixed(self, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Decision bounds that pin every input to ``inputs`` (N, rooms, 5) (the shared CCA to the
        rooms' mean): the NLP then only finds the states and slacks of that plan, i.e. its cost."""
        N, dc, nx, nr = self.N, self.degree, self.nx, self.n_rooms
        per_room = len(self.decision)
        scaled = np.asarray(inputs, float) / self.input_scales[None, :, :]
        fixed = np.zeros((N, self.n_udec))
        for r in range(nr):
            fixed[:, r * per_room : (r + 1) * per_room] = np.delete(scaled[:, r, :], INPUT.cca_mass_flow_kg_s, axis=1) if self.shared_cca else scaled[:, r, :]
        for c, circuit in enumerate(self.circuits):
            members = [self.rooms.index(room) for room in circuit.rooms if room in self.rooms]
            fixed[:, nr * per_room + c] = scaled[:, members, INPUT.cca_mass_flow_kg_s].mean(axis=1)
        lbw = self.lbw.reshape(N, self.block).copy()
        ubw = self.ubw.reshape(N, self.block).copy()
        lbw[:, dc * nx : dc * nx + self.n_udec] = fixed
        ubw[:, dc * nx : dc * nx + self.n_udec] = fixed
        return lbw.ravel(), ubw.ravel()

    def solve(self, p: np.ndarray, cold_guess: np.ndarray | None = None, bounds: tuple[np.ndarray, np.ndarray] | None = None) -> Solution:
        warm = self._last is not None and self.physics.scenario.solver.warm_start
        lbx, ubx = bounds if bounds is not None else (self.lbw, self.ubw)
        args = {"p": p, "lbx": lbx, "ubx": ubx, "lbg": self.lbg, "ubg": self.ubg}
        dual_warm = warm and self.warm_start_duals
        if warm:
            w0, lam_x, lam_g = self._last
            if self._shift_pending:
                w0, lam_x, lam_g = self._shift(w0, self.block, primal=True), self._shift(lam_x, self.block), self._shift(lam_g, self.g_block)
                if self.resimulate_warm_start:
                    w0 = self._resimulated(w0, p)
            args["x0"] = w0
            if dual_warm:
                args.update(lam_x0=lam_x, lam_g0=lam_g)
        else:
            args["x0"] = cold_guess if cold_guess is not None else np.zeros(self.n_w)
        self._shift_pending = False
        attempts = [((dual_warm, False), args)]  # (solver, its arguments), the next tried only when one does not converge
        if dual_warm and self.dual_warm_retry:
            attempts.append(((True, True), args))
        if dual_warm and self.dual_warm_fallback:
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
        return res, solver.stats(), time.perf_counter() - started

    def _decode(self, w, p, objective, status, success, iterations, elapsed, warm) -> Solution:
        N, dc, nx, nr = self.N, self.degree, self.nx, self.n_rooms
        blocks = w.reshape(N, self.block)
        Xc = blocks[:, : dc * nx].reshape(N, dc, nx) + T_REF
        Ud = blocks[:, dc * nx : dc * nx + self.n_udec]
        S = blocks[:, dc * nx + self.n_udec :].reshape(N, dc, nr, 2)
        inputs = np.zeros((N, nr, len(INPUT_NAMES)))
        per_room = len(self.decision)
        for r, rid in enumerate(self.rooms):
            cols = Ud[:, r * per_room : (r + 1) * per_room]
            if self.shared_cca:
                circuit_pos = next(i for i, c in enumerate(self.circuits) if rid in c.rooms)
                cols = np.insert(cols, INPUT.cca_mass_flow_kg_s, Ud[:, nr * per_room + circuit_pos], axis=1)
            inputs[:, r, :] = cols * self.input_scales[r]
        air = Xc[:, :, self.air_index]
        energy = np.array(self._energy(w, p)) if np.all(np.isfinite(w)) else np.full((N, nr), np.nan)
        return Solution(self.rooms, inputs, air, Xc[:, -1, :], S, energy, objective, status, success, iterations, elapsed, warm)


class ZoneProblem(CollocationProblem):
    """A room's local problem (Eq. 2-9): coupled to neighbours by parameters; ADMM terms optional."""

    dual_warm_fallback = True
    dual_warm_max_iter = 40
    """Warm-started zone solves at ``WARM_MU_INIT`` mostly take 1-30 iterations (replayed half days:
    six_rooms, 1 of 294 distributed and none of 282 decentralized solves over 30); a few take far
    longer at that barrier parameter (2 of 312 decentralized solves of a generated 12-room office
    over 50, one of them not converged in 100). So the warm start gets 40, then ``dual_warm_retry``."""
    dual_warm_retry = {"ipopt.max_iter": 100, "ipopt.mu_init": 1e-6}
    """The second attempt: the same primal-dual point at the former initial barrier parameter (the
    12-room office's two solves converged in it, with the first attempt cut at 30 or at 50). Before
    these, warm starts that ran on to IPOPT's cap (500, about a minute for a corridor of the
    generated offices, the ADMM iteration waiting for it) were solved in 40-49 from a fresh start; so
    after 100 here the step is solved again from the shifted primal point alone
    (``dual_warm_fallback``)."""
    mumps_scaling = False
    """MUMPS's scaling costs a zone more than it gains: without it the same iterations (to the digit of
    the objective) took 8.75 against 11.94 ms each (six_rooms, decentralized, replayed half day),
    4.38 against 5.79 (corridor_offices); the centralized problem's took longer without (1.40 against
    1.17 s a solve), so it keeps it."""

    def __init__(self, physics: BuildingPhysics, room_id: str, *, coupled: bool = True, admm: bool = True):
        self.room_id = room_id
        self.neighbours = physics.scenario.neighbours_of(room_id) if coupled else []
        super().__init__(physics, physics.zone_model(room_id, coupled=coupled), [room_id], shared_cca=False, admm=admm)
