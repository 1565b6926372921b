"""Throughput of the tf.data pipeline (pairs/s) on KITTI-sized synthetic stereo pairs.

    python experiments/pipeline_benchmark.py --height=256 --width=512 --batch_size=12

Renders --num_pairs synthetic street stereo pairs at 375x1242 (KITTI's size) as
PNG files in a temporary folder, writes their manifest, and times the full
pipeline (decode, resize, augmentation, batching) over --num_batches batches.
"""

import tempfile

from absl import app, flags

from rmd_tf.data.pipeline import PipelineConfig, benchmark_pipeline, make_dataset
from rmd_tf.data.synthetic_dataset import write_stereo_dataset

flags.DEFINE_integer("height", 256, "Training height.")
flags.DEFINE_integer("width", 512, "Training width.")
flags.DEFINE_integer("batch_size", 12, "Pairs per batch.")
flags.DEFINE_integer("num_pairs", 8, "Distinct synthetic pairs rendered (repeated by the pipeline).")
flags.DEFINE_integer("num_batches", 50, "Batches timed after the warm-up.")
flags.DEFINE_bool("augment", True, "Time with augmentation.")
FLAGS = flags.FLAGS


def main(argv):
    del argv
    with tempfile.TemporaryDirectory() as folder:
        manifest = write_stereo_dataset(folder, "outdoor", list(range(FLAGS.num_pairs)), 375, 1242)
        config = PipelineConfig(
            height=FLAGS.height, width=FLAGS.width, batch_size=FLAGS.batch_size, augment=FLAGS.augment
        )
        rate = benchmark_pipeline(make_dataset([manifest], config=config), FLAGS.num_batches)
    print(f"pipeline: {rate:.1f} pairs/s at {FLAGS.height}x{FLAGS.width}, batch {FLAGS.batch_size}, "
          f"augment={FLAGS.augment}, 375x1242 PNG sources")


if __name__ == "__main__":
    app.run(main)
