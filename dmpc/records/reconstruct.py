"""A run rebuilt from its record (the format is in ``dmpc.records.record``), step by step as the
coordinator ran it: for ``dmpc inspect`` (``dmpc.records.inspection``) and for a coordinator resumed with
``--resume`` (``coordinator.resume``, ``Coordinator.restore``).

- :class:`RunIndex`: the record's decoded messages by step, iteration and zone.
- :func:`reconstruct_run`: timeseries.csv and iterations.csv rows, the building state and the ADMM
  state (a :class:`~.engine.StepEngine` fed the recorded answers and updates).
- :func:`reconstruct_events`: events.jsonl lines from the record.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..model.physics import INPUT_NAMES, BuildingPhysics, door_series_of
from ..plant.disturbances import disturbances_for
from ..plant.signals import Disturbances
from ..scenarios.schema import Scenario
from ..output.timeseries import timeseries_columns, timeseries_row
from ..coordinator.strategies import BUILDING_STRATEGIES
from ..coordinator.engine import ITERATION_COLUMNS, StepEngine, StepReport, ZoneAnswer, ZonePlanned, outcome_from_measurement
from ..messages import REASON_KINDS
from .record import LivelinessChange, Record, RecordedMessage


def applied_alone(measurement) -> bool:
    """Whether the plant applied this step on its own, with no coordinator alive (it marks every room)."""
    rooms = measurement.rooms.values()
    return bool(rooms) and all(room.kpi_increments.get("coordinator_absent", 0.0) > 0.5 for room in rooms)


@dataclass
class RunIndex:
    """The decoded messages of a record by what they are about; a later message replaces an earlier
    one with the same key, as in the coordinator's message table."""

    step_starts: dict[int, RecordedMessage] = field(default_factory=dict)
    iterations: dict[int, dict[int, RecordedMessage]] = field(default_factory=dict)  # step -> iteration -> update
    cca: dict[tuple[int, int, str], RecordedMessage] = field(default_factory=dict)  # (step, iteration, zone)
    temperatures: dict[tuple[int, int, str], RecordedMessage] = field(default_factory=dict)
    plans: dict[tuple[int, str], RecordedMessage] = field(default_factory=dict)  # (step, zone)
    forecasts: dict[tuple[int, str], RecordedMessage] = field(default_factory=dict)
    triggers: dict[int, RecordedMessage] = field(default_factory=dict)
    measurements: dict[int, RecordedMessage] = field(default_factory=dict)
    signals: dict[int, RecordedMessage] = field(default_factory=dict)  # what the zones were told was measured

    @classmethod
    def of(cls, record: Record) -> RunIndex:
        index = cls()
        for recorded in record.recorded_messages:
            m = recorded.message
            if m is None:
                continue
            match m.kind:
                case "step_start":
                    if m.step in index.step_starts and index.step_starts[m.step].message.incarnation != m.incarnation:
                        index._forget_unfinished(m.step)  # a resumed coordinator runs the step again
                    index.step_starts[m.step] = recorded
                case "coordinator_iteration":
                    index.iterations.setdefault(m.step, {})[m.iteration] = recorded
                case "zone_cca":
                    index.cca[(m.step, m.iteration, m.zone_id)] = recorded
                case "zone_temperature":
                    index.temperatures[(m.step, m.iteration, m.zone_id)] = recorded
                case "zone_plan":
                    index.plans[(m.step, m.zone_id)] = recorded
                case "plant_forecast":
                    index.forecasts[(m.step, m.zone_id)] = recorded
                case "plant_trigger":
                    index.triggers[m.step] = recorded
                case "plant_measurement":
                    index.measurements[m.step] = recorded
                case "plant_signals":
                    index.signals[m.step] = recorded
        return index

    def _forget_unfinished(self, step: int) -> None:
        self.iterations.pop(step, None)
        self.triggers.pop(step, None)
        for table in (self.cca, self.temperatures):
            for key in [k for k in table if k[0] == step]:
                del table[key]
        for key in [k for k in self.plans if k[0] == step]:
            del self.plans[key]


