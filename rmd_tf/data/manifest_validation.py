"""Validation of manifests: every problem of every record, found in one pass.

`validate_manifest` checks values (finite, well-formed intrinsics and poses, μ > 0) and, when
asked, that each image exists, is an 8-bit colour image (RGB or palette PNG, colour JPEG) of the
record's size, and is not smaller than the training size. `require_valid` turns the problems into
one `ManifestError`. This module reads records of `rmd_tf.data.manifest`, which never imports it;
the command-line tool over it is `rmd_tf.data.validate_manifest`. The rules for a record's values
(one record, and all records at once) are `rmd_tf.data.value_checks`; duplicated and degenerate
pairs are `rmd_tf.data.pair_checks`.

Grayscale, 16-bit and alpha-channel images are problems rather than silently converted: in an
image slot they are almost always a mistake upstream (a depth map or mask in place of the photo,
a composited frame whose transparent pixels hold no colour), and the photometric loss would train
on them without complaint.
"""

from __future__ import annotations

import dataclasses
import os
import struct
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from rmd_tf.data.manifest import Manifest, PairRecord, ViewRecord
from rmd_tf.data.pair_checks import redundancy_problems
from rmd_tf.data.value_checks import (
    fast_join, is_int, pair_value_problems, passing_pairs, passing_views, path_problem, view_value_problems)
from rmd_tf.errors import FormatError, InputError
from rmd_tf.image_io import incomplete_image
from rmd_tf.paths import RemotePath, as_path

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@dataclasses.dataclass(frozen=True)
class Problem:
    """One thing wrong with a manifest; `index` and `scene` are None for manifest-wide problems."""

    index: int | None
    scene: str | None
    field: str
    message: str
    section: str = "pairs"  # what `index` counts in: "pairs", or "views" (version 2)

    def __str__(self) -> str:
        if self.index is None:
            return f"{self.field}: {self.message}"
        return f"{self.section}[{self.index}] (scene {self.scene!r}) {self.field}: {self.message}"


class ManifestError(FormatError):
    """A manifest has problems; `problems` lists all of them."""

    def __init__(self, problems: Sequence[Problem], source: Path | None = None):
        self.problems = list(problems)
        name = f"manifest {source}" if source else "manifest"
        lines = "\n".join(f"  {problem}" for problem in self.problems)
        super().__init__(f"{name} has {len(self.problems)} problem(s):\n{lines}")


def validate_manifest(
    manifest: Manifest,
    root: str | os.PathLike | None = None,
    check_images: bool = True,
    decode: bool = False,
    min_size: tuple[int, int] | None = None,
    image_sample: int | None = None,
    redundancy: bool = True,
) -> list[Problem]:
    """Checks every record and returns all problems found (empty when the manifest is valid).

    Args:
        manifest: what to check.
        root: directory the image paths are relative to; defaults to the manifest's own.
        check_images: check that each image exists, is not empty, is an 8-bit colour image
            and has the record's size. PNG sizes and pixel formats come from the file header
            (cheap); other formats are decoded.
        decode: decode every image fully, which also catches truncated files (slow).
        min_size: (H, W) training size; a record whose images are smaller in either
            dimension is a problem (they would be upsampled).
        image_sample: check at most this many distinct image files (`sampled_images`: spread
            evenly over the manifest, the same ones every time); None: every one. The values of
            every record are checked whatever this is.
        redundancy: also report duplicated and degenerate pairs and views (`rmd_tf.data.pair_checks`),
            which harm training; a tool that only reads the views (rmd-predict) leaves them out.

    Raises:
        InputError: when images are to be checked and no root is known.
    """
    root = as_path(root) if root is not None else manifest.root
    if check_images and root is None:
        raise InputError("validate_manifest needs root= to check images of an in-memory manifest")
    problems = []
    if not isinstance(manifest.dataset, str) or not manifest.dataset:
        problems.append(Problem(None, None, "dataset", "must be a non-empty string"))
    if not manifest.pairs:
        problems.append(Problem(None, None, "pairs", "the manifest has no pairs"))
    # Images shared by several records are read once; None marks one left out of the sample.
    checked: dict[str, str | tuple[int, int] | None] = {}
    if check_images and image_sample is not None:
        files = image_file_names(manifest, root)
        checked.update(dict.fromkeys(set(files) - set(sampled_images(files, image_sample))))
    file_of = _image_file_of(root)
    passing = passing_pairs(manifest.pairs)  # the rest get the per-record checks, which name their problems
    for index, record in enumerate(manifest.pairs):
        found = [] if passing[index] else pair_value_problems(record)
        if min_size is not None and _is_smaller(record, min_size):
            message = (
                f"images are {record.width}x{record.height} (WxH), smaller than the training size "
                f"{min_size[1]}x{min_size[0]}: train at a smaller --height/--width or drop the record"
            )
            found.append(("height", message))
        for name in ("image1", "image2"):
            messages = _image_problems(record, name, file_of, check_images, decode, checked)
            found += [(name, message) for message in messages]
        scene = record.scene if isinstance(record.scene, str) else None
        problems += [Problem(index, scene, field, message) for field, message in found]
    problems += _views_problems(manifest.views, file_of, check_images, decode, min_size, checked)
    return problems + (_redundancy(manifest) if redundancy else [])


