"""``dmpc replay``: every recorded message published again, in order, with the recorded spacing
scaled, under another prefix, so a dashboard or a debugging subscriber sees the run as it happened.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import zenoh

from ..messages import BusKeys
from .record import STRANGER, Record


@dataclass
class Republished:
    prefix: str
    messages: int
    liveliness_changes: int
    recorded_span_s: float
    elapsed_s: float


def replay_prefix(record: Record, suffix: str) -> str:
    """The default prefix of a replay: ``<recorded prefix>/replay-<suffix>``."""
    return BusKeys(f"{record.header['prefix']}/replay-{suffix}").prefix


def republish(record: Record, session: zenoh.Session, prefix: str, speed: float | None = 1.0) -> Republished:
    """Publish every recorded message again (but a stranger's, which the record keeps capped), in record order,
    under ``prefix`` instead of the recorded one; the recorded liveliness tokens appear and go away
    under it too. ``speed`` scales the recorded spacing by 1/speed; None publishes as fast as the bus
    takes them."""
    if speed is not None and not speed > 0:
        raise ValueError(f"replay speed must be positive, got {speed}")
    old = record.header["prefix"]
    new = BusKeys(prefix).prefix
    message_frames = (f for f in record.frames if "payload" in f)
    strangers = {id(f) for f, r in zip(message_frames, record.recorded_messages) if r.rejection is not None and r.rejection.reason_kind == STRANGER}
    frames = [f for f in record.frames if ("payload" in f and id(f) not in strangers) or "alive" in f]
    tokens: dict[str, zenoh.LivelinessToken] = {}
    messages = changes = 0
    origin = frames[0]["m"] if frames else 0.0
    started = time.monotonic()
    try:
        for frame in frames:
            if speed is not None:
                delay = started + (frame["m"] - origin) / speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)  # the recorded spacing, scaled
            key = new + frame["key"][len(old) :]  # the recorder records keys under its prefix only
            if "payload" in frame:
                session.put(key, frame["payload"], congestion_control=zenoh.CongestionControl.BLOCK)
                messages += 1
            elif frame["alive"] and key not in tokens:
                tokens[key] = session.liveliness().declare_token(key)
                changes += 1
            elif not frame["alive"] and key in tokens:
                tokens.pop(key).undeclare()
                changes += 1
    finally:
        for token in tokens.values():
            token.undeclare()
    span = frames[-1]["m"] - origin if frames else 0.0
    return Republished(new, messages, changes, span, time.monotonic() - started)
