"""The fault table's rows (issue 26): a fault test measures, from its run's own outputs, how long the
run took to notice the fault it injected and how many steps it lost, and records one row with
``record_fault``. Rows go, one JSON line each, to the file named by ``DMPC_FAULT_TABLE`` when it is
set (benchmarks/faults.py sets it); otherwise nothing is written. A plain module: pytest puts
tests/ on sys.path."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable

TABLE_VARIABLE = "DMPC_FAULT_TABLE"
OUTCOMES = ("recovered", "stopped")
"""recovered: the run went on to its end; stopped: it ended early, on purpose, with what it had."""


def record_fault(fault: str, detected_after_s: float | None, outcome: str, steps_lost: int, note: str = "") -> dict | None:
    """Append the row of one injected fault to ``$DMPC_FAULT_TABLE`` (nothing when it is unset); the row written."""
    if outcome not in OUTCOMES:
        raise ValueError(f"record_fault: outcome {outcome!r} is not one of {OUTCOMES}")
    if detected_after_s is not None and not (math.isfinite(detected_after_s) and detected_after_s >= 0.0):
        raise ValueError(f"record_fault: detected_after_s {detected_after_s!r} is not a finite time after the fault")
    if int(steps_lost) != steps_lost or steps_lost < 0:
        raise ValueError(f"record_fault: steps_lost {steps_lost!r} is not a count")
    path = os.environ.get(TABLE_VARIABLE)
    if not path:
        return None
    test = os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" (", 1)[0]
    row = {
        "fault": fault,
        "detected_after_s": None if detected_after_s is None else round(float(detected_after_s), 3),
        "outcome": outcome,
        "steps_lost": int(steps_lost),
        "note": note,
        "test": test,
    }
    with open(path, "a", encoding="utf-8") as table:
        table.write(json.dumps(row) + "\n")
    return row


def detected_after(events: list[dict], injected_at: float, event_names: Iterable[str], where: Callable[[dict], bool] = lambda e: True) -> float | None:
    """Seconds from ``injected_at`` (a time.time()) to the first event of events.jsonl named in
    ``event_names`` (and satisfying ``where``) at or after it; None when there is none."""
    names = set(event_names)
    times = [e["time"] for e in events if e["event"] in names and e["time"] >= injected_at and where(e)]
    return min(times) - injected_at if times else None


def steps_lost(steps_run: int | Iterable[int], *recorded: Iterable[int]) -> int:
    """Of the steps the building ran (``steps_run``: a count from step 0, or the steps themselves),
    how many are missing from at least one of the outputs whose steps ``recorded`` gives (the
    record's measured steps, timeseries.csv's step column, ...). A step the plant applied alone
    counts as recorded where an output has it as such (a plant-alone measurement, a fallback row)."""
    ran = set(range(steps_run)) if isinstance(steps_run, int) else {int(s) for s in steps_run}
    held = [{int(s) for s in steps} for steps in recorded]
    return sum(1 for step in ran if not all(step in steps for steps in held))


def seconds_after(injected_at: float, times: Iterable[float]) -> float | None:
    """Seconds from ``injected_at`` to the first of ``times`` (time.time() values an output holds, such
    as a message's sent_at) at or after it; None when there is none."""
    after = [t for t in times if t >= injected_at]
    return min(after) - injected_at if after else None
