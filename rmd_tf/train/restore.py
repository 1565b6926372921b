"""Loading a trained model back from a run folder (for export, prediction, evaluation)."""

from __future__ import annotations

from pathlib import Path

import keras
import tensorflow as tf
from absl import logging

from rmd_tf.errors import FormatError
from rmd_tf.model import build_relative_depthnet
from rmd_tf.run_dir import RunDir
from rmd_tf.train.config import TrainConfig, read_run_config


def load_trained_model(model_dir: str | Path, checkpoint: str | None = None) -> tuple[keras.Model, TrainConfig]:
    """Relative DepthNet with the weights of a run's latest (or the given) checkpoint.

    Returns:
        The float32 model and the run's settings.

    Raises:
        FormatError: naming the folder when it is not a training run or has no checkpoint.
    """
    run = RunDir(model_dir)
    config = read_run_config(run)
    path = checkpoint or run.latest_checkpoint()
    if not path:
        raise FormatError(f"{model_dir}: the run has no checkpoint yet")
    keras.mixed_precision.set_global_policy("float32")
    model = build_relative_depthnet((config.data.pipeline.height, config.data.pipeline.width))
    restore_weights(model, run, path)
    return model, config


def restore_weights(model: keras.Model, run: RunDir, path: str) -> None:
    """Loads checkpoint `path` of `run` into `model` (built for the run's size), warning when its
    batch-norm statistics are stale; a model can be reused this way for each of a run's checkpoints.

    Raises:
        FormatError: naming the checkpoint when it does not fit the model.
    """
    try:
        tf.train.Checkpoint(model=model).restore(path).expect_partial().assert_existing_objects_matched()
    except (tf.errors.OpError, AssertionError, ValueError) as error:
        raise FormatError(f"{path}: cannot restore the model from this checkpoint: {error}") from error
    warn_if_statistics_are_stale(run, path)


def warn_if_statistics_are_stale(run: RunDir, path: str) -> bool:
    """Warns, and returns True, when checkpoint `path` is not listed with recomputed batch-norm
    statistics in the run's bn_statistics.json (`RunDir.record_bn_statistics`)."""
    stale = Path(path).name not in run.bn_statistics()
    if stale:
        logging.warning(
            "%s: its batch-norm statistics are the training's moving averages, not recomputed for its "
            "weights (a run from before rmd_tf recomputed them at every checkpoint, a save cut short, or "
            "--checkpoint_bn_recalibration_batches=0); early in a run they can make predictions far off: "
            "resume the run for a step (rmd-train with the same --model_dir and a --max_steps one higher) "
            "to write a checkpoint with recomputed statistics", path)
    return stale
