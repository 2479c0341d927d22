"""Agents on separate hosts: every process in its own Linux network namespace.

The router's namespace holds a bridge (the LAN switch) at 10.47.0.1/24; every other process gets a
namespace of its own ("host") with one veth link into that bridge and an address 10.47.0.N/24. The
namespaces exist only for the test: nothing is routed to or from the machine's own network, and
every namespace (with its veth ends) is deleted at the end, also after a failure (``finally``, the
fixture's teardown, and an ``atexit`` hook); namespaces left by an earlier test process that was
killed are swept at the start.

Needs root and iproute2; skipped with the reason otherwise.
"""

from __future__ import annotations

import atexit
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from fault_table import detected_after, record_fault, steps_lost
from processes import processes_mentioning

pytestmark = pytest.mark.multiprocess

SUBNET = "10.47.0"
ROUTER_IP = f"{SUBNET}.1"
ROUTER_PORT = 7447
ROUTER_ENDPOINT = f"tcp/{ROUTER_IP}:{ROUTER_PORT}"
NS_PREFIX = "dmpct"
"""Namespaces are named ``dmpct<pid of the test process>-<host>``."""


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


class Network:
    """A router namespace with a bridge, and hosts linked to it by veth pairs. ``close()`` deletes it all."""

    def __init__(self, tag: str | None = None):
        self.tag = tag or f"{NS_PREFIX}{os.getpid()}"
        self.router = f"{self.tag}-router"
        self.namespaces: list[str] = []
        self.hosts: dict[str, tuple[str, str, str]] = {}  # host -> (namespace, address, bridge-side veth)

    def _add_namespace(self, name: str) -> None:
        ip("netns", "add", name)
        self.namespaces.append(name)
        ip("-n", name, "link", "set", "lo", "up")

    def create_router(self) -> None:
        self._add_namespace(self.router)
        ip("-n", self.router, "link", "add", "br0", "type", "bridge")
        ip("-n", self.router, "addr", "add", f"{ROUTER_IP}/24", "dev", "br0")
        ip("-n", self.router, "link", "set", "br0", "up")

    def add_host(self, host: str) -> str:
        """A namespace ``host`` with ``eth0`` linked into the router's bridge; returns its address."""
        index = len(self.hosts) + 10
        namespace, address, port = f"{self.tag}-{host}", f"{SUBNET}.{index}", f"p{index}"
        self._add_namespace(namespace)
        # Both ends are created straight inside their namespaces: the machine's own one never sees them.
        ip("link", "add", "eth0", "netns", namespace, "type", "veth", "peer", "name", port, "netns", self.router)
        ip("-n", self.router, "link", "set", port, "master", "br0")
        ip("-n", self.router, "link", "set", port, "up")
        ip("-n", namespace, "addr", "add", f"{address}/24", "dev", "eth0")
        ip("-n", namespace, "link", "set", "eth0", "up")
        self.hosts[host] = (namespace, address, port)
        return address

    def namespace(self, host: str) -> str:
        return self.router if host == "router" else self.hosts[host][0]

    def cut(self, host: str) -> None:
        """Pull the host's cable at the switch: its bridge port goes down (the host sees no carrier)."""
        ip("-n", self.router, "link", "set", self.hosts[host][2], "down")

    def restore(self, host: str) -> None:
        ip("-n", self.router, "link", "set", self.hosts[host][2], "up")

    def close(self) -> None:
        """Delete every namespace made (a namespace's deletion removes the veth ends inside it)."""
        for name in reversed(self.namespaces):
            ip("netns", "delete", name, check=False)
        self.namespaces.clear()


