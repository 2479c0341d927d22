"""No control message dropped by the bus.

Every publication on the control path uses the quality of service of ``dmpc.bus.CONTROL_QOS``
(Zenoh's BLOCK congestion control, one priority above the default, express); Zenoh's default for
a put, DROP, loses a message silently when a transmission queue is full. Zenoh's shared-memory
transport, which loses a message that a receiver reads after its sender reclaimed the buffer or
exited, is off in every dmpc process.

The multi-process test runs a real short run through a Python router with both cores kept busy
and a flood of bulky publications going through the same router to an observer that cannot keep
up with it, and that also subscribes to the run's keys: the router's queue towards it, shared by
the flood and the control messages, stays full. The run's record and the observer both hold every
control message of the run, each sent with the policy. A canary stream published alongside with
Zenoh's default quality of service shows that this load does make the router drop messages (with
the default policy on the control path, the observer missed most of the run's messages).

This file is also the load's program: ``python test_bus_delivery.py flood|observe ...``.
"""

from __future__ import annotations

import ast
import json
import signal
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import get_args

import pytest

from dmpc.bus import CONTROL_QOS, publication
from dmpc.messages.keys import KeyKind

ROOT = Path(__file__).resolve().parents[1]
PUBLISHING_MODULES = ["agents/process.py", "plant/process.py", "coordinator/process.py"]
"""Every module that publishes on the control path (the replay's republisher is not on it)."""

NOT_PUBLISHED = {"coordinator_register", "coordinator_plant_state", "plant_history", "plant_signals_history"}
"""Key kinds that are never put: the queryables (their replies block by default). Liveliness
tokens (``*_alive``) are not put either."""

STEPS = 3
AGENTS = ["room1", "room2", "room3"]  # room1 neighbours room2 and room3: trajectories go zone to zone
FLOOD_THREADS, FLOOD_PAYLOAD_BYTES = 3, 64 * 1024
CANARY_PAYLOAD_BYTES, CANARY_INTERVAL_S = 3000, 0.005
OBSERVER_READ_S, OBSERVER_FIFO = 0.002, 4
QUIET_S = 1.0  # the observer stops once nothing arrived for this long


# -- the policy table and its use ------------------------------------------------------------------
def published_kinds() -> set[str]:
    return {k for k in get_args(KeyKind) if not k.endswith("_alive") and k not in NOT_PUBLISHED}


def test_every_published_kind_blocks_when_a_queue_is_full_at_one_priority_above_the_default():
    assert set(CONTROL_QOS) == published_kinds(), "a new published key kind needs its quality of service in CONTROL_QOS"
    import zenoh

    priorities = {str(qos.priority) for qos in CONTROL_QOS.values()}  # zenoh's enums are not hashable
    assert len(priorities) == 1, "one priority on the control path: Zenoh keeps order only within a priority"
    for kind, qos in CONTROL_QOS.items():
        assert qos.congestion_control == zenoh.CongestionControl.BLOCK, kind
        order = [
            zenoh.Priority.REAL_TIME,
            zenoh.Priority.INTERACTIVE_HIGH,
            zenoh.Priority.INTERACTIVE_LOW,
            zenoh.Priority.DATA_HIGH,
            zenoh.Priority.DATA,
            zenoh.Priority.DATA_LOW,
            zenoh.Priority.BACKGROUND,
        ]  # highest first
        assert order.index(qos.priority) < order.index(zenoh.Priority.DATA), f"{kind}: not above Zenoh's default priority"
        assert publication(kind) == {"congestion_control": qos.congestion_control, "priority": qos.priority, "express": qos.express}
    with pytest.raises(KeyError):
        publication("plant_history")


def test_shared_memory_is_off_in_every_process_also_over_a_config_file(tmp_path):
    from argparse import Namespace

    from dmpc.bus import config_from_args, zenoh_config

    file = tmp_path / "zenoh.json5"
    file.write_text('{mode: "client", transport: {shared_memory: {enabled: true}}}')
    configs = [
        zenoh_config(),
        zenoh_config("router"),
        config_from_args(Namespace(mode=None, connect=[], listen=[], config=None)),
        config_from_args(Namespace(mode=None, connect=[], listen=[], config=str(file))),
    ]
    assert [json.loads(c.get_json("transport/shared_memory/enabled")) for c in configs] == [False] * 4
    assert json.loads(zenoh_config(config_file=str(file), shared_memory=None).get_json("transport/shared_memory/enabled")) is True


