"""Who a zone or the plant obeys: a ``RunControl`` only from the coordinator it follows.

Two checks, both needed: the command must come from the coordinator incarnation the process
registered with (a zone) or is driven by (the plant), and, in a run started by ``dmpc run``, carry
the HMAC of that run's key, which the launcher hands its children in the environment
(``DMPC_RUN_KEY``). The key is the check that holds against a stranger on a plain bus, because an
incarnation is in every message anyone on the bus can read, while the environment of a process is
readable only by its own user (a command line is readable by all). Processes started one by one
(``dmpc coordinator``, ``dmpc zone``) have no run key and rely on the incarnation alone; the secure
deployment's ACL (``dmpc.security``) then keeps strangers off the bus.

A command refused is counted as an ``unknown_sender`` rejection and logged with its sender, the
first time; the process goes on.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
from collections.abc import Collection

from .messages import MessageRejected, RejectionCounter, RunControl

RUN_KEY_ENV = "DMPC_RUN_KEY"
"""The environment variable through which ``dmpc run`` hands its children the run's key (hex)."""


def new_run_key() -> str:
    return secrets.token_hex(32)


def run_key_from_env() -> str | None:
    """The run key this process was started with, or None (a process started by hand)."""
    return os.environ.get(RUN_KEY_ENV) or None


def control_tag(run_key: str, prefix: str, message: RunControl) -> str:
    """The HMAC-SHA256 (hex) of what a command says, under the run's key: a stranger cannot make it."""
    text = "|".join((prefix, message.sender, message.incarnation, str(message.step), message.command, message.reason))
    return hmac.new(bytes.fromhex(run_key), text.encode(), hashlib.sha256).hexdigest()


def signed(run_key: str | None, prefix: str, message: RunControl) -> RunControl:
    """``message`` with its tag, when the run has a key."""
    return message if run_key is None else message.model_copy(update={"tag": control_tag(run_key, prefix, message)})


def authentic(run_key: str | None, prefix: str, message: RunControl) -> bool:
    """Whether ``message`` carries the tag of the run's key (always, in a run without one)."""
    return run_key is None or hmac.compare_digest(message.tag, control_tag(run_key, prefix, message))


class ControlGate:
    """Decides whether a process obeys a RunControl; counts and logs the ones it refuses."""

    def __init__(self, who: str, prefix: str, counter: RejectionCounter, log: logging.Logger, run_key: str | None = None):
        self.who, self.prefix, self.counter, self.log, self.run_key = who, prefix, counter, log, run_key
        self.refused = 0

    def obeys(self, key: str, message: RunControl, expected: Collection[str]) -> bool:
        """Whether ``message`` comes from one of the ``expected`` coordinator incarnations (and, with
        a run key, carries its tag)."""
        if message.incarnation not in expected:
            followed = ", ".join(sorted(expected)) or "none yet"
            why = f"a {message.command} from {message.sender}/{message.incarnation}, not the coordinator {self.who} follows ({followed})"
        elif not authentic(self.run_key, self.prefix, message):
            why = f"a {message.command} from {message.sender}/{message.incarnation} without this run's key"
        else:
            return True
        self.refused += 1
        if self.refused == 1 and self.counter.counts().get("unknown_sender"):  # else the counter logs this first one
            self.log.warning("%s: refused %s (further refused commands are only counted)", self.who, why)
        self.counter.reject(key, MessageRejected("unknown_sender", why))
        return False
