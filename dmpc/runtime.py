"""What every dmpc process shares: one inbox fed by Zenoh callbacks, drained by the process's own
thread. Callbacks only decode and enqueue (bad payloads are counted and dropped, never raised), so
the process logic runs single-threaded and reacts to messages as they come: no polling, no sleeps.
"""

from __future__ import annotations

import hashlib
import json
import logging
import queue
import signal
from dataclasses import dataclass
from typing import Any

import zenoh

from .messages import BusKeys, MessageRejected, PlantMeasurement, PlantStateRequest, RejectionCounter, decode, encode, safe_decode
from .scenarios.schema import Scenario

log = logging.getLogger("dmpc")


@dataclass(frozen=True)
class Liveliness:
    """A liveliness change seen on the bus: ``alive`` False when the token went away."""

    kind: str  # zone_alive, coordinator_alive, plant_alive
    zone_id: str | None
    incarnation: str
    alive: bool


class RunAborted(RuntimeError):
    """The run cannot go on (a member no fallback covers is gone, or never came): one line saying
    who and why, for the user; the run directory is still written."""


KILLED_FROM_OUTSIDE = (-signal.SIGKILL, -signal.SIGTERM, -signal.SIGINT)
"""Exit statuses of a process stopped by someone else: a lost agent, not a broken one."""


@dataclass(frozen=True)
class MemberExit:
    """A child process of ``dmpc run`` ended while the run went on (seen by the launcher)."""

    name: str  # "plant", "zone room3"
    role: str  # plant, zone
    returncode: int
    last_error: str  # the last error line of its log, or ""
    log_file: str

    @property
    def killed_from_outside(self) -> bool:
        return self.returncode in KILLED_FROM_OUTSIDE

    def describe(self) -> str:
        if self.returncode < 0:
            try:
                how = f"was killed by {signal.Signals(-self.returncode).name}"
            except ValueError:
                how = f"was killed by signal {-self.returncode}"
        else:
            how = f"exited with status {self.returncode}"
        reason = f": {self.last_error}" if self.last_error else ""
        return f"{self.name} {how}{reason} (log: {self.log_file})"


class Inbox:
    """Decoded messages and liveliness changes, in arrival order, for one consumer thread."""

    def __init__(self, keys: BusKeys, counter: RejectionCounter | None = None):
        self.keys = keys
        self.counter = counter or RejectionCounter(log)
        self._queue: queue.Queue = queue.Queue()

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            parsed = self.keys.parse(key)
        except ValueError:
            return
        message = safe_decode(sample.payload.to_bytes(), self.counter, key, expected_kind=parsed.kind)
        if message is not None:
            self._queue.put(message)

    def on_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            parsed = self.keys.parse(key)
            incarnation = self.keys.incarnation_of(key)
        except ValueError:
            return
        self._queue.put(Liveliness(parsed.kind, parsed.zone_id, incarnation, sample.kind == zenoh.SampleKind.PUT))

    def report_rejections(self, who: str) -> None:
        """One log line, at exit, with what this process rejected: ``<who> rejected payloads: {json}``."""
        log.info("%s rejected payloads: %s", who, json.dumps(self.counter.counts(), sort_keys=True))

    def put(self, item: Any) -> None:
        self._queue.put(item)

    def get(self, timeout: float | None = None) -> Any | None:
        """The next item, or None when ``timeout`` s passed without one."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None


STATE_QUERY_TIMEOUT_S = 5.0
"""How long a process asks the coordinator for the last measurement it received."""


def last_coordinator_measurement(session: zenoh.Session, keys: BusKeys, sender: str, incarnation: str,
                                 counter: RejectionCounter) -> PlantMeasurement | None:
    """The last plant measurement a running coordinator received (``coordinator/plant_state``), or
    None: no coordinator, or none received yet. A restarted plant resumes from it; a zone whose
    measurement got lost catches up with it. An unusable reply is counted in ``counter``."""
    request = PlantStateRequest(sender=sender, incarnation=incarnation, step=0, iteration=0)
    for reply in session.get(keys.coordinator_plant_state(), payload=encode(request), timeout=STATE_QUERY_TIMEOUT_S):
        if reply.ok is None:
            continue
        try:
            return decode(reply.ok.payload.to_bytes(), expected_kind="plant_measurement")
        except MessageRejected as exc:
            counter.reject(keys.coordinator_plant_state(), exc)
    return None


def scenario_hash(scenario: Scenario) -> str:
    """A short digest of everything that shapes the problems: zones refuse to join another building."""
    text = json.dumps(scenario.model_dump(mode="json"), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_prefix(scenario: Scenario, run_id: str | None) -> str:
    """The bus prefix of a run: ``dmpc/<scenario>`` or ``dmpc/<scenario>/<run id>``."""
    base = f"dmpc/{scenario.name}"
    return f"{base}/{run_id}" if run_id else base
