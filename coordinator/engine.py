"""The distributed MPC step (paper, Algorithm 1) without a bus and without a solver: one engine for
the live coordinator (``coordinator.process``), the in-process run (``closed_loop.ZoneStrategy``,
which also runs decentralized MPC with it: one iteration, no ADMM) and the reconstruction of a run
from its record (``dmpc.records.reconstruct``).

One MPC step::

    begun = engine.begin_step(step, participants)  # horizon shifted; the z and duals iteration 1 starts from
    for k in range(1, engine.max_iterations + 1):
        answers = {zone: ZoneAnswer(...)}           # the zones that answered iteration k, however obtained
        update = engine.iterate(k, answers)         # Eq. 10, 11, 12, 13, 1, per-circuit maxima, stop rule, rows
        if update.status != "continue":
            break
    report = engine.finish({zone: ZonePlanned(...)})  # plans -> StepReport: CCA averaged per circuit, fallback rooms

The engine holds the ADMM state across steps: a :class:`~.admm.ConsensusState` per circuit, each
zone's last accepted room-air trajectory, the step's participants and the zones still in its
consensus (``active``: a participant that misses an iteration is out for the rest of the step). The
callers wait (bus, deadlines, departed zones), solve, publish and time; a change of the ADMM step
itself (adaptive rho, asynchronous updates) is made here and in ``coordinator.admm`` only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..messages import CoordinatorIteration, PlantMeasurement, ZoneCca, ZonePlan, ZoneTemperature
from ..model.physics import HEAT_CATEGORIES, INPUT_NAMES, BuildingPhysics, air_node
from ..plant.simulator import StepOutcome
from ..scenarios.schema import Scenario
from .admm import ConsensusState, ResidualScale, RhoBalancing, nash_residuals
from ..model.horizon import shift_horizon

ITERATION_COLUMNS = [
    "step",
    "iteration",
    "zone",
    "solve_s",
    "ipopt_iterations",
    "status",
    "success",
    "primal_residual",
    "nash_residual",
    "dual_residual",
    "converged",
    "iteration_wall_s",
]
"""The columns of iterations.csv, one row per zone and iteration. ``iteration_wall_s``: from the step
start (or the previous iteration's update) until the last local CCA copy of the iteration arrived;
minus the slowest zone's solve it is the framework's overhead. Only a run over the bus times its
iterations: an in-process run's table has the other columns (:data:`IN_PROCESS_ITERATION_COLUMNS`)."""
IN_PROCESS_ITERATION_COLUMNS = [c for c in ITERATION_COLUMNS if c != "iteration_wall_s"]

NO_RESIDUALS = (float("nan"), float("nan"), float("nan"))


@dataclass
class StepReport:
    """What a controller decided for one MPC step (before the plant ran)."""

    inputs: np.ndarray  # (rooms, 5) applied inputs
    cca_local: dict[str, float] = field(default_factory=dict)  # room -> its first-interval CCA copy
    cca_global: dict[str, float] = field(default_factory=dict)  # circuit -> applied mass flow
    predicted_air_K: dict[str, float] = field(default_factory=dict)
    heat_gain_W: dict[str, float] = field(default_factory=dict)  # room -> its controller's estimated unmeasured heat gain on the air, W
    fallback: set[str] = field(default_factory=set)
    iterations: int = 1
    primal_residual: float = float("nan")
    dual_residual: float = float("nan")
    nash_residual: float = float("nan")
    iteration_rows: list[dict] = field(default_factory=list)
    events: list[StepEvent] = field(default_factory=list)  # the zones' solver failures of the step
    computation_s: float = 0.0


@dataclass(frozen=True)
class ZoneAnswer:
    """A zone's answer to one iteration: its local copy of its circuit's CCA flow (N,) kg/s, its
    room-air trajectory (N, collocation points) K (None when it did not arrive) and how its solve went."""

    cca: np.ndarray
    trajectory: np.ndarray | None
    solve_s: float
    ipopt_iterations: int
    status: str
    success: bool
    heat_gain_W: float | None = None  # the zone's estimated unmeasured heat gain on its air (offset-free estimation), W

    @classmethod
    def from_messages(cls, cca: ZoneCca, temperature: ZoneTemperature | None = None) -> ZoneAnswer:
        """From a ZoneCca and, if it arrived, the ZoneTemperature of the same iteration."""
        trajectory = None if temperature is None else np.asarray(temperature.trajectory_K, float)
        gain = None if temperature is None else temperature.heat_gain_W
        return cls(np.asarray(cca.mass_flow_kg_s, float), trajectory, cca.solve_time_s, cca.solver_iterations, cca.solver_status, cca.solver_success, gain)


@dataclass(frozen=True)
class ZonePlanned:
    """A zone's plan for the step: its first-interval inputs (5, INPUT_NAMES order) and CCA copy.
    ``fallback``: the zone's own fallback plan (in process: its solve failed), applied all the same."""

    inputs: np.ndarray
    cca_local: float
    fallback: bool = False

    @classmethod
    def from_message(cls, plan: ZonePlan) -> ZonePlanned:
        """From a ZonePlan."""
        return cls(np.array([float(plan.inputs[name][0]) for name in INPUT_NAMES]), float(plan.inputs["cca_mass_flow_kg_s"][0]))


@dataclass(frozen=True)
class StepEvent:
    """``solver_failure`` (with the solver's status) or ``zone_degraded`` of one zone in one iteration."""

    event: str
    zone: str
    iteration: int
    status: str | None = None

    @property
    def details(self) -> dict:
        return {} if self.status is None else {"status": self.status}


@dataclass(frozen=True)
class StepBegin:
    """What iteration 1 of a step starts from: the global CCA per circuit and each participant's dual."""

    step: int
    participants: list[str]
    z: dict[str, np.ndarray]
    duals: dict[str, np.ndarray]


@dataclass
class IterationUpdate:
    """The coordinator's update after one iteration, what it decides on and what it publishes."""

    step: int
    iteration: int
    status: str  # "continue", "converged" or "cap_reached"
    z: dict[str, np.ndarray]  # circuit -> global CCA (Eq. 10)
    duals: dict[str, np.ndarray]  # answered zone -> its dual (Eq. 11)
    primal_max: float  # kg/s, Eq. 12, the largest over the circuits' zones
    dual_max: float  # kg/s, Eq. 13, the largest over the circuits
    nash_max: float  # K, Eq. 1; inf while a zone has no trajectory to compare with
    per_zone: dict[str, tuple[float, float, float]]  # zone -> (primal, Nash, dual) residual
    answered: list[str]  # the zones in the consensus from now on
    dropped: list[str]  # in it before this iteration, no answer to it (timed out or departed)
    missing: list[str]  # participants out of the consensus
    rows: list[dict]  # iterations.csv rows of this iteration
    events: list[StepEvent]

    @property
    def next_iteration(self) -> int:
        return self.iteration + 1 if self.status == "continue" else self.iteration

    @property
    def nash_published(self) -> float | None:
        """The Nash residual as published: None for an infinite one."""
        return self.nash_max if np.isfinite(self.nash_max) else None


def iteration_row(
    step: int, iteration: int, zone: str, answer: ZoneAnswer, residuals: tuple[float, float, float], converged: bool, wall_s: float | None = None
) -> dict:
    """One row of iterations.csv (:data:`ITERATION_COLUMNS`); no ``iteration_wall_s`` without ``wall_s``."""
    primal, nash, dual = residuals
    row = {
        "step": step,
        "iteration": iteration,
        "zone": zone,
        "solve_s": answer.solve_s,
        "ipopt_iterations": answer.ipopt_iterations,
        "status": answer.status,
        "success": answer.success,
        "primal_residual": primal,
        "nash_residual": nash,
        "dual_residual": dual,
        "converged": converged,
    }
    if wall_s is not None:
        row["iteration_wall_s"] = wall_s
    return row


class StepEngine:
    """The ADMM state across MPC steps and the step's iterations; ``admm=False``: decentralized MPC
    (one iteration, no consensus update, no residuals)."""

    def __init__(self, scenario: Scenario, admm: bool = True):
        self.scenario, self.admm = scenario, admm
        adm = scenario.admm
        self.max_iterations = adm.max_iterations if admm else 1
        band_K = scenario.comfort.occupied_upper_K - scenario.comfort.occupied_lower_K
        self.nash_threshold_K = adm.nash_threshold if adm.nash_threshold_of_band is None else adm.nash_threshold_of_band * band_K  # rooms in no circuit
        balancing = RhoBalancing(adm.rho_factor, adm.rho_balance, adm.rho / adm.rho_range, adm.rho * adm.rho_range) if adm.adaptive_rho else None
        scaled = any(t is not None for t in (adm.primal_threshold_of_range, adm.dual_threshold_of_range, adm.nash_threshold_of_band))
        self.consensus = {
            c.id: ConsensusState(
                scenario.horizon_steps,
                adm.rho,
                c.section_flow_max_kg_s,
                adm.primal_threshold,
                adm.dual_threshold,
                adm.nash_threshold,
                ResidualScale(c.mass_flow_max_kg_s, band_K, adm.primal_threshold_of_range, adm.dual_threshold_of_range, adm.nash_threshold_of_band)
                if scaled
                else None,
                balancing,
            )
            for c in scenario.cca_circuits
        }
        self.trajectories: dict[str, np.ndarray] = {}  # zone -> its last accepted (N, collocation points) room air
        self.previous: dict[str, np.ndarray] = {}  # zone -> the trajectory its next Nash residual compares with
        self.step = 0
        self.participants: list[str] = []
        self.active: list[str] = []
        self.report = StepReport(inputs=np.zeros((len(scenario.rooms), len(INPUT_NAMES))))

    def in_consensus(self, zone: str) -> bool:
        """Whether the zone's CCA copy takes part in a consensus: it is in a CCA circuit."""
        return self.scenario.circuit_of(zone) is not None

    def dual_of(self, zone: str) -> np.ndarray:
        """The zone's dual; zeros for a zone in no circuit (it has no consensus to be in)."""
        circuit = self.scenario.circuit_of(zone)
        return np.zeros(self.scenario.horizon_steps) if circuit is None else self.consensus[circuit.id].dual_of(zone)

    def targets(self, zone: str) -> tuple[np.ndarray, np.ndarray]:
        """The global CCA of the zone's circuit and the zone's dual, for its next solve (not to be changed);
        zeros for a zone in no circuit."""
        circuit = self.scenario.circuit_of(zone)
        return (np.zeros(self.scenario.horizon_steps) if circuit is None else self.consensus[circuit.id].z), self.dual_of(zone)

    def rho_of(self, zone: str) -> float:
        """The penalty of the zone's circuit for its next solve ([admm] rho unless it adapts)."""
        circuit = self.scenario.circuit_of(zone)
        return self.scenario.admm.rho if circuit is None else self.consensus[circuit.id].rho

    @property
    def rho_published(self) -> dict[str, float] | None:
        """Circuit -> rho, as the coordinator sends it to the zones; None while rho does not adapt (the zones use [admm] rho)."""
        return {c: s.rho for c, s in self.consensus.items()} if self.scenario.admm.adaptive_rho else None

    def begin_step(self, step: int, participants: list[str]) -> StepBegin:
        """A new MPC step with these zones: z, duals and trajectories move on one interval (from step 1 on).
        A step no coordinator ran (the plant applied it alone) is one without participants."""
        if step > 0:
            for consensus in self.consensus.values():
                consensus.shift()
        self.step, self.participants, self.active = step, list(participants), list(participants)
        self.previous = {z: shift_horizon(t) for z, t in self.trajectories.items()}
        self.report = StepReport(inputs=np.zeros((len(self.scenario.rooms), len(INPUT_NAMES))))
        duals = {z: self.dual_of(z).copy() for z in self.participants if self.in_consensus(z)}
        return StepBegin(step, list(participants), {c: s.z.copy() for c, s in self.consensus.items()}, duals)

    def iterate(self, k: int, answers: dict[str, ZoneAnswer], wall_s: float | None = None, recorded: CoordinatorIteration | None = None) -> IterationUpdate:
        """Iteration ``k`` from the answers of the zones still in the consensus (others are ignored):
        per circuit Eq. 10 and 11 and the residuals, their maxima, the stop rule, the rows and events.
        ``wall_s`` goes into the rows (a run over the bus). ``recorded``, a CoordinatorIteration from a
        record: the update is the one the coordinator published (its global CCA, duals, status and
        residual maxima); the per-zone residuals are computed against it."""
        answered = [z for z in self.active if z in answers]
        dropped = sorted(set(self.active) - set(answered))
        self.active = answered
        trajectories = {z: answers[z].trajectory for z in answered if answers[z].trajectory is not None}
        self.report.heat_gain_W.update({z: answers[z].heat_gain_W for z in answered if answers[z].heat_gain_W is not None})
        converged = bool(answered)
        primal_max = dual_max = nash_max = 0.0
        per_zone: dict[str, tuple[float, float, float]] = {}
        if self.admm:
            for circuit in self.scenario.cca_circuits:
                members = [z for z in answered if z in circuit.rooms]
                if not members:
                    continue
                copies = {z: answers[z].cca for z in members}
                now = {z: trajectories[z][:, -1] for z in members if z in trajectories}
                before = {z: self.previous[z][:, -1] for z in members if z in self.previous}
                consensus = self.consensus[circuit.id]
                if recorded is None:
                    result = consensus.iterate(copies, now, before)
                else:
                    sent_rho = getattr(recorded, "rho", None)  # a record from before rho was sent has none
                    rho = None if sent_rho is None else sent_rho.get(circuit.id)
                    result = consensus.adopt(copies, recorded.global_cca_kg_s[circuit.id], {z: recorded.duals[z] for z in members}, now, before, rho)
                converged &= result.converged
                primal_max, dual_max, nash_max = max(primal_max, result.primal_max), max(dual_max, result.dual), max(nash_max, result.nash_max)
                per_zone.update({z: result.residuals.of(z) for z in members})
            # rooms in no circuit (every room, in a building without CCA): no consensus, only the Nash exchange (Eq. 1)
            free = [z for z in answered if not self.in_consensus(z)]
            if free:
                now = {z: trajectories[z][:, -1] for z in free if z in trajectories}
                nash = nash_residuals(now, {z: self.previous[z][:, -1] for z in free if z in self.previous})
                converged &= max(nash.values(), default=0.0) < self.nash_threshold_K
                nash_max = max(nash_max, *nash.values()) if nash else nash_max
                per_zone.update({z: (float("nan"), nash[z], float("nan")) for z in nash})
        if recorded is None:
            status = "converged" if converged else ("cap_reached" if k == self.max_iterations or not answered else "continue")
        else:
            for circuit_id, z in recorded.global_cca_kg_s.items():
                self.consensus[circuit_id].z = np.asarray(z, float)
            status = recorded.status
            primal_max, dual_max = recorded.primal_residual_kg_s, recorded.dual_residual_kg_s
            nash_max = recorded.nash_residual_K if recorded.nash_residual_K is not None else float("inf")
        rows = [iteration_row(self.step, k, z, answers[z], per_zone.get(z, NO_RESIDUALS), status == "converged", wall_s) for z in answered]
        events = []
        for z in answered:
            if not answers[z].success:
                events.append(StepEvent("solver_failure", z, k, answers[z].status))
                if answers[z].status.startswith("degraded"):
                    events.append(StepEvent("zone_degraded", z, k))
        report = self.report
        report.iteration_rows += rows
        report.events += events
        report.iterations = k
        if self.admm:
            report.primal_residual, report.dual_residual, report.nash_residual = primal_max, dual_max, nash_max
        self.previous.update(trajectories)
        return IterationUpdate(
            self.step,
            k,
            status,
            {c: s.z.copy() for c, s in self.consensus.items()},
            {z: self.dual_of(z).copy() for z in answered if self.in_consensus(z)},
            primal_max,
            dual_max,
            nash_max,
            per_zone,
            answered,
            dropped,
            sorted(set(self.participants) - set(answered)),
            rows,
            events,
        )

    def finish(self, plans: dict[str, ZonePlanned]) -> StepReport:
        """The step's report from the plans of the zones in the consensus (a room without one runs the
        fallback controller): first-interval inputs, local copies, predicted air and, per circuit,
        the mean of its rooms' local copies within its bounds (Algorithm 1, step 10): with the ADMM, what
        its pump can deliver to every section; without (decentralized), the section's bound alone, the
        zones knowing nothing of one another's draw, and the plant's pump delivers what it can."""
        self.trajectories.update({z: self.previous[z] for z in self.active if z in self.previous})
        report = self.report
        for r, rid in enumerate(self.scenario.room_ids):
            plan = plans.get(rid) if rid in self.active else None
            if plan is None:
                report.fallback.add(rid)
                continue
            report.inputs[r] = plan.inputs
            report.cca_local[rid] = float(plan.cca_local)
            t = self.trajectories.get(rid)
            report.predicted_air_K[rid] = float(t[0, -1]) if t is not None else np.nan
            if plan.fallback:
                report.fallback.add(rid)
        for circuit in self.scenario.cca_circuits:
            local = [report.cca_local[r] for r in circuit.rooms if r in report.cca_local]
            if local:
                bound = circuit.section_flow_max_kg_s if self.admm else circuit.mass_flow_max_kg_s
                report.cca_global[circuit.id] = float(np.clip(np.mean(local), 0.0, bound))
        return report


def outcome_from_measurement(physics: BuildingPhysics, measurement: PlantMeasurement, previous_state: np.ndarray) -> tuple[StepOutcome, np.ndarray, set[str]]:
    """What the plant reported for a step, as the in-process loop sees it: the outcome (building
    state, heat per room and category, discomfort), the inputs actually applied (rooms, 5) and the
    rooms that ran the fallback controller. ``previous_state`` fills nodes no room reported."""
    dt = physics.scenario.sampling_s
    n_rooms = len(physics.room_ids)
    heat = np.zeros((n_rooms, len(HEAT_CATEGORIES)))
    discomfort = np.zeros(n_rooms)
    applied = np.zeros((n_rooms, len(INPUT_NAMES)))
    state = np.array(previous_state, float)
    names = [n.name for n in physics.building_nodes]
    fallback = set()
    for r, rid in enumerate(physics.room_ids):
        room = measurement.rooms[rid]
        heat[r] = [room.heat_flows_W.get(c, np.nan) * dt for c in HEAT_CATEGORIES]  # an FMU plant may not report every category
        discomfort[r] = room.kpi_increments["discomfort_Kh"]
        if room.state_K is None:  # a plant without node states (an FMU): its air temperature alone
            state[names.index(air_node(rid))] = room.air_temperature_K
        else:
            for node, value in zip(physics.zone_nodes(rid), room.state_K):
                state[names.index(node.name)] = value
        applied[r] = [room.applied_inputs[name] for name in INPUT_NAMES]
        if room.kpi_increments.get("fallback", 0.0) > 0.5:
            fallback.add(rid)
    return StepOutcome(state=state, heat_J=heat, discomfort_Kh=discomfort, stored_J=float("nan")), applied, fallback
