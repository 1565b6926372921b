"""The training loop: resumable checkpoints, summaries, progress, non-finite steps, SIGTERM.

State kept in <model_dir>:
    flags.json       the settings of the run (a changed setting on resume is reported)
    checkpoints/     tf.train.CheckpointManager: model, optimizer (step, Adam moments),
                     batches_seen (data position), nonfinite_steps
    train/           TensorBoard summaries

The data position is restored exactly: the pipeline is rebuilt starting
batches_seen batches into its deterministic stream, so a resumed run sees the
pairs an uninterrupted run would have seen.
"""

from __future__ import annotations

import dataclasses
import signal
import time
from pathlib import Path

import keras
import numpy as np
import tensorflow as tf
from absl import logging

from rmd_tf.errors import RmdError
from rmd_tf.fileio import write_text_atomic
from rmd_tf.train import components
from rmd_tf.train.batch_norm import recalibrate_batch_norm
from rmd_tf.train.config import TrainConfig, differences
from rmd_tf.train.step import TrainStep, compute_loss, predict_relative_depths

FLAGS_FILE = "flags.json"


class TrainingError(RmdError):
    """Training cannot go on (repeated bad steps, training data that cannot be read)."""


def _normalise(image: tf.Tensor) -> tf.Tensor:
    low = tf.reduce_min(image, axis=[1, 2, 3], keepdims=True)
    high = tf.reduce_max(image, axis=[1, 2, 3], keepdims=True)
    return tf.math.divide_no_nan(image - low, high - low)


