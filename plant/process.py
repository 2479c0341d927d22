"""The plant process: the coupled building, one sampling period per trigger, and the forecasts.

Reacts to the coordinator: on a step start it publishes each zone's disturbance forecast for the
horizon; on a trigger it applies the zones' planned inputs (rooms without a plan run the local
fallback controller), simulates one period and publishes the measured state of every room.

Faults (the scenario's ``faults`` table): while no coordinator is alive the building does not
stop. After ``plant_autonomous_after_s`` of wall time, and again every that long, the plant applies
a step on its own, holding the last applied inputs or running the fallback controller in every room
(``coordinator_loss``); those measurements carry ``kpi_increments["coordinator_absent"] = 1`` and a
resumed coordinator fetches them from the ``plant/history`` queryable, which serves every
measurement the plant published; so does a coordinator that sees the plant come back after its link
was cut (``Coordinator.take_plant_history``). A plant started while a coordinator runs (a restart
after a crash) asks it for the last measurement it received (``coordinator/plant_state``) and
continues from that state. With no coordinator back within ``coordinator_wait_s`` the plant stops.
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import ExitStack

import numpy as np
import zenoh

from ..messages import (
    PLANT_SENDER,
    BusKeys,
    MessageRejected,
    PlantForecast,
    PlantMeasurement,
    PlantTrigger,
    RoomMeasurement,
    RoomSignals,
    RunControl,
    StepStart,
    decode,
    encode,
    new_incarnation,
)
from ..messages.roles import plant_role
from ..bus import open_session, publication
from ..runtime import Inbox, InboxLoop, Liveliness, declare_listeners, declare_tokens, last_coordinator_measurement, run_prefix
from ..run_control import ControlGate, run_key_from_env, signed
from ..scenarios.schema import Scenario
from ..model.physics import DISTURBANCE, DISTURBANCE_NAMES, HEAT_CATEGORIES, INPUT, INPUT_NAMES, BuildingPhysics, door_series_name
from .rule_based import RuleBasedController
from .sensors import Sensors
from .supply import deliverable_inputs
from .building import ModelBuilding
from .simulator import plant_disturbances
from .disturbances import disturbances_for
from .signals import Disturbances

log = logging.getLogger("dmpc.plant")


FORECAST_SERIES = ("outdoor_temperature_K", "facade_irradiance_W_m2", "occupants", "comfort_lower_K", "comfort_upper_K", "illuminance_setpoint_lux")


def forecast_series(scenario: Scenario, disturbances: Disturbances, room_id: str, step: int) -> dict[str, np.ndarray]:
    """The series a zone needs over its horizon from ``step``; doors by their rooms, as in measured
    files (``door_open:<roomA>-<roomB>``, ``door_series_name``)."""
    N = scenario.horizon_steps
    r = disturbances.room_ids.index(room_id)
    window = disturbances.window(step, N)
    series = {"outdoor_temperature_K": window.outdoor_temperature_K.astype(float).copy()}
    for name in FORECAST_SERIES[1:]:
        series[name] = getattr(window, name)[r].astype(float).copy()
    for i in scenario.couplings_of(room_id):
        series[door_series_name(scenario.couplings[i].rooms)] = window.door_open[i].astype(float).copy()
    return series


class Plant:
    def __init__(self, scenario: Scenario, steps: int):
        self.scenario = scenario
        self.physics = BuildingPhysics(scenario)  # the controllers' model: the fallback's, and the node order of measured states
        if scenario.plant.kind == "fmu":
            from .fmu import FmuBuilding  # FMPy only where an FMU is simulated

            self.building = FmuBuilding(scenario, self.physics)
        elif scenario.plant.kind == "energyplus":
            from .energyplus import EnergyPlusBuilding  # pyenergyplus only where EnergyPlus runs

            self.building = EnergyPlusBuilding(scenario, self.physics, steps)
        else:
            self.building = ModelBuilding(scenario, self.physics)  # [plant.multipliers] applied
        self.disturbances = disturbances_for(scenario, steps + scenario.horizon_steps)
        self.fallback = RuleBasedController(self.physics, scenario.sampling_s)
        self.steps = steps
        self.simulated_steps = 0
        names = [n.name for n in self.physics.building_nodes]
        self.zone_state_index = {r: np.array([names.index(n.name) for n in self.physics.zone_nodes(r)]) for r in self.physics.room_ids}
        self.last_applied: dict[str, dict[str, float]] = {}
        self.measured_air_K: dict[str, float] = {}
        """Each room's air temperature as its sensor read it at the end of the last step: what the fallback controller reads."""
        self.sensors = Sensors(self.physics)  # what the zones get: the [measurement] signals, not the states

    @property
    def state(self) -> np.ndarray | None:
        """Every node temperature of the building now (building_nodes order); None for an FMU or EnergyPlus."""
        return self.building.state

    @property
    def meters_J(self) -> dict[str, float]:
        """The building's meters over the last simulated step, J (EnergyPlus's); empty for a plant without meters."""
        return dict(getattr(self.building, "meters_J", {}))

    def close(self) -> None:
        """Free what the building holds (an FMU instance)."""
        self.building.close()

    def resume_from(self, measurement: PlantMeasurement) -> None:
        """Continue after ``measurement``'s step, from the building state it reports (every node
        belongs to some room, so the rooms' states make the whole building's)."""
        if self.state is None:
            raise RuntimeError(
                f"the plant ({self.scenario.plant.summary}) cannot join run step {measurement.step + 1}: it has no state to resume from; start the run again"
            )
        state = np.array(self.state, float)
        for rid, room in measurement.rooms.items():
            state[self.zone_state_index[rid]] = room.state_K
            self.last_applied[rid] = dict(room.applied_inputs)
        self.building.state = state
        self.simulated_steps = measurement.step + 1

    def autonomous_trigger(self, mode: str, incarnation: str) -> PlantTrigger:
        """What the plant applies on its own at its next step: the last applied inputs held, or the
        fallback controller in every room."""
        zone_inputs, cca = {}, {}
        if mode == "hold" and self.last_applied:
            zone_inputs = {rid: dict(inputs) for rid, inputs in self.last_applied.items()}
            for circuit in self.scenario.cca_circuits:
                flows = [self.last_applied[r]["cca_mass_flow_kg_s"] for r in circuit.rooms if r in self.last_applied]
                if flows:
                    cca[circuit.id] = float(np.mean(flows))
        return PlantTrigger(
            sender=PLANT_SENDER,
            incarnation=incarnation,
            step=self.simulated_steps,
            iteration=0,
            zone_inputs=zone_inputs,
            cca_mass_flow_kg_s=cca,
            fallback_zones=[] if zone_inputs else list(self.physics.room_ids),
        )

    def inputs_for(self, trigger: PlantTrigger) -> tuple[np.ndarray, set[str]]:
        """(rooms, len(INPUT)) inputs: the zones' plans, the fallback controller for the others, the circuits' CCA
        as far as their pumps deliver it.
        The fallback reads each room's measured air, as every controller does (the building's own before
        the first measurement, or where the air is not among the measured signals)."""
        d = self.disturbances
        step = trigger.step
        air_K = [self.measured_air_K.get(rid, air) for rid, air in zip(self.physics.room_ids, self.building.air_temperature_K)]
        rows, fallback = [], set()
        for r, rid in enumerate(self.physics.room_ids):
            plan = trigger.zone_inputs.get(rid)
            if plan is not None and rid not in trigger.fallback_zones and all(name in plan for name in INPUT_NAMES):
                rows.append([float(plan[name]) for name in INPUT_NAMES])
            else:
                fallback.add(rid)
                rows.append(
                    self.fallback.room_inputs(
                        rid,
                        float(air_K[r]),
                        float(d.outdoor_temperature_K[step]),
                        float(d.facade_irradiance_W_m2[r, step]),
                        self.fallback.setpoint_bound(d.comfort_lower_K[r], step),
                        float(d.illuminance_setpoint_lux[r, step]),
                        self.fallback.cca_charging(d.occupied, step),
                    )
                )
        inputs = np.array(rows)
        for r, rid in enumerate(self.physics.room_ids):
            circuit = self.scenario.circuit_of(rid)
            if circuit is None:  # no CCA in this room, whatever a plan says
                inputs[r, INPUT.cca_mass_flow_kg_s] = 0.0
                continue
            applied = trigger.cca_mass_flow_kg_s.get(circuit.id)
            if applied is not None:
                inputs[r, INPUT.cca_mass_flow_kg_s] = float(np.clip(applied, 0.0, circuit.mass_flow_max_kg_s))
        return deliverable_inputs(self.scenario, self.physics.room_ids, inputs), fallback

    def setpoints_K(self, trigger: PlantTrigger, fallback: set[str]) -> np.ndarray:
        """(rooms,) the air temperature each room's local controller is to hold over ``trigger``'s step:
        the one its controller planned for the step's end, else (the fallback, the baseline) the
        baseline's set-point (the comfort bound ahead plus ``setpoint_margin_K``)."""
        d, step = self.disturbances, trigger.step
        margin = self.scenario.baseline.setpoint_margin_K
        planned = {rid: air for rid, air in trigger.planned_air_K.items() if rid not in fallback}
        baseline = [self.fallback.setpoint_bound(d.comfort_lower_K[r], step) + margin for r in range(len(self.physics.room_ids))]
        return np.array([planned.get(rid, baseline[r]) for r, rid in enumerate(self.physics.room_ids)])

    def simulate(self, trigger: PlantTrigger, coordinator_absent: bool = False) -> tuple[dict[str, RoomMeasurement], dict[str, RoomSignals]]:
        """Simulate ``trigger``'s step: room -> the truth (for the coordinator and the record) and room ->
        what the sensors read (for the zones)."""
        d = self.disturbances
        step = trigger.step
        inputs, fallback = self.inputs_for(trigger)
        disturbances = plant_disturbances(d, step)
        if hasattr(self.building, "hand_setpoints"):  # an FMU with setpoint actuators: its local controllers track these
            self.building.hand_setpoints(self.setpoints_K(trigger, fallback))
        outcome = self.building.step(step, inputs, disturbances, d.door_open[:, step], d.comfort_lower_K[:, step], d.comfort_upper_K[:, step])
        if outcome.outdoor_temperature_K is not None:  # the building's own weather acted, not the scenario's: measured and recorded as such
            disturbances = np.array(disturbances, float)
            disturbances[:, DISTURBANCE.outdoor_temperature_K] = outcome.outdoor_temperature_K
        self.simulated_steps = step + 1
        dt = self.scenario.sampling_s
        rooms = {}
        for r, rid in enumerate(self.physics.room_ids):
            rooms[rid] = RoomMeasurement(
                air_temperature_K=float(outcome.air_temperature_K[r]),
                state_K=None if outcome.state is None else outcome.state[self.zone_state_index[rid]].astype(float),
                applied_inputs={name: float(v) for name, v in zip(INPUT_NAMES, outcome.applied_inputs[r])},
                disturbances={name: float(v) for name, v in zip(DISTURBANCE_NAMES, disturbances[r])},
                # an FMU may not report every category: those are left out
                heat_flows_W={c: float(outcome.heat_J[r, i] / dt) for i, c in enumerate(HEAT_CATEGORIES) if np.isfinite(outcome.heat_J[r, i])},
                kpi_increments={
                    "discomfort_Kh": float(outcome.discomfort_Kh[r]),
                    "fallback": float(rid in fallback),
                    "coordinator_absent": float(coordinator_absent),
                },
            )
            self.last_applied[rid] = dict(rooms[rid].applied_inputs)
        signals = self.sensors.read(step, outcome.state, outcome.applied_inputs, disturbances, d.door_open[:, step], outcome.air_temperature_K)
        self.measured_air_K = {rid: room.measured["air_temperature_K"] for rid, room in signals.items() if "air_temperature_K" in room.measured}
        return rooms, signals


