"""The zone agent: one room's controller on the bus, a state machine driven by its inbox.

It registers with the coordinator, then for every MPC step it takes part in: waits for its forecast
and the building's signals of the step before (``plant/signals``: what is measured, never the
plant's states), brings its state estimate up to the step's start (``agents.estimator``), solves
its local problem (``agents.zone``: neighbours' air trajectories and the ADMM terms as parameters),
publishes its air trajectory (neighbours subscribe to it directly; in the cooperative thermal coupling
with its cost's gradients to its neighbours' air) and its local CCA copy, and
reacts to the coordinator's iteration status: solve again, or publish its plan.

When its coordinator dies the zone waits for another (``faults.coordinator_wait_s``): a coordinator
resumed with ``--resume`` shows a new liveliness token, the zone registers with it again and
answers its steps; a step the old one left unfinished is solved again. The process that carries
agents, one or several on one session, is ``agents.host``.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import zenoh

from ..messages import (
    ANY,
    BusKeys,
    CoordinatorIteration,
    CostGradients,
    MessageRejected,
    PlantForecast,
    PlantHistoryRequest,
    PlantSignals,
    RegisterReply,
    RegisterRequest,
    RunControl,
    StepStart,
    ZoneCca,
    ZonePlan,
    ZoneTemperature,
    decode,
    encode,
)
from ..messages.roles import zone_role
from ..model.physics import INPUT_NAMES, BuildingPhysics, air_node
from ..bus import publication
from ..runtime import Inbox, InboxLoop, Liveliness, scenario_hash
from ..scenarios.schema import Scenario
from .forecast import ForecastWindow
from ..run_control import ControlGate, authentic, run_key_from_env
from .zone import ZoneController

log = logging.getLogger("dmpc.zone")

NEIGHBOUR_HISTORY = 16
"""Trajectories kept per neighbour: enough to pick the one of the previous iteration."""

NEIGHBOUR_GRACE_S = 2.0
"""How long a zone waits, after the coordinator says "continue", for a neighbour's trajectory of
the iteration just ended before it goes on with the latest one it has."""

REREGISTER_TIMEOUT_S = 30.0
"""How long a zone tries to register with a coordinator that replaced its own."""

INPUTS_GRACE_S = 2.0
"""How long after a step's start a zone waits for that step's forecast and previous signals
before it says which is missing and asks the plant for the signals (a message lost on the way
would otherwise leave it idle until the iteration deadline)."""

SIGNALS_QUERY_TIMEOUT_S = 5.0
"""How long a zone asks the plant for the signals of steps it missed (``plant/signals_history``)."""


class HostStopping:
    """Put into an agent's inbox by its zone host (:func:`main_host`), which is ending: the agent ends."""


