"""SavedModel export with a self-contained serving signature.

Signatures (images of any size; inside they are resized to the trained size
and the depth is resized back, so outputs match the input size):

    serving_default(images: float32 [B, H, W, 3] in [0, 1])
        -> relative_depth [B, H, W, 1] = exp(D_rel)
    serve_uint8(images: uint8 [B, H, W, 3])
        -> relative_depth
    with_median_depth(images: float32 [B, H, W, 3], median_depth: float32 [B])
        -> relative_depth, depth = μ · exp(D_rel)  (the scale transform)
    with_sparse_depth(images: float32 [B, H, W, 3], sparse_depth: float32 [B, H, W])
        -> relative_depth, depth, median_depth
        μ is the median of the positive entries of sparse_depth (0 = no sample):
        metric depth from any handful of sparse depth samples.

`tf.saved_model.load(path)` is enough to use it; rmd_tf need not be installed. rmd_tf's tools
load one with `load_saved_model`, which names the file of a damaged export.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import keras
import tensorflow as tf
from google.protobuf.message import DecodeError
from tensorflow.core.protobuf import fingerprint_pb2, saved_model_pb2

from rmd_tf.cli import one_line
from rmd_tf.errors import FormatError, InputError
from rmd_tf.model import check_input_size
from rmd_tf.model.scale import scale_transform
from rmd_tf.paths import as_path
from rmd_tf.train.restore import READ_ERRORS, checkpoint_damage

METADATA_FILE = "rmd_tf_export.json"
#: What loading a damaged SavedModel raises (found by damaging each file): OSError for a
#: saved_model.pb that does not parse, and the checkpoint errors for its variables.
LOAD_ERRORS = (OSError, *READ_ERRORS)


def median_of_positive(values: tf.Tensor) -> tf.Tensor:
    """Median of the positive entries of each row of `values` [B, N], [B]; fails on an empty row."""
    valid = values > 0.0
    count = tf.reduce_sum(tf.cast(valid, tf.int32), axis=1)
    check = tf.debugging.assert_positive(
        count, message="sparse_depth has no positive sample for at least one image"
    )
    with tf.control_dependencies([check]):
        ordered = tf.sort(tf.where(valid, values, tf.fill(tf.shape(values), float("inf"))), axis=1)
    low = tf.gather(ordered, (count - 1) // 2, batch_dims=1)
    high = tf.gather(ordered, count // 2, batch_dims=1)
    return 0.5 * (low + high)


class DepthExport(tf.Module):
    """The Relative DepthNet wrapped with resizing and the scale transform for serving."""

    def __init__(self, model: keras.Model, height: int, width: int):
        super().__init__(name="rmd_tf_depth")
        check_input_size(height, width)
        self.height = height
        self.width = width
        # The four signatures call this one function, so a SavedModel holds the network's graph
        # once rather than four times, and the module tracks the network's variables rather than
        # its Keras layers (some 2,600 objects that loading would recreate). Both halve the time
        # `tf.saved_model.load` takes (docs/speed.md, "Start-up").
        self.network_variables = list(model.variables)
        self.network = tf.function(
            lambda resized: tf.cast(model(resized, training=False)[0], tf.float32),
            input_signature=[tf.TensorSpec([None, height, width, 3], tf.float32, name="resized")],
            autograph=False,  # no tensor-dependent Python control flow; converting Keras' code costs time
        )

    def _log_relative(self, images: tf.Tensor) -> tf.Tensor:
        """D_rel [B, H, W, 1] at the size of `images`: resized in log space, before the exp."""
        size = tf.shape(images)[1:3]
        resized = tf.image.resize(images, [self.height, self.width], antialias=True)
        return tf.image.resize(self.network(resized), size)

    def _depths(self, images: tf.Tensor, median_depth: tf.Tensor | None = None) -> dict:
        """exp(D_rel), and with μ the real depth μ · exp(D_rel) (`rmd_tf.model.scale`)."""
        log_relative = self._log_relative(images)
        depths = {"relative_depth": scale_transform(log_relative, enabled=False)}
        if median_depth is not None:
            depths["depth"] = scale_transform(log_relative, median_depth)
        return depths

    # No autograph for the signatures either: no tensor-dependent Python control flow, and
    # autograph re-reads this file's source when it traces (a process started before an edit
    # of the file then converts the wrong lines).
    @tf.function(input_signature=[tf.TensorSpec([None, None, None, 3], tf.float32, name="images")], autograph=False)
    def serve_float(self, images):
        return self._depths(images)

    @tf.function(input_signature=[tf.TensorSpec([None, None, None, 3], tf.uint8, name="images")], autograph=False)
    def serve_uint8(self, images):
        return self._depths(tf.cast(images, tf.float32) / 255.0)

    @tf.function(
        input_signature=[
            tf.TensorSpec([None, None, None, 3], tf.float32, name="images"),
            tf.TensorSpec([None], tf.float32, name="median_depth"),
        ],
        autograph=False,
    )
    def with_median_depth(self, images, median_depth):
        return self._depths(images, median_depth)

    @tf.function(
        input_signature=[
            tf.TensorSpec([None, None, None, 3], tf.float32, name="images"),
            tf.TensorSpec([None, None, None], tf.float32, name="sparse_depth"),
        ],
        autograph=False,
    )
    def with_sparse_depth(self, images, sparse_depth):
        batch = tf.shape(sparse_depth)[0]
        median = median_of_positive(tf.reshape(sparse_depth, [batch, -1]))
        return {**self._depths(images, median), "median_depth": median}


def export_saved_model(
    model: keras.Model, path: str | os.PathLike, height: int, width: int, metadata: dict | None = None
) -> Path:
    """Writes the SavedModel (signatures in the module docstring) and a metadata JSON beside it.

    The export goes to a temporary folder first and is renamed into place, so
    an interrupted export never leaves a folder that looks complete.

    Raises:
        InputError: when `path` exists already.
    """
    path = Path(path)
    if path.exists():
        raise InputError(f"export folder {path} exists already; choose a new one or remove it")
    module = DepthExport(model, height, width)
    signatures = {
        "serving_default": module.serve_float,
        "serve_uint8": module.serve_uint8,
        "with_median_depth": module.with_median_depth,
        "with_sparse_depth": module.with_sparse_depth,
    }
    temporary = path.with_name(f".{path.name}.partial")
    if temporary.exists():
        tf.io.gfile.rmtree(str(temporary))
    tf.saved_model.save(module, str(temporary), signatures=signatures)
    info = {"height": height, "width": width, "signatures": sorted(signatures), **(metadata or {})}
    (temporary / METADATA_FILE).write_text(json.dumps(info, indent=1), encoding="utf-8")
    os.replace(temporary, path)
    return path


def load_saved_model(path: str | os.PathLike):
    """`tf.saved_model.load` of an export folder; a damaged file is refused by name.

    Raises:
        FormatError: naming saved_model.pb, fingerprint.pb or the variables file that does not
            read, else the folder with TensorFlow's reason.
    """
    path = as_path(path)
    fingerprint = path / "fingerprint.pb"
    if fingerprint.is_file():  # TensorFlow would log a traceback for a damaged one and go on
        try:
            fingerprint_pb2.FingerprintDef.FromString(fingerprint.read_bytes())
        except DecodeError as error:
            raise FormatError(f"{fingerprint}: does not parse (truncated or damaged): {error}") from error
    try:
        return tf.saved_model.load(str(path))
    except LOAD_ERRORS as error:
        reason = saved_model_damage(path) or one_line(error, 300)
        raise FormatError(f"{path}: cannot load the SavedModel: {reason}") from error


def saved_model_damage(path: Path) -> str | None:
    """Which file of the SavedModel at `path` does not read (saved_model.pb, or its variables'
    checkpoint: `checkpoint_damage`), on one line; None when both read."""
    graph = path / "saved_model.pb"
    try:
        saved_model_pb2.SavedModel.FromString(graph.read_bytes())
    except DecodeError as error:
        return f"{graph} does not parse as a SavedModel (truncated or damaged: {error})"
    variables = path / "variables" / "variables"
    return checkpoint_damage(str(variables)) if any(path.glob("variables/variables.*")) else None
