"""The run record's framing, its reader and the Recorder on a real (in-process) Zenoh session; no
child processes."""

from __future__ import annotations

import gzip
import hashlib
import shutil
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from dmpc.bus import free_local_endpoint, zenoh_config
from dmpc.records.inspection import inspect_record
from dmpc.records.reconstruct import reconstruct_events
from dmpc.records.record import (
    REJECTED_FRAMES_PER_STEP,
    REJECTED_KEEP_BYTES,
    RECORD_FILE,
    DamagedRegion,
    RECORD_FORMAT,
    RECORD_VERSION,
    Recorder,
    RecordError,
    compress_segment,
    pack_frame,
    read_record,
    record_path,
)
from dmpc.records import record as record_module
from dmpc.messages import BusKeys, PlantForecast, PlantMeasurement, PlantTrigger, StepStart, ZoneTemperature, decode, encode
from dmpc.run_control import new_run_key, signed
from dmpc.output.rundir import RunDirectoryUnwritable

PREFIX = "dmpc/record_test/0123abcd"
PLANT_INCARNATION = "00112233445566778899aabbccddeeff"
COORDINATOR_INCARNATION = "fedcba9876543210fedcba9876543210"


def header(scenario, **changes) -> dict:
    return {
        "format": RECORD_FORMAT,
        "version": RECORD_VERSION,
        "prefix": PREFIX,
        "run_id": "0123abcd",
        "scenario": scenario.model_dump(mode="json"),
        "started_at": 1_700_000_000.0,
        "steps": 4,
    } | changes


def measurement(step: int) -> bytes:
    return encode(
        PlantMeasurement(
            sender="plant", incarnation=PLANT_INCARNATION, step=step, iteration=0, simulated_time_s=900.0 * (step + 1), rooms={}, sent_at=1_700_000_000.5
        )
    )


def step_start(step: int) -> bytes:
    return encode(
        StepStart(
            sender="coordinator",
            incarnation=COORDINATOR_INCARNATION,
            step=step,
            iteration=0,
            simulated_time_s=900.0 * step,
            iteration_budget=7,
            deadline_s=60.0,
            participants=["room1"],
            sent_at=1_700_000_000.5,
        )
    )


def message_frame(key: str, payload: bytes, m: float, sender: str | None = "plant") -> dict:
    return {"t": 1_700_000_000.0 + m, "m": m, "key": f"{PREFIX}/{key}", "sender": sender, "payload": payload}


def write_frames(path, frames: list[dict]) -> list[bytes]:
    packed = [pack_frame(f) for f in frames]
    path.write_bytes(b"".join(packed))
    return packed


def a_run(scenario) -> list[dict]:
    return [
        header(scenario),
        {"t": 1_700_000_000.1, "m": 0.1, "key": f"{PREFIX}/plant/alive/{PLANT_INCARNATION}", "alive": True},
        message_frame("coordinator/step", step_start(0), 0.2, sender="coordinator"),
        message_frame("plant/measurement", measurement(0), 0.3),
        {"t": 1_700_000_000.4, "m": 0.4, "sync": 0},
        message_frame("coordinator/step", step_start(1), 0.5, sender="coordinator"),
        message_frame("plant/measurement", measurement(1), 0.6),
        {"t": 1_700_000_000.7, "m": 0.7, "sync": 1},
    ]


def test_frames_written_back_to_back_are_read_in_order(tmp_path, scenario):
    frames = a_run(scenario)
    write_frames(tmp_path / RECORD_FILE, frames)
    record = read_record(tmp_path / RECORD_FILE)
    assert record.header == frames[0]
    assert record.frames == frames[1:]
    assert record.torn_tail_bytes == 0
    assert record.sync_steps == [0, 1] and record.last_sync == 1
    assert record.complete_steps == 2
    assert [m.kind for m in record.messages()] == ["step_start", "plant_measurement"] * 2
    assert record.scenario().name == scenario.name
    assert record.keys.prefix == PREFIX


def test_the_run_directory_stands_for_its_record(tmp_path, scenario):
    write_frames(tmp_path / RECORD_FILE, a_run(scenario))
    assert record_path(tmp_path) == tmp_path / RECORD_FILE
    assert read_record(tmp_path).frames == read_record(tmp_path / RECORD_FILE).frames


