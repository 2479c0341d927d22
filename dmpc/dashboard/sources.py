"""The finished runs the dashboard opens: a record, or a run directory.

- A record (``record.msgpack``, or a run directory that holds one): read with
  :func:`dmpc.records.record.read_record`, and every frame folded in record order into the same
  :class:`~.view.RunView` the live bus feeds, liveliness changes included. So the page of a record
  is the page the run had live, and the time slider steps through each step's predictions and
  consensus as the zones and the coordinator published them.
- A run directory without a record (an in-process run, ``dmpc run --in-process``): its
  ``timeseries.csv`` rows as the steps, ``events.jsonl`` as the events (no per-iteration detail).

Either way a ``kpis.json`` beside them is shown as the run's KPIs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pandas as pd

from ..model.physics import INPUT_NAMES
from ..records.record import RECORD_FILE, LivelinessChange, Record, RecordedMessage, read_record, record_exists
from ..scenarios.schema import scenario_from_dict
from .view import RunView, StepSummary, rounded, run_info


class NotARun(ValueError):
    """A path that is neither a record nor a run directory."""


def open_finished(path: str | Path) -> RunView:
    """The view of a finished (or interrupted) run: a record file, a run directory with a record, or
    a run directory with a timeseries.csv."""
    path = Path(path)
    if path.is_dir():
        kpis = _read_kpis(path)
        if record_exists(path):
            return view_of_record(read_record(path), kpis)
        if (path / "timeseries.csv").is_file():
            return view_of_run_dir(path, kpis)
        raise NotARun(f"{path}: neither {RECORD_FILE} nor timeseries.csv in it; is it a run directory?")
    if path.is_file():
        return view_of_record(read_record(path), _read_kpis(path.parent))
    raise NotARun(f"{path}: no such file or directory")


def _read_kpis(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / "kpis.json").read_text())
    except (OSError, ValueError):
        return None


def view_of_record(record: Record, kpis: dict | None = None) -> RunView:
    """Every frame of ``record`` folded, as the live feed would have (the record's receive times as the events' times)."""
    view = RunView(run_info(record.scenario(), "record", str(record.path), record.strategy, record.planned_steps), kpis)
    for item in record.timeline():
        if isinstance(item, LivelinessChange):
            view.liveliness(item.kind, item.zone_id, item.incarnation, item.alive, item.t)
        elif isinstance(item, RecordedMessage):
            if item.message is not None:
                view.absorb(item.message, item.t)
            elif item.rejection is not None:
                view.rejected()
    if record.torn_tail_bytes:
        view.add_event({"time": None, "step": view.step_now, "event": "record_torn_tail", "bytes": record.torn_tail_bytes})
    view.ended = True  # nothing more will come
    view.take_update()  # a finished run has no news: its page gets the snapshot
    return view


def _value(row: pd.Series, column: str, digits: int = 4) -> float | None:
    value = row.get(column)
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    return rounded(value, digits)


def view_of_run_dir(run_dir: Path, kpis: dict | None = None) -> RunView:
    """A run directory's timeseries.csv rows and events.jsonl (a run without a record)."""
    try:
        scenario = scenario_from_dict(json.loads((run_dir / "scenario.json").read_text()), source=str(run_dir / "scenario.json"), source_dir=str(run_dir))
    except OSError as exc:
        raise NotARun(f"{run_dir}: cannot read scenario.json ({exc.strerror})") from None
    timeseries = pd.read_csv(run_dir / "timeseries.csv")
    strategy = (kpis or {}).get("strategy")
    planned = (kpis or {}).get("steps", len(timeseries))
    view = RunView(run_info(scenario, "run directory", str(run_dir), strategy, planned), kpis)
    rooms = view.room_ids
    for _, row in timeseries.iterrows():
        view.add_step(
            StepSummary(
                step=int(row["step"]),
                time_s=float(row["time_s"]),
                outdoor_K=_value(row, "outdoor_temperature_K"),
                air_K=[_value(row, f"{rid}.air_temperature_K") for rid in rooms],
                lower_K=[_value(row, f"{rid}.comfort_lower_K") for rid in rooms],
                upper_K=[_value(row, f"{rid}.comfort_upper_K") for rid in rooms],
                fallback=[bool(row.get(f"{rid}.fallback", 0)) for rid in rooms],
                discomfort_Kh=[_value(row, f"{rid}.discomfort_Kh", 6) for rid in rooms],
                inputs={name: [_value(row, f"{rid}.{name}", 6) for rid in rooms] for name in INPUT_NAMES},
                cca_global_kg_s={c: _value(row, f"{c}.cca_global_mass_flow_kg_s", 6) for c in view.info.circuits},
                iterations=int(row.get("iterations", 0) or 0),
                primal_residual=_value(row, "primal_residual", 8),
                dual_residual=_value(row, "dual_residual", 8),
                nash_residual=_value(row, "nash_residual", 8),
            )
        )
    events = run_dir / "events.jsonl"
    if events.is_file():
        for line in events.read_text().splitlines():
            if line.strip():
                view.add_event(json.loads(line))
    view.ended = True
    view.take_update()
    return view
