"""Counting rejected payloads in a process loop, and decoding that never raises for a bad payload."""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Collection
from typing import Any

from .codec import MessageRejected, decode
from .models import BusMessage

logger = logging.getLogger(__name__)


class RejectionCounter:
    """Counts rejected payloads per reason kind; logs the first of each kind, then only counts.

    Thread-safe: Zenoh runs each callback subscriber on its own thread.
    """

    def __init__(self, log: logging.Logger = logger):
        self._log = log
        self._counts: Counter[str] = Counter()
        self._lock = threading.Lock()

    def reject(self, key: str, error: MessageRejected) -> None:
        """Count ``error``, a payload received on ``key`` that was rejected."""
        with self._lock:
            self._counts[error.reason_kind] += 1
            first = self._counts[error.reason_kind] == 1
        if first:
            self._log.warning("rejected a payload on %s: %s (further %r rejections are only counted)", key, error, error.reason_kind)

    def counts(self) -> dict[str, int]:
        """Rejections so far per reason kind."""
        with self._lock:
            return dict(self._counts)


def safe_decode(
    payload: Any, counter: RejectionCounter, key: str, expected_kind: str | None = None, known_senders: Collection[str] | None = None
) -> BusMessage | None:
    """The message in ``payload``, or None after counting it in ``counter`` if it is rejected."""
    try:
        return decode(payload, expected_kind=expected_kind, known_senders=known_senders)
    except MessageRejected as error:
        counter.reject(key, error)
        return None