def existing_namespaces() -> list[str]:
    out = ip("netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def sweep_stale_namespaces() -> None:
    """Delete ``dmpct<pid>-*`` namespaces whose test process is gone (a killed earlier run)."""
    for name in existing_namespaces():
        head = name.split("-", 1)[0]
        if head.startswith(NS_PREFIX) and head[len(NS_PREFIX) :].isdigit():
            pid = int(head[len(NS_PREFIX) :])
            if pid != os.getpid() and not Path(f"/proc/{pid}").exists():
                ip("netns", "delete", name, check=False)


def namespaces_unavailable() -> str | None:
    """Why this machine cannot run the test, or None: tries a router namespace with its bridge and
    one host linked to it, then deletes them."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns add)"
    if shutil.which("ip") is None:
        return "needs iproute2's ip command"
    probe = Network()
    try:
        probe.create_router()
        probe.add_host("probe")
    except subprocess.CalledProcessError as exc:
        return f"'{' '.join(exc.cmd)}' failed here: {(exc.stderr or '').strip() or exc.returncode}"
    finally:
        probe.close()
    return None


@pytest.fixture
def network():
    reason = namespaces_unavailable()
    if reason:
        pytest.skip(reason)
    sweep_stale_namespaces()
    net = Network()
    atexit.register(net.close)  # also if the test process is interrupted
    try:
        yield net
    finally:
        net.close()
        atexit.unregister(net.close)
    assert not [n for n in existing_namespaces() if n.startswith(net.tag + "-")], "every namespace made was deleted"


def _child_setup() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    import ctypes

    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: dies with the test


class Hosts:
    """The dmpc processes, each started in its host's namespace; all killed on ``stop()``."""

    def __init__(self, network: Network, log_dir: Path):
        self.network, self.log_dir = network, log_dir
        self.processes: dict[str, subprocess.Popen] = {}
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, host: str, *args: str) -> subprocess.Popen:
        # ip netns exec execs the command: the pid is the dmpc process's own. The venv's python as it is.
        command = ["ip", "netns", "exec", self.network.namespace(host), sys.executable, "-m", "dmpc.cli", *args]
        with open(self.log_dir / f"{name}.log", "wb") as log:
            process = subprocess.Popen(
                command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, preexec_fn=_child_setup, env={**os.environ, "PYTHONUNBUFFERED": "1"}
            )
        self.processes[name] = process
        return process

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def stop(self) -> None:
        for process in self.processes.values():
            if process.poll() is None:
                process.kill()
        for process in self.processes.values():
            process.wait(timeout=30)


def read_events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def wait_for_event(path: Path, predicate, timeout_s: float, alive: list[subprocess.Popen] = ()) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for event in read_events(path):
            if predicate(event):
                return event
        for p in alive:
            if p.poll() is not None:
                raise AssertionError(f"{' '.join(p.args[5:7])} ended (status {p.returncode}) before the event")
        time.sleep(0.05)  # the test watches a file another process writes
    raise AssertionError(f"no matching event in {path} within {timeout_s} s")


LEASE_S = 2.0  # dmpc zone --lease-ms default
ZONE_HOSTS = 4
HORIZON_STEPS = 16
"""The generated building's horizon, shortened (a user's edit of the file) so 24 zones step quickly on two cores."""


def progress_step(coordinator_log: str) -> int:
    """The last step the coordinator's progress line shows ("distributed step 16/72 ..."), 0 before any."""
    steps = re.findall(r"distributed step (\d+)/", coordinator_log)
    return int(steps[-1]) if steps else 0


def generated_building(tmp_path: Path) -> tuple[Path, list[str]]:
    """``dmpc scenario office`` with 24 rooms (offices on four facades, corridors, a core), written
    to a file as a user would, with a shorter horizon; the path and its room ids."""
    from dmpc.scenarios.schema import load_scenario

    path = tmp_path / "office.toml"
    subprocess.run([sys.executable, "-m", "dmpc.cli", "scenario", "office", "--rooms-per-floor", "24", "--out", str(path)], check=True, timeout=120)
    text = path.read_text()
    assert "\nhorizon_steps = 96" in text
    path.write_text(text.replace("\nhorizon_steps = 96", f"\nhorizon_steps = {HORIZON_STEPS}", 1))
    return path, [room.id for room in load_scenario(path).rooms]


