"""Loading a trained model back from a run folder (for export, prediction, evaluation), and
naming the file of a checkpoint that does not read (also before a run resumes)."""

from __future__ import annotations

import glob
from pathlib import Path

import keras
import tensorflow as tf
from absl import logging

from rmd_tf.cli import one_line
from rmd_tf.errors import FormatError
from rmd_tf.model import build_relative_depthnet
from rmd_tf.paths import as_path
from rmd_tf.run_dir import CHECKPOINT_STATE, RunDir, checkpoint_step
from rmd_tf.train.config import TrainConfig, read_run_config

#: What reading a damaged checkpoint raises: TensorFlow's errors, and IndexError from its reader
#: for a data file shorter than its index says ("Read less bytes than requested").
READ_ERRORS = (tf.errors.OpError, IndexError, ValueError)


def load_trained_model(model_dir: str | Path, checkpoint: str | None = None) -> tuple[keras.Model, TrainConfig]:
    """Relative DepthNet with the weights of the given checkpoint, or by default of the run's newest
    model: its serving/ copy (`RunDir.serving_weights`) when that is as new as the latest
    checkpoint, else the latest checkpoint (with a warning when its statistics are stale).

    Returns:
        The float32 model and the run's settings.

    Raises:
        FormatError: naming the folder when it is not a training run or has no checkpoint.
    """
    run = RunDir(model_dir)
    config = read_run_config(run)
    path = checkpoint or run.latest_checkpoint()
    serving = None if checkpoint else _serving_copy(run, path)
    if not (path or serving):
        raise FormatError(f"{model_dir}: the run has no checkpoint yet")
    keras.mixed_precision.set_global_policy("float32")
    model = build_relative_depthnet((config.data.pipeline.height, config.data.pipeline.width))
    if serving:
        _restore(model, serving["prefix"], partial=False)
        logging.info("loaded the serving weights %s (step %d, those of %s, batch-norm statistics over %d "
                     "batch(es))", serving["prefix"], serving["step"], serving["checkpoint"], serving["batches"])
    else:
        restore_weights(model, run, path)
        logging.info("loaded the training checkpoint %s", path)
    return model, config


def _serving_copy(run: RunDir, latest: str | None) -> dict | None:
    """The run's serving copy when it is at least as new as checkpoint `latest` (None: no
    checkpoint), else None; a broken copy is reported and passed over when a checkpoint exists."""
    try:
        serving = run.serving_weights()
    except FormatError as error:
        if not latest:
            raise
        logging.warning("%s; loading the latest checkpoint %s instead", error, latest)
        return None
    if serving and latest and serving["step"] < checkpoint_step(latest):
        logging.info("the serving weights (step %d) are older than the latest checkpoint %s: a save "
                     "without recomputed batch-norm statistics came after them", serving["step"], latest)
        return None
    return serving


def restore_weights(model: keras.Model, run: RunDir, path: str) -> None:
    """Loads checkpoint `path` of `run` into `model` (built for the run's size), warning when its
    batch-norm statistics are stale; a model can be reused this way for each of a run's checkpoints.

    Raises:
        FormatError: naming the checkpoint when it does not fit the model.
    """
    _restore(model, path, partial=True)
    warn_if_statistics_are_stale(run, path)


def _restore(model: keras.Model, path: str, partial: bool) -> None:
    """Loads the model's weights from checkpoint `path`: with `partial`, a training checkpoint
    (it holds more than the model: optimizer state, data position); without, the serving copy,
    which must hold the model and nothing else."""
    checkpoint = tf.train.Checkpoint(model=model)
    try:
        if partial:
            checkpoint.restore(path).expect_partial().assert_existing_objects_matched()
        else:
            # read(), the counterpart of the copy's write(): restore() would add a save counter
            # that the copy does not hold.
            checkpoint.read(path).assert_consumed()
    except (*READ_ERRORS, AssertionError) as error:
        reason = checkpoint_damage(path) or one_line(error, 300)
        raise FormatError(f"{path}: cannot restore the model from this checkpoint: {reason}") from error


def checkpoint_damage(path: str) -> str | None:
    """What is wrong with the files of checkpoint `path` (its .index and .data-* files), read tensor by
    tensor; None when they all read (a checkpoint can still hold another model's variables).

    One line naming the file that does not read: a missing, truncated or damaged index, or data
    files missing or shorter than the index says.
    """
    index = f"{path}.index"
    prefix = as_path(path)
    data = ", ".join(sorted(str(p) for p in prefix.parent.glob(glob.escape(prefix.name) + ".data-*"))) or f"{path}.data-*"
    if not as_path(index).is_file():
        return f"{index} is missing"
    try:
        reader = tf.train.load_checkpoint(path)
        names = sorted(reader.get_variable_to_dtype_map())
    except READ_ERRORS as error:
        return f"{index} is not a readable checkpoint index, truncated or damaged ({one_line(error, 300)})"
    for name in names:
        try:
            reader.get_tensor(name)
        except READ_ERRORS as error:
            return f"{data}: missing, truncated or damaged: {name} does not read ({one_line(error, 300)})"
    return None


def check_resumable(run: RunDir) -> None:
    """Refuses to resume a run whose latest checkpoint does not read (`checkpoint_damage`), before
    the trainer restores it; a run without checkpoints passes.

    Raises:
        FormatError: naming the state file or the checkpoint file that does not read.
    """
    path = run.latest_checkpoint()
    damage = path and checkpoint_damage(path)
    if damage:
        raise FormatError(f"{path}: cannot resume from this checkpoint: {damage}; move its files away to resume "
                          f"from an earlier one (and name it in {run.checkpoints / CHECKPOINT_STATE}), or start "
                          "a new --model_dir")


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
