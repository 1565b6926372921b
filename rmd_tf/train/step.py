"""One training step: every view through the shared network, the loss, the Adam update.

A batch is a dict of tensors:

    image1, image2          [B, H, W, 3] float32 in [0, 1] (un-jittered, for the loss)
    network_image1/2        optional [B, H, W, 3]: colour-jittered inputs for the network only
    K1, K2                  [B, 3, 3]
    T_2_from_1              [B, 4, 4]
    median_depth1/2         [B] (μ of each view)

With V > 2 views per sample (`--views_per_sample`) also image3..V, network_image3..V, K3..V,
T_3_from_1..T_V_from_1, median_depth3..V and view_valid [B, V] (0 for a padding view).
"""

from __future__ import annotations

import keras
import tensorflow as tf

from rmd_tf.losses import CompiledLoss, LossConfig, LossOutput, compiled_loss, multi_view_loss, total_loss

REQUIRED_KEYS = ("image1", "image2", "K1", "K2", "T_2_from_1", "median_depth1", "median_depth2")
VALID_VIEWS = "view_valid"  # rmd_tf.data.pipeline.VALID_VIEWS


def view_count(batch: dict) -> int:
    """V: the views per sample of a batch (image1, image2, ... present)."""
    count = 2
    while f"image{count + 1}" in batch:
        count += 1
    return count


def view_keys(batch: dict) -> list[str]:
    """The per-view and pose keys a batch of its V views needs."""
    extra = []
    for n in range(3, view_count(batch) + 1):
        extra += [f"image{n}", f"K{n}", f"T_{n}_from_1", f"median_depth{n}"]
    return list(REQUIRED_KEYS) + extra + ([VALID_VIEWS] if extra else [])


def check_batch(batch: dict) -> None:
    """Raises KeyError naming every missing batch key."""
    missing = [key for key in view_keys(batch) if key not in batch]
    if missing:
        raise KeyError(f"batch is missing {missing}; a batch needs {view_keys(batch)}")


def network_input(batch: dict) -> tf.Tensor:
    """Every view as one network batch [V·B, H, W, 3]: view 1, then view 2, ... (jittered when given).

    One call for all views shares the weights and the batch-norm batch.
    """
    return tf.concat([batch.get(f"network_image{n}", batch[f"image{n}"]) for n in range(1, view_count(batch) + 1)], 0)


def split_views(outputs, batch: dict) -> list[list]:
    """The network's outputs for `network_input(batch)`, split per view.

    Returns:
        V lists (view 1, view 2, ...) of relative depths [B, H/s, W/s, 1], s = 1, 2, 4, 8.
    """
    size = tf.shape(batch["image1"])[0]
    return [[o[k * size:(k + 1) * size] for o in outputs] for k in range(view_count(batch))]


def loss_from_outputs(batch: dict, outputs, config: LossConfig, compiled: CompiledLoss | None = None) -> LossOutput:
    """The full loss of `batch` given the network's outputs for `network_input(batch)`.

    Args:
        batch: a batch (the module docstring).
        outputs: D_rel of every view per scale, [V·B, H/s, W/s, 1] for s = 1, 2, 4, 8.
        config: loss weights and options.
        compiled: the loss's shared tf.functions (`rmd_tf.losses.compiled_loss`); None: plain ops.
    """
    relative = split_views(outputs, batch)
    count = len(relative)
    if count == 2:
        return total_loss(
            batch["image1"],
            batch["image2"],
            relative[0],
            relative[1],
            batch["K1"],
            batch["K2"],
            batch["T_2_from_1"],
            batch["median_depth1"],
            batch["median_depth2"],
            config,
            compiled,
        )
    views = range(1, count + 1)
    valid = tf.unstack(tf.cast(batch[VALID_VIEWS], tf.float32), num=count, axis=1)
    return multi_view_loss(
        [batch[f"image{n}"] for n in views], relative, [batch[f"K{n}"] for n in views],
        [batch[f"T_{n}_from_1"] for n in views if n > 1], [batch[f"median_depth{n}"] for n in views],
        valid=valid, config=config, compiled=compiled,
    )


def compute_loss(model: keras.Model, batch: dict, config: LossConfig, training: bool) -> LossOutput:
    """The network's relative depths and the full loss of `batch`."""
    return loss_from_outputs(batch, model(network_input(batch), training=training), config)


