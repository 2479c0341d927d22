"""A full disk under a real ``dmpc run`` (issue 26): the run directory on a small tmpfs that fills
up mid-run. The run stops within seconds with one line naming the path and the error, stops its
children, leaves a readable record, and writes the outputs it can (here: to a rescue directory)."""

from __future__ import annotations

import errno
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import zenoh

from dmpc.bus import free_local_endpoint, zenoh_config
from dmpc.messages import BusKeys
from dmpc.output.rundir import EventLog, RunDirectoryUnwritable, write_run_dir
from dmpc.records.record import RESERVE_FILE, RESERVE_MIN_BYTES, Recorder, read_record
from dmpc.scenarios import SCENARIO_DIR
from fault_table import record_fault, steps_lost
from processes import processes_mentioning, wait_for_steps
from test_record import PREFIX, measurement, members_of_the_run, step_start


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs at tmp_path/disk (needs root), unmounted afterwards."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(disk)], capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs (root needed): {mounted.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def fill(disk: Path) -> int:
    """Write a file until the disk is full; its size."""
    written = 0
    with open(disk / "filler", "wb", buffering=0) as filler:
        block = b"\0" * 65536
        while True:
            try:
                written += filler.write(block)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
                break
        while True:  # the last blocks' worth, byte runs smaller than a block
            try:
                written += filler.write(b"\0" * 512)
            except OSError:
                return written


