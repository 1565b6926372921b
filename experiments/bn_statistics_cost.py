"""What recomputing batch-norm statistics before each checkpoint costs against a training step.

    python experiments/bn_statistics_cost.py --work_dir=/tmp/bn_cost

A 12-step run at 96x128 with 4 pairs per step on 16 synthetic indoor pairs (so 4 distinct
batches), a checkpoint every 4 steps. The log shows the first step's time on its own line, the
steps' rate, and "batch-norm statistics recomputed over N batch(es) in S s" at each checkpoint:
compare S / N with the seconds per step (8 images per step / img/s).
"""

from pathlib import Path

from absl import app, flags, logging

from rmd_tf.config_flags import override
from rmd_tf.synthetic import write_stereo_dataset
from rmd_tf.train.config import TrainConfig
from rmd_tf.train.trainer import Trainer

flags.DEFINE_string("work_dir", None, "Folder for the data and the run (created; the run must not exist).")
flags.mark_flag_as_required("work_dir")


def main(argv) -> None:
    del argv
    work = Path(flags.FLAGS.work_dir)
    manifest = write_stereo_dataset(work / "data", "indoor", list(range(16)), 96, 128)
    config = override(TrainConfig(), manifests=[str(manifest)], model_dir=str(work / "run"), height=96, width=128,
                      batch_size=4, max_steps=12, learning_rate=1e-3, encoder_weights="none", precision="float32",
                      augment=False, checkpoint_every_steps=4, log_every_seconds=0.0, loss_jit_compile=False,
                      checkpoint_bn_recalibration_batches=8, bn_recalibration_batches=50)
    logging.info("finished: %s", Trainer(config).run()["checkpoint"])


if __name__ == "__main__":
    app.run(main)
