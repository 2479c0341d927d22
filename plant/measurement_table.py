"""Reading a measurement CSV (``[weather] format = "measurements"``, the columns in
``dmpc.plant.measured``): one header line, then one row per time; lines starting with ``#`` and
blank lines skipped; timestamps in ISO 8601, with or without a UTC offset; cells that are empty or a
MISSING_MARKERS text are missing. The table is read as written, before it is checked against a
scenario, and every problem of the file itself is kept for the one error that lists them all.
"""

from __future__ import annotations

import csv
import datetime as dt
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dmpc.scenarios.schema import ScenarioError

MISSING_MARKERS = frozenset({"", "nan", "na", "n/a", "null", "none"})
"""Cell texts read as a missing value (case-insensitive)."""
SHOWN = 3
"""How many rows a problem line names before it says "..."."""
EPOCH = dt.datetime(1970, 1, 1)
"""Timestamps are read as seconds since this (wall time, or UTC for stamps with an offset)."""


class MeasurementError(ScenarioError):
    """A measurement CSV that cannot be replayed; ``problems`` holds one line per problem, each
    starting with the column it concerns (``timestamp`` for the time axis) and naming the rows."""


@dataclass(frozen=True, eq=False)
class MeasurementTable:
    """A measurement CSV as read, before it is checked against a scenario."""

    path: str
    columns: list[str]
    """column names in file order, ``timestamp`` excluded"""
    lines: np.ndarray
    """(rows,) line number of each data row in the file (1 = the first line)"""
    stamps: list[str]
    """(rows,) timestamp texts as written"""
    stamp_s: np.ndarray
    """(rows,) seconds since 1970-01-01 of the wall time (stamps without offset) or of UTC (with one); NaN if unreadable"""
    aware: np.ndarray
    """(rows,) bool: the stamp carries a UTC offset"""
    values: dict[str, np.ndarray]
    """column -> (rows,) values as written (NaN where missing or not a number)"""
    missing: dict[str, np.ndarray]
    """column -> (rows,) bool: empty cell or a MISSING_MARKERS text"""
    texts: dict[str, list[str]]
    """column -> (rows,) cell texts (to quote what is not a number)"""
    problems: list[str]
    """problems of the file itself (no timestamp column, short rows, unreadable stamps...)"""


_TABLES: dict[tuple[str, str], MeasurementTable] = {}
_TABLES_KEPT = 4


def read_measurement_table(path: str | Path) -> MeasurementTable:
    """Read a measurement CSV (cached per path and content: a file rewritten within the file system's
    time resolution is still read again)."""
    path = Path(path)
    data = path.read_bytes()
    key = (str(path), hashlib.sha256(data).hexdigest())
    if key not in _TABLES:
        if len(_TABLES) >= _TABLES_KEPT:
            del _TABLES[next(iter(_TABLES))]
        _TABLES[key] = _parse_measurement_table(str(path), data)
    return _TABLES[key]


def _parse_measurement_table(path: str, data: bytes) -> MeasurementTable:
    problems: list[str] = []
    numbered: list[tuple[int, str]] = []
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MeasurementError(path, [f"(file): not UTF-8 text ({exc})"]) from None
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            numbered.append((number, line))
    if not numbered:
        raise MeasurementError(path, ["timestamp: the file has no header line and no data"])
    rows = list(csv.reader(line for _, line in numbered))
    header = [name.strip() for name in rows[0]]
    data, lines = rows[1:], [number for number, _ in numbered[1:]]
    seen: set[str] = set()
    for name in header:
        if name in seen:
            problems.append(f"{name or '(unnamed column)'}: the column appears more than once")
        seen.add(name)
    short = [(n, len(r)) for n, r in zip(lines, data) if len(r) != len(header)]
    if short:
        problems.append(f"(file): {counted(len(short), 'row')} without the header's {len(header)} fields: " + listed([f"line {n} has {k}" for n, k in short]))
        keep = [i for i, r in enumerate(data) if len(r) == len(header)]
        data, lines = [data[i] for i in keep], [lines[i] for i in keep]
    if "timestamp" not in header:
        problems.insert(0, f"timestamp: no 'timestamp' column (the header has: {', '.join(header)})")
        stamps: list[str] = [""] * len(data)
    else:
        t = header.index("timestamp")
        stamps = [r[t].strip() for r in data]
    stamp_s = np.full(len(data), np.nan)
    aware = np.zeros(len(data), dtype=bool)
    unreadable = []
    for i, text in enumerate(stamps):
        try:
            moment = dt.datetime.fromisoformat(text)
        except ValueError:
            unreadable.append(i)
            continue
        if moment.tzinfo is not None:
            aware[i] = True
            moment = (moment - moment.utcoffset()).replace(tzinfo=None)
        stamp_s[i] = (moment - EPOCH).total_seconds()
    if "timestamp" in header and unreadable:
        problems.append(
            f"timestamp: {counted(len(unreadable), 'value')} not in ISO 8601 (like 1999-01-04T08:00:00): "
            + listed([f"line {lines[i]} {stamps[i]!r}" for i in unreadable])
        )
    if aware.any() and not aware[~np.isnan(stamp_s)].all():
        naive = np.flatnonzero(~aware & ~np.isnan(stamp_s))
        problems.append(
            "timestamp: some times carry a UTC offset and some do not (without: "
            + listed([f"line {lines[i]} {stamps[i]!r}" for i in naive])
            + "); give all with their offset, or all in local standard time"
        )
    values, missing, texts = {}, {}, {}
    columns = [name for name in header if name != "timestamp"]
    for name in columns:
        j = header.index(name)
        cells = [r[j].strip() for r in data]
        is_missing = np.array([c.lower() in MISSING_MARKERS for c in cells], dtype=bool)
        numbers = np.full(len(cells), np.nan)
        for i, c in enumerate(cells):
            if not is_missing[i]:
                try:
                    numbers[i] = float(c)
                except ValueError:
                    pass
        numbers[~np.isfinite(numbers)] = np.nan
        for a in (numbers, is_missing):
            a.flags.writeable = False
        values[name], missing[name], texts[name] = numbers, is_missing, cells
    for a in (stamp_s, aware):
        a.flags.writeable = False
    return MeasurementTable(
        path=path,
        columns=columns,
        lines=np.array(lines, dtype=int),
        stamps=stamps,
        stamp_s=stamp_s,
        aware=aware,
        values=values,
        missing=missing,
        texts=texts,
        problems=problems,
    )


def iso(moment: dt.datetime) -> str:
    """A time as written in problem lines and CSV headers."""
    return moment.isoformat(timespec="seconds") if moment.microsecond == 0 else moment.isoformat()


def counted(count: int, noun: str) -> str:
    """``3 rows``, ``1 row``."""
    return f"{count} {noun}{'' if count == 1 else 's'}"


def listed(items: list[str]) -> str:
    """The first SHOWN items, then "..."."""
    return ", ".join(items[:SHOWN]) + (", ..." if len(items) > SHOWN else "")
