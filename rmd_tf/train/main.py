"""`rmd-train`: trains Relative DepthNet on one or several manifests.

    rmd-train --manifests=workspace/manifests/kitti/manifest.json --model_dir=workspace/runs/kitti
    rmd-train --flagfile=experiments/mc_kitti_st.flags

Every hyper-parameter of the paper is a flag with the paper's value as default
(`rmd-train --helpfull`). Rerunning the same command resumes from the last
checkpoint; SIGTERM saves a checkpoint before exiting.

Exit status: 0 finished (max steps or --max_minutes), 1 stopped by SIGTERM (rerun to resume),
2 bad input (flags, manifests), 3 training failed (repeated bad steps, unreadable data).
"""

from __future__ import annotations

import json
import sys

from absl import flags, logging

from rmd_tf.cli import run_app
from rmd_tf.train import config as train_config
from rmd_tf.train.components import split_cpu

FLAGS = flags.FLAGS
TRAINING_FAILED_EXIT = 3


def main(argv) -> int:
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    config = train_config.from_flags()
    split_cpu(config.runtime.logical_cpu_devices)
    from rmd_tf.train.trainer import Trainer, TrainingError  # noqa: PLC0415  (after the devices are set up)

    try:
        result = Trainer(config).run()
    except TrainingError as error:
        print(f"error: {error}", file=sys.stderr)
        return TRAINING_FAILED_EXIT
    logging.info("result: %s", json.dumps(result))
    print(json.dumps(result))
    if result["stopped"]:
        print(f"stopped by SIGTERM at step {result['step']}; rerun the same command to resume", file=sys.stderr)
        return 1
    return 0


def run() -> None:
    """Console entry point `rmd-train`."""
    run_app(main, train_config.define_flags)


if __name__ == "__main__":
    run()
