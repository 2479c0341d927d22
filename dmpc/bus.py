"""Opening the Zenoh bus the same way in every process: the config and the shared arguments.

    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    args = parser.parse_args()
    with open_session(config_from_args(args)) as session:
        ...

Always open the session with ``with`` (or close it in ``finally``): a session with callback
subscribers left open makes the interpreter hang at exit.
"""

from __future__ import annotations

import argparse
import json
import socket
import threading
from collections.abc import Iterable
from typing import Any

import zenoh

MODES = ("peer", "client", "router")


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    config.insert_json5(key, json.dumps(value))


def zenoh_config(mode: str | None = "peer", connect: Iterable[str] = (), listen: Iterable[str] = (),
                 config_file: str | None = None, multicast: bool | None = False,
                 lease_ms: int | None = None) -> zenoh.Config:
    """A Zenoh config: ``config_file`` (or Zenoh's defaults) with the given settings over it.

    mode: "peer", "client" or "router"; None keeps the file's (or Zenoh's default) mode.
    connect, listen: endpoints such as ``tcp/127.0.0.1:7447`` or ``unixsock-stream/<path>``;
    empty keeps the file's.
    multicast: multicast scouting on or off; off by default so that separate runs on one machine
    never find each other; None keeps the file's setting.
    lease_ms: the session lease this process announces, ms (failure detection of a hung process
    takes about this long); None keeps Zenoh's 10 s.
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


def free_local_endpoint() -> str:
    """A tcp endpoint on 127.0.0.1 whose port was free a moment ago, e.g. ``tcp/127.0.0.1:40123``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    return f"tcp/127.0.0.1:{port}"


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the bus options every dmpc process takes: --mode, --connect, --listen, --config."""
    group = parser.add_argument_group("bus (Zenoh)")
    group.add_argument("--mode", choices=MODES, default=None,
                       help="Zenoh session mode (default: the --config file's, else peer)")
    group.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                       help="endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)")
    group.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                       help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    group.add_argument("--config", metavar="ZENOH_CONFIG", default=None,
                       help="Zenoh JSON5 config file; the options above override it")


def config_from_args(args: argparse.Namespace, lease_ms: int | None = None) -> zenoh.Config:
    """The Zenoh config of the options added by :func:`add_bus_arguments`.

    With --config the file decides mode and multicast unless --mode is given; without it the
    process is a peer with multicast scouting off.
    """
    if args.config:
        return zenoh_config(args.mode, args.connect, args.listen, args.config, multicast=None, lease_ms=lease_ms)
    return zenoh_config(args.mode or "peer", args.connect, args.listen, multicast=False, lease_ms=lease_ms)