@pytest.mark.multiprocess
@pytest.mark.fault
def test_a_run_directory_that_fills_up_stops_the_run_at_once_with_one_line_and_a_readable_record(small_disk, tmp_path):
    scenario = tmp_path / "short.toml"
    scenario.write_text(f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nhorizon_steps = 24\n')
    out, steps = small_disk / "run", 24
    run = subprocess.Popen(
        [sys.executable, "-m", "dmpc.cli", "run", str(scenario), "--days", repr(steps * 900 / 86400), "--out", str(out), "--no-plots"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for_steps(out, 2, 300)
        fill(small_disk)
        filled_at = time.monotonic()
        stdout, stderr = run.communicate(timeout=120)
        stopped_after_s = time.monotonic() - filled_at
    finally:
        if run.poll() is None:
            run.kill()
    print(stderr[-1500:])
    assert run.returncode == 1, stderr[-3000:]
    assert stopped_after_s < 30, f"the run went on {stopped_after_s:.0f} s after its disk filled up"
    assert "Traceback" not in stderr
    errors = [line for line in stderr.splitlines() if line.startswith("dmpc: error")]
    assert len(errors) == 1, stderr[-3000:]
    line = errors[0]
    written_first = rf"{re.escape(str(out))}/(record\.msgpack|events\.jsonl)"
    assert re.match(rf"dmpc: error: run stopped: cannot write {written_first}: No space left on device \(ENOSPC\)", line), line
    rescued = re.search(r"written to (\S+) instead", line)  # the outputs the run directory refused; all may fit in the reserve's space
    rescue = Path(rescued.group(1)) if rescued else out
    assert rescued or "the record went on in its reserve" in line, line
    (small_disk / "filler").unlink()  # what a user does next: make room, then read what was recorded
    record = read_record(out)
    assert record.damage == [], "a torn tail at most"
    kpis = json.loads((rescue / "kpis.json").read_text())
    rescued_steps = pd.read_csv(rescue / "timeseries.csv")["step"].tolist() if (rescue / "timeseries.csv").exists() else list(range(kpis["steps"]))
    if rescued:
        shutil.rmtree(rescue)
    assert 2 <= kpis["steps"] < steps and kpis["steps"] >= record.complete_steps - 1
    assert record.complete_steps >= 2
    inspected = subprocess.run([sys.executable, "-m", "dmpc.cli", "inspect", str(out)], capture_output=True, text=True, timeout=300)
    assert inspected.returncode == 0, inspected.stderr[-3000:]
    assert f"{record.complete_steps} of {steps} completed" in inspected.stdout
    deadline = time.monotonic() + 10
    while processes_mentioning(str(out)) and time.monotonic() < deadline:
        time.sleep(0.2)  # the children got the shutdown and the launcher's SIGTERM
    assert processes_mentioning(str(out)) == [], "every child stopped"
    lost = steps_lost(rescued_steps, record.measured_steps)  # steps the coordinator had that the record lacks
    assert lost == 0, f"{lost} step(s) the plant applied are not in the record"
    assert not (out / RESERVE_FILE).exists(), "the record's reserve was given up or removed"
    record_fault(
        "the run directory's disk filled up mid-run",
        stopped_after_s,  # nothing more can be written to events.jsonl: the time until the run stopped with its line
        "stopped",
        lost,
        f"stopped after {record.complete_steps} of {steps} steps, one line, outputs rescued",
    )


def test_a_run_directory_file_that_cannot_be_written_goes_to_a_rescue_directory_and_the_error_says_so(tmp_path, scenario):
    out = tmp_path / "run"
    (out / "kpis.json").mkdir(parents=True)  # a directory where the file goes: os.replace fails (IsADirectoryError)
    timeseries, iterations = pd.DataFrame({"step": [0, 1]}), pd.DataFrame({"step": [0]})
    kpis = {"steps": 2, "strategy": "distributed"}
    with pytest.raises(RunDirectoryUnwritable) as raised:
        write_run_dir(out, scenario, "distributed", timeseries, iterations, [], kpis, plots=False)
    message = str(raised.value)
    written = "timeseries.csv, iterations.csv, events.jsonl, scenario.json, summary.md"
    assert message.startswith(f"cannot write {out / 'kpis.json'}: Is a directory (EISDIR); written there: {written}; kpis.json written to "), message
    rescue = Path(re.search(r"kpis.json written to (\S+) instead", message).group(1))
    assert json.loads((rescue / "kpis.json").read_text()) == kpis
    shutil.rmtree(rescue)
    assert pd.read_csv(out / "timeseries.csv").step.tolist() == [0, 1], "the files that could be written are"


def test_an_event_log_that_cannot_write_raises_once_and_tells_its_owner(tmp_path):
    told = []
    log = EventLog(tmp_path / "events.jsonl", on_failure=told.append)
    log.emit("zone_joined", 0, zone="room1")
    log._file = open("/dev/full", "w")  # every write: ENOSPC
    with pytest.raises(RunDirectoryUnwritable, match="No space left on device"):
        log.emit("zone_joined", 1, zone="room2")
    assert len(told) == 1 and told[0].path == tmp_path / "events.jsonl"
    log.emit("zone_left", 2, zone="room2")  # the run is stopping: dropped, no second error
    log.close()
    assert len(told) == 1 and [json.loads(line)["step"] for line in (tmp_path / "events.jsonl").read_text().splitlines()] == [0]


def test_a_record_that_meets_a_full_disk_goes_on_in_its_reserve_and_loses_no_step(small_disk, scenario):
    """The recorder holds disk space in reserve: when the disk fills up, the step whose frames no
    longer fit (the plant applied it) is still recorded whole with its sync marker, the owner is
    told once that the run must stop, and the reserve is gone afterwards."""
    keys, told = BusKeys(PREFIX), []
    out = small_disk / "run"
    with zenoh.open(zenoh_config("peer", listen=[free_local_endpoint()], multicast=False)) as session:
        recorder = Recorder(session, keys, scenario, None, 4, out, measurement_wait_s=5.0)
        assert (out / RESERVE_FILE).stat().st_blocks * 512 >= RESERVE_MIN_BYTES, "the reserve is allocated, not sparse"
        token = members_of_the_run(session, keys, recorder)
        recorder.on_failure = told.append
        session.put(keys.step_start(), step_start(0))
        session.put(keys.plant_measurement(), measurement(0))
        recorder.sync(0)
        fill(small_disk)
        session.put(keys.step_start(), step_start(1))
        session.put(keys.plant_measurement(), measurement(1))
        with pytest.raises(RunDirectoryUnwritable, match=r"No space left on device \(ENOSPC\); the record went on in its reserve"):
            recorder.sync(1)
        token.undeclare()
        recorder.close()
    assert len(told) == 1 and told[0].path == out / "record.msgpack"
    assert not (out / RESERVE_FILE).exists()
    record = read_record(out)
    assert record.damage == [] and record.torn_tail_bytes == 0
    assert record.sync_steps == [0, 1] and record.measured_steps == [0, 1]
