"""Run records of real runs: inspect, republish, check against an in-process re-run, re-solve one
zone subproblem, and a record that survives its coordinator being killed."""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pandas as pd
import pytest
import zenoh

from dmpc.bus import free_local_endpoint, zenoh_config
from dmpc.records.record import FRAME_MAGIC, RecordError, read_record
from dmpc.records.check import apply_settings
from dmpc.records.reconstruct import RunIndex
from dmpc.records.resolve import resolve_zone
from dmpc.scenarios.schema import load_scenario
from processes import processes_mentioning as live_processes_mentioning
from processes import six_rooms_6h

STEPS = 3
SAMPLING_S = 900.0
TIMING_COLUMNS = {"computation_s", "iteration_wall_s"}
"""Columns the coordinator times with its own clock; recomputed from the record's receive times."""


def dmpc(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dmpc.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory) -> Path:
    """A real distributed run of the six-room reference case, STEPS steps, as separate processes; on
    a 6 h horizon, which the record and its replays do not depend on, for solves about three times faster."""
    base = tmp_path_factory.mktemp("recorded")
    scenario, out = six_rooms_6h(base), base / "run"
    done = dmpc("run", str(scenario), "--days", repr(STEPS * SAMPLING_S / 86400), "--out", str(out), "--no-plots")
    assert done.returncode == 0, done.stderr[-3000:]
    return out


# -- a real run's record -------------------------------------------------------------------------
@pytest.mark.multiprocess
def test_a_real_run_leaves_a_whole_record_of_every_step(recorded_run):
    record = read_record(recorded_run)
    assert record.path == recorded_run / "record.msgpack"
    assert record.torn_tail_bytes == 0
    assert record.header["steps"] == STEPS and record.scenario().name == "six_rooms"
    assert record.header["prefix"].startswith("dmpc/six_rooms/") and record.header["run_id"]
    assert record.complete_steps == STEPS and record.sync_steps == list(range(STEPS))
    kinds = {r.kind for r in record.recorded_messages}
    assert kinds == {
        "step_start",
        "plant_forecast",
        "zone_temperature",
        "zone_cca",
        "coordinator_iteration",
        "zone_plan",
        "plant_trigger",
        "plant_measurement",
        "plant_signals",
        "run_control",
    }
    assert all(r.message is not None for r in record.recorded_messages), "every recorded payload decodes"
    assert all(f["sender"] == r.message.sender for f, r in zip((f for f in record.frames if "payload" in f), record.recorded_messages))
    alive = [f for f in record.liveliness_frames() if f["alive"]]
    assert len(alive) == 6 + 2, "six zones, the plant and the coordinator itself"
    print(f"record: {record.size_bytes} bytes for {STEPS} steps, {record.size_bytes / STEPS:.0f} bytes per step")


