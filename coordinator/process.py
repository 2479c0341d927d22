"""The coordinator process: membership, the ADMM iterations of every MPC step, the plant trigger and
the run directory.

Per step (paper, Algorithm 1): announce the step and its participants; per iteration, gather the
zones' local CCA copies (and their air trajectories, for the Nash residual), compute the global CCA
(Eq. 10), the duals (Eq. 11) and the residuals (Eq. 1, 12, 13), publish them with the status; when
converged or at K, gather the plans, trigger the plant and wait for its measurement. A zone that
misses an iteration's deadline, or whose liveliness token goes away, is left out for the rest of
the step and its room runs the fallback controller; zones are admitted at step boundaries only.
The step loop and the run log are the in-process run's (``coordinator.loop``); the step's
mathematics is the engine's (``coordinator.engine``).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import zenoh

from ..messages import (
    AdmmSettings,
    BusKeys,
    COORDINATOR_SENDER,
    CoordinatorIteration,
    MessageRejected,
    PlantMeasurement,
    PlantSignals,
    PlantTrigger,
    RegisterReply,
    RunControl,
    StepStart,
    ZoneCca,
    ZonePlan,
    ZoneTemperature,
    check_length,
    check_shape,
    decode,
    encode,
    new_incarnation,
)
from ..output.kpis import compute_kpis, metered_energy_kpis
from ..model.physics import INPUT_NAMES, BuildingPhysics
from ..plant.simulator import StepOutcome
from ..plant.disturbances import disturbances_for
from ..bus import open_session, publication
from ..errors import PlantLost
from ..runtime import Inbox, InboxLoop, Liveliness, MemberExit, RunAborted, run_prefix, scenario_hash
from ..run_control import ControlGate, authentic, signed
from ..scenarios.schema import Scenario
from .engine import ITERATION_COLUMNS, StepEngine, StepReport, ZoneAnswer, ZonePlanned, outcome_from_measurement
from .loop import RunLog, run_steps
from .strategies import BUILDING_STRATEGIES
from ..output.rundir import EventLog, write_run_dir

if TYPE_CHECKING:  # a coordinator that is not resumed never loads the reconstruction
    from ..records.reconstruct import Reconstruction

log = logging.getLogger("dmpc.coordinator")

MASS_FLOW_TOLERANCE = 1e-6  # kg/s: IPOPT's bound tolerance
WAITING_LOG_S = 10.0  # s: how often a coordinator waiting for its members says who is missing
PHYSICAL_TEMPERATURE_K = (250.0, 340.0)  # a room-air temperature outside this is a broken sender


@dataclass
class Settings:
    iteration_timeout_s: float = 120.0
    plant_timeout_s: float = 120.0  # s a live plant may take to answer a trigger (without a live plant: the scenario's faults.plant_wait_s)
    startup_timeout_s: float = 180.0
    strategy: str = "distributed"  # or "decentralized": one solve per zone and step, no Nash exchange, no ADMM; or a BUILDING_STRATEGIES one, decided here
    run_key: str | None = None  # dmpc run's key: its coordinator-only messages carry the tag the children check (dmpc.run_control)
    excitation_seed: int = 0  # strategy "excite" (dmpc excite on a foreign plant): the seed of its pseudo-random steps


@dataclass
class Membership:
    """Registered zones and their live incarnations; the queryable's thread and the main thread share it."""

    registered: dict[str, str] = field(default_factory=dict)  # zone -> incarnation that registered
    alive: dict[str, set[str]] = field(default_factory=dict)  # zone -> live incarnations
    lock: threading.Lock = field(default_factory=threading.Lock)

    def live_zones(self) -> set[str]:
        with self.lock:
            return {z for z, inc in self.registered.items() if inc in self.alive.get(z, set())}


