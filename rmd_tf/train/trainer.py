"""The training loop: resumable checkpoints, summaries, progress, non-finite steps, SIGTERM and SIGINT.

State kept in the run folder (`rmd_tf.run_dir.RunDir`):
    flags.json       the settings of the run (a changed setting on resume is reported), written
                     once everything that can refuse the run has been checked: a refused run
                     leaves no folder behind and an existing run's settings untouched
    checkpoints/     tf.train.CheckpointManager: model, optimizer (step, Adam moments),
                     batches_seen (data position), nonfinite_steps
    serving/         the model alone (weights, batch-norm statistics) of the newest checkpoint
                     whose statistics were recomputed, for prediction and export
    train/           TensorBoard summaries

The data position is restored exactly: the pipeline is rebuilt starting
batches_seen batches into its deterministic stream, so a resumed run sees the
pairs an uninterrupted run would have seen.

With several workers (`rmd_tf.train.workers`) the chief alone writes the run folder; every other
worker writes the same things to a temporary folder of its own, deleted when it exits. The
workers agree after every step whether one of them was asked to stop (a signal, the time limit),
so all save the same step and stop together; one that is lost stops the others (`WorkerLost`).
"""

from __future__ import annotations

import functools
import signal
import time

import keras
import numpy as np
import tensorflow as tf
from absl import logging

from rmd_tf.config_flags import override
from rmd_tf.data.image_check import unreadable_data
from rmd_tf.errors import FormatError, InputError, RmdError
from rmd_tf.losses import TERMS
from rmd_tf.run_dir import RunDir
from rmd_tf.train import components
from rmd_tf.train.batch_norm import BatchNormRecalibrator, distinct_batches
from rmd_tf.train.config import TrainConfig, check_before_start, differences, read_run_config, resolved_settings, write_run_config
from rmd_tf.train.cluster import LOST_WORKER_ERRORS, StopVote, lost_message
from rmd_tf.train.progress import StepRate, duration, remaining_seconds
from rmd_tf.train.step import TrainStep
from rmd_tf.train.summaries import write_images, write_scalars
from rmd_tf.train.workers import SINGLE, WorkerFolder, WorkerRole

# Signals that stop a run with a checkpoint at the current step (preemption, Ctrl-C).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class TrainingError(RmdError):
    """Training cannot go on (repeated bad steps, training data that cannot be read)."""


class WorkerLost(TrainingError):
    """Another worker of a multi-worker run died or cannot be reached: every worker stops."""