@pytest.mark.multiprocess
def test_inspect_recomputes_the_kpis_and_exports_the_run_directory(recorded_run, tmp_path):
    exported = tmp_path / "exported"
    done = dmpc("inspect", str(recorded_run), "--export", str(exported))
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"{STEPS} of {STEPS} completed" in done.stdout and "no torn tail" in done.stdout
    assert re.search(r"zone_cca\s+\d+", done.stdout) and "rejected  none" in done.stdout
    assert done.stdout.count("zone_joined") == 6 and "KPIs recomputed from the record" in done.stdout
    run_kpis = json.loads((recorded_run / "kpis.json").read_text())
    kpis = json.loads((exported / "kpis.json").read_text())
    for name in ("energy_kJ", "discomfort_Kh"):
        assert kpis[name] == pytest.approx(run_kpis[name], rel=1e-9, abs=1e-12), name
    for name in (
        "energy_kJ_by_source",
        "discomfort_Kh_by_zone",
        "closed_loop_cost",
        "consensus_mae",
        "consensus_rmse",
        "iterations_mean",
        "iterations_max",
        "steps_at_iteration_cap",
        "solver_failures",
        "fallback_steps_by_zone",
    ):
        assert kpis[name] == run_kpis[name], name
    # A zone's ZoneTemperature can reach the coordinator after its ZoneCca (another subscriber): the
    # coordinator then leaves that trajectory out (NaN in iterations.csv) and keeps the older one,
    # the record has it. Columns built from trajectories are compared up to the first such miss.
    run_iterations = pd.read_csv(recorded_run / "iterations.csv")
    first_miss = run_iterations.step[run_iterations.nash_residual.isna()].min()
    trajectory_columns = {"nash_residual", *(f"room{i}.predicted_air_temperature_K" for i in range(1, 7))}
    for table in ("timeseries.csv", "iterations.csv"):
        run_table, recomputed = pd.read_csv(recorded_run / table), pd.read_csv(exported / table)
        assert list(recomputed.columns) == list(run_table.columns)
        columns = [c for c in run_table.columns if c not in TIMING_COLUMNS | trajectory_columns]
        pd.testing.assert_frame_equal(recomputed[columns], run_table[columns], check_exact=False, rtol=1e-12)
        before_miss = run_table.step < first_miss if first_miss == first_miss else slice(None)
        columns = [c for c in run_table.columns if c in trajectory_columns]
        pd.testing.assert_frame_equal(recomputed.loc[before_miss, columns], run_table.loc[before_miss, columns], check_exact=False, rtol=1e-12)
    assert (exported / "plots" / "overview.png").stat().st_size > 0
    events = [json.loads(line) for line in (exported / "events.jsonl").read_text().splitlines()]
    assert {e["zone"] for e in events if e["event"] == "zone_joined"} == {f"room{i}" for i in range(1, 7)}


@pytest.mark.multiprocess
def test_a_strangers_trajectories_written_whole_into_a_real_record_are_ignored_and_give_no_false_nash_notes(recorded_run, tmp_path):
    import numpy as np

    from dmpc.messages import decode, encode, new_incarnation
    from dmpc.records.inspection import inspect_record
    from dmpc.records.record import pack_frame

    whole = read_record(recorded_run)
    assert whole.members is not None and len(whole.members) == 1 + 6 + 1, "the coordinator, six zones and the plant"
    stranger, frames = new_incarnation(), list(whole.frames)
    forged = 0
    for i, frame in reversed(list(enumerate(frames))):  # after each real trajectory, a stranger's as that zone: far off, as a fuzzer's
        if frame.get("key", "").endswith("/temperature") and "size" not in frame:
            real = decode(frame["payload"])
            fake = real.model_copy(update={"incarnation": stranger, "trajectory_K": np.full(real.trajectory_K.shape, 330.0)})
            frames.insert(i + 1, {**frame, "payload": encode(fake)})  # recorded whole, as recorders did before member frames
            forged += 1
    (tmp_path / "record.msgpack").write_bytes(pack_frame(whole.header) + b"".join(pack_frame(f) for f in frames))
    record = read_record(tmp_path)
    assert forged > 20 and record.damage == []
    inspected, clean = inspect_record(record), inspect_record(whole)
    assert inspected.nash_mismatches == clean.nash_mismatches, [m.describe() for m in inspected.nash_mismatches]
    assert inspected.rejected_by_reason.get("unknown_sender", 0) == clean.rejected_by_reason.get("unknown_sender", 0) + forged
    differ = {"messages_rejected", "recomputed_from"}
    assert {k: v for k, v in inspected.kpis.items() if k not in differ} == {k: v for k, v in clean.kpis.items() if k not in differ}
    # (replay --check reports the Nash notes of the same reconstruction)


@pytest.mark.multiprocess
def test_a_record_cut_37_bytes_short_is_read_up_to_its_last_whole_frame(recorded_run, tmp_path):
    whole = read_record(recorded_run)
    cut = tmp_path / "record.msgpack"
    data = (recorded_run / "record.msgpack").read_bytes()
    cut.write_bytes(data[:-37])
    record = read_record(cut)
    assert record.frames == whole.frames[:-1] and record.torn_tail_bytes > 0
    done = dmpc("inspect", str(cut))
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"torn tail of {record.torn_tail_bytes} bytes" in done.stdout


