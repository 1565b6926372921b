"""The manifest: a versioned JSON list of view pairs, the contract between preprocess/ and training.

Format (UTF-8 JSON), version 1, one pair record per line so files stay greppable::

    {"format": "rmd_tf.manifest", "version": 1, "dataset": "kitti_eigen_train", "pairs": [
    {"scene": "2011_09_26_drive_0001", "image1": "kitti/.../0000000000.png", "image2": "...",
     "K1": [[fx, s, cx], [0, fy, cy], [0, 0, 1]], "K2": [...], "T_2_from_1": [[...], ... 4x4],
     "median_depth1": 11.2, "median_depth2": 11.3, "height": 375, "width": 1242,
     "dataset": "kitti", "num_points1": 812, "num_points2": 812}
    ]}

* `image1`, `image2`: POSIX paths relative to the manifest's directory.
* `K1`, `K2`: pixel intrinsics at the stored image size (`height`, `width`), integer
  pixel = pixel centre (see `rmd_tf.geometry`).
* `T_2_from_1`: maps camera-1 points into camera 2 (OpenCV axes).
* `median_depth1/2` (μ): median z-depth of each view's sparse points, in the units of the
  pose translation. `num_points1/2` (optional): how many points μ came from.
* `dataset`: the record's source data set ("kitti", "mannequin", "synthetic", ...).

Version 2 adds an optional top-level `views` array after `pairs`, one view per line: every
usable view of the moving-camera scenes with its candidate partners, so that training can draw
views and partners afresh each epoch (the paper's per-scene view sampling)::

    "views": [
    {"scene": "clip_0001", "image": "clip_0001/images/00012.png", "K": [[...], ... 3x3],
     "cam_from_world": [[...], ... 4x4], "median_depth": 2.31, "height": 720, "width": 1280,
     "dataset": "mannequin", "num_points": 640, "partners": [3, 4, 7]}
    ]

* `cam_from_world`: the view's pose in the scene's frame (OpenCV axes; the units of μ).
* `partners`: the views of the same scene that meet the pair criterion with this one
  (`preprocess.pairs`), as positions among that scene's views in file order (0 = the scene's
  first view in `views`); may be empty.
* `pairs` holds, as in version 1, one chosen pair per view (the closest to the target
  baseline), for tools that read pairs only and for data sets trained on without sampling.

A manifest without views is written as version 1, so that readers from before version 2
still read it; version 1 files are read as before.

Reading is strict about structure and types (unknown fields are errors, so a misspelt
optional field is not silently dropped) but accepts the non-standard JSON tokens NaN and
Infinity, so that the validator can name the record that holds them. Writing refuses
non-finite numbers: the files it writes are standard JSON. `PairRecord.to_json` and
`PairRecord.from_json` are the one place a record meets JSON (the preprocessing runner's
result.json holds the same records).

This module knows the format only (the JSON type checks of its fields are
`rmd_tf.data.json_fields`); the value checks are in `rmd_tf.data.manifest_validation`
(which imports this one, never the reverse) and the command-line validator
`rmd-validate-manifest` is `rmd_tf.data.validate_manifest`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rmd_tf.data.json_fields import check_fields, expect, json_type, matrix, plain_fields, record_object
from rmd_tf.errors import FormatError, InputError
from rmd_tf.fileio import write_text_atomic
from rmd_tf.paths import RemotePath, as_path

__all__ = [
    "FORMAT", "VERSION", "SUPPORTED_VERSIONS", "PairRecord", "ViewRecord", "Manifest", "read_manifest",
    "write_manifest",
]

FORMAT = "rmd_tf.manifest"
VERSION = 2  # the newest; a manifest without views is written as version 1
SUPPORTED_VERSIONS = (1, 2)

_TOP_LEVEL_FIELDS = ("format", "version", "dataset", "pairs")
_VIEWS_FIELD = "views"  # version 2 only
_VIEW_REQUIRED_FIELDS = ("scene", "image", "K", "cam_from_world", "median_depth", "height", "width", "dataset",
                         "partners")
_VIEW_OPTIONAL_FIELDS = ("num_points",)
_VIEW_MATRIX_SIZES = {"K": 3, "cam_from_world": 4}
_REQUIRED_FIELDS = (
    "scene", "image1", "image2", "K1", "K2", "T_2_from_1",
    "median_depth1", "median_depth2", "height", "width", "dataset",
)
_OPTIONAL_FIELDS = ("num_points1", "num_points2")
_MATRIX_SIZES = {"K1": 3, "K2": 3, "T_2_from_1": 4}
# The JSON type of each field (`rmd_tf.data.json_fields.plain_fields`: an int is a matrix of that size).
_PAIR_TYPES = {**dict.fromkeys(("scene", "image1", "image2", "dataset"), str), **_MATRIX_SIZES,
               **dict.fromkeys(("median_depth1", "median_depth2"), float),
               **dict.fromkeys(("height", "width", *_OPTIONAL_FIELDS), int)}
_VIEW_TYPES = {**dict.fromkeys(("scene", "image", "dataset"), str), **_VIEW_MATRIX_SIZES, "median_depth": float,
               **dict.fromkeys(("height", "width", *_VIEW_OPTIONAL_FIELDS), int), "partners": list}
_PAIR_REQUIRED, _VIEW_REQUIRED = frozenset(_REQUIRED_FIELDS), frozenset(_VIEW_REQUIRED_FIELDS)


@dataclasses.dataclass(eq=False)
class PairRecord:
    """One training pair of views; the fields mirror the JSON record (see the module docstring)."""

    scene: str
    image1: str
    image2: str
    K1: np.ndarray
    K2: np.ndarray
    T_2_from_1: np.ndarray
    median_depth1: float
    median_depth2: float
    height: int
    width: int
    dataset: str
    num_points1: int | None = None
    num_points2: int | None = None

    def __post_init__(self) -> None:
        for name in ("K1", "K2", "T_2_from_1"):
            try:
                setattr(self, name, np.array(getattr(self, name), dtype=np.float64))
            except (TypeError, ValueError) as error:
                raise InputError(f"PairRecord.{name} is not a numeric matrix: {error}") from error

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PairRecord):
            return NotImplemented
        names = [field.name for field in dataclasses.fields(self)]
        return all(_same(getattr(self, name), getattr(other, name)) for name in names)

    def to_json(self, where: str = "PairRecord") -> dict:
        """The record as its JSON object: matrices as nested lists, absent optional fields left out.

        Args:
            where: how an error names the record (the manifest writer passes `pairs[i]`).

        Returns:
            A dict of plain Python values (numbers may still be non-finite; the caller's
            `json.dumps` decides whether that is allowed).

        Raises:
            InputError: when a matrix has the wrong shape.
        """
        return _to_json(self, _MATRIX_SIZES, _OPTIONAL_FIELDS, where)

    @classmethod
    def from_json(cls, item: object, where: str) -> PairRecord:
        """Parses one JSON record strictly: every required field, no unknown ones, the right types.

        Args:
            item: the decoded JSON value of the record.
            where: how errors name the record, e.g. `manifest.json: pairs[3]`.

        Raises:
            FormatError: naming `where`, the scene (when readable) and the field.
        """
        values = plain_fields(item, _PAIR_TYPES, _PAIR_REQUIRED)
        if values is not None:
            return cls(**values)
        item, where = record_object(item, _REQUIRED_FIELDS, _OPTIONAL_FIELDS, where)
        values = {}
        for name, value in item.items():
            at = f"{where}, field {name!r}"
            if name in ("scene", "image1", "image2", "dataset"):
                values[name] = expect(value, str, "a string", at)
            elif name in _MATRIX_SIZES:
                values[name] = matrix(value, _MATRIX_SIZES[name], at)
            elif name.startswith("median_depth"):
                values[name] = float(expect(value, (int, float), "a number", at))
            else:
                values[name] = expect(value, int, "an integer", at)
        return cls(**values)


@dataclasses.dataclass(eq=False)
class ViewRecord:
    """One view of a moving-camera scene with its candidate partners (version 2, see the module
    docstring)."""

    scene: str
    image: str
    K: np.ndarray
    cam_from_world: np.ndarray
    median_depth: float
    height: int
    width: int
    dataset: str
    partners: list[int]
    num_points: int | None = None

    def __post_init__(self) -> None:
        for name in _VIEW_MATRIX_SIZES:
            try:
                setattr(self, name, np.array(getattr(self, name), dtype=np.float64))
            except (TypeError, ValueError) as error:
                raise InputError(f"ViewRecord.{name} is not a numeric matrix: {error}") from error
        self.partners = [int(p) for p in self.partners]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ViewRecord):
            return NotImplemented
        return all(_same(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self))

    def to_json(self, where: str = "ViewRecord") -> dict:
        """The view as its JSON object (raises InputError for a matrix of the wrong shape)."""
        return _to_json(self, _VIEW_MATRIX_SIZES, _VIEW_OPTIONAL_FIELDS, where)

    @classmethod
    def from_json(cls, item: object, where: str) -> ViewRecord:
        """Parses one JSON view strictly, as `PairRecord.from_json` does a pair."""
        values = plain_fields(item, _VIEW_TYPES, _VIEW_REQUIRED)
        if values is not None:
            return cls(**values)
        item, where = record_object(item, _VIEW_REQUIRED_FIELDS, _VIEW_OPTIONAL_FIELDS, where)
        values = {}
        for name, value in item.items():
            at = f"{where}, field {name!r}"
            if name in ("scene", "image", "dataset"):
                values[name] = expect(value, str, "a string", at)
            elif name in _VIEW_MATRIX_SIZES:
                values[name] = matrix(value, _VIEW_MATRIX_SIZES[name], at)
            elif name == "median_depth":
                values[name] = float(expect(value, (int, float), "a number", at))
            elif name == "partners":
                expect(value, list, "an array of integers", at)
                values[name] = [expect(p, int, "an integer", f"{at}[{i}]") for i, p in enumerate(value)]
            else:
                values[name] = expect(value, int, "an integer", at)
        return cls(**values)


@dataclasses.dataclass
class Manifest:
    """A data set's list of pairs, and (version 2) its views with their candidate partners.
    `path` is the file it was read from (None if built in memory): a local path, or a URL
    (`rmd_tf.paths.RemotePath`) for a manifest in a bucket."""

    dataset: str
    pairs: list[PairRecord]
    path: Path | RemotePath | None = dataclasses.field(default=None, compare=False)
    views: list[ViewRecord] = dataclasses.field(default_factory=list)

    @property
    def root(self) -> Path | RemotePath | None:
        """The directory the image paths are relative to, when known."""
        return None if self.path is None else self.path.parent


def _to_json(record: PairRecord | ViewRecord, matrix_sizes: dict[str, int], optional: Sequence[str],
             where: str) -> dict:
    """A record's JSON object: matrices (of `matrix_sizes`) as nested lists, numpy scalars as
    Python numbers, absent `optional` fields left out (InputError for a matrix of the wrong shape)."""
    data = {}
    for field in dataclasses.fields(record):
        value = getattr(record, field.name)
        if isinstance(value, np.ndarray):
            size = matrix_sizes[field.name]
            if value.shape != (size, size):
                raise InputError(f"{where}.{field.name} must be {size}x{size}, got {value.shape}")
            value = value.tolist()
        elif isinstance(value, (np.integer, np.floating)):
            value = value.item()
        if value is not None or field.name not in optional:
            data[field.name] = value
    return data


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b)
    return a == b


# ------------------------------------------------------------------- reading
def read_manifest(path: str | os.PathLike) -> Manifest:
    """Reads a manifest file (a local path, or a URL such as gs://...) and checks its structure
    and field types (not the values).

    Raises:
        FormatError: naming the file (and the record index and field) for invalid JSON,
            another `format`, an unsupported `version`, missing, unknown or ill-typed fields.
        OSError: when the file cannot be read.
    """
    path = as_path(path).absolute()
    with _no_garbage_collection():
        return _read_manifest(path)


@contextlib.contextmanager
def _no_garbage_collection():
    """Python's cycle collector paused: reading a large manifest builds millions of containers,
    none of them in a cycle, and collecting while they pile up takes half the reading time."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _read_manifest(path: Path | RemotePath) -> Manifest:
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as error:
        raise FormatError(f"{path}: not UTF-8 text (byte {error.start})") from error
    except json.JSONDecodeError as error:
        where = f"{path}:{error.lineno}:{error.colno}"
        raise FormatError(f"{where}: invalid JSON: {error.msg}") from error
    if not isinstance(data, dict):
        raise FormatError(f"{path}: the top level must be a JSON object, got {json_type(data)}")
    if data.get("format") != FORMAT:
        raise FormatError(f"{path}: 'format' must be {FORMAT!r}, got {data.get('format')!r}")
    version = data.get("version")
    if type(version) is not int or version not in SUPPORTED_VERSIONS:
        supported = ", ".join(str(v) for v in SUPPORTED_VERSIONS)
        raise FormatError(
            f"{path}: unsupported manifest version {version!r}; supported: {supported}"
        )
    check_fields(data, _TOP_LEVEL_FIELDS, (_VIEWS_FIELD,) if version >= 2 else (), f"{path}")
    dataset = expect(data["dataset"], str, "a string", f"{path}: field 'dataset'")
    pairs = expect(data["pairs"], list, "an array", f"{path}: field 'pairs'")
    records = [PairRecord.from_json(item, f"{path}: pairs[{index}]") for index, item in enumerate(pairs)]
    views = expect(data.get(_VIEWS_FIELD, []), list, "an array", f"{path}: field 'views'")
    views = [ViewRecord.from_json(item, f"{path}: views[{index}]") for index, item in enumerate(views)]
    return Manifest(dataset, records, path, views)


# ------------------------------------------------------------------- writing
def write_manifest(path: str | os.PathLike, manifest: Manifest) -> None:
    """Writes `manifest` to `path` atomically: a temporary file beside it, then `os.replace`.

    An interrupted run leaves either the old file or the new one, never a truncated one.

    Raises:
        InputError: naming the record, when a matrix has the wrong shape or a number is
            not finite (the file would not be standard JSON).
    """
    write_text_atomic(path, manifest_text(manifest))


def manifest_text(manifest: Manifest) -> str:
    """The manifest file's text, one record per line (`write_manifest`; raises as it does)."""
    version = 2 if manifest.views else 1
    header = json.dumps({"format": FORMAT, "version": version, "dataset": manifest.dataset})
    lines = [_record_json(record, f"pairs[{index}]") for index, record in enumerate(manifest.pairs)]
    text = header[:-1] + ', "pairs": [\n' + ",\n".join(lines) + "\n]"
    if manifest.views:
        views = [_record_json(view, f"views[{index}]") for index, view in enumerate(manifest.views)]
        text += ', "views": [\n' + ",\n".join(views) + "\n]"
    return text + "}\n"


def _record_json(record: PairRecord | ViewRecord, where: str) -> str:
    data = record.to_json(where)
    try:
        return json.dumps(data, allow_nan=False, ensure_ascii=False)
    except (ValueError, TypeError) as error:
        raise InputError(f"{where} (scene {record.scene!r}) cannot be written: {error}") from error
