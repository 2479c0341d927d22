"""What the dashboard's page shows, folded from the run's bus messages: :class:`RunView`.

One fold for every source: the live bus feed (:mod:`.feed`) and a record read back (:mod:`.sources`)
give it the same decoded messages and liveliness changes in the same order, so a running building
and its record look the same on the page. A finished run directory without a record gives its
``timeseries.csv`` rows instead (:meth:`RunView.add_step`), the same :class:`StepSummary` a plant
measurement makes.

Everything the page receives is a pydantic model here (``model_dump_json``), in a compact form for
96 zones: the rooms' values of a step are lists in :attr:`RunInfo.rooms` order, and values are rounded
to what a chart can show.

Not thread-safe by itself: its owner holds :attr:`RunView.lock` around every call (the feed's fold
thread writes, the web server's handlers read).
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from ..messages import (
    BusMessage,
    CoordinatorIteration,
    PlantForecast,
    PlantMeasurement,
    PlantTrigger,
    RunControl,
    StepStart,
    ZoneCca,
    ZoneTemperature,
)
from ..model.physics import INPUT_NAMES
from ..scenarios.schema import Scenario

MAX_EVENTS = 500
"""Events the page is sent at most (the newest): a long run's joins and fallbacks, not a log."""

ZoneStatusName = Literal["waiting", "mpc", "fallback", "timed_out", "left", "rejoined"]
"""waiting: no token seen yet; mpc: under its agent (or the coordinator's, in a rule-based or centralized run); fallback: its room runs the fallback controller
(no agent, or not admitted yet); timed_out: left out of the current step for a missed deadline;
left: its agent's token went away; rejoined: a new incarnation is back, until its next step under MPC."""


def rounded(value: float | None, digits: int = 4) -> float | None:
    """A value as the page needs it: rounded (the JSON of a 96-zone step stays small); None stays None."""
    return None if value is None else round(float(value), digits)


