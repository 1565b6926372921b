"""An object store for the tests: `fakebucket://<path>` is a file under $RMD_TF_FAKE_BUCKET.

It behaves as a cloud bucket does where that matters to the jobs: no folders (`has_dirs` is
False, a "folder" is a key prefix), no symbolic links, and local paths mean nothing to it. A job
loads it as a cloud job loads its file system plugin: `--beam_plugins=fake_bucket` (the tests
put this folder on PYTHONPATH).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from apache_beam.io.filesystem import BeamIOError, CompressedFile, CompressionTypes, FileMetadata, FileSystem

SCHEME = "fakebucket"
PREFIX = f"{SCHEME}://"
ROOT_VARIABLE = "RMD_TF_FAKE_BUCKET"


def use(monkeypatch, root: Path) -> Path:
    """Makes the folder `root` (created) the bucket for this test and for the processes it starts,
    which find this module on PYTHONPATH; returns `root`."""
    root.mkdir(parents=True, exist_ok=True)
    monkeypatch.setenv(ROOT_VARIABLE, str(root))
    tests = str(Path(__file__).resolve().parent)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [tests, os.environ.get("PYTHONPATH")])))
    return root


def _file(path: str) -> Path:
    if not path.startswith(PREFIX):
        raise ValueError(f"not a {SCHEME} path: {path}")
    return Path(os.environ[ROOT_VARIABLE]) / path[len(PREFIX):]


class FakeBucketFileSystem(FileSystem):
    """Keys are files under $RMD_TF_FAKE_BUCKET; objects appear when their writer closes them."""

    CHUNK_SIZE = 1 << 20

    @classmethod
    def scheme(cls):
        return SCHEME

    def join(self, basepath, *paths):
        return "/".join([basepath.rstrip("/"), *(p.strip("/") for p in paths)])

    def split(self, path):
        head, _, tail = path.rpartition("/")
        return head, tail

    def mkdirs(self, path):
        pass  # no folders in a bucket

    def has_dirs(self):
        return False

    def _list(self, dir_or_prefix):
        root = Path(os.environ[ROOT_VARIABLE])
        for file in sorted(root.rglob("*")):
            key = PREFIX + file.relative_to(root).as_posix()
            if file.is_file() and key.startswith(dir_or_prefix) and ".writing-" not in file.name:
                yield FileMetadata(key, file.stat().st_size, file.stat().st_mtime)

    def create(self, path, mime_type="application/octet-stream", compression_type=CompressionTypes.AUTO):
        target = _file(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        return _Upload(target)

    def open(self, path, mime_type="application/octet-stream", compression_type=CompressionTypes.AUTO):
        handle = open(_file(path), "rb")  # noqa: SIM115
        if compression_type in (CompressionTypes.UNCOMPRESSED, None):
            return handle
        return CompressedFile(handle, compression_type=CompressionTypes.detect_compression_type(path)
                              if compression_type == CompressionTypes.AUTO else compression_type)

    def copy(self, source_file_names, destination_file_names):
        for source, destination in zip(source_file_names, destination_file_names):
            _file(destination).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(_file(source), _file(destination))

    def rename(self, source_file_names, destination_file_names):
        self.copy(source_file_names, destination_file_names)
        self.delete(source_file_names)

    def exists(self, path):
        return _file(path).is_file()

    def size(self, path):
        return _file(path).stat().st_size

    def last_updated(self, path):
        return _file(path).stat().st_mtime

    def checksum(self, path):
        return str(self.size(path))

    def metadata(self, path):
        return FileMetadata(path, self.size(path), self.last_updated(path))

    def delete(self, paths):
        errors = {}
        for path in paths:
            try:
                _file(path).unlink()
            except OSError as error:
                errors[path] = error
        if errors:
            raise BeamIOError("Delete operation failed", errors)


class _Upload:
    """A writer whose object is visible only after `close` (as a bucket's)."""

    def __init__(self, target: Path):
        self.target = target
        self.partial = target.with_name(f"{target.name}.writing-{os.getpid()}")
        self.handle = open(self.partial, "wb")  # noqa: SIM115

    def write(self, data):
        return self.handle.write(data)

    def close(self):
        self.handle.close()
        os.replace(self.partial, self.target)

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        if exc_info[0] is None:
            self.close()
        else:
            self.handle.close()
            self.partial.unlink(missing_ok=True)
