"""Running a TFLite or ONNX export without TensorFlow: numpy, and onnxruntime or LiteRT.

An export (`rmd_tf.export.deploy`) holds the network alone at its trained size h x w; the
SavedModel's resizing and scale transform are done here in numpy, with the same arithmetic
as TensorFlow's kernels, so that the depth equals the SavedModel's (tests/export/test_runtime.py
compares them on the Middlebury image):

    1. the image [H, W, 3] is resized to h x w as `tf.image.resize(..., antialias=True)` does
       (ScaleAndTranslate with a triangle kernel widened by the downscale factor);
    2. the file gives D_rel [1, h, w, 1];
    3. D_rel is resized back to H x W as `tf.image.resize` does (bilinear, half-pixel centres);
    4. relative depth = exp(clip(D_rel, -20, 20)); depth = μ · relative depth.

Each resize is two small matrices of weights, one per axis: output = W_rows · image · W_colsᵀ.

Runtimes: onnxruntime for .onnx (the "onnx" extra), LiteRT (`ai-edge-litert`, the "litert"
extra) for .tflite. Neither imports TensorFlow.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

import numpy as np

from rmd_tf.cli import one_line
from rmd_tf.errors import FormatError, InputError

# These restate rmd_tf.export.deploy's and rmd_tf.model.scale's constants, which import TensorFlow;
# tests/export/test_runtime.py checks that they agree.
METADATA_FILE = "rmd_tf_export.json"
MODEL_FILES = {"tflite": "model.tflite", "onnx": "model.onnx"}
INPUT_NAME = "image"
OUTPUT_NAME = "log_relative_depth"
RELATIVE_DEPTH_LIMIT = 20.0
#: The package each format's runtime comes from, and the extra that installs it.
RUNTIME_PACKAGES = {"onnx": ("onnxruntime", "onnx"), "tflite": ("ai_edge_litert", "litert")}


@lru_cache(maxsize=32)
def resize_weights(in_size: int, out_size: int, antialias: bool) -> np.ndarray:
    """The [out_size, in_size] float32 weights of TensorFlow's bilinear resize along one axis.

    Output pixel i samples the input at (i + 0.5) · in_size / out_size (half-pixel centres);
    input pixel j weighs max(0, 1 - |j + 0.5 - sample| / s), with s = the downscale factor when
    `antialias` and it is > 1 (ScaleAndTranslate's triangle kernel), else 1 (ResizeBilinear).
    Pixels past the border do not exist, so each row is normalised to sum 1: at the border the
    nearest pixel is repeated, as both kernels do. The arithmetic is float32 in the kernels'
    order, so that the sample positions round as theirs do (float64 positions differ by up to
    1e-5 of a pixel at 741 pixels).
    """
    if in_size < 1 or out_size < 1:
        raise InputError(f"cannot resize {in_size} pixels to {out_size}")
    f32 = np.float32
    centres = np.arange(out_size, dtype=f32) + f32(0.5)
    if not antialias:  # ResizeBilinear: in = (i + 0.5) · scale - 0.5, lerp = in - floor(in)
        position = centres * (f32(in_size) / f32(out_size)) - f32(0.5)
        lower = np.floor(position)
        lerp = position - lower
        weights = np.zeros((out_size, in_size), f32)
        rows = np.arange(out_size)
        np.add.at(weights, (rows, np.clip(lower, 0, in_size - 1).astype(int)), f32(1) - lerp)
        np.add.at(weights, (rows, np.clip(np.ceil(position), 0, in_size - 1).astype(int)), lerp)
        return weights
    # ScaleAndTranslate: scale = out / in as a float32 tensor, inverted in the kernel.
    inverse_scale = f32(1.0 / float(f32(out_size) / f32(in_size)))
    one_over_kernel_scale = f32(1) / max(inverse_scale, f32(1))
    sample = centres * inverse_scale
    offset = (np.arange(in_size, dtype=f32)[None, :] + f32(0.5) - sample[:, None]) * one_over_kernel_scale
    weights = np.maximum(f32(0), f32(1) - np.abs(offset))
    return weights / weights.sum(axis=1, keepdims=True, dtype=f32)


def resize(images: np.ndarray, height: int, width: int, antialias: bool = False) -> np.ndarray:
    """`tf.image.resize(images, [height, width], antialias=antialias)` (bilinear) in numpy.

    Args:
        images: [B, H, W, C] float.

    Returns:
        [B, height, width, C] float32.
    """
    images = np.asarray(images, np.float32)
    if images.ndim != 4:
        raise InputError(f"images must be [B, H, W, C], got shape {images.shape}")
    rows = resize_weights(images.shape[1], height, antialias)
    cols = resize_weights(images.shape[2], width, antialias)
    return np.einsum("ih,bhwc,jw->bijc", rows, images, cols, optimize=True).astype(np.float32)


def median_of_positive(sparse_depth: np.ndarray) -> np.ndarray:
    """μ [B]: the median of the positive samples of each of `sparse_depth` [B, H, W] (0 = none).

    Raises:
        InputError: an image has no positive sample.
    """
    rows = np.asarray(sparse_depth, np.float32).reshape(len(sparse_depth), -1)
    medians = []
    for index, row in enumerate(rows):
        positive = row[row > 0]
        if not positive.size:
            raise InputError(f"sparse depth of image {index} has no positive sample")
        medians.append(np.median(positive))
    return np.asarray(medians, np.float32)


def scale_transform(log_relative_depth: np.ndarray, median_depth: np.ndarray | None = None) -> np.ndarray:
    """exp(clip(D_rel, ±20)), times μ [B] when given: `rmd_tf.model.scale.scale_transform` in numpy."""
    depth = np.exp(np.clip(np.asarray(log_relative_depth, np.float32), -RELATIVE_DEPTH_LIMIT, RELATIVE_DEPTH_LIMIT))
    if median_depth is None:
        return depth
    median_depth = np.asarray(median_depth, np.float32).reshape(-1)
    if not (np.all(np.isfinite(median_depth)) and np.all(median_depth > 0)):
        raise InputError(f"median_depth must be finite and > 0, got {median_depth.tolist()}")
    return depth * median_depth[:, None, None, None]


def runtime_available(model_format: str) -> str:
    """"" when `model_format`'s runtime is installed, else the message saying how to install it."""
    package, extra = RUNTIME_PACKAGES[model_format]
    import importlib.util  # noqa: PLC0415

    if importlib.util.find_spec(package) is not None:
        return ""
    return f"a .{model_format} model needs {package}, not installed: pip install \".[{extra}]\""


def export_format(path: str | os.PathLike) -> str | None:
    """"onnx" or "tflite" for an export folder or a bare model file of that kind; None for anything
    else (a SavedModel folder, a run folder, a missing path).

    Raises:
        FormatError: a folder without saved_model.pb whose METADATA_FILE does not parse or names
            no ONNX or TFLite file (a damaged export: it would otherwise pass for a foreign folder).
    """
    path = Path(path)
    if path.is_file():
        return {".onnx": "onnx", ".tflite": "tflite"}.get(path.suffix.lower())
    info = path / METADATA_FILE
    if not path.is_dir() or not info.is_file() or (path / "saved_model.pb").exists():
        return None
    try:
        model_format = json.loads(info.read_text(encoding="utf-8")).get("format")
    except (OSError, ValueError, AttributeError) as error:
        raise FormatError(f"{info}: does not parse as an export's metadata (truncated or damaged?): {error}") from error
    if model_format not in MODEL_FILES:
        raise FormatError(f"{info}: \"format\" is {model_format!r}, not one of {sorted(MODEL_FILES)}, and the "
                          "folder has no saved_model.pb")
    return model_format


class FixedSizeDepth:
    """A TFLite or ONNX export run on images of any size, as the SavedModel's signatures do."""

    def __init__(self, path: str | os.PathLike):
        """Loads an export folder (`rmd_tf.export.deploy.export_fixed_size`) or a bare .onnx/.tflite file.

        A bare file's trained size is read from its input's shape [1, h, w, 3].

        Raises:
            FormatError: naming the folder or file when it is not a TFLite or ONNX export of
                rmd_tf, or does not load (truncated, damaged).
            InputError: its runtime package is not installed.
        """
        path = Path(path)
        if path.is_file():
            model_file, self.format, size = path, export_format(path), None
            if self.format is None:
                raise FormatError(f"{path}: not a .onnx or .tflite file")
        else:
            try:
                info = json.loads((path / METADATA_FILE).read_text(encoding="utf-8"))
                self.format, size = info["format"], (int(info["height"]), int(info["width"]))
                model_file = path / MODEL_FILES[self.format]
            except (OSError, ValueError, KeyError, TypeError) as error:
                raise FormatError(f"{path}: not a TFLite or ONNX export of rmd_tf ({METADATA_FILE}: {error})") from error
        if problem := runtime_available(self.format):
            raise InputError(problem)
        self._run, shape = _RUNNERS[self.format](model_file)
        if len(shape) != 4 or shape[0] not in (1, None) or shape[3] != 3 or None in shape[1:3]:
            raise FormatError(f"{model_file}: input {INPUT_NAME!r} is {shape}, not [1, height, width, 3]")
        if size is not None and tuple(shape[1:3]) != size:
            raise FormatError(f"{model_file}: input is {shape[1]}x{shape[2]}, {METADATA_FILE} says {size[0]}x{size[1]}")
        self.height, self.width = int(shape[1]), int(shape[2])
        self.path = model_file

    def run_at_trained_size(self, image: np.ndarray) -> np.ndarray:
        """The file itself: D_rel [1, height, width, 1] of `image` [1, height, width, 3] float32."""
        return self._run(np.ascontiguousarray(image, np.float32))

    def log_relative_depth(self, images) -> np.ndarray:
        """D_rel [B, H, W, 1] float32 of `images` [B, H, W, 3] (float, RGB in [0, 1], any size)."""
        images = np.asarray(images, np.float32)
        if images.ndim != 4 or images.shape[-1] != 3:
            raise InputError(f"images must be [B, H, W, 3], got shape {images.shape}")
        resized = resize(images, self.height, self.width, antialias=True)
        log_relative = np.concatenate([self.run_at_trained_size(resized[i : i + 1]) for i in range(len(resized))])
        return resize(log_relative, images.shape[1], images.shape[2])

    def relative_depth(self, images) -> np.ndarray:
        """exp(D_rel) [B, H, W, 1]: the SavedModel's `serving_default`."""
        return scale_transform(self.log_relative_depth(images))

    def depth(self, images, median_depth) -> np.ndarray:
        """μ · exp(D_rel) [B, H, W, 1] for μ = `median_depth` [B]: `with_median_depth`'s `depth`."""
        return scale_transform(self.log_relative_depth(images), median_depth)


def _load_error(path: Path, error: Exception) -> FormatError:
    return FormatError(f"{path}: cannot load the model (truncated or damaged?): {one_line(error, 300)}")


def _onnx_runner(path: Path) -> tuple[Callable[[np.ndarray], np.ndarray], list]:
    import onnxruntime  # noqa: PLC0415  (optional: the "onnx" extra)

    options = onnxruntime.SessionOptions()
    options.log_severity_level = 3  # errors only: its warnings about unused initialisers are noise here
    try:
        session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime raises its own pybind11 types (InvalidProtobuf, Fail, ...)
        raise _load_error(path, error) from error
    inputs, outputs = {i.name: i for i in session.get_inputs()}, [o.name for o in session.get_outputs()]
    if INPUT_NAME not in inputs or OUTPUT_NAME not in outputs:
        raise FormatError(f"{path}: not an rmd_tf export (inputs {sorted(inputs)}, outputs {outputs}; "
                          f"expected {INPUT_NAME!r} -> {OUTPUT_NAME!r})")
    shape = [dim if isinstance(dim, int) else None for dim in inputs[INPUT_NAME].shape]
    return (lambda image: session.run([OUTPUT_NAME], {INPUT_NAME: image})[0]), shape


def _tflite_runner(path: Path) -> tuple[Callable[[np.ndarray], np.ndarray], list]:
    from ai_edge_litert.interpreter import Interpreter  # noqa: PLC0415  (optional: the "litert" extra)

    try:
        interpreter = Interpreter(model_path=str(path), num_threads=len(os.sched_getaffinity(0)))
        signature = interpreter.get_signature_runner()
    except Exception as error:  # LiteRT raises ValueError or RuntimeError with the flatbuffer's problem
        raise _load_error(path, error) from error
    details = interpreter.get_signature_list()
    names = next(iter(details.values()), {"inputs": [], "outputs": []})
    if INPUT_NAME not in names["inputs"] or OUTPUT_NAME not in names["outputs"]:
        raise FormatError(f"{path}: not an rmd_tf export (signature {details}; expected {INPUT_NAME!r} -> {OUTPUT_NAME!r})")
    shape = [int(dim) for dim in signature.get_input_details()[INPUT_NAME]["shape"]]
    return (lambda image: signature(**{INPUT_NAME: image})[OUTPUT_NAME]), shape


_RUNNERS = {"tflite": _tflite_runner, "onnx": _onnx_runner}
