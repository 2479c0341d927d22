"""The bus contract: keys, models, codec, rejections (fast, no bus)."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import threading

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays
from pydantic import ValidationError

from dmpc.messages import (
    ANY,
    MESSAGE_TYPES,
    REASON_KINDS,
    SCHEMA_VERSION,
    AdmmSettings,
    BusKeys,
    BusMessage,
    CoordinatorIteration,
    MessageRejected,
    PlantForecast,
    PlantHistoryRequest,
    PlantMeasurement,
    PlantSignals,
    PlantStateRequest,
    PlantTrigger,
    RegisterReply,
    RegisterRequest,
    RejectionCounter,
    RoomMeasurement,
    RoomSignals,
    RunControl,
    StepStart,
    ZoneCca,
    ZonePlan,
    ZoneTemperature,
    building_prefix,
    check_length,
    check_shape,
    decode,
    encode,
    message_json_schema,
    new_incarnation,
    pack,
    safe_decode,
    unpack,
)

HORIZON = 96
COLLOCATION = 2
ZONE_INCARNATION = "0123456789abcdef0123456789abcdef"
COORDINATOR_INCARNATION = "fedcba9876543210fedcba9876543210"
PLANT_INCARNATION = "00112233445566778899aabbccddeeff"


def _ramp(*shape: int, start: float = 0.0) -> np.ndarray:
    return start + np.arange(np.prod(shape), dtype=np.float64).reshape(shape) / 7.0


def zone_temperature(**changes) -> ZoneTemperature:
    fields = dict(
        sender="room1",
        incarnation=ZONE_INCARNATION,
        step=3,
        iteration=2,
        sent_at=1_700_000_000.25,
        zone_id="room1",
        initial_K=293.15,
        trajectory_K=_ramp(HORIZON, COLLOCATION, start=290.0),
    )
    return ZoneTemperature(**(fields | changes))


def sample_messages() -> list[BusMessage]:
    zone = dict(sender="room1", incarnation=ZONE_INCARNATION, step=3, iteration=2, sent_at=1_700_000_000.5, zone_id="room1")
    coordinator = dict(sender="coordinator", incarnation=COORDINATOR_INCARNATION, step=3, iteration=2, sent_at=1_700_000_001.0)
    plant = dict(sender="plant", incarnation=PLANT_INCARNATION, step=3, iteration=0, sent_at=1_700_000_002.0)
    admm = AdmmSettings(rho=100.0, primal_threshold=0.01, dual_threshold=0.2, nash_threshold=0.2, max_iterations=7)
    room = RoomMeasurement(
        air_temperature_K=293.4,
        state_K=_ramp(11, start=291.0),
        applied_inputs={"convector_mass_flow_kg_s": 0.02, "blind_position": 0.5},
        disturbances={"outdoor_temperature_K": 275.0, "solar_facade_W_m2": 120.0},
        heat_flows_W={"wall:room2": -12.5, "door:room2": 3.0, "cca": 150.0},
        kpi_increments={"energy_kJ": 540.0, "discomfort_Kh": 0.0},
    )
    return [
        zone_temperature(),
        ZoneCca(
            **zone,
            circuit_id="cca1",
            mass_flow_kg_s=_ramp(HORIZON) / 1000,
            objective=12.75,
            solve_time_s=0.42,
            solver_status="Solve_Succeeded",
            solver_success=True,
            solver_iterations=31,
        ),
        ZonePlan(
            **zone,
            inputs={
                "convector_mass_flow_kg_s": np.array([0.01]),
                "cca_mass_flow_kg_s": np.array([0.05]),
                "blind_position": np.array([-0.0]),
                "slat_angle_deg": np.array([45.0]),
            },
        ),
        RegisterRequest(**zone | {"step": 0, "iteration": 0}, scenario_name="six_rooms", scenario_hash="ab12"),
        RegisterReply(
            **coordinator, zone_id="room1", accepted=True, scenario_name="six_rooms", scenario_hash="ab12", horizon_steps=HORIZON, sampling_s=900.0, admm=admm
        ),
        StepStart(
            **coordinator,
            simulated_time_s=2700.0,
            iteration_budget=7,
            deadline_s=60.0,
            participants=["room1", "room2"],
            global_cca_kg_s={"cca1": _ramp(HORIZON) / 900},
            duals={"room1": _ramp(HORIZON) - 3.0, "room2": np.zeros(HORIZON)},
        ),
        CoordinatorIteration(
            **coordinator,
            global_cca_kg_s={"cca1": _ramp(HORIZON) / 900},
            duals={"room1": _ramp(HORIZON) - 3.0, "room2": -_ramp(HORIZON)},
            primal_residual_kg_s=0.02,
            dual_residual_kg_s=None,
            nash_residual_K=0.4,
            status="continue",
            next_iteration=3,
            missing_zones=["room3"],
        ),
        RunControl(**coordinator, command="shutdown", reason="run finished"),
        PlantTrigger(
            **coordinator, zone_inputs={"room1": {"convector_mass_flow_kg_s": 0.01}, "room2": {}}, cca_mass_flow_kg_s={"cca1": 0.05}, fallback_zones=["room2"]
        ),
        PlantMeasurement(**plant, simulated_time_s=3600.0, rooms={"room1": room, "room2": room}),
        PlantSignals(
            **plant,
            simulated_time_s=3600.0,
            rooms={
                "room1": RoomSignals(
                    measured={"air_temperature_K": 293.41},
                    applied_inputs={"convector_mass_flow_kg_s": 0.02},
                    disturbances={"outdoor_temperature_K": 275.0, "door_open:room1-room2": 1.0},
                ),
                "room2": RoomSignals(measured={"air_temperature_K": 292.0}, applied_inputs={}, disturbances={}, state_K=_ramp(11, start=291.0)),
            },
        ),
        PlantHistoryRequest(**coordinator | {"iteration": 0}),
        PlantStateRequest(**plant),
        PlantForecast(
            **plant,
            zone_id="room1",
            start_time_s=3600.0,
            sampling_s=900.0,
            series={"outdoor_temperature_K": _ramp(HORIZON, start=270.0), "occupancy": np.ones(HORIZON)},
        ),
    ]


def valid_payload(kind: str = "zone_temperature") -> dict:
    """The msgpack map of a valid sample message of ``kind``, to be spoiled by a test."""
    message = next(m for m in sample_messages() if m.kind == kind)
    return message.model_dump()


def assert_same_message(received: BusMessage, sent: BusMessage) -> None:
    assert type(received) is type(sent)

    def same(a, b) -> None:
        if isinstance(b, np.ndarray):
            assert isinstance(a, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
            assert a.tobytes() == b.tobytes()
        elif isinstance(b, dict):
            assert a.keys() == b.keys()
            for key in b:
                same(a[key], b[key])
        else:
            assert a == b and type(a) is type(b)

    same(received.model_dump(), sent.model_dump())


# -- round trips -------------------------------------------------------------------------------
def test_samples_cover_every_kind():
    assert sorted(m.kind for m in sample_messages()) == sorted(MESSAGE_TYPES)


@pytest.mark.parametrize("message", sample_messages(), ids=lambda m: m.kind)
def test_round_trip_is_bit_for_bit(message):
    payload = encode(message)
    received = decode(payload, expected_kind=message.kind)
    assert_same_message(received, message)
    assert encode(received) == payload


def test_negative_zero_and_extremes_survive():
    trajectory = np.full((HORIZON, COLLOCATION), -0.0)
    trajectory[0, 0] = np.finfo(np.float64).max
    trajectory[1, 1] = np.finfo(np.float64).tiny / 4  # subnormal
    received = decode(encode(zone_temperature(trajectory_K=trajectory)))
    assert received.trajectory_K.tobytes() == trajectory.tobytes()


def test_arrays_are_read_only_snapshots():
    source = _ramp(HORIZON, COLLOCATION)
    message = zone_temperature(trajectory_K=source)
    source[0, 0] = 1e6
    assert message.trajectory_K[0, 0] == 0.0
    with pytest.raises(ValueError):
        message.trajectory_K[0, 0] = 1.0
    with pytest.raises(ValueError):
        decode(encode(message)).trajectory_K[0, 0] = 1.0
    with pytest.raises(ValidationError):
        message.step = 4


def test_decode_accepts_bytes_like_and_objects_with_dunder_bytes():
    payload = encode(zone_temperature())

    class ZBytesLike:
        def __bytes__(self) -> bytes:
            return payload

    for form in (payload, bytearray(payload), memoryview(payload), ZBytesLike()):
        assert decode(form).kind == "zone_temperature"


def test_trajectory_is_packed_as_raw_bytes():
    message = zone_temperature()
    payload = encode(message)
    raw = HORIZON * COLLOCATION * 8
    as_float_list = len(msgpack.packb(message.trajectory_K.tolist()))
    assert as_float_list >= HORIZON * COLLOCATION * 9
    array_only = len(pack(message.trajectory_K))
    assert raw < array_only <= raw + 20
    assert raw < len(payload) <= raw + 250


# -- validation at construction ----------------------------------------------------------------
@pytest.mark.parametrize(
    "trajectory",
    [
        np.full((HORIZON, COLLOCATION), np.nan),
        np.full((HORIZON, COLLOCATION), np.inf),
        np.ones((HORIZON, COLLOCATION), dtype=np.float32),
        np.ones((HORIZON, COLLOCATION), dtype=np.int64),
        np.ones(HORIZON),
        np.ones((HORIZON, COLLOCATION, 1)),
        [[1.0, 2.0]],
    ],
)
def test_bad_arrays_are_refused_at_construction(trajectory):
    with pytest.raises(ValidationError):
        zone_temperature(trajectory_K=trajectory)


def test_zone_messages_must_come_from_their_zone():
    with pytest.raises(ValidationError, match="sent by"):
        zone_temperature(sender="room2")


def test_continue_must_count_up():
    fields = valid_payload("coordinator_iteration") | {"next_iteration": 7}
    with pytest.raises(ValidationError, match="next_iteration"):
        CoordinatorIteration(**fields)


def test_plan_inputs_have_one_length():
    fields = valid_payload("zone_plan")
    fields["inputs"] = {"a": np.zeros(1), "b": np.zeros(2)}
    with pytest.raises(ValidationError, match="different lengths"):
        ZonePlan(**fields)


# -- rejections --------------------------------------------------------------------------------
def _spoiled(message_kind: str = "zone_temperature", /, **changes) -> bytes:
    return pack(valid_payload(message_kind) | changes)


def _without(field: str) -> bytes:
    payload = valid_payload()
    del payload[field]
    return pack(payload)


def _bad_array_ext(dtype: str, shape: list, raw: bytes) -> msgpack.ExtType:
    return msgpack.ExtType(1, msgpack.packb([dtype, shape, raw]))


VALID = encode(zone_temperature())
REJECTED = {
    "truncated": [VALID[: len(VALID) // 2], VALID[:-1], VALID[:1], b""],
    "not_msgpack": [b"\xc1", VALID + b"\x00", b"\x91" * 5000, b"\xa2\xff\xfe"],
    "not_a_message": [pack([1, 2, 3]), pack("zone_temperature"), pack(None)],
    "schema_version": [_spoiled(schema_version=SCHEMA_VERSION + 1), _spoiled(schema_version=True), _spoiled(schema_version="1"), _without("schema_version")],
    "unknown_kind": [_spoiled(kind="zone_humidity"), _spoiled(kind=3), _without("kind")],
    "bad_array": [
        _spoiled(trajectory_K=msgpack.ExtType(9, b"")),
        _spoiled(trajectory_K=_bad_array_ext("<f8", [2, 2], b"\x00" * 31)),
        _spoiled(trajectory_K=_bad_array_ext("<c16", [1], b"\x00" * 16)),
        _spoiled(trajectory_K=_bad_array_ext("O", [1], b"\x00" * 8)),
        _spoiled(trajectory_K=_bad_array_ext("<f8", [-1], b"")),
        _spoiled(trajectory_K=msgpack.ExtType(1, b"\xc1")),
    ],
    "invalid_field": [
        _spoiled(trajectory_K=np.ones((HORIZON, COLLOCATION), dtype=np.int64)),
        _spoiled(trajectory_K=np.ones((HORIZON, COLLOCATION), dtype=np.float32)),
        _spoiled(trajectory_K=np.ones(HORIZON)),
        _spoiled(trajectory_K=np.ones((HORIZON, COLLOCATION)).tolist()),
        _spoiled(initial_K="293.15"),
        _spoiled(step=-1),
        _spoiled(step=1.0),
        _spoiled(step=True),
        _spoiled(sender="room2"),
        _spoiled(zone_id="room/1"),
        _spoiled(incarnation="xyz"),
        _spoiled(surprise=1),
        _without("trajectory_K"),
        _spoiled("coordinator_iteration", status="maybe"),
    ],
    "non_finite": [
        _spoiled(trajectory_K=np.full((HORIZON, COLLOCATION), np.nan)),
        _spoiled(initial_K=float("inf")),
        _spoiled(sent_at=float("nan")),
        _spoiled("coordinator_iteration", duals={"room1": np.array([0.0, np.inf])}),
    ],
}


@pytest.mark.parametrize("reason_kind, payload", [(reason, payload) for reason, payloads in REJECTED.items() for payload in payloads])
def test_each_foreign_payload_is_rejected_with_its_reason(reason_kind, payload):
    with pytest.raises(MessageRejected) as rejected:
        decode(payload)
    assert rejected.value.reason_kind == reason_kind
    assert rejected.value.detail
    counter = RejectionCounter()
    assert safe_decode(payload, counter, "dmpc/test/zone/room1/temperature") is None
    assert counter.counts() == {reason_kind: 1}


def test_wrong_kind_and_unknown_sender():
    counter = RejectionCounter()
    cca = encode(next(m for m in sample_messages() if m.kind == "zone_cca"))
    assert safe_decode(cca, counter, "k", expected_kind="zone_temperature") is None
    assert safe_decode(VALID, counter, "k", known_senders={"room2", "coordinator"}) is None
    assert safe_decode(VALID, counter, "k", expected_kind="zone_temperature", known_senders={"room1"}) is not None
    assert counter.counts() == {"wrong_kind": 1, "unknown_sender": 1}


def test_receiver_checks_lengths_against_its_scenario():
    message = decode(VALID)
    check_length(message.trajectory_K, HORIZON, "trajectory_K")
    check_shape(message.trajectory_K, (HORIZON, COLLOCATION), "trajectory_K")
    with pytest.raises(MessageRejected, match="trajectory_K: length 96, expected 48") as rejected:
        check_length(message.trajectory_K, 48, "trajectory_K")
    assert rejected.value.reason_kind == "wrong_shape"
    with pytest.raises(MessageRejected, match="wrong_shape"):
        check_shape(message.trajectory_K, (HORIZON, 3), "trajectory_K")


def test_every_reason_kind_is_tested():
    # wrong_kind, unknown_sender, wrong_shape: receiver-side checks tested below; out_of_range: the coordinator's (test_coordinator_checks)
    assert set(REJECTED) | {"wrong_kind", "unknown_sender", "wrong_shape", "out_of_range"} == set(REASON_KINDS)


def test_counter_logs_once_per_reason_kind(caplog):
    counter = RejectionCounter()
    with caplog.at_level(logging.WARNING, logger="dmpc.messages.rejections"):
        for _ in range(3):
            safe_decode(b"\xc1", counter, "dmpc/test/zone/room1/cca")
        safe_decode(b"", counter, "dmpc/test/zone/room1/cca")
    assert counter.counts() == {"not_msgpack": 3, "truncated": 1}
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 2
    assert "dmpc/test/zone/room1/cca" in warnings[0] and "not_msgpack" in warnings[0]


def test_counter_is_thread_safe():
    counter = RejectionCounter(logging.getLogger("test_messages.quiet"))
    error = MessageRejected("not_msgpack", "x")

    def hammer() -> None:
        for _ in range(2000):
            counter.reject("k", error)

    threads = [threading.Thread(target=hammer) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert counter.counts() == {"not_msgpack": 16000}


def test_unpack_bounds_declared_container_sizes():
    with pytest.raises(MessageRejected) as rejected:
        unpack(b"\xdd\xff\xff\xff\xff")  # an array declaring 4 billion elements
    assert rejected.value.reason_kind == "not_msgpack"


# -- fuzzing -----------------------------------------------------------------------------------
PAYLOADS = [encode(m) for m in sample_messages()]
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _assert_safe(payload: bytes) -> None:
    counter = RejectionCounter(logging.getLogger("test_messages.quiet"))
    message = safe_decode(payload, counter, "dmpc/fuzz/zone/room1/temperature")
    if message is None:
        assert sum(counter.counts().values()) == 1
    else:
        assert isinstance(message, BusMessage) and counter.counts() == {}
        assert_same_message(decode(encode(message)), message)


@FUZZ
@given(st.binary(max_size=4096))
def test_random_bytes_never_raise(payload):
    _assert_safe(payload)


@FUZZ
@given(st.sampled_from(PAYLOADS), st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 255)), min_size=1, max_size=8))
def test_flipped_bytes_never_raise(payload, flips):
    spoiled = bytearray(payload)
    for position, value in flips:
        spoiled[position % len(spoiled)] = value
    _assert_safe(bytes(spoiled))


@FUZZ
@given(st.sampled_from(PAYLOADS), st.integers(0, 1 << 20), st.integers(0, 1 << 20), st.binary(max_size=64))
def test_cut_and_spliced_payloads_never_raise(payload, start, end, insert):
    start, end = sorted((start % (len(payload) + 1), end % (len(payload) + 1)))
    _assert_safe(payload[:start] + insert + payload[end:])


MSGPACK_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(1 << 63), (1 << 64) - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=20)
    | arrays(st.sampled_from([np.float64, np.float32, np.int64, np.bool_]), array_shapes(min_dims=0, max_dims=3, max_side=4))
    | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=20)),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=4),
    max_leaves=12,
)


@FUZZ
@given(st.sampled_from(sorted(MESSAGE_TYPES)), st.data())
def test_structurally_mutated_payloads_never_raise(kind, data):
    payload = valid_payload(kind)
    field = data.draw(st.sampled_from(sorted(payload) + ["unexpected"]))
    payload[field] = data.draw(MSGPACK_VALUES)
    try:
        encoded = pack(payload)
    except (TypeError, ValueError, OverflowError):
        return  # a value msgpack itself cannot carry
    _assert_safe(encoded)


# -- keys --------------------------------------------------------------------------------------
KEYS = BusKeys(building_prefix("six_rooms"))
INCARNATION = new_incarnation()
KEY_CASES = [
    (KEYS.zone_temperature("room1"), "zone_temperature", "room1"),
    (KEYS.zone_cca("room_2"), "zone_cca", "room_2"),
    (KEYS.zone_plan("Room-3"), "zone_plan", "Room-3"),
    (KEYS.zone_alive("room1", INCARNATION), "zone_alive", "room1"),
    (KEYS.coordinator_iteration(), "coordinator_iteration", None),
    (KEYS.step_start(), "step_start", None),
    (KEYS.coordinator_register(), "coordinator_register", None),
    (KEYS.coordinator_plant_state(), "coordinator_plant_state", None),
    (KEYS.plant_history(), "plant_history", None),
    (KEYS.plant_signals_history(), "plant_signals_history", None),
    (KEYS.coordinator_alive(INCARNATION), "coordinator_alive", None),
    (KEYS.plant_trigger(), "plant_trigger", None),
    (KEYS.plant_measurement(), "plant_measurement", None),
    (KEYS.plant_signals(), "plant_signals", None),
    (KEYS.plant_forecast("room4"), "plant_forecast", "room4"),
    (KEYS.plant_alive(INCARNATION), "plant_alive", None),
    (KEYS.run_control(), "run_control", None),
]


@pytest.mark.parametrize("key, kind, zone_id", KEY_CASES, ids=[case[1] for case in KEY_CASES])
def test_keys_round_trip(key, kind, zone_id):
    assert key.startswith("dmpc/six_rooms/")
    assert KEYS.parse(key) == (kind, zone_id)


def test_published_keys_are_named_after_their_message_kind():
    queryables = {"coordinator_register", "coordinator_plant_state", "plant_history", "plant_signals_history"}
    published = {kind for _, kind, _ in KEY_CASES if not kind.endswith("_alive") and kind not in queryables}
    assert published <= set(MESSAGE_TYPES)
    assert set(MESSAGE_TYPES) - published == {"register_request", "register_reply", "plant_history_request", "plant_state_request"}


def test_key_layout():
    assert KEYS.zone_temperature("room1") == "dmpc/six_rooms/zone/room1/temperature"
    assert KEYS.zone_alive("room1", INCARNATION) == f"dmpc/six_rooms/zone/room1/alive/{INCARNATION}"
    assert KEYS.zone_temperature(ANY) == "dmpc/six_rooms/zone/*/temperature"
    assert KEYS.zone_alive(ANY, ANY) == "dmpc/six_rooms/zone/*/alive/*"
    assert KEYS.everything() == "dmpc/six_rooms/**"
    assert KEYS.incarnation_of(KEYS.plant_alive(INCARNATION)) == INCARNATION
    assert len(INCARNATION) == 32 and INCARNATION != new_incarnation()


@pytest.mark.parametrize("bad", ["", "dmpc//x", "dmpc/*", "dmpc/a b", "dmpc/$x", "/dmpc"])
def test_bad_prefix_is_refused(bad):
    with pytest.raises(ValueError):
        BusKeys(bad)


@pytest.mark.parametrize("bad", ["", "room 1", "room/1", "**", "r" * 65])
def test_bad_zone_id_is_refused(bad):
    with pytest.raises(ValueError):
        KEYS.zone_cca(bad)


@pytest.mark.parametrize(
    "foreign",
    [
        "dmpc/other/zone/room1/temperature",
        "dmpc/six_rooms/zone/room1/humidity",
        "dmpc/six_rooms/zone/room1",
        "dmpc/six_rooms/zone/room1/alive/not-a-uuid",
        "dmpc/six_rooms/coordinator/alive",
        "dmpc/six_rooms/plant/forecast",
        "dmpc/six_rooms/run/control/extra",
        "dmpc/six_rooms",
    ],
)
def test_foreign_keys_do_not_parse(foreign):
    with pytest.raises(ValueError):
        KEYS.parse(foreign)


def test_incarnation_of_needs_a_liveliness_key():
    with pytest.raises(ValueError):
        KEYS.incarnation_of(KEYS.zone_cca("room1"))


def test_the_contract_imports_no_other_part_of_dmpc_nor_zenoh():
    program = "import sys, dmpc; before = set(sys.modules); import dmpc.messages; print(' '.join(set(sys.modules) - before))"
    loaded = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, check=True, timeout=60).stdout.split()
    assert "dmpc.messages.codec" in loaded
    assert [name for name in loaded if name.startswith(("dmpc.", "zenoh")) and not name.startswith("dmpc.messages")] == []


# -- JSON schema -------------------------------------------------------------------------------
def test_json_schema_describes_every_kind_with_units():
    schema = json.loads(message_json_schema())
    assert set(schema["discriminator"]["mapping"]) == set(MESSAGE_TYPES)
    trajectory = schema["$defs"]["ZoneTemperature"]["properties"]["trajectory_K"]
    assert "(horizon, collocation_points), K" in trajectory["description"]
    assert trajectory["items"]["items"]["type"] == "number"


def test_schema_command_prints_it():
    printed = subprocess.run([sys.executable, "-m", "dmpc.messages", "--schema"], capture_output=True, text=True, check=True, timeout=60).stdout
    assert json.loads(printed) == json.loads(message_json_schema())
