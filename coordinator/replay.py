"""Using a run record after the run (the format is in ``coordinator.record``; the run rebuilt from
it, step by step, in ``coordinator.reconstruct``).

- :func:`inspect_record`: what the record holds (scenario, steps, messages per kind, rejected
  payloads, events from the liveliness changes) and the run's time series, iterations and KPIs
  recomputed from the recorded messages the way the coordinator computed them;
  :func:`export_run_dir` writes them as a run directory.
- :func:`republish`: every recorded message again, in order, with the recorded spacing scaled,
  under another prefix, so a dashboard or a debugging subscriber sees the run as it happened.
- :func:`check_record`: the recorded scenario re-run in this process (``run_closed_loop``, the
  distributed strategy), compared step by step with the recorded applied inputs and measured air.
- :func:`resolve_zone`: one zone subproblem solved again, cold, from the inputs it had in one
  recorded iteration, compared with the answer it published.

Over 400 lines because it holds four tools on one record index: they go into a package of their
own, with the record, when the layout is reorganised (issue 10, item 3).
"""

from __future__ import annotations

import copy
import datetime as dt
import json
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import zenoh

from ..agents.process import ForecastWindow
from ..agents.zone import ZoneController
from ..messages import BusKeys
from ..plant.kpis import compute_kpis
from ..model.physics import INPUT_NAMES, BuildingPhysics
from ..scenarios.schema import Scenario, scenario_from_dict
from .admm import shift_horizon
from .closed_loop import run_closed_loop
from .reconstruct import NashMismatch, RunIndex, reconstruct_events, reconstruct_run
from .reconstruct import applied_alone  # noqa: F401 (resume.py before Coordinator.restore imports it from here)
from .record import Record
from .rundir import format_kpi_summary, write_run_dir

DEFAULT_TOLERANCE = 1e-4
"""replay --check: largest accepted difference, in K for air temperatures and in each input's unit."""


# -- inspect -------------------------------------------------------------------------------------
@dataclass
class Inspection:
    """What :func:`inspect_record` found in a record."""

    record: Record
    scenario: Scenario
    complete_steps: int
    messages_by_kind: dict[str, int]
    bytes_by_kind: dict[str, int]
    rejected_by_reason: dict[str, int]
    foreign_messages: int
    """Messages on keys outside the bus contract (e.g. a replay published under the run's prefix)."""
    events: list[dict]
    timeseries: pd.DataFrame
    iterations: pd.DataFrame
    kpis: dict
    nash_mismatches: list[NashMismatch]


def inspect_record(record: Record) -> Inspection:
    scenario = record.scenario()
    index = RunIndex.of(record)
    complete = record.complete_steps
    kinds: Counter[str] = Counter()
    sizes: Counter[str] = Counter()
    rejected: Counter[str] = Counter()
    foreign = 0
    for recorded in record.recorded_messages:
        if recorded.kind is None:
            foreign += 1
        elif recorded.rejection is not None:
            rejected[recorded.rejection.reason_kind] += 1
        else:
            kinds[recorded.kind] += 1
            sizes[recorded.kind] += len(recorded.payload)
    run = reconstruct_run(scenario, index, complete, record.planned_steps)
    kpis = compute_kpis(run.timeseries, run.iterations, scenario, "distributed", run.computation_s,
                        extra={"processes": "multiprocess", "messages_rejected": dict(rejected),
                               "recomputed_from": str(record.path)})
    return Inspection(record, scenario, complete, dict(kinds.most_common()), dict(sizes), dict(rejected), foreign,
                      reconstruct_events(record), run.timeseries, run.iterations, kpis, run.nash_mismatches)


def export_run_dir(inspection: Inspection, out_dir: str | Path, plots: bool = True) -> Path:
    """The run directory files (timeseries.csv, iterations.csv, events.jsonl, kpis.json, plots/)
    recomputed from the record."""
    return write_run_dir(out_dir, inspection.scenario, "distributed", inspection.timeseries, inspection.iterations,
                         inspection.events, inspection.kpis, plots=plots)


def _kilobytes(size: int) -> str:
    return f"{size / 1000:,.1f} kB"