def image_files(manifest: Manifest, root) -> list[Path | RemotePath]:
    """The distinct image files of the manifest's pairs, then views, in file order (root / path;
    malformed paths, which are value problems, left out)."""
    return [as_path(name) for name in image_file_names(manifest, root)]


def image_file_names(manifest: Manifest, root) -> list[str]:
    """`image_files` as strings, as problems name them (quicker: no path objects)."""
    relatives = [getattr(r, n) for r in manifest.pairs for n in ("image1", "image2")]
    relatives += [view.image for view in manifest.views]
    file_of = _image_file_of(as_path(root))
    return list(dict.fromkeys(file_of(r) for r in relatives if path_problem(r) is None))


def _image_file_of(root: Path | RemotePath | None) -> Callable[[str], str] | None:
    """str(root / relative) of a relative image path (None without a root)."""
    return None if root is None else fast_join(lambda relative: str(root / relative))


def sampled_images(files: Sequence, count: int) -> list:
    """At most `count` of `files`, evenly spaced from the first to the last (all when fewer)."""
    if count <= 0:
        return []
    if len(files) <= count:
        return list(files)
    return [files[i] for i in np.linspace(0, len(files) - 1, count).round().astype(int)]


def _redundancy(manifest: Manifest) -> list[Problem]:
    """Duplicated and degenerate pairs and views (`rmd_tf.data.pair_checks`), as problems."""
    found = []
    for section, index, field, message in redundancy_problems(manifest):
        scene = getattr(manifest, section)[index].scene
        found.append(Problem(index, scene if isinstance(scene, str) else None, field, message, section))
    return found


def _views_problems(views: Sequence[ViewRecord], file_of: Callable[[str], str] | None, check_images: bool,
                    decode: bool, min_size: tuple[int, int] | None, checked: dict) -> list[Problem]:
    """The problems of version 2's views: as a pair's fields, plus partners that name no other
    view of the scene."""
    position, per_scene = [], {}
    for view in views:
        position.append(per_scene.get(view.scene, 0))
        per_scene[view.scene] = position[-1] + 1
    problems = []
    passing = passing_views(views, position, per_scene)
    for index, view in enumerate(views):
        found = [] if passing[index] else view_value_problems(view, position[index], per_scene.get(view.scene, 0))
        if min_size is not None and _is_smaller(view, min_size):
            found.append(("height", f"image is {view.width}x{view.height} (WxH), smaller than the training size "
                                    f"{min_size[1]}x{min_size[0]}"))
        found += [("image", m) for m in _image_problems(view, "image", file_of, check_images, decode, checked)]
        scene = view.scene if isinstance(view.scene, str) else None
        problems += [Problem(index, scene, field, message, "views") for field, message in found]
    return problems


