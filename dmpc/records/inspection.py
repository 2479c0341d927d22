"""``dmpc inspect``: what a run record holds (the format is in ``dmpc.records.record``).

:func:`inspect_record`: the scenario, steps, messages per kind, rejected payloads, events from the
liveliness changes, and the run's time series, iterations and KPIs recomputed from the recorded
messages the way the coordinator computed them (``dmpc.records.reconstruct``);
:func:`export_run_dir` writes them as a run directory.
"""

from __future__ import annotations

import datetime as dt
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from ..output.kpis import compute_kpis, metered_energy_kpis
from ..output.rundir import format_kpi_summary, write_run_dir
from ..scenarios.schema import Scenario
from .reconstruct import NashMismatch, RunIndex, reconstruct_events, reconstruct_run
from .record import FOREIGN, Record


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
    for reason, count in record.rejections_counted().items():  # beyond the recorded ones of their step
        if reason == FOREIGN:
            foreign += count
        else:
            rejected[reason] += count
    whole = record.whole_steps
    run = reconstruct_run(scenario, index, whole, record.planned_steps)
    metered_J: dict[str, float] = {}  # the plant's meters (EnergyPlus's), as the coordinator sums them
    for step in range(whole):
        for meter, joules in index.measurements[step].message.meters_J.items():
            metered_J[meter] = metered_J.get(meter, 0.0) + joules
    kpis = compute_kpis(
        run.timeseries,
        run.iterations,
        scenario,
        record.strategy,
        run.computation_s,
        extra={"processes": "multiprocess", "messages_rejected": dict(rejected), "recomputed_from": str(record.path), **metered_energy_kpis(metered_J)},
    )
    return Inspection(
        record,
        scenario,
        complete,
        dict(kinds.most_common()),
        dict(sizes),
        dict(rejected),
        foreign,
        reconstruct_events(record),
        run.timeseries,
        run.iterations,
        kpis,
        run.nash_mismatches,
    )


def export_run_dir(inspection: Inspection, out_dir: str | Path, plots: bool = True) -> Path:
    """The run directory files (timeseries.csv, iterations.csv, events.jsonl, kpis.json, plots/)
    recomputed from the record."""
    return write_run_dir(
        out_dir, inspection.scenario, inspection.record.strategy, inspection.timeseries, inspection.iterations, inspection.events, inspection.kpis, plots=plots
    )


def _kilobytes(size: int) -> str:
    return f"{size / 1000:,.1f} kB"


def step_ranges(steps: list[int]) -> str:
    """``[0, 1, 2, 5, 7, 8]`` as "0-2, 5, 7-8"."""
    ranges: list[list[int]] = []
    for step in steps:
        if ranges and step == ranges[-1][1] + 1:
            ranges[-1][1] = step
        else:
            ranges.append([step, step])
    return ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in ranges) or "none"


def integrity_lines(record: Record) -> list[str]:
    """What a reader skipped and which planned steps the record holds: the same lines for inspect and replay --check."""
    lines = []
    if record.damage:
        lines.append(f"damage    {record.damage_summary()}; the frames after each region are read")
        lines += [f"  {region.describe()}" for region in record.damage]
    measured = record.measured_steps
    missing = record.missing_steps
    text = f"present   {len(measured)} of {record.planned_steps} planned steps have their plant measurement in the record ({step_ranges(measured)})"
    if missing:
        text += f"; missing {step_ranges(missing)}"
    lines.append(text)
    return lines


def format_inspection(inspection: Inspection, max_events: int = 40) -> str:
    record, sc = inspection.record, inspection.scenario
    header = record.header
    tail = f"torn tail of {record.torn_tail_bytes} bytes after the last whole frame (skipped)" if record.torn_tail_bytes else "no torn tail"
    if record.damage:
        tail += f", {record.damaged_bytes:,} damaged bytes skipped"
    started = dt.datetime.fromtimestamp(header["started_at"]).isoformat(timespec="seconds")
    last_sync = record.last_sync
    per_step = record.size_bytes / inspection.complete_steps if inspection.complete_steps else float("nan")
    segments = ""
    if len(record.segments) > 1:
        compressed = sum(1 for segment in record.segments if segment.name.endswith(".gz"))
        segments = f" in {len(record.segments)} segments ({compressed} compressed)"
    lines = [
        f"record    {record.path}: version {record.version}, {record.size_bytes:,} bytes{segments}, {len(record.frames) + 1} frames, {tail}",
        f"scenario  {sc.name}: {len(sc.rooms)} zones ({', '.join(sc.room_ids)}), {sc.sampling_s:g} s sampling, horizon {sc.horizon_steps} intervals",
        f"plant     {sc.plant.summary}",
        f"run       prefix {header['prefix']}, run id {header['run_id']}, recording started {started}",
        f"steps     {inspection.complete_steps} of {record.planned_steps} completed"
        + (f", synced to disk after step {last_sync}" if last_sync is not None else ", never synced")
        + (f", {_kilobytes(int(per_step))} of record per step" if inspection.complete_steps else ""),
        *integrity_lines(record),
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
        lines.append(f"  +{event['time'] - origin:8.3f} s  step {event['step']:>4}  {event['event']:<20} {event['zone'] or '':<10} {detail_text}".rstrip())
    if len(inspection.events) > max_events:
        lines.append(f"  ... {len(inspection.events) - max_events} more (all of them: inspect --export DIR, events.jsonl)")
    if inspection.nash_mismatches:
        lines.append("Nash residuals the coordinator published that the recorded trajectories do not give")
        lines += [f"  {mismatch.describe()}" for mismatch in inspection.nash_mismatches]
    whole = record.whole_steps
    lines.append(
        "KPIs recomputed from the record"
        + (f" (steps 0-{whole - 1}, before the first damage or missing step)" if whole < len(record.measured_steps) and whole else "")
    )
    lines += ["  " + line for line in format_kpi_summary(inspection.kpis).splitlines()]
    return "\n".join(lines)