def format_inspection(inspection: Inspection, max_events: int = 40) -> str:
    record, sc = inspection.record, inspection.scenario
    header = record.header
    tail = f"torn tail of {record.torn_tail_bytes} bytes after the last whole frame (skipped)" if record.torn_tail_bytes else "no torn tail"
    started = dt.datetime.fromtimestamp(header["started_at"]).isoformat(timespec="seconds")
    last_sync = record.last_sync
    per_step = record.size_bytes / inspection.complete_steps if inspection.complete_steps else float("nan")
    lines = [
        f"record    {record.path}: {record.size_bytes:,} bytes, {len(record.frames) + 1} frames, {tail}",
        f"scenario  {sc.name}: {len(sc.rooms)} zones ({', '.join(sc.room_ids)}), {sc.sampling_s:g} s sampling, "
        f"horizon {sc.horizon_steps} intervals",
        f"run       prefix {header['prefix']}, run id {header['run_id']}, recording started {started}",
        f"steps     {inspection.complete_steps} of {record.planned_steps} completed"
        + (f", synced to disk after step {last_sync}" if last_sync is not None else ", never synced")
        + (f", {_kilobytes(int(per_step))} of record per step" if inspection.complete_steps else ""),
        "messages",
    ]
    for kind, count in inspection.messages_by_kind.items():
        lines.append(f"  {kind:<22} {count:>7}  {_kilobytes(inspection.bytes_by_kind[kind]):>11}")
    if inspection.foreign_messages:
        lines.append(f"  {'(keys outside the contract)':<22} {inspection.foreign_messages:>7}")
    rejected = ", ".join(f"{reason} {count}" for reason, count in sorted(inspection.rejected_by_reason.items()))
    lines.append(f"rejected  {rejected or 'none'}")
    lines.append("events")
    origin = header["started_at"]
    for event in inspection.events[:max_events]:
        details = {k: v for k, v in event.items() if k not in ("time", "step", "event", "zone")}
        detail_text = " ".join(f"{k}={v}" for k, v in details.items())
        lines.append(f"  +{event['time'] - origin:8.3f} s  step {event['step']:>4}  {event['event']:<20} "
                     f"{event['zone'] or '':<10} {detail_text}".rstrip())
    if len(inspection.events) > max_events:
        lines.append(f"  ... {len(inspection.events) - max_events} more (all of them: inspect --export DIR, events.jsonl)")
    if inspection.nash_mismatches:
        lines.append("Nash residuals the coordinator published that the recorded trajectories do not give")
        lines += [f"  {mismatch.describe()}" for mismatch in inspection.nash_mismatches]
    lines.append("KPIs recomputed from the record")
    lines += ["  " + line for line in format_kpi_summary(inspection.kpis).splitlines()]
    return "\n".join(lines)


# -- republish ---------------------------------------------------------------------------------
@dataclass
class Republished:
    prefix: str
    messages: int
    liveliness_changes: int
    recorded_span_s: float
    elapsed_s: float


def replay_prefix(record: Record, suffix: str) -> str:
    """The default prefix of a replay: ``<recorded prefix>/replay-<suffix>``."""
    return BusKeys(f"{record.header['prefix']}/replay-{suffix}").prefix


def republish(record: Record, session: zenoh.Session, prefix: str, speed: float | None = 1.0) -> Republished:
    """Publish every recorded message again, in record order, under ``prefix`` instead of the recorded
    one; the recorded liveliness tokens appear and go away under it too. ``speed`` scales the
    recorded spacing by 1/speed; None publishes as fast as the bus takes them."""
    if speed is not None and not speed > 0:
        raise ValueError(f"replay speed must be positive, got {speed}")
    old = record.header["prefix"]
    new = BusKeys(prefix).prefix
    frames = [f for f in record.frames if "payload" in f or "alive" in f]
    tokens: dict[str, zenoh.LivelinessToken] = {}
    messages = changes = 0
    origin = frames[0]["m"] if frames else 0.0
    started = time.monotonic()
    try:
        for frame in frames:
            if speed is not None:
                delay = started + (frame["m"] - origin) / speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)  # the recorded spacing, scaled
            key = new + frame["key"][len(old):]  # the recorder records keys under its prefix only
            if "payload" in frame:
                session.put(key, frame["payload"], congestion_control=zenoh.CongestionControl.BLOCK)
                messages += 1
            elif frame["alive"] and key not in tokens:
                tokens[key] = session.liveliness().declare_token(key)
                changes += 1
            elif not frame["alive"] and key in tokens:
                tokens.pop(key).undeclare()
                changes += 1
    finally:
        for token in tokens.values():
            token.undeclare()
    span = frames[-1]["m"] - origin if frames else 0.0
    return Republished(new, messages, changes, span, time.monotonic() - started)


# -- check against a re-run ----------------------------------------------------------------------
def _setting_value(text: str):
    try:
        return json.loads(text)
    except ValueError:
        return text


