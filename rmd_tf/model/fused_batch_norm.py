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
what the fused kernel cannot do: masks, renorm, inputs that are not 4-D with channels last.

Synchronized statistics across replicas (`synchronized=True` with several replicas in
training) use the fused kernels too: the statistics are Keras' formula (the global sum and sum
of squares over the global count) from one all-reduce per layer where Keras makes three (the
sum, the sum of squares and the count travel in one tensor); the kernel normalises with them;
the backward pass is the fused gradient kernel with the statistics held fixed, plus the term
through the global statistics, from one more all-reduce per layer (the sums of the output
gradient and of its product with the normalised input; the count is the forward's). Keras' synchronized
layer runs its ~10 forward and ~20 backward element-wise ops on every activation and makes two
all-reduces backward; around the same packed all-reduces those ops made the network's forward
and backward pass about 7% slower on this project's 2-core CPU, where the fused synchronised
layer is as fast as the unsynchronised one (`experiments/synchronized_bn_cost.py`). Across
workers every all-reduce is a network round trip that the layer waits for, and the ResNet50
U-Net has 63 batch-norm layers (`experiments/multi_worker_scaling.py`).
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
            and len(inputs.shape) == 4
            and self.axis in (-1, 3)
            and tf.as_dtype(inputs.dtype) in _FUSED_DTYPES
            and keras.backend.backend() == "tensorflow"
        )

    def _moments(self, inputs, mask):
        context = _synchronizing_context(self)
        if context is None or mask is not None:
            return super()._moments(inputs, mask)
        return synchronized_moments(inputs, self._reduction_axes, context)

    def call(self, inputs, training=None, mask=None):
        if not self._fusable(inputs, mask):
            return super().call(inputs, training=training, mask=mask)
        channels = inputs.shape[-1]
        scale = tf.cast(self.gamma, tf.float32) if self.scale else tf.ones([channels], tf.float32)
        offset = tf.cast(self.beta, tf.float32) if self.center else tf.zeros([channels], tf.float32)
        context = _synchronizing_context(self)
        if training and self.trainable and context is not None:
            mean, variance, count = _global_moments(inputs, [0, 1, 2], context)
            self._update_moving_statistics(mean, variance)
            outputs = synchronized_normalization(inputs, scale, offset, mean, variance, count, self.epsilon, context)
        elif training and self.trainable:
            empty = tf.constant([], tf.float32)
            outputs, mean, variance, *_ = tf.raw_ops.FusedBatchNormV3(
                x=inputs, scale=scale, offset=offset, mean=empty, variance=empty,
                epsilon=self.epsilon, exponential_avg_factor=1.0, data_format="NHWC", is_training=True,
            )
            # The kernel returns the unbiased (n - 1) variance for the moving average; Keras
            # keeps the population variance, which is also what normalised this batch.
            count = tf.cast(tf.reduce_prod(tf.shape(inputs)[:3]), tf.float32)
            self._update_moving_statistics(mean, variance * (count - 1.0) / tf.maximum(count, 1.0))
        else:
            outputs = tf.raw_ops.FusedBatchNormV3(
                x=inputs, scale=scale, offset=offset,
                mean=tf.cast(self.moving_mean, tf.float32), variance=tf.cast(self.moving_variance, tf.float32),
                epsilon=self.epsilon, exponential_avg_factor=1.0, data_format="NHWC", is_training=False,
            )[0]
        return tf.cast(outputs, self.compute_dtype)

    def _update_moving_statistics(self, mean, variance) -> None:
        """Keras' moving averages of the batch's mean and population variance."""
        momentum = self.momentum
        self.moving_mean.assign(self.moving_mean * momentum + tf.cast(mean, self.moving_mean.dtype) * (1.0 - momentum))
        self.moving_variance.assign(
            self.moving_variance * momentum + tf.cast(variance, self.moving_variance.dtype) * (1.0 - momentum)
        )


def _synchronizing_context(layer) -> tf.distribute.ReplicaContext | None:
    """The replica context to synchronise `layer`'s statistics over, or None (not synchronized,
    or a single replica, where the local statistics are the global ones)."""
    if not getattr(layer, "synchronized", False):
        return None
    context = tf.distribute.get_replica_context()
    if context is None or context.num_replicas_in_sync == 1:
        return None
    return context


def synchronized_moments(inputs: tf.Tensor, axes, context: tf.distribute.ReplicaContext):
    """The mean and (population) variance over `axes` of the global batch, in one all-reduce.

    Keras' formula and order of operations (E[x^2] - E[x]^2 from the summed sums, the count
    summed as well), so the statistics equal Keras' synchronized ones bit for bit.
    """
    return _global_moments(inputs, axes, context)[:2]


def _global_moments(inputs: tf.Tensor, axes, context: tf.distribute.ReplicaContext):
    """`synchronized_moments` and the global batch's count (the values per channel)."""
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
    return tf.squeeze(mean, axes), tf.squeeze(variance, axes), count_sum


def synchronized_normalization(inputs: tf.Tensor, scale: tf.Tensor, offset: tf.Tensor, mean: tf.Tensor,
                               variance: tf.Tensor, count: tf.Tensor, epsilon: float,
                               context: tf.distribute.ReplicaContext) -> tf.Tensor:
    """scale * (inputs - mean) / sqrt(variance + epsilon) + offset in the fused kernel, where `mean`,
    `variance` and `count` are the global batch's (`_global_moments` of `inputs`), with the gradient
    of synchronized batch norm: the gradients of scale and offset are this replica's (the step's
    gradient all-reduce sums them), and the input's gradient includes the path through the global
    statistics. With x̂ = (x - mean) / σ, k = scale / σ, N the global count and the sums Σ over
    the global batch:

        dx = k * dy - k * Σdy / N - k * x̂ * Σ(dy * x̂) / N

    The fused gradient kernel with the statistics held fixed (is_training=False) gives k * dy and
    this replica's Σdy and Σ(dy * x̂); one all-reduce sums those two; the other two
    terms are one multiply-add per activation, a + b * x for per-channel a and b. Nothing flows
    back into `mean` and `variance` (the formula holds their part), so the statistics' own
    all-reduce has no gradient all-reduce of its own.
    """

    @tf.custom_gradient
    def normalize(x, scale, offset, mean, variance):
        y, _, _, _, _, reserve = tf.raw_ops.FusedBatchNormV3(
            x=x, scale=scale, offset=offset, mean=mean, variance=variance,
            epsilon=epsilon, exponential_avg_factor=1.0, data_format="NHWC", is_training=False,
        )

        def gradient(dy):
            fixed, scale_gradient, offset_gradient, _, _ = tf.raw_ops.FusedBatchNormGradV3(
                y_backprop=dy, x=x, scale=scale, reserve_space_1=mean, reserve_space_2=variance,
                reserve_space_3=reserve, epsilon=epsilon, data_format="NHWC", is_training=False,
            )
            packed = context.all_reduce(tf.distribute.ReduceOp.SUM, tf.concat([offset_gradient, scale_gradient], 0))
            dy_sum, dy_normalized_sum = tf.split(packed, 2)
            inverse = tf.math.rsqrt(variance + epsilon)
            k = scale * inverse
            b = -k * inverse * tf.math.divide_no_nan(dy_normalized_sum, count)
            a = -k * tf.math.divide_no_nan(dy_sum, count) - b * mean
            dx = tf.cast(fixed, tf.float32) + tf.cast(x, tf.float32) * b + a
            return tf.cast(dx, x.dtype), scale_gradient, offset_gradient, None, None

        return y, gradient

    return normalize(inputs, scale, offset, mean, variance)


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
