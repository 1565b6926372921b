"""Run by test_training.py in its own process: the CPU must be split before TensorFlow starts.

    python tests/train/distributed_check.py [PRECISION]    # float32 (default) or mixed_float16

Prints one JSON line: the loss of one training step on the same batch under the
default strategy and under MirroredStrategy over two logical CPUs, and how much
the two weight updates differ. The network is the small 4-scale conv net with
batch norm of training_helpers rather than the ResNet50 U-Net: what is checked is the step's
distribution (per-replica losses, gradient reduction, synchronised batch norm,
one update, and under mixed_float16 the loss scaling), and tracing ResNet50 four times
would cost minutes.
"""

import json
import sys
from pathlib import Path

import keras
import numpy as np
import tensorflow as tf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/, for training_helpers

from rmd_tf.train.components import split_cpu  # noqa: E402
from rmd_tf.train.step import TrainStep  # noqa: E402
from test_train_step import B, make_batch  # noqa: E402  (the same batch as the single-device step test)
from training_helpers import small_net_and_sgd  # noqa: E402

PRECISION = sys.argv[1] if len(sys.argv) > 1 else "float32"
split_cpu(2)
keras.mixed_precision.set_global_policy(PRECISION)


def one_step(strategy):
    model, optimizer = small_net_and_sgd(strategy, loss_scaled=PRECISION == "mixed_float16")
    before = [w.numpy() for w in model.trainable_weights]
    step = TrainStep(model, optimizer, global_batch_size=B, strategy=strategy)
    dataset = tf.data.Dataset.from_tensors(make_batch(np.random.default_rng(0)))
    if strategy.num_replicas_in_sync > 1:
        dataset = strategy.experimental_distribute_dataset(dataset)
    logs = [step(b) for b in dataset][0]
    assert bool(logs["finite"]), "the step was skipped"
    return float(logs["loss"]), [w.numpy() - b for w, b in zip(model.trainable_weights, before)]


default_loss, default_update = one_step(tf.distribute.get_strategy())
mirrored = tf.distribute.MirroredStrategy([d.name for d in tf.config.list_logical_devices("CPU")])
mirrored_loss, mirrored_update = one_step(mirrored)
largest = max(float(np.max(np.abs(u))) for u in default_update)
difference = max(float(np.max(np.abs(a - b))) for a, b in zip(default_update, mirrored_update)) / largest
print(json.dumps({
    "precision": keras.mixed_precision.global_policy().name,
    "replicas": mirrored.num_replicas_in_sync,
    "default_loss": default_loss,
    "mirrored_loss": mirrored_loss,
    "relative_update_difference": difference,
}))
