"""Atomic file writes for the run directory: each file is written to a temporary file beside it and
moved into place with ``os.replace``, so a killed process leaves either the previous file or the
complete new one, never half of one. Used by ``rundir`` and ``plots`` (neither imports the other for it).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

RUN_FILE_MODE = 0o644
"""Permissions of written files (the temporary files they start as are private to the owner)."""


def write_text_atomic(path: Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary file in ``path``'s directory, then move it onto ``path``."""
    descriptor, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "wb") as tmp:
            tmp.write(data)
            tmp.flush()
            os.fsync(tmp.fileno())
        os.chmod(tmp_name, RUN_FILE_MODE)
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