def batch_is_valid(batch: dict) -> tf.Tensor:
    """True when every camera, pose and image value is finite and every μ is finite and > 0.

    A bad value that slipped past the validator (a zero μ, a corrupted pose) need not make the
    loss non-finite (the warp clamps depths), so the step checks its inputs as well.
    """
    keys = view_keys(batch)
    checks = [tf.reduce_all(tf.math.is_finite(tf.cast(batch[key], tf.float32))) for key in keys]
    checks += [tf.reduce_all(batch[key] > 0) for key in keys if key.startswith("median_depth")]
    return tf.reduce_all(tf.stack(checks))


def summed(strategy: tf.distribute.Strategy, per_replica: list) -> list[tf.Tensor]:
    """The sums over all replicas of a list of per-replica tensors, in as few all-reduces as possible.

    One `batch_reduce_to` packs the whole list (concatenated, reduced, split again) where a
    `strategy.reduce` per tensor would launch one all-reduce each: the ResNet50 U-Net has 250
    trainable weight tensors, and across workers every all-reduce is a network round
    trip. The sums are the same element for element; each result is the tensor on this
    worker's first device. A pack holds one dtype (it is concatenated), so there is one
    all-reduce per dtype in the list.
    """
    dtypes = [strategy.experimental_local_results(value)[0].dtype for value in per_replica]
    results: list = [None] * len(per_replica)
    for dtype in dict.fromkeys(dtypes):
        positions = [i for i, d in enumerate(dtypes) if d == dtype]
        pairs = [(per_replica[i], per_replica[i]) for i in positions]
        reduced = strategy.extended.batch_reduce_to(tf.distribute.ReduceOp.SUM, pairs)
        for i, value in zip(positions, reduced):
            results[i] = strategy.experimental_local_results(value)[0]
    return results


def _all_finite(tensors) -> tf.Tensor:
    checks = [tf.reduce_all(tf.math.is_finite(t)) for t in tensors if t is not None]
    return tf.reduce_all(tf.stack(checks))


