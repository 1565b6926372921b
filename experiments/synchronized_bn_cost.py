"""What synchronized batch norm costs: the network's forward and backward pass over two replicas,
with each implementation of the synchronized layer, alternating call by call in one process.

    python experiments/synchronized_bn_cost.py --height=256 --width=512 --pairs=2

The CPU is split into two logical devices joined by the collective all-reduce that
MultiWorkerMirroredStrategy uses between machines (`CollectiveAllReduce`, in one process), so the
replicas' communication costs little and what differs is the layers' arithmetic:

* fused:  this version's layer (`rmd_tf.model.fused_batch_norm`): the fused kernels forward and
          backward, one packed all-reduce each way;
* packed: the layer before it: the same packed all-reduces, around Keras' element-wise ops
          (~10 forward and ~20 backward on every activation);
* local:  the fused layer not synchronized (each replica its own statistics, no all-reduce): what
          one worker's step runs, the floor;
* keras:  Keras' own synchronized layer (three all-reduces forward, two backward), with --keras.

Each variant is its own copy of the ResNet50 U-Net (random encoder, the same initial weights);
the loss is the mean of its outputs. Prints one JSON line: the median seconds per call of each
variant and every call's time.
"""

import json
import statistics
import time

import keras
import tensorflow as tf
from absl import app, flags
from tensorflow.python.distribute.cross_device_ops import CollectiveAllReduce

from rmd_tf.bench.device import cpu_line
from rmd_tf.bench.measure import network_pass
from rmd_tf.model import build_relative_depthnet
from rmd_tf.model.depth_net import batch_norm_layers, synchronize_batch_norm
from rmd_tf.train.components import split_cpu

flags.DEFINE_enum("precision", "float32", ["float32", "mixed_bfloat16"], "Keras dtype policy of the network.")
flags.DEFINE_integer("height", 256, "Image height (a multiple of 32).")
flags.DEFINE_integer("width", 512, "Image width (a multiple of 32).")
flags.DEFINE_integer("pairs", 2, "View pairs per replica (2 images each).")
flags.DEFINE_integer("warmup", 1, "Untimed calls of each variant before timing.")
flags.DEFINE_integer("repeats", 5, "Timed calls of each variant, alternating; the median is reported.")
flags.DEFINE_bool("keras", False, "Also time Keras' own synchronized layer.")
FLAGS = flags.FLAGS


def _variant(strategy, name: str):
    keras.utils.set_random_seed(0)
    with strategy.scope():
        model = build_relative_depthnet((FLAGS.height, FLAGS.width), fused_batch_norm=name != "keras")
    synchronize_batch_norm(model, synchronized=name != "local")
    if name == "packed":
        for layer in batch_norm_layers(model):
            layer._fusable = lambda inputs, mask: False  # Keras' call, around the packed _moments
    images = tf.random.uniform([2 * FLAGS.pairs, FLAGS.height, FLAGS.width, 3], seed=1)

    @tf.function(autograph=False)
    def call():
        per_replica = strategy.run(lambda: network_pass(model, images))
        return strategy.reduce(tf.distribute.ReduceOp.SUM, per_replica, axis=None)

    return lambda: float(call())


def main(argv) -> None:
    del argv
    split_cpu(2)
    keras.mixed_precision.set_global_policy(FLAGS.precision)
    devices = [d.name for d in tf.config.list_logical_devices("CPU")]
    options = tf.distribute.experimental.CommunicationOptions()
    strategy = tf.distribute.MirroredStrategy(devices, cross_device_ops=CollectiveAllReduce(devices, 2, options))
    names = ["fused", "packed", "local"] + (["keras"] if FLAGS.keras else [])
    calls = {name: _variant(strategy, name) for name in names}
    for name in names:
        for _ in range(FLAGS.warmup):
            calls[name]()
    times = {name: [] for name in names}
    for _ in range(FLAGS.repeats):
        for name in names:
            start = time.perf_counter()
            calls[name]()
            times[name].append(time.perf_counter() - start)
    result = {"cpu": cpu_line(), "size": f"{FLAGS.height}x{FLAGS.width}", "pairs_per_replica": FLAGS.pairs,
              "precision": FLAGS.precision}
    for name in names:
        result[name] = round(statistics.median(times[name]), 3)
        result[f"{name}_all"] = [round(t, 3) for t in times[name]]
    print(json.dumps(result))


if __name__ == "__main__":
    app.run(main)