def require_valid(
    manifest: Manifest,
    root: str | os.PathLike | None = None,
    check_images: bool = True,
    min_size: tuple[int, int] | None = None,
) -> None:
    """Raises `ManifestError` listing every problem of `manifest`, if it has any."""
    problems = validate_manifest(manifest, root, check_images, min_size=min_size)
    if problems:
        raise ManifestError(problems, manifest.path)


def _image_problems(
    record: PairRecord | ViewRecord, name: str, file_of: Callable[[str], str] | None, check_images: bool,
    decode: bool, checked: dict[str, str | tuple[int, int] | None],
) -> list[str]:
    relative = getattr(record, name)
    problem = path_problem(relative)
    if problem or not check_images:
        return [problem] if problem else []
    file = file_of(relative)
    if file not in checked:
        checked[file] = _inspect_image(as_path(file), decode)
    result = checked[file]
    if result is None:  # not in the sample (`image_sample`)
        return []
    if isinstance(result, str):
        return [result]
    width, height = result
    if is_int(record.height) and is_int(record.width):
        if (width, height) != (record.width, record.height):
            expected = f"{record.width}x{record.height}"
            return [f"image is {width}x{height} (WxH) on disk, the record says {expected}: {file}"]
    return []


def _inspect_image(file: Path, decode: bool) -> str | tuple[int, int]:
    """The (width, height) of the image at `file`, or what is wrong with it; an image that is
    decoded (with `decode`, or not a PNG) must also be whole (`rmd_tf.image_io.incomplete_image`)."""
    if not file.exists():
        return f"file does not exist: {file}"
    if not file.is_file():
        return f"not a regular file: {file}"
    if _size(file) == 0:
        return f"file is empty (0 bytes): {file}"
    header = None if decode else _png_header(file)
    if header is not None:
        width, height, bit_depth, colour_type = header
        kind = _PNG_COLOUR_TYPES.get(colour_type)
        if kind is None:
            return f"PNG header has an invalid colour type {colour_type}: {file}"
    else:
        if cut := incomplete_image(file):  # OpenCV would fill the rows of a JPEG cut short with grey
            return f"{cut}: {file}"
        image = _decode(file)
        if image is None:
            return f"cannot be decoded as an image: {file}"
        height, width = image.shape[:2]
        bit_depth = 8 * image.dtype.itemsize
        channels = 1 if image.ndim == 2 else image.shape[2]
        kind = {1: "grayscale", 2: "grayscale with alpha", 3: "RGB", 4: "RGBA"}.get(channels, "?")
    if kind not in ("RGB", "palette") or bit_depth != 8:
        return (
            f"is {bit_depth}-bit {kind}; training reads 8-bit colour (RGB) images (a depth "
            f"map or mask in an image slot? if it is the photo, convert it): {file}"
        )
    return (width, height)


def _size(file) -> int:
    return file.stat_size() if isinstance(file, RemotePath) else file.stat().st_size


def _decode(file) -> np.ndarray | None:
    """The image as OpenCV reads it (unchanged channels and depth), None when it does not decode."""
    if isinstance(file, RemotePath):
        return cv2.imdecode(np.frombuffer(file.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
    return cv2.imread(str(file), cv2.IMREAD_UNCHANGED)


# PNG IHDR colour types and what they hold.
_PNG_COLOUR_TYPES = {0: "grayscale", 2: "RGB", 3: "palette", 4: "grayscale with alpha", 6: "RGBA"}


def _png_header(file: Path) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) from a PNG header; None for other formats or a broken header."""
    with file.open("rb") as handle:
        head = handle.read(26)
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", head[16:24])
    if not (width and height):
        return None
    bit_depth = head[24] if head[25] != 3 else 8  # palette entries are 8-bit RGB whatever the index depth
    return width, height, bit_depth, head[25]


def _is_smaller(record: PairRecord, min_size: tuple[int, int]) -> bool:
    if not (is_int(record.height) and is_int(record.width)):
        return False  # reported as a value problem
    return record.height < min_size[0] or record.width < min_size[1]