def _session_calls(path: Path) -> list[ast.Call]:
    """Calls of ``<...>session.put(...)``, ``<...>session.declare_publisher(...)`` and of a declared
    publisher's ``put`` are found by their method name: ``put`` on ``session`` or on anything whose
    name says publisher; ``declare_publisher`` on anything."""
    tree = ast.parse(path.read_text())
    calls = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            receiver = ast.unparse(node.func.value)
            if node.func.attr == "declare_publisher" or (node.func.attr == "put" and receiver.endswith("session")):
                calls.append(node)
    return calls


def _passes_the_policy(call: ast.Call) -> bool:
    return any(kw.arg is None and isinstance(kw.value, ast.Call) and ast.unparse(kw.value.func) == "publication" for kw in call.keywords)


@pytest.mark.parametrize("module", PUBLISHING_MODULES)
def test_every_publisher_and_put_of_the_processes_uses_the_policy(module):
    """The multi-process test below sees the quality of service each message arrives with; this one
    finds, without a run, a session put or a publisher declared without ``**publication(kind)``."""
    calls = _session_calls(ROOT / module)
    assert calls, f"{module} publishes nothing? (update PUBLISHING_MODULES)"
    bare = [f"{module}:{c.lineno}: {ast.unparse(c)[:120]}" for c in calls if not _passes_the_policy(c)]
    assert not bare, "published without dmpc.bus.publication():\n" + "\n".join(bare)


def test_no_other_module_publishes_on_the_control_path():
    """A module outside PUBLISHING_MODULES that declares a publisher or puts on a session would
    escape the check above (the replay's republisher is off the control path, and blocks too)."""
    found = []
    for path in sorted(
        [
            *ROOT.glob("dmpc/*.py"),
            *ROOT.glob("dmpc/*/*.py"),
            *ROOT.glob("agents/*.py"),
            *ROOT.glob("plant/*.py"),
            *ROOT.glob("coordinator/*.py"),
            *ROOT.glob("messages/*.py"),
        ]
    ):
        rel = str(path.relative_to(ROOT))
        if rel in PUBLISHING_MODULES or rel == "dmpc/records/republish.py":
            continue
        found += [f"{rel}:{c.lineno}" for c in _session_calls(path)]
    assert not found, "publishes on the bus: add it to PUBLISHING_MODULES and give it publication(kind): " + ", ".join(found)


def test_a_message_published_with_the_policy_arrives_with_it():
    """What the keyword arguments do in zenoh 1.10: a receiver sees them on each sample."""
    import zenoh

    from dmpc.bus import free_local_endpoint, open_session, zenoh_config

    endpoint = free_local_endpoint()
    samples = []
    arrived = threading.Event()

    def on_sample(sample):
        samples.append((str(sample.key_expr), sample.congestion_control, sample.priority, sample.express))
        if len(samples) == 2:
            arrived.set()

    with open_session(zenoh_config("peer", listen=[endpoint])) as receiver, open_session(zenoh_config("peer", connect=[endpoint])) as sender:
        subscriber = receiver.declare_subscriber("qos/**", on_sample)
        publisher = sender.declare_publisher("qos/publisher", **publication("zone_cca"))
        deadline = time.monotonic() + 10
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)  # until the subscriber is known to the sender
        publisher.put(b"1")
        sender.put("qos/put", b"2", **publication("step_start"))
        assert arrived.wait(10)
        subscriber.undeclare()
        publisher.undeclare()
    qos = CONTROL_QOS["zone_cca"]
    assert sorted(samples) == [
        ("qos/publisher", zenoh.CongestionControl.BLOCK, qos.priority, qos.express),
        ("qos/put", zenoh.CongestionControl.BLOCK, qos.priority, qos.express),
    ]


