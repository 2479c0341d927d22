"""The fault table's recorder (tests/fault_table.py): a row only when DMPC_FAULT_TABLE is set, its
figures checked, and the measures computed from outputs as a reader would by hand."""

from __future__ import annotations

import json

import pytest

from fault_table import detected_after, record_fault, seconds_after, steps_lost


def test_a_row_is_appended_only_when_the_table_file_is_named(tmp_path, monkeypatch):
    monkeypatch.delenv("DMPC_FAULT_TABLE", raising=False)
    assert record_fault("zone SIGKILLed", 0.5, "recovered", 0) is None
    table = tmp_path / "faults.jsonl"
    monkeypatch.setenv("DMPC_FAULT_TABLE", str(table))
    record_fault("zone SIGKILLed", 0.0604, "recovered", 0, "room2 under fallback")
    record_fault("disk full", None, "stopped", 1)
    rows = [json.loads(line) for line in table.read_text().splitlines()]
    assert [r["fault"] for r in rows] == ["zone SIGKILLed", "disk full"]
    assert rows[0]["detected_after_s"] == 0.06 and rows[0]["note"] == "room2 under fallback" and rows[1]["detected_after_s"] is None
    assert rows[0]["test"].endswith("test_fault_table.py::test_a_row_is_appended_only_when_the_table_file_is_named")
    for bad in [dict(outcome="fine"), dict(steps_lost=-1), dict(steps_lost=1.5), dict(detected_after_s=float("nan")), dict(detected_after_s=-0.1)]:
        with pytest.raises(ValueError):
            record_fault(**{"fault": "x", "detected_after_s": 1.0, "outcome": "recovered", "steps_lost": 0, **bad})
    assert len(table.read_text().splitlines()) == 2


def test_detection_and_steps_lost_are_measured_from_the_outputs():
    events = [
        {"time": 99.0, "event": "zone_left", "zone": "room2"},  # before the fault: not its detection
        {"time": 100.9, "event": "zone_left", "zone": "room1"},
        {"time": 100.4, "event": "zone_left", "zone": "room2"},
        {"time": 100.2, "event": "zone_joined", "zone": "room2"},
    ]
    assert detected_after(events, 100.0, ["zone_left"]) == pytest.approx(0.4)
    assert detected_after(events, 100.0, ["zone_left"], lambda e: e["zone"] == "room1") == pytest.approx(0.9)
    assert detected_after(events, 100.0, ["plant_left"]) is None
    assert seconds_after(100.0, [99.5, 102.5, 101.0]) == pytest.approx(1.0) and seconds_after(100.0, [99.0]) is None
    assert steps_lost(10, range(10), [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]) == 0
    assert steps_lost(10, [0, 1, 2, 5, 6, 7, 8, 9], range(10)) == 2, "steps 3 and 4 missing from the record"
    assert steps_lost([0, 1, 2, 3], [0, 1, 2]) == 1 and steps_lost(0, []) == 0
