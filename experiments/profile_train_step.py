"""Where the training step's time goes: the network, the loss, and the whole step, timed apart.

    python experiments/profile_train_step.py --precision=mixed_bfloat16 --height=256 --width=512 --pairs=2

Parts, each timed after --warmup calls as the median of --repeats calls (seconds per step):

* network:  forward and backward of the network alone (the loss replaced by the mean of
            its outputs), no optimizer update;
* loss:     forward and backward of `total_loss` alone, on fixed relative depths, with its
            gradient taken with respect to those depths (what the network receives);
* loss_xla: the same with the loss compiled by XLA (the network is not);
* step:     `TrainStep` as `rmd-train` runs it (--jit_compile picks its XLA mode).

The parts need not add up to the step: the step also runs the update and the batch
checks, and the backward pass of the loss and of the network overlap in one graph.
"""

import collections
import json
import statistics
import tempfile
import time
from pathlib import Path

import keras
import tensorflow as tf
from absl import app, flags

from rmd_tf.bench.measure import network_pass, random_batch
from rmd_tf.losses import LossConfig
from rmd_tf.model import build_relative_depthnet
from rmd_tf.train.components import build_optimizer
from rmd_tf.train.config import OptimizerConfig
from rmd_tf.train.step import TrainStep, loss_from_outputs

flags.DEFINE_enum("precision", "mixed_bfloat16", ["float32", "mixed_bfloat16", "mixed_float16"],
                  "Keras dtype policy of the network.")
flags.DEFINE_integer("height", 256, "Image height (a multiple of 32).")
flags.DEFINE_integer("width", 512, "Image width (a multiple of 32).")
flags.DEFINE_integer("pairs", 2, "View pairs per step (2 images each).")
flags.DEFINE_integer("warmup", 2, "Untimed calls before timing (tracing, first allocations).")
flags.DEFINE_integer("repeats", 5, "Timed calls; the median is reported.")
flags.DEFINE_list("parts", ["network", "loss", "loss_xla", "step"], "Parts to time (see the docstring).")
flags.DEFINE_integer("top", 0, "Also trace one step with the TensorFlow profiler and print the N op types "
                     "and the N ops that took the most time (0: no trace).")
flags.DEFINE_bool("fused_batch_norm", True, "Batch norm in the fused kernel (False: Keras' own layer).")
flags.DEFINE_bool("loss_jit_compile", True, "The step's --loss_jit_compile (XLA for the loss alone).")
flags.DEFINE_enum("compare", "none", ["none", "fused_batch_norm", "loss_jit_compile"],
                  "Time the step with this option on and off, the two alternating call by call in one "
                  "process, so that the machine's drifts (other tenants, frequency) hit both alike.")
flags.DEFINE_integer("inter_op_threads", 0, "tf.config inter-op threads (0: TensorFlow's default).")
flags.DEFINE_integer("intra_op_threads", 0, "tf.config intra-op threads (0: TensorFlow's default).")
flags.DEFINE_bool("jit_compile", False, "The step's --jit_compile (XLA for its forward and backward pass).")
FLAGS = flags.FLAGS