def recorded_disturbances(scenario: Scenario, index: RunIndex, steps: int, planned_steps: int) -> Disturbances:
    """The scenario's disturbances with the values the record holds put in for the first ``steps``
    intervals: outdoor temperature, facade irradiance and occupants as the plant applied them (its
    measurements), comfort bounds, illuminance set-points and doors as the zones were told (their
    forecasts' first interval). So the recomputed rows do not depend on how today's code reads the
    weather; the computed values remain only where the record has none (a room without a forecast)."""
    computed = disturbances_for(scenario, planned_steps + scenario.horizon_steps)
    arrays = {
        name: np.array(getattr(computed, name))
        for name in (
            "outdoor_temperature_K",
            "facade_irradiance_W_m2",
            "occupants",
            "illuminance_setpoint_lux",
            "comfort_lower_K",
            "comfort_upper_K",
            "door_open",
        )
    }
    for step in range(steps):
        for r, rid in enumerate(scenario.room_ids):
            applied = index.measurements[step].message.rooms[rid].disturbances
            arrays["outdoor_temperature_K"][step] = applied["outdoor_temperature_K"]
            arrays["facade_irradiance_W_m2"][r, step] = applied["facade_irradiance_W_m2"]
            arrays["occupants"][r, step] = applied["occupants"]
            forecast = index.forecasts.get((step, rid))
            if forecast is None:
                continue
            series = forecast.message.series
            for name in ("illuminance_setpoint_lux", "comfort_lower_K", "comfort_upper_K"):
                arrays[name][r, step] = series[name][0]
            for coupling in scenario.couplings_of(rid):
                values = door_series_of(series, scenario.couplings[coupling].rooms, coupling)
                arrays["door_open"][coupling, step] = 0.0 if values is None else values[0]
    return dataclasses.replace(computed, **arrays)


@dataclass(frozen=True)
class NashMismatch:
    """An iteration whose published Nash residual (Eq. 1) is not the one of the recorded trajectories:
    the coordinator decided without a trajectory that was on the bus (a zone's ZoneTemperature can
    reach the coordinator after its ZoneCca: they come through different subscribers), or against a
    stale one it kept because of such a miss in an earlier iteration."""

    step: int
    iteration: int
    published_K: float  # inf where the coordinator published None
    recorded_K: float
    zones: list[str]
    """Zones whose residual from the recorded trajectories alone exceeds the published one."""
    changed_decision: bool
    """Whether the recorded trajectories give the other convergence decision."""

    def describe(self) -> str:
        decision = "; with them it would have decided otherwise" if self.changed_decision else ""
        zones = f" ({', '.join(self.zones)} above it)" if self.zones else ""
        return (
            f"step {self.step} iteration {self.iteration}: published Nash residual {self.published_K:.6g} K, "
            f"the recorded trajectories give {self.recorded_K:.6g} K{zones}{decision}"
        )


@dataclass
class Reconstruction:
    timeseries: pd.DataFrame
    iterations: pd.DataFrame
    computation_s: float
    nash_mismatches: list[NashMismatch]
    state: np.ndarray | None = None
    """The building state at the end of the last step (every node)."""
    engine: StepEngine | None = None
    """The ADMM state after the last step, as the coordinator had it: the consensus variables
    (shifted once per step since their last update) and each zone's last room-air trajectory."""
    admitted: set[str] = field(default_factory=set)
    """Zones that took part in some step."""

    @property
    def trajectories(self) -> dict[str, np.ndarray]:
        """Each zone's last room-air trajectory, as the coordinator keeps it for the next Nash residual."""
        return self.engine.trajectories if self.engine else {}

    @property
    def global_cca(self) -> dict[str, np.ndarray]:
        return {c: s.z for c, s in self.engine.consensus.items()} if self.engine else {}

    @property
    def duals(self) -> dict[str, np.ndarray]:
        return {zone: lam for s in self.engine.consensus.values() for zone, lam in s.duals.items()} if self.engine else {}


