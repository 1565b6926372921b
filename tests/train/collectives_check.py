"""Run by test_collectives.py in its own process: the CPU must be split before TensorFlow starts.

    python tests/train/collectives_check.py

Two logical CPUs joined by the collective all-reduce that MultiWorkerMirroredStrategy uses
between machines (`CollectiveAllReduce`, here inside one process), so that the traced graphs
hold the same collective ops as a multi-worker run's. Prints one JSON line:

- the synchronised batch norm against Keras' own synchronised layer on the same two replicas'
  inputs: outputs, gradients and moving statistics (largest absolute differences), in float32
  and in mixed_bfloat16;
- one training step of the small conv net of training_helpers under this strategy against the
  default strategy on the whole batch: losses and the relative difference of the updates. The
  loss is a cheap stand-in (tracing the paper's loss takes 25 s per replica here, and what is
  checked is the step's distribution; tests/train/test_training.py's slow mirrored test and
  test_multi_worker.py run the real loss);
- the collective all-reduce ops in the traced step (every nested function included) and the
  network's batch-norm layers, so that the test can hold the step to one all-reduce per layer
  each way plus the packed gradients.
"""

import json
import sys
from pathlib import Path

import keras
import numpy as np
import tensorflow as tf
from tensorflow.python.distribute.cross_device_ops import CollectiveAllReduce

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/, for training_helpers

from rmd_tf.model.depth_net import batch_norm_layers  # noqa: E402
from rmd_tf.model.fused_batch_norm import FusedBatchNormalization  # noqa: E402
from rmd_tf.losses.multi_view import LossOutput  # noqa: E402
from rmd_tf.train import step as step_module  # noqa: E402
from rmd_tf.train.components import split_cpu  # noqa: E402
from rmd_tf.train.step import TrainStep  # noqa: E402
from test_train_step import B, make_batch  # noqa: E402
from training_helpers import small_net_and_sgd  # noqa: E402

split_cpu(2)
DEVICES = [d.name for d in tf.config.list_logical_devices("CPU")]


def collective_strategy() -> tf.distribute.MirroredStrategy:
    options = tf.distribute.experimental.CommunicationOptions()
    return tf.distribute.MirroredStrategy(DEVICES, cross_device_ops=CollectiveAllReduce(DEVICES, len(DEVICES), options))


def batch_norm_differences(strategy, dtype: str = "float32") -> dict:
    """Our synchronised layer and Keras' on the same per-replica inputs, forward and backward;
    `dtype` the layers' dtype policy (mixed_bfloat16: bfloat16 inputs and outputs)."""
    rng = np.random.default_rng(2)
    compute = tf.bfloat16 if dtype == "mixed_bfloat16" else tf.float32
    inputs = [tf.cast(rng.normal(3.0, 2.0, (2, 5, 6, 4)), compute) for _ in DEVICES]
    weights = tf.constant(rng.normal(size=(1, 5, 6, 4)), tf.float32)
    with strategy.scope():
        ours = FusedBatchNormalization(synchronized=True, dtype=dtype)
        keras_layer = keras.layers.BatchNormalization(synchronized=True, dtype=dtype)
        for layer in (ours, keras_layer):
            layer.build((None, 5, 6, 4))
            layer.gamma.assign(tf.constant([0.5, 1.0, 1.5, 2.0]))
            layer.beta.assign(tf.constant([0.1, -0.2, 0.3, -0.4]))

    stacked = tf.stack(inputs)

    def replica(layer):
        x = tf.gather(stacked, tf.distribute.get_replica_context().replica_id_in_sync_group)
        with tf.GradientTape() as tape:
            tape.watch(x)
            y = layer(x, training=True)
            loss = tf.reduce_sum(tf.cast(y, tf.float32) * weights)
        return (y, *tape.gradient(loss, [x, layer.gamma, layer.beta]))

    @tf.function
    def run(layer):
        return strategy.run(replica, args=(layer,))

    results = [[strategy.experimental_local_results(v) for v in run(layer)] for layer in (ours, keras_layer)]
    differences = {}
    for name, a, b in zip(("output", "input_gradient", "gamma_gradient", "beta_gradient"), *results):
        differences[name] = max(float(np.max(np.abs(_numpy(x) - _numpy(y)))) for x, y in zip(a, b))
    for name in ("moving_mean", "moving_variance"):
        differences[name] = float(np.max(np.abs(getattr(ours, name).numpy() - getattr(keras_layer, name).numpy())))
    # The global statistics: the layer on the two halves equals one layer on the whole batch.
    whole = keras.layers.BatchNormalization()
    whole.build((None, 5, 6, 4))
    whole.gamma.assign(ours.gamma.numpy())
    whole.beta.assign(ours.beta.numpy())
    expected = whole(tf.cast(tf.concat(inputs, 0), tf.float32), training=True).numpy()
    got = np.concatenate([_numpy(v) for v in results[0][0]])
    differences["output_vs_whole_batch"] = float(np.max(np.abs(expected - got)))
    return differences


