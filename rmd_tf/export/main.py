"""`rmd-export`: a training run's checkpoint -> a TF SavedModel, a TFLite or an ONNX file.

    rmd-export --model_dir=workspace/runs/kitti --output_dir=workspace/exports/kitti
    rmd-export --model_dir=workspace/runs/kitti --output_dir=workspace/exports/kitti_tflite --format=tflite
    rmd-export --model_dir=workspace/runs/kitti --output_dir=workspace/exports/kitti_onnx --format=onnx

saved_model (the default) takes images of any size and resizes inside; its serving signatures
are documented in `rmd_tf.export.saved_model` and docs/export_predict.md. TFLite has no kernel for that
antialiased resize, so tflite and onnx hold only the network at the run's trained size, float32,
batch 1: input `image` [1, h, w, 3] RGB in [0, 1], output `log_relative_depth` D_rel [1, h, w, 1].
The resize and exp(D_rel) are left to the caller, as stated in the folder's rmd_tf_export.json;
`rmd_tf.export.deploy.FixedSizeDepth` does them in Python. onnx needs tf2onnx and onnxruntime
(pip install ".[onnx]").
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from absl import flags, logging

from rmd_tf.cli import run_app
from rmd_tf.errors import InputError
from rmd_tf.paths import as_path
from rmd_tf.run_dir import RunDir
from rmd_tf.train.config import read_run_config

FLAGS = flags.FLAGS
FORMATS = ["saved_model", "tflite", "onnx"]
ONNX_PACKAGES = ("tf2onnx", "onnxruntime")


def define_flags() -> None:
    flags.DEFINE_string("model_dir", None, "Training run folder (flags.json + checkpoints/).")
    flags.DEFINE_string("checkpoint", "", "A specific checkpoint prefix "
                        "(default: the run's newest model: its serving/ copy, with batch-norm statistics "
                        "recomputed, when that is as new as the latest checkpoint, else the latest checkpoint).")
    flags.DEFINE_string("output_dir", None, "Folder to create for the export (must not exist).")
    flags.DEFINE_enum("format", "saved_model", FORMATS,
                      "saved_model: any image size, resized inside. tflite, onnx: the network alone at the "
                      "trained size (batch 1, float32), output D_rel; the folder's rmd_tf_export.json says "
                      "how to resize and scale.")
    flags.mark_flags_as_required(["model_dir", "output_dir"])


def main(argv) -> int:
    if len(argv) > 1:
        raise InputError(f"unexpected arguments: {argv[1:]}")
    if FLAGS.format == "onnx":
        missing = [name for name in ONNX_PACKAGES if importlib.util.find_spec(name) is None]
        if missing:
            raise InputError(f"--format=onnx needs {' and '.join(missing)}, not installed: pip install \".[onnx]\"")
    if Path(FLAGS.output_dir).exists():  # checked again when writing; here before the slow model load
        raise InputError(f"export folder {FLAGS.output_dir} exists already; choose a new one or remove it")
    read_run_config(RunDir(FLAGS.model_dir))  # not a run, or unreadable settings: refused before the import
    if FLAGS.checkpoint and not as_path(FLAGS.checkpoint + ".index").is_file():
        raise InputError(f"--checkpoint={FLAGS.checkpoint}: no such checkpoint ({FLAGS.checkpoint}.index is missing)")
    # TensorFlow is imported once the inputs are checked, so `--help` and bad input are instant.
    from rmd_tf.export.deploy import export_fixed_size  # noqa: PLC0415
    from rmd_tf.export.saved_model import export_saved_model  # noqa: PLC0415
    from rmd_tf.train.restore import load_trained_model  # noqa: PLC0415

    model, config = load_trained_model(FLAGS.model_dir, FLAGS.checkpoint or None)
    metadata = {"model_dir": str(FLAGS.model_dir), "scale_transform": config.loss.scale_transform}
    pipeline = config.data.pipeline
    if FLAGS.format == "saved_model":
        path = export_saved_model(model, FLAGS.output_dir, pipeline.height, pipeline.width, metadata)
    else:
        path = export_fixed_size(model, FLAGS.output_dir, pipeline.height, pipeline.width, FLAGS.format, metadata)
    logging.info("%s export written to %s", FLAGS.format, path)
    print(path)
    return 0


def run() -> None:
    """Console entry point `rmd-export`."""
    run_app(main, define_flags)


if __name__ == "__main__":
    run()
