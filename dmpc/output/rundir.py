"""The run directory: ``kpis.json``, ``timeseries.csv``, ``iterations.csv``, ``events.jsonl``,
``scenario.json``, ``summary.md`` and ``plots/``.

Every file is written to a temporary file beside it and moved into place with ``os.replace``, so a
killed process leaves either the previous file or the complete new one, never half of one.
``kpis.json`` is written last: when it is there, the rest of the directory is complete.
Events are best recorded while the run goes, with an :class:`EventLog`, so they survive a crash.

A file that cannot be written (a full disk, a read-only mount) raises :class:`RunDirectoryUnwritable`,
a :class:`~dmpc.runtime.RunAborted` whose one line names the path and the error: the run stops at
once instead of going on without its outputs. ``write_run_dir`` then still writes every file it can,
and the files the run directory refused to a rescue directory in the system's temporary directory;
the line says which went where.
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import pandas as pd

from dmpc.scenarios.schema import Scenario

from ..runtime import RunAborted
from .atomic import write_text_atomic
from .kpis import to_json_value

EVENT_KEYS = ("time", "step", "event", "zone")
"""Keys every line of ``events.jsonl`` has (``None`` where they do not apply)."""


class RunDirectoryUnwritable(RunAborted):
    """A file of the run directory could not be written: the path, the error, and what became of the outputs."""

    def __init__(self, path: str | os.PathLike, error: OSError, outcome: str = ""):
        self.path, self.error, self.outcome = Path(path), error, outcome
        code = errno.errorcode.get(error.errno, "") if error.errno else ""
        super().__init__(f"cannot write {self.path}: {error.strerror or error}{f' ({code})' if code else ''}{outcome}")

    def with_outcome(self, outcome: str) -> RunDirectoryUnwritable:
        return RunDirectoryUnwritable(self.path, self.error, outcome)


class EventLog:
    """Append-only ``events.jsonl`` writer, opened at run start; every event is one flushed line.

    ``EventLog(path).emit("zone_joined", step=0, zone="room1", pid=1234)`` writes
    ``{"time": <unix time>, "step": 0, "event": "zone_joined", "zone": "room1", "pid": 1234}``.
    Safe to call from several threads.
    """

    def __init__(self, path: str | os.PathLike, on_failure: Callable[[RunDirectoryUnwritable], None] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", encoding="utf-8")
        self._lock = threading.Lock()
        self.failed: RunDirectoryUnwritable | None = None
        """The first write that failed; later events are dropped (the run is stopping)."""
        self.on_failure = on_failure

    def emit(self, event: str, step: int | None, zone: str | None = None, **details) -> dict:
        """Write one event line now and return the record written."""
        if "time" in details:
            raise TypeError("EventLog.emit: 'time' is set by the log; give other time fields another name")
        record = to_json_value({"time": time.time(), "step": step, "event": event, "zone": zone, **details})
        line = json.dumps(record, allow_nan=False) + "\n"
        with self._lock:
            if self.failed is not None:
                return record
            try:
                self._file.write(line)
                self._file.flush()
            except OSError as exc:
                self.failed = RunDirectoryUnwritable(self.path, exc)
                _close_quietly(self._file)
        if self.failed is not None:
            if self.on_failure is not None:
                self.on_failure(self.failed)
            raise self.failed
        return record

    def close(self) -> None:
        with self._lock:
            _close_quietly(self._file)

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def write_run_dir(
    out_dir: str | os.PathLike,
    scenario: Scenario,
    strategy: str,
    timeseries: pd.DataFrame,
    iterations: pd.DataFrame,
    events: Iterable[dict] | None,
    kpis: dict,
    plots: bool = True,
) -> Path:
    """Write the whole run directory and return its path.

    ``events``: the run's event dicts, written as ``events.jsonl`` (replacing any file there); or
    ``None`` when an :class:`EventLog` has been writing ``events.jsonl`` during the run, which is
    then kept as it is (an empty one is created if there is none).

    A file that cannot be written does not stop the others (``kpis.json`` is still last): the files
    that failed are written to a rescue directory instead, and RunDirectoryUnwritable says so.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    events_path = out / "events.jsonl"
    if events is not None:
        events_text: str | None = "".join(_event_line(event) for event in events)
    else:
        events_text = None if events_path.exists() else ""
    plain_kpis = to_json_value(kpis)
    files = {
        "timeseries.csv": lambda: timeseries.to_csv(index=False),
        "iterations.csv": lambda: iterations.to_csv(index=False),
        "events.jsonl": lambda: events_text,
        "scenario.json": lambda: json.dumps(scenario.model_dump(mode="json"), indent=2) + "\n",
        "summary.md": lambda: _summary_markdown(plain_kpis, scenario),
        "kpis.json": lambda: json.dumps(plain_kpis, indent=2, allow_nan=False) + "\n",
    }
    failures: dict[str, OSError] = {}
    for name, text in files.items():
        if name == "summary.md" and plots and not failures:
            from .plots import write_plots  # matplotlib only when plotting (plots imports .atomic, not this module)

            try:
                write_plots(timeseries, iterations, scenario, out / "plots", strategy)
            except OSError as exc:
                failures["plots"] = exc
        content = text()
        if content is None:
            continue
        try:
            write_text_atomic(out / name, content)
        except OSError as exc:
            failures[name] = exc
    if not failures:
        return out
    first, error = next(iter(failures.items()))
    contents = {name: _readable(events_path, events_text) if name == "events.jsonl" else files[name]() for name in failures if name in files}
    outcome = f"; written there: {', '.join(name for name in files if name not in failures) or 'nothing'}"
    if contents:
        rescued, failed = _rescue(out, contents), ", ".join(contents)
        outcome += f"; {failed} written to {rescued} instead" if isinstance(rescued, Path) else f"; {failed} not written anywhere ({rescued})"
    if "plots" in failures:
        outcome += "; no plots (dmpc inspect RUN --export DIR draws them from the record)"
    raise RunDirectoryUnwritable(out / first, error, outcome)


