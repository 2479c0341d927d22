"""The run record: every message on a run's bus, appended to ``record.msgpack`` in the run directory.

The coordinator's session subscribes to ``<prefix>/**`` (data) and to the liveliness tokens under
the same prefix (with history, so the tokens that exist when recording starts are there too): Zenoh's
storage plugins do not load in the Python wheel, so this subscriber is the recorder.

Format (version 2)
------------------
A sequence of frames written back to back. Each frame is ``FRAME_MAGIC`` (4 bytes), then the length
of its body and the CRC-32 of its body (two little-endian uint32), then the body: one msgpack map.
The checksum is what tells damage from data: a reader checks every frame, and after one that does
not check it looks for the next ``FRAME_MAGIC`` whose frame does (it *resynchronises*), so the frames
after a damaged region are still read. Strings are msgpack str, payloads msgpack bin. Times: ``t`` is
the recording process's ``time.time()`` when the frame was received, ``m`` seconds on its monotonic
clock since recording started (use ``m`` for spacing, ``t`` for dates). Version 1 records (the same
maps with no framing) are still read; they have no checksum, so there a frame that does not parse is
the only damage found, and resynchronisation looks for the next map that reads as a frame.

1. The header, first and once::

       {"format": "dmpc-record", "version": 2, "prefix": "dmpc/six_rooms/<run id>", "run_id": str | None,
        "scenario": <the scenario, scenario.model_dump(mode="json")>, "started_at": <time.time()>,
        "steps": <MPC steps the run was asked for>, "strategy": "distributed" | "decentralized"}

   (``strategy`` is absent from records made before decentralized runs went over the bus: those
   are distributed.)

2. Then, in the order they were written (``m`` never decreases along the file), any of:

   - a bus message: ``{"t", "m", "key": str, "sender": str | None, "payload": bin}``; ``payload`` is
     the bytes exactly as sent (decode them with ``dmpc.messages.decode``), ``sender`` the envelope's
     sender when the payload decodes as the message its key carries, else None;
   - a rejected payload (or one on a key outside the contract) larger than ``REJECTED_KEEP_BYTES``:
     the same map with only its first ``REJECTED_KEEP_BYTES`` bytes in ``payload`` and
     ``"size": <bytes sent>, "sha256": <hex digest>, "reason": <the rejection's reason kind>``, so
     that a stranger's payload costs the record a bounded number of bytes, whatever its size;
   - a stranger's message, well-formed but from an incarnation that is not a member of the run (see
     the member frame below; with the run's key, a coordinator-only message, a plant measurement or
     plant signals without its tag, also one fetched from the plant's history): the
     capped frame above whatever its size, with ``"reason": "unknown_sender"`` and the
     ``"incarnation"`` it claims next to its ``sender``; it counts against the same
     ``REJECTED_FRAMES_PER_STEP``, so a flood of well-formed messages costs what a flood of garbage does;
   - a member: ``{"t", "m", "member": <sender: "coordinator" or a zone id>, "incarnation": str}``,
     written when the coordinator starts and when it accepts a zone's registration, before any
     message of it. The plant is a member from its liveliness token on. A record with member frames
     is read with only the members' messages (:attr:`Record.members`); one made before them has its
     zone messages from incarnations whose token it never saw taken as a stranger's;
   - a rejection count: ``{"t", "m", "rejected": {reason kind: count}, "bytes": <their size>}``,
     written before a sync marker for the rejected payloads of the step beyond the first
     ``REJECTED_FRAMES_PER_STEP``, which are counted, not recorded: a flood costs one frame a step;
   - a liveliness change: ``{"t", "m", "key": str, "alive": bool}``; True when the token appeared
     (or existed when recording started), False when it went away;
   - a sync marker: ``{"t", "m", "sync": j}``, written when MPC step ``j`` ended (its plant
     measurement is recorded before the marker); the file was flushed and ``fsync``-ed right after it;
   - a resume marker: ``{"t", "m", "resumed": j, "incarnation": str}``, written by a coordinator
     restarted with ``--resume`` that continues at step ``j``. Before it come the frames of its
     predecessor (a step it left unfinished is run again: its StepStart comes again and replaces
     the unfinished one's messages) and the plant measurements of the steps the plant applied alone
     meanwhile, fetched from the plant and recorded then. ``m`` goes on from the predecessor's.

Segments: a long run's record is a sequence of files in the run directory, ``record.msgpack``
(segment 0, with the header) then ``record-0001.msgpack``, ``record-0002.msgpack``, ... Each later
segment opens with a segment frame ``{"t", "m", "segment": n, "prefix": str}`` (which the reader
checks and drops: a segment of another run is refused) and holds whole frames only. A segment ends
at the sync marker of a simulated day's last step (``segment_steps``), or of a step that took it past
``SEGMENT_BYTES``; then the next segment is opened and the closed one is compressed in the
background to ``<name>.gz``: gzip, one member per ``GZIP_MEMBER_BYTES`` or so of whole frames, so
damage there costs one member, not the rest of the segment (readable with ``gzip -dc``; the members'
concatenation is the segment's bytes). The segment being written is never compressed, nor is the
last one when the run ends.

Durability: at a sync marker the file has been flushed and fsync-ed, so every frame up to it survives
even a crash of the machine. Later frames may still sit in the writer's buffer: a killed coordinator
loses at most the frames since its last sync marker, and a write cut short (a crash in the middle of
one) leaves a partial last frame, a *torn tail*, which :func:`read_record` reports and skips. Any
other bytes that do not check (flipped bytes, a frame cut short in the middle of the file, garbage at
the end) are *damage*: :attr:`Record.damage` lists each region skipped, where and how large.
Messages and liveliness changes come through two subscribers, so their order relative to each other
is the order they were written in, not necessarily the order they arrived. Requests on the
coordinator's registration queryable are not publications and are not recorded.

Reading: ``read_record(path)`` (the file or its run directory) returns a :class:`Record` with the
header, every whole frame, the decoded messages, ``torn_tail_bytes`` and ``damage``.
"""

from __future__ import annotations