def reconstruct_run(scenario: Scenario, index: RunIndex, steps: int, planned_steps: int, measured_only: Collection[int] = ()) -> Reconstruction:
    """timeseries.csv and iterations.csv rows of the first ``steps`` steps, and the computation time,
    from the recorded messages, the way ``Coordinator.decide`` / ``apply`` made them: the
    engine is given each iteration's recorded local copies and trajectories and the update the
    coordinator published (its global CCA, duals and decision), and computes the residuals per zone
    (Eq. 1, 12, 13); inputs, heat and discomfort come from the plant measurement
    (``outcome_from_measurement``). The Nash residuals use every recorded trajectory; where the
    coordinator published another one, a NashMismatch says so.

    Computation and iteration wall times are the record's receive times (step start to plant
    measurement; previous update to the iteration's last local copy), not the coordinator's clock.

    A step the plant applied alone (no coordinator alive: no trigger in the record) has no
    iterations; its rooms are under the fallback controller, or held, as its measurement says. So
    has a step of ``measured_only`` (one whose messages a damaged region of the record may hold):
    its row is what its measurement says the building did.
    """
    physics = BuildingPhysics(scenario)
    disturbances = recorded_disturbances(scenario, index, steps, planned_steps)
    state = physics.initial_state(physics.building_nodes)
    engine = StepEngine(scenario)
    admitted: set[str] = set()
    rows, iteration_rows = [], []
    mismatches: list[NashMismatch] = []
    computation_s = 0.0
    for step in range(steps):
        measured = index.measurements[step]
        if step not in index.triggers or step in measured_only:  # applied by the plant alone: the horizon moves on all the same
            engine.begin_step(step, [])
            outcome, applied, fallback = outcome_from_measurement(physics, measured.message, state)
            state = outcome.state
            report = StepReport(inputs=applied, fallback=set(fallback))
            rows.append(timeseries_row(scenario, physics, step, disturbances, report, outcome))
            continue
        started = index.step_starts.get(step)  # none in a building strategy's record made before it announced its steps
        if started is None or started.message.strategy in BUILDING_STRATEGIES:
            engine.begin_step(step, [])
            report = building_step_report(physics, index.triggers[step].message)
            outcome, applied, fallback = outcome_from_measurement(physics, measured.message, state)
            state = outcome.state
            report.inputs = applied
            report.fallback |= fallback
            report.computation_s = measured.m - (started or index.triggers[step]).m
            computation_s += report.computation_s
            rows.append(timeseries_row(scenario, physics, step, disturbances, report, outcome))
            continue
        admitted.update(started.message.participants)
        engine.begin_step(step, started.message.participants)
        iteration_started = started.m
        for k, recorded_update in sorted(index.iterations.get(step, {}).items()):
            update = recorded_update.message
            cca = {z: index.cca[(step, k, z)] for z in update.duals}  # the coordinator sends a dual to exactly the zones that answered
            answered_at = max((c.m for c in cca.values()), default=iteration_started)
            answers = {
                z: ZoneAnswer.from_messages(c.message, index.temperatures[(step, k, z)].message if (step, k, z) in index.temperatures else None)
                for z, c in cca.items()
            }
            result = engine.iterate(k, answers, wall_s=answered_at - iteration_started, recorded=update)
            mismatch = nash_mismatch(scenario, step, k, result.per_zone, bool(result.answered), update)
            if mismatch is not None:
                mismatches.append(mismatch)
            iteration_started = recorded_update.m
        trigger = index.triggers[step].message
        report = engine.finish({rid: ZonePlanned.from_message(index.plans[(step, rid)].message) for rid in physics.room_ids if rid in trigger.zone_inputs})
        report.cca_global = dict(trigger.cca_mass_flow_kg_s)  # as the plant was sent them
        iteration_rows += report.iteration_rows
        outcome, applied, fallback = outcome_from_measurement(physics, measured.message, state)
        state = outcome.state
        report.inputs = applied
        report.fallback |= fallback
        report.computation_s = measured.m - started.m
        computation_s += report.computation_s
        rows.append(timeseries_row(scenario, physics, step, disturbances, report, outcome))
    columns = timeseries_columns(scenario, physics, disturbances, state)
    return Reconstruction(
        pd.DataFrame(rows, columns=columns), pd.DataFrame(iteration_rows, columns=ITERATION_COLUMNS), computation_s, mismatches, state, engine, admitted
    )


def building_step_report(physics: BuildingPhysics, trigger) -> StepReport:
    """A step a building strategy decided in the coordinator (rule-based, centralized): what its
    trigger says (the circuits' flows, the planned air, the rooms under the fallback); its solve's
    statistics and estimated heat gains never went on the bus."""
    return StepReport(
        inputs=np.zeros((len(physics.room_ids), len(INPUT_NAMES))),
        cca_global=dict(trigger.cca_mass_flow_kg_s),
        predicted_air_K=dict(trigger.planned_air_K),
        fallback=set(trigger.fallback_zones),
    )


