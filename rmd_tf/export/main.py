"""`rmd-export`: a training run's checkpoint -> TF SavedModel.

No TFLite export: the signatures' antialiased resize (ScaleAndTranslate) has
neither a TFLite builtin nor a TF Select kernel, so the converter rejects it.

    rmd-export --model_dir=workspace/runs/kitti --output_dir=workspace/exports/kitti

The serving signatures are documented in `rmd_tf.export.saved_model` and the README.
"""

from __future__ import annotations

from pathlib import Path

from absl import flags, logging

from rmd_tf.cli import run_app
from rmd_tf.errors import InputError
from rmd_tf.run_dir import RunDir
from rmd_tf.train.config import read_run_config

FLAGS = flags.FLAGS


def define_flags() -> None:
    flags.DEFINE_string("model_dir", None, "Training run folder (flags.json + checkpoints/).")
    flags.DEFINE_string("checkpoint", "", "A specific checkpoint prefix (default: the run's latest).")
    flags.DEFINE_string("output_dir", None, "Folder to create for the SavedModel (must not exist).")
    flags.mark_flags_as_required(["model_dir", "output_dir"])


def main(argv) -> int:
    if len(argv) > 1:
        raise InputError(f"unexpected arguments: {argv[1:]}")
    if Path(FLAGS.output_dir).exists():  # checked again when writing; here before the slow model load
        raise InputError(f"export folder {FLAGS.output_dir} exists already; choose a new one or remove it")
    read_run_config(RunDir(FLAGS.model_dir))  # not a run, or unreadable settings: refused before the import
    if FLAGS.checkpoint and not Path(FLAGS.checkpoint + ".index").is_file():
        raise InputError(f"--checkpoint={FLAGS.checkpoint}: no such checkpoint ({FLAGS.checkpoint}.index is missing)")
    # TensorFlow is imported once the inputs are checked, so `--help` and bad input are instant.
    from rmd_tf.export.saved_model import export_saved_model  # noqa: PLC0415
    from rmd_tf.train.restore import load_trained_model  # noqa: PLC0415

    model, config = load_trained_model(FLAGS.model_dir, FLAGS.checkpoint or None)
    metadata = {"model_dir": str(FLAGS.model_dir), "scale_transform": config.loss.scale_transform}
    pipeline = config.data.pipeline
    path = export_saved_model(model, FLAGS.output_dir, pipeline.height, pipeline.width, metadata)
    logging.info("SavedModel written to %s", path)
    print(path)
    return 0


def run() -> None:
    """Console entry point `rmd-export`."""
    run_app(main, define_flags)


if __name__ == "__main__":
    run()