import errno
import gzip
import hashlib
import io
import logging
import os
import re
import struct
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import msgpack
import zenoh

from ..messages import COORDINATOR_SENDER, PLANT_SENDER, BusKeys, BusMessage, MessageRejected, decode
from ..messages.keys import ParsedKey
from ..run_control import COORDINATOR_ONLY, PLANT_SIGNED, authentic
from ..output.rundir import RunDirectoryUnwritable
from ..scenarios.schema import Scenario, scenario_from_dict

log = logging.getLogger("dmpc.record")

RECORD_FORMAT = "dmpc-record"
RECORD_VERSION = 2
VERSIONS_READ = (1, 2)
FRAME_MAGIC = b"\xf0dmR"
"""The 4 bytes that open every frame of a version 2 record (where a reader resynchronises)."""
_FRAME_HEAD = struct.Struct("<4sII")  # magic, body length in bytes, CRC-32 of the body
RECORD_FILE = "record.msgpack"
COMPRESSED_SUFFIX = ".gz"
SEGMENT_BYTES = 64 << 20
"""A segment also ends at the end of a step that took it past this many bytes."""
GZIP_MEMBER_BYTES = 1 << 20
"""A compressed segment holds one gzip member per this many bytes of whole frames (the last one less)."""
_SEGMENT_NAME = re.compile(r"record-(\d{4,})\.msgpack(\.gz)?")


def segment_name(index: int) -> str:
    """The file of segment ``index`` (0 holds the header), before it is compressed."""
    return RECORD_FILE if index == 0 else f"record-{index:04d}.msgpack"


RESERVE_FILE = "record.reserve"
RESERVE_MIN_BYTES = 1 << 20
"""The least disk space the recorder holds in reserve (``RESERVE_FILE``): released when a write of
the record fails for a full disk, so that the frame that failed, those after it until the run has
stopped (the measurement of a step the plant already applied) and the last sync marker still fit."""
RESERVE_STEPS = 2
"""The reserve also holds this many times the largest step's frames so far (it grows at a step's end)."""
FOREIGN = "foreign_key"
"""The reason a capped frame or a count gives for a payload on a key outside the bus contract."""
MEASUREMENT_WAIT_S = 2.0
"""How long ``sync(step)`` waits for the step's plant measurement to reach the recorder: the
coordinator and the recorder get it through different subscribers, each on its own thread."""


REJECTED_KEEP_BYTES = 256
"""The bytes of a rejected payload the record keeps (with its size and digest)."""
REJECTED_FRAMES_PER_STEP = 50
"""Rejected payloads recorded per step; beyond, they are counted in one frame at the step's end."""
STRANGER = "unknown_sender"
"""The reason a capped frame gives for a well-formed message from a sender that is not a member of the run."""


def expected_sender(parsed: ParsedKey) -> str:
    """Who may send on a key: its zone (``zone/<id>/...``), the coordinator or the plant (``plant/forecast/<id>`` too)."""
    if parsed.kind.startswith("zone_"):
        return parsed.zone_id
    return COORDINATOR_SENDER if parsed.kind in COORDINATOR_ONLY else PLANT_SENDER


class RecordError(ValueError):
    """A file that is not a readable dmpc run record (no header, another format or version)."""