def apply_settings(data: dict, assignments: Iterable[str]) -> dict:
    """A copy of the scenario dict ``data`` with ``FIELD=VALUE`` assignments applied, e.g.
    ``admm.rho=50``, ``comfort.occupied_lower_K=293.5``, ``rooms.0.occupants=4`` (VALUE is JSON,
    else a string). ValueError for a field the scenario does not have."""
    data = copy.deepcopy(data)
    for assignment in assignments:
        path, sep, text = assignment.partition("=")
        if not sep or not path:
            raise ValueError(f"--set {assignment!r}: expected FIELD=VALUE, e.g. admm.rho=50")
        parts = path.split(".")
        node = data
        for depth, part in enumerate(parts):
            where = ".".join(parts[:depth]) or "the scenario"
            if isinstance(node, list):
                if not (part.isdigit() and int(part) < len(node)):
                    raise ValueError(f"--set {path}: {where} is a list of {len(node)}; {part!r} is not an index of it")
                key: int | str = int(part)
            elif isinstance(node, dict):
                if part not in node:
                    raise ValueError(f"--set {path}: {where} has no field {part!r} (it has: {', '.join(node)})")
                key = part
            else:
                raise ValueError(f"--set {path}: {where} is a value, not a table")
            if depth == len(parts) - 1:
                node[key] = _setting_value(text)
            else:
                node = node[key]
    return data


@dataclass
class Difference:
    """The largest difference of one kind in one step."""

    zone: str
    quantity: str  # an input name, or "air_temperature_K"
    recorded: float
    rerun: float

    @property
    def delta(self) -> float:
        return abs(self.recorded - self.rerun)


@dataclass
class StepComparison:
    step: int
    inputs: Difference
    air: Difference

    def largest(self) -> Difference:
        return max((self.inputs, self.air), key=lambda d: d.delta)


@dataclass
class CheckResult:
    scenario: str
    settings: list[str]
    tolerance: float
    steps: list[StepComparison]
    recorded_fallback_steps: list[int]
    """Steps in which a recorded room ran the fallback controller (the in-process run has no lost zones)."""
    nash_mismatches: list[NashMismatch]
    """Iterations the recorded coordinator decided on another Nash residual than its recorded
    trajectories give; the in-process run always has every trajectory."""

    @property
    def first_difference(self) -> StepComparison | None:
        return next((s for s in self.steps if s.largest().delta > self.tolerance), None)


def check_record(record: Record, tolerance: float = DEFAULT_TOLERANCE, settings: Iterable[str] = (),
                 steps: int | None = None, progress=None) -> CheckResult:
    """Re-run the recorded scenario (with ``settings`` applied) in this process for the record's
    complete steps (or the first ``steps``) and compare every step's applied inputs and measured air
    temperatures with the record's plant measurements."""
    settings = list(settings)
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be at least 0, got {tolerance}")
    complete = record.complete_steps
    if complete == 0:
        raise ValueError(f"{record.path}: no complete step to compare (no plant measurement of step 0)")
    if steps is not None and not 1 <= steps <= complete:
        raise ValueError(f"--steps {steps}: the record has {complete} complete steps")
    steps = complete if steps is None else steps
    scenario = scenario_from_dict(apply_settings(record.header["scenario"], settings),
                                  source=f"{record.path} (recorded scenario{' with --set' if settings else ''})",
                                  source_dir=str(record.path.parent))
    index = RunIndex.of(record)
    result = run_closed_loop(scenario, "distributed", steps, progress=progress)
    ts = result.timeseries
    comparisons = []
    for step in range(steps):
        measurement = index.measurements[step].message
        inputs, air = [], []
        for rid in scenario.room_ids:
            room = measurement.rooms[rid]
            air.append(Difference(rid, "air_temperature_K", room.air_temperature_K, float(ts.at[step, f"{rid}.air_temperature_K"])))
            inputs += [Difference(rid, name, room.applied_inputs[name], float(ts.at[step, f"{rid}.{name}"])) for name in INPUT_NAMES]
        comparisons.append(StepComparison(step, max(inputs, key=lambda d: d.delta), max(air, key=lambda d: d.delta)))
    fallback_steps = sorted(step for step in range(steps)
                            if (step in index.triggers and index.triggers[step].message.fallback_zones)
                            or any(room.kpi_increments.get("fallback", 0.0) > 0.5 for room in index.measurements[step].message.rooms.values()))
    recorded = reconstruct_run(record.scenario(), index, steps, record.planned_steps)
    return CheckResult(scenario.name, settings, tolerance, comparisons, fallback_steps, recorded.nash_mismatches)


