"""Relative DepthNet against the supplementary table, and the scale transform."""

import keras
import numpy as np
import pytest
import tensorflow as tf

from rmd_tf.errors import InputError
from rmd_tf.model import build_relative_depthnet, scale_transform
from rmd_tf.model.encoder import SKIP_LAYERS, build_encoder

# (layer, output size H x W x C at a 256 x 512 input), the supplementary table row by row.
DECODER_TABLE = [
    ("upconv5", (16, 32, 256)),
    ("iconv5", (16, 32, 256)),
    ("upconv4", (32, 64, 128)),
    ("iconv4", (32, 64, 128)),
    ("depth4", (32, 64, 1)),
    ("upconv3", (64, 128, 64)),
    ("iconv3", (64, 128, 64)),
    ("depth3", (64, 128, 1)),
    ("upconv2", (128, 256, 32)),
    ("iconv2", (128, 256, 32)),
    ("depth2", (128, 256, 1)),
    ("upconv1", (256, 512, 16)),
    ("iconv1", (256, 512, 16)),
    ("depth1", (256, 512, 1)),
]
# Channels of each decoder layer's input (the table's "Input" column, '+' = concatenation).
DECODER_INPUT_CHANNELS = {
    "iconv5": 256 + 1024,
    "iconv4": 128 + 512,
    "iconv3": 64 + 256 + 1,
    "iconv2": 32 + 64 + 1,
    "iconv1": 16 + 1,
}


@pytest.fixture(scope="module")
def paper_size_model():
    return build_relative_depthnet((256, 512))


@pytest.mark.parametrize("layer,shape", DECODER_TABLE)
def test_decoder_layer_matches_the_table(paper_size_model, layer, shape):
    assert tuple(paper_size_model.get_layer(layer).output.shape[1:]) == shape


@pytest.mark.parametrize("layer,channels", DECODER_INPUT_CHANNELS.items())
def test_decoder_inputs_match_the_table(paper_size_model, layer, channels):
    conv = paper_size_model.get_layer(f"{layer}_conv")
    assert conv.input.shape[-1] == channels


def test_conv_layers_have_batch_norm_and_relu_heads_do_not(paper_size_model):
    names = {layer.name for layer in paper_size_model.layers}
    for layer, _ in DECODER_TABLE:
        if layer.startswith("depth"):
            head = paper_size_model.get_layer(layer)
            assert head.activation is keras.activations.linear
            assert head.kernel_size == (3, 3) and head.strides == (1, 1)
        else:
            assert f"{layer}_bn" in names
            assert isinstance(paper_size_model.get_layer(layer), keras.layers.ReLU)


def test_outputs_are_four_scales_at_64x128(depthnet):
    outputs = depthnet(np.random.rand(2, 64, 128, 3).astype(np.float32), training=False)
    assert [tuple(o.shape) for o in outputs] == [
        (2, 64, 128, 1),
        (2, 32, 64, 1),
        (2, 16, 32, 1),
        (2, 8, 16, 1),
    ]
    assert all(o.dtype == tf.float32 for o in outputs)


def test_any_size_divisible_by_32_and_clear_error_otherwise(depthnet):
    assert depthnet(np.zeros((1, 96, 160, 3), np.float32))[0].shape == (1, 96, 160, 1)
    with pytest.raises(InputError, match="multiple of 32"):
        build_relative_depthnet((100, 128))


def test_encoder_skips_are_the_resnet50_stages():
    encoder = build_encoder()
    shapes = [tuple(t.shape[1:]) for t in encoder(np.zeros((1, 64, 128, 3), np.float32))]
    assert shapes == [(32, 64, 64), (16, 32, 256), (8, 16, 512), (4, 8, 1024), (2, 4, 2048)]
    assert len(SKIP_LAYERS) == 5


def test_encoder_loads_weights_from_a_local_file(tmp_path):
    keras.utils.set_random_seed(7)
    source = keras.applications.ResNet50(include_top=False, weights=None, input_shape=(None, None, 3))
    path = tmp_path / "resnet50_notop.weights.h5"
    source.save_weights(path)
    loaded = build_encoder(str(path))
    image = np.random.rand(1, 64, 64, 3).astype(np.float32)
    np.testing.assert_allclose(loaded(image)[-1], source(image), atol=1e-5)
    with pytest.raises(InputError, match="does not exist"):
        build_encoder(str(tmp_path / "missing.h5"))


def test_imagenet_normalisation_is_inside_the_model(depthnet):
    layer = depthnet.get_layer("imagenet_norm")
    out = layer(np.full((1, 2, 2, 3), [1.0, 0.5, 0.0], np.float32)).numpy()
    np.testing.assert_allclose(out[0, 0, 0], [0.0 - 103.939, 127.5 - 116.779, 255.0 - 123.68], atol=1e-3)


def test_mixed_bfloat16_keeps_float32_depth():
    keras.mixed_precision.set_global_policy("mixed_bfloat16")
    try:
        model = build_relative_depthnet()
        outputs = model(np.random.rand(1, 64, 64, 3).astype(np.float32))
        assert model.get_layer("iconv1_conv").compute_dtype == "bfloat16"
        assert all(o.dtype == tf.float32 for o in outputs)
    finally:
        keras.mixed_precision.set_global_policy("float32")


def test_scale_transform_is_exact_per_image():
    relative = np.log(np.array([1.0, 2.0, 0.5], np.float32)).reshape(3, 1, 1, 1) * np.ones((3, 4, 5, 1))
    median = np.array([2.0, 10.0, 300.0], np.float32)
    depth = scale_transform(relative.astype(np.float32), median).numpy()
    np.testing.assert_allclose(depth[:, 0, 0, 0], [2.0, 20.0, 150.0], rtol=1e-6)
    ablation = scale_transform(relative.astype(np.float32), enabled=False).numpy()
    np.testing.assert_allclose(ablation[:, 0, 0, 0], [1.0, 2.0, 0.5], rtol=1e-6)


@pytest.mark.parametrize("median", [[0.0], [-1.0], [np.nan]])
def test_scale_transform_rejects_non_positive_median(median):
    with pytest.raises(ValueError, match="median_depth"):
        scale_transform(np.zeros((1, 2, 2, 1), np.float32), np.array(median, np.float32))


def test_scale_transform_rejects_bad_shapes():
    with pytest.raises(ValueError, match="relative_depth"):
        scale_transform(np.zeros((2, 2, 1), np.float32), np.ones(1, np.float32))
    with pytest.raises(ValueError, match="median_depth"):
        scale_transform(np.zeros((1, 2, 2, 1), np.float32), np.ones((1, 1), np.float32))
