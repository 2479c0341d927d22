"""The browsers' side of the dashboard: one bounded queue per connected page.

The feed's fold thread hands every update to :meth:`Hub.broadcast`, which never waits: each page's
queue keeps at most ``backlog`` updates and drops its oldest when a new one comes to a full queue
(counted per page and in all). A page that reads slowly, or not at all, loses updates, never holds
up the fold thread, the bus callbacks before it, or the other pages. The page notices a step
missing from the updates it got and reconnects for a fresh snapshot.

Updates are encoded once (JSON text) and shared by every page's queue. Queues are drained by the
web server's event loop (:meth:`Subscription.next`), woken through ``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import threading
from collections import deque

DEFAULT_BACKLOG = 256
"""Updates a page's queue holds before it drops the oldest: minutes of a six-room run's updates."""


class Subscription:
    """One page's queue of encoded updates."""

    def __init__(self, loop: asyncio.AbstractEventLoop, backlog: int, number: int):
        self.loop = loop
        self.backlog = backlog
        self.number = number
        self.dropped = 0
        self.delivered = 0
        self.closed = False
        self._queue: deque[str] = deque()
        self._lock = threading.Lock()
        self._ready = asyncio.Event()  # set and waited for on the loop's thread only

    def offer(self, text: str) -> bool:
        """Queue ``text`` (from any thread; never blocks); False if it pushed out the oldest."""
        with self._lock:
            kept = len(self._queue) < self.backlog
            if not kept:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(text)
        try:
            self.loop.call_soon_threadsafe(self._ready.set)
        except RuntimeError:  # the loop has closed: the server is gone, and so is the page
            pass
        return kept

    def close(self) -> None:
        """End the page's stream (the server is shutting down): :meth:`next` returns None."""
        self.closed = True
        try:
            self.loop.call_soon_threadsafe(self._ready.set)
        except RuntimeError:
            pass

    async def next(self, timeout_s: float | None = None) -> list[str] | None:
        """Every queued update, oldest first, once there is one ([] after ``timeout_s``; None once closed)."""
        if self.closed:
            return None
        try:
            await asyncio.wait_for(self._ready.wait(), timeout_s)
        except TimeoutError:
            return []
        self._ready.clear()
        if self.closed:
            return None
        with self._lock:
            batch = list(self._queue)
            self._queue.clear()
        self.delivered += len(batch)
        return batch


class Hub:
    """Every connected page's :class:`Subscription`."""

    def __init__(self, backlog: int = DEFAULT_BACKLOG):
        if backlog < 1:
            raise ValueError(f"a page's backlog must hold at least one update, not {backlog}")
        self.backlog = backlog
        self._subscriptions: set[Subscription] = set()
        self._lock = threading.Lock()
        self._numbered = 0
        self.dropped_by_gone = 0
        """Updates dropped for pages that have since disconnected."""

    def subscribe(self, loop: asyncio.AbstractEventLoop) -> Subscription:
        with self._lock:
            self._numbered += 1
            subscription = Subscription(loop, self.backlog, self._numbered)
            self._subscriptions.add(subscription)
        return subscription

    def unsubscribe(self, subscription: Subscription) -> None:
        with self._lock:
            if subscription in self._subscriptions:
                self._subscriptions.discard(subscription)
                self.dropped_by_gone += subscription.dropped

    def close(self) -> None:
        """End every page's stream: open event streams never end by themselves, and a server that
        shuts down would otherwise wait for them."""
        with self._lock:
            subscriptions = list(self._subscriptions)
        for subscription in subscriptions:
            subscription.close()

    def broadcast(self, text: str) -> None:
        """Queue ``text`` for every page (from any thread; never blocks)."""
        with self._lock:
            subscriptions = list(self._subscriptions)
        for subscription in subscriptions:
            subscription.offer(text)

    def stats(self) -> dict:
        with self._lock:
            subscriptions = sorted(self._subscriptions, key=lambda s: s.number)
            gone = self.dropped_by_gone
        return {
            "pages": len(subscriptions),
            "backlog": self.backlog,
            "dropped": gone + sum(s.dropped for s in subscriptions),
            "dropped_by_page": {s.number: s.dropped for s in subscriptions},
        }