def format_check(result: CheckResult) -> str:
    changed = f" with {', '.join(result.settings)}" if result.settings else " with the recorded settings"
    lines = [f"re-ran {len(result.steps)} steps of {result.scenario} in this process (distributed){changed}; tolerance {result.tolerance:g}",
             f"{'step':>4}  {'max |d input|':>13}  {'zone':<8} {'input':<26}  {'max |d air| K':>13}  zone"]
    for s in result.steps:
        inputs_where = (s.inputs.zone, s.inputs.quantity) if s.inputs.delta > 0 else ("-", "-")
        air_where = s.air.zone if s.air.delta > 0 else "-"
        lines.append(f"{s.step:>4}  {s.inputs.delta:13.3e}  {inputs_where[0]:<8} {inputs_where[1]:<26}  {s.air.delta:13.3e}  {air_where}")
    first = result.first_difference
    if first is None:
        lines.append(f"every step matches the record within {result.tolerance:g}")
    else:
        worst = first.largest()
        lines.append(f"first difference at step {first.step}: {worst.zone} {worst.quantity} recorded {worst.recorded:.9g}, "
                     f"re-run {worst.rerun:.9g} (|d| {worst.delta:.3e} > {result.tolerance:g})")
    for mismatch in result.nash_mismatches:
        lines.append(f"note: the recorded coordinator decided {mismatch.describe()}; the in-process run has every trajectory")
    if result.recorded_fallback_steps:
        lines.append(f"note: rooms of the recorded run ran the fallback controller in steps {result.recorded_fallback_steps}; "
                     "the in-process run loses no zone, so it differs from there on")
    return "\n".join(lines)


# -- re-solve one zone subproblem ----------------------------------------------------------------
@dataclass
class ZoneResolve:
    zone: str
    step: int
    iteration: int
    status: str
    success: bool
    ipopt_iterations: int
    solve_s: float
    objective: float
    recorded_status: str
    recorded_ipopt_iterations: int
    recorded_solve_s: float
    recorded_objective: float
    recorded_warm_start: bool
    cca_max_abs_diff_kg_s: float
    temperature_max_abs_diff_K: float
    inputs_from: list[str]
    """Where each input of the re-solve came from, for the printout."""


