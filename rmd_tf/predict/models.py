"""The model behind `rmd-predict --model`: one interface over SavedModels, runs, ONNX and TFLite files.

    model = open_depth_model("exports/kitti_onnx/model.onnx")   # no TensorFlow imported
    depth, median_depth = model.predict(images_uint8, median_depth=np.array([4.2]))

A SavedModel folder (rmd-export) or a training run folder runs through TensorFlow's SavedModel
signatures; an ONNX or TFLite export (its folder, or the bare .onnx / .tflite file) runs through
`rmd_tf.export.runtime` (numpy with onnxruntime or LiteRT), which never imports TensorFlow and
gives the SavedModel's depth within float32 rounding.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rmd_tf.errors import FormatError
from rmd_tf.export.runtime import FixedSizeDepth, export_format, median_of_positive, scale_transform
from rmd_tf.paths import as_path
from rmd_tf.run_dir import FLAGS_FILE, RunDir

SIGNATURES = ("serve_float", "serve_uint8", "with_median_depth", "with_sparse_depth")
MODEL_KINDS = ("a SavedModel folder (rmd-export), a training run folder, an ONNX or TFLite export folder, "
               "or a .onnx / .tflite file")


def load_predictor(path: str | Path, checkpoint: str | None = None):
    """The TensorFlow serving module: a loaded SavedModel, or a run's checkpoint wrapped the same way.

    Args:
        path: a SavedModel folder (saved_model.pb) or a training run folder (flags.json).
        checkpoint: with a run folder, a checkpoint prefix (default: the run's latest).
    """
    path = as_path(path)  # a local folder, or a run in a bucket (gs://...)
    if not path.exists():
        raise FormatError(f"{path}: no such model folder")
    saved_model = (path / "saved_model.pb").is_file()
    if not saved_model and not RunDir(path).is_run():
        raise FormatError(f"{path}: neither a SavedModel (saved_model.pb) nor a training run ({FLAGS_FILE})")
    # TensorFlow is imported once the inputs are checked, so `--help` and bad input are instant.
    from rmd_tf.export.saved_model import DepthExport, load_saved_model  # noqa: PLC0415

    if saved_model:
        return load_saved_model(path)  # a damaged file is refused by name
    from rmd_tf.train.restore import load_trained_model  # noqa: PLC0415

    model, config = load_trained_model(path, checkpoint)
    return DepthExport(model, config.data.pipeline.height, config.data.pipeline.width)


def check_predictor(module) -> None:
    """Raises FormatError unless `module` has the four signatures of an rmd-export SavedModel."""
    for name in SIGNATURES:
        if not hasattr(module, name):
            raise FormatError(f"the model has no {name} signature: not an rmd-export SavedModel")


class SavedModelDepth:
    """A SavedModel or a run, through its serving signatures (TensorFlow); batches of any size."""

    uses_tensorflow = True

    def __init__(self, module):
        check_predictor(module)
        self.module = module

    def predict(self, images: np.ndarray, median_depth: np.ndarray | None = None,
                sparse_depth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Depth [B, H, W] float32 of RGB uint8 `images` [B, H, W, 3], and the μ [B] it was scaled by.

        Args:
            median_depth: μ [B] (real depth μ · exp(D_rel)); None with no `sparse_depth`: relative depth.
            sparse_depth: [B, H, W] sparse depth samples (0 = none): μ is their median.
        """
        import tensorflow as tf  # noqa: PLC0415  (loaded already by `load_predictor`)

        floats = tf.constant(images.astype(np.float32) / 255.0)
        if sparse_depth is not None:
            out = self.module.with_sparse_depth(floats, tf.constant(sparse_depth, tf.float32))
            return out["depth"].numpy()[..., 0], out["median_depth"].numpy()
        if median_depth is not None:
            out = self.module.with_median_depth(floats, tf.constant(median_depth, tf.float32))["depth"]
            return out.numpy()[..., 0], np.asarray(median_depth, np.float32)
        return self.module.serve_float(floats)["relative_depth"].numpy()[..., 0], None


class ExportDepth:
    """An ONNX or TFLite export (`rmd_tf.export.runtime.FixedSizeDepth`), without TensorFlow."""

    uses_tensorflow = False

    def __init__(self, path: str | Path):
        self.export = FixedSizeDepth(path)

    def predict(self, images: np.ndarray, median_depth: np.ndarray | None = None,
                sparse_depth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """As `SavedModelDepth.predict`."""
        if sparse_depth is not None:
            median_depth = median_of_positive(sparse_depth)
        log_relative = self.export.log_relative_depth(images.astype(np.float32) / 255.0)
        depth = scale_transform(log_relative, median_depth)
        return depth[..., 0], None if median_depth is None else np.asarray(median_depth, np.float32)


def model_kind(path: str | Path) -> str:
    """"onnx" or "tflite" for an export (folder or file) run without TensorFlow, else "tensorflow"."""
    return export_format(path) or "tensorflow"


def open_depth_model(path: str | Path, checkpoint: str | None = None) -> SavedModelDepth | ExportDepth:
    """The model at `path` (`MODEL_KINDS`), loaded.

    Raises:
        FormatError: naming the path when it is none of `MODEL_KINDS`, or is damaged.
        InputError: an export whose runtime package is not installed.
    """
    if model_kind(path) != "tensorflow":
        return ExportDepth(path)
    if Path(str(path)).is_file():
        raise FormatError(f"{path}: a file, but not a .onnx or .tflite model; --model takes {MODEL_KINDS}")
    return SavedModelDepth(load_predictor(path, checkpoint))
