"""The coordinator and the plant killed together (issue 26): ``--resume`` without a plant says in one
line what it waits for and ends in one line; a plant started anew before it is refused, steps
nothing and is told why; a plant started while the resumed coordinator waits continues from the
record's last state, and the run ends with every step once."""

from __future__ import annotations

import json
import signal
import time

import pandas as pd
import pytest

from dmpc.records.record import read_record
from processes import processes_mentioning, read_events, wait_for_steps
from test_faults import STEPS, Run, scenario_file

pytestmark = [pytest.mark.multiprocess, pytest.mark.long]


@pytest.mark.fault
def test_coordinator_and_plant_killed_together_a_resume_waits_for_a_plant_in_one_line_and_never_steps_a_fresh_one(tmp_path):
    run = Run(tmp_path, scenario_file(tmp_path))
    try:
        wait_for_steps(run.out, 4, 240)
        run.coordinator.send_signal(signal.SIGKILL)
        run.plant.send_signal(signal.SIGKILL)
        run.coordinator.wait(timeout=30)
        run.plant.wait(timeout=30)
        recorded = read_record(run.out).complete_steps
        resume = ["coordinator", "--resume", str(run.out), *run.client]

        # no plant: one line says what it waits for, one line why it gave up
        alone = run.procs.start("resume-no-plant", [*resume, "--startup-timeout", "8"])
        assert alone.wait(timeout=120) == 2
        log = run.procs.log("resume-no-plant")
        assert "Traceback" not in log, log[-3000:]
        waiting = [line for line in log.splitlines() if "waiting up to 8 s for its plant" in line]
        assert len(waiting) == 1 and f"at step {recorded} of its record" in waiting[0], log[-3000:]
        assert log.strip().splitlines()[-1].startswith("dmpc: error: --resume") and "no plant appeared" in log.strip().splitlines()[-1]

        # a plant started anew first, at step 0: the resume refuses it, and it steps nothing alone
        fresh = run.start_plant("plant-fresh")
        wait_for_a_plant(run)
        refused = run.procs.start("resume-fresh-plant", [*resume, "--startup-timeout", "30"])
        assert refused.wait(timeout=120) == 2
        log = run.procs.log("resume-fresh-plant")
        assert "Traceback" not in log, log[-3000:]
        last = log.strip().splitlines()[-1]
        assert last.startswith("dmpc: error: --resume") and f"has not the building's state after step {recorded - 1}" in last, log[-3000:]
        run.procs.wait_for_output("plant-fresh", "it steps nothing alone", 60)
        fresh.send_signal(signal.SIGINT)
        fresh.wait(timeout=60)
        assert "applied by the plant alone" not in run.procs.log("plant-fresh"), "the fresh plant stepped nothing"
        assert read_record(run.out).complete_steps == recorded

        # the resumed coordinator waits, a plant started then takes the record's last state
        resumed = run.procs.start("resumed", resume)
        run.procs.wait_for_output("resumed", "waiting up to 180 s for its plant", 120)
        plant_started_at = time.time()
        run.plant = run.start_plant("plant-after")
        run.finish(resumed)
    finally:
        run.procs.kill_all()
    assert f"continuing after step {recorded - 1}" in run.procs.log("plant-after")
    kpis = json.loads((run.out / "kpis.json").read_text())
    assert kpis["steps"] == STEPS
    rows = list(pd.read_csv(run.out / "timeseries.csv")["step"])
    assert rows == list(range(STEPS)), "no step lost, none doubled"
    record = read_record(run.out)
    steps_by_plant: dict[str, list[int]] = {}
    for m in record.messages():
        if m.kind == "plant_measurement":
            steps_by_plant.setdefault(m.incarnation, []).append(m.step)
    # the first plant, then the one that took over; every step once
    assert sorted(steps_by_plant.values()) == [list(range(recorded)), list(range(recorded, STEPS))], steps_by_plant
    assert processes_mentioning(run.run_id) == []
    from fault_table import record_fault, steps_lost

    events = read_events(run.out / "events.jsonl")
    resumed_at = next(e for e in events if e["event"] == "coordinator_resumed")
    record_fault(
        "coordinator and plant SIGKILLed together; --resume without a plant, with a fresh plant, then with a plant started while it waits",
        None,  # nothing is left running to notice: the test drives each resume
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, rows),
        f"the two refused resumes each ended in one line; resumed at step {resumed_at['step']}, "
        f"{resumed_at['time'] - plant_started_at:.1f} s after the new plant was started",
    )


def wait_for_a_plant(run: Run, timeout_s: float = 60.0) -> None:
    """Until a plant's liveliness token is on the run's bus."""
    import zenoh

    from dmpc.bus import zenoh_config
    from dmpc.messages import ANY, BusKeys
    from dmpc.scenarios import load_scenario

    keys = BusKeys(f"dmpc/{load_scenario(run.scenario).name}/{run.run_id}")
    deadline = time.monotonic() + timeout_s
    with zenoh.open(zenoh_config("client", connect=[run.endpoint])) as session:
        while time.monotonic() < deadline:
            if list(session.liveliness().get(keys.plant_alive(ANY), timeout=2.0)):
                return
            time.sleep(0.5)  # the test waits for another process to start
    raise AssertionError(f"no plant on {keys.prefix} within {timeout_s} s")
