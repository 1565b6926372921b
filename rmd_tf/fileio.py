"""Atomic file writes: a temporary file beside the target, then `os.replace`.

An interrupted run leaves either the old file or the new one, never a truncated one.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Writes `data` to `path` atomically (fsync, then rename)."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        # Mode "x" creates the file with the usual umask permissions (mkstemp would give 0600).
        with open(temporary, "xb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Writes UTF-8 `text` with '\\n' line ends to `path` atomically."""
    write_bytes_atomic(path, text.encode("utf-8"))
