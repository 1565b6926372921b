"""Local paths and bucket URLs behind one small pathlib-like interface.

A path is either local (a `pathlib.Path`, exactly as before) or a URL with a file-system scheme
(`gs://bucket/run`, `s3://...`, or TensorFlow's in-memory `ram://` used by the tests), read and
written through `tf.io.gfile`. `as_path` returns the one or the other; code that reads manifests,
images and run folders goes through it, so a manifest that a Beam job wrote to a bucket trains
without copies, and `--model_dir=gs://...` holds the run.

    as_path("runs/kitti")              -> PosixPath('runs/kitti')
    as_path("gs://b/runs/kitti") / "flags.json" -> RemotePath('gs://b/runs/kitti/flags.json')
    join("gs://b/data", "clip/00001.jpg")       -> 'gs://b/data/clip/00001.jpg'

TensorFlow is imported only when a URL is used: local work keeps its fast start.
"""

from __future__ import annotations

import functools
import os
import posixpath
import re
from pathlib import Path

_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


def is_url(path: str | os.PathLike) -> bool:
    """Whether `path` names a file-system URL (scheme://...) rather than a local path."""
    return isinstance(path, RemotePath) or bool(_SCHEME.match(os.fspath(path)))


def _gfile():
    import tensorflow as tf  # noqa: PLC0415  (only for URLs)

    return tf.io.gfile


def _os_errors(method):
    """Raises what `tf.io.gfile` raises (tf.errors.OpError) as the OSError a local path would
    (FileNotFoundError for NotFoundError), with the URL in the message."""

    @functools.wraps(method)
    def wrapped(self, *args, **kwargs):
        import tensorflow as tf  # noqa: PLC0415

        try:
            return method(self, *args, **kwargs)
        except tf.errors.NotFoundError as error:
            raise FileNotFoundError(f"{self}: {error.message}") from error
        except tf.errors.PermissionDeniedError as error:
            raise PermissionError(f"{self}: {error.message}") from error
        except tf.errors.OpError as error:
            raise OSError(f"{self}: {error.message}") from error

    return wrapped


def _split(url: str) -> tuple[str, str]:
    """('gs://', 'bucket/a/b') of a URL, the path part normalised (no '.', '..', '//', trailing '/')."""
    scheme = _SCHEME.match(url).group(0)
    rest = url[len(scheme):]
    normal = posixpath.normpath(rest) if rest else ""
    return scheme, "" if normal == "." else normal


