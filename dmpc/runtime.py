"""What every dmpc process shares: one inbox fed by Zenoh callbacks, drained by the process's own
thread. Callbacks only decode and enqueue (bad payloads are counted and dropped, never raised), so
the process logic runs single-threaded and reacts to messages as they come: no polling, no sleeps.

Every process (zone, plant, coordinator) has the same shape::

    def main(scenario, config, ...):
        role = zone_role(keys, ...)                     # what it declares: dmpc.messages.roles
        with open_session(config) as session, ExitStack() as stack:
            declare_listeners(stack, session, role, inbox, queryables={...})
            process = stack.enter_context(ZoneAgent(...))   # its publishers
            declare_tokens(stack, session, role)        # last
            process.run()                               # wait_until(...) -> absorb(item), in a loop

and its class is an :class:`InboxLoop`: ``absorb(item)`` folds one inbox item into what it knows,
``wait_until(ready, timeout_s)`` absorbs items until ``ready()`` holds, and ``tend()`` does what
time alone makes due (a timer of the fault handling). Every declaration is owned by the stack and
undeclared, in reverse order, when it closes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import signal
import time
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any

import zenoh

from .messages import BusKeys, BusMessage, MessageRejected, PlantMeasurement, PlantStateRequest, RejectionCounter, decode, encode, safe_decode
from .errors import RunAborted  # noqa: F401  (the processes import it from here)
from .messages.roles import Role
from .scenarios.schema import Scenario

log = logging.getLogger("dmpc")


@dataclass(frozen=True)
class Liveliness:
    """A liveliness change seen on the bus: ``alive`` False when the token went away."""

    kind: str  # zone_alive, coordinator_alive, plant_alive
    zone_id: str | None
    incarnation: str
    alive: bool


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
        # SimpleQueue: its put and get are C code under one lock, where Queue's go through a Python
        # Condition; a hand-off from a Zenoh callback thread to the process's thread and back
        # measured 6 us against 21 us (benchmarks/bus_path.py measures the whole path)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            parsed = self.keys.parse(key)
        except ValueError:
            return
        message = safe_decode(sample.payload.to_bytes(), self.counter, key, expected_kind=parsed.kind)
        if message is not None:
            self._queue.put(message)

    def take(self, key: str, message: BusMessage | None, rejection: MessageRejected | None) -> None:
        """A message another subscriber of this process decoded (the coordinator's, from its recorder):
        queued, or its rejection counted; a foreign key's (neither) is dropped."""
        if message is not None:
            self._queue.put(message)
        elif rejection is not None:
            self.counter.reject(key, rejection)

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


class InboxLoop:
    """The loop every dmpc process runs: its thread blocks on the inbox and absorbs what comes.

    Subclasses set ``inbox`` and implement :meth:`absorb`; one with timers implements :meth:`tend`.
    ``finished`` set (by ``absorb`` or ``tend``) ends every wait: the process is done.
    """

    inbox: Inbox
    finished: bool = False
    _declared: ExitStack | None = None

    def own(self, declaration):
        """Keep ``declaration`` (a declared publisher, any context manager) until :meth:`close`."""
        if self._declared is None:
            self._declared = ExitStack()
        return self._declared.enter_context(declaration)

    def close(self) -> None:
        """Undeclare what :meth:`own` keeps."""
        if self._declared is not None:
            self._declared.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def absorb(self, item: Any) -> None:
        """Fold one inbox item (a decoded message, a :class:`Liveliness` change, ...) into what the
        process knows."""
        raise NotImplementedError

    def tend(self) -> float | None:
        """Do what time alone has made due (may set ``finished``); return the ``time.monotonic()``
        at which something next falls due, None for nothing. Called before every wait on the inbox."""
        return None

    def wait_until(self, ready: Callable[[], bool], timeout_s: float | None = None) -> bool:
        """Absorb inbox items until ``ready()`` holds (True), the process is finished or ``timeout_s``
        passes (False). Blocks on the inbox in between: no polling."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not ready():
            if self.finished:
                return False
            due = self.tend()
            if self.finished:
                return False
            now = time.monotonic()
            if deadline is not None and deadline - now <= 0:
                return False
            wake = min((t for t in (deadline, due) if t is not None), default=None)
            item = self.inbox.get(timeout=None if wake is None else max(wake - now, 0.0))
            if item is not None:
                self.absorb(item)
        return True


def declare_listeners(
    stack: ExitStack, session: zenoh.Session, role: Role, inbox: Inbox, queryables: Mapping[str, Callable[[zenoh.Query], None]] | None = None
) -> None:
    """Declare what ``role`` listens to, each undeclared when ``stack`` closes: its subscribers (into
    ``inbox``), its liveliness subscribers (with history, into ``inbox``) and its queryables (each
    answered by ``queryables[key]``; KeyError for a served key without a handler)."""
    for key in role.subscribes:
        stack.enter_context(session.declare_subscriber(key, inbox.on_sample))
    for pattern in role.watches:
        stack.enter_context(session.liveliness().declare_subscriber(pattern, inbox.on_liveliness, history=True))
    for key in role.serves:
        stack.enter_context(session.declare_queryable(key, (queryables or {})[key]))


def declare_tokens(stack: ExitStack, session: zenoh.Session, role: Role) -> None:
    """Declare ``role``'s liveliness tokens, withdrawn when ``stack`` closes. Call it last, so that
    whoever sees a token finds every subscriber and queryable of the process already declared."""
    for key in role.tokens:
        stack.enter_context(session.liveliness().declare_token(key))


STATE_QUERY_TIMEOUT_S = 5.0
"""How long a process asks the coordinator for the last measurement it received."""


def last_coordinator_measurement(
    session: zenoh.Session,
    keys: BusKeys,
    sender: str,
    incarnation: str,
    counter: RejectionCounter,
    accepts: Callable[[PlantMeasurement], bool] = lambda measurement: True,
) -> PlantMeasurement | None:
    """The last plant measurement a running coordinator received (``coordinator/plant_state``), or
    None: no coordinator, or none received yet. A restarted plant resumes from it (zones never ask:
    it carries the plant's true states; they ask the plant's ``plant/signals_history``). An
    unusable reply is counted in ``counter``; one ``accepts`` refuses (without the run's tag) is passed over."""
    request = PlantStateRequest(sender=sender, incarnation=incarnation, step=0, iteration=0)
    # every reply has the same key: the default consolidation would keep one of them, maybe a stranger's
    replies = session.get(keys.coordinator_plant_state(), payload=encode(request), timeout=STATE_QUERY_TIMEOUT_S, consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            measurement = decode(reply.ok.payload.to_bytes(), expected_kind="plant_measurement")
        except MessageRejected as exc:
            counter.reject(keys.coordinator_plant_state(), exc)
            continue
        if accepts(measurement):
            return measurement
    return None


def scenario_hash(scenario: Scenario) -> str:
    """A short digest of everything that shapes the problems: zones refuse to join another building."""
    text = json.dumps(scenario.model_dump(mode="json"), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_prefix(scenario: Scenario, run_id: str | None) -> str:
    """The bus prefix of a run: ``dmpc/<scenario>`` or ``dmpc/<scenario>/<run id>``."""
    base = f"dmpc/{scenario.name}"
    return f"{base}/{run_id}" if run_id else base


def peak_resident_MB() -> float:
    """This process's peak resident set so far (VmHWM of /proc/self/status), MB; 0.0 without /proc."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def process_age_s() -> float:
    """Seconds since this process started, from /proc (its start time against the uptime), so that
    the interpreter's start-up and imports count, which a clock read in ``main`` would miss; 0.0 without /proc."""
    try:
        with open("/proc/self/stat") as stat:
            started_ticks = int(stat.read().rpartition(")")[2].split()[19])  # field 22, after the command name
        with open("/proc/uptime") as uptime:
            return float(uptime.read().split()[0]) - started_ticks / os.sysconf("SC_CLK_TCK")
    except OSError:
        return 0.0
