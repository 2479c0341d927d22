"""``dmpc run --dashboard``: the dashboard as a child process beside the run.

The launcher (``dmpc.launcher.run_distributed``) starts it once the run directory's ``bus.json``
says how to reach the bus, as ``dmpc dashboard --join RUN_DIR``, and stops it with the run. It is
an observer: the coordinator is never told of its exit (a dashboard that fails or is killed
leaves the run alone) and no process of the run waits for it.

This module imports neither starlette nor uvicorn (the launcher imports it to build the command):
it only checks that they are installed, so that a run asked for a dashboard without the extra
fails before it starts rather than running without one.
"""

from __future__ import annotations

import importlib.util
import socket
import sys
from collections.abc import Callable
from pathlib import Path

DEFAULT_ADDRESS = "127.0.0.1:8765"
EXTRA_MODULES = ("starlette", "uvicorn")


def check_installed() -> None:
    """ValueError naming the fix when the dashboard extra is not installed."""
    missing = [name for name in EXTRA_MODULES if importlib.util.find_spec(name) is None]
    if missing:
        raise ValueError(f"the dashboard needs {' and '.join(missing)}: pip install 'dmpc[dashboard]'")


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); host 127.0.0.1 when not given."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"dashboard address {text!r}: give [HOST:]PORT, e.g. 127.0.0.1:8765 (port 0: a free one)") from None
    if not 0 <= number < 65536:
        raise ValueError(f"dashboard address {text!r}: port {number} is out of range")
    return host, number


def free_port(host: str, port: int) -> int:
    """``port`` if it can be bound on ``host`` now, else (or for port 0) one that can."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    for candidate in (port, 0) if port else (0,):
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((host, candidate))
            except OSError:
                continue
            return probe.getsockname()[1]
    raise ValueError(f"dashboard address {host}:{port}: cannot bind on {host}")


def url(host: str, port: int) -> str:
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


def beside_run(address: str, days: float) -> tuple[Callable[[Path], list[str]], str]:
    """The launcher's observer for ``dmpc run --dashboard ADDRESS`` (the command line of the dashboard
    of a run directory) and the page's address. A taken port is replaced by a free one."""
    check_installed()
    host, requested = parse_address(address)
    port = free_port(host, requested)

    def command(run_dir: Path) -> list[str]:
        # the interpreter and installed dmpc the run's own children use (-P: see launcher.child_command)
        return [sys.executable, "-P", "-m", "dmpc.cli", "dashboard", "--join", str(run_dir), "--host", host, "--port", str(port), "--days", repr(days)]

    return command, url(host, port)
