"""Who a zone or the plant obeys: a coordinator-only message (``RunControl``, ``StepStart``,
``CoordinatorIteration``, ``PlantTrigger``) only from the coordinator it follows; and what the
coordinator, the record and the zones take from the plant (``PlantMeasurement``, ``PlantSignals``,
``PlantForecast``, also when served from ``plant/history``) only with the run key's tag, when the run has a key.

Two checks, both needed: the message must come from the coordinator incarnation the process
registered with (a zone) or is driven by (the plant), and, in a run started by ``dmpc run``, carry
the HMAC of that run's key, which the launcher hands its children in the environment
(``DMPC_RUN_KEY``); the tag covers every field of the message. The key is the check that holds against a stranger on a plain bus, because an
incarnation is in every message anyone on the bus can read, while the environment of a process is
readable only by its own user (a command line is readable by all). The plant's identity is no better
than its liveliness token, which anyone on the bus can declare: with a run key its messages carry
the tag too. Processes started one by one (``dmpc coordinator``, ``dmpc zone``, ``dmpc plant``) get
the key from ``--key-file`` (written by ``dmpc key``) or ``DMPC_RUN_KEY``; without one they rely on
the incarnation alone, obey commands from any sender on their bus and say so at start; the secure
deployment's ACL (``dmpc.security``) then keeps strangers off the bus.

A message refused is counted as an ``unknown_sender`` rejection and logged with its sender, the
first time for each kind; the process goes on.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import threading
from collections import Counter
from collections.abc import Collection

from .messages import BusMessage, MessageRejected, RejectionCounter, RunControl, encode

RUN_KEY_ENV = "DMPC_RUN_KEY"
"""The environment variable through which ``dmpc run`` hands its children the run's key (hex)."""
RUN_KEY_BYTES = 32
RUN_KEY_FILE = "run.key"
"""Where ``dmpc run`` leaves its key in the run directory (mode 0600), for ``dmpc zone --join`` and ``dmpc coordinator --resume``."""
PLANT_SIGNED = frozenset({"plant_measurement", "plant_signals", "plant_forecast"})
"""The plant's kinds that carry the run key's tag: what the coordinator, the record and the zones take from it."""
COORDINATOR_ONLY = frozenset({"step_start", "coordinator_iteration", "plant_trigger", "run_control"})
"""The coordinator's kinds that carry the run key's tag: what zones and the plant obey."""


class RunKeyError(ValueError):
    """A run key that is not RUN_KEY_BYTES bytes in hex (a key file or DMPC_RUN_KEY with other content)."""


def new_run_key() -> str:
    return secrets.token_hex(RUN_KEY_BYTES)


def parse_run_key(text: str, source: str) -> str:
    """The run key in ``text`` (hex, surrounding whitespace ignored), or RunKeyError naming ``source``."""
    key = text.strip()
    try:
        if len(bytes.fromhex(key)) == RUN_KEY_BYTES and len(key) == 2 * RUN_KEY_BYTES:
            return key.lower()
    except ValueError:
        pass
    shown = f"{len(key)} characters" if key else "nothing"
    raise RunKeyError(f"{source} holds {shown}, not a run key ({2 * RUN_KEY_BYTES} hex digits, as 'dmpc key --out FILE' writes)")


def read_key_file(path: str | os.PathLike) -> str:
    """The run key in the file at ``path`` (as ``dmpc key`` writes it), or RunKeyError naming it."""
    try:
        text = open(path, encoding="ascii").read(4 * RUN_KEY_BYTES + 64)
    except (OSError, UnicodeDecodeError) as exc:
        raise RunKeyError(f"key file {path}: cannot read it ({getattr(exc, 'strerror', None) or exc})") from None
    return parse_run_key(text, f"key file {path}")


def write_key_file(path: str | os.PathLike, key: str | None = None) -> str:
    """``key`` (a new run key by default) written to a new file at ``path``, readable by its owner only
    (mode 0600); FileExistsError if it exists."""
    key = key or new_run_key()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as out:
        out.write(key + "\n")
    return key


