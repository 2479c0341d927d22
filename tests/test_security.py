"""Secure deployments: ``dmpc security init`` files, mutual TLS and the router's access-control list.

One deployment is made in a temp dir (a real CA and real certificates) and one real router is
started from its ``router.json5`` (``dmpc router --config``, endpoint overridden to a free port on
127.0.0.1). Against it, Zenoh client sessions with a positive connect timeout show what is refused
(no certificate, a certificate of another CA, plain TCP) and what the ACL lets through: a zone can
neither publish as another zone nor as the coordinator, nor receive everything with ``**``; then a
short distributed run (coordinator, plant, six zones, each a ``dmpc`` process with its own config)
completes with the ACL on. Every process is killed in ``finally``; none outlives the module.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import stat
import subprocess
import sys
import time
import uuid
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from dmpc import security
from dmpc.api import load_scenario
from dmpc.bus import free_local_endpoint
from dmpc.messages import BusKeys, new_incarnation
from processes import processes_mentioning

SCENARIO = "six_rooms"
ZONES = [f"room{i}" for i in range(1, 7)]
DMPC = str(Path(sys.executable).parent / "dmpc")
CONNECT_TIMEOUT_MS = 3000
DELIVERY_S = 5.0
DECLARE_TO_RECEIVE = {"declare_subscriber", "declare_liveliness_subscriber"}
"""What an identity that only receives may send the router (its subscriptions)."""
INCARNATION = new_incarnation()


def start(log: Path, args: list[str]) -> subprocess.Popen:
    with open(log, "wb") as out:
        # a shell's background job starts with SIGINT ignored; give the child the default, as a terminal would
        return subprocess.Popen(
            [DMPC, *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )


def kill(processes: list[subprocess.Popen]) -> None:
    for p in processes:
        if p.poll() is None:
            p.kill()
    for p in processes:
        p.wait(timeout=30)


class Deployment:
    def __init__(self, out: Path, port: int, run_id: str, written: security.Deployment):
        self.out, self.port, self.run_id, self.written = out, port, run_id, written
        self.keys = BusKeys(written.prefix)

    def config(self, identity: str, **tls) -> zenoh.Config:
        """``<identity>.json5`` as written, with a positive connect timeout (a refused client fails
        instead of waiting) and ``tls`` settings replaced (None removes one)."""
        text = json.loads("".join(line for line in (self.out / f"{identity}.json5").read_text().splitlines(True) if not line.startswith("//")))
        text["connect"]["timeout_ms"] = CONNECT_TIMEOUT_MS
        link = text["transport"]["link"]["tls"]
        for key, value in tls.items():
            if value is None:
                link.pop(key, None)
            else:
                link[key] = value
        return zenoh.Config.from_json5(json.dumps(text))


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    yield from running_deployment(tmp_path_factory.mktemp("secure"))


@pytest.fixture(scope="module")
def hosted_deployment(tmp_path_factory):
    """The same with zone hosts of three zones: zonehost1 runs room1-room3, zonehost2 room4-room6."""
    yield from running_deployment(tmp_path_factory.mktemp("secure_hosts"), zones_per_host=3)


def running_deployment(out: Path, zones_per_host: int = 1):
    """``dmpc security init`` in ``out`` and its router, running until the generator is closed."""
    port = int(free_local_endpoint().rsplit(":", 1)[1])
    run_id = f"sec{uuid.uuid4().hex[:10]}"
    scenario = load_scenario(SCENARIO)
    written = security.init(scenario, out, run_id=run_id, listen=f"tls/0.0.0.0:{port}", zones_per_host=zones_per_host)
    router = start(out / "router.log", ["router", "--config", str(out / "router.json5"), "--listen", f"tls/127.0.0.1:{port}"])
    try:
        deadline = time.monotonic() + 30
        while "listening on" not in (out / "router.log").read_text() and router.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)  # the test reads a log file the router writes
        assert router.poll() is None and "listening on" in (out / "router.log").read_text(), (out / "router.log").read_text()
        yield Deployment(out, port, run_id, written)
        assert router.poll() is None, "the router ran through the module"
    finally:
        kill([router])
    assert processes_mentioning(str(out)) == [], "no process outlives the tests"


class Received:
    """Samples a subscriber got, by key, for assertions after a marker message arrived."""

    def __init__(self):
        self.samples: queue.Queue = queue.Queue()
        self.seen: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        self.samples.put((str(sample.key_expr), sample.payload.to_bytes() if sample.kind == zenoh.SampleKind.PUT else b"<delete>"))

    def drain(self) -> list[tuple[str, bytes]]:
        """Everything received so far."""
        while not self.samples.empty():
            self.seen.append(self.samples.get())
        return self.seen

    def wait_for(self, key: str, payload: bytes, timeout_s: float = DELIVERY_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while (key, payload) not in self.seen:
            try:
                self.seen.append(self.samples.get(timeout=max(deadline - time.monotonic(), 0.0)))
            except queue.Empty:
                return False
        return True


def delivered(sender: zenoh.Session, receiver: Received, key: str, payload: bytes, timeout_s: float = DELIVERY_S) -> bool:
    """Put ``payload`` on ``key`` until ``receiver`` has it (declarations take a moment to reach the
    router); False if it never arrives within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sender.put(key, payload)
        if receiver.wait_for(key, payload, 0.2):
            return True
    return False


