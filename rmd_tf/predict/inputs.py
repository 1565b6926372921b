"""What `rmd-predict` reads: images, folders, videos or a manifest's views, and sparse depth.

Everything that can be checked before the model loads is checked here (`input_files`,
`check_output_dir`, `check_sparse_depth`, `manifest_views`), so a wrong input costs no model
load and writes nothing. An image that turns out unreadable while predicting becomes a `Frame`
with an error: reported and skipped.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from absl import flags

from rmd_tf.data.manifest import read_manifest
from rmd_tf.data.manifest_validation import ManifestError, validate_manifest
from rmd_tf.devkits.frames import IMAGE_SUFFIXES, image_files, is_video, read_bgr, video_frames, video_size
from rmd_tf.errors import FormatError, InputError
from rmd_tf.image_io import header_size, read_sparse_depth, require_complete_image

FLAGS = flags.FLAGS
#: Data sets whose μ is in metres (a stereo rig's known baseline, or rendered); a COLMAP
#: reconstruction's units are its own ("SfM units").
METRIC_DATASETS = {"kitti": "m", "synthetic": "m"}


def size_problem(path: Path) -> str:
    """Why an image or video is too large to decode ("" when it is not), from its header."""
    size = video_size(path) if is_video(path) else header_size(path)
    if size is None or size[0] * size[1] <= FLAGS.max_image_pixels:
        return ""
    return (f"{path}: {size[0]}x{size[1]} pixels ({size[0] * size[1] / 1e6:.0f} MP) is over "
            f"--max_image_pixels={FLAGS.max_image_pixels}")


def input_files(source: Path) -> list[Path]:
    """The image files to predict (a video is [source]); checked before the model loads.

    Raises:
        FormatError: the input does not exist, is a folder without images, is an image or a video
            over --max_image_pixels, is an image cut short, or is a video whose first frame cannot
            be read.
    """
    if source.is_dir():
        files = image_files(source)
        if not files:
            raise FormatError(f"{source}: no images ({', '.join(IMAGE_SUFFIXES)})")
        return files
    if source.is_file():
        if problem := size_problem(source):
            raise FormatError(problem)
        if is_video(source):
            next(video_frames(source, 0.0), None)  # raises FormatError for an unreadable video
        else:
            require_complete_image(source)
        return [source]
    raise FormatError(f"{source}: no such image, folder or video")


def check_output_dir(output_dir: Path, source: Path, files: list[Path]) -> None:
    """Refuses an output folder where the outputs would replace or mix with the inputs.

    The visualisations are .png files: in the input folder they could overwrite an input and a
    rerun would read them as inputs.

    Raises:
        InputError: `output_dir` is a file, the input folder, inside it, or holds an input file.
    """
    if output_dir.exists() and not output_dir.is_dir():
        raise InputError(f"--output_dir={output_dir}: exists and is not a folder")
    out = output_dir.resolve()
    if source.is_dir() and out.is_relative_to(source.resolve()):
        where = "is the input folder" if out == source.resolve() else "is inside the input folder"
        raise InputError(f"--output_dir={output_dir} {where} {source}: choose a folder apart from the inputs")
    for path in files:
        if out in (path.absolute().parent.resolve(), path.resolve().parent):
            raise InputError(f"--output_dir={output_dir} holds the input {path}: "
                             "choose a folder apart from the inputs")


def sparse_depth_keys(source: Path, files: list[Path]) -> list[str]:
    """The file stems looked up in a sparse-depth folder, one per image or video frame."""
    if is_video(source):
        return [f"frame_{index:06d}" for index, _ in video_frames(source, FLAGS.video_fps)]
    return [path.stem for path in files]


def check_sparse_depth(source: Path, files: list[Path]) -> None:
    """Reads every sparse-depth file and checks it against its image's size (from the header).

    Raises:
        FormatError: --sparse_depth_file is missing, is a folder lacking an input's file (or
            whose stems are ambiguous), or names a file `read_sparse_depth` refuses.
    """
    if not FLAGS.sparse_depth_file:
        return
    folder = Path(FLAGS.sparse_depth_file)
    if not folder.exists():
        raise FormatError(f"{folder}: no such sparse-depth file or folder")
    video = is_video(source)
    sizes = {source.name: video_size(source)} if video else {path.name: header_size(path) for path in files}
    shapes = {name: (size[1], size[0]) for name, size in sizes.items() if size is not None}  # (H, W)
    if not folder.is_dir():
        shape = read_sparse_depth(folder).shape
        for name, size in shapes.items():
            if size != shape:
                raise FormatError(f"{folder}: sparse depth is {shape}, the image {name} is {size}")
        return
    keys = sparse_depth_keys(source, files)
    shared = sorted({key for key in keys if keys.count(key) > 1})
    if shared:
        raise FormatError(f"{folder}: inputs share the stem(s) {', '.join(shared)}: whose <stem>.npy is which "
                          "is ambiguous; rename them")
    missing = [key for key in keys if not (folder / f"{key}.npy").is_file()]
    if missing:
        listed = ", ".join(f"{key}.npy" for key in missing[:10]) + (", ..." if len(missing) > 10 else "")
        raise FormatError(f"{folder}: no sparse depth for {len(missing)} of {len(keys)} input(s): {listed}")
    for key, name in zip(keys, [source.name] * len(keys) if video else [path.name for path in files]):
        read_sparse_depth(folder / f"{key}.npy", shapes.get(name))


@dataclass
class Frame:
    """One image to predict: its output name, its sparse-depth stem, and the pixels or why not."""

    name: str  # outputs are <name>.npy and <name>.png (a manifest's: the image's path under its folder)
    key: str
    image: np.ndarray | None  # RGB uint8 [H, W, 3]
    error: str = ""
    median_depth: float | None = None  # μ of this image (a manifest's view), else --median_depth or none
    K: np.ndarray | None = None  # [3, 3] at the image's size, from a manifest
    unit: str | None = None  # the unit of a manifest's μ (its colour bar's label)


def input_images(source: Path) -> Iterator[Frame]:
    """Every input image or video frame; one that cannot be read or is too large has an error."""
    if is_video(source):
        for index, frame in video_frames(source, FLAGS.video_fps):
            rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            yield Frame(f"{source.name}.{index:06d}", f"frame_{index:06d}", rgb)
        return
    for path in input_files(source):
        if problem := size_problem(path):
            yield Frame(path.name, path.stem, None, problem)
            continue
        try:
            image = read_bgr(path)  # refuses a file cut short
        except FormatError as error:
            yield Frame(path.name, path.stem, None, str(error))
        else:
            yield Frame(path.name, path.stem, cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def sparse_depth_for(key: str, shape: tuple[int, int]) -> np.ndarray | None:
    """The sparse depth samples [H, W] of one image, or None without --sparse_depth_file.

    Raises:
        FormatError: the file changed since `check_sparse_depth` and `read_sparse_depth` refuses it.
    """
    if not FLAGS.sparse_depth_file:
        return None
    path = Path(FLAGS.sparse_depth_file)
    return read_sparse_depth(path / f"{key}.npy" if path.is_dir() else path, shape)


@dataclass(frozen=True)
class ManifestView:
    """One distinct image of a manifest with its intrinsics K [3, 3] and μ, at (height, width)."""

    image: str  # as the manifest writes it: a relative POSIX path under the manifest's folder
    path: Path
    K: np.ndarray
    median_depth: float
    height: int
    width: int
    dataset: str  # the record's source data set ("kitti", "mannequin", "synthetic", ...)


def manifest_views(path: str | Path) -> list[ManifestView]:
    """Every distinct image of the manifest at `path` (its views, else its pairs' images), in file order.

    Every record's values are checked as `rmd-validate-manifest` checks them (`validate_manifest`:
    finite intrinsics that fit the image, μ > 0, paths inside the manifest's folder; duplicated
    pairs, which harm training only, are let through); the images themselves are read
    when predicted, and one missing, damaged or not of the record's size is reported and skipped.

    Raises:
        FormatError: the file is not a manifest, a record's values are wrong (`ManifestError`, all
            problems listed), or one image is given two different K or μ by two records.
    """
    manifest = read_manifest(path)
    problems = validate_manifest(manifest, check_images=False, redundancy=False)
    if problems:
        raise ManifestError(problems, manifest.path)
    entries = [(f"pairs[{index}]", getattr(record, f"image{number}"), getattr(record, f"K{number}"),
                getattr(record, f"median_depth{number}"), record)
               for index, record in enumerate(manifest.pairs) for number in ("1", "2")]
    entries += [(f"views[{index}]", view.image, view.K, view.median_depth, view)
                for index, view in enumerate(manifest.views)]
    views: dict[str, ManifestView] = {}
    root = Path(str(manifest.root))
    for where, image, K, median_depth, record in entries:
        view = ManifestView(image, root / image, K, float(median_depth), record.height, record.width, record.dataset)
        first = views.setdefault(image, view)
        if first is not view and not (np.isclose(first.median_depth, view.median_depth, rtol=1e-6)
                                      and np.allclose(first.K, view.K, rtol=1e-6, atol=0)
                                      and (first.height, first.width) == (view.height, view.width)):
            raise FormatError(f"{manifest.path}: {where} gives {image} another K, μ or size than an earlier record "
                              f"(μ {view.median_depth:g} vs {first.median_depth:g}): which is right is unknown")
    return list(views.values())  # not empty: a manifest without pairs is a problem above


def manifest_frames(views: list[ManifestView]) -> Iterator[Frame]:
    """The frames of `manifest_views`, each with its μ and K; one unreadable or not of its record's
    size has an error (its K would not fit)."""
    for view in views:
        frame = Frame(view.image, Path(view.image).stem, None, median_depth=view.median_depth, K=view.K,
                      unit=METRIC_DATASETS.get(view.dataset, "SfM units"))
        if problem := size_problem(view.path):
            frame.error = problem
        else:
            try:
                bgr = read_bgr(view.path)
            except FormatError as error:
                frame.error = str(error)
            else:
                if bgr.shape[:2] != (view.height, view.width):
                    frame.error = (f"{view.path}: {bgr.shape[1]}x{bgr.shape[0]} pixels, the manifest says "
                                   f"{view.width}x{view.height} (its K is for that size)")
                else:
                    frame.image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        yield frame
