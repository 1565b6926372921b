"""`rmd-export`: a training run's checkpoint -> TF SavedModel (and optionally TFLite).

    rmd-export --model_dir=workspace/runs/kitti --output_dir=workspace/exports/kitti

The serving signatures are documented in `rmd_tf.export.saved_model` and the README.
"""

from __future__ import annotations

from pathlib import Path

import tensorflow as tf
from absl import flags, logging

from rmd_tf.cli import run_app
from rmd_tf.errors import InputError
from rmd_tf.export.saved_model import export_saved_model
from rmd_tf.train.restore import load_trained_model

FLAGS = flags.FLAGS


def define_flags() -> None:
    flags.DEFINE_string("model_dir", None, "Training run folder (flags.json + checkpoints/).")
    flags.DEFINE_string("checkpoint", "", "A specific checkpoint prefix (default: the run's latest).")
    flags.DEFINE_string("output_dir", None, "Folder to create for the SavedModel (must not exist).")
    flags.DEFINE_bool("tflite", False, "Also write model.tflite (fixed training size, float32 input).")
    flags.mark_flags_as_required(["model_dir", "output_dir"])


def write_tflite(saved_model: Path) -> Path:
    """Converts the SavedModel's default signature to TFLite beside it."""
    converter = tf.lite.TFLiteConverter.from_saved_model(str(saved_model), signature_keys=["serving_default"])
    path = saved_model / "model.tflite"
    path.write_bytes(converter.convert())
    return path


def main(argv) -> int:
    if len(argv) > 1:
        raise InputError(f"unexpected arguments: {argv[1:]}")
    model, config = load_trained_model(FLAGS.model_dir, FLAGS.checkpoint or None)
    metadata = {"model_dir": str(FLAGS.model_dir), "scale_transform": config.scale_transform}
    path = export_saved_model(model, FLAGS.output_dir, config.height, config.width, metadata)
    logging.info("SavedModel written to %s", path)
    if FLAGS.tflite:
        logging.info("TFLite model written to %s", write_tflite(path))
    print(path)
    return 0


def run() -> None:
    """Console entry point `rmd-export`."""
    run_app(main, define_flags)


if __name__ == "__main__":
    run()