def frame_spans(data: bytes) -> list[tuple[int, int]]:
    """(offset, end) of every frame of an undamaged version 2 record, walked by the lengths in their heads."""
    spans, offset = [], 0
    while offset < len(data):
        assert data[offset : offset + 4] == FRAME_MAGIC
        end = offset + 12 + struct.unpack_from("<I", data, offset + 4)[0]
        spans.append((offset, end))
        offset = end
    return spans


@pytest.mark.multiprocess
def test_200_flipped_bytes_in_the_middle_are_reported_skipped_and_fail_inspect_and_check(recorded_run, tmp_path):
    data = (recorded_run / "record.msgpack").read_bytes()
    whole = read_record(recorded_run)
    spans = frame_spans(data)
    flipped = len(data) // 2 - 100  # in the middle third
    damaged = bytearray(data)
    damaged[flipped : flipped + 200] = bytes(b ^ 0xFF for b in damaged[flipped : flipped + 200])
    (tmp_path / "record.msgpack").write_bytes(bytes(damaged))
    hit = [i for i, (start, end) in enumerate(spans) if start < flipped + 200 and end > flipped]  # the frames the flip reaches
    region_start, region_end = spans[hit[0]][0], spans[hit[-1]][1]
    openings = sum(1 for i in hit if not flipped <= spans[i][0] < flipped + 200)  # a flipped opening is no longer one
    record = read_record(tmp_path)
    assert record.frames == [f for i, f in enumerate(whole.frames, start=1) if i not in hit], "every frame but the damaged ones, also those after them"
    message_frames = [i for i, f in enumerate(whole.frames, start=1) if "payload" in f]
    measured = [r.message.step for i, r in zip(message_frames, whole.recorded_messages) if r.kind == "plant_measurement" and i not in hit]
    assert record.measured_steps == measured
    done = dmpc("inspect", str(tmp_path))
    assert done.returncode == 1, done.stdout + done.stderr[-3000:]
    frames_lost = f", at least {openings} frame{'s' if openings > 1 else ''} lost" if openings else ""
    summary = f"{region_end - region_start:,} bytes skipped in 1 damaged region{frames_lost}"
    assert f"damage    {summary}; the frames after each region are read" in done.stdout
    assert re.search(
        rf"^  bytes {region_start:,}-{region_end - 1:,} \({region_end - region_start:,} bytes.*\) between the sync markers of steps \d+ and \d+$",
        done.stdout,
        re.M,
    )
    assert f"present   {len(measured)} of {STEPS} planned steps have their plant measurement in the record" in done.stdout
    assert done.stderr.strip().endswith(f"dmpc: error: {tmp_path / 'record.msgpack'} is damaged: {summary}") and "Traceback" not in done.stderr
    checked = dmpc("replay", str(tmp_path), "--check")
    assert checked.returncode == 1, checked.stdout + checked.stderr[-3000:]
    assert f"check incomplete: the record is damaged ({summary})" in checked.stdout
    print(done.stdout.split("messages")[0], checked.stdout[-600:])


