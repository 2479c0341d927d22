"""``dmpc replay --check``: the recorded scenario re-run in this process (``run_closed_loop``, the
distributed strategy), compared step by step with the recorded applied inputs and measured air;
``--set FIELD=VALUE`` changes the scenario first (:func:`apply_settings`).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Iterable
from dataclasses import dataclass, field


from ..coordinator.closed_loop import run_closed_loop
from ..model.physics import INPUT_NAMES
from ..scenarios.schema import scenario_from_dict
from .inspection import integrity_lines, step_ranges
from .reconstruct import NashMismatch, RunIndex, reconstruct_run
from .record import Record


DEFAULT_TOLERANCE = 1e-4
"""replay --check: largest accepted difference, in K for air temperatures and in each input's unit."""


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
    record: Record | None = None
    steps_asked: int | None = None
    """``--steps``: the check was asked for the first so many steps only."""
    skipped_steps: list[int] = field(default_factory=list)
    """Steps the in-process run ran whose plant measurement the record does not have (lost in damage)."""

    @property
    def first_difference(self) -> StepComparison | None:
        return next((s for s in self.steps if s.largest().delta > self.tolerance), None)

    @property
    def planned_steps(self) -> int:
        return self.record.planned_steps if self.record is not None else len(self.steps)

    @property
    def shortfall(self) -> str | None:
        """Why the check does not vouch for the run as planned, or None: it skipped damaged bytes,
        or compared fewer steps than the record's header planned (and --steps did not ask for fewer)."""
        reasons = []
        if self.record is not None and self.record.damage:
            reasons.append(f"the record is damaged ({self.record.damage_summary()})")
        wanted = self.planned_steps if self.steps_asked is None else self.steps_asked
        if len(self.steps) < wanted:
            reasons.append(f"{len(self.steps)} of {wanted} {'planned' if self.steps_asked is None else 'asked-for'} steps compared")
        return "; ".join(reasons) or None

    @property
    def passed(self) -> bool:
        """The exit rule of ``replay --check``: every compared step within tolerance and no shortfall."""
        return self.first_difference is None and self.shortfall is None


def check_record(record: Record, tolerance: float = DEFAULT_TOLERANCE, settings: Iterable[str] = (), steps: int | None = None, progress=None) -> CheckResult:
    """Re-run the recorded scenario (with ``settings`` applied) in this process up to the record's
    last measured step (or for the first ``steps``) and compare every step's applied inputs and
    measured air temperatures with the record's plant measurements; steps whose measurement was lost
    in damage are run and listed, not compared."""
    settings = list(settings)
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be at least 0, got {tolerance}")
    measured = record.measured_steps
    if not measured:
        raise ValueError(f"{record.path}: no step to compare (no plant measurement in the record)")
    present = measured[-1] + 1
    if steps is not None and not 1 <= steps <= present:
        raise ValueError(f"--steps {steps}: the record has steps 0-{present - 1}")
    steps_asked = steps
    steps = present if steps is None else steps
    scenario = scenario_from_dict(
        apply_settings(record.header["scenario"], settings),
        source=f"{record.path} (recorded scenario{' with --set' if settings else ''})",
        source_dir=str(record.path.parent),
    )
    index = RunIndex.of(record)
    result = run_closed_loop(scenario, record.strategy, steps, progress=progress)
    ts = result.timeseries
    comparisons = []
    skipped = [step for step in range(steps) if step not in index.measurements]
    for step in range(steps):
        if step not in index.measurements:
            continue
        measurement = index.measurements[step].message
        inputs, air = [], []
        for rid in scenario.room_ids:
            room = measurement.rooms[rid]
            air.append(Difference(rid, "air_temperature_K", room.air_temperature_K, float(ts.at[step, f"{rid}.air_temperature_K"])))
            inputs += [Difference(rid, name, room.applied_inputs[name], float(ts.at[step, f"{rid}.{name}"])) for name in INPUT_NAMES]
        comparisons.append(StepComparison(step, max(inputs, key=lambda d: d.delta), max(air, key=lambda d: d.delta)))
    fallback_steps = sorted(
        step
        for step in range(steps)
        if (step in index.triggers and index.triggers[step].message.fallback_zones)
        or (step in index.measurements and any(room.kpi_increments.get("fallback", 0.0) > 0.5 for room in index.measurements[step].message.rooms.values()))
    )
    recorded = reconstruct_run(record.scenario(), index, min(steps, record.whole_steps), record.planned_steps)
    return CheckResult(scenario.name, settings, tolerance, comparisons, fallback_steps, recorded.nash_mismatches, record, steps_asked, skipped)


def format_check(result: CheckResult) -> str:
    changed = f" with {', '.join(result.settings)}" if result.settings else " with the recorded settings"
    ran = len(result.steps) + len(result.skipped_steps)
    lines = [
        f"re-ran {ran} steps of {result.scenario} in this process (distributed){changed}; tolerance {result.tolerance:g}",
        f"{'step':>4}  {'max |d input|':>13}  {'zone':<8} {'input':<26}  {'max |d air| K':>13}  zone",
    ]
    for s in result.steps:
        inputs_where = (s.inputs.zone, s.inputs.quantity) if s.inputs.delta > 0 else ("-", "-")
        air_where = s.air.zone if s.air.delta > 0 else "-"
        lines.append(f"{s.step:>4}  {s.inputs.delta:13.3e}  {inputs_where[0]:<8} {inputs_where[1]:<26}  {s.air.delta:13.3e}  {air_where}")
    first = result.first_difference
    if result.record is not None:
        lines += integrity_lines(result.record)
    if result.skipped_steps:
        lines.append(f"not compared: steps {step_ranges(result.skipped_steps)}, whose plant measurement is not in the record")
    if first is None:
        lines.append(f"every step matches the record within {result.tolerance:g}")
    else:
        worst = first.largest()
        lines.append(
            f"first difference at step {first.step}: {worst.zone} {worst.quantity} recorded {worst.recorded:.9g}, "
            f"re-run {worst.rerun:.9g} (|d| {worst.delta:.3e} > {result.tolerance:g})"
        )
    for mismatch in result.nash_mismatches:
        lines.append(f"note: the recorded coordinator decided {mismatch.describe()}; the in-process run has every trajectory")
    if result.recorded_fallback_steps:
        lines.append(
            f"note: rooms of the recorded run ran the fallback controller in steps {result.recorded_fallback_steps}; "
            "the in-process run loses no zone, so it differs from there on"
        )
    if result.shortfall:
        lines.append(f"check incomplete: {result.shortfall}")
    return "\n".join(lines)