def test_a_record_with_its_last_49_bytes_cut_off_is_read_up_to_the_last_whole_frame(tmp_path, scenario):
    path = tmp_path / RECORD_FILE
    frames = a_run(scenario)
    packed = write_frames(path, frames)
    data = path.read_bytes()
    path.write_bytes(data[:-49])
    ends = [sum(len(p) for p in packed[: i + 1]) for i in range(len(packed))]
    whole = [i for i, end in enumerate(ends) if end <= len(data) - 49]
    assert len(whole) < len(frames) - 1, "the cut reaches into the frame before the last sync marker"
    record = read_record(path)
    assert record.frames == frames[1 : whole[-1] + 1], "every whole frame, the cut one left out"
    assert record.torn_tail_bytes == len(data) - 49 - ends[whole[-1]] and record.damage == []
    assert record.size_bytes == len(data) - 49
    assert record.last_sync == 0 and record.complete_steps == 1


def test_a_cut_payload_is_a_torn_tail_not_a_rejected_message(tmp_path, scenario):
    path = tmp_path / RECORD_FILE
    frames = a_run(scenario)[:4]
    packed = write_frames(path, frames)
    path.write_bytes(path.read_bytes()[: -(len(packed[-1]) // 2)])
    record = read_record(path)
    assert record.frames == frames[1:3]
    assert record.complete_steps == 0, "the measurement of step 0 was cut off"
    assert record.torn_tail_bytes == len(packed[-1]) - len(packed[-1]) // 2


def test_bytes_at_the_end_that_open_no_frame_are_damage_not_a_torn_tail(tmp_path, scenario):
    path = tmp_path / RECORD_FILE
    frames = a_run(scenario)
    packed = write_frames(path, frames)
    with open(path, "ab") as f:
        f.write(msgpack.packb([1, 2, 3]) + b"\xc1garbage")
    record = read_record(path)
    assert record.frames == frames[1:]
    assert record.torn_tail_bytes == 0
    whole = sum(map(len, packed))
    assert record.damage == [DamagedRegion(whole, 12, 0, 1, None)]
    assert record.damage_summary() == "12 bytes skipped in 1 damaged region"


def test_flipped_bytes_in_the_middle_are_skipped_and_the_frames_after_them_read(tmp_path, scenario):
    path = tmp_path / RECORD_FILE
    frames = a_run(scenario)
    packed = write_frames(path, frames)
    data = bytearray(path.read_bytes())
    start = sum(map(len, packed[:3]))  # the measurement of step 0
    data[start + 20 : start + 30] = bytes(b ^ 0xFF for b in data[start + 20 : start + 30])
    path.write_bytes(bytes(data))
    record = read_record(path)
    assert record.frames == frames[1:3] + frames[4:], "the damaged frame alone is lost"
    assert record.damage == [DamagedRegion(start, len(packed[3]), 1, None, 0)]
    assert record.torn_tail_bytes == 0
    assert record.measured_steps == [1] and record.complete_steps == 0 and record.missing_steps == [0]
    assert (
        record.damage[0].describe()
        == f"bytes {start:,}-{start + len(packed[3]) - 1:,} ({len(packed[3]):,} bytes, 1 frame opening in it) before the first sync marker (step 0)"
    )


def test_a_frame_cut_short_in_the_middle_is_damage(tmp_path, scenario):
    path = tmp_path / RECORD_FILE
    frames = a_run(scenario)
    packed = write_frames(path, frames)
    half = packed[5][: len(packed[5]) // 2]  # the StepStart of step 1, its second half gone
    path.write_bytes(b"".join(packed[:5]) + half + b"".join(packed[6:]))
    record = read_record(path)
    assert record.frames == frames[1:5] + frames[6:]
    assert record.damage == [DamagedRegion(sum(map(len, packed[:5])), len(half), 1, 0, 1)]
    assert record.measured_steps == [0, 1] and record.torn_tail_bytes == 0


def test_a_version_1_record_is_read_and_resynchronised_past_damage(tmp_path, scenario):
    path = tmp_path / RECORD_FILE
    frames = [header(scenario, version=1)] + a_run(scenario)[1:]
    packed = [pack_frame(f, version=1) for f in frames]
    start = sum(map(len, packed[:3]))
    broken = b"\xc1" + packed[3][1:]  # the measurement's map opens with a byte msgpack never uses
    path.write_bytes(b"".join(packed[:3]) + broken + b"".join(packed[4:]))
    record = read_record(path)
    assert record.version == 1 and record.frames == frames[1:3] + frames[4:]
    assert record.damage == [DamagedRegion(start, len(packed[3]), 0, None, 0)]
    path.write_bytes(b"".join(packed)[:-5])
    cut = read_record(path)
    assert cut.frames == frames[1:-1] and cut.torn_tail_bytes == len(packed[-1]) - 5 and cut.damage == []


def test_messages_that_do_not_decode_are_kept_with_their_rejection(tmp_path, scenario):
    frames = [
        header(scenario),
        message_frame("plant/measurement", b"\x93\x01\x02\x03", 0.1, sender=None),
        message_frame("plant/measurement", step_start(0), 0.2, sender=None),
        message_frame("not/a/dmpc/key", measurement(0), 0.3, sender=None),
    ]
    write_frames(tmp_path / RECORD_FILE, frames)
    recorded = read_record(tmp_path).recorded_messages
    assert [r.rejection.reason_kind if r.rejection else None for r in recorded] == ["not_a_message", "wrong_kind", None]
    assert recorded[2].kind is None and recorded[2].message is None, "a key outside the contract is foreign, not rejected"
    assert [r.payload for r in recorded] == [f["payload"] for f in frames[1:]]


@pytest.mark.parametrize(
    "content, problem",
    [
        (b"", "no whole header"),
        (pack_frame({"format": RECORD_FORMAT, "version": RECORD_VERSION, "prefix": PREFIX})[:-3], "no whole header"),
        (pack_frame({"format": "something-else", "version": 1}), "not a dmpc run record"),
        (pack_frame({"format": RECORD_FORMAT, "version": 99}), "record version 99"),
        (b"\xc1\xc1\xc1", "no whole header"),
    ],
)
def test_a_file_without_a_whole_dmpc_header_is_not_a_record(tmp_path, content, problem):
    path = tmp_path / RECORD_FILE
    path.write_bytes(content)
    with pytest.raises(RecordError, match=problem):
        read_record(path)


def test_a_missing_record_is_a_record_error(tmp_path):
    with pytest.raises(RecordError, match="cannot read the run record"):
        read_record(tmp_path / "nothing-here")


def test_the_recorder_records_messages_as_sent_liveliness_and_durable_sync_markers(tmp_path, scenario):
    keys = BusKeys(PREFIX)
    foreign_payload = b"\x00 not msgpack"
    with zenoh.open(zenoh_config("peer", listen=[free_local_endpoint()], multicast=False)) as session:
        seen_token, seen_gone = threading.Event(), threading.Event()

        def on_token(sample):
            (seen_token if sample.kind == zenoh.SampleKind.PUT else seen_gone).set()

        with Recorder(session, keys, scenario, "0123abcd", 4, tmp_path) as recorder:
            recorder.admit("coordinator", COORDINATOR_INCARNATION)  # as the coordinator's process does first
            # declared after the recorder's: on this session it is called after the recorder's
            watch = session.liveliness().declare_subscriber(f"{PREFIX}/**", on_token)
            token = session.liveliness().declare_token(keys.plant_alive(PLANT_INCARNATION))
            assert seen_token.wait(5.0)
            deadline = time.monotonic() + 5.0  # the recorder's own callback may run after ours on a loaded machine
            while ("plant", PLANT_INCARNATION) not in recorder.members and time.monotonic() < deadline:
                time.sleep(0.01)
            assert ("plant", PLANT_INCARNATION) in recorder.members, "the recorder saw the plant's token: its measurements are a member's"
            session.put(keys.step_start(), step_start(0))
            session.put(keys.zone_cca("room1"), foreign_payload)
            session.put(keys.plant_measurement(), measurement(0))
            recorder.sync(0)
            durable = read_record(tmp_path)  # read by another reader while the recorder is still open
            token.undeclare()
            assert seen_gone.wait(5.0)
            watch.undeclare()
            session.put(keys.step_start(), step_start(1))
            session.put(keys.plant_measurement(), measurement(1))
            recorder.sync(1)  # waits until the measurement of step 1, put last, is recorded
        record = read_record(tmp_path)
    assert durable.frames[-1]["sync"] == 0 and durable.torn_tail_bytes == 0
    assert record.header["format"] == RECORD_FORMAT and record.header["prefix"] == PREFIX
    assert record.header["run_id"] == "0123abcd" and record.header["steps"] == 4
    assert record.header["scenario"] == scenario.model_dump(mode="json")
    messages = [f for f in record.frames if "payload" in f]
    assert [(f["key"], f["sender"], f["payload"]) for f in messages] == [
        (keys.step_start(), "coordinator", step_start(0)),
        (keys.zone_cca("room1"), None, foreign_payload),
        (keys.plant_measurement(), "plant", measurement(0)),
        (keys.step_start(), "coordinator", step_start(1)),
        (keys.plant_measurement(), "plant", measurement(1)),
    ]
    liveliness = [(f["key"], f["alive"]) for f in record.frames if "alive" in f]
    assert liveliness == [(keys.plant_alive(PLANT_INCARNATION), True), (keys.plant_alive(PLANT_INCARNATION), False)]
    assert [(f["member"], f["incarnation"]) for f in record.frames if "member" in f] == [("coordinator", COORDINATOR_INCARNATION)]
    assert record.members == {("coordinator", COORDINATOR_INCARNATION), ("plant", PLANT_INCARNATION)}, "the plant a member by its token"
    order = [("sync" if "sync" in f else f["key"]) for f in record.frames if "alive" not in f and "member" not in f]
    assert order == [keys.step_start(), keys.zone_cca("room1"), keys.plant_measurement(), "sync", keys.step_start(), keys.plant_measurement(), "sync"], (
        "each marker follows its step's measurement"
    )
    times = [f["m"] for f in record.frames]
    assert times == sorted(times) and all(f["t"] > record.header["started_at"] - 1 for f in record.frames)
    assert record.sync_steps == [0, 1] and record.complete_steps == 2 and recorder.callback_errors == 0


def members_of_the_run(session, keys, recorder):
    """The coordinator admitted and the plant's token seen by ``recorder``, as in a run; the token."""
    recorder.admit("coordinator", COORDINATOR_INCARNATION)
    token = session.liveliness().declare_token(keys.plant_alive(PLANT_INCARNATION))
    deadline = time.monotonic() + 5.0
    while ("plant", PLANT_INCARNATION) not in recorder.members and time.monotonic() < deadline:
        time.sleep(0.01)  # the recorder's liveliness callback, on a zenoh thread
    assert ("plant", PLANT_INCARNATION) in recorder.members
    return token


def test_sync_waits_for_the_measurement_of_its_step(tmp_path, scenario):
    keys = BusKeys(PREFIX)
    with zenoh.open(zenoh_config("peer", listen=[free_local_endpoint()], multicast=False)) as session:
        with Recorder(session, keys, scenario, None, 1, tmp_path, measurement_wait_s=5.0) as recorder:
            token = members_of_the_run(session, keys, recorder)
            late = threading.Timer(0.3, lambda: session.put(keys.plant_measurement(), measurement(0)))
            late.start()
            recorder.sync(0)
            late.join()
        token.undeclare()  # after the recorder's end: not in the record
    frames = read_record(tmp_path).frames
    assert "sync" in frames[-1] and frames[-2]["key"] == keys.plant_measurement()


def test_a_measurement_that_comes_twice_is_recorded_once(tmp_path, scenario):
    """A plant come back answers the coordinator's history query with a step whose measurement also
    came, or is still coming, through the subscription: whichever comes first is recorded, the
    second is not (the record keeps one measurement a step); both are still handed on."""
    keys = BusKeys(PREFIX)
    handed_on = []
    with zenoh.open(zenoh_config("peer", listen=[free_local_endpoint()], multicast=False)) as session:
        with Recorder(session, keys, scenario, None, 2, tmp_path, measurement_wait_s=5.0) as recorder:
            recorder.hand_on((keys.plant_measurement(),), lambda key, message, rejection: handed_on.append(message.step))
            token = members_of_the_run(session, keys, recorder)
            session.put(keys.plant_measurement(), measurement(0))  # live first, then fetched
            recorder.sync(0)
            recorder.record_message(keys.plant_measurement(), measurement(0))
            recorder.record_message(keys.plant_measurement(), measurement(1))  # fetched first, then live
            session.put(keys.plant_measurement(), measurement(1))
            deadline = time.monotonic() + 5.0
            while handed_on.count(1) < 1 and time.monotonic() < deadline:
                time.sleep(0.01)  # the subscriber's callback, on a zenoh thread
            recorder.sync(1)
        token.undeclare()
    record = read_record(tmp_path)
    assert sorted(m.step for m in record.messages() if m.kind == "plant_measurement") == [0, 1]
    assert handed_on == [0, 1]  # the subscription's copies; a query's reply is recorded, not handed on


def test_a_strangers_rejected_payloads_cost_the_record_a_bounded_number_of_bytes(tmp_path, scenario):
    keys = BusKeys(PREFIX)
    blob = bytes(range(256)) * 400  # 100 kB that is no message
    flood = REJECTED_FRAMES_PER_STEP + 2000
    with zenoh.open(zenoh_config("peer", listen=[free_local_endpoint()], multicast=False)) as session:
        with Recorder(session, keys, scenario, None, 1, tmp_path, measurement_wait_s=10.0) as recorder:
            token = members_of_the_run(session, keys, recorder)
            session.put(keys.zone_cca("room1"), blob)
            for _ in range(flood - 1):
                session.put(keys.zone_cca("room1"), b"\x00 not msgpack")
            # put last: sync waits for it, so every payload above is in (step 5: the record has no step to recompute)
            session.put(keys.plant_measurement(), measurement(5))
            recorder.sync(5)
            token.undeclare()
    record = read_record(tmp_path)
    capped = [f for f in record.frames if "size" in f]
    assert len(capped) == 1 and capped[0]["payload"] == blob[:REJECTED_KEEP_BYTES] and capped[0]["size"] == len(blob)
    assert capped[0]["sha256"] == hashlib.sha256(blob).hexdigest() and capped[0]["reason"] == "not_msgpack"
    recorded = [r for r in record.recorded_messages if r.rejection is not None]
    assert len(recorded) == REJECTED_FRAMES_PER_STEP, "the first of the step recorded, the rest counted"
    assert record.rejections_counted() == {"not_msgpack": flood - REJECTED_FRAMES_PER_STEP}
    assert inspect_record(record).rejected_by_reason == {"not_msgpack": flood}
    bound = len(pack_frame(header(scenario))) + (REJECTED_FRAMES_PER_STEP + 1) * 150 + 2 * REJECTED_KEEP_BYTES + 1000
    assert record.size_bytes < bound, "bounded: neither the 100 kB blob nor a frame per payload of the flood"
    events = [e for e in reconstruct_events(record) if e["event"] == "message_rejected"]
    assert sum(e["count"] for e in events) == flood


def test_a_write_that_fails_stops_recording_tells_the_owner_once_and_leaves_the_record_readable(tmp_path, scenario):
    keys = BusKeys(PREFIX)
    told = []
    with zenoh.open(zenoh_config("peer", listen=[free_local_endpoint()], multicast=False)) as session:
        recorder = Recorder(session, keys, scenario, None, 4, tmp_path, measurement_wait_s=5.0)
        token = members_of_the_run(session, keys, recorder)
        recorder.on_failure = told.append
        session.put(keys.step_start(), step_start(0))
        session.put(keys.plant_measurement(), measurement(0))
        recorder.sync(0)
        recorder._file = open("/dev/full", "wb")  # from here on every write fails: ENOSPC, as on a full disk
        session.put(keys.step_start(), step_start(1))
        session.put(keys.plant_measurement(), measurement(1))
        with pytest.raises(RunDirectoryUnwritable, match=r"No space left on device \(ENOSPC\); the record is readable and holds steps 0-0"):
            recorder.sync(1)
        session.put(keys.step_start(), step_start(2))  # still handed on, never written again
        token.undeclare()
        recorder.close()
    assert len(told) == 1 and told[0].path == tmp_path / RECORD_FILE
    record = read_record(tmp_path)
    assert record.sync_steps == [0] and record.complete_steps == 1 and record.damage == []


# -- strangers: well-formed messages from no member of the run --------------------------------------
ZONE_INCARNATION = "0123456789abcdef0123456789abcdef"
STRANGER_INCARNATION = "deadbeefdeadbeefdeadbeefdeadbeef"


def rejected_by_reason(record) -> dict[str, int]:
    """What ``dmpc inspect`` counts as rejected: the recorded rejections and the ones only counted."""
    counts: dict[str, int] = dict(record.rejections_counted())
    for recorded in record.recorded_messages:
        if recorded.rejection is not None:
            counts[recorded.rejection.reason_kind] = counts.get(recorded.rejection.reason_kind, 0) + 1
    return counts


def trajectory(incarnation: str, step: int, rows: int = 4) -> bytes:
    return encode(
        ZoneTemperature(
            sender="room1", incarnation=incarnation, step=step, iteration=1, zone_id="room1", initial_K=293.0, trajectory_K=np.full((rows, 2), 293.0)
        )
    )


def test_a_strangers_well_formed_messages_are_recorded_capped_and_read_as_nobodys(tmp_path, scenario):
    keys, run_key = BusKeys(PREFIX), new_run_key()
    start = StepStart(
        sender="coordinator",
        incarnation=COORDINATOR_INCARNATION,
        step=0,
        iteration=0,
        simulated_time_s=0.0,
        iteration_budget=7,
        deadline_s=60.0,
        participants=["room1"],
    )
    trigger = PlantTrigger(sender="coordinator", incarnation=COORDINATOR_INCARNATION, step=0, iteration=0, zone_inputs={}, cca_mass_flow_kg_s={})
    forecast = encode(
        PlantForecast(sender="plant", incarnation=PLANT_INCARNATION, step=0, iteration=0, zone_id="room1", start_time_s=0.0, sampling_s=900.0, series={})
    )
    stranger_measurement = measurement(0).replace(PLANT_INCARNATION.encode(), STRANGER_INCARNATION.encode())
    with zenoh.open(zenoh_config("peer", listen=[free_local_endpoint()], multicast=False)) as session:
        with Recorder(session, keys, scenario, None, 1, tmp_path, measurement_wait_s=5.0, run_key=run_key) as recorder:
            token = members_of_the_run(session, keys, recorder)
            recorder.admit("room1", ZONE_INCARNATION)  # as the coordinator does when it accepts room1's registration
            session.put(keys.step_start(), encode(signed(run_key, PREFIX, start)))
            session.put(keys.step_start(), encode(start))  # the coordinator's incarnation, read off the bus, without the run's key
            session.put(keys.plant_trigger(), encode(signed(run_key, PREFIX, trigger)))
            session.put(keys.zone_temperature("room1"), trajectory(ZONE_INCARNATION, 0))
            session.put(keys.zone_temperature("room1"), trajectory(STRANGER_INCARNATION, 0))  # room1 as nobody registered it
            session.put(keys.zone_temperature("room2"), trajectory(ZONE_INCARNATION, 0))  # room1's incarnation on room2's key
            session.put(keys.plant_forecast("room1"), encode(signed(run_key, PREFIX, decode(forecast))))  # the plant's, on a key that names a zone
            session.put(keys.plant_measurement(), stranger_measurement)  # a plant whose token nobody saw
            session.put(keys.plant_measurement(), measurement(0))  # the plant's incarnation, read off the bus, without the run's key
            session.put(keys.plant_measurement(), encode(signed(run_key, PREFIX, decode(measurement(0)))))
            recorder.sync(0)
            token.undeclare()
    record = read_record(tmp_path)
    assert [(m.kind, m.incarnation) for m in record.messages()] == [
        ("step_start", COORDINATOR_INCARNATION),
        ("plant_trigger", COORDINATOR_INCARNATION),
        ("zone_temperature", ZONE_INCARNATION),
        ("plant_forecast", PLANT_INCARNATION),
        ("plant_measurement", PLANT_INCARNATION),
    ]
    capped = [f for f in record.frames if f.get("reason") == "unknown_sender"]
    assert [(f["key"], f["sender"], f["incarnation"]) for f in capped] == [
        (keys.step_start(), "coordinator", COORDINATOR_INCARNATION),
        (keys.zone_temperature("room1"), "room1", STRANGER_INCARNATION),
        (keys.zone_temperature("room2"), "room1", ZONE_INCARNATION),
        (keys.plant_measurement(), "plant", STRANGER_INCARNATION),
        (keys.plant_measurement(), "plant", PLANT_INCARNATION),
    ]
    assert capped[3]["size"] == len(stranger_measurement) and capped[3]["sha256"] == hashlib.sha256(stranger_measurement).hexdigest()
    assert all(len(f["payload"]) <= REJECTED_KEEP_BYTES for f in capped)
    assert rejected_by_reason(record) == {"unknown_sender": 5}
    taken = [m for m in record.messages() if m.kind == "plant_measurement"]
    assert len(taken) == 1 and taken[0].tag, "the measurement taken is the signed one"
    assert record.members == {("coordinator", COORDINATOR_INCARNATION), ("plant", PLANT_INCARNATION), ("room1", ZONE_INCARNATION)}


def fuzz(keys: BusKeys, count: int, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """``count`` payloads no member sent, a mix: random bytes on a zone's key, a stranger's
    well-formed 16 kB trajectory, random bytes on a key outside the contract, each of 4-16 kB."""
    stranger = trajectory(STRANGER_INCARNATION, 0, rows=1000)
    kinds = [
        lambda: (keys.zone_cca("room1"), rng.bytes(4096)),
        lambda: (keys.zone_temperature("room1"), stranger),
        lambda: (f"{PREFIX}/no/such/key", rng.bytes(8192)),
    ]
    return [kinds[i % 3]() for i in range(count)]


def record_steps(path, scenario, steps: int, flood_per_step: int = 0, first_step: int = 0, fuzz_per_step: int = 0, **recorder_settings) -> tuple[int, int]:
    """A run's member traffic for ``steps`` steps, with ``flood_per_step`` well-formed 16 kB
    trajectories from a stranger each step (and ``fuzz_per_step`` payloads of :func:`fuzz`); the
    record's size and the bytes the stranger sent."""
    keys, sent = BusKeys(PREFIX), 0
    flood = trajectory(STRANGER_INCARNATION, 0, rows=1000)
    rng = np.random.default_rng(7)
    with zenoh.open(zenoh_config("peer", listen=[free_local_endpoint()], multicast=False)) as session:
        with Recorder(session, keys, scenario, None, steps, path, measurement_wait_s=10.0, **recorder_settings) as recorder:
            token = members_of_the_run(session, keys, recorder)
            recorder.admit("room1", ZONE_INCARNATION)
            for step in range(first_step, steps):
                session.put(keys.step_start(), step_start(step))
                for _ in range(flood_per_step):
                    session.put(keys.zone_temperature("room1"), flood)
                    sent += len(flood)
                for key, payload in fuzz(keys, fuzz_per_step, rng):
                    session.put(key, payload)
                    sent += len(payload)
                session.put(keys.zone_temperature("room1"), trajectory(ZONE_INCARNATION, step, rows=24))
                session.put(keys.plant_measurement(), measurement(step))  # last: sync waits for it, so the flood above is in
                recorder.sync(step)
            token.undeclare()
    return read_record(path).size_bytes, sent


def test_a_flood_of_well_formed_strangers_costs_the_record_a_bounded_number_of_bytes_over_the_same_run_without_it(tmp_path, scenario):
    steps = 3
    quiet, _ = record_steps(tmp_path / "quiet", scenario, steps)
    flooded, sent = record_steps(tmp_path / "flooded", scenario, steps, flood_per_step=REJECTED_FRAMES_PER_STEP + 300)
    # the stated bound: per step at most REJECTED_FRAMES_PER_STEP capped frames of the kept bytes and
    # their size, digest, sender and incarnation (under 500 B more each), and one frame of counts
    bound = steps * (REJECTED_FRAMES_PER_STEP * (REJECTED_KEEP_BYTES + 500) + 200)
    assert sent > 20 * bound, "the flood is large"
    assert flooded - quiet <= bound, (flooded, quiet, bound)
    record = read_record(tmp_path / "flooded")
    assert [(m.kind, m.step) for m in record.messages()] == [(m.kind, m.step) for m in read_record(tmp_path / "quiet").messages()]
    assert rejected_by_reason(record) == {"unknown_sender": steps * (REJECTED_FRAMES_PER_STEP + 300)}
    print(f"records: {quiet} B without the flood, {flooded} B with {sent / 1e6:.1f} MB of it (bound {bound} B over)")


def test_a_fuzzed_day_costs_the_record_at_most_the_stated_bound_per_step_over_the_same_day_without_it(tmp_path, scenario):
    steps = round(86400 / scenario.sampling_s)  # a simulated day
    quiet, _ = record_steps(tmp_path / "quiet", scenario, steps)
    fuzzed, sent = record_steps(tmp_path / "fuzzed", scenario, steps, fuzz_per_step=REJECTED_FRAMES_PER_STEP + 60)
    bound = steps * (REJECTED_FRAMES_PER_STEP * (REJECTED_KEEP_BYTES + 500) + 200)  # the bound stated in the test above
    assert sent > 3 * bound and fuzzed - quiet <= bound, (fuzzed, quiet, bound, sent)
    record = read_record(tmp_path / "fuzzed")
    assert [(m.kind, m.step) for m in record.messages()] == [(m.kind, m.step) for m in read_record(tmp_path / "quiet").messages()]
    rejected = rejected_by_reason(record)
    foreign_recorded = sum(1 for r in record.recorded_messages if r.kind is None)  # the counted ones are in rejected's "foreign_key"
    assert sum(rejected.values()) + foreign_recorded == steps * (REJECTED_FRAMES_PER_STEP + 60), "every fuzzed payload recorded capped or counted"
    print(f"a day of {steps} steps: {quiet} B without fuzz, {fuzzed} B with {sent / 1e6:.1f} MB of it (bound {bound} B over)")


def test_a_record_from_before_member_frames_ignores_zone_messages_of_incarnations_it_never_saw_alive(tmp_path, scenario):
    frames = a_run(scenario)
    frames[1:1] = [{"t": 1_700_000_000.1, "m": 0.1, "key": f"{PREFIX}/zone/room1/alive/{ZONE_INCARNATION}", "alive": True}]
    frames[4:4] = [
        message_frame("zone/room1/temperature", trajectory(ZONE_INCARNATION, 0), 0.25, sender="room1"),
        message_frame("zone/room1/temperature", trajectory(STRANGER_INCARNATION, 0), 0.25, sender="room1"),  # recorded whole, as recorders did
    ]
    write_frames(tmp_path / RECORD_FILE, frames)
    record = read_record(tmp_path)
    assert record.members is None
    assert [(m.kind, m.incarnation) for m in record.messages() if m.kind == "zone_temperature"] == [("zone_temperature", ZONE_INCARNATION)]
    assert [m.kind for m in record.messages()].count("step_start") == 2, "the coordinator's and the plant's as before"
    assert rejected_by_reason(record) == {"unknown_sender": 1}


def record_files(directory) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.startswith("record"))


def test_a_long_record_is_written_in_segments_compressed_and_read_as_one(tmp_path, scenario):
    record_steps(tmp_path / "one", scenario, 5)
    record_steps(tmp_path / "segmented", scenario, 5, segment_steps=2)
    assert record_files(tmp_path / "one") == [RECORD_FILE]
    assert record_files(tmp_path / "segmented") == ["record-0001.msgpack.gz", "record-0002.msgpack", "record.msgpack.gz"], (
        "segments of two steps; the ended ones compressed, the last one not"
    )
    one, segmented = read_record(tmp_path / "one"), read_record(tmp_path / "segmented")
    assert [(m.kind, m.step, m.incarnation) for m in segmented.messages()] == [(m.kind, m.step, m.incarnation) for m in one.messages()]
    assert segmented.sync_steps == [0, 1, 2, 3, 4] and segmented.complete_steps == 5
    assert not segmented.damage and segmented.torn_tail_bytes == 0
    assert not any("segment" in f for f in segmented.frames), "segment frames are the reader's, not the run's"
    assert segmented.header == one.header | {"started_at": segmented.header["started_at"]}
    # each compressed segment is plain gzip: decompressed, it is a record of whole frames
    (tmp_path / "segment1.msgpack").write_bytes(gzip.decompress((tmp_path / "segmented" / "record-0001.msgpack.gz").read_bytes()))
    with pytest.raises(RecordError, match="segment 1 of a record of 'dmpc/record_test/0123abcd', not its first file"):
        read_record(tmp_path / "segment1.msgpack")
    (tmp_path / "segment0.msgpack").write_bytes(gzip.decompress((tmp_path / "segmented" / "record.msgpack.gz").read_bytes()))
    assert read_record(tmp_path / "segment0.msgpack").sync_steps == [0, 1], "segment 0 ends at the sync marker of its last step"


def test_damage_in_a_compressed_segment_costs_one_gzip_member_and_is_named(tmp_path, scenario, monkeypatch):
    monkeypatch.setattr(record_module, "GZIP_MEMBER_BYTES", 1)  # a member per frame
    record_steps(tmp_path, scenario, 6, segment_steps=2)
    segment = tmp_path / "record-0001.msgpack.gz"
    data = bytearray(segment.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 8] = bytes(8)
    segment.write_bytes(bytes(data))
    record = read_record(tmp_path)
    assert len(record.damage) == 1
    region = record.damage[0]
    assert region.segment == "record-0001.msgpack.gz" and region.compressed and region.offset <= middle < region.offset + region.length
    assert region.after_sync in (1, 2) and region.before_sync in (2, 3), "inside segment 1, which holds steps 2 and 3"
    assert region.describe().startswith("record-0001.msgpack.gz: compressed bytes that do not decompress")
    assert {0, 1, 4, 5} <= set(record.measured_steps) and len(record.measured_steps) >= 5, "one frame lost, the other segments whole"
    assert record.steps_in_damage(6) and set(record.steps_in_damage(6)) <= {2, 3}


def test_a_missing_segment_is_damage_between_its_neighbours_and_a_foreign_one_is_refused(tmp_path, scenario):
    record_steps(tmp_path, scenario, 6, segment_steps=2)
    kept = (tmp_path / "record-0001.msgpack.gz").read_bytes()
    (tmp_path / "record-0001.msgpack.gz").unlink()
    record = read_record(tmp_path)
    assert [region.describe() for region in record.damage] == ["segment record-0001.msgpack missing, between the sync markers of steps 1 and 4"]
    assert record.measured_steps == [0, 1, 4, 5] and record.missing_steps == [2, 3]
    foreign = pack_frame({"t": 1_700_000_000.0, "m": 1.0, "segment": 1, "prefix": "dmpc/another_building/99"})
    (tmp_path / "record-0001.msgpack.gz").write_bytes(gzip.compress(foreign))
    with pytest.raises(RecordError, match=r"record-0001\.msgpack\.gz: a segment of 'dmpc/another_building/99', not of this record"):
        read_record(tmp_path)
    (tmp_path / "record-0001.msgpack.gz").write_bytes(kept)
    assert read_record(tmp_path).measured_steps == [0, 1, 2, 3, 4, 5]


def test_a_resumed_record_goes_on_in_a_new_segment_after_a_compressed_one_and_a_new_run_drops_old_segments(tmp_path, scenario):
    record_steps(tmp_path, scenario, 4, segment_steps=2)
    assert compress_segment(tmp_path / "record-0001.msgpack") == tmp_path / "record-0001.msgpack.gz"
    record_steps(tmp_path, scenario, 6, first_step=4, segment_steps=2, resume=True)
    assert record_files(tmp_path) == ["record-0001.msgpack.gz", "record-0002.msgpack", "record.msgpack.gz"]
    record = read_record(tmp_path)
    assert record.sync_steps == [0, 1, 2, 3, 4, 5] and not record.damage
    shutil.copy(tmp_path / "record-0002.msgpack", tmp_path / "kept.msgpack")
    record_steps(tmp_path, scenario, 1, segment_steps=2)  # a new run in the same directory
    assert record_files(tmp_path) == [RECORD_FILE] and read_record(tmp_path).sync_steps == [0]