class History:
    """Every message of one kind this plant published, encoded: its measurements for the
    ``plant/history`` queryable, its signals for ``plant/signals_history`` (served on a zenoh thread)."""

    def __init__(self, inbox: Inbox):
        self.inbox = inbox
        self._payloads: dict[int, bytes] = {}
        self._lock = threading.Lock()

    def add(self, step: int, payload: bytes) -> None:
        with self._lock:
            self._payloads[step] = payload

    def on_query(self, query: zenoh.Query) -> None:
        try:
            request = decode(query.payload.to_bytes() if query.payload else b"", expected_kind="plant_history_request")
        except MessageRejected as exc:
            self.inbox.counter.reject(str(query.key_expr), exc)
            query.reply_err(b"malformed history request")
            return
        with self._lock:
            payloads = [self._payloads[s] for s in sorted(self._payloads) if s >= request.step]
        for payload in payloads:
            query.reply(str(query.key_expr), payload)


class PlantProcess(InboxLoop):
    """The plant on the bus: forecasts on a step start, one simulated period per trigger, and on its
    own while no coordinator is alive (the scenario's ``faults``). Its publisher is declared here and
    undeclared by :meth:`close`, or at the end of a ``with`` block."""

    def __init__(self, plant: Plant, session: zenoh.Session, keys: BusKeys, incarnation: str, inbox: Inbox):
        self.plant, self.session, self.keys, self.incarnation, self.inbox = plant, session, keys, incarnation, inbox
        self.scenario = plant.scenario
        self.faults = plant.scenario.faults
        self.role = plant_role(keys, incarnation)
        self.history = History(inbox)
        self.signals_history = History(inbox)
        self.coordinators: set[str] = set()
        self.seen_coordinator = False
        self.lost_at: float | None = None  # when the last coordinator went away
        self.next_autonomous: float | None = None  # when the plant applies a step on its own
        self.driver: str | None = None  # the coordinator incarnation of the last trigger applied
        self.resumed = False  # continued from a coordinator's last measurement (resume_if_running)
        self.said_not_in_the_run = False
        self.refused_start: str | None = None  # why this plant refused the run (a coordinator beyond its step 0)
        self.control = ControlGate("plant", keys.prefix, inbox.counter, log, run_key_from_env())
        # the forecasts, one key per zone, go out with session.put (role.publishes: plant/forecast/*)
        self.publisher = self.own(session.declare_publisher(keys.plant_measurement(), **publication("plant_measurement")))
        self.signals_publisher = self.own(session.declare_publisher(keys.plant_signals(), **publication("plant_signals")))

    def resume_if_running(self) -> None:
        """A plant started while a coordinator runs (a restart after a crash) continues from the last
        measurement that coordinator received."""
        # a state without the run's tag is a stranger's: passed over
        accepts = lambda measurement: self.control.takes(self.keys.coordinator_plant_state(), measurement)  # noqa: E731
        resumed = last_coordinator_measurement(self.session, self.keys, PLANT_SENDER, self.incarnation, self.inbox.counter, accepts)
        if resumed is not None:
            self.plant.resume_from(resumed)
            self.resumed = True
            self.history.add(resumed.step, encode(resumed))
            log.warning("plant restarted into a running run: continuing after step %d from the coordinator's last measurement", resumed.step)

    def run(self) -> None:
        """Until the coordinator ends the run, or stays away longer than the scenario allows."""
        self.wait_until(lambda: self.finished)

    def publish(self, step: int, rooms: dict[str, RoomMeasurement], signals: dict[str, RoomSignals]) -> None:
        """The truth first (the coordinator ends the step on it), then the signals the zones estimate from."""
        measurement = PlantMeasurement(
            sender=PLANT_SENDER,
            incarnation=self.incarnation,
            step=step,
            iteration=0,
            simulated_time_s=(step + 1) * self.scenario.sampling_s,
            rooms=rooms,
            meters_J=self.plant.meters_J,
        )
        # with a run key both carry its tag: what the coordinator, the record and the zones take from the plant (dmpc.run_control)
        payload = encode(signed(self.control.run_key, self.keys.prefix, measurement))
        self.history.add(step, payload)
        self.publisher.put(payload)
        signals_payload = encode(signed(self.control.run_key, self.keys.prefix, self.plant.sensors.message(step, signals, self.incarnation)))
        self.signals_history.add(step, signals_payload)
        self.signals_publisher.put(signals_payload)

    def tend(self) -> float | None:
        """No coordinator: stop after ``coordinator_wait_s``; until then a step on its own every
        ``plant_autonomous_after_s``."""
        plant, faults = self.plant, self.faults
        now = time.monotonic()
        if self.lost_at is not None and now - self.lost_at >= faults.coordinator_wait_s:
            log.warning("coordinator gone for %.0f s: plant stops", faults.coordinator_wait_s)
            self.finished = True
            return None
        if self.next_autonomous is not None and now >= self.next_autonomous:
            if not self.in_the_run:
                if not self.said_not_in_the_run:
                    log.warning("no coordinator, and this plant has applied no step of the run nor taken its state: it steps nothing alone")
                    self.said_not_in_the_run = True
            elif plant.simulated_steps < plant.steps:
                step = plant.simulated_steps
                log.warning("no coordinator: step %d applied by the plant alone (%s)", step, faults.coordinator_loss)
                rooms, signals = plant.simulate(plant.autonomous_trigger(faults.coordinator_loss, self.incarnation), coordinator_absent=True)
                self.publish(step, rooms, signals)
            self.next_autonomous = now + faults.plant_autonomous_after_s
        wakes = [t for t in (self.next_autonomous, None if self.lost_at is None else self.lost_at + faults.coordinator_wait_s) if t is not None]
        return min(wakes) if wakes else None

    @property
    def in_the_run(self) -> bool:
        """Whether this plant's building is the run's: it applied a trigger, or took the state of a step."""
        return self.driver is not None or self.resumed

    def refuse_start(self, item) -> bool:
        """A coordinator beyond step 0 while this plant has neither applied a step nor taken one's state:
        its building (the scenario's initial state) is not the run's; it refuses, in one line, and ends."""
        if item.step == 0 or self.in_the_run or self.plant.simulated_steps > 0:
            return False
        if self.refused_start is None:
            self.refused_start = (
                f"the coordinator {item.incarnation} runs step {item.step}, and this plant starts at step 0 without the building's state "
                f"after step {item.step - 1}: it does not step a building the run has left behind (start it while the coordinator waits "
                "for a plant, and it takes the record's last state)"
            )
            log.error("%s", self.refused_start)
        self.finished = True
        return True

    def followed(self) -> set[str]:
        """The coordinator incarnations the plant obeys (its steps, triggers, commands): the one whose
        steps it applies; once that one's token is gone (or before the first trigger), also any alive
        (one resumed in its place)."""
        followed = {self.driver} | (set() if self.driver in self.coordinators else self.coordinators)
        return followed - {None}

    def absorb(self, item) -> None:
        plant, scenario = self.plant, self.scenario
        if isinstance(item, Liveliness):
            (self.coordinators.add if item.alive else self.coordinators.discard)(item.incarnation)
            self.seen_coordinator |= item.alive
            if self.coordinators:
                self.lost_at = self.next_autonomous = None
            elif self.seen_coordinator and self.lost_at is None:
                log.warning("coordinator gone (or this plant's link is down); waiting %.0f s for it", self.faults.coordinator_wait_s)
                self.lost_at = time.monotonic()
                self.next_autonomous = self.lost_at + self.faults.plant_autonomous_after_s
        elif isinstance(item, RunControl):
            self.finished |= self.control.obeys(self.keys.run_control(), item, self.followed())
        elif isinstance(item, StepStart):
            if not self.control.obeys(self.keys.step_start(), item, self.followed()) or self.refuse_start(item):
                return
            # the step about to be triggered; or the step just applied, whose trigger overtook its start (they come through
            # different subscribers, and a building strategy decides at once): its forecasts are the same either way
            overtaken = item.step == plant.simulated_steps - 1 and item.incarnation == self.driver
            if not (item.step == plant.simulated_steps or overtaken) or item.step + scenario.horizon_steps > plant.disturbances.steps:
                return
            for rid in item.participants:
                if rid in plant.physics.room_ids:
                    forecast = PlantForecast(
                        sender=PLANT_SENDER,
                        incarnation=self.incarnation,
                        step=item.step,
                        iteration=0,
                        zone_id=rid,
                        start_time_s=item.step * scenario.sampling_s,
                        sampling_s=scenario.sampling_s,
                        series=forecast_series(scenario, plant.disturbances, rid, item.step),
                    )
                    self.session.put(
                        self.keys.plant_forecast(rid), encode(signed(self.control.run_key, self.keys.prefix, forecast)), **publication("plant_forecast")
                    )
        elif isinstance(item, PlantTrigger):
            if not self.control.obeys(self.keys.plant_trigger(), item, self.followed()) or self.refuse_start(item):
                return
            if item.step != plant.simulated_steps:
                log.warning("trigger for step %d ignored: the plant is at step %d", item.step, plant.simulated_steps)
                return
            rooms, signals = plant.simulate(item)
            self.driver = item.incarnation
            self.publish(item.step, rooms, signals)


def main(scenario: Scenario, config: zenoh.Config, steps: int, run_id: str | None = None) -> int:
    """Run the plant until the coordinator ends the run (or stays away longer than the scenario allows)."""
    keys = BusKeys(run_prefix(scenario, run_id))
    incarnation = new_incarnation()
    role = plant_role(keys, incarnation)
    plant = Plant(scenario, steps)
    inbox = Inbox(keys)
    with open_session(config) as session, ExitStack() as stack:
        stack.callback(plant.close)
        process = stack.enter_context(PlantProcess(plant, session, keys, incarnation, inbox))
        queryables = {keys.plant_history(): process.history.on_query, keys.plant_signals_history(): process.signals_history.on_query}
        declare_listeners(stack, session, role, inbox, queryables=queryables)
        process.resume_if_running()
        # last, so that whoever sees this token finds every subscriber above already declared
        declare_tokens(stack, session, role)
        stack.callback(inbox.report_rejections, "plant")
        process.run()
    return 1 if process.refused_start else 0