def nash_mismatch(
    scenario: Scenario, step: int, iteration: int, per_zone: dict[str, tuple[float, float, float]], answered: bool, update
) -> NashMismatch | None:
    """The NashMismatch of one recorded iteration, if the recorded trajectories give another Nash
    residual than the coordinator published (``update``)."""
    # the coordinator publishes None for an infinite Nash residual (a zone without a previous trajectory)
    nash_max = update.nash_residual_K if update.nash_residual_K is not None else float("inf")
    recorded_nash = {z: values[1] for z, values in per_zone.items() if not np.isnan(values[1])}
    recorded_max = max(recorded_nash.values(), default=0.0)
    if np.isclose(recorded_max, nash_max, rtol=1e-9, atol=1e-12) or (np.isinf(recorded_max) and np.isinf(nash_max)):
        return None
    admm = scenario.admm
    would_converge = (
        answered
        and update.primal_residual_kg_s < admm.primal_threshold
        and update.dual_residual_kg_s < admm.dual_threshold
        and recorded_max < admm.nash_threshold
    )
    return NashMismatch(
        step,
        iteration,
        nash_max,
        recorded_max,
        sorted(z for z, value in recorded_nash.items() if value > nash_max * (1 + 1e-9)),
        would_converge != (update.status == "converged"),
    )


def reconstruct_events(record: Record) -> list[dict]:
    """events.jsonl lines from the record: processes joining, leaving and rejoining (liveliness),
    zones that missed an iteration, solver failures, rooms under fallback, a coordinator resumed,
    the steps the plant applied alone, and per step and reason
    one ``message_rejected`` with its count. ``step`` is the MPC step under way when the frame
    arrived (plant measurements recorded before it)."""
    events: list[dict] = []
    incarnations: dict[str, set[str]] = {}
    timed_out: set[tuple[int, str]] = set()
    rejections: dict[tuple[int, str], dict] = {}
    step = 0
    for item in record.timeline():
        if isinstance(item, LivelinessChange):
            role = item.kind.removesuffix("_alive")
            subject = item.zone_id or role
            if item.alive:
                event = f"{role}_rejoined" if incarnations.get(subject) else f"{role}_joined"
                incarnations.setdefault(subject, set()).add(item.incarnation)
            else:
                event = f"{role}_left"
            events.append({"time": item.t, "step": step, "event": event, "zone": item.zone_id, "incarnation": item.incarnation})
        elif isinstance(item, dict) and "rejected" in item:  # rejections counted, not recorded
            for reason, count in item["rejected"].items():
                if reason not in REASON_KINDS:  # payloads on foreign keys
                    continue
                if (step, reason) not in rejections:
                    rejections[(step, reason)] = {"time": item["t"], "step": step, "event": "message_rejected", "zone": None, "reason": reason, "count": 0}
                    events.append(rejections[(step, reason)])
                rejections[(step, reason)]["count"] += count
        elif isinstance(item, dict) and "resumed" in item:
            events.append({"time": item["t"], "step": item["resumed"], "event": "coordinator_resumed", "zone": None, "incarnation": item["incarnation"]})
        elif isinstance(item, RecordedMessage):
            recorded = item
            m = recorded.message
            if recorded.rejection is not None:
                reason = recorded.rejection.reason_kind
                if (step, reason) not in rejections:
                    rejections[(step, reason)] = {
                        "time": recorded.t,
                        "step": step,
                        "event": "message_rejected",
                        "zone": None,
                        "reason": reason,
                        "count": 0,
                        "first_key": recorded.key,
                    }
                    events.append(rejections[(step, reason)])
                rejections[(step, reason)]["count"] += 1
            elif m is None:
                continue
            elif m.kind == "plant_measurement":
                step = m.step + 1
                if applied_alone(m):
                    events.append({"time": recorded.t, "step": m.step, "event": "plant_alone", "zone": None})
                    events += [
                        {"time": recorded.t, "step": m.step, "event": "fallback", "zone": zone}
                        for zone, room in sorted(m.rooms.items())
                        if room.kpi_increments.get("fallback", 0.0) > 0.5
                    ]
            elif m.kind == "zone_cca" and not m.solver_success:
                events.append(
                    {"time": recorded.t, "step": m.step, "event": "solver_failure", "zone": m.zone_id, "iteration": m.iteration, "status": m.solver_status}
                )
            elif m.kind == "coordinator_iteration":
                for zone in m.missing_zones:
                    if (m.step, zone) not in timed_out:
                        timed_out.add((m.step, zone))
                        events.append({"time": recorded.t, "step": m.step, "event": "zone_timed_out", "zone": zone, "iteration": m.iteration})
            elif m.kind == "plant_trigger":
                events += [{"time": recorded.t, "step": m.step, "event": "fallback", "zone": zone} for zone in m.fallback_zones]
    # by step, stably: a measurement fetched from the plant's history while it stepped on alone can be
    # recorded after a later step's, which came live
    events.sort(key=lambda event: event["step"])
    return events