class TrainStep:
    """A compiled training step; a bad batch or a non-finite loss or gradient changes no variable
    (but the loss scale: a LossScaleOptimizer halves it when the scaled gradients overflow), and
    the step returns "finite" False.

    Works under any `tf.distribute` strategy (build the model and optimizer in
    its scope): each replica computes the loss of its part of the batch and
    its gradients (XLA-compiled when `jit_compile`), the gradients are summed
    over replicas, and the update, or the skip, happens once for all replicas.

    Args:
        model: Relative DepthNet.
        optimizer: a Keras optimizer (a LossScaleOptimizer under mixed_float16).
        config: loss weights.
        global_batch_size: pairs per step over all replicas; each replica's
            per-sample losses are summed and divided by it (tf.distribute
            convention), so the summed gradient is that of the global mean.
            None: the mean over the local batch (single replica only).
        jit_compile: compile the forward and backward pass with XLA.
        loss_jit_compile: compile the loss and its gradient with respect to the network's
            outputs with XLA, and leave the network to the regular kernels (oneDNN on CPUs,
            cuDNN on GPUs). XLA fuses the loss's hundreds of element-wise ops, slices and
            box filters at full resolution into a few loops; measured on a 2-core CPU at
            256x512 it halves the loss's time. No effect when `jit_compile` is on.
        shared_loss_parts: run the loss through `rmd_tf.losses.compiled_loss`: every target
            and scale calls the same two traced (and, with `loss_jit_compile`, compiled)
            functions instead of one function holding all of them. Measured at 128x256 on
            the 2-core CPU: tracing a third shorter, the first step 6-26% sooner, each later
            step 3-4% slower (fewer ops fused across the parts; docs/speed.md, "Start-up"): for short runs.
        strategy: the distribution strategy (default: the current one).
    """

    def __init__(
        self,
        model: keras.Model,
        optimizer: keras.optimizers.Optimizer,
        config: LossConfig = LossConfig(),
        global_batch_size: int | None = None,
        jit_compile: bool = False,
        loss_jit_compile: bool = True,
        strategy: tf.distribute.Strategy | None = None,
        shared_loss_parts: bool = False,
    ):
        self.model = model
        self.optimizer = optimizer
        self.config = config
        self.global_batch_size = global_batch_size
        self.strategy = strategy or tf.distribute.get_strategy()
        if self.strategy.num_replicas_in_sync > 1 and global_batch_size is None:
            raise ValueError("global_batch_size is required with several replicas")
        loss_jit = loss_jit_compile and not jit_compile
        self.compiled_loss = compiled_loss(config, jit_compile=loss_jit) if shared_loss_parts else None
        with self.strategy.scope():
            optimizer.build(model.trainable_variables)
        # No autograph: the step has no tensor-dependent Python control flow, and
        # converting Keras' code on every trace costs more than the trace itself.
        self._gradients = tf.function(self._replica_gradients, jit_compile=jit_compile, autograph=False)
        self._loss_and_output_gradients = tf.function(
            self._replica_loss_and_output_gradients, jit_compile=loss_jit and not shared_loss_parts, autograph=False,
        )
        self._step = tf.function(self._train_step, autograph=False)

    def __call__(self, batch) -> dict:
        """Runs one step on a (distributed) batch; returns "loss", each term and "finite"."""
        if isinstance(batch, dict):
            check_batch(batch)
        return self._step(batch)

    def _reduce(self, per_sample: tf.Tensor) -> tf.Tensor:
        if self.global_batch_size is None:
            return tf.reduce_mean(per_sample)
        return tf.nn.compute_average_loss(per_sample, global_batch_size=self.global_batch_size)

    def _replica_loss_and_output_gradients(self, batch: dict, outputs: list):
        """The reduced loss, its terms, and its gradient with respect to the network's outputs."""
        with tf.GradientTape() as tape:
            tape.watch(outputs)
            result = loss_from_outputs(batch, outputs, self.config, self.compiled_loss)
            loss = self._reduce(result.total)
        logs = {name: self._reduce(value) for name, value in result.terms.items()}
        return loss, logs, tape.gradient(loss, outputs)

    def _replica_gradients(self, batch: dict):
        # Two stages, so that the loss can be compiled apart from the network: the network's
        # forward pass, the loss and its gradient with respect to the outputs, then the
        # network's backward pass from those output gradients (the chain rule, split in two).
        with tf.GradientTape() as tape:
            outputs = self.model(network_input(batch), training=True)
        loss, logs, output_gradients = self._loss_and_output_gradients(batch, list(outputs))
        # Loss scaling (mixed_float16) scales the loss, so the gradients, by the same factor.
        scale = self.optimizer.scale_loss(tf.constant(1.0))
        output_gradients = [g * tf.cast(scale, g.dtype) for g in output_gradients]
        gradients = tape.gradient(outputs, self.model.trainable_variables, output_gradients=output_gradients)
        return loss, gradients, logs, tf.cast(batch_is_valid(batch), tf.float32)

    def _train_step(self, batch) -> dict:
        model, optimizer, strategy = self.model, self.optimizer, self.strategy
        # Batch-norm statistics are updated in the forward pass; keep the old
        # values so that a non-finite step can put them back.
        saved_state = [tf.identity(v.value) for v in model.non_trainable_variables]
        loss, gradients, logs, valid = strategy.run(self._gradients, args=(batch,))
        names = list(logs)
        valid, loss, *reduced = summed(strategy, [valid, loss, *(logs[name] for name in names), *gradients])
        valid = valid >= strategy.num_replicas_in_sync  # every replica's part is valid
        logs = dict(zip(names, reduced[:len(names)]))
        gradients = reduced[len(names):]
        variables = model.trainable_variables
        loss_scaled = isinstance(optimizer, keras.optimizers.LossScaleOptimizer)
        finite_loss = tf.logical_and(tf.math.is_finite(loss), valid)
        finite = tf.logical_and(finite_loss, _all_finite(gradients))

        def apply():
            optimizer.apply(gradients, variables)
            return tf.constant(True)

        def restore():
            for variable, value in zip(model.non_trainable_variables, saved_state):
                variable.assign(value)
            return tf.constant(False)

        def overflow():
            # A finite loss whose scaled gradients overflow float16: handed to the optimizer, which
            # halves its loss scale and updates nothing; skipped and counted like any other bad step.
            optimizer.apply(gradients, variables)
            return restore()

        skip = (lambda: tf.cond(finite_loss, overflow, restore)) if loss_scaled else restore  # noqa: E731
        logs["loss"] = loss
        logs["finite"] = tf.cond(finite, apply, skip)
        return logs