class ZoneAgent(InboxLoop):
    """One zone's controller on the bus. Its publishers are declared here (after its solvers are
    built) and undeclared by :meth:`close`, or at the end of a ``with`` block."""

    def __init__(self, scenario: Scenario, zone_id: str, session: zenoh.Session, keys: BusKeys, incarnation: str, inbox: Inbox, strategy: str = "distributed"):
        self.scenario, self.zone_id, self.session, self.keys, self.incarnation, self.inbox = scenario, zone_id, session, keys, incarnation, inbox
        self.role = zone_role(keys, zone_id, scenario.neighbours_of(zone_id), incarnation)
        physics = BuildingPhysics(scenario)
        # decentralized: the same agent, step and messages, on the problem that ignores the coupling
        # (its neighbours' trajectories and the ADMM terms are then not parameters of its solve)
        self.controller = ZoneController(physics, zone_id, strategy)
        self.controller.problem.build_solvers()
        circuit = scenario.circuit_of(zone_id)
        self.circuit = None if circuit is None else circuit.id  # None: no CCA, no consensus; the zone still reports its solve in a ZoneCca
        self.N, self.degree = scenario.horizon_steps, scenario.collocation_points
        self.step_start: StepStart | None = None
        self.forecasts: dict[int, PlantForecast] = {}
        self.signals: dict[int, PlantSignals] = {}  # the building's signals the estimator has not folded in yet, and the last it has
        self.estimator = self.controller.estimator
        self.catch_up_steps = scenario.estimator.catch_up_steps
        self.coordinator_update: CoordinatorIteration | None = None
        self.neighbour_trajectories: dict[str, list[ZoneTemperature]] = {}  # the latest few per neighbour
        self.neighbour_incarnations: dict[str, set[str]] = {}  # every incarnation of a neighbour seen alive
        self.coordinators: set[str] = set()
        self.seen_coordinator = False
        self.coordinator_lost_at: float | None = None
        self.finished = False
        self.z = np.zeros(self.N)
        self.dual = np.zeros(self.N)
        self.rho = scenario.admm.rho  # the coordinator's, when it adapts rho
        self.solved: tuple[str, int] | None = None  # (coordinator incarnation, step) last solved
        self.registered_with: str | None = None  # the coordinator incarnation that accepted this zone
        self.reregister = False  # a new coordinator replaced the one registered with
        self.wait_for_coordinator_s = scenario.faults.coordinator_wait_s
        self.step_start_received = 0.0
        self.inputs_chased: tuple[str, int] | None = None  # the step whose missing inputs were chased
        self.control = ControlGate(zone_id, keys.prefix, inbox.counter, log, run_key_from_env())
        self.publishers = {}  # kind -> publisher: zone_temperature, zone_cca, zone_plan
        for key in self.role.publishes:
            kind = keys.parse(key).kind
            self.publishers[kind] = self.own(session.declare_publisher(key, **publication(kind)))

    # -- inbox -------------------------------------------------------------------------------
    def absorb(self, item) -> None:
        """Fold one inbox item into what the agent knows."""
        if isinstance(item, Liveliness):
            if item.kind == "zone_alive" and item.alive:
                self.neighbour_incarnations.setdefault(item.zone_id, set()).add(item.incarnation)
            elif item.kind == "coordinator_alive":
                (self.coordinators.add if item.alive else self.coordinators.discard)(item.incarnation)
                self.seen_coordinator |= item.alive
                if (
                    item.alive
                    and self.registered_with is not None
                    and item.incarnation != self.registered_with
                    and self.registered_with not in self.coordinators
                ):
                    self.reregister = True
                if self.coordinators:
                    if self.coordinator_lost_at is not None:
                        log.info("%s: coordinator back after %.1f s", self.zone_id, time.monotonic() - self.coordinator_lost_at)
                    self.coordinator_lost_at = None
                elif self.seen_coordinator and self.coordinator_lost_at is None:
                    log.warning("%s: coordinator gone (or this zone's link is down); waiting %.0f s for it", self.zone_id, self.wait_for_coordinator_s)
                    self.coordinator_lost_at = time.monotonic()
        elif isinstance(item, RunControl):
            # obeyed from the coordinator this zone registered with (before registering: one alive)
            self.finished |= self.control.obeys(self.keys.run_control(), item, {self.registered_with} if self.registered_with else self.coordinators)
        elif isinstance(item, HostStopping):
            log.info("%s: stopped by its zone host", self.zone_id)
            self.finished = True
        elif isinstance(item, StepStart):
            if self.control.obeys(self.keys.step_start(), item, self.followed()):
                self.step_start = item
                self.step_start_received = time.monotonic()
        elif isinstance(item, PlantForecast):
            if item.zone_id == self.zone_id and self.control.takes(self.keys.plant_forecast(self.zone_id), item):  # with a run key, only the plant's
                self.forecasts = {s: f for s, f in self.forecasts.items() if s >= item.step - 1}
                self.forecasts[item.step] = item
        elif isinstance(item, PlantSignals):
            if self.zone_id in item.rooms and self.control.takes(self.keys.plant_signals(), item):  # with a run key, only the plant's
                self.signals[item.step] = item
                self._forget_signals()
        elif isinstance(item, CoordinatorIteration):
            if not self.control.obeys(self.keys.coordinator_iteration(), item, self.followed()) or item.incarnation != self.registered_with:
                return
            self.coordinator_update = item
            if self.circuit in item.global_cca_kg_s and len(item.global_cca_kg_s[self.circuit]) == self.N:
                self.z = np.asarray(item.global_cca_kg_s[self.circuit], float)
            if self.zone_id in item.duals and len(item.duals[self.zone_id]) == self.N:
                self.dual = np.asarray(item.duals[self.zone_id], float)
            self.rho = self.rho_from(item.rho)
        elif isinstance(item, ZoneTemperature):
            key = self.keys.zone_temperature(item.zone_id)
            if item.incarnation not in self.neighbour_incarnations.get(item.zone_id, set()):
                # a neighbour's agent declares its token before it registers: a trajectory from an
                # incarnation never seen alive is a stranger's
                self.inbox.counter.reject(key, MessageRejected("unknown_sender", f"{item.zone_id}/{item.incarnation} never seen alive"))
                return
            if item.zone_id in self.controller.neighbours and item.trajectory_K.shape == (self.N, self.degree):
                gradients = item.cost_gradients.to_neighbours_per_K if item.cost_gradients is not None else None
                gradient = (gradients or {}).get(self.zone_id)
                if gradient is not None and gradient.shape != (self.N, self.degree):
                    self.inbox.counter.reject(key, MessageRejected("wrong_shape", f"cost_gradients[{self.zone_id}]: shape {gradient.shape}"))
                    return
                history = self.neighbour_trajectories.setdefault(item.zone_id, [])
                history.append(item)
                del history[:-NEIGHBOUR_HISTORY]

    def followed(self) -> set[str]:
        """The coordinator incarnations whose steps and iterations this zone takes: the one it registered
        with and any alive (a coordinator resumed in its place announces its step before this zone has
        registered with it again)."""
        return self.coordinators | {self.registered_with} - {None}

    def tend(self) -> float | None:
        """A coordinator gone for ``coordinator_wait_s`` ends the zone; until then, wake when it will."""
        if self.coordinator_lost_at is None:
            return None
        if time.monotonic() - self.coordinator_lost_at >= self.wait_for_coordinator_s:
            log.warning("%s: coordinator gone for %.0f s, stopping", self.zone_id, self.wait_for_coordinator_s)
            self.finished = True
            return None
        return self.coordinator_lost_at + self.wait_for_coordinator_s

    # -- one MPC step ------------------------------------------------------------------------
    def _step_ready(self) -> bool:
        s = self._awaited_step()
        return s is not None and s.step in self.forecasts and (s.step == 0 or (s.step - 1) in self.signals)

    def neighbour_trajectory(self, neighbour: str, step: int, iteration: int) -> ZoneTemperature | None:
        """Jacobi: the neighbour's latest trajectory from before (step, iteration), so a fast
        neighbour's answer to this very iteration is never mixed in."""
        earlier = [m for m in self.neighbour_trajectories.get(neighbour, []) if (m.step, m.iteration) < (step, iteration)]
        return max(earlier, key=lambda m: (m.step, m.iteration), default=None)

    def neighbour_air(self, step: int, iteration: int) -> np.ndarray | None:
        """The neighbour air of this zone's solve (``ZoneController.neighbour_air``): each neighbour's
        latest trajectory from before (step, iteration); a neighbour never heard of, or without an
        agent in this step, held at its measured air temperature (as the in-process run does)."""
        participants = self.step_start.participants if self.step_start else []
        latest = {}
        for nb in self.controller.neighbours:
            msg = self.neighbour_trajectory(nb, step, iteration)
            if msg is not None and nb in participants:
                latest[nb] = (msg.step, msg.trajectory_K)
        return self.controller.neighbour_air(step, latest, lambda nb: self.measured_air(nb, step))

    def neighbour_gradients(self, step: int, iteration: int) -> dict[str, tuple[int, np.ndarray]]:
        """Cooperative: each neighbour's gradient of its optimal objective with respect to this zone's
        air, from the same message as its trajectory (:meth:`neighbour_air`)."""
        participants = self.step_start.participants if self.step_start else []
        published = {}
        for nb in self.controller.neighbours:
            msg = self.neighbour_trajectory(nb, step, iteration)
            if msg is not None and nb in participants:
                published[nb] = (msg.step, msg.cost_gradients.to_neighbours_per_K if msg.cost_gradients is not None else None)
        return self.controller.gradients_on_own_air(published)

    def measured_air(self, room_id: str, step: int) -> float:
        """A room's air temperature at the start of ``step``: measured, or the scenario's initial one."""
        signals = self.signals.get(step - 1)
        if signals is not None and room_id in signals.rooms:
            return float(signals.rooms[room_id].measured["air_temperature_K"])
        return float(self.scenario.room(room_id).initial_temperature_K)

    # -- the state estimate ------------------------------------------------------------------
    def _forget_signals(self) -> None:
        """Keep the signals the estimator has yet to fold in and the last it folded in (its neighbours'
        air at the step's start), at most the last ``catch_up_steps + 1``."""
        if self.signals:
            keep_from = max(self.estimator.step if self.estimator.step is not None else -1, max(self.signals) - self.catch_up_steps)
            self.signals = {s: m for s, m in self.signals.items() if s >= keep_from}

    def estimate_to(self, step: int) -> np.ndarray:
        """The zone's state at the start of ``step``: its estimator brought up to date with the signals
        of every step before it (before step 0: the scenario's initial state). A zone further behind
        than ``catch_up_steps`` (one that joins late or restarts) starts its estimator anew from the
        signals of that many steps back and runs it forward through them. Signals it has not got (a
        late join, a lost message) it asks the plant for (``plant/signals_history``); a step the
        plant cannot serve either is skipped, and the estimator starts anew from the next one."""
        started = time.perf_counter()
        estimator = self.estimator
        last = step - 1
        done = estimator.step if estimator.step is not None else -1
        if last > done:
            first = done + 1
            if last - done > self.catch_up_steps:
                first = last - self.catch_up_steps
                estimator.forget()
            missing = [s for s in range(first, step) if s not in self.signals]
            if missing:
                fetched = fetch_signals(self.session, self.keys, self.zone_id, self.incarnation, missing[0], self.inbox, self.control)
                self.signals.update({s: m for s, m in fetched.items() if s < step})
            for s in range(first, step):
                if s in self.signals:
                    estimator.observe(s, self.signals[s].rooms)
            self._forget_signals()
        log.debug("%s: state at the start of step %d estimated in %.2f ms", self.zone_id, step, 1e3 * (time.perf_counter() - started))
        return estimator.estimate

    def run_step(self) -> None:
        start = self.step_start
        step = start.step
        self.solved = (start.incarnation, step)
        zone_state = self.estimate_to(step)
        window = ForecastWindow.from_forecast(self.scenario, self.zone_id, self.forecasts[step])
        self.own_air = float(zone_state[self.controller.state_names.index(air_node(self.zone_id))])
        self.controller.begin_step()
        # iteration 1 starts from the coordinator's values: after a resume or a rejoin they are not
        # the ones this zone last heard
        self.z = self._horizon_vector(start.global_cca_kg_s.get(self.circuit))
        self.dual = self._horizon_vector(start.duals.get(self.zone_id))
        self.rho = self.rho_from(start.rho)
        iteration = 1
        while True:
            gradients = self.neighbour_gradients(step, iteration) if self.controller.cooperative else None
            neighbour_air = self.neighbour_air(step, iteration)
            outcome = self.controller.solve(step, zone_state, window, neighbour_air, self.z, self.dual, self.rho, neighbour_gradients=gradients)
            status = outcome.reported_status
            if outcome.failed:
                log.warning("%s: solve failed (%s) at step %d iteration %d: sending the previous plan, shifted", self.zone_id, outcome.status, step, iteration)
            common = dict(sender=self.zone_id, incarnation=self.incarnation, step=step, iteration=iteration, zone_id=self.zone_id)
            self.publishers["zone_temperature"].put(
                encode(
                    ZoneTemperature(
                        **common,
                        initial_K=self.own_air,
                        trajectory_K=np.ascontiguousarray(outcome.air_trajectory, float),
                        initial_state_K=np.ascontiguousarray(zone_state, float),
                        heat_gain_W=self.controller.heat_gain_W,
                        cost_gradients=None
                        if outcome.neighbour_cost_gradient is None
                        else CostGradients(to_neighbours_per_K=outcome.cost_gradient, on_own_air_per_K=outcome.neighbour_cost_gradient),
                    )
                )
            )
            self.publishers["zone_cca"].put(
                encode(
                    ZoneCca(
                        **common,
                        circuit_id=self.circuit,
                        mass_flow_kg_s=np.ascontiguousarray(outcome.cca_local, float),
                        objective=float(outcome.solution.objective) if outcome.solution else 0.0,
                        solve_time_s=float(outcome.solve_s),
                        solver_status=status[:500],
                        solver_success=not outcome.failed,
                        solver_iterations=max(int(outcome.ipopt_iterations), 0),
                    )
                )
            )
            answered = self.wait_until(lambda: self._iteration_answered(start, iteration) or self._step_moved_on(start))
            if not answered or self._step_moved_on(start):
                return
            update = self.coordinator_update
            if update.status == "continue":
                self.wait_until(lambda: self._neighbours_caught_up(step, iteration, update.missing_zones), NEIGHBOUR_GRACE_S)
                iteration = update.next_iteration
                continue
            self.publishers["zone_plan"].put(
                encode(
                    ZonePlan(
                        **{**common, "iteration": update.iteration},
                        inputs={name: np.ascontiguousarray(outcome.inputs[:, i], float) for i, name in enumerate(INPUT_NAMES)},
                    )
                )
            )
            return

    def rho_from(self, rho: dict[str, float] | None) -> float:
        """The penalty of this zone's circuit as the coordinator sent it; the scenario's without one."""
        return float(rho[self.circuit]) if rho is not None and self.circuit in rho else self.scenario.admm.rho

    def _horizon_vector(self, values: np.ndarray | None) -> np.ndarray:
        return np.asarray(values, float).copy() if values is not None and len(values) == self.N else np.zeros(self.N)

    def _iteration_answered(self, start: StepStart, iteration: int) -> bool:
        u = self.coordinator_update
        return u is not None and u.incarnation == start.incarnation and u.step == start.step and u.iteration >= iteration

    def _step_moved_on(self, start: StepStart) -> bool:
        """A later step began, or another coordinator took over: this step's answer will not come."""
        current = self.step_start
        return self.reregister or (current is not None and (current.step > start.step or current.incarnation != start.incarnation))

    def _neighbours_caught_up(self, step: int, iteration: int, missing: list[str]) -> bool:
        for nb in self.controller.neighbours:
            if nb in missing or (self.step_start and nb not in self.step_start.participants):
                continue
            history = self.neighbour_trajectories.get(nb, [])
            if not history or (history[-1].step, history[-1].iteration) < (step, iteration):
                return False
        return True

    def run(self) -> None:
        while not self.finished:
            if self.reregister:
                self.register_again()
            elif self.wait_until(lambda: self._step_ready() or self.reregister, self._inputs_grace_left()):
                if not self.reregister:
                    self.run_step()
            elif not self.finished:
                self.chase_missing_inputs()

    def _awaited_step(self) -> StepStart | None:
        """The step this zone is to solve next and has not solved, if one has started."""
        s = self.step_start
        if s is None or s.incarnation != self.registered_with or self.zone_id not in s.participants:
            return None
        if self.solved is not None and self.solved[0] == s.incarnation and s.step <= self.solved[1]:
            return None
        return s

    def _inputs_grace_left(self) -> float | None:
        """Until the awaited step's inputs are overdue (None: nothing awaited, or chased already)."""
        s = self._awaited_step()
        if s is None or self.inputs_chased == (s.incarnation, s.step):
            return None
        return max(self.step_start_received + INPUTS_GRACE_S - time.monotonic(), 0.0)

    def chase_missing_inputs(self) -> None:
        """A step started INPUTS_GRACE_S ago and its inputs are not all here: say which, and ask the
        plant for the signals it missed (once per step)."""
        s = self._awaited_step()
        if s is None:
            return
        self.inputs_chased = (s.incarnation, s.step)
        missing = [] if s.step in self.forecasts else [f"forecast of step {s.step}"]
        if s.step > 0 and (s.step - 1) not in self.signals:
            missing.append(f"signals of step {s.step - 1}")
        log.warning("%s: step %d started %.1f s ago without its %s", self.zone_id, s.step, INPUTS_GRACE_S, " and ".join(missing) or "inputs")
        if s.step > 0 and (s.step - 1) not in self.signals:
            fetched = fetch_signals(self.session, self.keys, self.zone_id, self.incarnation, s.step - 1, self.inbox, self.control)
            if s.step - 1 in fetched:
                self.absorb(fetched[s.step - 1])
                log.warning("%s: got the signals of step %d from the plant", self.zone_id, s.step - 1)

    def register_again(self) -> None:
        """A coordinator replaced the one this zone registered with (``dmpc coordinator --resume``)."""
        self.reregister = False
        try:
            reply = register(self.session, self.keys, self.scenario, self.zone_id, self.incarnation, REREGISTER_TIMEOUT_S)
        except TimeoutError:
            log.warning("%s: the new coordinator did not answer the registration; waiting for another", self.zone_id)
            return
        if not reply.accepted:
            log.error("%s: the new coordinator refused this zone: %s", self.zone_id, reply.reason)
            self.finished = True
            return
        log.info("%s: registered with coordinator %s", self.zone_id, reply.incarnation)
        self.registered_with = reply.incarnation


