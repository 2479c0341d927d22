"""The dashboard's ears on a running building's bus: :class:`BusFeed`.

It joins as an observer (``dmpc.messages.roles.dashboard_role``): subscribers and liveliness
subscribers, nothing it could send with. Zenoh calls :meth:`BusFeed.on_sample` and
:meth:`BusFeed.on_liveliness` on its own threads, and each does no more than copy the sample into a
bounded backlog (dropping the oldest when full, counted) and wake the fold thread. That matters
for the run: its control messages go out with blocking congestion control (``dmpc.bus.CONTROL``),
so a subscriber whose callbacks dawdled would slow the zones' and the coordinator's puts down.
Decoding, folding into the :class:`~.view.RunView` and encoding the page's update happen on the
fold thread, and the update goes to the pages' queues, which never wait either (:mod:`.hub`).

The live detail of a step (every zone's trajectory and CCA copy) is sent at most every
``live_interval_s``: a 96-zone iteration brings 200 messages, and a page needs one picture of it,
not 200. Finished steps and events go out at once.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import zenoh

from ..messages import BusKeys, MessageRejected, RejectionCounter, safe_decode
from ..run_control import COORDINATOR_ONLY, PLANT_SIGNED, authentic
from .hub import Hub
from .view import RunView

log = logging.getLogger("dmpc.dashboard")

BUS_BACKLOG = 100_000
"""Samples waiting for the fold thread before the oldest is dropped (a 96-zone step brings about 500)."""
LIVE_INTERVAL_S = 0.5
"""The live detail goes to the pages at most this often."""


class BusFeed:
    """Folds a run's bus into ``view`` and broadcasts what changed to ``hub`` (see the module's
    docstring). Pass it where :func:`dmpc.runtime.declare_listeners` takes an inbox; ``with`` it
    (or :meth:`start` and :meth:`close`) around the declarations."""

    def __init__(
        self, keys: BusKeys, view: RunView, hub: Hub, backlog: int = BUS_BACKLOG, live_interval_s: float = LIVE_INTERVAL_S, run_key: str | None = None
    ):
        self.keys = keys
        self.run_key = run_key
        """The run's key: a coordinator's command or a plant message without its tag is a stranger's, shown as rejected, not folded."""
        self.view = view
        self.hub = hub
        self.backlog = backlog
        self.live_interval_s = live_interval_s
        self.counter = RejectionCounter(log)
        self.received = 0
        self.dropped = 0
        """Samples pushed out of a full backlog before they were folded."""
        self.fold_errors = 0
        self._pending: deque[tuple] = deque()
        self._wake = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._fold_loop, name="dashboard-fold", daemon=True)

    # -- on zenoh's threads: copy and go ---------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        self._push(("sample", str(sample.key_expr), sample.payload.to_bytes(), time.time()))

    def on_liveliness(self, sample: zenoh.Sample) -> None:
        self._push(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time()))

    def _push(self, item: tuple) -> None:
        with self._wake:
            self.received += 1
            if len(self._pending) >= self.backlog:
                self._pending.popleft()
                self.dropped += 1
            self._pending.append(item)
            self._wake.notify()

    # -- the fold thread -------------------------------------------------------------------
    def start(self) -> BusFeed:
        self._thread.start()
        return self

    def close(self) -> None:
        with self._wake:
            self._closed = True
            self._wake.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=10)

    def __enter__(self) -> BusFeed:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _fold_loop(self) -> None:
        next_live = 0.0  # time.monotonic() from which a live detail may go out again
        while True:
            with self._wake:
                while not self._pending and not self._closed:
                    if not self.view.live_changed:
                        self._wake.wait()
                        continue
                    due = next_live - time.monotonic()
                    if due <= 0 or not self._wake.wait(due):
                        break  # a live detail held back is due now
                batch = list(self._pending)
                self._pending.clear()
                closed = self._closed
            try:
                if self._fold(batch, include_live=time.monotonic() >= next_live):
                    next_live = time.monotonic() + self.live_interval_s
            except Exception:  # a bug here must not end the dashboard's only fold thread
                self.fold_errors += 1
                log.exception("dashboard: folding %d bus samples failed", len(batch))
            if closed:
                return

    def _fold(self, batch: list[tuple], include_live: bool) -> bool:
        """Fold ``batch`` and broadcast the update; whether it carried the live detail."""
        with self.view.lock:
            for item in batch:
                if item[0] == "sample":
                    _, key, payload, received = item
                    try:
                        kind = self.keys.parse(key).kind
                    except ValueError:
                        continue
                    message = safe_decode(payload, self.counter, key, expected_kind=kind)
                    if message is not None and self.run_key and (kind in COORDINATOR_ONLY or kind in PLANT_SIGNED):
                        if not authentic(self.run_key, self.keys.prefix, message):
                            why = f"{kind} from {message.sender}/{message.incarnation} without the run's key"
                            self.counter.reject(key, MessageRejected("unknown_sender", why))
                            message = None
                    if message is None:
                        self.view.rejected()
                    else:
                        self.view.absorb(message, received)
                else:
                    _, key, alive, received = item
                    try:
                        parsed = self.keys.parse(key)
                        incarnation = self.keys.incarnation_of(key)
                    except ValueError:
                        continue
                    self.view.liveliness(parsed.kind, parsed.zone_id, incarnation, alive, received)
            update = self.view.take_update(include_live)
        if update is None:
            return False
        self.hub.broadcast(update.model_dump_json())
        return update.live is not None

    def stats(self) -> dict:
        with self._wake:
            waiting = len(self._pending)
        return {
            "received": self.received,
            "dropped": self.dropped,
            "waiting": waiting,
            "rejected": self.counter.counts(),
            "fold_errors": self.fold_errors,
        }