def run_key_from_env() -> str | None:
    """The run key this process was started with (``DMPC_RUN_KEY``), or None (a process started by
    hand without one); RunKeyError for a value that is not a key."""
    text = os.environ.get(RUN_KEY_ENV)
    return parse_run_key(text, RUN_KEY_ENV) if text else None


def say_if_unkeyed(who: str, run_key: str | None, log: logging.Logger) -> None:
    """The one warning line of a process without a run key: it obeys anyone on its bus."""
    if run_key is None:
        log.warning(
            "%s has no run key (--key-file FILE, or %s): it obeys commands from any sender on its bus and takes anyone's plant messages "
            "(give every process of the run the same key: dmpc key --out FILE)",
            who,
            RUN_KEY_ENV,
        )


def control_tag(run_key: str, prefix: str, message: BusMessage) -> str:
    """The HMAC-SHA256 (hex) of everything ``message`` says (its wire bytes with an empty tag), under
    the run's key and the run's prefix: a stranger cannot make it."""
    body = encode(message.model_copy(update={"tag": ""}) if message.tag else message)
    return hmac.new(bytes.fromhex(run_key), prefix.encode() + b"\x00" + body, hashlib.sha256).hexdigest()


def signed(run_key: str | None, prefix: str, message: BusMessage) -> BusMessage:
    """``message`` with its tag, when the run has a key (a message without a tag field as it is)."""
    if run_key is None or "tag" not in type(message).model_fields:
        return message
    return message.model_copy(update={"tag": control_tag(run_key, prefix, message)})


def authentic(run_key: str | None, prefix: str, message: BusMessage) -> bool:
    """Whether ``message`` carries the tag of the run's key (always, in a run without one)."""
    return run_key is None or hmac.compare_digest(message.tag, control_tag(run_key, prefix, message))


def describe(message: BusMessage) -> str:
    """What a coordinator-only message is, for a log line: 'a shutdown', 'a step_start of step 3'."""
    if isinstance(message, RunControl):
        return f"a {message.command}"
    return f"a {message.kind} of step {message.step}"


class ControlGate:
    """Decides whether a process obeys a coordinator-only message; counts and logs the ones it refuses."""

    def __init__(self, who: str, prefix: str, counter: RejectionCounter, log: logging.Logger, run_key: str | None = None):
        self.who, self.prefix, self.counter, self.log, self.run_key = who, prefix, counter, log, run_key
        self.refused = 0
        self.refused_by_kind: Counter[str] = Counter()
        self._lock = threading.Lock()  # the coordinator refuses on its recorder's zenoh thread too

    def obeys(self, key: str, message: BusMessage, expected: Collection[str]) -> bool:
        """Whether ``message`` comes from one of the ``expected`` coordinator incarnations (and, with
        a run key, carries its tag)."""
        what = describe(message)
        if message.incarnation not in expected:
            followed = ", ".join(sorted(expected)) or "none yet"
            why = f"{what} from {message.sender}/{message.incarnation}, not the coordinator {self.who} follows ({followed})"
        elif not authentic(self.run_key, self.prefix, message):
            why = f"{what} from {message.sender}/{message.incarnation} without this run's key"
        else:
            return True
        self.refuse(key, message.kind, why)
        return False

    def takes(self, key: str, message: BusMessage) -> bool:
        """Whether ``message`` (the plant's, whose incarnation is only a token anyone can declare)
        carries the run key's tag; always, in a run without a key."""
        if authentic(self.run_key, self.prefix, message):
            return True
        self.refuse(key, message.kind, f"{describe(message)} from {message.sender}/{message.incarnation} without this run's key")
        return False

    def refuse(self, key: str, kind: str, why: str) -> None:
        """Count an ``unknown_sender`` rejection of a ``kind`` message; log it, the first time for each kind."""
        with self._lock:
            self.refused += 1
            self.refused_by_kind[kind] += 1
            first = self.refused_by_kind[kind] == 1
        if first and self.counter.counts().get("unknown_sender"):  # else the counter logs this first one
            self.log.warning("%s: refused %s (further refused %s messages are only counted)", self.who, why, kind)
        self.counter.reject(key, MessageRejected("unknown_sender", why))