def pack_frame(frame: dict, version: int = RECORD_VERSION) -> bytes:
    """One frame as written to a record of ``version``: its msgpack map, framed and checksummed in
    version 2."""
    body = msgpack.packb(frame, use_bin_type=True)
    if version == 1:
        return body
    return _FRAME_HEAD.pack(FRAME_MAGIC, len(body), zlib.crc32(body)) + body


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
        run_key: str | None = None,
        segment_steps: int | None = None,
        segment_bytes: int = SEGMENT_BYTES,
    ):
        self.keys = keys
        self.steps = steps
        self.segment_steps = segment_steps
        """A segment ends after every this many steps (the coordinator: a simulated day's); None: by size only."""
        self.segment_bytes = segment_bytes
        self._compressing: threading.Thread | None = None  # the closed segment being compressed
        self.segments_compressed = 0
        self.run_key = run_key  # the run's key: a coordinator-only message or a plant measurement without its tag is a stranger's
        self.members: set[tuple[str, str]] = set()  # (sender, incarnation) whose messages are recorded whole
        self.path = Path(out_dir) / RECORD_FILE
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._segment, self._segment_path = 0, self.path  # the segment being written
        self.measurement_wait_s = measurement_wait_s
        self.frames_written = 0
        self.callback_errors = 0
        self.torn_bytes_dropped = 0
        self._started = time.monotonic()
        self._lock = threading.Lock()
        self._measured = threading.Condition(self._lock)
        self._measured_steps: set[int] = set()
        # step -> the plant incarnations whose measurement of it is recorded; never pruned: a measurement
        # fetched later is recorded only if none came live, and each once
        self._recorded_measurements: dict[int, set[str]] = {}
        self._rejected_frames = 0  # rejected payloads recorded since the last sync marker
        self._rejected_uncounted: dict[str, int] = {}  # reason -> count beyond REJECTED_FRAMES_PER_STEP, since the last sync
        self._rejected_uncounted_bytes = 0
        self.failed: RunDirectoryUnwritable | None = None
        """The first write of the record that failed (a full disk): recording stopped there, the file
        is readable up to it, and messages still go on to the coordinator (:meth:`hand_on`)."""
        self.synced_step: int | None = None  # the last step made durable
        self.on_failure: Callable[[RunDirectoryUnwritable], None] | None = None
        """Told of that failure once, on the thread that met it (the coordinator stops the run)."""
        self._handed_on: tuple[zenoh.KeyExpr, ...] = ()  # hand_on: patterns whose messages go on to _take
        self._take: Callable[[str, BusMessage | None, MessageRejected | None], None] | None = None
        self._version = RECORD_VERSION
        self.reserve_path = self.path.parent / RESERVE_FILE
        self.reserve_used = False
        """A full disk met the record, and its reserve was given up so the record could go on."""
        self._reserve_bytes = 0
        self._step_began_at = 0  # the record's size at the last sync marker
        if resume:
            self._continue_record()
        else:
            for stale in record_segments(self.path, strict=False)[1:] + [self.path.with_name(RECORD_FILE + COMPRESSED_SUFFIX)]:
                stale.unlink(missing_ok=True)  # a new run, a new record: an earlier one's segments go
            self._file = open(self.path, "wb")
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
            self._durable()
        if self.failed is None:
            self._hold_reserve(RESERVE_MIN_BYTES)
            self._step_began_at = self._file.tell()
        if self.failed is not None:  # a run directory that cannot take the header or the reserve: stop before anything starts
            raise self.failed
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
        self._version = existing.version  # a version 1 record goes on in version 1: one framing per file
        last = existing.segments[-1]
        if existing.damage:  # the resume says what it skipped, in one line (coordinator.resume)
            log.debug("%s: %s; the record goes on after its last whole frame", self.path, existing.damage_summary())
        self._segment = _segment_index(last)
        if last.name.endswith(COMPRESSED_SUFFIX):  # its last segment was closed: the record goes on in a new one
            self._open_segment(self._segment + 1)
        else:
            self.torn_bytes_dropped = last.stat().st_size - existing.end_of_last_frame
            with open(last, "r+b") as stream:
                stream.truncate(existing.end_of_last_frame)
            self._segment_path = last
            self._file = open(last, "ab")
        if existing.members is not None:
            self.members = set(existing.members)
        else:  # a record from before member frames: its senders become members, or the frames below would disown them
            keys = existing.keys
            for sender, incarnation in sorted({(expected_sender(keys.parse(r.key)), r.message.incarnation) for r in existing.recorded_messages if r.message}):
                self.admit(sender, incarnation)

    def hand_on(self, patterns: tuple[str, ...], take: Callable[[str, BusMessage | None, MessageRejected | None], None]) -> None:
        """After recording it, give every message on a key that one of ``patterns`` (key expressions)
        includes to ``take(key, message, rejection)``: the message as decoded for the record (None and
        why for a rejected payload). The coordinator takes its messages so, decoded once in its
        process, not once for it and again for the record."""
        self._take = take  # before the patterns: a callback that sees them finds it
        self._handed_on = tuple(zenoh.KeyExpr(pattern) for pattern in patterns)

    def admit(self, sender: str, incarnation: str) -> None:
        """``sender``'s ``incarnation`` takes part in the run (the coordinator, a zone it accepted):
        its messages are recorded whole from now on, and the record says so."""
        with self._lock:
            if (sender, incarnation) not in self.members:
                self.members.add((sender, incarnation))
                self._write({**self._stamp(), "member": sender, "incarnation": incarnation})

    def stranger(self, key: str, message: BusMessage) -> MessageRejected | None:
        """Why a well-formed ``message`` on ``key`` is a stranger's (None: a member's)."""
        sender = expected_sender(self.keys.parse(key))
        if message.sender != sender or (sender, message.incarnation) not in self.members:
            return MessageRejected(STRANGER, f"{message.kind} from {message.sender}/{message.incarnation}, not a member of the run")
        if (message.kind in COORDINATOR_ONLY or message.kind in PLANT_SIGNED) and not authentic(self.run_key, self.keys.prefix, message):
            return MessageRejected(STRANGER, f"{message.kind} from {message.sender}/{message.incarnation} without the run's key")
        return None

    def record_message(self, key: str, payload: bytes, key_expr: zenoh.KeyExpr | None = None) -> None:
        """One message: from the subscriber, or one that reached this process otherwise (a query's
        reply, given without ``key_expr``: it is recorded, not handed on). A stranger's well-formed
        message is recorded capped and handed on as a rejection."""
        message, rejection = decode_payload(self.keys, key, payload)
        with self._lock:
            if message is not None and (rejection := self.stranger(key, message)) is not None:
                self._write_unaccepted(key, payload, rejection, message)
                message = None
            elif message is None:
                self._write_unaccepted(key, payload, rejection)
            elif message.kind == "plant_measurement" and message.incarnation in self._recorded_measurements.get(message.step, ()):
                pass  # the same step's measurement twice, from the subscription and a history reply (a plant come back): one frame
            else:
                self._write({**self._stamp(), "key": key, "sender": message.sender, "payload": payload})
                if message.kind == "plant_measurement":
                    self._recorded_measurements.setdefault(message.step, set()).add(message.incarnation)
            if message is not None and message.kind == "plant_measurement":
                self._measured_steps.add(message.step)
                self._measured.notify_all()
        if key_expr is not None and any(pattern.includes(key_expr) for pattern in self._handed_on):
            self._take(key, message, rejection)

    def record_missing_measurement(self, key: str, payload: bytes, step: int) -> bool:
        """A plant measurement fetched from the plant's history: recorded unless step ``step``'s came
        through the subscription meanwhile (the plant steps on while a coordinator resumes); whether it was."""
        with self._lock:
            if step in self._recorded_measurements:
                return False
        self.record_message(key, payload)
        return True

    def _write_unaccepted(self, key: str, payload: bytes, rejection: MessageRejected | None, stranger: BusMessage | None = None) -> None:
        """A rejected payload, one on a foreign key or a ``stranger``'s message: at most
        REJECTED_KEEP_BYTES of it (a stranger's always with its size, digest and who it claims to
        be), and beyond REJECTED_FRAMES_PER_STEP in a step only a count. The caller holds the lock."""
        if self._rejected_frames >= REJECTED_FRAMES_PER_STEP:
            reason = rejection.reason_kind if rejection is not None else FOREIGN
            self._rejected_uncounted[reason] = self._rejected_uncounted.get(reason, 0) + 1
            self._rejected_uncounted_bytes += len(payload)
            return
        self._rejected_frames += 1
        frame = {**self._stamp(), "key": key, "sender": None, "payload": payload}
        if stranger is not None:
            frame["sender"], frame["incarnation"] = stranger.sender, stranger.incarnation
        if len(payload) > REJECTED_KEEP_BYTES or stranger is not None:
            frame |= {
                "payload": payload[:REJECTED_KEEP_BYTES],
                "size": len(payload),
                "sha256": hashlib.sha256(payload).hexdigest(),
                "reason": rejection.reason_kind if rejection is not None else FOREIGN,
            }
        self._write(frame)

    def _write_rejection_count(self) -> None:
        """The rejected payloads counted, not recorded, since the last sync marker; the caller holds the lock."""
        if self._rejected_uncounted:
            self._write({**self._stamp(), "rejected": dict(self._rejected_uncounted), "bytes": self._rejected_uncounted_bytes})
        self._rejected_frames, self._rejected_uncounted, self._rejected_uncounted_bytes = 0, {}, 0

    def mark_resumed(self, step: int, incarnation: str) -> None:
        with self._lock:
            self._write({**self._stamp(), "resumed": step, "incarnation": incarnation})

    def _stamp(self) -> dict:
        return {"t": time.time(), "m": time.monotonic() - self._started}

    def _write(self, frame: dict) -> None:
        """Append one frame; the caller holds the lock, or is the constructor."""
        if self._file.closed:
            return
        data = pack_frame(frame, self._version)
        try:
            self._file.write(data)
        except OSError as exc:
            if not self._use_reserve(exc):
                self._fail(exc)
                return
            try:  # what the buffer held went out first; the buffered file keeps the frames' order
                self._file.write(data)
            except OSError as again:
                self._fail(again)
                return
            self._went_on_in_reserve(exc)
        self.frames_written += 1

    def _durable(self) -> None:
        """Flush and fsync; the caller holds the lock."""
        if self._file.closed:
            return
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:
            if not self._use_reserve(exc):
                self._fail(exc)
                return
            try:
                self._file.flush()
                os.fsync(self._file.fileno())
            except OSError as again:
                self._fail(again)
                return
            self._went_on_in_reserve(exc)

    def _hold_reserve(self, size: int) -> None:
        """Hold at least ``size`` bytes of disk in ``RESERVE_FILE`` (allocated, not a sparse file); a
        disk that cannot give them fails the record now, before the run depends on it."""
        if self.reserve_used or size <= self._reserve_bytes:
            return
        try:
            fd = os.open(self.reserve_path, os.O_WRONLY | os.O_CREAT, 0o644)
            try:
                os.posix_fallocate(fd, 0, size)
            finally:
                os.close(fd)
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                self.failed = RunDirectoryUnwritable(self.reserve_path, exc, f"; {size} bytes held in reserve for the record ({self.path})")
            else:  # a file system that cannot allocate ahead: the record goes without a reserve
                log.info("%s: no reserve for the record (%s)", self.reserve_path, exc.strerror or exc)
                self.reserve_used = True
            return
        self._reserve_bytes = size

    def _use_reserve(self, exc: OSError) -> bool:
        """A write of the record met a full disk: give up the reserve so that the write can be tried
        again. False when there was no reserve left."""
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT) or self.reserve_used or not self._reserve_bytes:
            return False
        self.reserve_used = True
        try:
            self.reserve_path.unlink()
        except OSError:
            return False
        return True

    def _went_on_in_reserve(self, exc: OSError) -> None:
        """The write that met a full disk went through in the reserve's space: the record goes on
        until the run has stopped, and ``on_failure`` is told (the run stops: the disk is full)."""
        held = f"steps 0-{self.synced_step}" if self.synced_step is not None else "no whole step"
        self.failed = RunDirectoryUnwritable(
            self._segment_path, exc, f"; the record went on in its reserve until the run stopped (it held {held} then; dmpc inspect {self.path.parent})"
        )
        log.warning("%s: %s; the record goes on in the %d bytes it held in reserve", self.path, exc.strerror or exc, self._reserve_bytes)
        if self.on_failure is not None:
            self.on_failure(self.failed)

    def _release_reserve(self) -> None:
        """The record is closed: the reserve goes (a full disk has already taken it)."""
        if not self.reserve_used and self._reserve_bytes:
            try:
                self.reserve_path.unlink()
            except OSError:
                pass
            self._reserve_bytes = 0

    def _fail(self, exc: OSError) -> None:
        """A write failed: stop recording (the file keeps what reached it) and tell ``on_failure``."""
        told = self.failed is not None  # the reserve was given up at the first failure, and on_failure told then
        held = f"steps 0-{self.synced_step}" if self.synced_step is not None else "no whole step"
        if not told:
            self.failed = RunDirectoryUnwritable(self._segment_path, exc, f"; the record is readable and holds {held} (dmpc inspect {self.path.parent})")
        try:
            self._file.close()
        except OSError:  # its buffer cannot be written either
            pass
        self._release_reserve()
        if self.on_failure is not None and not told:
            self.on_failure(self.failed)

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
            plant = _plant_incarnation(self.keys, key)
            with self._lock:
                self._write({**self._stamp(), "key": key, "alive": alive})
                if plant is not None and alive:  # the plant registers with nobody: its token makes it a member
                    self.members.add((PLANT_SENDER, plant))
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
            self._write_rejection_count()
            self._write({**self._stamp(), "sync": step})
            self._durable()
            if not self._file.closed:
                self.synced_step = step
                if self.failed is None:  # a step's end: the reserve covers the largest step so far
                    size = self._file.tell()
                    self._hold_reserve(max(RESERVE_MIN_BYTES, RESERVE_STEPS * (size - self._step_began_at)))
                    self._step_began_at = size
                    if step + 1 < self.steps and (size >= self.segment_bytes or (self.segment_steps and (step + 1) % self.segment_steps == 0)):
                        self._next_segment()
        if self.failed is not None:
            raise self.failed

    def _open_segment(self, index: int) -> None:
        """Open segment ``index`` and write its segment frame; the caller holds the lock."""
        self._segment, self._segment_path = index, self.path.with_name(segment_name(index))
        try:
            self._file = open(self._segment_path, "wb")
        except OSError as exc:
            self._file = open(os.devnull, "wb")  # closed by _fail, so nothing more is written
            self._fail(exc)
            return
        self._write({**self._stamp(), "segment": index, "prefix": self.keys.prefix})
        self._durable()

    def _next_segment(self) -> None:
        """End the segment at a sync marker (durable already), go on in the next and compress the
        ended one in the background; the caller holds the lock."""
        ended = self._segment_path
        self._file.close()
        self._open_segment(self._segment + 1)
        if not self._file.closed:
            self._step_began_at = self._file.tell()
        if self._compressing is not None:  # the one before: a day of steps ago, done long since
            self._compressing.join()
        self._compressing = threading.Thread(target=self._compress, args=(ended,), name="record-compress", daemon=True)
        self._compressing.start()

    def _compress(self, segment: Path) -> None:
        if compress_segment(segment) is not None:
            self.segments_compressed += 1

    def flush(self) -> None:
        """Every frame so far on disk (flushed and fsync-ed)."""
        with self._lock:
            self._durable()

    def close(self) -> None:
        """Stop recording; the file is flushed, synced and closed (a segment being compressed is finished first)."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []
        if self._compressing is not None:
            self._compressing.join()
            self._compressing = None
        with self._lock:
            if self._file.closed:
                self._release_reserve()
                return
            self._write_rejection_count()
            self._durable()
            if not self._file.closed:
                self._file.close()
            self._release_reserve()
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


def _plant_incarnation(keys: BusKeys, key: str) -> str | None:
    """The incarnation of a plant's liveliness token on ``key``; None for any other key."""
    try:
        return keys.incarnation_of(key) if keys.parse(key).kind == "plant_alive" else None
    except ValueError:
        return None


