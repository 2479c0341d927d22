"""A coordinator resumed with ``--resume`` on a record damaged in the middle (issue 26): it goes on
from what the reader recovered past the damage, takes the measurements lost in it from the plant,
says in one line what it skipped, and the run ends with every step once."""

from __future__ import annotations

import json
import signal
import struct
import time

import numpy as np
import pandas as pd
import pytest

from dmpc.records.record import FRAME_MAGIC, read_record
from processes import processes_mentioning, read_events, wait_for_steps
from test_faults import Run, scenario_file

pytestmark = [pytest.mark.multiprocess, pytest.mark.long]

STEPS = 16


def frame_spans(data: bytes) -> list[tuple[int, int]]:
    """(offset, end) of every frame of an undamaged version 2 record (the last may be torn: its end past the file's)."""
    spans, offset = [], 0
    while offset < len(data):
        assert data[offset : offset + 4] == FRAME_MAGIC
        end = offset + 12 + struct.unpack_from("<I", data, offset + 4)[0]
        spans.append((offset, end))
        offset = end
    return spans


@pytest.mark.fault
def test_a_resume_on_a_record_damaged_in_the_middle_goes_on_from_what_the_reader_recovered_and_says_what_it_skipped(tmp_path):
    run = Run(tmp_path, scenario_file(tmp_path), steps=STEPS)
    try:
        wait_for_steps(run.out, 8, 240)
        run.coordinator.send_signal(signal.SIGKILL)
        run.coordinator.wait(timeout=30)
        path = run.out / "record.msgpack"
        data = bytearray(path.read_bytes())
        assert len(frame_spans(bytes(data))) > 50
        flipped = len(data) // 2 - 100  # in the middle third, as the probe did
        data[flipped : flipped + 200] = bytes(b ^ 0xFF for b in data[flipped : flipped + 200])
        path.write_bytes(bytes(data))
        damaged = read_record(path)
        assert len(damaged.damage) == 1 and damaged.damage[0].after_sync is not None and damaged.damage[0].before_sync is not None, damaged.damage
        lost = damaged.steps_in_damage(STEPS)
        assert lost, damaged.damage
        damaged_at = time.time()
        resumed = run.procs.start("resumed", ["coordinator", "--resume", str(run.out), *run.client])
        run.finish(resumed)
    finally:
        run.procs.kill_all()
    log = run.procs.log("resumed")
    assert "Traceback" not in log, log[-3000:]
    said = [line for line in log.splitlines() if "the record is damaged" in line]
    assert len(said) == 1, log[-3000:]
    span = f"{lost[0]}-{lost[-1]}" if len(lost) > 1 else f"{lost[0]}"
    assert damaged.damage_summary() in said[0] and damaged.damage[0].describe() in said[0], said[0]
    assert f"{'step' if len(lost) == 1 else 'steps'} {span} rebuilt from their plant measurements alone" in said[0], said[0]
    kpis = json.loads((run.out / "kpis.json").read_text())
    assert kpis["steps"] == STEPS
    ts = pd.read_csv(run.out / "timeseries.csv")
    assert list(ts["step"]) == list(range(STEPS)), "no step lost, none doubled"
    record = read_record(run.out)
    assert set(record.measured_steps) == set(range(STEPS)), "the measurements lost in the damage are recorded again, from the plant"
    measured = {m.step: m for m in record.messages() if m.kind == "plant_measurement"}
    for step in lost:  # a step the damage reached: its row is what the building did
        for room, measurement in measured[step].rooms.items():
            assert np.isclose(ts.loc[step, f"{room}.air_temperature_K"], measurement.air_temperature_K, rtol=0, atol=1e-9), (step, room)
    triggers = [m.step for m in record.messages() if m.kind == "plant_trigger"]
    resumed_at = next(e for e in read_events(run.out / "events.jsonl") if e["event"] == "coordinator_resumed")
    assert sorted(s for s in triggers if s >= resumed_at["step"]) == list(range(resumed_at["step"], STEPS)), "every step after the resume triggered once"
    assert resumed_at["damaged_bytes_skipped"] == damaged.damaged_bytes and resumed_at["steps_rebuilt_from_measurements"] == lost
    assert processes_mentioning(run.run_id) == []
    print(said[0])
    from fault_table import detected_after, record_fault, steps_lost

    record_fault(
        "200 bytes flipped in the middle of a killed coordinator's record, then --resume",
        detected_after(read_events(run.out / "events.jsonl"), damaged_at, ["coordinator_resumed"]),
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, ts["step"]),
        f"{damaged.damaged_bytes} bytes skipped, said in one line; step(s) {span} rebuilt from their plant measurements",
    )