# -- a run under load ----------------------------------------------------------------------------
def scenario_file(tmp_path: Path) -> Path:
    from dmpc.scenarios import SCENARIO_DIR

    path = tmp_path / "bus_delivery.toml"
    path.write_text(f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nmpc_rooms = {json.dumps(AGENTS)}\nhorizon_steps = 24\n')
    return path


def load_program(role: str, *args: str) -> tuple[list[str], list[str]]:
    return [sys.executable, str(Path(__file__).resolve())], [role, *args]


@pytest.mark.multiprocess
@pytest.mark.long  # a minute or more: .ci/run's long stage
def test_every_control_message_of_a_run_arrives_with_the_machine_and_the_bus_loaded(tmp_path):
    from dmpc.bus import free_local_endpoint
    from dmpc.records.record import read_record
    from dmpc.records.inspection import inspect_record
    from dmpc.records.reconstruct import RunIndex
    from dmpc.runtime import run_prefix
    from dmpc.scenarios import load_scenario
    from processes import Processes, processes_mentioning, read_events

    scenario = scenario_file(tmp_path)
    run_id = f"bus{uuid.uuid4().hex[:10]}"
    prefix = run_prefix(load_scenario(scenario), run_id)
    endpoint = free_local_endpoint()
    client = ["--mode", "client", "--connect", endpoint, "--run-id", run_id]
    out = tmp_path / "run"
    observed_file = tmp_path / "observed.json"
    days = str(STEPS * 900 / 86400)
    procs = Processes(tmp_path / "logs")
    started = time.monotonic()
    try:
        router = procs.start("router", ["router", "--listen", endpoint])
        procs.wait_for_output("router", "listening on", 30)
        program, args = load_program("observe", endpoint, prefix, str(observed_file))
        observer = procs.start("observer", args, program=program)
        procs.wait_for_output("observer", "observing", 30)
        program, args = load_program("flood", endpoint)
        flood = procs.start("flood", args, program=program)
        procs.wait_for_output("flood", "flooding", 30)
        burners = [procs.start(f"burner{i}", ["-c", "while True: pass"], program=[sys.executable]) for i in range(2)]
        coordinator = procs.start("coordinator", ["coordinator", str(scenario), *client, "--days", days, "--out", str(out), "--no-plots"])
        plant = procs.start("plant", ["plant", str(scenario), *client, "--days", days])
        zones = [procs.start(z, ["zone", str(scenario), "--zone", z, *client]) for z in AGENTS]
        coordinator.wait(timeout=300)
        for p in [plant, *zones]:
            p.wait(timeout=60)
        run_s = time.monotonic() - started
        observer.send_signal(signal.SIGUSR1)  # it reads at full speed from now on: what is on its way arrives
        for p in [flood, observer]:  # then the flood stops; then the observer, once nothing more arrives
            p.send_signal(signal.SIGTERM)
            p.wait(timeout=60)
        for p in burners:
            p.kill()
        router.send_signal(signal.SIGINT)
        router.wait(timeout=30)
    finally:
        procs.kill_all()
    assert coordinator.returncode == 0, procs.log("coordinator")[-3000:]
    assert all(p.returncode == 0 for p in [plant, *zones]), {name: p.returncode for name, p in procs.started.items()}
    assert observer.returncode == 0 and flood.returncode == 0, procs.log("observer")[-2000:] + procs.log("flood")[-2000:]

    # the record: every control message of every step, iteration and zone
    record = read_record(out)
    assert record.complete_steps == STEPS
    index = RunIndex.of(record)
    expected: set[tuple] = set()  # (kind, step, iteration, zone) of every control message the run must have sent
    for step in range(STEPS):
        assert step in index.step_starts, f"step {step}: no step start"
        assert index.step_starts[step].message.participants == AGENTS, f"step {step}: a zone was not admitted"
        iterations = index.iterations.get(step, {})
        final = max(iterations)
        assert sorted(iterations) == list(range(1, final + 1)), f"step {step}: iteration status missing"
        for k, update in iterations.items():
            assert update.message.missing_zones == [], f"step {step} iteration {k}: {update.message.missing_zones} did not answer in time"
            assert (update.message.status == "continue") == (k < final)
        expected |= {("step_start", step, 0, None), ("plant_trigger", step, 0, None), ("plant_measurement", step, 0, None), ("plant_signals", step, 0, None)}
        expected |= {("coordinator_iteration", step, k, None) for k in iterations}
        expected |= {("plant_forecast", step, 0, z) for z in AGENTS}
        expected |= {(kind, step, k, z) for kind in ("zone_temperature", "zone_cca") for k in iterations for z in AGENTS}
        expected |= {("zone_plan", step, final, z) for z in AGENTS}
        assert index.triggers[step].message.fallback_zones == sorted(set(record.scenario().room_ids) - set(AGENTS)), f"step {step}: an agent's room fell back"
    expected.add(("run_control", STEPS, 0, None))
    recorded = {(m.kind, m.step, m.iteration, getattr(m, "zone_id", None)) for m in record.messages()}
    assert expected - recorded == set(), f"not in the record: {sorted(expected - recorded, key=str)[:20]}"
    assert recorded - expected == set(), f"unexpected in the record: {sorted(recorded - expected, key=str)[:20]}"
    inspection = inspect_record(record)
    assert inspection.rejected_by_reason == {} and inspection.foreign_messages == 0
    kpis = json.loads((out / "kpis.json").read_text())
    assert inspection.kpis["energy_kJ"] == pytest.approx(kpis["energy_kJ"], rel=1e-9)
    events = read_events(out / "events.jsonl")
    assert not [e for e in events if e["event"] in ("zone_timed_out", "message_rejected", "zone_left", "plant_left")]
    for z in AGENTS:  # a zone that missed a forecast or a measurement says so, and asks for it
        assert "without its" not in procs.log(z), procs.log(z)[-2000:]
    assert "ignored" not in procs.log("plant")

    # the observer, a client whose queue at the router the flood shares, got every one too, as sent
    observed = json.loads(observed_file.read_text())
    messages = observed["control"]
    got = {(m["kind"], m["step"], m["iteration"], m["zone"]) for m in messages}
    assert observed["errors"] == []
    assert expected - got == set(), f"did not reach the flooded observer: {sorted(expected - got, key=str)[:20]}"
    qos = {(m["congestion_control"], m["priority"], m["express"]) for m in messages}
    control = next(iter(CONTROL_QOS.values()))
    assert qos == {(str(control.congestion_control), str(control.priority), control.express)}

    # the load was real: both cores busy, a flood through the router, and the router dropping
    # messages published with Zenoh's default quality of service (the canary), not the control ones
    sent = json.loads(procs.log("flood").strip().splitlines()[-1])
    recorded_at = {
        (m.kind, m.message.step, m.message.iteration, getattr(m.message, "zone_id", None)): m.t for m in record.recorded_messages if m.message is not None
    }
    lag = max(m["t"] - recorded_at[(m["kind"], m["step"], m["iteration"], m["zone"])] for m in messages)
    report = {
        "run_s": round(run_s, 1),
        "flood_offered_MB": sent["flood_bytes"] // 2**20,
        "flood_received_MB": observed["load_bytes"] // 2**20,
        "observer_lag_s": round(lag, 2),
        "canary_sent": sent["canary"],
        "canary_received": observed["canary"],
    }
    print("bus load:", json.dumps(report))
    assert observed["load_bytes"] > 100 * 2**20, report
    assert observed["canary"]["control"] == sent["canary"], report
    assert observed["canary"]["default"] < sent["canary"], report
    assert processes_mentioning(run_id) == []


# -- the load's program ------------------------------------------------------------------------------
def _stop_on_sigterm() -> threading.Event:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return stop


def flood(endpoint: str) -> None:
    """Bulky publications on keys of no run, from several threads, as fast as they go (Zenoh's
    default quality of service), and the canary: one numbered stream with the default quality of
    service and one with the control path's, published together."""
    import os

    from dmpc.bus import CONTROL, open_session, zenoh_config

    stop = _stop_on_sigterm()
    counts = {"flood": 0, "flood_bytes": 0, "canary": 0}
    lock = threading.Lock()
    with open_session(zenoh_config("client", connect=[endpoint])) as session:
        payload = os.urandom(FLOOD_PAYLOAD_BYTES)
        publishers = [session.declare_publisher(f"load/{i}") for i in range(FLOOD_THREADS)]
        canaries = [session.declare_publisher("canary/default"), session.declare_publisher("canary/control", **CONTROL.kwargs())]

        def bulk(publisher) -> None:
            while not stop.is_set():
                publisher.put(payload)
                with lock:
                    counts["flood"] += 1
                    counts["flood_bytes"] += len(payload)

        def canary() -> None:
            filler = b"x" * CANARY_PAYLOAD_BYTES
            while not stop.is_set():
                seq = counts["canary"].to_bytes(8, "big")
                for publisher in canaries:
                    publisher.put(seq + filler)
                counts["canary"] += 1
                time.sleep(CANARY_INTERVAL_S)

        threads = [threading.Thread(target=bulk, args=(p,)) for p in publishers] + [threading.Thread(target=canary)]
        for t in threads:
            t.start()
        print("flooding", flush=True)
        stop.wait()
        for t in threads:
            t.join()
        time.sleep(1.0)  # what is queued still goes out
    print(json.dumps(counts), flush=True)


def observe(endpoint: str, prefix: str, out_file: str) -> None:
    """A client of the router that cannot keep up with the flood (it reads one bulky message per
    OBSERVER_READ_S through a short FIFO; a full FIFO holds up Zenoh's receiving thread, so the
    router's queue towards it stays full), takes the canary, and records the quality of service of
    every message of the run it receives."""
    import zenoh

    from dmpc.bus import open_session, zenoh_config
    from dmpc.messages import BusKeys, decode

    keys = BusKeys(prefix)
    stop = _stop_on_sigterm()
    fast = threading.Event()  # SIGUSR1: read the flood at full speed
    signal.signal(signal.SIGUSR1, lambda *_: fast.set())
    lock = threading.Lock()
    load = {"messages": 0, "bytes": 0}
    canary: dict[str, set[int]] = {"default": set(), "control": set()}
    control: list[dict] = []
    errors: list[str] = []
    draining = threading.Event()  # set once the flood subscriber is undeclared
    last_arrival = [time.monotonic()]

    def read_flood(flood) -> None:
        while not draining.is_set():
            sample = flood.try_recv()
            if sample is None:
                time.sleep(0.001)
                continue
            load["messages"] += 1
            load["bytes"] += len(sample.payload.to_bytes())
            last_arrival[0] = time.monotonic()
            if not fast.is_set():
                time.sleep(OBSERVER_READ_S)

    def on_canary(sample) -> None:
        seq = int.from_bytes(sample.payload.to_bytes()[:8], "big")
        with lock:
            canary[str(sample.key_expr).rsplit("/", 1)[1]].add(seq)
            last_arrival[0] = time.monotonic()

    def on_run(sample) -> None:
        try:
            key = str(sample.key_expr)
            message = decode(sample.payload.to_bytes(), expected_kind=keys.parse(key).kind)
            entry = {
                "kind": message.kind,
                "step": message.step,
                "iteration": message.iteration,
                "zone": getattr(message, "zone_id", None),
                "congestion_control": str(sample.congestion_control),
                "priority": str(sample.priority),
                "express": sample.express,
                "t": time.time(),
            }
            with lock:
                control.append(entry)
                last_arrival[0] = time.monotonic()
        except Exception as exc:  # zenoh swallows callback errors: keep them for the test
            errors.append(repr(exc))

    with open_session(zenoh_config("client", connect=[endpoint])) as session:
        flood = session.declare_subscriber("load/**", zenoh.handlers.FifoChannel(OBSERVER_FIFO))
        reader = threading.Thread(target=read_flood, args=(flood,))
        reader.start()
        subscribers = [session.declare_subscriber("canary/*", on_canary), session.declare_subscriber(keys.everything(), on_run)]
        print("observing", flush=True)
        stop.wait()
        fast.set()
        deadline = time.monotonic() + 20.0
        while time.monotonic() - last_arrival[0] < QUIET_S and time.monotonic() < deadline:
            time.sleep(0.1)  # until nothing arrived for QUIET_S
        flood.undeclare()
        draining.set()
        reader.join()
        for s in subscribers:
            s.undeclare()
    with lock:
        Path(out_file).write_text(
            json.dumps(
                {
                    "control": control,
                    "errors": errors,
                    "load_messages": load["messages"],
                    "load_bytes": load["bytes"],
                    "canary": {k: len(v) for k, v in canary.items()},
                }
            )
        )


if __name__ == "__main__":
    {"flood": flood, "observe": observe}[sys.argv[1]](*sys.argv[2:])