def compress_segment(segment: Path) -> Path | None:
    """Compress an ended segment to ``<segment>.gz`` (written aside, fsync-ed, renamed), then remove
    it; the compressed file, or None when it could not be written (the segment stays as it is)."""
    target = segment.with_name(segment.name + COMPRESSED_SUFFIX)
    partial = target.with_name(target.name + ".partial")
    try:
        data = segment.read_bytes()
        with open(partial, "wb") as out:
            for start, end in _member_spans(data):
                out.write(gzip.compress(data[start:end], compresslevel=6, mtime=0))
            out.flush()
            os.fsync(out.fileno())
        os.replace(partial, target)
        _fsync_directory(segment.parent)
        segment.unlink()
    except OSError as exc:
        partial.unlink(missing_ok=True)
        log.warning("%s: not compressed (%s); the segment stays as it is", segment, exc.strerror or exc)
        return None
    return target


def _member_spans(data: bytes) -> list[tuple[int, int]]:
    """Byte spans of ``data`` (whole version 2 frames) of about GZIP_MEMBER_BYTES each, cut between frames."""
    spans, start, offset = [], 0, 0
    while offset + _FRAME_HEAD.size <= len(data) and data[offset : offset + 4] == FRAME_MAGIC:
        offset += _FRAME_HEAD.size + _FRAME_HEAD.unpack_from(data, offset)[1]
        if offset - start >= GZIP_MEMBER_BYTES:
            spans.append((start, min(offset, len(data))))
            start = offset
    if start < len(data):
        spans.append((start, len(data)))  # the rest, whatever it is, in one member
    return spans


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _segment_index(segment: Path) -> int:
    match = _SEGMENT_NAME.fullmatch(segment.name)
    return int(match.group(1)) if match else 0