@pytest.mark.multiprocess
def test_a_frame_cut_in_half_in_the_middle_is_damage_and_the_frames_after_it_are_read(recorded_run, tmp_path):
    data = (recorded_run / "record.msgpack").read_bytes()
    spans = frame_spans(data)
    k = next(i for i, (start, end) in enumerate(spans) if start >= len(data) // 2)
    start, end = spans[k]
    half = (end - start) // 2
    (tmp_path / "record.msgpack").write_bytes(data[: start + half] + data[end:])
    whole = read_record(recorded_run)
    record = read_record(tmp_path)
    assert record.frames == whole.frames[: k - 1] + whole.frames[k:]
    assert record.torn_tail_bytes == 0 and [(d.offset, d.length, d.frame_starts) for d in record.damage] == [(start, half, 1)]
    done = dmpc("inspect", str(tmp_path))
    assert done.returncode == 1 and f"damage    {half:,} bytes skipped in 1 damaged region, at least 1 frame lost" in done.stdout


@pytest.mark.multiprocess
@pytest.mark.long  # a minute or more: .ci/run's long stage
def test_a_record_cut_in_half_is_a_torn_tail_that_inspect_accepts_and_check_does_not(recorded_run, tmp_path):
    data = (recorded_run / "record.msgpack").read_bytes()
    (tmp_path / "record.msgpack").write_bytes(data[: len(data) // 2])
    record = read_record(tmp_path)
    present = len(record.measured_steps)
    assert record.damage == [] and record.torn_tail_bytes > 0 and 0 < present < STEPS
    done = dmpc("inspect", str(tmp_path))
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]  # what a coordinator killed while writing leaves
    assert f"torn tail of {record.torn_tail_bytes} bytes" in done.stdout and "damage " not in done.stdout
    assert f"present   {present} of {STEPS} planned steps have their plant measurement in the record" in done.stdout
    checked = dmpc("replay", str(tmp_path), "--check")
    assert checked.returncode == 1, checked.stdout + checked.stderr[-3000:]
    assert f"check incomplete: {present} of {STEPS} planned steps compared" in checked.stdout
    assert "every step matches the record within 0.0001" in checked.stdout or "first difference" in checked.stdout
    asked = dmpc("replay", str(tmp_path), "--check", "--steps", str(present))
    assert asked.returncode == 0 or "first difference" in asked.stdout, asked.stdout + asked.stderr[-3000:]


# -- replay --check --------------------------------------------------------------------------------
def race_explains(stdout: str, step: int) -> bool:
    """Whether the check reports that the recorded coordinator decided the convergence of an iteration
    of ``step`` on a Nash residual without one of the recorded trajectories (a ZoneTemperature that
    reached it after the zone's ZoneCca): the in-process run, which has every trajectory, then
    legitimately differs from there on."""
    return bool(re.search(rf"note: the recorded coordinator decided step {step} iteration \d+: .* would have decided otherwise", stdout))


@pytest.mark.multiprocess
def test_the_recorded_run_replays_within_tolerance_in_one_process(recorded_run):
    done = dmpc("replay", str(recorded_run), "--check")
    first = re.search(r"first difference at step (\d+)", done.stdout)
    if first and race_explains(done.stdout, int(first.group(1))):
        pytest.xfail(f"the recorded coordinator missed a trajectory (a bug of coordinator/process.py):\n{done.stdout}")
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    assert "every step matches the record within 0.0001" in done.stdout


def a_changed_setting_and_the_first_step_it_changes(recorded_run: Path) -> tuple[str, int]:
    """admm.nash_threshold loosened so that the steps before some step j still run as recorded (none
    of their iterations but the last gets under it) while an earlier iteration of step j now does;
    if the run has no such step, the occupied comfort bound raised 1 K (the run starts in office
    hours, every room must heat more at once): step 0."""
    record = read_record(recorded_run)
    admm = record.scenario().admm
    updates = {step: [r.message for _, r in sorted(by_iteration.items())] for step, by_iteration in RunIndex.of(record).iterations.items()}
    keeps_steps_so_far = float("inf")
    for step in sorted(updates):
        converging = [
            u.nash_residual_K
            for u in updates[step][:-1]
            if u.nash_residual_K is not None and u.primal_residual_kg_s < admm.primal_threshold and u.dual_residual_kg_s < admm.dual_threshold
        ]
        if step > 0 and converging and min(converging) < keeps_steps_so_far:
            return f"admm.nash_threshold={min(keeps_steps_so_far, 1.5 * min(converging))!r}", step
        keeps_steps_so_far = min([keeps_steps_so_far, *converging])
    return f"comfort.occupied_lower_K={record.scenario().comfort.occupied_lower_K + 1.0!r}", 0


@pytest.mark.multiprocess
def test_a_changed_setting_is_caught_at_the_first_step_it_changes(recorded_run):
    setting, expected_step = a_changed_setting_and_the_first_step_it_changes(recorded_run)
    done = dmpc("replay", str(recorded_run), "--check", "--set", setting, "--steps", str(expected_step + 1))
    print(setting, "\n", done.stdout)
    assert done.returncode == 1, done.stdout + done.stderr[-3000:]
    first = int(re.search(r"first difference at step (\d+):", done.stdout).group(1))
    if first < expected_step and race_explains(done.stdout, first):
        pytest.xfail(f"the recorded coordinator missed a trajectory in step {first} (a bug of coordinator/process.py)")
    assert first == expected_step, done.stdout
    rows = [line.split() for line in done.stdout.splitlines() if re.match(r"^\s+\d+\s", line)]
    assert all(float(row[1]) <= 1e-4 and float(row[4]) <= 1e-4 for row in rows[:expected_step]), "the steps before run as recorded"


# -- replay --zone ------------------------------------------------------------------------------
@pytest.mark.multiprocess
def test_a_recorded_zone_subproblem_is_solved_again_from_its_recorded_inputs(recorded_run):
    record = read_record(recorded_run)
    cold = resolve_zone(record, "room2", 0, 1)
    assert cold.success and not cold.recorded_warm_start
    assert cold.cca_max_abs_diff_kg_s < 1e-9 and cold.temperature_max_abs_diff_K < 1e-9, "the recorded solve was cold too"
    done = dmpc("replay", str(recorded_run), "--zone", "room2", "--step", "1", "--iteration", "1")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "neighbour room1: trajectory of step 0" in done.stdout and "shifted 1 interval" in done.stdout
    assert "global CCA: coordinator update of step 0" in done.stdout and "Solve_Succeeded" in done.stdout
    found = re.search(r"max \|d CCA copy\| (\S+) kg/s, max \|d air trajectory\| (\S+) K", done.stdout)
    cca_difference, air_difference = float(found.group(1)), float(found.group(2))
    assert cca_difference < 1e-5 and air_difference < 1e-3, "warm-started then, cold now: small differences"
    unknown = dmpc("replay", str(recorded_run), "--zone", "room2", "--step", str(STEPS + 5), "--iteration", "1")
    assert unknown.returncode == 2 and "has no answer of room2 for step" in unknown.stderr
    assert "Traceback" not in unknown.stderr


# -- replay on a bus ------------------------------------------------------------------------------
@pytest.mark.multiprocess
def test_a_replay_under_a_new_prefix_reaches_a_subscriber_in_order(recorded_run):
    record = read_record(recorded_run)
    old = record.header["prefix"]
    recorded = [(f["key"][len(old) :], f["payload"]) for f in record.frames if "payload" in f]
    tokens = sum(1 for f in record.liveliness_frames() if f["alive"])
    endpoint = free_local_endpoint()
    new = f"dmpc/replay_test/{uuid.uuid4().hex[:8]}"
    received: dict[str, list] = {"new": [], "default": []}
    token_puts = []
    everything = threading.Event()

    def collect(name: str, prefix_of):
        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            received[name].append((key[len(prefix_of(key)) :], sample.payload.to_bytes()))
            if len(received[name]) == len(recorded):
                everything.set()

        return on_sample

    replay_prefix_of = lambda key: key[: key.index("/", len(old) + 1)]  # noqa: E731  (<old>/replay-<id>)
    with zenoh.open(zenoh_config("peer", listen=[endpoint], multicast=False)) as session:
        watchers = [
            session.declare_subscriber(f"{new}/**", collect("new", lambda key: new)),
            session.declare_subscriber(f"{old}/**", collect("default", replay_prefix_of)),
            session.liveliness().declare_subscriber(f"{new}/**", lambda s: token_puts.append(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else None),
        ]
        speed = 40.0
        started = time.monotonic()
        paced = dmpc("replay", str(recorded_run), "--speed", repr(speed), "--connect", endpoint, "--prefix", new, timeout=120)
        elapsed = time.monotonic() - started
        assert paced.returncode == 0, paced.stderr[-3000:]
        assert everything.wait(10.0)
        everything.clear()
        fast = dmpc("replay", str(recorded_run), "--as-fast-as-possible", "--connect", endpoint, timeout=120)
        assert fast.returncode == 0, fast.stderr[-3000:]
        assert everything.wait(10.0)
        for watcher in watchers:
            watcher.undeclare()
    assert f"under prefix {new}" in paced.stdout
    assert received["new"] == recorded, "every message, in order, with its payload as sent"
    assert received["default"] == recorded
    assert re.search(rf"under prefix {re.escape(old)}/replay-[0-9a-f]{{8}} ", fast.stdout)
    assert len(token_puts) == tokens and all(key.startswith(new + "/") for key in token_puts)
    span = float(re.search(r"recorded over (\S+) s", paced.stdout).group(1))
    assert elapsed >= span / speed, "the recorded spacing, scaled"


# -- durability ----------------------------------------------------------------------------------
@pytest.mark.multiprocess
def test_a_killed_coordinator_leaves_every_synced_step_readable(tmp_path):
    data = load_scenario("six_rooms").model_dump(mode="json")
    data["weather"]["file"] = str(load_scenario("six_rooms").resolve_weather_file())
    data["horizon_steps"] = 24  # a short horizon: quick solves, the same processes and record
    scenario_file = tmp_path / "six_rooms_short_horizon.json"
    scenario_file.write_text(json.dumps(data))
    out = tmp_path / "run"
    with open(tmp_path / "run.log", "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dmpc.cli", "run", str(scenario_file), "--days", "1", "--out", str(out), "--no-plots"], stdout=log, stderr=subprocess.STDOUT
        )
    try:
        deadline = time.monotonic() + 300
        synced: list[int] = []
        while len(synced) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "run.log").read_text()[-3000:]
            try:
                synced = read_record(out).sync_steps
            except RecordError:  # not there yet, or its header is being written
                synced = []
            time.sleep(0.2)  # watching a file another process writes
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    try:
        check_the_record_of_a_killed_run(out)
    finally:
        stop_children_of(out)


def stop_children_of(out: Path) -> None:
    """The zones and the plant get SIGTERM from PR_SET_PDEATHSIG. A zone in the middle of an IPOPT
    solve can miss it (CasADi turns the KeyboardInterrupt the signal raises into a failed solve) and
    then waits 30 s for a coordinator: after a few seconds, what is left of this run is killed."""
    deadline = time.monotonic() + 5
    while live_processes_mentioning(str(out)) and time.monotonic() < deadline:
        time.sleep(0.2)
    for pid in live_processes_mentioning(str(out)):
        os.kill(pid, signal.SIGKILL)


def check_the_record_of_a_killed_run(out: Path) -> None:
    assert not (out / "kpis.json").exists(), "killed: the coordinator never finished"
    record = read_record(out)
    assert record.header["steps"] == 96 and record.last_sync >= 1
    assert record.complete_steps >= record.last_sync + 1
    index = RunIndex.of(record)
    rooms = record.scenario().room_ids
    for step in range(record.last_sync + 1):
        assert step in index.step_starts and step in index.triggers and step in index.measurements
        assert index.iterations[step] and all((step, room) in index.plans for room in rooms)
    done = dmpc("inspect", str(out))
    assert done.returncode == 0, done.stderr[-3000:]
    tail = f"torn tail of {record.torn_tail_bytes} bytes" if record.torn_tail_bytes else "no torn tail"
    assert tail in done.stdout and f"{record.complete_steps} of 96 completed" in done.stdout
    print(f"killed after sync of step {record.last_sync}: {record.complete_steps} complete steps, {tail}")


# -- settings for --check ------------------------------------------------------------------------
def test_settings_change_a_copy_of_the_scenario():
    data = {"admm": {"rho": 100.0}, "rooms": [{"id": "room1", "occupants": 2}], "name": "x"}
    changed = apply_settings(data, ["admm.rho=50", "rooms.0.occupants=4", "name=other"])
    assert changed == {"admm": {"rho": 50}, "rooms": [{"id": "room1", "occupants": 4}], "name": "other"}
    assert data["admm"]["rho"] == 100.0, "the recorded scenario is left as it was"


@pytest.mark.parametrize(
    "setting, problem",
    [
        ("admm.rhoo=50", "admm has no field 'rhoo'"),
        ("rooms.3.occupants=1", "rooms is a list of 1"),
        ("admm.rho.value=1", "admm.rho is a value"),
        ("admm.rho", "expected FIELD=VALUE"),
    ],
)
def test_a_setting_the_scenario_does_not_have_is_an_error(setting, problem):
    with pytest.raises(ValueError, match=re.escape(problem)):
        apply_settings({"admm": {"rho": 100.0}, "rooms": [{"occupants": 2}]}, [setting])