@pytest.mark.long  # a minute or more: .ci/run's long stage
@pytest.mark.fault
def test_four_hosts_share_a_generated_building_and_a_cut_host_is_readmitted(network, tmp_path):
    """Seven hosts: the router, the coordinator, the plant, and four hosts that each run a quarter of
    the zones of a generated 24-room building, every process a client of the router and started
    before it. One zone host's cable is pulled mid-run: the coordinator drops its six zones after
    about their lease, the others go on; the cable goes back: the same six zone processes reconnect
    and are re-admitted at a step boundary; no step is lost and the run completes."""
    import pandas as pd

    scenario, zones = generated_building(tmp_path)
    assert len(zones) == 24
    share = len(zones) // ZONE_HOSTS
    zones_of = {f"host{h + 1}": zones[h * share : (h + 1) * share] for h in range(ZONE_HOSTS)}
    victim_host = "host3"
    victims = zones_of[victim_host]
    steps, cut_after_step, cut_s = 192, 6, 5.0  # enough steps left after the cut for the rejoin (72 ended first once solves got faster)
    days = repr(steps * 900 / 86400)
    run_id = f"netns{uuid.uuid4().hex[:10]}"
    out = tmp_path / "run"
    events = out / "events.jsonl"
    network.create_router()
    for host in ["coordinator", "plant", *zones_of]:
        network.add_host(host)
    hosts = Hosts(network, tmp_path / "logs")
    client = ["--mode", "client", "--connect", ROUTER_ENDPOINT, "--run-id", run_id]
    try:
        # the clients first: each waits for the router with a message instead of failing
        coordinator = hosts.start(
            "coordinator", "coordinator", "coordinator", str(scenario), *client, "--days", days, "--out", str(out), "--startup-timeout", "240"
        )
        plant = hosts.start("plant", "plant", "plant", str(scenario), *client, "--days", days)
        agents = {zone: hosts.start(zone, host, "zone", str(scenario), "--zone", zone, *client) for host, names in zones_of.items() for zone in names}
        time.sleep(1.0)
        router = hosts.start("router", "router", "router", "--listen", ROUTER_ENDPOINT)
        wait_for_event(events, lambda e: e["event"] == "zone_joined" and e["zone"] == zones[-1], 240, alive=[coordinator, router])
        assert "waiting until the router is up" in hosts.log(victims[0])
        # past the first steps (their solves are the slow, cold ones): the coordinator's progress line
        deadline = time.monotonic() + 240
        while progress_step(hosts.log("coordinator")) < cut_after_step and time.monotonic() < deadline and coordinator.poll() is None:
            time.sleep(0.1)  # the test reads a log another process writes
        assert progress_step(hosts.log("coordinator")) >= cut_after_step, hosts.log("coordinator")[-2000:]
        cut_at = time.time()
        network.cut(victim_host)
        wait_for_event(events, lambda e: len([x for x in read_events(events) if x["event"] == "zone_left"]) >= len(victims), 10 * LEASE_S, alive=[coordinator])
        time.sleep(1.0)  # a zone of another host wrongly dropped would show here
        left = [e for e in read_events(events) if e["event"] == "zone_left"]
        time.sleep(max(0.0, cut_at + cut_s - time.time()))
        network.restore(victim_host)
        rejoined = wait_for_event(
            events, lambda e: {x["zone"] for x in read_events(events) if x["event"] == "zone_rejoined"} >= set(victims), 240, alive=[coordinator]
        )
        coordinator.wait(timeout=600)
        for p in [plant, *agents.values()]:
            p.wait(timeout=60)  # zones and plant end with the run, by themselves
        router_still_up = router.poll() is None
        router.send_signal(signal.SIGINT)
        router.wait(timeout=30)
    finally:
        hosts.stop()
    assert rejoined
    events_seen = read_events(events)
    rejoins = {e["zone"]: e for e in events_seen if e["event"] == "zone_rejoined"}
    leaves = {e["zone"]: e for e in left}
    detection_s = [e["time"] - cut_at for e in left]
    readmitted_at = sorted({e["step"] for e in rejoins.values()})
    print(f"link cut -> {len(left)} zones left after {min(detection_s):.2f}-{max(detection_s):.2f} s; re-admitted at steps {readmitted_at}")
    assert coordinator.returncode == 0, hosts.log("coordinator")[-3000:]
    assert router_still_up, "the router keeps running until it is stopped"
    assert processes_mentioning(run_id) == [], "no process of the run outlives it"
    dropped = [(e["zone"], e["step"], round(e["time"] - cut_at, 2)) for e in left]
    assert sorted(leaves) == sorted(victims), f"exactly the cut host's zones were dropped: {dropped}"
    assert all(0.5 * LEASE_S < d < 3 * LEASE_S for d in detection_s), f"dropped {detection_s} s after the cut, lease {LEASE_S} s"
    assert sorted(rejoins) == sorted(victims), "every dropped zone was re-admitted, no other"
    for zone in victims:
        assert rejoins[zone]["incarnation"] == leaves[zone]["incarnation"], f"{zone}: the same zone process came back"
        assert leaves[zone]["step"] < rejoins[zone]["step"] < steps
        assert agents[zone].returncode == 0, hosts.log(zone)[-2000:]
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps and kpis["zones"] == len(zones), "no step lost"
    assert kpis["consensus_mae"] < 0.005
    assert all(kpis["fallback_steps_by_zone"][z] == 0 for z in zones if z not in victims), "only the cut host's zones fell back"
    ts = pd.read_csv(out / "timeseries.csv")
    assert len(ts) == steps and ts["step"].tolist() == list(range(steps)), "every step recorded once, in order"
    for zone in victims:
        fallback = ts[f"{zone}.fallback"].to_numpy()
        assert not fallback[: leaves[zone]["step"]].any(), f"{zone}: under MPC until the cut"
        assert fallback[leaves[zone]["step"] : leaves[zone]["step"] + 2].any(), f"{zone}: under the fallback controller once dropped"
        assert not fallback[rejoins[zone]["step"] :].any(), f"{zone}: back under MPC from its re-admission on"
    from dmpc.records.record import read_record

    record = read_record(out)
    record_fault(
        "a host of six zones cut from the router (network namespaces), restored",
        detected_after(events_seen, cut_at, ["zone_left"]),
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, ts["step"]),
        f"its {len(victims)} zones dropped after {min(detection_s):.1f}-{max(detection_s):.1f} s, re-admitted at step {readmitted_at}",
    )
