"""File helpers: atomic writes (a temporary file beside the target, then `os.replace`) and text reading.

An interrupted run leaves either the old file or the new one, never a truncated one. A URL
(`rmd_tf.paths`: gs://, ram://) is written the same way through `tf.io.gfile` (a temporary
object, then a rename, which a bucket makes a copy and a delete: the target is whole or absent).
"""

from __future__ import annotations

import os
import uuid

from rmd_tf.errors import FormatError
from rmd_tf.paths import RemotePath, as_path


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Writes `data` to `path` atomically (fsync, then rename)."""
    path = as_path(path)
    if isinstance(path, RemotePath):
        temporary = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
        try:
            temporary.write_bytes(data)
            temporary.rename_to(path)
        except BaseException:
            temporary.unlink(missing_ok=True)
            raise
        return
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


def read_text_lines(path: str | os.PathLike) -> list[str]:
    """The lines of a UTF-8 text file.

    Raises:
        FormatError: naming the file when it is missing, not a file, or not UTF-8.
    """
    path = as_path(path)
    try:
        return path.read_bytes().decode("utf-8").splitlines()
    except FileNotFoundError as error:
        raise FormatError(f"{path}: missing") from error
    except IsADirectoryError as error:
        raise FormatError(f"{path}: a folder, not a text file") from error
    except UnicodeDecodeError as error:
        raise FormatError(f"{path}: not UTF-8 text (byte {error.start})") from error
