"""Who a zone or the plant obeys: a coordinator-only message (``RunControl``, ``StepStart``,
``CoordinatorIteration``, ``PlantTrigger``) only from the coordinator it follows.

Two checks, both needed: the message must come from the coordinator incarnation the process
registered with (a zone) or is driven by (the plant), and, in a run started by ``dmpc run``, carry
the HMAC of that run's key, which the launcher hands its children in the environment
(``DMPC_RUN_KEY``); the tag covers every field of the message. The key is the check that holds against a stranger on a plain bus, because an
incarnation is in every message anyone on the bus can read, while the environment of a process is
readable only by its own user (a command line is readable by all). Processes started one by one
(``dmpc coordinator``, ``dmpc zone``) have no run key and rely on the incarnation alone; the secure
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
from collections import Counter
from collections.abc import Collection

from .messages import BusMessage, MessageRejected, RejectionCounter, RunControl, encode

RUN_KEY_ENV = "DMPC_RUN_KEY"
"""The environment variable through which ``dmpc run`` hands its children the run's key (hex)."""


def new_run_key() -> str:
    return secrets.token_hex(32)


def run_key_from_env() -> str | None:
    """The run key this process was started with, or None (a process started by hand)."""
    return os.environ.get(RUN_KEY_ENV) or None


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
        self.refused += 1
        self.refused_by_kind[message.kind] += 1
        if self.refused_by_kind[message.kind] == 1 and self.counter.counts().get("unknown_sender"):  # else the counter logs this first one
            self.log.warning("%s: refused %s (further refused %s messages are only counted)", self.who, why, message.kind)
        self.counter.reject(key, MessageRejected("unknown_sender", why))
        return False
