"""Images/s of the full training step (network, scale transform, warp both ways, every loss, Adam).

    python experiments/train_step_benchmark.py --precision=float32 --height=256 --width=512 --pairs=2

Times `rmd_tf.train.step.TrainStep` on a fixed random batch (the pipeline is
measured separately): --warmup steps are excluded, then the median of --steps
step times is reported with its spread.
"""

import json
import time

import keras
import numpy as np
from absl import app, flags

from rmd_tf.bench.measure import random_batch
from rmd_tf.model import build_relative_depthnet
from rmd_tf.train.step import TrainStep

flags.DEFINE_enum("precision", "float32", ["float32", "mixed_bfloat16", "mixed_float16"], "Keras dtype policy.")
flags.DEFINE_integer("height", 256, "Image height.")
flags.DEFINE_integer("width", 512, "Image width.")
flags.DEFINE_integer("pairs", 2, "View pairs per step (2 images each).")
flags.DEFINE_integer("warmup", 2, "Steps excluded (tracing, first allocations).")
flags.DEFINE_integer("steps", 5, "Timed steps.")
flags.DEFINE_bool("jit_compile", False, "XLA for the forward and backward pass.")
FLAGS = flags.FLAGS


def main(argv):
    del argv
    keras.mixed_precision.set_global_policy(FLAGS.precision)
    model = build_relative_depthnet((FLAGS.height, FLAGS.width))
    optimizer = keras.optimizers.Adam(1e-4)
    if FLAGS.precision == "mixed_float16":
        optimizer = keras.optimizers.LossScaleOptimizer(optimizer)
    step = TrainStep(model, optimizer, jit_compile=FLAGS.jit_compile)
    batch = random_batch(FLAGS.pairs, FLAGS.height, FLAGS.width)
    for _ in range(FLAGS.warmup):
        step(batch)["loss"].numpy()
    times = []
    for _ in range(FLAGS.steps):
        start = time.perf_counter()
        step(batch)["loss"].numpy()
        times.append(time.perf_counter() - start)
    images = 2 * FLAGS.pairs
    rates = sorted(images / t for t in times)
    print(json.dumps({
        "precision": FLAGS.precision,
        "jit_compile": FLAGS.jit_compile,
        "size": f"{FLAGS.height}x{FLAGS.width}",
        "pairs": FLAGS.pairs,
        "images_per_second_median": round(float(np.median(rates)), 3),
        "images_per_second_min": round(rates[0], 3),
        "images_per_second_max": round(rates[-1], 3),
        "seconds_per_step_median": round(float(np.median(times)), 3),
    }))


if __name__ == "__main__":
    app.run(main)
