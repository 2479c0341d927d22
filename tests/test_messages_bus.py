"""The codec over a real Zenoh bus between two real processes.

The test process never opens a session (children are started with subprocess, never forked): it
starts this file as a program twice, a ``zone-listener`` that listens on a private endpoint and a
``zone-talker`` that connects to it, with multicast scouting off. The talker publishes encoded
messages and foreign payloads on a zone key and asks the listener's register queryable; each child
reports what it decoded as one JSON line on stdout.
"""

from __future__ import annotations

import argparse
import json
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dmpc.bus import add_bus_arguments, config_from_args, free_local_endpoint, zenoh_config
from dmpc.messages import ANY, AdmmSettings, BusKeys, RegisterReply, RegisterRequest, RejectionCounter, ZoneTemperature, decode, encode, pack, safe_decode

PREFIX = "dmpc/bus_test"
ZONE_INCARNATION = "0123456789abcdef0123456789abcdef"
COORDINATOR_INCARNATION = "fedcba9876543210fedcba9876543210"
CHILD_TIMEOUT_S = 30.0


def temperature_message(iteration: int) -> ZoneTemperature:
    trajectory = 290.0 + np.arange(96 * 2, dtype=np.float64).reshape(96, 2) / 7.0
    return ZoneTemperature(
        sender="room1", incarnation=ZONE_INCARNATION, step=5, iteration=iteration, zone_id="room1", initial_K=293.15, trajectory_K=trajectory
    )


