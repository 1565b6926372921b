"""Batch normalization in TensorFlow's fused kernel (FusedBatchNormV3), for speed.

Keras 3's BatchNormalization computes in float32 with separate ops: it casts a bfloat16
input to float32, takes the mean and variance in two reductions, normalises with a chain of
element-wise ops and casts back; its gradient is as many ops again. In ResNet50 those ops
touch every activation of 53 layers several times and cost more than the convolutions'
arithmetic on this CPU. The fused kernel reads bfloat16 or float16 input directly (the
statistics are float32 inside), does the forward pass in one op and the backward pass in
one more, and in inference graphs grappler folds it into the convolution before it.

`FusedBatchNormalization` is a drop-in subclass: the same variables, config, moving-average
update and results (population variance for the moving average, as Keras), so checkpoints
and saved models of either class load into the other. It falls back to Keras' own code for
what the fused kernel cannot do: synchronized statistics across replicas, masks, renorm,
inputs that are not 4-D with channels last.

Synchronized statistics are Keras' formula (the global sum and sum of squares over the global
count) with one all-reduce per layer where Keras makes three: the sum, the sum of squares and
the count travel in one tensor, so the backward pass also has one all-reduce per layer instead
of two. Across workers every all-reduce is a network round trip that the layer waits for, and
the ResNet50 U-Net has 63 batch-norm layers (`experiments/multi_worker_scaling.py`).
"""

from __future__ import annotations

import keras
import tensorflow as tf

_FUSED_DTYPES = (tf.float32, tf.bfloat16, tf.float16)


@keras.saving.register_keras_serializable(package="rmd_tf")
class FusedBatchNormalization(keras.layers.BatchNormalization):
    """keras.layers.BatchNormalization computed by the fused kernel where it can be."""

    def _fusable(self, inputs, mask) -> bool:
        return (
            mask is None
            and not self.renorm
            and not getattr(self, "synchronized", False)
            and len(inputs.shape) == 4
            and self.axis in (-1, 3)
            and tf.as_dtype(inputs.dtype) in _FUSED_DTYPES
            and keras.backend.backend() == "tensorflow"
        )

    def _moments(self, inputs, mask):
        context = tf.distribute.get_replica_context()
        if (not getattr(self, "synchronized", False) or mask is not None or context is None
                or context.num_replicas_in_sync == 1):
            return super()._moments(inputs, mask)
        return synchronized_moments(inputs, self._reduction_axes, context)

    def call(self, inputs, training=None, mask=None):
        if not self._fusable(inputs, mask):
            return super().call(inputs, training=training, mask=mask)
        channels = inputs.shape[-1]
        scale = tf.cast(self.gamma, tf.float32) if self.scale else tf.ones([channels], tf.float32)
        offset = tf.cast(self.beta, tf.float32) if self.center else tf.zeros([channels], tf.float32)
        if training and self.trainable:
            empty = tf.constant([], tf.float32)
            outputs, mean, variance, *_ = tf.raw_ops.FusedBatchNormV3(
                x=inputs, scale=scale, offset=offset, mean=empty, variance=empty,
                epsilon=self.epsilon, exponential_avg_factor=1.0, data_format="NHWC", is_training=True,
            )
            # The kernel returns the unbiased (n - 1) variance for the moving average; Keras
            # keeps the population variance, which is also what normalised this batch.
            count = tf.cast(tf.reduce_prod(tf.shape(inputs)[:3]), tf.float32)
            variance = variance * (count - 1.0) / tf.maximum(count, 1.0)
            momentum = self.momentum
            self.moving_mean.assign(self.moving_mean * momentum + tf.cast(mean, self.moving_mean.dtype) * (1.0 - momentum))
            self.moving_variance.assign(
                self.moving_variance * momentum + tf.cast(variance, self.moving_variance.dtype) * (1.0 - momentum)
            )
        else:
            outputs = tf.raw_ops.FusedBatchNormV3(
                x=inputs, scale=scale, offset=offset,
                mean=tf.cast(self.moving_mean, tf.float32), variance=tf.cast(self.moving_variance, tf.float32),
                epsilon=self.epsilon, exponential_avg_factor=1.0, data_format="NHWC", is_training=False,
            )[0]
        return tf.cast(outputs, self.compute_dtype)


def synchronized_moments(inputs: tf.Tensor, axes, context: tf.distribute.ReplicaContext):
    """The mean and (population) variance over `axes` of the global batch, in one all-reduce.

    Keras' formula and order of operations (E[x^2] - E[x]^2 from the summed sums, the count
    summed as well), so the statistics equal Keras' synchronized ones bit for bit.
    """
    axes = list(axes)
    inputs = tf.cast(inputs, tf.float32)  # Keras' layer has cast already; statistics in float32 as Keras
    local_sum = tf.reduce_sum(inputs, axis=axes, keepdims=True)
    local_squared_sum = tf.reduce_sum(tf.square(inputs), axis=axes, keepdims=True)
    local_count = tf.cast(tf.reduce_prod(tf.gather(tf.shape(inputs), axes)), tf.float32)
    channels = tf.shape(local_sum)
    packed = tf.concat([tf.reshape(local_sum, [-1]), tf.reshape(local_squared_sum, [-1]),
                        tf.reshape(local_count, [1])], axis=0)
    packed = context.all_reduce(tf.distribute.ReduceOp.SUM, packed)
    size = tf.size(local_sum)
    y_sum = tf.reshape(packed[:size], channels)
    y_squared_sum = tf.reshape(packed[size:2 * size], channels)
    count_sum = packed[2 * size]
    mean = tf.math.divide_no_nan(y_sum, count_sum)
    y_squared_mean = tf.math.divide_no_nan(y_squared_sum, count_sum)
    variance = tf.maximum(y_squared_mean - tf.square(mean), 0.0)
    return tf.squeeze(mean, axes), tf.squeeze(variance, axes)


def with_fused_batch_norm(model: keras.Model) -> keras.Model:
    """A copy of a functional `model` whose BatchNormalization layers are fused ones.

    Every other layer is rebuilt from its config; the weights are copied, so the copy
    computes what `model` computes.
    """

    def clone(layer):
        if type(layer) is keras.layers.BatchNormalization:
            return FusedBatchNormalization.from_config(layer.get_config())
        return layer.__class__.from_config(layer.get_config())

    copy = keras.models.clone_model(model, clone_function=clone)
    copy.set_weights(model.get_weights())
    return copy