def _numpy(tensor) -> np.ndarray:
    return tf.cast(tensor, tf.float32).numpy()


def stand_in_loss(batch, outputs, config, compiled=None) -> LossOutput:
    """Per pair: each scale's depth against a function of the images, two terms (two log entries)."""
    terms, pairs = {}, tf.shape(batch["image1"])[0]
    for scale, output in enumerate(outputs):
        size = tf.shape(output)[1:3]
        target = tf.image.resize(tf.concat([batch["image1"], batch["image2"]], 0), size)
        error = tf.reduce_mean(tf.square(output - tf.reduce_mean(target, -1, keepdims=True)), [1, 2, 3])
        terms[f"fit/scale{scale + 1}"] = error[:pairs] + error[pairs:]
    terms["fit"] = tf.add_n(list(terms.values()))
    terms["size"] = tf.reduce_mean(tf.abs(outputs[0]), [1, 2, 3])[:pairs]
    return LossOutput(total=terms["fit"] + 0.1 * terms["size"], terms=terms, outputs={})


step_module.loss_from_outputs = stand_in_loss


def collective_ops(function, *args) -> int:
    graph = function.get_concrete_function(*args).graph.as_graph_def()
    nodes = list(graph.node) + [node for f in graph.library.function for node in f.node_def]
    return sum(1 for node in nodes if node.op.startswith("CollectiveReduce"))


def one_step(strategy):
    model, optimizer = small_net_and_sgd(strategy)
    before = [w.numpy() for w in model.trainable_weights]
    step = TrainStep(model, optimizer, global_batch_size=B, strategy=strategy, loss_jit_compile=False)
    dataset = tf.data.Dataset.from_tensors(make_batch(np.random.default_rng(0)))
    if strategy.num_replicas_in_sync > 1:
        dataset = strategy.experimental_distribute_dataset(dataset)
    batch = next(iter(dataset))
    logs = step(batch)
    assert bool(logs["finite"]), "the step was skipped"
    ops = collective_ops(step._step, batch) if strategy.num_replicas_in_sync > 1 else 0
    update = [w.numpy() - b for w, b in zip(model.trainable_weights, before)]
    return float(logs["loss"]), update, ops, len(batch_norm_layers(model)), len(model.trainable_weights)


strategy = collective_strategy()
differences = batch_norm_differences(strategy)
bfloat16_differences = batch_norm_differences(strategy, "mixed_bfloat16")
default_loss, default_update, _, _, _ = one_step(tf.distribute.get_strategy())
collective_loss, collective_update, ops, layers, weights = one_step(strategy)
largest = max(float(np.max(np.abs(u))) for u in default_update)
difference = max(float(np.max(np.abs(a - b))) for a, b in zip(default_update, collective_update)) / largest
print(json.dumps({
    "replicas": strategy.num_replicas_in_sync,
    "batch_norm": differences,
    "batch_norm_bfloat16": bfloat16_differences,
    "default_loss": default_loss,
    "collective_loss": collective_loss,
    "relative_update_difference": difference,
    "collective_ops": ops,
    "batch_norm_layers": layers,
    "trainable_weights": weights,
}))