def median_seconds(call) -> float:
    for _ in range(FLAGS.warmup):
        call()
    times = []
    for _ in range(FLAGS.repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


# Profiler events that contain other events (the executor, thread-pool work), left out of the sums.
CONTAINER_EVENTS = ("ExecutorState::Process", "ParallelFor", "FunctionRun", "KernelAndDeviceFunc::Run")


def op_times(call, top: int) -> dict:
    """Seconds per op type and per op of one traced `call`, the `top` largest of each."""
    from tensorflow.tsl.profiler.protobuf import xplane_pb2

    with tempfile.TemporaryDirectory() as folder:
        tf.profiler.experimental.start(folder)
        call()
        tf.profiler.experimental.stop()
        space = xplane_pb2.XSpace()
        space.ParseFromString(next(Path(folder).rglob("*.xplane.pb")).read_bytes())
    by_type, by_op = collections.Counter(), collections.Counter()
    for plane in space.planes:
        for line in plane.lines:
            if not line.name.startswith("tf_Compute"):
                continue
            for event in line.events:
                name = plane.event_metadata[event.metadata_id].name
                if name in CONTAINER_EVENTS or ":" not in name:
                    continue
                seconds = event.duration_ps / 1e12
                by_type[name.rsplit(":", 1)[1]] += seconds
                by_op[name] += seconds
    return {"total_op_seconds": round(sum(by_type.values()), 3),
            "op_types": {k: round(v, 4) for k, v in by_type.most_common(top)},
            "ops": {k: round(v, 4) for k, v in by_op.most_common(top)}}


def main(argv):
    del argv
    tf.config.threading.set_inter_op_parallelism_threads(FLAGS.inter_op_threads)
    tf.config.threading.set_intra_op_parallelism_threads(FLAGS.intra_op_threads)
    keras.mixed_precision.set_global_policy(FLAGS.precision)
    keras.utils.set_random_seed(0)
    height, width, pairs = FLAGS.height, FLAGS.width, FLAGS.pairs
    model = build_relative_depthnet((height, width), fused_batch_norm=FLAGS.fused_batch_norm)
    batch = random_batch(pairs, height, width)
    images = tf.concat([batch["image1"], batch["image2"]], 0)
    config = LossConfig()
    results = {"fused_batch_norm": FLAGS.fused_batch_norm, "loss_jit_compile": FLAGS.loss_jit_compile,
               "precision": FLAGS.precision, "size": f"{height}x{width}", "pairs": pairs}

    if "network" in FLAGS.parts:
        @tf.function(autograph=False)
        def network():
            return network_pass(model, images)

        results["network"] = median_seconds(lambda: network().numpy())

    relative = [tf.Variable(tf.random.normal([2 * pairs, height // s, width // s, 1], stddev=0.1, seed=s))
                for s in (1, 2, 4, 8)]

    def loss_and_gradient():
        with tf.GradientTape() as tape:
            loss = tf.reduce_mean(loss_from_outputs(batch, relative, config).total)
        gradients = tape.gradient(loss, relative)
        return loss + tf.add_n([tf.reduce_sum(g) for g in gradients]) * 0.0

    for part, jit in (("loss", False), ("loss_xla", True)):
        if part in FLAGS.parts:
            compiled = tf.function(loss_and_gradient, autograph=False, jit_compile=jit)
            results[part] = median_seconds(lambda compiled=compiled: compiled().numpy())

    def make_step(fused_batch_norm: bool, loss_jit_compile: bool):
        keras.utils.set_random_seed(0)
        step_model = model
        if fused_batch_norm != FLAGS.fused_batch_norm:
            step_model = build_relative_depthnet((height, width), fused_batch_norm=fused_batch_norm)
        optimizer = build_optimizer(OptimizerConfig(), 100, FLAGS.precision, tf.distribute.get_strategy())
        step = TrainStep(step_model, optimizer, config, global_batch_size=pairs,
                         jit_compile=FLAGS.jit_compile, loss_jit_compile=loss_jit_compile)
        return lambda: step(batch)["loss"].numpy()

    if "step" in FLAGS.parts and FLAGS.compare == "none":
        call = make_step(FLAGS.fused_batch_norm, FLAGS.loss_jit_compile)
        results["step"] = median_seconds(call)
        results["step_images_per_second"] = 2 * pairs / results["step"]
        if FLAGS.top:
            results["step_trace"] = op_times(call, FLAGS.top)
    elif "step" in FLAGS.parts:
        options = {"fused_batch_norm": FLAGS.fused_batch_norm, "loss_jit_compile": FLAGS.loss_jit_compile}
        calls = {}
        for value in (True, False):
            calls[value] = make_step(**{**options, FLAGS.compare: value})
            for _ in range(FLAGS.warmup):
                calls[value]()
        times = {True: [], False: []}
        for _ in range(FLAGS.repeats):
            for value in (True, False):
                start = time.perf_counter()
                calls[value]()
                times[value].append(time.perf_counter() - start)
        for value in (True, False):
            results[f"step_{FLAGS.compare}={value}"] = statistics.median(times[value])
            results[f"step_{FLAGS.compare}={value}_all"] = [round(t, 3) for t in times[value]]
        results["speed-up"] = statistics.median(times[False]) / statistics.median(times[True])
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in results.items()}, indent=1))


if __name__ == "__main__":
    app.run(main)
