"""Relative DepthNet: the ResNet50 encoder and the decoder of the supplementary table."""

from __future__ import annotations

import keras

from rmd_tf.model.encoder import ImageNetNormalization, build_encoder
from rmd_tf.model.fused_batch_norm import FusedBatchNormalization
from rmd_tf.sizes import check_input_size

# (name, output channels) of the decoder stages, coarse to fine, per the supplementary table.
DECODER_STAGES = ((5, 256), (4, 128), (3, 64), (2, 32), (1, 16))
# The depth heads start almost at zero so that the initial real depth is μ everywhere.
HEAD_STDDEV = 1e-3  # depth heads start near D_rel = 0


def _conv_bn_relu(x, channels: int, name: str, fused: bool):
    x = keras.layers.Conv2D(channels, 3, padding="same", use_bias=False, name=f"{name}_conv")(x)
    normalization = FusedBatchNormalization if fused else keras.layers.BatchNormalization
    x = normalization(name=f"{name}_bn")(x)
    return keras.layers.ReLU(name=name)(x)


def _depth_head(x, name: str):
    # float32 head: the last layer stays full precision under mixed precision. A new initializer
    # per head, made here: an unseeded one made at import time draws its seed before
    # keras.utils.set_random_seed runs, so two processes with the same seed started differently.
    initializer = keras.initializers.RandomNormal(stddev=HEAD_STDDEV)
    return keras.layers.Conv2D(1, 3, padding="same", kernel_initializer=initializer, dtype="float32", name=name)(x)


def _upsample(x, name: str):
    return keras.layers.UpSampling2D(2, interpolation="nearest", name=name)(x)


def build_relative_depthnet(
    input_shape: tuple[int | None, int | None] = (None, None),
    encoder_weights: str | None = None,
    name: str = "relative_depthnet",
    fused_batch_norm: bool = True,
) -> keras.Model:
    """Builds Relative DepthNet.

    Args:
        input_shape: (height, width), each a multiple of 32 or None for any size.
        encoder_weights: None, 'imagenet' or a local ResNet50 weights file.
        fused_batch_norm: batch norm in TensorFlow's fused kernel
            (`rmd_tf.model.fused_batch_norm`); False: Keras' own layer. The two compute
            the same and their checkpoints are interchangeable.

    Returns:
        A Keras model from RGB images in [0, 1], [B, H, W, 3], to the relative
        depth maps [depth1, depth2, depth3, depth4] at 1, 1/2, 1/4 and 1/8
        resolution, each [B, H/s, W/s, 1] float32, identity activation.
    """
    height, width = input_shape
    check_input_size(height, width)
    images = keras.Input(shape=(height, width, 3), name="image")
    econv = build_encoder(encoder_weights, fused_batch_norm)(ImageNetNormalization(name="imagenet_norm")(images))
    skips = {level: econv[level - 2] for level in range(2, 6)}  # iconv{L} takes econv{L-1}

    x = econv[4]  # econv5, 1/32
    depths = {}
    for level, channels in DECODER_STAGES:
        upconv = _conv_bn_relu(_upsample(x, f"up_to_upconv{level}"), channels, f"upconv{level}", fused_batch_norm)
        # The table's "Upsample(upconv4) + econv3" cannot match sizes: upconv4 is already at
        # econv3's resolution, so iconv4 concatenates upconv4 and econv3 directly.
        inputs = [upconv]
        if level in skips:
            inputs.append(skips[level])
        if level + 1 in depths:
            inputs.append(_upsample(depths[level + 1], f"up_depth{level + 1}"))
        merged = keras.layers.Concatenate(name=f"concat{level}")(inputs) if len(inputs) > 1 else upconv
        x = _conv_bn_relu(merged, channels, f"iconv{level}", fused_batch_norm)
        if level <= 4:
            depths[level] = _depth_head(x, f"depth{level}")
    outputs = [depths[level] for level in (1, 2, 3, 4)]
    return keras.Model(images, outputs, name=name)


def batch_norm_layers(model: keras.Model) -> list[keras.layers.BatchNormalization]:
    """Every BatchNormalization layer of `model`, nested models included."""
    found = []
    for layer in model.layers:
        if isinstance(layer, keras.layers.BatchNormalization):
            found.append(layer)
        elif isinstance(layer, keras.Model):
            found.extend(batch_norm_layers(layer))
    return found


def synchronize_batch_norm(model: keras.Model, synchronized: bool = True) -> None:
    """Makes batch norm use the statistics of the global batch across replicas.

    With several replicas each would otherwise normalise over its own slice
    (one pair per GPU for the paper's batch of 12 on 12 GPUs), and the loss
    would depend on how the batch is split.
    """
    for layer in batch_norm_layers(model):
        layer.synchronized = synchronized