def _readable(path: Path, text: str | None) -> str:
    if text is not None:
        return text
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""


def _rescue(out: Path, contents: dict[str, str]) -> Path | str:
    """Write ``contents`` (file name -> text) to a new directory in the system's temporary directory:
    its path, or why that failed too."""
    try:
        rescue = Path(tempfile.mkdtemp(prefix=f"dmpc-rescue-{out.name}-"))
        for name, text in contents.items():
            write_text_atomic(rescue / name, text)
        return rescue
    except OSError as exc:
        return f"{exc.strerror or exc} there too"


def _close_quietly(stream) -> None:
    """Close ``stream``; a flush that fails now (a full disk) has been reported already, or will be by the writer."""
    try:
        stream.close()
    except OSError:
        pass


def format_kpi_summary(kpis: dict) -> str:
    """A few terminal lines: energy (and the plant's meters, where it has them), discomfort, computation time, iterations, consensus."""
    metered = ", ".join(f"{meter} {_number(kWh, ',.1f')} kWh" for meter, kWh in (kpis.get("metered_energy_kWh") or {}).items())
    return "\n".join(
        [
            f"{kpis.get('strategy')}: {kpis.get('steps')} steps of {_number(kpis.get('sampling_s'), '.0f')} s, {kpis.get('zones')} zones",
            f"  energy          {_number(kpis.get('energy_kJ'), ',.0f')} kJ (weighted)",
            *([f"  metered         {metered}"] if metered else []),
            f"  discomfort      {_number(kpis.get('discomfort_Kh'), '.2f')} Kh total, {_number(kpis.get('discomfort_Kh_per_zone'), '.2f')} Kh per zone",
            f"  computation     {_number(kpis.get('computation_s'), '.1f')} s, time ratio {_number(kpis.get('time_ratio'), '.4f')}",
            f"  iterations      mean {_number(kpis.get('iterations_mean'), '.2f')}, max {_number(kpis.get('iterations_max'), '.0f')}",
            f"  consensus MAE   {_number(kpis.get('consensus_mae'), '.2e')} kg/s",
        ]
    )