# -- what the page receives ---------------------------------------------------------------------
class _Page(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a misspelt field is an error here, not a value the page never gets


class RoomInfo(_Page):
    id: str
    circuit: str | None = Field(description="Its CCA circuit, None for a room on none")
    neighbours: list[str]
    agent: bool = Field(description="Whether an agent controls it from the start (the scenario's mpc_rooms)")


class RunInfo(_Page):
    """The run the page shows."""

    source: Literal["live", "record", "run directory"]
    location: str = Field(description="The bus prefix of a live run, else the path read")
    scenario: str
    strategy: str | None
    rooms: list[RoomInfo]
    circuits: list[str]
    sampling_s: float
    horizon_steps: int
    planned_steps: int | None = Field(description="MPC steps the run was asked for; None when not known (a live run without --days)")
    start: str = Field(description="Local date and time of step 0, ISO 8601")
    inputs: list[str] = Field(default=list(INPUT_NAMES), description="Input names, the keys of StepSummary.inputs")


class StepSummary(_Page):
    """One finished MPC step: the values of its timeseries.csv row that the page draws. Room lists
    are in RunInfo.rooms order; None where the source does not say (no band for a room without a forecast)."""

    step: int
    time_s: float = Field(description="Simulated time at the step's start, s since the run start")
    outdoor_K: float | None
    air_K: list[float | None] = Field(description="Room-air temperature at the end of the step, K")
    lower_K: list[float | None] = Field(description="Comfort band over the step, K")
    upper_K: list[float | None]
    fallback: list[bool] = Field(description="Whether the room ran the fallback controller")
    discomfort_Kh: list[float | None]
    inputs: dict[str, list[float | None]] = Field(description="Input name -> applied value per room")
    cca_global_kg_s: dict[str, float | None] = Field(description="Circuit -> applied global CCA mass flow, kg/s")
    iterations: int = Field(description="ADMM iterations of the step (0: applied without the coordinator)")
    primal_residual: float | None
    dual_residual: float | None
    nash_residual: float | None


class IterationResiduals(_Page):
    iteration: int
    primal_residual: float | None
    dual_residual: float | None
    nash_residual: float | None
    status: str
    missing: list[str]


class StepDetail(_Page):
    """What the zones and the coordinator said in one step, as of its latest iteration: the page's
    predicted trajectories and CCA consensus. Per interval of the horizon from the step's start."""

    step: int
    iteration: int = Field(description="The latest iteration heard of (0: the step has only started)")
    status: str = Field(description="running, continue, converged or cap_reached")
    participants: list[str]
    initial_K: dict[str, float] = Field(default_factory=dict, description="Zone -> measured room-air temperature the prediction starts from, K")
    heat_gain_W: dict[str, float] = Field(
        default_factory=dict, description="Zone -> the unmeasured heat gain on its air its estimator believes the model misses (offset-free estimation), W"
    )
    predicted_K: dict[str, list[float]] = Field(default_factory=dict, description="Zone -> predicted room-air temperature at each interval's end, K")
    lower_K: dict[str, list[float]] = Field(default_factory=dict, description="Zone -> its forecast comfort band, K")
    upper_K: dict[str, list[float]] = Field(default_factory=dict)
    cca_local_kg_s: dict[str, list[float]] = Field(default_factory=dict, description="Zone -> its local copy of its circuit's CCA flow, kg/s")
    cca_global_kg_s: dict[str, list[float]] = Field(default_factory=dict, description="Circuit -> global CCA flow (Eq. 10), kg/s")
    residuals: list[IterationResiduals] = Field(default_factory=list)


class ZoneState(_Page):
    status: ZoneStatusName
    since_step: int


class DashEvent(_Page):
    """An event as events.jsonl has it (zone_joined, zone_left, zone_rejoined, zone_timed_out,
    fallback, solver_failure, ...), numbered in the order seen."""

    seq: int
    time: float | None
    step: int | None
    event: str
    zone: str | None = None
    detail: str = ""


class Tally(_Page):
    """The KPIs so far, added up from the finished steps (a finished run's kpis.json is sent beside)."""

    steps: int = 0
    discomfort_Kh: float = 0.0
    discomfort_Kh_by_room: list[float] = Field(default_factory=list)
    fallback_steps_by_room: list[int] = Field(default_factory=list)
    iterations_mean: float | None = None
    iterations_max: int = 0
    solver_failures: int = 0
    messages_rejected: int = 0


class Update(_Page):
    """What changed since the last update: the page applies it to what it has (steps by their index,
    events by ``seq``, the rest replaced), so an update seen twice does no harm."""

    type: Literal["update"] = "update"
    steps: list[StepSummary] = Field(default_factory=list)
    live: StepDetail | None = None
    zones: dict[str, ZoneState] | None = None
    events: list[DashEvent] = Field(default_factory=list)
    tally: Tally | None = None
    ended: bool = False
    finished: list[StepDetail] = Field(
        default_factory=list, description="The final detail of each step that ended since the last update (the live one is sent at a bounded rate)"
    )


class Snapshot(_Page):
    """Everything the page shows: the first message of every event stream."""

    type: Literal["snapshot"] = "snapshot"
    run: RunInfo
    steps: list[StepSummary]
    live: StepDetail | None
    zones: dict[str, ZoneState]
    events: list[DashEvent]
    tally: Tally
    kpis: dict | None = Field(default=None, description="A finished run's kpis.json")
    ended: bool


# -- the fold -----------------------------------------------------------------------------------
def run_info(scenario: Scenario, source: str, location: str, strategy: str | None, planned_steps: int | None) -> RunInfo:
    rooms = [
        RoomInfo(id=rid, circuit=(c.id if (c := scenario.circuit_of(rid)) else None), neighbours=scenario.neighbours_of(rid), agent=rid in scenario.agent_rooms)
        for rid in scenario.room_ids
    ]
    return RunInfo(
        source=source,
        location=location,
        scenario=scenario.name,
        strategy=strategy,
        rooms=rooms,
        circuits=[c.id for c in scenario.cca_circuits],
        sampling_s=scenario.sampling_s,
        horizon_steps=scenario.horizon_steps,
        planned_steps=planned_steps,
        start=scenario.start.isoformat(),
    )


class RunView:
    """The page's state of one run, folded message by message (see the module's docstring)."""

    def __init__(self, info: RunInfo, kpis: dict | None = None):
        self.info = info
        self.kpis = kpis
        self.lock = threading.Lock()
        self.room_ids = [r.id for r in info.rooms]
        self._room_index = {rid: i for i, rid in enumerate(self.room_ids)}
        self.steps: dict[int, StepSummary] = {}
        self.details: dict[int, StepDetail] = {}
        """Each step's detail as its last iteration left it (a finished step's, kept for the time slider)."""
        self.live: StepDetail | None = None
        self.zones: dict[str, ZoneState] = {rid: ZoneState(status="waiting", since_step=0) for rid in self.room_ids}
        self.events: deque[DashEvent] = deque(maxlen=MAX_EVENTS)
        self.ended = False
        self._forecasts: dict[str, tuple[int, list[float], list[float]]] = {}  # zone -> its latest forecast: step, band over the horizon
        self._triggers: dict[int, PlantTrigger] = {}
        self._incarnations: dict[str, set[str]] = {}  # zone, "coordinator", "plant" -> incarnations seen
        self._timed_out: set[tuple[int, str]] = set()
        self._seq = 0
        self._rejected = 0
        self._solver_failures = 0
        self._changed_steps: list[int] = []
        self._new_events: list[DashEvent] = []
        self._zones_changed = False
        self._live_changed = False

    @property
    def step_now(self) -> int:
        """The MPC step under way: the one after the last finished one."""
        return max(self.steps) + 1 if self.steps else 0

    # -- inputs ----------------------------------------------------------------------------
    def absorb(self, message: BusMessage, time: float | None = None) -> None:
        """Fold one decoded bus message, received at ``time`` (``time.time()``)."""
        match message:
            case StepStart():
                self._step_started(message)
            case PlantForecast():
                self._forecast(message)
            case ZoneTemperature():
                detail = self._detail_of(message.step)
                if detail is not None:
                    detail.initial_K[message.zone_id] = rounded(message.initial_K)
                    if message.heat_gain_W is not None:
                        detail.heat_gain_W[message.zone_id] = rounded(message.heat_gain_W, 1)
                    # Radau collocation ends each interval on its last point: the interval-end temperature
                    detail.predicted_K[message.zone_id] = [rounded(v) for v in message.trajectory_K[:, -1]]
                    self._live_changed = True
            case ZoneCca():
                detail = self._detail_of(message.step)
                if detail is not None:
                    detail.cca_local_kg_s[message.zone_id] = [rounded(v, 6) for v in message.mass_flow_kg_s]
                    self._live_changed = True
                if not message.solver_success:
                    self._solver_failures += 1
                    self._event(time, message.step, "solver_failure", message.zone_id, f"iteration {message.iteration}: {message.solver_status}")
            case CoordinatorIteration():
                self._iteration(message, time)
            case PlantTrigger():
                self._triggers[message.step] = message
                for zone in message.fallback_zones:
                    if zone in self.zones and self.zones[zone].status != "fallback":  # news when a room falls back, not every step it stays
                        self._event(time, message.step, "fallback", zone)
                    self._set_zone(zone, "fallback", message.step)
            case PlantMeasurement():
                self._measured(message, time)
            case RunControl():
                self.ended = True
                self._event(time, self.step_now, "run_" + message.command, None, message.reason)

    def liveliness(self, kind: str, zone_id: str | None, incarnation: str, alive: bool, time: float | None = None) -> None:
        """A liveliness change: ``kind`` zone_alive, coordinator_alive or plant_alive."""
        role = kind.removesuffix("_alive")
        subject = zone_id or role
        seen = self._incarnations.setdefault(subject, set())
        if alive:
            event = f"{role}_rejoined" if seen and incarnation not in seen else f"{role}_joined"
            if incarnation in seen:
                return  # the same token again (history and live report it twice)
            seen.add(incarnation)
        else:
            event = f"{role}_left"
        self._event(time, self.step_now, event, zone_id, incarnation[:8])
        if zone_id in self.zones:
            status = self.zones[zone_id].status
            if not alive:
                self._set_zone(zone_id, "left", self.step_now)
            elif event.endswith("rejoined"):
                self._set_zone(zone_id, "rejoined", self.step_now)
            elif status == "waiting":
                self._set_zone(zone_id, "fallback", self.step_now)  # alive, not yet admitted to a step

    def rejected(self, count: int = 1) -> None:
        """Payloads that did not decode (counted by the feed)."""
        self._rejected += count

    def add_step(self, summary: StepSummary) -> None:
        """A finished step from another source than the bus (a run directory's timeseries.csv row)."""
        self.steps[summary.step] = summary
        self._changed_steps.append(summary.step)
        for rid, fallback in zip(self.room_ids, summary.fallback):
            self._set_zone(rid, "fallback" if fallback else "mpc", summary.step)

    def add_event(self, event: dict) -> None:
        """An events.jsonl line (a run directory without a record)."""
        known = {"time", "step", "event", "zone"}
        detail = ", ".join(f"{k} {v}" for k, v in event.items() if k not in known and v not in (None, ""))
        self._event(event.get("time"), event.get("step"), str(event.get("event")), event.get("zone"), detail)

    # -- the fold --------------------------------------------------------------------------
    def _detail_of(self, step: int) -> StepDetail | None:
        if self.live is not None and self.live.step == step:
            return self.live
        return self.details.get(step)

    def _step_started(self, message: StepStart) -> None:
        self.live = StepDetail(
            step=message.step,
            iteration=0,
            status="running",
            participants=list(message.participants),
            cca_global_kg_s={c: [rounded(v, 6) for v in z] for c, z in message.global_cca_kg_s.items()},
        )
        self.details[message.step] = self.live
        # the rooms left out fall back: the step's trigger says so (PlantTrigger.fallback_zones)
        for rid in message.participants:
            if rid in self.zones and self.zones[rid].status != "left":
                self._set_zone(rid, "mpc", message.step)
        self._live_changed = True

    def _forecast(self, message: PlantForecast) -> None:
        lower, upper = message.series.get("comfort_lower_K"), message.series.get("comfort_upper_K")
        if lower is None or upper is None or not len(lower):
            return
        band = [rounded(v) for v in lower], [rounded(v) for v in upper]
        known = self._forecasts.get(message.zone_id)
        if known is None or known[0] <= message.step:
            self._forecasts[message.zone_id] = (message.step, *band)
        detail = self._detail_of(message.step)
        if detail is not None:
            detail.lower_K[message.zone_id], detail.upper_K[message.zone_id] = band
            self._live_changed = True

    def _band(self, zone: str, step: int) -> tuple[float | None, float | None]:
        """The room's comfort band over ``step``, from its latest forecast whose horizon covers the step
        (a room that fell back keeps its band). A room with none (no agent) takes another room's: the
        band is the building's, one occupancy schedule for every room (``plant/signals.py``).
        (None, None) when no forecast covers the step."""
        for known in (self._forecasts.get(zone), *self._forecasts.values()):
            if known is not None and 0 <= step - known[0] < len(known[1]):
                return known[1][step - known[0]], known[2][step - known[0]]
        return None, None

    def _iteration(self, message: CoordinatorIteration, time: float | None) -> None:
        detail = self._detail_of(message.step)
        if detail is None:  # the step started before this dashboard did
            detail = self.live = self.details[message.step] = StepDetail(step=message.step, iteration=0, status="running", participants=list(message.duals))
        detail.iteration = max(detail.iteration, message.iteration)
        detail.status = message.status
        detail.cca_global_kg_s = {c: [rounded(v, 6) for v in z] for c, z in message.global_cca_kg_s.items()}
        detail.residuals = [r for r in detail.residuals if r.iteration != message.iteration] + [
            IterationResiduals(
                iteration=message.iteration,
                primal_residual=message.primal_residual_kg_s,
                dual_residual=message.dual_residual_kg_s,
                nash_residual=message.nash_residual_K,
                status=message.status,
                missing=list(message.missing_zones),
            )
        ]
        for zone in message.missing_zones:
            if (message.step, zone) not in self._timed_out:
                self._timed_out.add((message.step, zone))
                self._event(time, message.step, "zone_timed_out", zone, f"iteration {message.iteration}")
                self._set_zone(zone, "timed_out", message.step)
        self._live_changed = True

    def _measured(self, message: PlantMeasurement, time: float | None) -> None:
        step = message.step
        band = {rid: self._band(rid, step) for rid in self.room_ids}
        detail = self.details.get(step)
        trigger = self._triggers.get(step)
        rooms = [message.rooms.get(rid) for rid in self.room_ids]
        last = max(detail.residuals, key=lambda r: r.iteration) if detail and detail.residuals else None
        outdoor = next((room.disturbances.get("outdoor_temperature_K") for room in rooms if room is not None), None)
        summary = StepSummary(
            step=step,
            time_s=step * self.info.sampling_s,
            outdoor_K=rounded(outdoor),
            air_K=[rounded(room.air_temperature_K) if room else None for room in rooms],
            lower_K=[band[rid][0] for rid in self.room_ids],
            upper_K=[band[rid][1] for rid in self.room_ids],
            fallback=[bool(room and room.kpi_increments.get("fallback", 0.0) > 0.5) for room in rooms],
            discomfort_Kh=[rounded(room.kpi_increments.get("discomfort_Kh"), 6) if room else None for room in rooms],
            inputs={name: [rounded(room.applied_inputs.get(name), 6) if room else None for room in rooms] for name in self.info.inputs},
            cca_global_kg_s={c: rounded(v, 6) for c, v in trigger.cca_mass_flow_kg_s.items()} if trigger else {},
            iterations=detail.iteration if detail and trigger else 0,
            primal_residual=last.primal_residual if last else None,
            dual_residual=last.dual_residual if last else None,
            nash_residual=last.nash_residual if last else None,
        )
        self.steps[step] = summary
        self._changed_steps.append(step)
        if trigger is None and all(room is None or room.kpi_increments.get("coordinator_absent", 0.0) > 0.5 for room in rooms):
            self._event(time, step, "plant_alone", None)
        # the live detail stays: the page shows the last step's predictions until the next step starts
        self._live_changed = True

    def _event(self, time: float | None, step: int | None, event: str, zone: str | None = None, detail: str = "") -> None:
        self._seq += 1
        dash = DashEvent(seq=self._seq, time=time, step=step, event=event, zone=zone, detail=detail)
        self.events.append(dash)
        self._new_events.append(dash)

    def _set_zone(self, zone: str, status: ZoneStatusName, step: int) -> None:
        if zone in self.zones and self.zones[zone].status != status:
            self.zones[zone] = ZoneState(status=status, since_step=step)
            self._zones_changed = True

    # -- outputs ---------------------------------------------------------------------------
    def tally(self) -> Tally:
        steps = [self.steps[j] for j in sorted(self.steps)]
        n = len(self.room_ids)
        by_room = [sum(s.discomfort_Kh[r] or 0.0 for s in steps) for r in range(n)]
        coordinated = [s.iterations for s in steps if s.iterations > 0]
        return Tally(
            steps=len(steps),
            discomfort_Kh=rounded(sum(by_room), 6),
            discomfort_Kh_by_room=[rounded(v, 6) for v in by_room],
            fallback_steps_by_room=[sum(int(s.fallback[r]) for s in steps) for r in range(n)],
            iterations_mean=rounded(sum(coordinated) / len(coordinated), 3) if coordinated else None,
            iterations_max=max(coordinated, default=0),
            solver_failures=self._solver_failures,
            messages_rejected=self._rejected,
        )

    def snapshot(self) -> Snapshot:
        """Everything, for a page that connects; what changed so far is no longer news to it."""
        return Snapshot(
            run=self.info,
            steps=[self.steps[j] for j in sorted(self.steps)],
            live=self.live,
            zones=dict(self.zones),
            events=list(self.events),
            tally=self.tally(),
            kpis=self.kpis,
            ended=self.ended,
        )

    def has_news(self, include_live: bool = True) -> bool:
        return bool(self._changed_steps or self._new_events or self._zones_changed or (include_live and self._live_changed))

    def take_update(self, include_live: bool = True) -> Update | None:
        """What changed since the last update (None: nothing). ``include_live`` False keeps a changed
        live detail for a later update (the feed sends the bulky detail at a bounded rate)."""
        if not self.has_news(include_live):
            return None
        update = Update(
            steps=[self.steps[j] for j in sorted(set(self._changed_steps))],
            finished=[self.details[j] for j in sorted(set(self._changed_steps)) if j in self.details],
            live=self.live if include_live and self._live_changed else None,
            zones=dict(self.zones) if self._zones_changed else None,
            events=list(self._new_events),
            tally=self.tally() if self._changed_steps or self._new_events else None,
            ended=self.ended,
        )
        self._changed_steps, self._new_events, self._zones_changed = [], [], False
        if include_live:
            self._live_changed = False
        return update

    @property
    def live_changed(self) -> bool:
        return self._live_changed