class Trainer:
    """Builds everything a run needs from a TrainConfig and runs it to max_steps."""

    def __init__(self, config: TrainConfig, role: WorkerRole = SINGLE, tables=None):
        """`role`: this process among the workers (`rmd_tf.train.workers.role_for`); `tables`: the
        manifests' checked tables when made already (`components.check_data`)."""
        if not config.data.manifests:
            raise RmdError("no --manifests given")
        if not config.run.model_dir:
            raise RmdError("no --model_dir given")
        self.config = config
        self.role = role
        self.tables = tables
        self.source_run = RunDir(config.run.model_dir)  # the run folder: resumed from, written by the chief
        self.worker_folder = None if role.is_chief else WorkerFolder(role)
        self.run_dir = self.source_run if role.is_chief else RunDir(self.worker_folder.path)
        self.stop_requested = False  # by a signal to this process
        self._agreed_stop = False  # several workers: by a signal to any of them, as voted after a step
        self.stop_signal: str | None = None  # "SIGTERM" or "SIGINT" once one asked the run to stop
        self.time_limit_reached = False

    # ---------------------------------------------------------------- setup
    def _report_changed_settings(self) -> None:
        """Warns about each setting that differs from the run's flags.json (manifests compared resolved)."""
        if self.role.is_chief and self.run_dir.is_run():
            saved = resolved_settings(read_run_config(self.run_dir))
            for key, (was, now) in differences(saved, resolved_settings(self.config)).items():
                logging.warning("setting %s changed since this run started: was %r, now %r", key, was, now)

    def _build(self) -> None:
        """Everything the run needs, checked before anything is written: manifests, model, strategy,
        the checkpoint to resume from and the data pipeline (a project error refuses the run)."""
        config, runtime, run = self.config, self.config.runtime, self.config.run
        pipeline = config.data.pipeline
        check_before_start(config)
        self.precision = components.choose_precision(runtime.precision)
        keras.mixed_precision.set_global_policy(self.precision)
        keras.utils.set_random_seed(pipeline.seed)
        self.xla_cache = components.use_xla_cache(runtime.xla_cache_dir)
        self.strategy = components.make_strategy(runtime)
        self.max_steps = components.total_steps(config)
        self.model = components.build_model(config, self.strategy)
        self.optimizer = components.build_optimizer(config.optimizer, self.max_steps, self.precision, self.strategy)
        with self.strategy.scope():
            self.batches_seen = tf.Variable(0, dtype=tf.int64, trainable=False, name="batches_seen")
            self.nonfinite_steps = tf.Variable(0, dtype=tf.int64, trainable=False, name="nonfinite_steps")
        self.step_fn = TrainStep(
            self.model, self.optimizer, config.loss, global_batch_size=pipeline.batch_size,
            jit_compile=runtime.jit_compile, loss_jit_compile=runtime.loss_jit_compile, strategy=self.strategy,
            shared_loss_parts=runtime.shared_loss_parts)
        checkpoint = tf.train.Checkpoint(model=self.model, optimizer=self.optimizer, batches_seen=self.batches_seen,
                                         nonfinite_steps=self.nonfinite_steps)
        # Another worker keeps one checkpoint: its copies are deleted at exit anyway.
        self.manager = tf.train.CheckpointManager(
            checkpoint, str(self.run_dir.checkpoints), max_to_keep=run.keep_checkpoints if self.role.is_chief else 1)
        # Every worker resumes from the run folder's newest checkpoint (the chief's).
        self.resumed_from = self.manager.latest_checkpoint if self.role.is_chief else self.source_run.latest_checkpoint()
        if self.resumed_from:
            self._restore(checkpoint)
        self.start_step = self.step
        self._bn_batches = None  # un-augmented batches for the statistics, built at the first save
        if self.tables is None:  # one process (several workers have checked before they connected)
            self.tables = components.check_data(config.data)
        self.dataset = components.distribute_dataset(
            self.strategy, self.role, config.data, int(self.batches_seen.numpy()) * pipeline.batch_size, self.tables)
        if self.role.count > 1:
            self._stop_votes = StopVote(self.strategy)
        logging.info(
            "precision %s, strategy %s (%d replica(s)%s), %d steps of %d pairs at %dx%d, XLA cache %s",
            self.precision,
            runtime.strategy,
            self.strategy.num_replicas_in_sync,
            "" if self.role.count == 1 else (f" on {self.role.count} workers; this is {self.role.name}, "
                                             + ("the chief: it writes the run folder" if self.role.is_chief else
                                                f"writing to {self.run_dir.path}, deleted at exit")),
            self.max_steps,
            pipeline.batch_size,
            pipeline.height,
            pipeline.width,
            self.xla_cache or "off",
        )

    def _restore(self, checkpoint: tf.train.Checkpoint) -> None:
        try:
            checkpoint.restore(self.resumed_from).assert_existing_objects_matched()
        except (AssertionError, ValueError, tf.errors.OpError) as error:
            reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise InputError(
                f"{self.resumed_from}: the run's checkpoint does not fit the network of these settings "
                f"({reason}); give the run's own settings (its flags.json) or another --model_dir"
            ) from error
        logging.info("resumed from %s at step %d", self.resumed_from, self.step)

    @functools.cached_property
    def epoch_batches(self) -> int:
        """Distinct batches of an epoch: the most the batch-norm statistics use (read at the first save,
        not at start-up)."""
        return distinct_batches(components.pairs_per_epoch(self.config.data), self.config.data.pipeline.batch_size)

    @property
    def images_per_step(self) -> int:
        """Images through the network per step: V views of each of the batch's samples."""
        pipeline = self.config.data.pipeline
        return pipeline.views_per_sample * pipeline.batch_size

    @property
    def step(self) -> int:
        return int(self.optimizer.iterations.numpy())

    # ----------------------------------------------------------------- saving
    def save(self, final: bool = False) -> str | None:
        """Writes a checkpoint unless a weight is non-finite (then the previous one stays), its
        batch-norm statistics recomputed for its weights first (`rmd_tf.train.batch_norm`).

        The statistics use --bn_recalibration_batches batches for the `final` checkpoint,
        --checkpoint_bn_recalibration_batches for any other, at most one epoch's. After a stop
        signal the checkpoint is written first as it is and written again once the statistics
        are recomputed: a second signal during that loses nothing. A checkpoint whose statistics
        were recomputed is listed in the run's bn_statistics.json (`RunDir.record_bn_statistics`)
        and its model copied to serving/ (`RunDir.write_serving_weights`); one without keeps the
        previous copy, whose statistics fit its own weights.
        """
        if not all(np.all(np.isfinite(v.numpy())) for v in self.model.weights):
            logging.error("not saving step %d: the model has non-finite weights", self.step)
            return None
        run = self.config.run
        wanted = min(run.bn_recalibration_batches if final else run.checkpoint_bn_recalibration_batches,
                     self.epoch_batches)
        if wanted and self.stopping_for_signal:
            self.manager.save(checkpoint_number=self.step)
        used = self._recalibrate_batch_norm(wanted) if wanted else 0
        path = self.manager.save(checkpoint_number=self.step)
        if used:
            self.run_dir.record_bn_statistics(path, self.step, used)
            self.run_dir.write_serving_weights(self.model, path, self.step, used)
        return path

    def _on_stop_signal(self, signum, frame) -> None:
        """SIGTERM or SIGINT: stop after this step with a checkpoint. A second Ctrl-C ends the process
        at once (the previous checkpoint stays whole); a repeated SIGTERM (a preemption that
        signals twice) is ignored, so the save it asked for completes."""
        del frame
        if signum == signal.SIGINT:
            signal.signal(signum, signal.SIG_DFL)
        self.stop_signal = signal.Signals(signum).name
        logging.warning("%s: saving a checkpoint after this step, then stopping", self.stop_signal)
        self.stop_requested = True

    # ------------------------------------------------------------------- loop
    def run(self) -> dict:
        """Trains to max_steps (or until SIGTERM or SIGINT); returns the final step, the last losses
        and the rate of this process's steps after the first.

        Nothing is written before `_build` has checked everything that can refuse the run.
        """
        started = time.monotonic()
        try:
            self._build()
            self._report_changed_settings()
            previous = {number: signal.signal(number, self._on_stop_signal) for number in STOP_SIGNALS}
            try:
                write_run_config(self.run_dir, self.config)
                self.writer = tf.summary.create_file_writer(str(self.run_dir.summaries))
                try:
                    # setup_seconds: building the model, the optimizer, the data and the step, and restoring
                    return {**self._loop(), "setup_seconds": self._loop_started - started}
                except LOST_WORKER_ERRORS as error:
                    if self.role.count == 1:
                        raise
                    latest = self.source_run.latest_checkpoint() if self.role.is_chief else None
                    raise WorkerLost(lost_message(self.role, self.step, error, latest)) from error
                finally:
                    self.writer.flush()
            finally:
                for number, handler in previous.items():
                    signal.signal(number, handler)
        finally:
            if self.worker_folder is not None:
                self.worker_folder.close()

    def _recalibrate_batch_norm(self, count: int) -> int:
        """Batch-norm statistics for the current weights over `count` un-augmented batches; returns
        the batches used (0 when the data could not be read, or no longer passes the start-up
        check: the moving averages stay)."""
        try:
            if self._bn_batches is None:
                data = override(self.config.data, augment=False)
                dataset = components.distribute_dataset(self.strategy, self.role, data, 0, self.tables)
                self._bn_batches = (dataset, BatchNormRecalibrator(self.model, self.strategy))
            dataset, recalibrate = self._bn_batches
            start = time.monotonic()
            # The first batches of the data every time: the statistics depend on the weights
            # alone, so a resumed run ends with those of an uninterrupted one.
            used = recalibrate(iter(dataset), count)
        except (tf.errors.InvalidArgumentError, tf.errors.DataLossError, tf.errors.NotFoundError, FormatError) as error:
            if self.role.count > 1:  # the others are in the statistics' collectives: this worker cannot skip them
                what = unreadable_data(getattr(error, "message", None) or str(error), self.config.data.manifests)
                raise TrainingError(f"{self.role.name}: reading the data for the batch-norm statistics failed at "
                                    f"step {self.step}: {what}; every worker stops, rerun their commands to resume "
                                    "once the file is fixed") from error
            logging.warning("batch-norm statistics not recomputed at step %d (reading the data failed: %s); "
                            "this checkpoint keeps the moving averages", self.step, type(error).__name__)
            self._bn_batches = None
            return 0
        logging.info("batch-norm statistics recomputed over %d batch(es) in %.1f s", used, time.monotonic() - start)
        return used

    def _remaining_seconds(self, step: int, rate: float, elapsed: float) -> float:
        """Seconds to max_steps at the current rate, or to the time limit when that comes first."""
        return remaining_seconds(self.max_steps, step, rate, elapsed, self.config.schedule.max_minutes)

    def _next_batch(self, iterator):
        """The next batch; an image that cannot be read ends the run naming it (and its records,
        `unreadable_data`), with a checkpoint only when this process trained: one that trained
        nothing writes none a rerun would take for progress."""
        try:
            return next(iterator)
        except (tf.errors.InvalidArgumentError, tf.errors.DataLossError, tf.errors.NotFoundError) as error:
            what = unreadable_data(error.message or type(error).__name__, self.config.data.manifests)
            if self.role.count > 1:  # the other workers are in the step's collectives: no save can join them
                then = (f"{self.role.name} stops, and so do the others; the run folder's last checkpoint stays: "
                        "rerun every worker's command to resume")
            elif self.step > self.start_step:
                then = f"Checkpoint: {self.save() or self.manager.latest_checkpoint}; rerun the same command to resume"
            elif self.resumed_from:
                then = f"Nothing was trained since {self.resumed_from}, which is kept; rerun the same command to resume"
            else:
                then = "Nothing was trained and no checkpoint was written; run the command again"
            raise TrainingError(f"reading the training data failed after step {self.step}: {what}. "
                                f"{then} once the file is fixed or its record left out.") from error

    def _stopping(self) -> bool:
        """Whether to stop before the next step: asked by a signal or the time limit, on this
        worker or (several workers) any other, so that all stop after the same step."""
        if self.role.count > 1:
            asked = self._stop_votes(self.stop_requested and self.stop_signal == "SIGTERM",
                                     self.stop_requested and self.stop_signal == "SIGINT", self.time_limit_reached)
            if asked and asked[0] != "time limit":
                if not self.stop_requested:
                    logging.warning("%s: another worker was sent %s: saving a checkpoint, then stopping",
                                    self.role.name, asked[0])
                self._agreed_stop, self.stop_signal = True, self.stop_signal or asked[0]
            elif asked:
                self.time_limit_reached = True
        return self.stopping_for_signal or self.time_limit_reached

    @property
    def stopping_for_signal(self) -> bool:
        """Whether the run stops for a signal: one to this process or, with several workers, one to
        any of them as voted after the last step. Every choice that changes what a save runs
        (collectives included) follows the vote, so the workers never run different ones."""
        return self.stop_requested if self.role.count == 1 else self._agreed_stop

    def _progress(self, logs: dict, step: int, rate: float | None, elapsed: float) -> None:
        """The console line: step, total loss, each term of `TERMS`, speed and ETA (from the steps
        after the first, `StepRate`; none yet after the first)."""
        if not self.role.is_chief:
            return
        terms = " ".join(f"{name} {float(logs[name]):.4f}" for name in TERMS)
        if rate is None:
            speed = "img/s and ETA after the next step"
        else:
            speed = (f"{rate * self.images_per_step:.2f} img/s  "
                     f"ETA {duration(self._remaining_seconds(step, rate, elapsed))}")
        logging.info("step %d/%d  loss %.4f  (%s)  %s", step, self.max_steps, float(logs["loss"]), terms, speed)

    def _loop(self) -> dict:
        run, max_minutes = self.config.run, self.config.schedule.max_minutes
        consecutive_bad, logs, rate, first_step_seconds, first_batch_seconds = 0, {}, None, None, None
        start = self._loop_started = time.monotonic()
        last_log, step_rate = start, StepRate()
        iterator = iter(self.dataset)
        while self.step < self.max_steps and not self._stopping():
            batch = self._next_batch(iterator)
            if first_batch_seconds is None:
                first_batch_seconds = time.monotonic() - start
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
                if consecutive_bad >= run.max_consecutive_nonfinite:
                    raise TrainingError(
                        f"{consecutive_bad} consecutive skipped steps (bad batch or non-finite loss) at "
                        f"step {self.step}: check the "
                        "data (μ, poses, images) and the learning rate; the last good checkpoint is "
                        f"{self.manager.latest_checkpoint}"
                    )
                continue
            consecutive_bad = 0
            step, now = self.step, time.monotonic()
            rate = step_rate.update(step, now)
            if rate is None:  # this process's first step
                first_step_seconds = now - start
                logging.info("first step in %.1f s (tracing and compiling the step function included; "
                             "the rate and ETA leave it out)", first_step_seconds)
            if step % run.summary_every_steps == 0:
                write_scalars(self.writer, step, logs, self.optimizer.learning_rate, self.nonfinite_steps, rate,
                              self.images_per_step)
            if step % run.image_summary_every_steps == 0:
                write_images(self.writer, step, self.model, self.strategy.experimental_local_results(batch)[0],
                             self.config.loss)
            if step % run.checkpoint_every_steps == 0:
                self.save()
            if max_minutes and now - start >= 60.0 * max_minutes and step < self.max_steps:
                logging.info("time limit of %g min reached at step %d", max_minutes, step)
                self.time_limit_reached = True
            if now - last_log >= run.log_every_seconds or step == self.max_steps:
                last_log = now
                self._progress(logs, step, rate, now - start)
        saved = self.save(final=not self.stopping_for_signal)
        if self.role.count > 1:  # every worker saved: they leave together (none sees the others vanish)
            self._stop_votes.barrier()
        logging.info("%s at step %d: %s", "stopped" if self.stopping_for_signal else "finished", self.step, saved)
        return {
            "step": self.step,
            "stopped": self.stopping_for_signal,
            "stopped_by": self.stop_signal,
            "time_limit_reached": self.time_limit_reached,
            "checkpoint": saved,
            "nonfinite_steps": int(self.nonfinite_steps.numpy()),
            # this process's steps after its first (`StepRate`), checkpoints included; None for one step
            "steps_per_second": rate,
            # from the loop's start to the end of this process's first step (tracing, compiling, the
            # first batch); None when no step ran
            "first_step_seconds": first_step_seconds,
            # from the loop's start to the first batch (the pipeline's start and the first decodes)
            "first_batch_seconds": first_batch_seconds,
            **{k: float(v) for k, v in logs.items() if k != "finite"},
        }