# -- the files -----------------------------------------------------------------------------------


def test_init_writes_a_ca_a_certificate_per_process_private_keys_0600_and_the_configs(tmp_path):
    out = tmp_path / "secure"
    result = subprocess.run(
        [DMPC, "security", "init", SCENARIO, "--out", str(out), "--router-host", "10.0.0.5", "--router-host", "bms.local", "--run-id", "b1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    for identity in ["router", "coordinator", "plant", "dashboard", *ZONES]:
        cert = x509.load_pem_x509_certificate((out / f"{identity}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == identity
        cert.verify_directly_issued_by(ca)
        assert stat.S_IMODE((out / f"{identity}.key").stat().st_mode) == 0o600
        assert f"{identity}.key" in result.stdout
    assert stat.S_IMODE((out / "ca.key").stat().st_mode) == 0o600
    router_cert = x509.load_pem_x509_certificate((out / "router.pem").read_bytes())
    sans = router_cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(sans.get_values_for_type(x509.DNSName)) == {"localhost", "bms.local"}
    assert {str(a) for a in sans.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.0.0.5"}

    for name in ["router", "coordinator", "plant", "dashboard", *ZONES]:
        zenoh.Config.from_file(str(out / f"{name}.json5"))  # zenoh accepts every file
    router = json.loads("".join(line for line in (out / "router.json5").read_text().splitlines(True) if not line.startswith("//")))
    assert router["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert router["transport"]["link"]["tls"]["enable_mtls"] is True
    assert router["scouting"]["multicast"]["enabled"] is False
    acl = router["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {i: [i] for i in ["coordinator", "plant", *ZONES, "dashboard"]}
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["room1-put"]["key_exprs"] == [f"dmpc/{SCENARIO}/b1/zone/room1/{leaf}" for leaf in ("temperature", "cca", "plan")]
    assert f"dmpc/{SCENARIO}/b1/zone/room2/temperature" in rules["room1-subscribe"]["key_exprs"]
    assert f"dmpc/{SCENARIO}/b1/zone/room4/temperature" not in rules["room1-subscribe"]["key_exprs"], "room4 is not room1's neighbour"
    room1 = json.loads("".join(line for line in (out / "room1.json5").read_text().splitlines(True) if not line.startswith("//")))
    assert room1["mode"] == "client" and room1["connect"]["endpoints"] == ["tls/10.0.0.5:7447"]
    assert room1["transport"]["link"]["tls"]["connect_private_key"] == str((out / "room1.key").resolve())
    assert f"dmpc zone {SCENARIO} --zone room3 --config {(out / 'room3.json5').resolve()} --run-id b1" in result.stdout
    assert f"dmpc dashboard {SCENARIO} --config {(out / 'dashboard.json5').resolve()} --run-id b1" in result.stdout
    assert not [r for r in acl["rules"] if r["id"].startswith("dashboard-") and r["flows"] == ["ingress"] and set(r["messages"]) - DECLARE_TO_RECEIVE], (
        "the dashboard may only subscribe"
    )

    again = subprocess.run([DMPC, "security", "init", SCENARIO, "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "already holds a deployment" in again.stderr, "an existing CA is never replaced silently"


def test_the_acl_is_generated_from_the_role_lists_the_processes_declare_from():
    """Each identity's rules grant what its role (dmpc.messages.roles) lists, nothing else; that each
    process declares exactly its lists is tests/test_process_shape.py."""
    from collections import defaultdict

    from dmpc.messages.roles import run_roles
    from dmpc.runtime import run_prefix

    scenario = load_scenario(SCENARIO)
    keys = BusKeys(run_prefix(scenario, "b1"))
    acl = security.access_control(scenario, keys)
    roles = run_roles(keys, {zone: scenario.neighbours_of(zone) for zone in scenario.room_ids})
    assert [r.identity for r in roles] == ["coordinator", "plant", *scenario.room_ids, "dashboard"]
    assert acl["rules"] == [rule for role in roles for rule in security.role_rules(role, keys)]
    rules = {r["id"]: r for r in acl["rules"]}
    for role in roles:
        policy = next(p for p in acl["policies"] if p["id"] == role.identity)
        granted = defaultdict(set)  # (flow, message) -> key expressions
        for rule_id in policy["rules"]:
            rule = rules[rule_id]
            for flow in rule["flows"]:
                for message in rule["messages"]:
                    granted[(flow, message)] |= set(rule["key_exprs"])
        needs = {
            ("ingress", "put"): role.publishes,
            ("ingress", "declare_subscriber"): role.subscribes,
            ("egress", "put"): role.subscribes,
            ("ingress", "liveliness_token"): role.tokens,
            ("ingress", "declare_liveliness_subscriber"): role.watches,
            ("ingress", "liveliness_query"): role.liveliness_queries,
            ("egress", "liveliness_token"): role.watches + role.liveliness_queries,
            ("ingress", "declare_queryable"): role.serves,
            ("ingress", "reply"): role.serves,
            ("egress", "query"): role.serves,
            ("ingress", "query"): role.queries,
            ("egress", "reply"): role.queries,
            # a publisher learns of the subscriptions it may send to; the dashboard publishes nothing
            ("egress", "declare_subscriber"): (keys.everything(),) if role.publishes else (),
        }
        assert {need: set(exprs) for need, exprs in needs.items() if exprs} == dict(granted), role.identity
    # a zone's token pattern covers its incarnations only
    assert rules["room1-token"]["key_exprs"] == [keys.zone_alive("room1", "*")]


# -- who may connect -----------------------------------------------------------------------------


@pytest.mark.multiprocess
def test_no_certificate_another_ca_or_plain_tcp_is_refused(deployment, tmp_path):
    other_ca = security.make_ca("intruder")
    forged = security.issue(other_ca, "room1")  # the right common name, the wrong issuer
    security.write_private_key(tmp_path / "forged.key", forged.key)
    security.write_certificate(tmp_path / "forged.pem", forged.cert)
    plain = zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "client",
                "scouting": {"multicast": {"enabled": False}},
                "connect": {"endpoints": [f"tcp/127.0.0.1:{deployment.port}"], "timeout_ms": CONNECT_TIMEOUT_MS},
            }
        )
    )
    refused = {
        "no certificate": deployment.config("room1", enable_mtls=False, connect_certificate=None, connect_private_key=None),
        "certificate of another CA": deployment.config(
            "room1", connect_certificate=str(tmp_path / "forged.pem"), connect_private_key=str(tmp_path / "forged.key")
        ),
        "plain tcp": plain,
    }
    for what, config in refused.items():
        started = time.monotonic()
        with pytest.raises(zenoh.ZError):
            zenoh.open(config).close()
        assert time.monotonic() - started < CONNECT_TIMEOUT_MS / 1000 + 5, f"{what}: refused within the connect timeout"
    with zenoh.open(deployment.config("room1")):
        pass  # the same settings with the deployment's own certificate connect


# -- what the ACL lets through -------------------------------------------------------------------


@pytest.mark.multiprocess
def test_a_zone_cannot_publish_as_another_zone_nor_a_global_cca(deployment):
    k = deployment.keys
    coordinator_sees, room2_sees = Received(), Received()
    with ExitStack() as stack:
        coordinator = stack.enter_context(zenoh.open(deployment.config("coordinator")))
        room1 = stack.enter_context(zenoh.open(deployment.config("room1")))
        room2 = stack.enter_context(zenoh.open(deployment.config("room2")))
        coordinator.declare_subscriber(k.everything(), coordinator_sees)
        room2.declare_subscriber(k.coordinator_iteration(), room2_sees)
        room2.declare_subscriber(k.zone_temperature("room1"), room2_sees)
        assert delivered(room1, coordinator_sees, k.zone_cca("room1"), b"room1 own cca"), "a zone's own keys reach the coordinator"
        assert delivered(coordinator, room2_sees, k.coordinator_iteration(), b"real global cca")
        assert delivered(room1, room2_sees, k.zone_temperature("room1"), b"room1 trajectory"), "a neighbour's trajectory gets through"

        forged = {
            k.zone_cca("room2"): b"room1 as room2",
            k.zone_temperature("room2"): b"room1 as room2",
            k.zone_plan("room2"): b"room1 as room2",
            k.coordinator_iteration(): b"fake global cca",
            k.step_start(): b"fake step",
            k.plant_trigger(): b"fake trigger",
            k.plant_measurement(): b"fake measurement",
            k.run_control(): b"fake shutdown",
        }
        for key, payload in forged.items():
            room1.put(key, payload)  # no error: the router drops a denied put silently
        assert delivered(room1, coordinator_sees, k.zone_cca("room1"), b"marker")
        assert delivered(coordinator, room2_sees, k.coordinator_iteration(), b"marker")
        assert delivered(room2, coordinator_sees, k.zone_cca("room2"), b"room2 own cca"), "room2 itself is heard"

    assert not set(forged.items()) & set(coordinator_sees.seen), f"forged messages reached the coordinator: {coordinator_sees.seen}"
    assert not set(forged.items()) & set(room2_sees.seen), f"forged messages reached room2: {room2_sees.seen}"


@pytest.mark.multiprocess
def test_the_dashboard_receives_the_run_but_its_publishes_and_tokens_never_arrive(deployment):
    """The dashboard's identity may subscribe to what its page shows and watch the tokens; every
    put it tries (on a zone's, the coordinator's or the plant's keys) and any token or query of its
    own is dropped by the router."""
    k = deployment.keys
    dashboard_sees, dashboard_tokens, coordinator_sees, coordinator_tokens, room1_sees = Received(), Received(), Received(), Received(), Received()
    with ExitStack() as stack:
        coordinator = stack.enter_context(zenoh.open(deployment.config("coordinator")))
        room1 = stack.enter_context(zenoh.open(deployment.config("room1")))
        dashboard = stack.enter_context(zenoh.open(deployment.config("dashboard")))
        coordinator.declare_subscriber(k.everything(), coordinator_sees)
        coordinator.liveliness().declare_subscriber(k.everything(), coordinator_tokens, history=True)
        room1.declare_subscriber(k.coordinator_iteration(), room1_sees)
        dashboard.declare_subscriber(k.zone_cca("*"), dashboard_sees)
        dashboard.declare_subscriber(k.coordinator_iteration(), dashboard_sees)
        dashboard.liveliness().declare_subscriber(k.zone_alive("*", "*"), dashboard_tokens, history=True)
        assert delivered(room1, dashboard_sees, k.zone_cca("room1"), b"room1 cca"), "the dashboard receives a zone's CCA copy"
        assert delivered(coordinator, dashboard_sees, k.coordinator_iteration(), b"global cca"), "and the coordinator's update"
        token = room1.liveliness().declare_token(k.zone_alive("room1", INCARNATION))
        assert dashboard_tokens.wait_for(k.zone_alive("room1", INCARNATION), b""), "and sees the zones come and go"

        forged = {
            k.zone_cca("room1"): b"dashboard as room1",
            k.coordinator_iteration(): b"dashboard as the coordinator",
            k.step_start(): b"dashboard step",
            k.plant_trigger(): b"dashboard trigger",
            k.plant_measurement(): b"dashboard measurement",
            k.run_control(): b"dashboard shutdown",
        }
        for key, payload in forged.items():
            dashboard.put(key, payload)  # no error: the router drops a denied put silently
        publisher = dashboard.declare_publisher(k.coordinator_iteration())
        publisher.put(b"dashboard publisher")
        dashboard_token = k.coordinator_alive(new_incarnation())
        dashboard.liveliness().declare_token(dashboard_token)
        assert [r for r in dashboard.get(k.coordinator_register(), timeout=1.0) if r.ok is not None] == [], "nor may it query"
        # markers sent after the forgeries by those who may: everything before them has arrived
        assert delivered(room1, coordinator_sees, k.zone_cca("room1"), b"marker")
        assert delivered(coordinator, room1_sees, k.coordinator_iteration(), b"marker")
        time.sleep(0.5)  # a token the router let through would be seen by now
        publisher.undeclare()
        token.undeclare()
    forged_items = set(forged.items()) | {(k.coordinator_iteration(), b"dashboard publisher")}
    assert not forged_items & set(coordinator_sees.drain()), f"the dashboard's puts reached the coordinator: {coordinator_sees.seen}"
    assert not forged_items & set(room1_sees.drain()), f"the dashboard's puts reached room1: {room1_sees.seen}"
    assert dashboard_token not in {key for key, _ in coordinator_tokens.drain()}, "the dashboard's token was seen"


def answered(session: zenoh.Session, key: str, timeout_s: float = DELIVERY_S) -> list[bytes]:
    """The replies to a get on ``key``, retried until there is one (declarations take a moment)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        replies = [r.ok.payload.to_bytes() for r in session.get(key, timeout=1.0) if r.ok is not None]
        if replies:
            return replies
    return []


@pytest.mark.multiprocess
def test_the_fault_handling_queryables_and_tokens_pass_the_acl_for_their_roles_only(deployment):
    """A resumed coordinator asks the plant's history, a restarted plant the coordinator's last
    measurement, a zone (late, or having missed a step) the plant's signals history, a zone watches
    its neighbours' tokens; a zone may read neither the plant's history nor the coordinator's last
    measurement (both carry the plant's true states), nor watch a room that is not its neighbour."""
    k = deployment.keys
    with ExitStack() as stack:
        coordinator = stack.enter_context(zenoh.open(deployment.config("coordinator")))
        plant = stack.enter_context(zenoh.open(deployment.config("plant")))
        room1 = stack.enter_context(zenoh.open(deployment.config("room1")))
        room2 = stack.enter_context(zenoh.open(deployment.config("room2")))
        room4 = stack.enter_context(zenoh.open(deployment.config("room4")))
        stack.callback(coordinator.declare_queryable(k.coordinator_plant_state(), lambda q: q.reply(k.coordinator_plant_state(), b"state")).undeclare)
        stack.callback(plant.declare_queryable(k.plant_history(), lambda q: q.reply(k.plant_history(), b"history")).undeclare)
        assert answered(plant, k.coordinator_plant_state()) == [b"state"]
        assert answered(coordinator, k.plant_history()) == [b"history"]
        stack.callback(plant.declare_queryable(k.plant_signals_history(), lambda q: q.reply(k.plant_signals_history(), b"signals")).undeclare)
        assert answered(room1, k.plant_signals_history()) == [b"signals"], "a zone may ask for the signals it missed"
        assert answered(room1, k.plant_history(), 2.0) == [], "a zone cannot read the plant's history"
        assert answered(room1, k.coordinator_plant_state(), 2.0) == [], "nor the coordinator's last measurement"
        scenario = load_scenario(SCENARIO)
        assert "room2" in scenario.neighbours_of("room1") and "room4" not in scenario.neighbours_of("room1")
        neighbour, stranger = Received(), Received()
        room1.liveliness().declare_subscriber(k.zone_alive("room2", "*"), neighbour, history=True)
        room1.liveliness().declare_subscriber(k.zone_alive("room4", "*"), stranger, history=True)
        tokens = [room2.liveliness().declare_token(k.zone_alive("room2", INCARNATION)), room4.liveliness().declare_token(k.zone_alive("room4", INCARNATION))]
        assert neighbour.wait_for(k.zone_alive("room2", INCARNATION), b"")
        assert not stranger.wait_for(k.zone_alive("room4", INCARNATION), b"", 2.0)
        for token in tokens:
            token.undeclare()


@pytest.mark.multiprocess
def test_a_zone_receives_the_buildings_signals_and_never_the_plants_states(deployment):
    """The measurement contract at the router: the plant's signals (plant/signals) reach a zone, its
    truth (plant/measurement: every node temperature) reaches the coordinator and not the zone."""
    k = deployment.keys
    room1_sees, coordinator_sees = Received(), Received()
    with ExitStack() as stack:
        coordinator = stack.enter_context(zenoh.open(deployment.config("coordinator")))
        plant = stack.enter_context(zenoh.open(deployment.config("plant")))
        room1 = stack.enter_context(zenoh.open(deployment.config("room1")))
        for key in (k.plant_signals(), k.plant_measurement()):
            room1.declare_subscriber(key, room1_sees)
            coordinator.declare_subscriber(key, coordinator_sees)
        assert delivered(plant, room1_sees, k.plant_signals(), b"signals"), "the zone gets what the building measures"
        assert delivered(plant, coordinator_sees, k.plant_measurement(), b"truth"), "the coordinator gets the truth"
        assert delivered(plant, room1_sees, k.plant_signals(), b"marker"), "sent after the truth: what was to arrive has arrived"
    assert (k.plant_measurement(), b"truth") not in room1_sees.drain(), "the plant's states reached a zone"


@pytest.mark.multiprocess
def test_a_zone_cannot_subscribe_to_everything(deployment):
    k = deployment.keys
    room1_sees, coordinator_sees = Received(), Received()
    room1_tokens, coordinator_tokens = Received(), Received()
    others = {k.zone_cca("room2"): "room2", k.zone_temperature("room4"): "room4", k.zone_plan("room6"): "room6"}
    with ExitStack() as stack:
        coordinator = stack.enter_context(zenoh.open(deployment.config("coordinator")))
        room1 = stack.enter_context(zenoh.open(deployment.config("room1")))
        senders = {zone: stack.enter_context(zenoh.open(deployment.config(zone))) for zone in others.values()}
        for pattern in ("**", k.everything()):
            room1.declare_subscriber(pattern, room1_sees)
            room1.liveliness().declare_subscriber(pattern, room1_tokens, history=True)
        coordinator.declare_subscriber(k.everything(), coordinator_sees)
        coordinator.liveliness().declare_subscriber(k.everything(), coordinator_tokens, history=True)
        token_keys = [k.zone_alive(zone, uuid.uuid4().hex) for zone in others.values()]
        tokens = [senders[zone].liveliness().declare_token(key) for zone, key in zip(others.values(), token_keys)]
        for key, zone in others.items():
            assert delivered(senders[zone], coordinator_sees, key, b"for the coordinator only"), "the coordinator may receive everything"
        for key in token_keys:
            assert coordinator_tokens.wait_for(key, b""), "the coordinator sees every zone's token"
        time.sleep(0.5)  # anything the router let through to room1 would be there by now
        for token in tokens:
            token.undeclare()
    assert room1_sees.drain() == [], "room1's '**' subscriber received other zones' messages"
    assert room1_tokens.drain() == [], "room1's '**' liveliness subscriber saw other zones' tokens"


# -- a whole run ---------------------------------------------------------------------------------


@pytest.mark.multiprocess
@pytest.mark.long
def test_a_distributed_run_completes_with_the_acl_on(deployment, tmp_path):
    steps = 3
    days = str(steps * 900 / 86400)
    run_dir = tmp_path / "run"
    run_printed_commands(deployment.written.commands, ZONES, days, run_dir, tmp_path / "logs")
    kpis = json.loads((run_dir / "kpis.json").read_text())
    assert kpis["steps"] == steps and kpis["zones"] == 6
    assert kpis["consensus_mae"] < 0.005
    assert all(v == 0 for v in kpis["fallback_steps_by_zone"].values()), "every room was under its agent"
    assert processes_mentioning(str(run_dir)) == [] and processes_mentioning(deployment.run_id) == []


def run_printed_commands(commands: dict[str, list[str]], zone_processes: list[str], days: str, run_dir: Path, logs: Path) -> None:
    """The coordinator, the plant and ``zone_processes`` started as 'dmpc security init' printed
    them (``--days`` and a later ``--out`` added); every one must end with status 0."""
    logs.mkdir()
    processes: dict[str, subprocess.Popen] = {}
    try:
        processes["coordinator"] = start(logs / "coordinator.log", [*commands["coordinator"][1:], "--days", days, "--out", str(run_dir)])
        processes["plant"] = start(logs / "plant.log", [*commands["plant"][1:], "--days", days])
        for name in zone_processes:
            processes[name] = start(logs / f"{name}.log", commands[name][1:])
        processes["coordinator"].wait(timeout=300)
        assert processes["coordinator"].returncode == 0, (logs / "coordinator.log").read_text()[-3000:]
        for name, p in processes.items():
            p.wait(timeout=60)
            assert p.returncode == 0, f"{name} ended with {p.returncode}: {(logs / f'{name}.log').read_text()[-2000:]}"
    finally:
        kill(list(processes.values()))


def test_a_zone_hosts_certificate_and_acl_grant_exactly_its_zones_keys(hosted_deployment):
    k, written = hosted_deployment.keys, hosted_deployment.written
    assert set(written.identities) == {"router", "coordinator", "plant", "dashboard", "zonehost1", "zonehost2"}, "no certificate per hosted zone"
    assert written.commands["zonehost1"][:9] == ["dmpc", "zone", SCENARIO, "--zone", "room1", "--zone", "room2", "--zone", "room3"]
    coordinator_sees, host2_sees = Received(), Received()
    with ExitStack() as stack:
        coordinator = stack.enter_context(zenoh.open(hosted_deployment.config("coordinator")))
        host1 = stack.enter_context(zenoh.open(hosted_deployment.config("zonehost1")))
        host2 = stack.enter_context(zenoh.open(hosted_deployment.config("zonehost2")))
        coordinator.declare_subscriber(k.everything(), coordinator_sees)
        host2.declare_subscriber(k.zone_temperature("room3"), host2_sees)  # room4's neighbour in host 1
        for zone in ("room1", "room2", "room3"):
            assert delivered(host1, coordinator_sees, k.zone_cca(zone), f"{zone} from its host".encode()), f"host 1 publishes as {zone}"
        assert delivered(host1, host2_sees, k.zone_temperature("room3"), b"room3 trajectory"), "a neighbour's trajectory crosses hosts"
        forged = {k.zone_cca(zone): b"host1 as " + zone.encode() for zone in ("room4", "room5", "room6")}
        forged |= {k.zone_temperature("room4"): b"host1 as room4", k.coordinator_iteration(): b"fake global cca", k.run_control(): b"fake shutdown"}
        for key, payload in forged.items():
            host1.put(key, payload)  # dropped by the router
        assert delivered(host1, coordinator_sees, k.zone_cca("room1"), b"marker")
        assert delivered(host2, coordinator_sees, k.zone_cca("room4"), b"room4 from its host"), "host 2 is heard as its own zones"
    assert not set(forged.items()) & set(coordinator_sees.seen), f"host 1's forgeries reached the coordinator: {coordinator_sees.seen}"


@pytest.mark.multiprocess
@pytest.mark.long
def test_a_distributed_run_of_two_zone_hosts_completes_with_the_acl_on(hosted_deployment, tmp_path):
    steps, run_dir = 3, tmp_path / "run"
    run_printed_commands(hosted_deployment.written.commands, ["zonehost1", "zonehost2"], str(steps * 900 / 86400), run_dir, tmp_path / "logs")
    kpis = json.loads((run_dir / "kpis.json").read_text())
    assert kpis["steps"] == steps and kpis["zones"] == 6 and kpis["consensus_mae"] < 0.005
    assert all(v == 0 for v in kpis["fallback_steps_by_zone"].values()), "every room was under its agent, in its host"
    assert processes_mentioning(str(run_dir)) == [] and processes_mentioning(hosted_deployment.run_id) == []


# -- docker-compose.secure.yml ---------------------------------------------------------------------


def test_the_secure_compose_file_runs_each_process_with_its_own_files_only(tmp_path):
    yaml = pytest.importorskip("yaml", reason="PyYAML (the test extra) reads docker-compose.secure.yml")
    from dmpc.cli import build_parser

    services = yaml.safe_load((Path(__file__).resolve().parents[1] / "docker-compose.secure.yml").read_text())["services"]
    # the init command of the file's header, in a temp dir standing for ./secure
    written = security.init(load_scenario(SCENARIO), tmp_path, router_hosts=("router",), run_id="compose", cert_dir="/secure")
    assert set(services) == set(written.commands), "a service per process identity"
    for identity, service in services.items():
        command = service["command"]
        args, expected = build_parser().parse_args(command), build_parser().parse_args(written.commands[identity][1:])
        for option in ("command", "scenario", "config", "run_id", "zone"):
            assert getattr(args, option, None) == getattr(expected, option, None), f"{identity}: {option}"
        mounted = {v.split(":")[1] for v in service["volumes"] if v.startswith("./secure/")}
        assert mounted == {f"/secure/{name}" for name in ("ca.pem", f"{identity}.pem", f"{identity}.key", f"{identity}.json5")}, identity
        assert all(v.endswith(":ro") for v in service["volumes"] if v.startswith("./secure/"))
        config = (tmp_path / f"{identity}.json5").read_text()
        assert set(re.findall(r'"(/secure/[^"]+)"', config)) <= mounted, f"{identity}: every file its config names is mounted"
        if identity != "router":
            assert '"tls/router:7447"' in config, "clients reach the router by its service name"
    sans = x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes()).extensions.get_extension_for_class(x509.SubjectAlternativeName)
    assert "router" in sans.value.get_values_for_type(x509.DNSName)