def record_segments(first: Path, strict: bool = True) -> list[Path]:
    """The files of the record whose segment 0 is ``first`` (``record.msgpack``, or its ``.gz``),
    in order. A file of another name is a record of one file. ``strict``: segment 0 must exist."""
    directory = first.parent
    if first.name not in (RECORD_FILE, RECORD_FILE + COMPRESSED_SUFFIX):
        return [first]
    segments = [first]
    if not first.exists():
        compressed = directory / (RECORD_FILE + COMPRESSED_SUFFIX)
        segments = [compressed] if compressed.exists() or strict else [first]
    later: dict[int, Path] = {}
    try:
        names = [p.name for p in directory.iterdir()]
    except OSError:
        names = []
    for name in names:
        match = _SEGMENT_NAME.fullmatch(name)
        if match and (int(match.group(1)) not in later or not match.group(2)):  # both: the compression did not finish removing it
            later[int(match.group(1))] = directory / name
    return segments + [later[index] for index in sorted(later)]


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


@dataclass(frozen=True)
class DamagedRegion:
    """Bytes of a record that are no frame (or a frame whose checksum fails), skipped by the reader."""

    offset: int
    length: int
    frame_starts: int
    """Frame openings (``FRAME_MAGIC``) inside it: frames lost there, at least (0 in a version 1 record)."""
    after_sync: int | None
    """The step of the last sync marker before it (None: before the first)."""
    before_sync: int | None
    """The step of the first sync marker after it (None: none after it)."""
    segment: str = ""
    """The file it is in, in a record of several segments or a compressed one ("" in a record of one plain file)."""
    compressed: bool = False
    """``offset`` and ``length`` count compressed bytes: a gzip member that did not decompress."""
    unreadable: str = ""
    """Why the segment could not be read at all (its whole content is lost to the reader)."""

    def describe(self) -> str:
        if self.after_sync is not None and self.before_sync is not None:
            where = f"between the sync markers of steps {self.after_sync} and {self.before_sync}"
        elif self.after_sync is not None:
            where = f"after the last sync marker (step {self.after_sync})"
        elif self.before_sync is not None:
            where = f"before the first sync marker (step {self.before_sync})"
        else:
            where = "in a record with no sync marker"
        lost = f", {self.frame_starts} frame opening{'s' if self.frame_starts != 1 else ''} in it" if self.frame_starts else ""
        if self.unreadable:
            return f"segment {self.segment} unreadable ({self.unreadable}), {where}"
        if not self.length:
            return f"segment {self.segment} missing, {where}"
        in_file = f"{self.segment}: " if self.segment else ""
        what = "compressed bytes that do not decompress" if self.compressed else "bytes"
        return f"{in_file}{what} {self.offset:,}-{self.offset + self.length - 1:,} ({self.length:,} bytes{lost}) {where}"


