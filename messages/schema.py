"""The JSON schema of every bus message (for documentation and non-Python peers)."""

from __future__ import annotations

import json

from pydantic import TypeAdapter

from .codec import ARRAY_EXT_TYPE
from .models import SCHEMA_VERSION, Message


def message_json_schema() -> str:
    """One JSON document: the schema version, the array encoding and a schema of every message kind."""
    schema = TypeAdapter(Message).json_schema()
    schema["title"] = "dmpc bus message"
    schema["description"] = (
        f"Schema version {SCHEMA_VERSION}. Payloads are msgpack maps; numpy arrays travel as msgpack ext "
        f"type {ARRAY_EXT_TYPE} holding msgpack [dtype, shape, raw little-endian bytes]."
    )
    return json.dumps(schema, indent=2)