class Coordinator(InboxLoop):
    """The bus side of the step loop (:class:`~.loop.StepSide`): the zones' answers gathered from the
    bus, the plant triggered and its measurement awaited; the run directory written at the end."""

    plant_in_computation = True

    def __init__(
        self, scenario: Scenario, session: zenoh.Session, keys: BusKeys, steps: int, out_dir: Path, settings: Settings, progress=None, member_registered=None
    ):
        self.scenario, self.session, self.keys, self.steps = scenario, session, keys, steps
        self.out_dir, self.settings, self.progress = Path(out_dir), settings, progress
        self.member_registered = member_registered  # told the zone id of every registration answered (a launcher's staggered start)
        self.incarnation = new_incarnation()
        self.physics = BuildingPhysics(scenario)
        self.disturbances = disturbances_for(scenario, steps + scenario.horizon_steps)
        self.inbox = Inbox(keys)
        self.control = ControlGate("coordinator", keys.prefix, self.inbox.counter, log, settings.run_key)  # refuses the plant's messages without the run's tag
        self.membership = Membership()
        self.hash = scenario_hash(scenario)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.record_fetched = None  # records a measurement fetched from the plant's history (main: the recorder)
        self.admit_member = None  # tells the recorder of a zone accepted (main: Recorder.admit): its messages are recorded whole
        self.events = EventLog(self.out_dir / "events.jsonl", on_failure=self.inbox.put)  # a failed write stops the run (absorb)
        self.run_log = RunLog(scenario, self.physics, self.disturbances, self.events, ITERATION_COLUMNS)
        self.engine = StepEngine(scenario, admm=settings.strategy == "distributed")  # the ADMM state: consensus per circuit, last trajectories
        self.controller = None  # rule-based or centralized: the building's one controller, in this process, no zone agents
        if settings.strategy in BUILDING_STRATEGIES:
            from .closed_loop import make_strategy

            self.controller = make_strategy(self.physics, settings.strategy, steps=steps, seed=settings.excitation_seed)
        self.signals: dict[int, PlantSignals] = {}  # step -> what the building measured after it (for the controller above)
        self.plant_alive: set[str] = set()
        self.plant_changed_at = time.monotonic()  # when plant_alive last became empty or not (the plant waits count from it)
        self.plant_left_at_step = 0  # the step under way when the last plant left
        self.messages: dict[tuple, object] = {}  # (kind, step, iteration, zone) -> message
        # (kind, step, iteration) -> the zones whose message of that kind is in self.messages: what the
        # waits test after every message, as set operations (a scan of self.messages per message is
        # O(Z) each, O(Z^2) an iteration)
        self.senders: dict[tuple, set[str]] = {}
        self.measurements: dict[int, PlantMeasurement] = {}
        self.departed: set[str] = set()
        self.metered_J: dict[str, float] = {}  # the plant's meters (EnergyPlus's) summed over the run, J
        self.state = self.physics.initial_state(self.physics.building_nodes)
        self.admitted: dict[str, str] = {}  # zone -> incarnation taking part in the current step
        self.ever_admitted: set[str] = set()
        self.rejections_reported: dict[str, int] = {}
        self.rejected_before: dict[str, int] = {}  # by a coordinator this one resumed from
        self.last_measurement: PlantMeasurement | None = None  # for a restarted plant (coordinator/plant_state)
        self.plant_seen = False
        self.plant_restarted = False
        self.current_step_start: StepStart | None = None  # republished to a restarted plant
        self.current_trigger: PlantTrigger | None = None

    # -- bus callbacks (zenoh threads) -------------------------------------------------------
    def take(self, key: str, message, rejection: MessageRejected | None) -> None:
        """A message its recorder decoded (:meth:`Inbox.take`); a stranger's is counted and logged once per kind."""
        if rejection is not None and rejection.reason_kind == "unknown_sender":
            self.control.refuse(key, self.keys.parse(key).kind, rejection.detail)
        else:
            self.inbox.take(key, message, rejection)

    def on_register(self, query: zenoh.Query) -> None:
        try:
            request = decode(query.payload.to_bytes() if query.payload else b"", expected_kind="register_request")
        except MessageRejected as exc:  # a foreign request: answered, counted, never raised into zenoh
            self.inbox.counter.reject(str(query.key_expr), exc)
            query.reply_err(b"malformed registration request")
            return
        accepted, reason = True, ""
        if request.zone_id not in self.scenario.room_ids:
            accepted, reason = False, f"zone {request.zone_id!r} is not a room of scenario {self.scenario.name!r}"
        elif request.scenario_hash != self.hash:
            accepted, reason = False, f"scenario differs from the coordinator's (hash {request.scenario_hash} != {self.hash})"
        elif self.controller is not None:
            accepted, reason = False, f"the run is {self.settings.strategy}: its coordinator decides for every room, no zone agent takes part"
        elif request.strategy != self.settings.strategy:
            run = self.settings.strategy
            accepted, reason = False, f"the zone solves the {request.strategy} problem, the run is {run} (start the zone with --strategy {run})"
        if accepted:
            with self.membership.lock:
                self.membership.registered[request.zone_id] = request.incarnation
            if self.admit_member is not None:  # before the reply: the zone's first message comes after it
                self.admit_member(request.zone_id, request.incarnation)
        adm = self.scenario.admm
        reply = RegisterReply(
            sender=COORDINATOR_SENDER,
            incarnation=self.incarnation,
            step=self.run_log.steps_done,
            iteration=0,
            zone_id=request.zone_id,
            accepted=accepted,
            reason=reason,
            scenario_name=self.scenario.name,
            scenario_hash=self.hash,
            horizon_steps=self.scenario.horizon_steps,
            sampling_s=self.scenario.sampling_s,
            admm=AdmmSettings(
                rho=adm.rho,
                primal_threshold=adm.primal_threshold,
                dual_threshold=adm.dual_threshold,
                nash_threshold=adm.nash_threshold,
                max_iterations=adm.max_iterations,
            ),
        )
        query.reply(str(query.key_expr), encode(signed(self.settings.run_key, self.keys.prefix, reply)))  # a zone takes only a tagged answer
        self.inbox.put(("registered", request.zone_id, request.incarnation, accepted, reason))

    def on_plant_state(self, query: zenoh.Query) -> None:
        """A restarted plant asks where the building is: the last measurement received, if any."""
        try:
            decode(query.payload.to_bytes() if query.payload else b"", expected_kind="plant_state_request")
        except MessageRejected as exc:
            self.inbox.counter.reject(str(query.key_expr), exc)
            query.reply_err(b"malformed plant state request")
            return
        measurement = self.last_measurement
        if measurement is not None:
            query.reply(str(query.key_expr), encode(measurement))

    # -- main-thread bookkeeping -------------------------------------------------------------
    def absorb(self, item) -> None:
        if isinstance(item, Liveliness):
            if item.kind == "plant_alive":
                was_alive = bool(self.plant_alive)
                (self.plant_alive.add if item.alive else self.plant_alive.discard)(item.incarnation)
                if bool(self.plant_alive) != was_alive:
                    self.plant_changed_at = time.monotonic()
                if item.alive:
                    self.plant_restarted |= self.plant_seen
                    self.plant_seen = True
                    if self.plant_restarted:
                        self.events.emit("plant_rejoined", self.run_log.steps_done, incarnation=item.incarnation)
                        self.brief_restarted_plant()
                else:
                    self.events.emit("plant_left", self.run_log.steps_done, incarnation=item.incarnation)
                    if not self.plant_alive:
                        self.plant_left_at_step = self.run_log.steps_done
                        log.warning(
                            "the plant (%s) left at step %d; waiting up to %.0f s for a plant to take over "
                            "(start it again: dmpc plant ... with the same --run-id)",
                            item.incarnation,
                            self.run_log.steps_done,
                            self.scenario.faults.plant_wait_s,
                        )
            elif item.kind == "zone_alive":
                with self.membership.lock:
                    live = self.membership.alive.setdefault(item.zone_id, set())
                    (live.add if item.alive else live.discard)(item.incarnation)
                    registered = self.membership.registered.get(item.zone_id) == item.incarnation
                if not item.alive and registered:
                    self.departed.add(item.zone_id)
                    self.admitted.pop(item.zone_id, None)
                    self.events.emit("zone_left", self.run_log.steps_done, zone=item.zone_id, incarnation=item.incarnation)
                    log.warning(
                        "zone %s left at step %d; its room runs the fallback controller until an agent for it registers again",
                        item.zone_id,
                        self.run_log.steps_done,
                    )
        elif isinstance(item, tuple) and item[0] == "registered":
            _, zone, incarnation, accepted, reason = item
            self.events.emit("zone_registered" if accepted else "zone_refused", self.run_log.steps_done, zone=zone, incarnation=incarnation, reason=reason)
            if self.member_registered is not None:
                self.member_registered(zone)
        elif isinstance(item, (ZoneCca, ZoneTemperature, ZonePlan)):
            key = self.keys.key_of(item.kind, item.zone_id)
            if self.membership.registered.get(item.zone_id) != item.incarnation:
                self.inbox.counter.reject(key, MessageRejected("unknown_sender", f"{item.zone_id}/{item.incarnation} is not a registered incarnation"))
                return
            try:
                self.check_zone_message(item)
            except MessageRejected as exc:
                self.inbox.counter.reject(key, exc)
                return
            iteration = item.iteration if not isinstance(item, ZonePlan) else 0
            self.messages[(item.kind, item.step, iteration, item.zone_id)] = item
            self.senders.setdefault((item.kind, item.step, iteration), set()).add(item.zone_id)
        elif isinstance(item, PlantSignals):
            if self.controller is not None and item.step >= self.run_log.steps_done:
                self.signals[item.step] = item
        elif isinstance(item, PlantMeasurement):
            self.measurements[item.step] = item
            if self.last_measurement is None or item.step >= self.last_measurement.step:
                self.last_measurement = item
        elif isinstance(item, MemberExit):
            self.member_exited(item)
        elif isinstance(item, RunAborted):  # met on another thread: a write of the record or events.jsonl failed
            raise item
        elif isinstance(item, RunControl) and not (item.incarnation == self.incarnation and authentic(self.settings.run_key, self.keys.prefix, item)):
            # a command in this run's name from someone else
            self.inbox.counter.reject(self.keys.run_control(), MessageRejected("unknown_sender", f"{item.command} from {item.sender}/{item.incarnation}"))

    def member_exited(self, ended: MemberExit) -> None:
        """A child of ``dmpc run`` ended. A zone killed from outside is a lost agent (its liveliness
        token goes too, and its room falls back); a zone that failed on its own, or the plant, which
        nobody in this run restarts, ends the run."""
        self.events.emit("process_exited", self.run_log.steps_done, process=ended.name, returncode=ended.returncode, reason=ended.last_error)
        if ended.role == "zone" and (ended.returncode == 0 or ended.killed_from_outside):
            log.warning("%s", ended.describe())
            return
        raise RunAborted(ended.describe())

    def check_zone_message(self, item) -> None:
        """Shapes against the scenario and values within the physical and actuator ranges, or MessageRejected."""
        sc = self.scenario
        N, dc = sc.horizon_steps, sc.collocation_points
        if isinstance(item, ZoneCca):
            check_length(item.mass_flow_kg_s, N, "mass_flow_kg_s")
            circuit = sc.circuit_of(item.zone_id)
            if item.circuit_id != (None if circuit is None else circuit.id):
                where = "no circuit" if circuit is None else f"circuit {circuit.id!r}"
                raise MessageRejected("invalid_field", f"{item.zone_id} is in {where}, not {item.circuit_id!r}")
            bound = 0.0 if circuit is None else circuit.mass_flow_max_kg_s
            if np.any(item.mass_flow_kg_s < -MASS_FLOW_TOLERANCE) or np.any(item.mass_flow_kg_s > bound + MASS_FLOW_TOLERANCE):
                raise MessageRejected("out_of_range", f"CCA copy outside [0, {bound}] kg/s")
        elif isinstance(item, ZoneTemperature):
            check_shape(item.trajectory_K, (N, dc), "trajectory_K")
            if np.any(item.trajectory_K < PHYSICAL_TEMPERATURE_K[0]) or np.any(item.trajectory_K > PHYSICAL_TEMPERATURE_K[1]):
                raise MessageRejected("out_of_range", f"air temperature outside {PHYSICAL_TEMPERATURE_K} K")
        elif isinstance(item, ZonePlan):
            missing = [name for name in INPUT_NAMES if name not in item.inputs]
            if missing:
                raise MessageRejected("invalid_field", f"plan lacks {', '.join(missing)}")
            room = sc.room(item.zone_id)
            upper = {
                "convector_mass_flow_kg_s": room.convector.mass_flow_max_kg_s,
                "cca_mass_flow_kg_s": 0.0 if sc.circuit_of(item.zone_id) is None else sc.circuit_of(item.zone_id).mass_flow_max_kg_s,
                "blind_position": sc.blinds.position_max,
                "slat_angle_deg": sc.blinds.slat_angle_max_deg,
                "artificial_illuminance_lux": 1e4,
            }
            for name, bound in upper.items():
                values = item.inputs[name]
                if len(values) == 0 or np.any(values < -1e-6 * max(bound, 1.0)) or np.any(values > bound * (1 + 1e-6) + 1e-9):
                    raise MessageRejected("out_of_range", f"plan {name} outside [0, {bound}]")

    # wait_until(ready, timeout_s): dmpc.runtime.InboxLoop's, absorbing into absorb() above

    def all_sent(self, zones, *messages: tuple) -> bool:
        """Whether every zone of ``zones`` not departed has sent each of ``messages`` ((kind, step, iteration))."""
        expected = set(zones) - self.departed
        return all(expected <= self.senders.get(message, set()) for message in messages)

    def brief_restarted_plant(self) -> None:
        """A new plant incarnation (the old one crashed): the step under way again, for its
        forecasts, and the trigger it may have missed."""
        self.plant_restarted = False
        self.take_plant_history()
        if self.current_step_start is not None:
            self.publish(self.keys.step_start(), self.current_step_start)
        if self.current_trigger is not None:
            self.publish(self.keys.plant_trigger(), self.current_trigger)

    def take_plant_history(self) -> None:
        """The plant, back after its link was cut (or restarted), may have applied steps on its own
        meanwhile, whose measurements never reached this process: take them from its history, as a
        resumed coordinator does, and record them, so that no step the building ran is lost. The
        step loop then takes each as a step applied alone (:meth:`applied_alone`)."""
        from ..records.reconstruct import applied_alone
        from .resume import fetch_plant_history

        history = fetch_plant_history(self.session, self, self.run_log.steps_done)
        taken = []
        for step, payload in sorted(history.items()):
            if step in self.measurements:  # it came through the subscription (and was recorded then)
                continue
            measurement = decode(payload, expected_kind="plant_measurement")
            if self.record_fetched is not None:
                self.record_fetched(payload)
            self.absorb(measurement)
            taken.append(step)
            if applied_alone(measurement):
                self.events.emit("plant_alone", step, mode=self.scenario.faults.coordinator_loss)
        if taken:
            log.warning("the plant is back: steps %s it applied meanwhile taken from its history and recorded", ", ".join(map(str, taken)))

    def applied_alone(self, step: int) -> tuple[StepReport, StepOutcome] | None:
        """A step the plant applied without this coordinator (its measurement is here before the step
        began): its report and outcome from the measurement, the horizon moved on, as ``reconstruct_run`` has it."""
        if step not in self.measurements:
            return None
        self.engine.begin_step(step, [])
        measurement = self.measurements.pop(step)
        if self.controller is not None:
            self.observe_signals(step, measurement.incarnation, wait=False)
        self.take_measured_weather(measurement)
        outcome, applied, fallback = outcome_from_measurement(self.physics, measurement, self.state)
        self.state = outcome.state
        return StepReport(inputs=applied, fallback=set(fallback)), outcome

    def take_measured_weather(self, measurement: PlantMeasurement) -> None:
        """The step's row says the outdoor temperature the plant measured (a building with its own
        weather, an FMU's, is not the scenario's), as ``dmpc inspect``'s rebuilt rows do; the
        controllers keep the scenario's weather, their forecasts' (``self.disturbances``)."""
        logged = self.run_log.disturbances
        outdoor = next((room.disturbances.get("outdoor_temperature_K") for room in measurement.rooms.values()), None)
        if outdoor is None or measurement.step >= logged.steps or logged.outdoor_temperature_K[measurement.step] == outdoor:
            return
        series = np.array(logged.outdoor_temperature_K, float)
        series[measurement.step] = outdoor
        self.run_log.disturbances = dataclasses.replace(logged, outdoor_temperature_K=series)

    def publish(self, key: str, message) -> None:
        """Put ``message`` on ``key``; a coordinator-only message carries the run key's tag (dmpc.run_control)."""
        self.session.put(key, encode(signed(self.settings.run_key, self.keys.prefix, message)), **publication(self.keys.parse(key).kind))

    # -- the run -----------------------------------------------------------------------------
    @property
    def expected_zones(self) -> list[str]:
        """The zone agents the run waits for: the scenario's agent rooms; none where this process decides for the building."""
        return [] if self.controller is not None else list(self.scenario.agent_rooms)

    def missing_members(self) -> list[str]:
        """Who the run still waits for at start: the plant and the expected zones not registered and alive."""
        live = self.membership.live_zones()
        return ([] if self.plant_alive else ["the plant"]) + [f"zone {z}" for z in self.expected_zones if z not in live]

    def wait_for_members(self) -> None:
        """Wait for the plant and every agent room; say every WAITING_LOG_S who is still missing. The
        deadline is ``startup_timeout_s`` after the last arrival, not after the start: a large building
        on a small machine takes minutes to start, and arrives all the while.
        Zones still missing at the deadline join later; without a plant there is no run."""
        deadline = time.monotonic() + self.settings.startup_timeout_s
        missing = len(self.missing_members())
        while missing and time.monotonic() < deadline:
            if len(self.missing_members()) < missing:
                missing = len(self.missing_members())
                deadline = time.monotonic() + self.settings.startup_timeout_s
            waited = self.wait_until(lambda: len(self.missing_members()) < missing, min(WAITING_LOG_S, deadline - time.monotonic()))
            if not waited and self.missing_members():  # (the last of them may have come as the wait ended)
                log.info(
                    "waiting for %s on %s (%.0f s left of %.0f s)",
                    ", ".join(self.missing_members()),
                    self.keys.prefix,
                    max(deadline - time.monotonic(), 0.0),
                    self.settings.startup_timeout_s,
                )
        if not self.plant_alive:
            raise RunAborted(
                f"no plant appeared under {self.keys.prefix} within {self.settings.startup_timeout_s:.0f} s "
                f"(start one: dmpc plant {self.scenario.name} ... with the same --run-id)"
            )
        missing = set(self.expected_zones) - self.membership.live_zones()
        for zone in sorted(missing):
            self.events.emit("zone_missing_at_start", 0, zone=zone)

    def run(self, first_step: int = 0) -> None:
        """Steps ``first_step`` on; a resumed run (first step > 0) had its members awaited by the resume."""
        if first_step == 0:
            self.wait_for_members()
        run_steps(self, self.run_log, first_step, self.steps, self.progress)

    def step_done(self, step: int, report: StepReport) -> None:
        self.messages = {k: v for k, v in self.messages.items() if k[1] >= step}
        self.senders = {k: v for k, v in self.senders.items() if k[1] >= step}
        self.report_rejections(step)

    def restore(self, run: Reconstruction, steps_done: int, rejected_before: dict[str, int], last_measurement: PlantMeasurement | None) -> None:
        """Take over a run rebuilt from its record (``coordinator.resume``): its rows, computation time,
        building state, ADMM state (the engine with the consensus variables and last trajectories) and
        the zones that ever took part; the predecessor's rejection counts; the last plant measurement
        of the ``steps_done`` steps the plant has applied (measurements of those received meanwhile are dropped)."""
        self.run_log.rows = run.timeseries.to_dict("records")
        self.run_log.iteration_rows = run.iterations.to_dict("records")
        self.run_log.computation_s = run.computation_s
        self.state = run.state
        self.engine = run.engine
        self.ever_admitted = set(run.admitted)
        self.rejected_before = dict(rejected_before)
        self.measurements = {s: m for s, m in self.measurements.items() if s >= steps_done}
        if last_measurement is not None:
            self.last_measurement = last_measurement

    def catch_up_controller(self, index, steps: int, signals: dict[int, PlantSignals]) -> None:
        """A resumed building strategy: its controller goes through the ``steps`` steps of the record
        (a :class:`~dmpc.records.reconstruct.RunIndex`) as its predecessor's did, deciding where a
        coordinator decided (the step's measurement is not one the plant made alone) and observing
        ``signals`` (step -> what the plant measured after it: the record's, else its history's), so
        that it continues from the state it had (the rule-based PI integrals, filter and blinds; the
        centralized estimator), not from a fresh start."""
        from ..records.reconstruct import applied_alone

        for step in range(steps):
            measured = index.measurements.get(step)
            decided = measured is not None and not applied_alone(measured.message)
            self.controller.catch_up(step, decided, signals[step].rooms if step in signals else None, self.disturbances)

    def announce_step(self, step: int, participants: list[str], iteration_budget: int, deadline_s: float, **consensus) -> None:
        """Publish step ``step``'s StepStart (kept, for a plant that restarts); ``consensus``: the
        distributed run's global CCA, duals and rho."""
        self.current_step_start = StepStart(
            sender=COORDINATOR_SENDER,
            incarnation=self.incarnation,
            step=step,
            iteration=0,
            simulated_time_s=step * self.scenario.sampling_s,
            iteration_budget=iteration_budget,
            deadline_s=deadline_s,
            participants=participants,
            strategy=self.settings.strategy,
            **consensus,
        )
        self.publish(self.keys.step_start(), self.current_step_start)

    def decide(self, step: int) -> StepReport:
        """One MPC step over the bus: the waiting, deadlines and publishing here, the step itself the
        engine's (:class:`~.engine.StepEngine`). A building strategy decides here, from what the building measured."""
        sc = self.scenario
        if self.controller is not None:
            # the step announced as a zone run's is, every room a participant: the plant sends each its forecast
            # (the dashboard's comfort band), the dashboard and the record see the step begin; no iteration follows
            self.announce_step(step, list(sc.room_ids), iteration_budget=1, deadline_s=self.settings.iteration_timeout_s)
            report = self.controller.decide(step, None, self.disturbances)
            for event in report.events:
                self.run_log.step_event(step, event)
            return report
        self.departed.clear()
        participants = self.admit(step)
        begun = self.engine.begin_step(step, participants)
        self.announce_step(
            step,
            participants,
            iteration_budget=self.engine.max_iterations,
            deadline_s=self.settings.iteration_timeout_s * self.engine.max_iterations,
            global_cca_kg_s=begun.z,
            duals=begun.duals,
            rho=self.engine.rho_published,
        )
        iteration_started = time.perf_counter()
        for k in range(1, self.engine.max_iterations + 1):
            active = self.engine.active
            # both: a zone's trajectory and its CCA copy come as two messages, in either order
            self.wait_until(lambda: self.all_sent(active, ("zone_cca", step, k), ("zone_temperature", step, k)), self.settings.iteration_timeout_s)
            iteration_wall = time.perf_counter() - iteration_started
            answers = {
                z: ZoneAnswer.from_messages(self.messages[("zone_cca", step, k, z)], self.messages.get(("zone_temperature", step, k, z)))
                for z in active
                if ("zone_cca", step, k, z) in self.messages
            }
            update = self.engine.iterate(k, answers, wall_s=iteration_wall)
            for z in update.dropped:
                if z not in self.departed:
                    self.events.emit("zone_timed_out", step, zone=z, iteration=k)
            for event in update.events:
                self.run_log.step_event(step, event)
            self.publish(
                self.keys.coordinator_iteration(),
                CoordinatorIteration(
                    sender=COORDINATOR_SENDER,
                    incarnation=self.incarnation,
                    step=step,
                    iteration=k,
                    global_cca_kg_s=update.z,
                    duals=update.duals,
                    rho=self.engine.rho_published,
                    primal_residual_kg_s=update.primal_max,
                    dual_residual_kg_s=update.dual_max,
                    nash_residual_K=update.nash_published,
                    status=update.status,
                    next_iteration=update.next_iteration,
                    missing_zones=update.missing,
                ),
            )
            iteration_started = time.perf_counter()
            if update.status != "continue":
                break
        active = self.engine.active
        self.wait_until(lambda: self.all_sent(active, ("zone_plan", step, 0)), self.settings.iteration_timeout_s)
        return self.engine.finish(
            {z: ZonePlanned.from_message(self.messages[("zone_plan", step, 0, z)]) for z in active if ("zone_plan", step, 0, z) in self.messages}
        )

    def admit(self, step: int) -> list[str]:
        """Membership changes take effect here, at the step boundary, never inside an iteration."""
        with self.membership.lock:
            live = {z: inc for z, inc in self.membership.registered.items() if inc in self.membership.alive.get(z, set())}
        for zone, incarnation in sorted(live.items()):
            if self.admitted.get(zone) != incarnation:
                event = "zone_rejoined" if zone in self.ever_admitted else "zone_joined"
                self.events.emit(event, step, zone=zone, incarnation=incarnation)
                self.ever_admitted.add(zone)
        self.admitted = live
        return sorted(live)

    def report_rejections(self, step: int) -> None:
        """One ``message_rejected`` event per reason whose count grew during the step."""
        for reason, count in self.inbox.counter.counts().items():
            new = count - self.rejections_reported.get(reason, 0)
            if new > 0:
                self.events.emit("message_rejected", step, reason=reason, count=new, total=count + self.rejected_before.get(reason, 0))
                self.rejections_reported[reason] = count

    def apply(self, step: int, report: StepReport) -> StepOutcome:
        """The plant trigger of the step and the plant's measurement, awaited: what it applied and did."""
        zone_inputs = {
            rid: {name: float(report.inputs[r, i]) for i, name in enumerate(INPUT_NAMES)}
            for r, rid in enumerate(self.physics.room_ids)
            if rid not in report.fallback
        }
        self.current_step_start = None
        self.current_trigger = PlantTrigger(
            sender=COORDINATOR_SENDER,
            incarnation=self.incarnation,
            step=step,
            iteration=0,
            zone_inputs=zone_inputs,
            cca_mass_flow_kg_s=report.cca_global,
            fallback_zones=sorted(report.fallback),
            planned_air_K={rid: float(air) for rid, air in report.predicted_air_K.items() if rid in zone_inputs and np.isfinite(air)},
        )
        self.publish(self.keys.plant_trigger(), self.current_trigger)
        answered = self.wait_for_plant(lambda: step in self.measurements)
        self.current_trigger = None
        if not answered:  # a plant alive but silent (without one, tend() ends the wait)
            raise PlantLost(f"the plant did not answer the trigger of step {step} within {self.settings.plant_timeout_s:.0f} s (it is alive but silent)")
        measurement = self.measurements.pop(step)
        if self.controller is not None:
            self.observe_signals(step, measurement.incarnation)
        for meter, joules in measurement.meters_J.items():
            self.metered_J[meter] = self.metered_J.get(meter, 0.0) + joules
        self.take_measured_weather(measurement)
        outcome, applied, fallback = outcome_from_measurement(self.physics, measurement, self.state)
        self.state = outcome.state
        report.inputs = applied
        report.fallback |= fallback
        return outcome

    def wait_for_plant(self, ready) -> bool:
        """Absorb inbox items until ``ready()`` (True); False once a live plant has been silent for the
        plant timeout, counted from the later of the call and the plant's coming back. While no plant
        is alive, :meth:`tend` bounds the wait (a plant back meanwhile is briefed, and answers or
        hands over what it ran alone)."""
        called = time.monotonic()
        while True:
            alive = bool(self.plant_alive)
            remaining = max(called, self.plant_changed_at) + self.settings.plant_timeout_s - time.monotonic() if alive else None
            if self.wait_until(lambda: ready() or bool(self.plant_alive) != alive, None if remaining is None else max(remaining, 0.0)):
                if ready():
                    return True
                continue
            return False

    def tend(self) -> float | None:
        """A plant seen in this run and then gone for ``faults.plant_wait_s`` ends the run
        (:class:`~dmpc.errors.PlantLost`) in whatever the coordinator waits for: the zones of a step
        under way wait for the plant's forecasts too. Otherwise: when that would fall due."""
        if not self.plant_seen or self.plant_alive:
            return None
        wait_s = self.scenario.faults.plant_wait_s
        if time.monotonic() - self.plant_changed_at >= wait_s:
            raise PlantLost(f"the plant left at step {self.plant_left_at_step} and no plant came back within {wait_s:.0f} s (no plant is alive on the bus)")
        return self.plant_changed_at + wait_s

    def observe_signals(self, step: int, plant: str, wait: bool = True) -> None:
        """The building controller reads what the building measured after ``step``, from the plant
        incarnation that measured it (it publishes the signals right after the measurement); signals
        lost on the way leave the controller with what it read last."""
        arrived = lambda: step in self.signals and self.signals[step].incarnation == plant  # noqa: E731
        if not (self.wait_until(arrived, self.settings.plant_timeout_s) if wait else arrived()):
            log.warning("no signals of step %d from the plant: the %s controller holds what it measured before", step, self.settings.strategy)
        else:
            self.controller.observe(step, self.signals[step].rooms)
        self.signals = {s: m for s, m in self.signals.items() if s > step}

    def finish(self, reason: str = "run complete", plots: bool = True, shutdown: bool = True) -> dict:
        """Tell the members to stop (unless not ``shutdown``) and write the run directory; its KPIs."""
        if shutdown:
            self.publish(
                self.keys.run_control(),
                RunControl(
                    sender=COORDINATOR_SENDER, incarnation=self.incarnation, step=self.run_log.steps_done, iteration=0, command="shutdown", reason=reason
                ),
            )
        timeseries, iterations = self.run_log.timeseries(self.state), self.run_log.iterations()
        rejected = dict(self.rejected_before)
        for reason, count in self.inbox.counter.counts().items():
            rejected[reason] = rejected.get(reason, 0) + count
        kpis = compute_kpis(
            timeseries,
            iterations,
            self.scenario,
            self.settings.strategy,
            self.run_log.computation_s,
            extra={"processes": "multiprocess", "messages_rejected": rejected, **metered_energy_kpis(self.metered_J)},
        )
        self.events.close()
        write_run_dir(self.out_dir, self.scenario, self.settings.strategy, timeseries, iterations, None, kpis, plots=plots)
        return kpis


