"""The run record: every message on a run's bus, appended to ``record.msgpack`` in the run directory.

The coordinator's session subscribes to ``<prefix>/**`` (data) and to the liveliness tokens under
the same prefix (with history, so the tokens that exist when recording starts are there too): Zenoh's
storage plugins do not load in the Python wheel, so this subscriber is the recorder.

Format (version 1)
------------------
A sequence of msgpack maps written back to back, nothing between them (no length prefix, no index):
read it with ``msgpack.Unpacker`` and stop at the last whole map. Strings are msgpack str, payloads
msgpack bin. Times: ``t`` is the recording process's ``time.time()`` when the frame was received,
``m`` seconds on its monotonic clock since recording started (use ``m`` for spacing, ``t`` for dates).

1. The header, first and once::

       {"format": "dmpc-record", "version": 1, "prefix": "dmpc/six_rooms/<run id>", "run_id": str | None,
        "scenario": <the scenario, scenario.model_dump(mode="json")>, "started_at": <time.time()>,
        "steps": <MPC steps the run was asked for>, "strategy": "distributed" | "decentralized"}

   (``strategy`` is absent from records made before decentralized runs went over the bus: those
   are distributed.)

2. Then, in the order they were written (``m`` never decreases along the file), any of:

   - a bus message: ``{"t", "m", "key": str, "sender": str | None, "payload": bin}``; ``payload`` is
     the bytes exactly as sent (decode them with ``dmpc.messages.decode``), ``sender`` the envelope's
     sender when the payload decodes as the message its key carries, else None;
   - a liveliness change: ``{"t", "m", "key": str, "alive": bool}``; True when the token appeared
     (or existed when recording started), False when it went away;
   - a sync marker: ``{"t", "m", "sync": j}``, written when MPC step ``j`` ended (its plant
     measurement is recorded before the marker); the file was flushed and ``fsync``-ed right after it;
   - a resume marker: ``{"t", "m", "resumed": j, "incarnation": str}``, written by a coordinator
     restarted with ``--resume`` that continues at step ``j``. Before it come the frames of its
     predecessor (a step it left unfinished is run again: its StepStart comes again and replaces
     the unfinished one's messages) and the plant measurements of the steps the plant applied alone
     meanwhile, fetched from the plant and recorded then. ``m`` goes on from the predecessor's.

Durability: at a sync marker the file has been flushed and fsync-ed, so every frame up to it survives
even a crash of the machine. Later frames may still sit in the writer's buffer: a killed coordinator
loses at most the frames since its last sync marker, and a write cut short (a crash in the middle of
one) leaves a partial last frame, a *torn tail*, which :func:`read_record` reports and skips.
Messages and liveliness changes come through two subscribers, so their order relative to each other
is the order they were written in, not necessarily the order they arrived. Requests on the
coordinator's registration queryable are not publications and are not recorded.

Reading: ``read_record(path)`` (the file or its run directory) returns a :class:`Record` with the
header, every whole frame, the decoded messages and ``torn_tail_bytes``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import msgpack
import zenoh

from ..messages import BusKeys, BusMessage, MessageRejected, decode
from ..scenarios.schema import Scenario, scenario_from_dict

log = logging.getLogger("dmpc.record")

RECORD_FORMAT = "dmpc-record"
RECORD_VERSION = 1
RECORD_FILE = "record.msgpack"
MEASUREMENT_WAIT_S = 2.0
"""How long ``sync(step)`` waits for the step's plant measurement to reach the recorder: the
coordinator and the recorder get it through different subscribers, each on its own thread."""


class RecordError(ValueError):
    """A file that is not a readable dmpc run record (no header, another format or version)."""


def pack_frame(frame: dict) -> bytes:
    """One frame as written to the record."""
    return msgpack.packb(frame, use_bin_type=True)


class Recorder:
    """Appends every message and liveliness change under ``keys.prefix`` to ``<out_dir>/record.msgpack``.

    Zenoh calls ``on_sample`` and ``on_liveliness`` on its own threads; frames are written through
    one lock. ``sync(step)`` at every MPC step boundary makes the record durable up to there.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: BusKeys,
        scenario: Scenario,
        run_id: str | None,
        steps: int,
        out_dir: str | os.PathLike,
        measurement_wait_s: float = MEASUREMENT_WAIT_S,
        resume: bool = False,
        strategy: str = "distributed",
    ):
        self.keys = keys
        self.path = Path(out_dir) / RECORD_FILE
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.measurement_wait_s = measurement_wait_s
        self.frames_written = 0
        self.callback_errors = 0
        self.torn_bytes_dropped = 0
        self._started = time.monotonic()
        self._lock = threading.Lock()
        self._measured = threading.Condition(self._lock)
        self._measured_steps: set[int] = set()
        self._handed_on: tuple[zenoh.KeyExpr, ...] = ()  # hand_on: patterns whose messages go on to _take
        self._take: Callable[[str, BusMessage | None, MessageRejected | None], None] | None = None
        if resume:
            self._continue_record()
        else:
            self._file = open(self.path, "wb")  # a new run, a new record
            self._write(
                {
                    "format": RECORD_FORMAT,
                    "version": RECORD_VERSION,
                    "prefix": keys.prefix,
                    "run_id": run_id,
                    "scenario": scenario.model_dump(mode="json"),
                    "started_at": time.time(),
                    "steps": steps,
                    "strategy": strategy,
                }
            )
        self._subscribers = [
            session.declare_subscriber(keys.everything(), self.on_sample),
            session.liveliness().declare_subscriber(keys.everything(), self.on_liveliness, history=True),
        ]

    def _continue_record(self) -> None:
        """Append to the record of the run being resumed: a torn last frame (the predecessor died
        writing it) is cut off, and ``m`` goes on from the last frame's."""
        existing = read_record(self.path)
        if existing.header.get("prefix") != self.keys.prefix:
            raise RecordError(f"{self.path} records {existing.header.get('prefix')!r}, not {self.keys.prefix!r}")
        last = existing.frames[-1] if existing.frames else {"t": existing.header["started_at"], "m": 0.0}
        self._started -= float(last["m"]) + max(time.time() - float(last["t"]), 0.0)
        self.torn_bytes_dropped = existing.torn_tail_bytes
        with open(self.path, "r+b") as stream:
            stream.truncate(existing.size_bytes - existing.torn_tail_bytes)
        self._file = open(self.path, "ab")

    def hand_on(self, patterns: tuple[str, ...], take: Callable[[str, BusMessage | None, MessageRejected | None], None]) -> None:
        """After recording it, give every message on a key that one of ``patterns`` (key expressions)
        includes to ``take(key, message, rejection)``: the message as decoded for the record (None and
        why for a rejected payload). The coordinator takes its messages so, decoded once in its
        process, not once for it and again for the record."""
        self._take = take  # before the patterns: a callback that sees them finds it
        self._handed_on = tuple(zenoh.KeyExpr(pattern) for pattern in patterns)

    def record_message(self, key: str, payload: bytes, key_expr: zenoh.KeyExpr | None = None) -> None:
        """One message: from the subscriber, or one that reached this process otherwise (a query's
        reply, given without ``key_expr``: it is recorded, not handed on)."""
        message, rejection = decode_payload(self.keys, key, payload)
        with self._lock:
            self._write({**self._stamp(), "key": key, "sender": message.sender if message else None, "payload": payload})
            if message is not None and message.kind == "plant_measurement":
                self._measured_steps.add(message.step)
                self._measured.notify_all()
        if key_expr is not None and any(pattern.includes(key_expr) for pattern in self._handed_on):
            self._take(key, message, rejection)

    def mark_resumed(self, step: int, incarnation: str) -> None:
        with self._lock:
            self._write({**self._stamp(), "resumed": step, "incarnation": incarnation})

    def _stamp(self) -> dict:
        return {"t": time.time(), "m": time.monotonic() - self._started}

    def _write(self, frame: dict) -> None:
        """Append one frame; the caller holds the lock, or is the constructor."""
        if self._file.closed:
            return
        self._file.write(pack_frame(frame))
        self.frames_written += 1

    # -- zenoh callbacks ---------------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self.record_message(str(sample.key_expr), sample.payload.to_bytes(), sample.key_expr)
        except Exception:  # zenoh prints and swallows callback errors: count them instead
            with self._lock:
                self.callback_errors += 1

    def on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            key, alive = str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
            with self._lock:
                self._write({**self._stamp(), "key": key, "alive": alive})
        except Exception:
            with self._lock:
                self.callback_errors += 1

    # -- durability --------------------------------------------------------------------------
    def sync(self, step: int) -> None:
        """MPC step ``step`` ended: wait (briefly) until its plant measurement is recorded, write a
        sync marker, flush and fsync."""
        with self._lock:
            self._measured.wait_for(lambda: step in self._measured_steps, timeout=self.measurement_wait_s)
            self._measured_steps = {s for s in self._measured_steps if s > step}
            self._write({**self._stamp(), "sync": step})
            if self._file.closed:
                return
            self._file.flush()
            os.fsync(self._file.fileno())

    def flush(self) -> None:
        """Every frame so far on disk (flushed and fsync-ed)."""
        with self._lock:
            if not self._file.closed:
                self._file.flush()
                os.fsync(self._file.fileno())

    def close(self) -> None:
        """Stop recording; the file is flushed, synced and closed."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []
        with self._lock:
            if self._file.closed:
                return
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
        if self.callback_errors:
            log.warning("%s: %d samples could not be recorded", self.path, self.callback_errors)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def decode_payload(keys: BusKeys, key: str, payload: bytes) -> tuple[BusMessage | None, MessageRejected | None]:
    """The message ``payload`` carries on ``key`` and None, or None and why it was rejected; (None,
    None) for a key outside the bus contract."""
    try:
        kind = keys.parse(key).kind
    except ValueError:
        return None, None
    try:
        return decode(payload, expected_kind=kind), None
    except MessageRejected as rejection:
        return None, rejection


# -- reading -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class RecordedMessage:
    """One recorded bus message and what it decodes to."""

    t: float
    m: float
    key: str
    payload: bytes
    kind: str | None
    """The kind its key carries; None for a key outside the bus contract (e.g. a replay's sub-prefix)."""
    message: BusMessage | None
    """The decoded message; None when the key is foreign or the payload was rejected."""
    rejection: MessageRejected | None


@dataclass(frozen=True)
class LivelinessChange:
    """A recorded liveliness token that appeared (``alive``) or went, its key read."""

    t: float
    key: str
    kind: str
    zone_id: str | None
    incarnation: str
    alive: bool


@dataclass
class Record:
    """A run record read back: its header, every whole frame after it, and what a torn tail cut off."""

    path: Path
    header: dict
    frames: list[dict] = field(default_factory=list)
    torn_tail_bytes: int = 0
    """Bytes after the last whole frame (a partial frame left by a killed process); 0 when none."""
    size_bytes: int = 0

    @property
    def keys(self) -> BusKeys:
        return BusKeys(self.header["prefix"])

    @property
    def planned_steps(self) -> int:
        return int(self.header["steps"])

    @property
    def strategy(self) -> str:
        """The strategy the run's zones solved ('distributed' in records made before the header said)."""
        return str(self.header.get("strategy", "distributed"))

    def scenario(self) -> Scenario:
        """The recorded scenario, validated again."""
        return scenario_from_dict(self.header["scenario"], source=f"{self.path} (recorded scenario)", source_dir=str(self.path.parent))

    @cached_property
    def recorded_messages(self) -> list[RecordedMessage]:
        """Every message frame, decoded, in record order."""
        keys = self.keys
        out = []
        for frame in self.frames:
            if "payload" not in frame:
                continue
            try:
                kind = keys.parse(frame["key"]).kind
            except ValueError:
                out.append(RecordedMessage(frame["t"], frame["m"], frame["key"], frame["payload"], None, None, None))
                continue
            try:
                message, rejection = decode(frame["payload"], expected_kind=kind), None
            except MessageRejected as exc:
                message, rejection = None, exc
            out.append(RecordedMessage(frame["t"], frame["m"], frame["key"], frame["payload"], kind, message, rejection))
        return out

    def timeline(self):
        """Every frame in record order, read: a :class:`LivelinessChange` for a token (one whose key
        does not parse is left out), the :class:`RecordedMessage` of a message frame, and any other
        frame (a resume marker) as the dict it is."""
        keys = self.keys
        messages = iter(self.recorded_messages)  # the message frames, decoded, in frame order
        for frame in self.frames:
            if "alive" in frame:
                try:
                    parsed = keys.parse(frame["key"])
                    incarnation = keys.incarnation_of(frame["key"])
                except ValueError:
                    continue
                yield LivelinessChange(frame["t"], frame["key"], parsed.kind, parsed.zone_id, incarnation, bool(frame["alive"]))
            elif "payload" in frame:
                yield next(messages)
            else:
                yield frame

    def messages(self) -> list[BusMessage]:
        """Every message that decodes, in record order."""
        return [r.message for r in self.recorded_messages if r.message is not None]

    def liveliness_frames(self) -> list[dict]:
        return [f for f in self.frames if "alive" in f]

    @property
    def sync_steps(self) -> list[int]:
        return [f["sync"] for f in self.frames if "sync" in f]

    @property
    def last_sync(self) -> int | None:
        synced = self.sync_steps
        return synced[-1] if synced else None

    @property
    def complete_steps(self) -> int:
        """Steps 0, 1, ... whose plant measurement is in the record, counted up to the first missing one."""
        measured = {m.step for m in self.messages() if m.kind == "plant_measurement"}
        steps = 0
        while steps in measured:
            steps += 1
        return steps


def record_path(path: str | os.PathLike) -> Path:
    """The record file itself, given the file or the run directory that holds it."""
    path = Path(path)
    return path / RECORD_FILE if path.is_dir() else path


def read_record(path: str | os.PathLike) -> Record:
    """Read a record (the file or its run directory) up to its last whole frame.

    A partial last frame is not an error: its length is ``torn_tail_bytes``. Bytes that are not
    msgpack maps end the record there the same way. A file without a whole dmpc-record header
    raises RecordError.
    """
    path = record_path(path)
    try:
        size = path.stat().st_size
        stream = open(path, "rb")
    except OSError as exc:
        raise RecordError(f"cannot read the run record {path}: {exc.strerror or exc}") from None
    frames: list[dict] = []
    whole_bytes = 0
    with stream:
        unpacker = msgpack.Unpacker(stream, raw=False, strict_map_key=False)
        while True:
            try:
                frame = unpacker.unpack()
            except msgpack.OutOfData:
                break
            except Exception:  # msgpack raises several types for bytes that are not msgpack
                break
            if not isinstance(frame, dict):
                break
            frames.append(frame)
            whole_bytes = unpacker.tell()
    if not frames:
        raise RecordError(f"{path}: no whole header frame ({size} bytes); not a dmpc run record or cut before its header")
    header = frames.pop(0)
    if header.get("format") != RECORD_FORMAT:
        raise RecordError(f"{path}: not a dmpc run record (format {header.get('format')!r})")
    if header.get("version") != RECORD_VERSION:
        raise RecordError(f"{path}: record version {header.get('version')!r}; this dmpc reads version {RECORD_VERSION}")
    return Record(path=path, header=header, frames=frames, torn_tail_bytes=size - whole_bytes, size_bytes=size)
