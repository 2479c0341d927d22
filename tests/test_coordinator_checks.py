"""The coordinator accepts a zone's messages only from its registered incarnation and within range."""

import numpy as np
import pytest

from dmpc.coordinator.process import Coordinator, Settings
from dmpc.messages import BusKeys, ZoneCca, ZonePlan, ZoneTemperature, new_incarnation
from dmpc.model.physics import INPUT_NAMES
from dmpc.scenarios import load_scenario


@pytest.fixture
def coordinator(tmp_path):
    scenario = load_scenario()
    c = Coordinator(scenario, session=None, keys=BusKeys("dmpc/test"), steps=1, out_dir=tmp_path, settings=Settings())
    yield c
    c.events.close()


def cca(zone, incarnation, flow, length=96, circuit="floor"):
    return ZoneCca(
        sender=zone,
        incarnation=incarnation,
        step=0,
        iteration=1,
        zone_id=zone,
        circuit_id=circuit,
        mass_flow_kg_s=np.full(length, flow),
        objective=0.0,
        solve_time_s=0.1,
        solver_status="Solve_Succeeded",
        solver_success=True,
        solver_iterations=5,
    )


def register(c, zone):
    incarnation = new_incarnation()
    c.membership.registered[zone] = incarnation
    return incarnation


def test_a_registered_zone_in_range_is_accepted(coordinator):
    inc = register(coordinator, "room1")
    coordinator.absorb(cca("room1", inc, 0.05))
    assert ("zone_cca", 0, 1, "room1") in coordinator.messages
    assert coordinator.inbox.counter.counts() == {}


@pytest.mark.parametrize(
    "message, reason",
    [
        (lambda inc: cca("room1", inc, 0.5), "out_of_range"),  # above the circuit's 0.1 kg/s
        (lambda inc: cca("room1", inc, -0.01), "out_of_range"),
        (lambda inc: cca("room1", inc, 0.05, length=95), "wrong_shape"),  # not the 96-interval horizon
        (lambda inc: cca("room1", inc, 0.05, circuit="north"), "invalid_field"),
        (lambda inc: cca("room1", new_incarnation(), 0.05), "unknown_sender"),  # a stale or foreign incarnation
        (
            lambda inc: ZoneTemperature(
                sender="room1", incarnation=inc, step=0, iteration=1, zone_id="room1", initial_K=293.0, trajectory_K=np.full((96, 2), 400.0)
            ),
            "out_of_range",
        ),
        (
            lambda inc: ZoneTemperature(
                sender="room1", incarnation=inc, step=0, iteration=1, zone_id="room1", initial_K=293.0, trajectory_K=np.full((96, 3), 293.0)
            ),
            "wrong_shape",
        ),
        (
            lambda inc: ZonePlan(
                sender="room1", incarnation=inc, step=0, iteration=1, zone_id="room1", inputs={name: np.full(96, 2.0) for name in INPUT_NAMES}
            ),
            "out_of_range",
        ),
        (lambda inc: ZonePlan(sender="room1", incarnation=inc, step=0, iteration=1, zone_id="room1", inputs={"blind_position": np.zeros(96)}), "invalid_field"),
    ],
)
def test_bad_zone_messages_are_counted_and_dropped(coordinator, message, reason):
    inc = register(coordinator, "room1")
    coordinator.absorb(message(inc))
    assert coordinator.messages == {}
    assert coordinator.inbox.counter.counts() == {reason: 1}
    coordinator.report_rejections(0)
    events = [line for line in (coordinator.out_dir / "events.jsonl").read_text().splitlines() if "message_rejected" in line]
    assert len(events) == 1 and reason in events[0]


class FakeQuery:
    """What ``Coordinator.on_register`` reads of a zenoh query and the reply it sends."""

    def __init__(self, payload: bytes):
        self.payload = type("Payload", (), {"to_bytes": lambda _self: payload})()
        self.key_expr = "dmpc/test/coordinator/register"
        self.replies: list[bytes] = []

    def reply(self, key, payload: bytes):
        self.replies.append(payload)

    def reply_err(self, payload: bytes):
        raise AssertionError(f"unexpected error reply {payload!r}")


@pytest.mark.parametrize(
    "zone_strategy, run_strategy, accepted",
    [("distributed", "distributed", True), ("decentralized", "distributed", False), ("distributed", "decentralized", False)],
)
def test_a_zone_solving_another_strategy_is_refused_at_registration(tmp_path, zone_strategy, run_strategy, accepted):
    from dmpc.agents.process import RegisterRequest
    from dmpc.messages import decode, encode
    from dmpc.runtime import scenario_hash

    scenario = load_scenario()
    c = Coordinator(scenario, session=None, keys=BusKeys("dmpc/test"), steps=1, out_dir=tmp_path, settings=Settings(strategy=run_strategy))
    try:
        request = RegisterRequest(
            sender="room1",
            incarnation=new_incarnation(),
            step=0,
            iteration=0,
            zone_id="room1",
            scenario_name=scenario.name,
            scenario_hash=scenario_hash(scenario),
            strategy=zone_strategy,
        )
        query = FakeQuery(encode(request))
        c.on_register(query)
        reply = decode(query.replies[0], expected_kind="register_reply")
        assert reply.accepted is accepted
        assert ("room1" in c.membership.registered) is accepted
        if not accepted:
            assert f"the zone solves the {zone_strategy} problem, the run is {run_strategy} (start the zone with --strategy {run_strategy})" == reply.reason
    finally:
        c.events.close()


def test_an_iteration_waits_for_both_messages_of_every_zone_not_departed(coordinator):
    """A zone's CCA copy alone does not answer an iteration: its trajectory must be in too; a rejected
    message answers nothing; a departed zone is not waited for."""
    scenario = coordinator.scenario
    trajectory = np.full((scenario.horizon_steps, scenario.collocation_points), 293.0)
    incarnations = {zone: register(coordinator, zone) for zone in ("room1", "room2")}
    expected = (("zone_cca", 0, 1), ("zone_temperature", 0, 1))
    for zone, inc in incarnations.items():
        coordinator.absorb(cca(zone, inc, 0.05))
    assert not coordinator.all_sent(["room1", "room2"], *expected), "no trajectory in yet"
    coordinator.absorb(
        ZoneTemperature(sender="room1", incarnation=incarnations["room1"], step=0, iteration=1, zone_id="room1", initial_K=293.0, trajectory_K=trajectory)
    )
    coordinator.absorb(
        ZoneTemperature(sender="room2", incarnation=new_incarnation(), step=0, iteration=1, zone_id="room2", initial_K=293.0, trajectory_K=trajectory)
    )
    assert coordinator.inbox.counter.counts() == {"unknown_sender": 1}
    assert coordinator.all_sent(["room1"], *expected)
    assert not coordinator.all_sent(["room1", "room2"], *expected), "room2's trajectory came from a stranger"
    assert not coordinator.all_sent(["room1", "room2"], ("zone_cca", 0, 2)), "another iteration's"
    coordinator.departed.add("room2")
    assert coordinator.all_sent(["room1", "room2"], *expected)