def main(
    scenario: Scenario,
    config: zenoh.Config,
    steps: int,
    out_dir: Path,
    run_id: str | None = None,
    settings: Settings | None = None,
    progress=None,
    resume: bool = False,
    member_exits=None,
    plots: bool = True,
    member_registered=None,
) -> dict:
    """Coordinate a distributed run of ``steps`` MPC steps and write its run directory; with
    ``resume``, continue the run recorded in ``out_dir`` (see :mod:`dmpc.coordinator.resume`).
    ``member_exits``, from a launcher of child processes, is given the callback that tells this
    coordinator of a child that ended (:class:`~dmpc.runtime.MemberExit`); ``member_registered`` is
    called with the zone id of every registration the coordinator answered. A run stopped by
    :class:`~dmpc.runtime.RunAborted` gets no plots, so that it ends within seconds (``dmpc inspect
    RUN --export DIR`` draws them from the record)."""
    from ..messages.roles import coordinator_role
    from ..runtime import declare_listeners, declare_tokens
    from ..records.record import Recorder
    from .resume import ResumeError
    from .resume import resume as resume_run

    keys = BusKeys(run_prefix(scenario, run_id))
    with open_session(config) as session, ExitStack() as stack:
        # first, so that the record holds every message of the run and the tokens already there
        # (messages.roles.recorder_role); closed last, after the token below is withdrawn
        settings = settings or Settings()
        recorder = Recorder(
            session,
            keys,
            scenario,
            run_id,
            steps,
            out_dir,
            resume=resume,
            strategy=settings.strategy,
            run_key=settings.run_key,
            segment_steps=max(1, round(86400.0 / scenario.sampling_s)),  # a segment per simulated day
        )
        stack.callback(recorder.close)
        recorder.on_failure = lambda failure: coordinator.inbox.put(failure)  # the coordinator, made below, stops the run

        def step_completed(step: int, steps: int, report: StepReport) -> None:
            recorder.sync(step)  # the record is durable up to the end of every step
            if progress:
                progress(step, steps, report)

        coordinator = Coordinator(scenario, session, keys, steps, out_dir, settings, step_completed, member_registered)
        recorder.admit(COORDINATOR_SENDER, coordinator.incarnation)  # before anything it publishes
        coordinator.admit_member = recorder.admit
        role = coordinator_role(keys, coordinator.incarnation)
        if member_exits is not None:
            member_exits(coordinator.inbox.put)
        recorder.hand_on(role.takes, coordinator.take)
        coordinator.record_fetched = lambda payload: recorder.record_message(keys.plant_measurement(), payload)
        declare_listeners(
            stack,
            session,
            role,
            coordinator.inbox,
            queryables={keys.coordinator_register(): coordinator.on_register, keys.coordinator_plant_state(): coordinator.on_plant_state},
        )
        # last, so that whoever sees this token finds every subscriber above already declared
        declare_tokens(stack, session, role)
        try:
            coordinator.run(resume_run(coordinator, recorder, session) if resume else 0)
            return coordinator.finish(plots=plots)
        except ResumeError:  # nothing run: the run directory stays its predecessor's, and the members wait on
            raise
        except PlantLost as exc:  # the members are not told to stop: a resumed coordinator continues with them
            coordinator.finish(reason=str(exc), plots=False, shutdown=False)
            raise
        except RunAborted as exc:
            coordinator.finish(reason=str(exc), plots=False)
            raise
        except BaseException:
            coordinator.finish(reason="coordinator stopped", plots=plots)
            raise