# -- the two child programs --------------------------------------------------------------------
def zone_listener(listen: str, expected_messages: int) -> None:
    """Subscribe to every zone's temperature, answer registrations; report after ``expected_messages``
    and one registration."""
    import zenoh

    keys = BusKeys(PREFIX)
    counter = RejectionCounter()
    received: list[dict] = []
    all_received, registered = threading.Event(), threading.Event()

    def on_temperature(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        message = safe_decode(sample.payload.to_bytes(), counter, key, expected_kind=keys.parse(key).kind, known_senders={"room1", "room2"})
        if message is not None:
            received.append({"key": key, "iteration": message.iteration, "payload": encode(message).hex()})
            if len(received) == expected_messages:
                all_received.set()

    def on_register(query: zenoh.Query) -> None:
        request = safe_decode(query.payload.to_bytes(), counter, str(query.key_expr), expected_kind="register_request")
        if request is None:
            query.reply_err(b"rejected")
            return
        reply = RegisterReply(
            sender="coordinator",
            incarnation=COORDINATOR_INCARNATION,
            step=5,
            iteration=0,
            zone_id=request.zone_id,
            accepted=True,
            scenario_name=request.scenario_name,
            scenario_hash=request.scenario_hash,
            horizon_steps=96,
            sampling_s=900.0,
            admm=AdmmSettings(rho=100.0, primal_threshold=0.01, dual_threshold=0.2, nash_threshold=0.2, max_iterations=7),
        )
        query.reply(keys.coordinator_register(), encode(reply))
        registered.set()

    with zenoh.open(zenoh_config(listen=[listen])) as session:
        subscriber = session.declare_subscriber(keys.zone_temperature(ANY), on_temperature)
        queryable = session.declare_queryable(keys.coordinator_register(), on_register)
        print("ready", flush=True)
        finished = all_received.wait(CHILD_TIMEOUT_S) and registered.wait(CHILD_TIMEOUT_S)
        subscriber.undeclare()
        queryable.undeclare()
        print(json.dumps({"finished": finished, "received": received, "rejections": counter.counts()}), flush=True)


def zone_talker(connect: str, listen: str, payload_files: list[str]) -> None:
    """Publish each payload file on room1's temperature key, then register; report the reply."""
    import zenoh

    keys = BusKeys(PREFIX)
    with zenoh.open(zenoh_config(connect=[connect], listen=[listen])) as session:
        publisher = session.declare_publisher(keys.zone_temperature("room1"))
        deadline = time.monotonic() + CHILD_TIMEOUT_S
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        for path in payload_files:
            publisher.put(Path(path).read_bytes())
        request = RegisterRequest(
            sender="room1", incarnation=ZONE_INCARNATION, step=0, iteration=0, zone_id="room1", scenario_name="six_rooms", scenario_hash="ab12"
        )
        replies: list[bytes] = []
        while not replies and time.monotonic() < deadline:  # no queryable known yet: no reply, ask again
            replies = [
                reply.ok.payload.to_bytes() for reply in session.get(keys.coordinator_register(), payload=encode(request), timeout=5.0) if reply.ok is not None
            ]
        print(json.dumps({"replies": [payload.hex() for payload in replies]}), flush=True)
        sys.stdin.read()  # stay connected until the test has the listener's report


# -- the test process --------------------------------------------------------------------------
class Child:
    """A child running this file as a program; its stdout lines arrive on a queue."""

    def __init__(self, *args: str):
        self.process = subprocess.Popen([sys.executable, __file__, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.put(line.rstrip("\n"))

    def line(self) -> str:
        return self.lines.get(timeout=CHILD_TIMEOUT_S + 10)

    def finish(self) -> int | None:
        """Close its stdin and wait for it to end; kill it (and return None) if it does not."""
        self.process.stdin.close()
        try:
            return self.process.wait(timeout=CHILD_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            return None


def endpoints(transport: str, tmp_path: Path) -> tuple[str, str]:
    """The listener's endpoint and the talker's own (nobody connects to it: port 0 is enough)."""
    if transport == "tcp":
        return free_local_endpoint(), "tcp/127.0.0.1:0"
    return f"unixsock-stream/{tmp_path / 'listener.sock'}", f"unixsock-stream/{tmp_path / 'talker.sock'}"


@pytest.mark.multiprocess
@pytest.mark.parametrize("transport", ["tcp", "unixsock"])
def test_messages_cross_the_bus_and_foreign_payloads_are_counted(transport, tmp_path):
    first, second = temperature_message(iteration=1), temperature_message(iteration=2)
    payloads = {
        "first": encode(first),
        "random": bytes(range(256))[::-3],
        "foreign_map": pack({"temperature": [20.5, 21.0]}),
        "wrong_kind": encode(
            RegisterRequest(sender="room1", incarnation=ZONE_INCARNATION, step=0, iteration=0, zone_id="room1", scenario_name="x", scenario_hash="y")
        ),
        "second": encode(second),
    }
    files = []
    for name, payload in payloads.items():
        files.append(tmp_path / f"{name}.msgpack")
        files[-1].write_bytes(payload)
    listener_endpoint, talker_endpoint = endpoints(transport, tmp_path)

    children = [Child("zone-listener", listener_endpoint, "2")]
    try:
        listener = children[0]
        assert listener.line() == "ready"
        children.append(Child("zone-talker", listener_endpoint, talker_endpoint, *map(str, files)))
        talker_report = json.loads(children[1].line())
        listener_report = json.loads(listener.line())
    finally:
        exit_codes = [child.finish() for child in reversed(children)]
    assert exit_codes == [0, 0]

    assert listener_report["finished"]
    received = listener_report["received"]
    assert [r["key"] for r in received] == [f"{PREFIX}/zone/room1/temperature"] * 2
    assert [r["iteration"] for r in received] == [1, 2]
    assert [bytes.fromhex(r["payload"]) for r in received] == [payloads["first"], payloads["second"]]
    decoded = decode(bytes.fromhex(received[1]["payload"]))
    assert decoded.trajectory_K.tobytes() == second.trajectory_K.tobytes()
    assert listener_report["rejections"] == {"not_msgpack": 1, "schema_version": 1, "wrong_kind": 1}

    [reply] = [decode(bytes.fromhex(payload), expected_kind="register_reply") for payload in talker_report["replies"]]
    assert reply.accepted and reply.zone_id == "room1" and reply.admm.max_iterations == 7


# -- the config helpers (no session) ----------------------------------------------------------
def test_config_sets_what_it_is_given():
    endpoint = free_local_endpoint()
    assert endpoint.startswith("tcp/127.0.0.1:") and int(endpoint.rsplit(":", 1)[1]) > 0
    config = zenoh_config("client", connect=["tcp/127.0.0.1:7447"], listen=[endpoint], lease_ms=1000)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("listen/endpoints")) == [endpoint]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/tx/lease")) == 1000
    with pytest.raises(ValueError, match="mode"):
        zenoh_config("server")


def test_a_client_waits_for_its_router_also_when_its_mode_comes_from_a_file(tmp_path):
    from_file = tmp_path / "client.json5"
    from_file.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:7447"]}}')
    assert json.loads(zenoh_config(None, config_file=str(from_file)).get_json("connect/timeout_ms")) == -1
    own_timeout = tmp_path / "own.json5"
    own_timeout.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:7447"], timeout_ms: 5000}}')
    assert json.loads(zenoh_config(None, config_file=str(own_timeout)).get_json("connect/timeout_ms")) == 5000
    assert json.loads(zenoh_config("client", config_file=str(own_timeout)).get_json("connect/timeout_ms")) == -1
    assert json.loads(zenoh_config("peer").get_json("connect/timeout_ms")) is None


def test_bus_arguments_and_config_file(tmp_path):
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    args = parser.parse_args(["--connect", "tcp/127.0.0.1:7447", "--connect", "tcp/127.0.0.1:7448"])
    config = config_from_args(args)
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False

    config_file = tmp_path / "zenoh.json5"
    config_file.write_text('{mode: "client", scouting: {multicast: {enabled: true}}}')
    from_file = config_from_args(parser.parse_args(["--config", str(config_file)]))
    assert json.loads(from_file.get_json("mode")) == "client"
    assert json.loads(from_file.get_json("scouting/multicast/enabled")) is True
    overridden = config_from_args(parser.parse_args(["--config", str(config_file), "--mode", "peer"]))
    assert json.loads(overridden.get_json("mode")) == "peer"


if __name__ == "__main__":
    role, *arguments = sys.argv[1:]
    if role == "zone-listener":
        zone_listener(arguments[0], int(arguments[1]))
    else:
        zone_talker(arguments[0], arguments[1], arguments[2:])