@dataclass
class Record:
    """A run record read back: its header, every whole frame after it, the damaged regions skipped
    and what a torn tail cut off."""

    path: Path
    header: dict
    frames: list[dict] = field(default_factory=list)
    torn_tail_bytes: int = 0
    """Bytes after the last whole frame that are the start of one frame (a write cut short by a
    killed process); 0 when none."""
    size_bytes: int = 0
    damage: list[DamagedRegion] = field(default_factory=list)
    """Every other region skipped: in the middle (flipped bytes, a frame cut short) or at the end
    (bytes that are not the start of a frame)."""
    version: int = RECORD_VERSION
    end_of_last_frame: int = 0
    """The offset just after the last whole frame in the last segment."""
    segments: list[Path] = field(default_factory=list)
    """Its files in order: ``record.msgpack`` (or its ``.gz``), then ``record-0001.msgpack``, ..."""

    @property
    def damaged_bytes(self) -> int:
        return sum(region.length for region in self.damage)

    def damage_summary(self) -> str:
        """One sentence: how many bytes were skipped, in how many regions (empty when none)."""
        if not self.damage:
            return ""
        lost = sum(region.frame_starts for region in self.damage)
        regions = f"{len(self.damage)} damaged region{'s' if len(self.damage) > 1 else ''}"
        return f"{self.damaged_bytes:,} bytes skipped in {regions}" + (f", at least {lost} frame{'s' if lost > 1 else ''} lost" if lost else "")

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
            if "size" in frame:  # a capped payload: its recorded reason, not what its first bytes give
                kind = None if frame.get("reason") == FOREIGN else kind
                claimed = f" from {frame['sender']}/{frame.get('incarnation')}" if frame.get("sender") else ""
                rejection = None if kind is None else MessageRejected(frame["reason"], f"{frame['size']} bytes{claimed}, sha256 {frame['sha256']}")
                out.append(RecordedMessage(frame["t"], frame["m"], frame["key"], frame["payload"], kind, None, rejection))
                continue
            try:
                message, rejection = decode(frame["payload"], expected_kind=kind), None
            except MessageRejected as exc:
                message, rejection = None, exc
            if message is not None and not self.from_member(keys.parse(frame["key"]), message):
                message, rejection = None, MessageRejected(STRANGER, f"{message.kind} from {message.sender}/{message.incarnation}, never a member of the run")
            out.append(RecordedMessage(frame["t"], frame["m"], frame["key"], frame["payload"], kind, message, rejection))
        return out

    @cached_property
    def members(self) -> frozenset[tuple[str, str]] | None:
        """(sender, incarnation) of every member of the run: the member frames, every coordinator that
        resumed the run and every plant whose token the record saw; None in a record from before member frames."""
        members = {(f["member"], f["incarnation"]) for f in self.frames if "member" in f}
        if not members:
            return None
        members |= {(COORDINATOR_SENDER, f["incarnation"]) for f in self.frames if "resumed" in f}
        members |= {(PLANT_SENDER, inc) for f in self.frames if f.get("alive") and (inc := _plant_incarnation(self.keys, f["key"])) is not None}
        if self.damage:  # a member frame may be in the damage: a token the record saw stands for it
            members |= self._zone_tokens | self._coordinator_tokens
        return frozenset(members)

    def _tokens(self, kind: str) -> frozenset[tuple[str, str]]:
        """(sender, incarnation) of every liveliness token of ``kind`` in the record."""
        keys, tokens = self.keys, set()
        for frame in self.frames:
            if "alive" in frame:
                try:
                    parsed = keys.parse(frame["key"])
                    if parsed.kind == kind:
                        tokens.add((parsed.zone_id or kind.removesuffix("_alive"), keys.incarnation_of(frame["key"])))
                except ValueError:
                    continue
        return frozenset(tokens)

    @cached_property
    def _zone_tokens(self) -> frozenset[tuple[str, str]]:
        return self._tokens("zone_alive")

    @cached_property
    def _coordinator_tokens(self) -> frozenset[tuple[str, str]]:
        return self._tokens("coordinator_alive")

    def from_member(self, parsed: ParsedKey, message: BusMessage) -> bool:
        """Whether ``message`` on a key read as ``parsed`` is a member's (in a record from before member
        frames: any but a zone message from an incarnation whose token the record never saw)."""
        sender = expected_sender(parsed)
        if self.members is not None:
            return message.sender == sender and (sender, message.incarnation) in self.members
        if sender == PLANT_SENDER or sender == COORDINATOR_SENDER or not self._zone_tokens:
            return True
        return (sender, message.incarnation) in self._zone_tokens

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

    def rejections_counted(self) -> dict[str, int]:
        """Rejected payloads counted, not recorded (beyond REJECTED_FRAMES_PER_STEP), per reason."""
        counts: dict[str, int] = {}
        for frame in self.frames:
            for reason, count in frame.get("rejected", {}).items():
                counts[reason] = counts.get(reason, 0) + count
        return counts

    def liveliness_frames(self) -> list[dict]:
        return [f for f in self.frames if "alive" in f]

    @property
    def sync_steps(self) -> list[int]:
        return [f["sync"] for f in self.frames if "sync" in f]

    @property
    def last_sync(self) -> int | None:
        synced = self.sync_steps
        return synced[-1] if synced else None

    @cached_property
    def measured_steps(self) -> list[int]:
        """Every step whose plant measurement is in the record, in order."""
        return sorted({m.step for m in self.messages() if m.kind == "plant_measurement"})

    @property
    def complete_steps(self) -> int:
        """Steps 0, 1, ... whose plant measurement is in the record, counted up to the first missing one."""
        measured = set(self.measured_steps)
        steps = 0
        while steps in measured:
            steps += 1
        return steps

    @property
    def whole_steps(self) -> int:
        """Steps 0, 1, ... before any damage: every frame of them is in the record (complete steps
        up to the sync marker before the first damaged region)."""
        if not self.damage:
            return self.complete_steps
        after = self.damage[0].after_sync
        return min(self.complete_steps, 0 if after is None else after + 1)

    def steps_in_damage(self, steps: int) -> list[int]:
        """Steps below ``steps`` some of whose frames may be in a damaged region: those after the sync
        marker before it, up to the one of the first sync marker after it (every later step if none)."""
        touched: set[int] = set()
        for region in self.damage:
            first = 0 if region.after_sync is None else region.after_sync + 1
            last = steps - 1 if region.before_sync is None else min(region.before_sync, steps - 1)
            touched.update(range(first, last + 1))
        return sorted(touched)

    @property
    def missing_steps(self) -> list[int]:
        """Steps before the last measured one whose measurement is not in the record (lost in damage)."""
        measured = set(self.measured_steps)
        return [step for step in range(max(measured, default=-1)) if step not in measured]


