"""What a training step costs with V views per sample against 2 (`--views_per_sample`).

    python experiments/views_step_cost.py --views=2,3 --height=96 --width=128 --pairs=4 --repeats=8

Builds `rmd-train`'s step (`TrainStep`: the network on all V·B images in one pass, the loss
with every view a target reconstructed from the other V−1, the Adam update) for each V on a
fixed random batch (view k is view 1 shifted 8·(k−1) px, μ = 10), traces each once, then times
them in alternation (V=2, V=3, V=2, ...), --repeats steps each, so a noisy shared machine
affects all alike. Prints the median seconds per step of each V, its ratio to the first V and
the CPU, and writes them as JSON with --output.
"""

from __future__ import annotations

import json
import statistics
import time

import keras
import numpy as np
import tensorflow as tf
from absl import app, flags

from rmd_tf.bench.measure import cpu_model, random_batch
from rmd_tf.losses import LossConfig
from rmd_tf.model import build_relative_depthnet
from rmd_tf.train.components import build_optimizer
from rmd_tf.train.config import OptimizerConfig
from rmd_tf.train.step import VALID_VIEWS, TrainStep

flags.DEFINE_list("views", ["2", "3"], "Views per sample to compare (the first is the reference).")
flags.DEFINE_integer("height", 96, "Image height (a multiple of 32).")
flags.DEFINE_integer("width", 128, "Image width (a multiple of 32).")
flags.DEFINE_integer("pairs", 4, "Samples per step.")
flags.DEFINE_integer("repeats", 8, "Timed steps per V (alternating).")
flags.DEFINE_enum("multi_view_reduction", "min", ["min", "mean"], "How the sources of a view are combined.")
flags.DEFINE_string("output", "", "Write the figures as JSON here too.")
FLAGS = flags.FLAGS


def views_batch(views: int, pairs: int, height: int, width: int) -> dict:
    """`random_batch` with views 3..V added: view k shifted 8·(k−1) px, 0.5·(k−1) m of baseline."""
    batch = {key: value.numpy() for key, value in random_batch(pairs, height, width).items()}
    for n in range(3, views + 1):
        T = batch["T_2_from_1"].copy()
        T[:, 0, 3] *= n - 1
        batch.update({f"image{n}": np.roll(batch["image1"], -8 * (n - 1), axis=2), f"K{n}": batch["K1"],
                      f"T_{n}_from_1": T, f"median_depth{n}": batch["median_depth1"]})
    if views > 2:
        batch[VALID_VIEWS] = np.ones((pairs, views), np.float32)
    return {key: tf.constant(value) for key, value in batch.items()}


def main(argv) -> None:
    del argv
    views = [int(v) for v in FLAGS.views]
    keras.mixed_precision.set_global_policy("float32")
    keras.utils.set_random_seed(0)
    model = build_relative_depthnet((FLAGS.height, FLAGS.width))
    config = LossConfig(multi_view_reduction=FLAGS.multi_view_reduction)
    steps, batches = {}, {}
    for count in views:
        optimizer = build_optimizer(OptimizerConfig(), 10_000, "float32", tf.distribute.get_strategy())
        steps[count] = TrainStep(model, optimizer, config, global_batch_size=FLAGS.pairs)
        batches[count] = views_batch(count, FLAGS.pairs, FLAGS.height, FLAGS.width)
        start = time.perf_counter()
        steps[count](batches[count])["loss"].numpy()  # traced and compiled here
        print(f"V={count}: first step {time.perf_counter() - start:.1f} s", flush=True)
    times = {count: [] for count in views}
    for _ in range(FLAGS.repeats):
        for count in views:
            start = time.perf_counter()
            steps[count](batches[count])["loss"].numpy()
            times[count].append(time.perf_counter() - start)
    reference = statistics.median(times[views[0]])
    result = {"cpu": cpu_model(), "height": FLAGS.height, "width": FLAGS.width, "pairs": FLAGS.pairs,
              "repeats": FLAGS.repeats, "multi_view_reduction": FLAGS.multi_view_reduction,
              "seconds_per_step": {count: statistics.median(times[count]) for count in views}}
    for count in views:
        seconds = result["seconds_per_step"][count]
        print(f"V={count}: {seconds:.3f} s/step (median of {FLAGS.repeats}), {seconds / reference:.2f}× V={views[0]}")
    print(f"CPU: {result['cpu']}")
    if FLAGS.output:
        with open(FLAGS.output, "w", encoding="utf-8") as out:
            json.dump(result, out, indent=1)


if __name__ == "__main__":
    app.run(main)
