"""A zone's registration against a coordinator that is slow to answer (a large building starting on a
small machine): one request, answered late, is enough; it is not asked again and again."""

from __future__ import annotations

import threading
import time

import zenoh

from dmpc.agents.process import register
from dmpc.bus import free_local_endpoint, open_session, zenoh_config
from dmpc.messages import BusKeys, RegisterReply, decode, encode
from dmpc.messages.models import AdmmSettings
from dmpc.scenarios.schema import load_scenario

ANSWER_AFTER_S = 7.0
"""Longer than the 5 s a request used to wait before it was asked again."""


def test_a_slow_coordinator_gets_one_registration_request_and_its_late_answer_registers_the_zone():
    scenario = load_scenario("six_rooms")
    keys = BusKeys("dmpc/test-registration")
    requests: list[float] = []
    endpoint = free_local_endpoint()

    def on_register(query: zenoh.Query) -> None:
        requests.append(time.monotonic())
        request = decode(query.payload.to_bytes(), expected_kind="register_request")

        def answer_late() -> None:
            time.sleep(ANSWER_AFTER_S)  # the coordinator's share of two loaded cores
            reply = RegisterReply(
                sender="coordinator",
                incarnation="c" * 32,
                step=0,
                iteration=0,
                zone_id=request.zone_id,
                accepted=True,
                scenario_name=request.scenario_name,
                scenario_hash=request.scenario_hash,
                horizon_steps=scenario.horizon_steps,
                sampling_s=scenario.sampling_s,
                admm=AdmmSettings(rho=1.0, primal_threshold=0.01, dual_threshold=0.2, nash_threshold=0.2, max_iterations=7),
            )
            query.reply(str(query.key_expr), encode(reply))
            query.drop()

        threading.Thread(target=answer_late, daemon=True).start()

    with open_session(zenoh_config(listen=[endpoint])) as coordinator_side, open_session(zenoh_config(connect=[endpoint])) as zone_side:
        queryable = coordinator_side.declare_queryable(keys.coordinator_register(), on_register)
        try:
            time.sleep(0.5)  # the two sessions find each other
            started = time.monotonic()
            reply = register(zone_side, keys, scenario, "room1", "a" * 32, timeout_s=30.0)
            took_s = time.monotonic() - started
        finally:
            queryable.undeclare()
    assert reply.accepted and reply.zone_id == "room1"
    assert len(requests) == 1, f"asked {len(requests)} times"
    assert ANSWER_AFTER_S <= took_s < ANSWER_AFTER_S + 5