def record_path(path: str | os.PathLike) -> Path:
    """The record file itself (its segment 0), given the file or the run directory that holds it."""
    path = Path(path)
    if path.is_dir():
        plain, compressed = path / RECORD_FILE, path / (RECORD_FILE + COMPRESSED_SUFFIX)
        return compressed if not plain.exists() and compressed.exists() else plain
    return path


def record_exists(directory: str | os.PathLike) -> bool:
    """Whether ``directory`` holds a record (its segment 0, compressed or not)."""
    return record_path(directory).is_file() and Path(directory).is_dir()


def read_record(path: str | os.PathLike) -> Record:
    """Read a record (the file or its run directory, every segment): every whole frame, resynchronising past damage.

    A partial last frame is not an error: its length is ``torn_tail_bytes``. Any other bytes that
    are not a whole frame (whose checksum fails, in version 2; a gzip member that does not
    decompress, in a compressed segment; a missing segment) are skipped and listed in ``damage``;
    the frames after them are read. A file without a whole dmpc-record header, or a segment of
    another run among its segments, raises RecordError.
    """
    first = record_path(path)
    segments = record_segments(first)
    named = len(segments) > 1 or first.name.endswith(COMPRESSED_SUFFIX)  # damage says in which file
    frames: list[dict] = []
    syncs: list[tuple[tuple[int, int], int]] = []  # ((segment, offset), step) of every sync marker
    regions: list[tuple[tuple[int, int], dict]] = []  # (where, DamagedRegion's fields but the syncs)
    header, version, size, torn, end_of_last_frame = None, 2, 0, 0, 0
    expected_index = 0
    for position, segment in enumerate(segments):
        index, last = _segment_index(segment), position == len(segments) - 1
        for missing in range(expected_index, index):  # a segment that is not there
            regions.append(((position, -1), {"offset": 0, "length": 0, "frame_starts": 0, "segment": segment_name(missing)}))
        expected_index = index + 1
        try:
            try:
                raw = segment.read_bytes()
            except FileNotFoundError:  # compressed since the directory was listed (a live record)
                if segment.name.endswith(COMPRESSED_SUFFIX):
                    raise
                segment = segments[position] = segment.with_name(segment.name + COMPRESSED_SUFFIX)
                raw = segment.read_bytes()
        except OSError as exc:
            if position == 0:
                raise RecordError(f"cannot read the run record {segment}: {exc.strerror or exc}") from None
            regions.append(((position, 0), {"offset": 0, "length": 0, "frame_starts": 0, "segment": segment.name, "unreadable": exc.strerror or str(exc)}))
            continue
        size += len(raw)
        label = segment.name if named else ""
        data, gaps = _gunzip(raw) if segment.name.endswith(COMPRESSED_SUFFIX) else (raw, [])
        for at, compressed_at, compressed_length in gaps:
            regions.append(((position, at), {"offset": compressed_at, "length": compressed_length, "frame_starts": 0, "segment": label, "compressed": True}))
        if position == 0:
            version = 2 if data.startswith(FRAME_MAGIC) else 1
        scan = _scan_framed(data) if version == 2 else _scan_unframed(data)
        if position == 0:
            if not scan.frames or scan.frames[0][0] != 0:
                raise RecordError(f"{segment}: no whole header frame ({len(raw)} bytes); not a dmpc run record or cut before its header")
            header = scan.frames[0][1]
            if "segment" in header and "format" not in header:
                raise RecordError(f"{segment}: segment {header['segment']} of a record of {header.get('prefix')!r}, not its first file; read its run directory")
            if header.get("format") != RECORD_FORMAT:
                raise RecordError(f"{segment}: not a dmpc run record (format {header.get('format')!r})")
            if header.get("version") not in VERSIONS_READ:
                raise RecordError(f"{segment}: record version {header.get('version')!r}; this dmpc reads versions {', '.join(map(str, VERSIONS_READ))}")
            if header.get("version") != version:
                raise RecordError(f"{segment}: its header says version {header.get('version')!r}, its framing is version {version}'s")
            body = scan.frames[1:]
        else:
            if scan.frames and scan.frames[0][0] == 0 and "segment" in scan.frames[0][1] and scan.frames[0][1].get("prefix") != header.get("prefix"):
                raise RecordError(f"{segment}: a segment of {scan.frames[0][1].get('prefix')!r}, not of this record ({header.get('prefix')!r})")
            body = [(offset, frame) for offset, frame in scan.frames if "segment" not in frame]
        frames += [frame for _, frame in body]
        syncs += [((position, offset), frame["sync"]) for offset, frame in body if "sync" in frame]
        for offset, length in scan.skipped:
            regions.append(
                (
                    (position, offset),
                    {
                        "offset": offset,
                        "length": length,
                        "frame_starts": data.count(FRAME_MAGIC, offset, offset + length) if version == 2 else 0,
                        "segment": label,
                    },
                )
            )
        after_frames = len(data) - scan.end_of_last_frame - sum(length for offset, length in scan.skipped if offset >= scan.end_of_last_frame)
        if last:
            torn, end_of_last_frame = after_frames, scan.end_of_last_frame
        elif after_frames:  # a segment ends at a sync marker: a partial frame at its end is damage
            regions.append(
                ((position, scan.end_of_last_frame), {"offset": scan.end_of_last_frame, "length": after_frames, "frame_starts": 1, "segment": label})
            )
    damage = [
        DamagedRegion(
            after_sync=next((step for at, step in reversed(syncs) if at < where), None),
            before_sync=next((step for at, step in syncs if at > where), None),
            **fields,
        )
        for where, fields in sorted(regions, key=lambda region: region[0])
    ]
    return Record(
        path=first,
        header=header,
        frames=frames,
        torn_tail_bytes=torn,
        size_bytes=size,
        damage=damage,
        version=version,
        end_of_last_frame=end_of_last_frame,
        segments=segments,
    )