def _event_line(event: dict) -> str:
    record = {key: event.get(key) for key in EVENT_KEYS}
    record.update({key: value for key, value in event.items() if key not in EVENT_KEYS})
    return json.dumps(to_json_value(record), allow_nan=False) + "\n"


def _number(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


_SUMMARY_ROWS = (
    ("Energy (weighted)", "energy_kJ", "kJ", ",.0f"),
    ("Energy, CCA", ("energy_kJ_by_source", "cca"), "kJ", ",.0f"),
    ("Energy, convectors", ("energy_kJ_by_source", "convector"), "kJ", ",.0f"),
    ("Energy, lighting", ("energy_kJ_by_source", "light"), "kJ", ",.0f"),
    ("Energy per floor area (weighted)", "energy_kWh_per_m2", "kWh/m2", ".3f"),
    ("Discomfort, sum over rooms", "discomfort_Kh", "K h", ".3f"),
    ("Discomfort per zone (BOPTEST tdis_tot)", "discomfort_Kh_per_zone", "K h", ".3f"),
    ("Closed-loop cost", "closed_loop_cost", "-", ".3f"),
    ("Computation time", "computation_s", "s", ".1f"),
    ("Time ratio (computation / simulated)", "time_ratio", "-", ".4f"),
    ("Iterations per step, mean", "iterations_mean", "-", ".2f"),
    ("Iterations per step, max", "iterations_max", "-", ".0f"),
    ("Steps at the iteration cap", "steps_at_iteration_cap", "-", ".0f"),
    ("Consensus error, MAE", "consensus_mae", "kg/s", ".2e"),
    ("Consensus error, RMSE", "consensus_rmse", "kg/s", ".2e"),
    ("Solver failures", "solver_failures", "-", ".0f"),
)


def _summary_markdown(kpis: dict, scenario: Scenario) -> str:
    lines = [
        f"# Run summary: {kpis.get('strategy')} on {scenario.name}",
        "",
        f"{kpis.get('zones')} zones, {kpis.get('steps')} steps of {_number(kpis.get('sampling_s'), '.0f')} s "
        f"({_number((kpis.get('simulated_s') or 0) / 3600.0, '.2f')} h simulated), start {scenario.start.isoformat()}.",
        "",
        "| KPI | value | unit |",
        "|---|---:|---|",
    ]
    for label, key, unit, spec in _SUMMARY_ROWS:
        value = kpis.get(key[0], {}).get(key[1]) if isinstance(key, tuple) else kpis.get(key)
        lines.append(f"| {label} | {_number(value, spec)} | {unit} |")
    for meter, kWh in (kpis.get("metered_energy_kWh") or {}).items():
        lines.append(f"| Metered by the plant: {meter} | {_number(kWh, ',.2f')} | kWh |")
    discomfort_by_zone = kpis.get("discomfort_Kh_by_zone", {})
    fallback_by_zone = kpis.get("fallback_steps_by_zone", {})
    lines += ["", "| zone | discomfort, K h | steps under fallback |", "|---|---:|---:|"]
    for zone in scenario.room_ids:
        lines.append(f"| {zone} | {_number(discomfort_by_zone.get(zone), '.3f')} | {_number(fallback_by_zone.get(zone), '.0f')} |")
    status_counts = kpis.get("solver_status_counts", {})
    if status_counts:
        lines += ["", "| solver status | solves |", "|---|---:|"]
        lines += [f"| {status} | {count} |" for status, count in status_counts.items()]
    return "\n".join(lines) + "\n"
