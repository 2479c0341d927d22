"""The one wire format: msgpack maps, numpy arrays as msgpack ext type 1.

An array is packed as ``ExtType(1, msgpack([dtype, shape, raw]))``: its dtype string (``"<f8"``),
its shape (list of ints) and its raw little-endian bytes, so a (96, 2) float64 trajectory costs
1536 bytes plus about 15 bytes of header, not 9 bytes per float as a list would.

Everything a receiver can get wrong about a payload is reported as one exception,
:class:`MessageRejected`, whose ``reason_kind`` is one of :data:`REASON_KINDS`.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Collection
from typing import Any, Literal, get_args

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from .models import MESSAGE_TYPES, SCHEMA_VERSION, BusMessage

ARRAY_EXT_TYPE = 1
"""msgpack ext type code of a numpy array."""

ReasonKind = Literal[
    "truncated",  # the payload ends inside a value
    "not_msgpack",  # not one well-formed msgpack value
    "not_a_message",  # well-formed msgpack, but not a map
    "schema_version",  # missing or another schema version
    "unknown_kind",  # missing or unknown message kind
    "wrong_kind",  # a known kind, not the one expected on this key
    "bad_array",  # a malformed array (ext type, dtype, shape or byte count)
    "invalid_field",  # a field missing, of the wrong type or out of range
    "non_finite",  # NaN or infinity in a number or an array
    "unknown_sender",  # a sender the receiver does not know
    "wrong_shape",  # an array whose length does not fit the receiver's scenario
    "out_of_range",  # a value outside the physical or actuator range the receiver accepts
]
REASON_KINDS: tuple[str, ...] = get_args(ReasonKind)

_WIRE_DTYPES = {np.dtype(code).newbyteorder("<").str: np.dtype(code).newbyteorder("<") for code in "?bBhHiIqQefd"}
"""dtype string on the wire -> its dtype, made once: np.dtype(str) costs a microsecond per array."""
_MAX_ARRAY_NDIM = 32
_MIN_CONTAINER_LIMIT = 4096
_DETAIL_CHARS = 200


class MessageRejected(ValueError):
    """A payload this receiver cannot accept; ``reason_kind`` is short and machine-readable."""

    def __init__(self, reason_kind: ReasonKind, detail: str):
        self.reason_kind = reason_kind
        self.detail = detail[:_DETAIL_CHARS]
        super().__init__(f"{reason_kind}: {self.detail}")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


_packers = threading.local()
"""Each thread's msgpack packers, made once and reused (a packer is not thread-safe). Measured with
msgpack 1.2.4: a zone message's encode took 19 us with a new packer per message (``packb``), 6 us
with a reused one (benchmarks/bus_path.py). A packer resets itself after every ``pack``, also after
one that raised; the bytes are the same."""


def _packer(name: str, **options) -> msgpack.Packer:
    packer = getattr(_packers, name, None)
    if packer is None:
        packer = msgpack.Packer(**options)
        setattr(_packers, name, packer)
    return packer


def _pack_array(obj: Any) -> msgpack.ExtType:
    if not isinstance(obj, np.ndarray):
        raise TypeError(f"cannot pack a {type(obj).__name__}")
    dtype = obj.dtype.newbyteorder("<")
    if dtype.str not in _WIRE_DTYPES:
        raise TypeError(f"cannot pack an array of dtype {obj.dtype}")
    raw = np.ascontiguousarray(obj, dtype=dtype).tobytes()
    return msgpack.ExtType(ARRAY_EXT_TYPE, _packer("array_header").pack([dtype.str, list(obj.shape), raw]))


def _unpack_array(code: int, data: bytes) -> np.ndarray:
    if code != ARRAY_EXT_TYPE:
        raise MessageRejected("bad_array", f"unknown msgpack ext type {code}")
    try:
        header = msgpack.unpackb(data)
    except Exception as exc:  # msgpack raises several types for malformed input
        raise MessageRejected("bad_array", f"array header: {type(exc).__name__}") from None
    if not (isinstance(header, list) and len(header) == 3):
        raise MessageRejected("bad_array", "array ext is not [dtype, shape, bytes]")
    dtype_str, shape, raw = header
    dtype = _WIRE_DTYPES.get(dtype_str) if isinstance(dtype_str, str) else None
    if dtype is None:
        raise MessageRejected("bad_array", f"array dtype {_short(dtype_str)}")
    if not (isinstance(shape, list) and len(shape) <= _MAX_ARRAY_NDIM and all(type(n) is int and n >= 0 for n in shape)):
        raise MessageRejected("bad_array", f"array shape {_short(shape)}")
    if not isinstance(raw, bytes) or math.prod(shape) * dtype.itemsize != len(raw):
        raise MessageRejected("bad_array", f"array of shape {tuple(shape)} {dtype_str} needs {math.prod(shape) * dtype.itemsize} bytes")
    array = np.frombuffer(raw, dtype=dtype)
    return array if len(shape) == 1 else array.reshape(shape)


def _pack_message_value(obj: Any) -> Any:
    """msgpack's hook in :func:`encode`: an array as its ext type, a nested model (a room's
    measurement, the ADMM settings) as the map of its fields."""
    if isinstance(obj, BaseModel):
        return obj.__dict__
    return _pack_array(obj)


def _as_bytes(payload: Any) -> bytes | bytearray | memoryview:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return payload
    if hasattr(type(payload), "__bytes__"):
        return bytes(payload)
    raise TypeError(f"payload must be bytes-like, not {type(payload).__name__}")


def pack(obj: Any) -> bytes:
    """msgpack of ``obj`` (maps, lists, str, bytes, numbers, None and numpy arrays)."""
    return _packer("message", default=_pack_array).pack(obj)


def unpack(payload: Any) -> Any:
    """The value packed in ``payload`` (bytes-like, or with ``__bytes__`` such as zenoh.ZBytes).

    Raises MessageRejected: truncated, not_msgpack, bad_array.
    """
    data = _as_bytes(payload)
    size = len(data)
    # A container needs at least one byte per element, so its declared length is bounded by the
    # payload size (no huge pre-allocation); str/bin/ext are only built once their bytes are in.
    container_limit = max(size, _MIN_CONTAINER_LIMIT)
    unpacker = msgpack.Unpacker(
        ext_hook=_unpack_array,
        max_buffer_size=max(size, 1),
        max_str_len=2**31 - 1,
        max_bin_len=2**31 - 1,
        max_ext_len=2**31 - 1,
        max_array_len=container_limit,
        max_map_len=container_limit,
    )
    unpacker.feed(data)
    try:
        value = unpacker.unpack()
    except MessageRejected:
        raise
    except msgpack.OutOfData:
        raise MessageRejected("truncated", f"payload of {size} bytes ends inside a value") from None
    except Exception as exc:  # msgpack raises several types for malformed input
        raise MessageRejected("not_msgpack", f"{type(exc).__name__}: {exc}") from None
    if unpacker.tell() != size:
        raise MessageRejected("not_msgpack", f"{size - unpacker.tell()} bytes after the value")
    return value


def encode(message: BusMessage) -> bytes:
    """The wire payload of ``message``."""
    if not isinstance(message, BusMessage):
        raise TypeError(f"encode takes a bus message, not a {type(message).__name__}")
    # The validated fields as they are, not model_dump()'s copy of them: the same map, in field
    # order (the bytes are the same), without the copy's 11 us (six zones) to 130 us (96 zones)
    # for the coordinator's iteration message (benchmarks/bus_path.py).
    return _packer("message_fields", default=_pack_message_value).pack(message.__dict__)


def _rejection_from(error: ValidationError) -> MessageRejected:
    problems = error.errors(include_url=False, include_input=False)
    non_finite = [p for p in problems if p["type"] in ("finite_number", "non_finite")]
    first = (non_finite or problems)[0]
    location = ".".join(str(part) for part in first["loc"]) or "message"
    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
    return MessageRejected("non_finite" if non_finite else "invalid_field", f"{location}: {first['msg']}{more}")


def decode(payload: Any, expected_kind: str | None = None, known_senders: Collection[str] | None = None) -> BusMessage:
    """The message in ``payload``, validated.

    ``expected_kind``: the only kind accepted (the kind of the key it arrived on);
    ``known_senders``: if given, the only senders accepted.
    Raises MessageRejected for anything else; its ``reason_kind`` says why.
    """
    data = unpack(payload)
    if not isinstance(data, dict):
        raise MessageRejected("not_a_message", f"a msgpack {type(data).__name__}, not a map")
    version = data.get("schema_version")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise MessageRejected("schema_version", f"schema_version {_short(version)}, expected {SCHEMA_VERSION}")
    kind = data.get("kind")
    message_type = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if message_type is None:
        raise MessageRejected("unknown_kind", f"kind {_short(kind)}")
    if expected_kind is not None and kind != expected_kind:
        raise MessageRejected("wrong_kind", f"kind {kind!r}, expected {expected_kind!r}")
    try:
        message = message_type.model_validate(data)
    except ValidationError as error:
        raise _rejection_from(error) from None
    if known_senders is not None and message.sender not in known_senders:
        raise MessageRejected("unknown_sender", f"sender {message.sender!r}")
    return message


def check_length(array: np.ndarray, n: int, field: str) -> None:
    """Receiver-side check that ``array`` has ``n`` rows (e.g. the horizon); MessageRejected wrong_shape."""
    if len(array) != n:
        raise MessageRejected("wrong_shape", f"{field}: length {len(array)}, expected {n}")


def check_shape(array: np.ndarray, shape: tuple[int, ...], field: str) -> None:
    """Receiver-side check of a whole shape, e.g. (horizon, collocation_points); MessageRejected wrong_shape."""
    if array.shape != tuple(shape):
        raise MessageRejected("wrong_shape", f"{field}: shape {array.shape}, expected {tuple(shape)}")