_GZIP_MAGIC = b"\x1f\x8b\x08"


def _gunzip_member(raw: memoryview, offset: int) -> tuple[bytes, int] | None:
    """The gzip member at ``offset`` decompressed (its checksum checked) and the offset after it; None if it does not read."""
    decompressor = zlib.decompressobj(wbits=31)
    try:
        data = decompressor.decompress(raw[offset:])
    except zlib.error:
        return None
    if not decompressor.eof:
        return None
    return data, len(raw) - len(decompressor.unused_data)


def _gunzip(raw: bytes) -> tuple[bytes, list[tuple[int, int, int]]]:
    """A compressed segment's bytes, member after member, and every region that did not decompress:
    (where in the bytes it would have been, its offset and length in the compressed file)."""
    view, out, gaps, offset = memoryview(raw), bytearray(), [], 0
    while offset < len(raw):
        member = _gunzip_member(view, offset)
        if member is not None:
            out += member[0]
            offset = member[1]
            continue
        following = raw.find(_GZIP_MAGIC, offset + 1)
        while following != -1 and _gunzip_member(view, following) is None:
            following = raw.find(_GZIP_MAGIC, following + 1)
        end = len(raw) if following == -1 else following
        gaps.append((len(out), offset, end - offset))
        offset = end
    return bytes(out), gaps


@dataclass
class _Scan:
    frames: list[tuple[int, dict]] = field(default_factory=list)  # (file offset, frame)
    skipped: list[tuple[int, int]] = field(default_factory=list)  # (file offset, length) of damage
    end_of_last_frame: int = 0


def _is_frame(body, offset: int) -> bool:
    """A map that can be a frame: the header at offset 0, else a map with its times."""
    return isinstance(body, dict) and (offset == 0 or (isinstance(body.get("t"), float) and isinstance(body.get("m"), float)))


def _framed_at(data: bytes, offset: int) -> tuple[dict, int] | None:
    """The version 2 frame at ``offset`` and the offset after it, if a whole one that checks is there."""
    if data[offset : offset + 4] != FRAME_MAGIC or offset + _FRAME_HEAD.size > len(data):
        return None
    _, length, crc = _FRAME_HEAD.unpack_from(data, offset)
    start, end = offset + _FRAME_HEAD.size, offset + _FRAME_HEAD.size + length
    if end > len(data) or zlib.crc32(memoryview(data)[start:end]) != crc:
        return None
    try:
        body = msgpack.unpackb(memoryview(data)[start:end], raw=False, strict_map_key=False)
    except Exception:  # checked bytes that are not msgpack: a writer's bug, skipped all the same
        return None
    return (body, end) if _is_frame(body, offset) else None


def _scan_framed(data: bytes) -> _Scan:
    scan, offset, size = _Scan(), 0, len(data)
    while offset < size:
        found = _framed_at(data, offset)
        if found is not None:
            scan.frames.append((offset, found[0]))
            offset = scan.end_of_last_frame = found[1]
            continue
        following = data.find(FRAME_MAGIC, offset + 1)
        while following != -1 and _framed_at(data, following) is None:
            following = data.find(FRAME_MAGIC, following + 1)
        if following == -1:
            if not _torn_frame(data[offset:]):
                scan.skipped.append((offset, size - offset))
            break
        scan.skipped.append((offset, following - offset))
        offset = following
    return scan


def _torn_frame(rest: bytes) -> bool:
    """Whether ``rest`` (the bytes after the last whole frame) is the start of one frame: a write cut short."""
    if len(rest) < _FRAME_HEAD.size:
        return FRAME_MAGIC.startswith(rest[:4])
    return rest.startswith(FRAME_MAGIC) and _FRAME_HEAD.size + _FRAME_HEAD.unpack_from(rest)[1] > len(rest)


_UNFRAMED_FRAME_START = re.compile(rb"[\x80-\x8f]\xa1t\xcb")
"""A version 1 frame opens as a small map whose first key is "t", a float64."""


def _unframed_run(data: bytes, offset: int) -> tuple[list[tuple[int, dict]], int, bool]:
    """Version 1 frames read from ``offset`` on until one does not read: them, where it starts, and
    whether the file ended inside it (rather than in bytes that are no frame)."""
    stream = io.BytesIO(data)
    stream.seek(offset)
    unpacker = msgpack.Unpacker(stream, raw=False, strict_map_key=False)
    frames = []
    while True:
        start = offset + unpacker.tell()
        try:
            body = unpacker.unpack()
        except msgpack.OutOfData:
            return frames, start, True
        except Exception:  # msgpack raises several types for bytes that are not msgpack
            return frames, start, False
        if not _is_frame(body, start):
            return frames, start, False
        frames.append((start, body))


def _scan_unframed(data: bytes) -> _Scan:
    """Version 1: no checksum, so damage is found where bytes do not read as frames; the reader
    goes on at the next offset where a frame reads."""
    scan, offset, size = _Scan(), 0, len(data)
    while offset < size:
        frames, stop, cut = _unframed_run(data, offset)
        scan.frames += frames
        if frames:
            scan.end_of_last_frame = stop
        if stop >= size:
            break
        following = None
        for match in _UNFRAMED_FRAME_START.finditer(data, stop + 1):
            if _unframed_run_reads(data, match.start()):
                following = match.start()
                break
        if following is None:
            if not cut:
                scan.skipped.append((stop, size - stop))
            break
        scan.skipped.append((stop, following - stop))
        offset = following
    return scan


def _unframed_run_reads(data: bytes, offset: int) -> bool:
    """Whether a version 1 frame reads at ``offset``."""
    stream = io.BytesIO(data)
    stream.seek(offset)
    try:
        return _is_frame(msgpack.Unpacker(stream, raw=False, strict_map_key=False).unpack(), offset)
    except Exception:
        return False