def _duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class Trainer:
    """Builds everything a run needs from a TrainConfig and runs it to max_steps."""

    def __init__(self, config: TrainConfig):
        if not config.manifests:
            raise RmdError("no --manifests given")
        if not config.model_dir:
            raise RmdError("no --model_dir given")
        self.config = config
        self.model_dir = Path(config.model_dir)
        self.stop_requested = False
        self.time_limit_reached = False

    # ---------------------------------------------------------------- setup
    def _check_flags(self) -> None:
        self.model_dir.mkdir(parents=True, exist_ok=True)
        path = self.model_dir / FLAGS_FILE
        if path.exists():
            for key, (saved, now) in differences(TrainConfig.from_json_file(path), self.config).items():
                logging.warning("setting %s changed since this run started: was %r, now %r", key, saved, now)
        write_text_atomic(path, self.config.to_json())

    def _build(self) -> None:
        config = self.config
        self.precision = components.choose_precision(config.precision)
        keras.mixed_precision.set_global_policy(self.precision)
        keras.utils.set_random_seed(config.seed)
        self.strategy = components.make_strategy(config)
        self.max_steps = components.total_steps(config)
        self.model = components.build_model(config, self.strategy)
        self.optimizer = components.build_optimizer(config, self.max_steps, self.precision, self.strategy)
        with self.strategy.scope():
            self.batches_seen = tf.Variable(0, dtype=tf.int64, trainable=False, name="batches_seen")
            self.nonfinite_steps = tf.Variable(0, dtype=tf.int64, trainable=False, name="nonfinite_steps")
        self.step_fn = TrainStep(
            self.model,
            self.optimizer,
            config.loss_config(),
            global_batch_size=config.batch_size,
            jit_compile=config.jit_compile,
            loss_jit_compile=config.loss_jit_compile,
            strategy=self.strategy,
        )
        checkpoint = tf.train.Checkpoint(
            model=self.model,
            optimizer=self.optimizer,
            batches_seen=self.batches_seen,
            nonfinite_steps=self.nonfinite_steps,
        )
        self.manager = tf.train.CheckpointManager(
            checkpoint, str(self.model_dir / "checkpoints"), max_to_keep=config.keep_checkpoints
        )
        self.resumed_from = self.manager.latest_checkpoint
        if self.resumed_from:
            checkpoint.restore(self.resumed_from).assert_existing_objects_matched()
            logging.info("resumed from %s at step %d", self.resumed_from, self.step)
        self.start_step = self.step
        dataset = components.build_dataset(config, int(self.batches_seen.numpy()) * config.batch_size)
        self.dataset = self.strategy.experimental_distribute_dataset(dataset)
        self.writer = tf.summary.create_file_writer(str(self.model_dir / "train"))
        logging.info(
            "precision %s, strategy %s (%d replica(s)), %d steps of %d pairs at %dx%d",
            self.precision,
            config.strategy,
            self.strategy.num_replicas_in_sync,
            self.max_steps,
            config.batch_size,
            config.height,
            config.width,
        )

    @property
    def step(self) -> int:
        return int(self.optimizer.iterations.numpy())

    # ----------------------------------------------------------------- saving
    def save(self) -> str | None:
        """Writes a checkpoint unless a weight is non-finite (then the previous one stays)."""
        if not all(np.all(np.isfinite(v.numpy())) for v in self.model.weights):
            logging.error("not saving step %d: the model has non-finite weights", self.step)
            return None
        return self.manager.save(checkpoint_number=self.step)

    def _on_sigterm(self, signum, frame) -> None:
        del signum, frame
        logging.warning("SIGTERM: saving a checkpoint after this step, then stopping")
        self.stop_requested = True

    # -------------------------------------------------------------- summaries
    def _scalars(self, logs: dict, steps_per_second: float) -> None:
        with self.writer.as_default(step=self.step):
            for name, value in logs.items():
                if name != "finite":
                    tf.summary.scalar(f"loss/{name}", value)
            tf.summary.scalar("learning_rate", self.optimizer.learning_rate)
            tf.summary.scalar("speed/steps_per_second", steps_per_second)
            tf.summary.scalar("speed/images_per_second", steps_per_second * 2 * self.config.batch_size)
            tf.summary.scalar("nonfinite_steps", self.nonfinite_steps)

    def _images(self, batch) -> None:
        local = self.strategy.experimental_local_results(batch)[0]
        relative, _ = predict_relative_depths(self.model, local, training=False)
        result = compute_loss(self.model, local, self.config.loss_config(), training=False)
        with self.writer.as_default(step=self.step):
            tf.summary.image("input", local["image1"], max_outputs=2)
            tf.summary.image("relative_depth", _normalise(tf.cast(relative[0], tf.float32)), max_outputs=2)
            tf.summary.image("real_depth", _normalise(tf.math.log(result.outputs["depth1"])), max_outputs=2)
            tf.summary.image("reconstruction", tf.clip_by_value(result.outputs["reconstruction1"], 0, 1), max_outputs=2)
            tf.summary.image("mask", result.outputs["mask1"], max_outputs=2)

    # ------------------------------------------------------------------- loop
    def run(self) -> dict:
        """Trains to max_steps (or until SIGTERM); returns the final step and last losses."""
        self._check_flags()
        self._build()
        previous = signal.signal(signal.SIGTERM, self._on_sigterm)
        try:
            return self._loop()
        finally:
            signal.signal(signal.SIGTERM, previous)
            self.writer.flush()

    def _recalibrate_batch_norm(self) -> None:
        """Batch-norm statistics for the final weights (`rmd_tf.train.batch_norm`), on un-augmented data."""
        config = dataclasses.replace(self.config, augment=False)
        dataset = self.strategy.experimental_distribute_dataset(components.build_dataset(config, 0))
        start = time.monotonic()
        used = recalibrate_batch_norm(self.model, self.strategy, iter(dataset), config.bn_recalibration_batches)
        logging.info("batch-norm statistics recomputed over %d batches in %.0f s", used, time.monotonic() - start)

    def _remaining_seconds(self, step: int, rate: float, elapsed: float) -> float:
        """Seconds to max_steps at the current rate, or to the time limit when that comes first."""
        remaining = (self.max_steps - step) / max(rate, 1e-9)
        if self.config.max_minutes:
            remaining = min(remaining, max(60.0 * self.config.max_minutes - elapsed, 0.0))
        return remaining

    def _next_batch(self, iterator):
        """The next batch; an image that cannot be read ends the run with a checkpoint and its reason."""
        try:
            return next(iterator)
        except (tf.errors.InvalidArgumentError, tf.errors.DataLossError, tf.errors.NotFoundError) as error:
            saved = self.save()
            reason = error.message.strip().splitlines()[0] if error.message else type(error).__name__
            raise TrainingError(
                f"reading the training data failed after step {self.step}: {reason}. A file changed or "
                "broke after validation; `rmd-validate-manifest --decode --manifest=...` names it. "
                f"Checkpoint: {saved}; rerun the same command to resume once it is fixed."
            ) from error

    def _loop(self) -> dict:
        config = self.config
        consecutive_bad, logs = 0, {}
        start_step, start = self.step, time.monotonic()
        last_log = start
        iterator = iter(self.dataset)
        while self.step < self.max_steps and not (self.stop_requested or self.time_limit_reached):
            batch = self._next_batch(iterator)
            logs = self.step_fn(batch)
            self.batches_seen.assign_add(1)
            if not bool(logs["finite"]):
                self.nonfinite_steps.assign_add(1)
                consecutive_bad += 1
                logging.warning(
                    "bad batch or non-finite loss or gradient: step skipped (%d in a row, %d in all)",
                    consecutive_bad,
                    int(self.nonfinite_steps.numpy()),
                )
                if consecutive_bad >= config.max_consecutive_nonfinite:
                    raise TrainingError(
                        f"{consecutive_bad} consecutive skipped steps (bad batch or non-finite loss) at "
                        f"step {self.step}: check the "
                        "data (μ, poses, images) and the learning rate; the last good checkpoint is "
                        f"{self.manager.latest_checkpoint}"
                    )
                continue
            consecutive_bad = 0
            step, now = self.step, time.monotonic()
            rate = (step - start_step) / max(now - start, 1e-9)
            if step % config.summary_every_steps == 0:
                self._scalars(logs, rate)
            if step % config.image_summary_every_steps == 0:
                self._images(batch)
            if step % config.checkpoint_every_steps == 0:
                self.save()
            if config.max_minutes and now - start >= 60.0 * config.max_minutes and step < self.max_steps:
                logging.info("time limit of %g min reached at step %d", config.max_minutes, step)
                self.time_limit_reached = True
            if now - last_log >= config.log_every_seconds or step == self.max_steps:
                last_log = now
                logging.info(
                    "step %d/%d  loss %.4f  (ph %.4f ssim %.4f sm %.4f gc %.4f)  %.2f img/s  ETA %s",
                    step,
                    self.max_steps,
                    float(logs["loss"]),
                    float(logs["photometric"]),
                    float(logs["ssim"]),
                    float(logs["smoothness"]),
                    float(logs["geometric"]),
                    rate * 2 * config.batch_size,
                    _duration(self._remaining_seconds(step, rate, now - start)),
                )
        if not self.stop_requested and config.bn_recalibration_batches > 0:
            self._recalibrate_batch_norm()
        saved = self.save()
        logging.info("%s at step %d: %s", "stopped" if self.stop_requested else "finished", self.step, saved)
        return {
            "step": self.step,
            "stopped": self.stop_requested,
            "time_limit_reached": self.time_limit_reached,
            "checkpoint": saved,
            "nonfinite_steps": int(self.nonfinite_steps.numpy()),
            **{k: float(v) for k, v in logs.items() if k != "finite"},
        }