class RemotePath:
    """A URL with the subset of `pathlib.Path` this project uses, over `tf.io.gfile`."""

    def __init__(self, url: str | os.PathLike):
        url = os.fspath(url)
        if not _SCHEME.match(url):
            raise ValueError(f"not a file-system URL: {url!r}")
        scheme, rest = _split(url)
        self._url = scheme + rest

    # ---------------------------------------------------------------- names
    def __fspath__(self) -> str:
        return self._url

    def __str__(self) -> str:
        return self._url

    def __repr__(self) -> str:
        return f"RemotePath({self._url!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, RemotePath) and other._url == self._url

    def __hash__(self) -> int:
        return hash(self._url)

    def __lt__(self, other: RemotePath) -> bool:
        return self._url < str(other)

    def __truediv__(self, other: str | os.PathLike) -> RemotePath:
        return RemotePath(join(self._url, os.fspath(other)))

    @property
    def name(self) -> str:
        return posixpath.basename(_split(self._url)[1])

    @property
    def suffix(self) -> str:
        return posixpath.splitext(self.name)[1]

    @property
    def parent(self) -> RemotePath:
        scheme, rest = _split(self._url)
        parent = posixpath.dirname(rest)
        return RemotePath(scheme + (parent if parent else rest))

    def with_name(self, name: str) -> RemotePath:
        return self.parent / name

    def absolute(self) -> RemotePath:
        return self

    def resolve(self) -> RemotePath:
        return self

    def as_posix(self) -> str:
        return self._url

    # ---------------------------------------------------------------- queries
    @_os_errors
    def exists(self) -> bool:
        return _gfile().exists(self._url)

    @_os_errors
    def is_dir(self) -> bool:
        return _gfile().isdir(self._url)

    @_os_errors
    def is_file(self) -> bool:
        gfile = _gfile()
        return gfile.exists(self._url) and not gfile.isdir(self._url)

    @_os_errors
    def stat_size(self) -> int:
        return int(_gfile().stat(self._url).length)

    @_os_errors
    def glob(self, pattern: str) -> list[RemotePath]:
        return [RemotePath(match) for match in sorted(_gfile().glob(join(self._url, pattern)))]

    @_os_errors
    def rglob(self, pattern: str) -> list[RemotePath]:
        """The files under this folder, at any depth, whose names match `pattern` (fnmatch)."""
        import fnmatch  # noqa: PLC0415

        found = []
        for folder, _, names in _gfile().walk(self._url):
            found += [RemotePath(join(folder, name)) for name in names if fnmatch.fnmatch(name, pattern)]
        return sorted(found)

    @_os_errors
    def iterdir(self) -> list[RemotePath]:
        return [self / name.rstrip("/") for name in sorted(_gfile().listdir(self._url))]

    # ---------------------------------------------------------------- reading and writing
    @_os_errors
    def open(self, mode: str = "r", encoding: str | None = None):
        if "b" not in mode and encoding not in (None, "utf-8", "utf8"):
            raise ValueError(f"{self._url}: only UTF-8 text is read from URLs")
        self._raise_if_missing(mode)
        return _gfile().GFile(self._url, mode)

    @_os_errors
    def read_bytes(self) -> bytes:
        with self.open("rb") as handle:
            return handle.read()

    def read_text(self, encoding: str = "utf-8", errors: str = "strict") -> str:
        return self.read_bytes().decode(encoding, errors)

    @_os_errors
    def write_bytes(self, data: bytes) -> None:
        gfile = _gfile()
        if gfile.exists(self._url):  # ram:// appends to a file opened for writing again
            gfile.remove(self._url)
        with gfile.GFile(self._url, "wb") as handle:
            handle.write(data)

    def write_text(self, text: str, encoding: str = "utf-8") -> None:
        self.write_bytes(text.encode(encoding))

    @_os_errors
    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        gfile = _gfile()
        if gfile.isdir(self._url):
            if not exist_ok:
                raise FileExistsError(self._url)
            return
        if gfile.exists(self._url):
            raise FileExistsError(self._url)
        (gfile.makedirs if parents else gfile.mkdir)(self._url)

    @_os_errors
    def unlink(self, missing_ok: bool = False) -> None:
        gfile = _gfile()
        if not gfile.exists(self._url):
            if missing_ok:
                return
            raise FileNotFoundError(self._url)
        gfile.remove(self._url)

    @_os_errors
    def rmtree(self) -> None:
        if _gfile().exists(self._url):
            _gfile().rmtree(self._url)

    @_os_errors
    def rename_to(self, target: str | os.PathLike) -> None:
        _gfile().rename(self._url, os.fspath(target), overwrite=True)

    def _raise_if_missing(self, mode: str) -> None:
        if "r" in mode:
            gfile = _gfile()
            if not gfile.exists(self._url):
                raise FileNotFoundError(f"{self._url}: no such file")
            if gfile.isdir(self._url):
                raise IsADirectoryError(f"{self._url}: a folder, not a file")


def as_path(path: str | os.PathLike) -> Path | RemotePath:
    """A `RemotePath` for a URL, else a `pathlib.Path` (unchanged behaviour for local paths)."""
    if isinstance(path, (Path, RemotePath)):
        return path
    return RemotePath(path) if is_url(path) else Path(path)


def absolute(path: str | os.PathLike) -> str:
    """The absolute form of a local path (`os.path.abspath`), a URL normalised."""
    return str(RemotePath(path)) if is_url(path) else os.path.abspath(path)


def join(root: str | os.PathLike, relative: str) -> str:
    """`relative` (a POSIX path, as manifests store them) under `root`, made absolute.

    Under a URL the join is POSIX and stays in the URL's scheme; a local root joins as
    `os.path.abspath(os.path.join(root, relative))`.
    """
    root = os.fspath(root)
    if not is_url(root):
        return os.path.abspath(os.path.join(root, relative))
    if is_url(relative):
        return str(RemotePath(relative))
    scheme, rest = _split(root)
    joined = posixpath.normpath(posixpath.join(rest, relative)) if rest else posixpath.normpath(relative)
    return scheme + ("" if joined == "." else joined)


def is_file(path: str | os.PathLike) -> bool:
    return as_path(path).is_file()


def remove_tree(path: str | os.PathLike) -> None:
    """Deletes a folder and what it holds, local or remote; errors are ignored (a clean-up)."""
    import shutil  # noqa: PLC0415

    path = as_path(path)
    if isinstance(path, RemotePath):
        try:
            path.rmtree()
        except OSError:
            pass
    else:
        shutil.rmtree(path, ignore_errors=True)
