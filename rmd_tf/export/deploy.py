"""Fixed-size exports for deployment: TFLite and ONNX, and running them on images of any size.

The SavedModel (`rmd_tf.export.saved_model`) resizes inside its graph with an antialiased resize
(ScaleAndTranslate), which TFLite has no kernel for. These exports leave the resizing outside and
hold only the network, float32 (no quantization), at the run's trained size h x w:

    input  `image`: float32 [1, h, w, 3], RGB in [0, 1], NHWC (batch 1)
    output `log_relative_depth`: D_rel float32 [1, h, w, 1], the log of relative depth

The output is D_rel rather than exp(D_rel) because the SavedModel resizes depth back in log space.
For an image of any size H x W, the SavedModel's `serving_default` is, outside the file:

    1. resize the image to h x w, bilinear and antialiased: `tf.image.resize(image, [h, w], antialias=True)`;
    2. run the file;
    3. resize D_rel to H x W, bilinear with half-pixel centres: `tf.image.resize(d_rel, [H, W])`;
    4. relative depth = exp(clip(D_rel, -20, 20)); real depth = μ · relative depth
       (the scale transform, `rmd_tf.model.scale`).

`FixedSizeDepth` does exactly that, so rmd_tf users get the SavedModel's depth from either file.
An export is a folder holding the model file and `rmd_tf_export.json`, which states the above.
The TFLite file uses builtin operators only (no TF Select), so the plain TFLite runtime runs it.
ONNX needs the optional packages tf2onnx and onnxruntime (`pip install ".[onnx]"`).
`export_fixed_size` converts in a child process, from a SavedModel of the network
(`rmd_tf.export.conversion`): `rmd-export` then peaks at 2.4 GiB at 256 x 512, against 5.1 GiB
(TFLite) and 10.0 GiB (ONNX) for `tflite_bytes` and `onnx_bytes`, which convert a tf.function
in this process.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import keras
import numpy as np
import tensorflow as tf
from tensorflow.python.framework.convert_to_constants import convert_variables_to_constants_v2

from rmd_tf.errors import InputError
from rmd_tf.export.conversion import ONNX_OPSET, convert_in_child, save_network
from rmd_tf.export import runtime
from rmd_tf.export.runtime import INPUT_NAME, MODEL_FILES, OUTPUT_NAME
from rmd_tf.export.saved_model import METADATA_FILE
from rmd_tf.model import check_input_size
from rmd_tf.model.scale import RELATIVE_DEPTH_LIMIT

__all__ = ["FixedSizeDepth", "MODEL_FILES", "describe", "export_fixed_size", "fixed_size_function", "onnx_bytes",
           "tflite_bytes"]
# Largest |ΔD_rel| allowed between a converted file and the Keras model on a probe image (a
# relative-depth error of 0.1 %); the float32 conversions measure ~3e-7. Guards against a converter
# that silently drops the weights, as TFLite's does for unfrozen Keras 3 variables (NaN output).
CONVERSION_TOLERANCE = 1e-3

TO_ANY_SIZE = (
    "resize the RGB image in [0, 1] to height x width with tf.image.resize(image, [height, width], "
    "antialias=True); run the file; resize log_relative_depth (D_rel) back to the image size with "
    "tf.image.resize (bilinear, half-pixel centres); relative depth = exp(clip(D_rel, "
    f"-{RELATIVE_DEPTH_LIMIT:g}, {RELATIVE_DEPTH_LIMIT:g})), real depth = median_depth * relative depth. "
    "rmd_tf.export.deploy.FixedSizeDepth does this."
)


def fixed_size_function(model: keras.Model, height: int, width: int) -> tf.types.experimental.PolymorphicFunction:
    """The network from `image` [1, height, width, 3] to {`log_relative_depth`: D_rel [1, height, width, 1]},
    with the weights frozen into constants (a tf.function with that one input signature)."""
    check_input_size(height, width)
    spec = tf.TensorSpec([1, height, width, 3], tf.float32, name=INPUT_NAME)

    @tf.function(input_signature=[spec])
    def network(image):
        return tf.cast(model(image, training=False)[0], tf.float32)

    # Frozen here: the TFLite converter given the Keras 3 variables writes a file without them.
    frozen = convert_variables_to_constants_v2(network.get_concrete_function())

    @tf.function(input_signature=[spec])
    def named(image):  # freezing drops the output's name; the wrapper gives it back
        return {OUTPUT_NAME: frozen(image)[0]}

    return named


def tflite_bytes(function: tf.types.experimental.PolymorphicFunction) -> bytes:
    """The float32 TFLite flatbuffer of `fixed_size_function`'s result, builtin operators only,
    converted in this process (rmd-export peaked at 5.1 GiB this way at 256 x 512)."""
    converter = tf.lite.TFLiteConverter.from_concrete_functions([function.get_concrete_function()], tf.Module())
    return converter.convert()


def onnx_bytes(function: tf.types.experimental.PolymorphicFunction) -> bytes:
    """The ONNX model (opset `ONNX_OPSET`) of `fixed_size_function`'s result, through tf2onnx,
    converted in this process (rmd-export peaked at 10.0 GiB this way at 256 x 512)."""
    import tf2onnx  # noqa: PLC0415  (optional: the "onnx" extra)

    proto, _ = tf2onnx.convert.from_function(function, input_signature=function.input_signature, opset=ONNX_OPSET)
    return proto.SerializeToString()


#: What `export_fixed_size` converts with: `save_network`'s SavedModel folder -> the file's bytes.
_CONVERTERS = {name: functools.partial(convert_in_child, model_format=name) for name in ("tflite", "onnx")}


def export_fixed_size(
    model: keras.Model,
    path: str | os.PathLike,
    height: int,
    width: int,
    model_format: str,
    metadata: dict | None = None,
) -> Path:
    """Writes folder `path` with the `model_format` ("tflite" or "onnx") file and its metadata JSON.

    The network is written as a SavedModel beside `path` (removed after) and converted from it in
    a child process (`rmd_tf.export.conversion`), so that this process holds only the Keras model
    meanwhile. The file is run once on a probe image and checked against the Keras model before
    anything is kept. As the SavedModel export, it goes to a temporary folder renamed into place.

    Raises:
        InputError: when `path` exists already or `model_format` is unknown.
        RuntimeError: when the conversion fails in its process, or the converted file does not
            compute what the Keras model does.
    """
    path = Path(path)
    if model_format not in _CONVERTERS:
        raise InputError(f"model_format must be one of {sorted(_CONVERTERS)}, got {model_format!r}")
    if path.exists():
        raise InputError(f"export folder {path} exists already; choose a new one or remove it")
    check_input_size(height, width)
    temporary, network = path.with_name(f".{path.name}.partial"), path.with_name(f".{path.name}.network")
    for stale in (temporary, network):
        if stale.exists():
            tf.io.gfile.rmtree(str(stale))
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        save_network(model, network, height, width)
        converted = _CONVERTERS[model_format](network)
    finally:
        if network.exists():
            tf.io.gfile.rmtree(str(network))
    temporary.mkdir(parents=True)
    (temporary / MODEL_FILES[model_format]).write_bytes(converted)
    del converted  # 130 MB that the check need not hold
    info = {**describe(model_format, height, width), **(metadata or {})}
    (temporary / METADATA_FILE).write_text(json.dumps(info, indent=1), encoding="utf-8")
    try:
        _check_conversion(FixedSizeDepth(temporary), model)
    except RuntimeError:
        tf.io.gfile.rmtree(str(temporary))
        raise
    os.replace(temporary, path)
    return path


def describe(model_format: str, height: int, width: int) -> dict:
    """The metadata JSON of an export: its file, input, output and how to use it at any size."""
    info = {
        "format": model_format,
        "model_file": MODEL_FILES[model_format],
        "height": height,
        "width": width,
        "input": {"name": INPUT_NAME, "shape": [1, height, width, 3], "dtype": "float32", "layout": "NHWC",
                  "values": "RGB in [0, 1], already resized to height x width"},
        "output": {"name": OUTPUT_NAME, "shape": [1, height, width, 1], "dtype": "float32",
                   "values": "D_rel, the log of relative depth (not exp(D_rel))"},
        "quantization": "none (float32)",
        "to_any_size": TO_ANY_SIZE,
    }
    if model_format == "onnx":
        info["onnx_opset"] = ONNX_OPSET
    return info


def _check_conversion(exported: FixedSizeDepth, model: keras.Model) -> None:
    probe = np.random.default_rng(0).random((1, exported.height, exported.width, 3), dtype=np.float32)
    expected = model(probe, training=False)[0].numpy()
    difference = float(np.max(np.abs(exported.run_at_trained_size(probe) - expected)))
    if not difference <= CONVERSION_TOLERANCE:  # NaN fails too
        raise RuntimeError(
            f"the {exported.format} conversion changed the network's output (max |ΔD_rel| = {difference:.3g}, "
            f"over {CONVERSION_TOLERANCE:g}); nothing was written"
        )


class FixedSizeDepth(runtime.FixedSizeDepth):
    """`rmd_tf.export.runtime.FixedSizeDepth` with its depth as tf.Tensors, as this class gave before
    the runtime moved to numpy; `run_at_trained_size` stays numpy. Without TensorFlow, use the
    runtime's class."""

    def log_relative_depth(self, images) -> tf.Tensor:
        return tf.constant(super().log_relative_depth(np.asarray(images, np.float32)))

    def relative_depth(self, images) -> tf.Tensor:
        return tf.constant(super().relative_depth(np.asarray(images, np.float32)))

    def depth(self, images, median_depth) -> tf.Tensor:
        return tf.constant(super().depth(np.asarray(images, np.float32), np.asarray(median_depth, np.float32)))