def resolve_zone(record: Record, zone: str, step: int, iteration: int) -> ZoneResolve:
    """Solve zone ``zone``'s subproblem of (``step``, ``iteration``) again, cold, from the inputs the
    zone agent had (``agents/process.py``): its measured state (the plant measurement of step-1, or the
    scenario's initial state at step 0), its forecast of the step, its neighbours' trajectories of
    the iteration before (for iteration 1 the last ones of the step before, shifted one interval; a
    neighbour not taking part, or never heard of, at its measured air temperature) and the global CCA
    and its dual from the coordinator's update before (for iteration 1 the previous step's last,
    shifted; zeros at step 0)."""
    scenario = record.scenario()
    if zone not in scenario.room_ids:
        raise ValueError(f"unknown zone {zone!r}; scenario {scenario.name!r} has {', '.join(scenario.room_ids)}")
    index = RunIndex.of(record)
    recorded_cca = index.cca.get((step, iteration, zone))
    recorded_temperature = index.temperatures.get((step, iteration, zone))
    if recorded_cca is None or recorded_temperature is None:
        solved = sorted((j, k) for j, k, z in index.cca if z == zone)
        span = f"from (step {solved[0][0]}, iteration {solved[0][1]}) to (step {solved[-1][0]}, iteration {solved[-1][1]})" if solved else "none"
        raise ValueError(f"the record has no answer of {zone} for step {step}, iteration {iteration} (its solves: {span})")
    physics = BuildingPhysics(scenario)
    controller = ZoneController(physics, zone, "distributed")
    N, degree = scenario.horizon_steps, scenario.collocation_points
    sources = []

    previous_measurement = index.measurements.get(step - 1)
    if previous_measurement is None:
        zone_state = physics.initial_state(controller.problem.model.nodes)
        sources.append("state: the scenario's initial state")
    else:
        zone_state = np.asarray(previous_measurement.message.rooms[zone].state_K, float)
        sources.append(f"state: plant measurement of step {step - 1}")

    def measured_air(room: str) -> float:
        if previous_measurement is not None and room in previous_measurement.message.rooms:
            return float(previous_measurement.message.rooms[room].air_temperature_K)
        return float(scenario.room(room).initial_temperature_K)

    forecast = index.forecasts.get((step, zone))
    if forecast is None:
        raise ValueError(f"the record has no forecast of step {step} for {zone}")
    window = ForecastWindow.from_forecast(scenario, zone, forecast.message)
    sources.append(f"forecast: plant forecast of step {step}")

    participants = index.step_starts[step].message.participants
    columns = []
    for nb in controller.neighbours:
        heard = [key for key in index.temperatures if key[2] == nb and key[:2] < (step, iteration)]
        if nb not in participants or not heard:
            columns.append(np.full((N, degree), measured_air(nb)))
            sources.append(f"neighbour {nb}: held at its measured air temperature")
            continue
        msg_step, msg_iteration, _ = max(heard)
        trajectory = np.asarray(index.temperatures[(msg_step, msg_iteration, nb)].message.trajectory_K, float)
        shift = min(step - msg_step, N - 1)
        columns.append(shift_horizon(trajectory, shift))
        sources.append(f"neighbour {nb}: trajectory of step {msg_step}, iteration {msg_iteration}"
                       + (f", shifted {shift} interval(s)" if shift else ""))
    neighbour_air = np.stack(columns, axis=2) if columns else None

    circuit = scenario.circuit_of(zone).id
    updates = sorted(((j, k), r.message) for j, by_k in index.iterations.items() for k, r in by_k.items() if (j, k) < (step, iteration))
    z, dual = np.zeros(N), np.zeros(N)
    z_from = dual_from = None
    for (j, k), update in updates:
        if circuit in update.global_cca_kg_s:
            z, z_from = np.asarray(update.global_cca_kg_s[circuit], float), (j, k)
        if zone in update.duals:
            dual, dual_from = np.asarray(update.duals[zone], float), (j, k)
    if updates and updates[-1][0][0] < step:
        z, dual = shift_horizon(z), shift_horizon(dual)
    for name, origin in (("global CCA", z_from), ("dual", dual_from)):
        if origin is None:
            sources.append(f"{name}: zeros (no coordinator update before)")
        else:
            sources.append(f"{name}: coordinator update of step {origin[0]}, iteration {origin[1]}"
                           + (", shifted one interval" if origin[0] < step else ""))

    outcome = controller.solve(step, zone_state, window, neighbour_air, z, dual, scenario.admm.rho)
    cca_message, temperature_message = recorded_cca.message, recorded_temperature.message
    first_solve = min(key for key in index.cca if key[2] == zone) == (step, iteration, zone)
    return ZoneResolve(
        zone=zone, step=step, iteration=iteration, status=outcome.status, success=not outcome.failed,
        ipopt_iterations=outcome.ipopt_iterations, solve_s=outcome.solve_s,
        objective=float(outcome.solution.objective) if outcome.solution else float("nan"),
        recorded_status=cca_message.solver_status, recorded_ipopt_iterations=cca_message.solver_iterations,
        recorded_solve_s=cca_message.solve_time_s, recorded_objective=cca_message.objective,
        recorded_warm_start=scenario.solver.warm_start and not first_solve,
        cca_max_abs_diff_kg_s=float(np.max(np.abs(outcome.cca_local - cca_message.mass_flow_kg_s))),
        temperature_max_abs_diff_K=float(np.max(np.abs(outcome.air_trajectory - temperature_message.trajectory_K))),
        inputs_from=sources)


def format_resolve(result: ZoneResolve) -> str:
    warm = "warm-started from the zone's previous solve" if result.recorded_warm_start else "cold, like this one"
    lines = [f"re-solved {result.zone}, step {result.step}, iteration {result.iteration}, cold, from the recorded inputs:"]
    lines += [f"  {source}" for source in result.inputs_from]
    lines += [
        f"solver    now: {result.status} ({'success' if result.success else 'FAILED'}), {result.ipopt_iterations} IPOPT iterations, "
        f"{result.solve_s:.2f} s, objective {result.objective:.9g}",
        f"          recorded: {result.recorded_status}, {result.recorded_ipopt_iterations} IPOPT iterations, "
        f"{result.recorded_solve_s:.2f} s, objective {result.recorded_objective:.9g} ({warm})",
        f"difference to the recorded answer: max |d CCA copy| {result.cca_max_abs_diff_kg_s:.3e} kg/s, "
        f"max |d air trajectory| {result.temperature_max_abs_diff_K:.3e} K, "
        f"|d objective| {abs(result.objective - result.recorded_objective):.3e}",
    ]
    return "\n".join(lines)
