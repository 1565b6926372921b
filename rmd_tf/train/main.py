"""`rmd-train`: trains Relative DepthNet on one or several manifests.

    rmd-train --manifests=workspace/manifests/kitti/manifest.json --model_dir=workspace/runs/kitti
    rmd-train --flagfile=experiments/mc_kitti_st.flags

Every hyper-parameter of the paper is a flag with the paper's value as default
(`rmd-train --helpfull`). Rerunning the same command resumes from the last
checkpoint; SIGTERM and SIGINT (Ctrl-C) save a checkpoint at the current step before exiting.
Nothing is written before the flags, the manifests and the model have been checked.

Several machines: the same command on each, with TF_CONFIG naming the cluster and this worker and
--strategy=multi_worker (`rmd_tf.train.workers`, docs/training.md#training-on-several-machines).

Exit status: 0 finished (max steps or --max_minutes), 1 stopped by SIGTERM or SIGINT, sent to this
worker or another (rerun to resume), 2 bad input (flags, TF_CONFIG, manifests, a checkpoint to
resume from that does not read), 3 training failed (repeated bad steps, unreadable data, another
worker lost), 4 unexpected error (the one line names the log file with the traceback).
"""

from __future__ import annotations

import json
import sys
import time

from absl import flags, logging

from rmd_tf.cli import run_app
from rmd_tf.errors import InputError
from rmd_tf.run_dir import RunDir
from rmd_tf.train import config as train_config
from rmd_tf.train.workers import role_for

FLAGS = flags.FLAGS
TRAINING_FAILED_EXIT = 3


def main(argv) -> int:
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    started = time.monotonic()
    config = train_config.from_flags()
    train_config.check_before_start(config)
    role = role_for(config.runtime.strategy)  # TF_CONFIG, checked before any worker connects
    if config.data.pipeline.batch_size % role.count:
        raise InputError(f"--batch_size={config.data.pipeline.batch_size} does not split over {role.count} workers: "
                         "give a multiple of the worker count (the global batch is split over the workers)")
    # TensorFlow is imported once the flags are checked, so `--help` and flag errors are instant.
    from rmd_tf.train.components import check_data, encoder_weights, split_cpu  # noqa: PLC0415

    imported = time.monotonic()
    split_cpu(config.runtime.logical_cpu_devices)
    from rmd_tf.train.restore import check_resumable  # noqa: PLC0415

    check_resumable(RunDir(config.run.model_dir))  # a damaged checkpoint is bad input, named before the build
    # Several workers: the data is checked before they connect, so a refused run is refused on every
    # one alike. One process checks it where it always has, after the model is built (`Trainer`).
    tables = check_data(config.data) if role.count > 1 else None
    checked = time.monotonic()
    from rmd_tf.model.encoder import resolve_weights  # noqa: PLC0415

    resolve_weights(encoder_weights(config.runtime.encoder_weights))  # a weights file that is not there
    from rmd_tf.train.trainer import Trainer, TrainingError  # noqa: PLC0415  (after the devices are set up)

    try:
        result = Trainer(config, role, tables).run()
    except TrainingError as error:
        print(f"error: {error}", file=sys.stderr)
        return TRAINING_FAILED_EXIT
    except KeyboardInterrupt:  # Ctrl-C before the first step: the run folder is as it was
        print("interrupted before training started; nothing was written", file=sys.stderr)
        return 1
    # Start-up apart from TensorFlow's import: the checks made before the build (the data's too with
    # several workers), then the build (setup_seconds); the first step's own time is first_step_seconds.
    result.update(import_seconds=imported - started, check_seconds=checked - imported)
    logging.info("start-up %.1f s before the first step: TensorFlow's import and the flags %.1f s, the rest %.1f s "
                 "(checks, model, optimizer, data, step)", result["import_seconds"] + result["check_seconds"] +
                 result["setup_seconds"], result["import_seconds"], result["check_seconds"] + result["setup_seconds"])
    logging.info("result: %s", json.dumps(result))
    print(json.dumps(result))
    if result["stopped"]:
        how = "interrupted" if result["stopped_by"] == "SIGINT" else f"stopped by {result['stopped_by']}"
        print(f"{how} at step {result['step']}; rerun the same command to resume", file=sys.stderr)
        return 1
    return 0


def run() -> None:
    """Console entry point `rmd-train`."""
    run_app(main, train_config.define_flags)


if __name__ == "__main__":
    run()
