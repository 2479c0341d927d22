"""Opening the Zenoh bus the same way in every process: the config and the shared arguments.

    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    args = parser.parse_args()
    with open_session(config_from_args(args)) as session:
        ...

Always open the session with ``with`` (or close it in ``finally``): a session with callback
subscribers left open makes the interpreter hang at exit.

Every publication on the control path goes out with the quality of service of
:data:`CONTROL_QOS`, through :func:`publication`::

    session.declare_publisher(keys.zone_cca(zone), **publication("zone_cca"))
    session.put(key, payload, **publication(keys.parse(key).kind))
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import zenoh

from .messages.keys import KeyKind

MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class Qos:
    """How one kind of message travels on the bus (Zenoh's per-message quality of service)."""

    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool

    def kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``declare_publisher`` and ``put``."""
        return {"congestion_control": self.congestion_control, "priority": self.priority, "express": self.express}


CONTROL = Qos(zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH, express=True)
"""The control path's quality of service (zenoh 1.10; tests/test_bus_delivery.py measures it).

- BLOCK: a put waits for room in a full transmission queue. Zenoh's default for a put is DROP:
  with the queue full (2 batches per priority and link) it waits ``wait_before_drop`` (1 ms), then
  drops the message, silently. A control message is lost for good (nobody sends it again) and the
  loop stalls until a timeout, or a zone falls back, for want of it. Measured through a Python
  router whose queue towards one subscriber a bulky flood keeps full: with Zenoh's default that
  subscriber missed 47 and 48 of a short run's 56 control messages (two runs); with this policy
  none. The priority alone does not do it: in a stress test of one stream through a flooded
  router, DROP at INTERACTIVE_HIGH still lost about one message in eight. The price: a
  subscriber of control keys that cannot keep up slows its publishers down instead of losing
  messages (through a router, the router's reading of their links), and Zenoh closes a link on
  which a put stayed blocked for ``wait_before_close`` (5 s). Queries and replies block already.
- INTERACTIVE_HIGH, one priority for every control message: above Zenoh's default DATA, which
  everything else on a shared bus uses (bulk data, a replay, other applications), so control
  messages go first on every link they share with it. One level for all, not one per kind:
  Zenoh keeps the order of messages only within a priority, and the protocol's causal order
  should hold on every link: through a router a zone gets the plant's measurement of step k
  before the coordinator's start of step k+1 (else it waits, then asks the coordinator for it),
  and a neighbour's trajectory before the "continue" that followed it (else it waits out
  NEIGHBOUR_GRACE_S). One phase of the loop is in flight at a time, so control messages hardly
  compete with each other, and levels per kind would buy nothing. REAL_TIME is left to anything
  more urgent than a building's control loop on a shared bus.
- express: each message is sent at once, not held (up to ``batching/time_limit``, 1 ms, under
  back-pressure) to share a batch; Zenoh's docs: "usually a positive impact on latency but a
  negative impact on throughput". Every control message is on the loop's critical path, and there
  are a few per ADMM iteration. (Each express message takes a batch of its own: a burst of more
  than two to a link that is not draining waits, with BLOCK, instead of being dropped.)

Payloads above 3 KB would also go through shared memory between processes of one machine, which
loses messages a receiver reads late: :func:`zenoh_config` turns that off.
"""

CONTROL_QOS: dict[KeyKind, Qos] = {
    # the coordinator's: to the zones and the plant
    "step_start": CONTROL,
    "coordinator_iteration": CONTROL,
    "plant_trigger": CONTROL,
    "run_control": CONTROL,
    # the zones': to the coordinator and their neighbours
    "zone_temperature": CONTROL,
    "zone_cca": CONTROL,
    "zone_plan": CONTROL,
    # the plant's: to the coordinator and the zones
    "plant_measurement": CONTROL,
    "plant_signals": CONTROL,
    "plant_forecast": CONTROL,
}
"""The quality of service of every published kind (queryables and liveliness tokens are not
published with put, so they are not here)."""


def publication(kind: KeyKind) -> dict[str, Any]:
    """``declare_publisher``/``put`` keyword arguments for a message of ``kind`` (KeyError for a
    kind that is not published)."""
    return CONTROL_QOS[kind].kwargs()


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    config.insert_json5(key, json.dumps(value))


def zenoh_config(
    mode: str | None = "peer",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    config_file: str | None = None,
    multicast: bool | None = False,
    lease_ms: int | None = None,
    shared_memory: bool | None = False,
) -> zenoh.Config:
    """A Zenoh config: ``config_file`` (or Zenoh's defaults) with the given settings over it.

    mode: "peer", "client" or "router"; None keeps the file's (or Zenoh's default) mode.
    connect, listen: endpoints such as ``tcp/127.0.0.1:7447`` or ``unixsock-stream/<path>``;
    empty keeps the file's.
    multicast: multicast scouting on or off; off by default so that separate runs on one machine
    never find each other; None keeps the file's setting.
    lease_ms: the session lease this process announces, ms (failure detection of a hung process
    takes about this long); None keeps Zenoh's 10 s.
    shared_memory: Zenoh's shared-memory transport, off by default, also over a config file's
    setting (None keeps the file's, or Zenoh's default: on). Zenoh 1.10 turns it on by default,
    and then sends every payload above 3 KB between processes of one machine as a reference to a
    buffer of the sender's; a receiver that reads it after the sender has reclaimed the buffer, or
    has exited, drops the message, logged only at debug level ("Error receiving SHM buffer: Buffer
    is invalidated"). Measured here: through a loaded router, a slow subscriber lost the plant's
    last measurements (3990 bytes) that way, with BLOCK congestion control. Control messages are
    a few KB, for which a copy through the socket costs nothing worth that risk.
    """
    if mode is not None and mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r} is not one of {', '.join(MODES)}")
    config = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if mode is not None:
        _insert(config, "mode", mode)
    if connect := list(connect):
        _insert(config, "connect/endpoints", connect)
    if listen := list(listen):
        _insert(config, "listen/endpoints", listen)
    if multicast is not None:
        _insert(config, "scouting/multicast/enabled", multicast)
    if lease_ms is not None:
        _insert(config, "transport/link/tx/lease", lease_ms)
    if shared_memory is not None:
        _insert(config, "transport/shared_memory/enabled", shared_memory)
    if json.loads(config.get_json("mode")) == "client" and (mode == "client" or json.loads(config.get_json("connect/timeout_ms")) is None):
        # a client started before its router waits for it instead of failing at once (also when the
        # mode comes from the file, unless the file sets its own connect timeout)
        _insert(config, "connect/timeout_ms", -1)
    return config


def open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(config)``, interruptible: a client waiting for its router blocks inside Zenoh,
    where Python's signal handlers never run, so Ctrl-C and SIGTERM would not stop it. The session
    is opened on a helper thread while this one waits, and a signal reaches it as usual."""
    opened: dict[str, object] = {}
    done = threading.Event()

    def opener() -> None:
        try:
            opened["session"] = zenoh.open(config)
        except BaseException as exc:  # raised again in the caller's thread
            opened["error"] = exc
        finally:
            done.set()

    threading.Thread(target=opener, name="zenoh-open", daemon=True).start()
    done.wait()
    if "error" in opened:
        raise opened["error"]
    return opened["session"]


ROUTER_RX_WORKER_THREADS = 64
"""Worker threads of the router's receiving runtime (Zenoh's default: 2). A control message
(CongestionControl.BLOCK) forwarded towards a link that went dead holds the thread that forwards
it until the link's queue drains or ``wait_before_close`` (5 s) passes; with 2 threads, two dead
zones of a host whose cable was pulled stall the router, the lease expiry of the others with it:
measured (tests/test_netns.py, 6 zones behind one cut link) they were dropped two by two, 2, 12
and 22 s after the cut, with the whole building waiting. Idle threads cost next to nothing."""


def use_router_runtime() -> None:
    """Give this process's Zenoh the router's receiving runtime (ROUTER_RX_WORKER_THREADS); Zenoh
    reads it when the process's first session opens, so call it before. A user's own
    ``ZENOH_RUNTIME`` wins."""
    os.environ.setdefault("ZENOH_RUNTIME", f"(rx: (worker_threads: {ROUTER_RX_WORKER_THREADS}))")


def free_local_endpoint() -> str:
    """A tcp endpoint on 127.0.0.1 whose port was free a moment ago, e.g. ``tcp/127.0.0.1:40123``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    return f"tcp/127.0.0.1:{port}"


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the bus options every dmpc process takes: --mode, --connect, --listen, --config."""
    group = parser.add_argument_group("bus (Zenoh)")
    group.add_argument("--mode", choices=MODES, default=None, help="Zenoh session mode (default: the --config file's, else peer)")
    group.add_argument("--connect", metavar="ENDPOINT", action="append", default=[], help="endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)")
    group.add_argument("--listen", metavar="ENDPOINT", action="append", default=[], help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    group.add_argument("--config", metavar="ZENOH_CONFIG", default=None, help="Zenoh JSON5 config file; the options above override it")


def config_from_args(args: argparse.Namespace, lease_ms: int | None = None) -> zenoh.Config:
    """The Zenoh config of the options added by :func:`add_bus_arguments`.

    With --config the file decides mode and multicast unless --mode is given; without it the
    process is a peer with multicast scouting off. Shared memory is off either way (see
    :func:`zenoh_config`).
    """
    if args.config:
        return zenoh_config(args.mode, args.connect, args.listen, args.config, multicast=None, lease_ms=lease_ms)
    return zenoh_config(args.mode or "peer", args.connect, args.listen, multicast=False, lease_ms=lease_ms)
