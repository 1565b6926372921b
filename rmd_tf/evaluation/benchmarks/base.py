"""What every benchmark reader produces, and how the evaluator consumes it.

A reader turns a data set as its authors distribute it into `Sample`s:
the network input (already cropped where the protocol crops the image), the
ground-truth depth on its own grid, the pixels the protocol evaluates, and K.
The `Protocol` says the rest: the depth range, whether predictions are
median-scaled, and how a prediction is brought onto the ground-truth grid.

Readers list their samples without reading them (`names`), and read one at a
time (`load`), so a bad file costs one sample: `load` raises `FormatError`
naming the file, and the evaluator stops or skips it (`--skip_bad`).
"""

from __future__ import annotations

import abc
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from rmd_tf.errors import FormatError, InputError

RESIZE_MODES = {"bilinear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How a benchmark is scored.

    Attributes:
        min_depth, max_depth: ground truth outside (min_depth, max_depth) is
            ignored and predictions are clamped to [min_depth, max_depth]
            (max_depth None: no upper bound).
        median_scaling: scale each prediction by median(gt) / median(pred)
            over the evaluated pixels (Zhou et al.) before scoring.
        resize: how a prediction at image size is resampled to the
            ground-truth grid when the two differ ("bilinear" or "nearest").
    """

    min_depth: float = 1e-3
    max_depth: float | None = None
    median_scaling: bool = True
    resize: str = "bilinear"

    def __post_init__(self):
        if self.resize not in RESIZE_MODES:
            raise InputError(f"resize must be one of {sorted(RESIZE_MODES)}, got {self.resize!r}")
        if not self.min_depth > 0 or (self.max_depth is not None and not self.max_depth > self.min_depth):
            raise InputError(f"need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")


@dataclasses.dataclass(frozen=True)
class Sample:
    """One test image with its ground truth.

    Attributes:
        name: stable identifier, unique within the benchmark (a CSV row key).
        image: RGB uint8 [H, W, 3], the network input.
        depth: float32 [h, w] ground-truth depth in metres, 0 where unknown.
            (h, w) may differ from (H, W) (Make3D's laser grid); the
            prediction is then resampled onto it with `Protocol.resize`.
        mask: bool [h, w], the pixels the protocol evaluates: known depth and
            inside the protocol's crop. The depth range is applied on top.
        K: intrinsics [3, 3] of `image`, or None where the data set has none.
    """

    name: str
    image: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray | None = None

    def __post_init__(self):
        if self.image.dtype != np.uint8 or self.image.ndim != 3 or self.image.shape[2] != 3:
            raise InputError(f"{self.name}: image must be uint8 [H, W, 3], got {self.image.dtype} "
                             f"{self.image.shape}")
        if self.depth.ndim != 2 or self.mask.shape != self.depth.shape or self.mask.dtype != bool:
            raise InputError(f"{self.name}: depth {self.depth.shape} and bool mask {self.mask.shape} "
                             "must be equal 2-D grids")


class Benchmark(abc.ABC):
    """A test set: `names()` lists it, `load(name)` reads one sample."""

    #: registry key and the name used in tables, e.g. "kitti_eigen".
    key: str = ""
    #: the title of the paper's table this benchmark appears in.
    title: str = ""

    def __init__(self, protocol: Protocol):
        self.protocol = protocol

    @abc.abstractmethod
    def names(self) -> list[str]:
        """Every sample in evaluation order. Cheap: reads at most index files.

        Raises:
            FormatError: an index file (split list, association) is missing or malformed.
        """

    @abc.abstractmethod
    def load(self, name: str) -> Sample:
        """The sample `name`.

        Raises:
            FormatError: naming the file that is missing or malformed.
        """

    def __len__(self) -> int:
        return len(self.names())


def require_file(path: Path, what: str) -> Path:
    """`path` if it is a non-empty file, else a FormatError saying what was expected there."""
    if not path.is_file():
        raise FormatError(f"{path}: missing ({what})")
    if path.stat().st_size == 0:
        raise FormatError(f"{path}: empty file ({what})")
    return path


def read_image_uint8(path: Path) -> np.ndarray:
    """RGB uint8 [H, W, 3] from any image file OpenCV reads (16-bit scaled down, alpha dropped)."""
    require_file(path, "image")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FormatError(f"{path}: not a readable image")
    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise FormatError(f"{path}: unsupported image type {image.dtype}")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth_png(path: Path, scale: float) -> np.ndarray:
    """float32 metres from a 16-bit single-channel PNG storing depth * scale (0 = unknown)."""
    require_file(path, "16-bit depth PNG")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FormatError(f"{path}: not a readable PNG")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise FormatError(f"{path}: expected a 16-bit single-channel depth PNG, got {raw.dtype} "
                          f"with shape {raw.shape}")
    return raw.astype(np.float32) / np.float32(scale)


def resize_to(prediction: np.ndarray, shape: tuple[int, int], mode: str) -> np.ndarray:
    """`prediction` [H, W] resampled to `shape` (h, w) with the protocol's interpolation."""
    if prediction.shape == tuple(shape):
        return prediction
    return cv2.resize(prediction.astype(np.float32), (shape[1], shape[0]), interpolation=RESIZE_MODES[mode])