def fetch_signals(
    session: zenoh.Session, keys: BusKeys, zone_id: str, incarnation: str, since_step: int, inbox: Inbox, control: ControlGate | None = None
) -> dict[int, PlantSignals]:
    """Step -> the building's signals, for every step from ``since_step`` the plant still serves
    (``plant/signals_history``); an unusable reply, or one ``control`` refuses (without the run's tag), is counted as rejected."""
    request = encode(PlantHistoryRequest(sender=zone_id, incarnation=incarnation, step=since_step, iteration=0))
    found: dict[int, PlantSignals] = {}
    # every reply has the same key: the default consolidation would keep only one of them
    for reply in session.get(keys.plant_signals_history(), payload=request, timeout=SIGNALS_QUERY_TIMEOUT_S, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            continue
        try:
            signals = decode(reply.ok.payload.to_bytes(), expected_kind="plant_signals")
        except MessageRejected as exc:
            inbox.counter.reject(keys.plant_signals_history(), exc)
            continue
        if control is not None and not control.takes(keys.plant_signals_history(), signals):
            continue
        if signals.step >= since_step and zone_id in signals.rooms:
            found[signals.step] = signals
    return found


def wait_for_plant(session: zenoh.Session, keys: BusKeys, timeout_s: float) -> None:
    """Before registering: see the plant's liveliness token. On a peer network the token arrives over
    this zone's own link to the plant, so once it is seen the plant can reach this zone's
    subscribers; registering earlier could lose the first step's forecast."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if list(session.liveliness().get(keys.plant_alive(ANY), timeout=2.0)):
            return
        time.sleep(0.5)  # start-up only, before registration
    raise TimeoutError(f"no plant seen under {keys.prefix} within {timeout_s:.0f} s")


def register(
    session: zenoh.Session, keys: BusKeys, scenario: Scenario, zone_id: str, incarnation: str, timeout_s: float, strategy: str = "distributed"
) -> RegisterReply:
    """Ask the coordinator to take part; retried until ``timeout_s`` (the coordinator may not be up yet).
    With a run key, an answer without its tag is a stranger's (one that would stop this zone with a
    refusal, or have it follow another coordinator): logged once and passed over."""
    run_key, passed_over = run_key_from_env(), 0
    request = encode(
        RegisterRequest(
            sender=zone_id,
            incarnation=incarnation,
            step=0,
            iteration=0,
            zone_id=zone_id,
            scenario_name=scenario.name,
            scenario_hash=scenario_hash(scenario),
            strategy=strategy,
        )
    )
    deadline = time.monotonic() + timeout_s
    while (left_s := deadline - time.monotonic()) > 0:
        # One request waits as long as the deadline allows: a coordinator that is there answers it,
        # however loaded, and a request asked again after a short timeout only adds to its queue.
        # No coordinator yet: get() returns at once with no reply, and the request is asked again.
        # every reply has the same key: the default consolidation would keep one of them, maybe a stranger's
        for reply in session.get(keys.coordinator_register(), payload=request, timeout=max(left_s, 1.0), consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                answer = decode(reply.ok.payload.to_bytes(), expected_kind="register_reply")
                if authentic(run_key, keys.prefix, answer):
                    return answer
                passed_over += 1
                if passed_over == 1:
                    log.warning("%s: passed over a registration answer from %s/%s without this run's key", zone_id, answer.sender, answer.incarnation)
        time.sleep(0.5)  # registration only, before the run: the coordinator is not there yet
    raise TimeoutError(f"no coordinator answered on {keys.coordinator_register()} within {timeout_s:.0f} s")
