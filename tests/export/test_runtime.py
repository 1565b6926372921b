"""rmd_tf.export.runtime: the SavedModel's arithmetic in numpy, and ONNX / TFLite files run without TensorFlow.

The resizes must equal TensorFlow's kernels to float32 rounding: the exports' depth is compared with
the SavedModel's at 1e-5 (tests/export/test_deploy_exports.py), and a resize that samples a
hundredth of a pixel off already differs by more on a textured image.
"""

import keras
import numpy as np
import pytest
import tensorflow as tf
from test_deploy_exports import small_depthnet

from rmd_tf.errors import FormatError, InputError
from rmd_tf.export import deploy, runtime
from rmd_tf.export.runtime import FixedSizeDepth, export_format, median_of_positive, resize, scale_transform
from rmd_tf.export.saved_model import METADATA_FILE
from rmd_tf.export.saved_model import median_of_positive as tf_median_of_positive
from rmd_tf.model import scale

HEIGHT, WIDTH = 32, 64
# (height, width) -> (height, width): the exports' downsizing of Middlebury to the paper's size and
# back, odd sizes, one axis up and one down, a single pixel, no change.
RESIZES = [((500, 741), (256, 512)), ((256, 512), (500, 741)), ((37, 53), (64, 128)), ((5, 9), (17, 2)),
           ((100, 30), (31, 64)), ((1, 1), (3, 4)), ((7, 3), (7, 3)), ((64, 128), (1, 1))]


@pytest.mark.parametrize("antialias", [True, False])
@pytest.mark.parametrize(("size", "new_size"), RESIZES)
def test_resize_equals_tensorflows(size, new_size, antialias, rng):
    images = rng.random((2, *size, 3), dtype=np.float32)
    expected = tf.image.resize(images, new_size, antialias=antialias).numpy()
    assert np.max(np.abs(resize(images, *new_size, antialias=antialias) - expected)) < 1e-6


def test_a_half_pixel_shift_is_far_outside_the_resize_tolerance(rng):
    images = rng.random((1, 500, 741, 3), dtype=np.float32)
    expected = tf.image.resize(images, [256, 512], antialias=True).numpy()
    shifted = tf.image.resize(images[:, :, 1:], [256, 512], antialias=True).numpy()  # a pixel off in 741
    assert np.max(np.abs(resize(images, 256, 512, antialias=True) - shifted)) > 1e-2
    assert np.max(np.abs(resize(images, 256, 512, antialias=False) - expected)) > 1e-2  # no antialiasing


def test_the_runtime_restates_the_tensorflow_modules_constants():
    assert (runtime.MODEL_FILES, runtime.INPUT_NAME, runtime.OUTPUT_NAME) == \
        (deploy.MODEL_FILES, deploy.INPUT_NAME, deploy.OUTPUT_NAME)
    assert runtime.METADATA_FILE == METADATA_FILE and runtime.RELATIVE_DEPTH_LIMIT == scale.RELATIVE_DEPTH_LIMIT


def test_median_and_scale_transform_equal_the_saved_models(rng):
    sparse = np.where(rng.random((3, 7, 9)) < 0.3, rng.random((3, 7, 9)) * 40, 0).astype(np.float32)
    sparse[1, 0, :4] = [0, 2.5, 2.5, 0]  # ties
    expected = tf_median_of_positive(tf.reshape(sparse, [3, -1])).numpy()
    np.testing.assert_allclose(median_of_positive(sparse), expected, rtol=1e-7)
    log_relative = rng.normal(0, 8, (3, 7, 9, 1)).astype(np.float32)  # past ±20 too: clipped alike
    for mu in (None, np.array([0.5, 3.0, 80.0], np.float32)):
        reference = scale.scale_transform(log_relative, mu, enabled=mu is not None).numpy()
        np.testing.assert_allclose(scale_transform(log_relative, mu), reference, rtol=1e-6)
    with pytest.raises(InputError, match="image 2 has no positive sample"):
        median_of_positive(np.concatenate([sparse[:2], np.zeros((1, 7, 9), np.float32)]))
    with pytest.raises(InputError, match="finite and > 0"):
        scale_transform(log_relative, np.array([1.0, 0.0, 2.0]))


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    keras.utils.set_random_seed(3)
    network = small_depthnet(HEIGHT, WIDTH)
    folder = tmp_path_factory.mktemp("runtime")
    return network, {name: deploy.export_fixed_size(network, folder / name, HEIGHT, WIDTH, name) for name in ("onnx", "tflite")}


@pytest.mark.parametrize("model_format", ["onnx", "tflite"])
def test_an_export_runs_from_its_folder_or_its_bare_file_as_the_keras_model(model_format, exports, rng):
    network, folders = exports
    image = rng.random((1, HEIGHT, WIDTH, 3), dtype=np.float32)
    expected = network(image, training=False)[0].numpy()
    for path in (folders[model_format], folders[model_format] / runtime.MODEL_FILES[model_format]):
        assert export_format(path) == model_format
        model = FixedSizeDepth(path)
        assert (model.format, model.height, model.width) == (model_format, HEIGHT, WIDTH)
        assert np.max(np.abs(model.run_at_trained_size(image) - expected)) < 1e-5
        assert model.relative_depth(rng.random((2, 30, 50, 3))).shape == (2, 30, 50, 1)


@pytest.mark.parametrize("model_format", ["onnx", "tflite"])
def test_a_damaged_or_foreign_model_file_is_refused_by_name(model_format, exports, tmp_path):
    source = exports[1][model_format] / runtime.MODEL_FILES[model_format]
    truncated = tmp_path / f"cut.{model_format}"
    truncated.write_bytes(source.read_bytes()[: source.stat().st_size // 3])
    with pytest.raises(FormatError, match=rf"{truncated}: cannot load the model"):
        FixedSizeDepth(truncated)
    empty = tmp_path / f"empty.{model_format}"
    empty.write_bytes(b"")
    with pytest.raises(FormatError, match=rf"{empty}: cannot load the model"):
        FixedSizeDepth(empty)


def test_a_foreign_onnx_model_and_other_files_are_refused(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "foreign",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 8, 8, 3])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 8, 8, 3])])
    foreign = tmp_path / "foreign.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(foreign))
    with pytest.raises(FormatError, match="not an rmd_tf export .* expected 'image' -> 'log_relative_depth'"):
        FixedSizeDepth(foreign)
    text = tmp_path / "model.txt"
    text.write_text("x")
    assert export_format(text) is None and export_format(tmp_path) is None
    with pytest.raises(FormatError, match="not a .onnx or .tflite file"):
        FixedSizeDepth(text)


def test_a_missing_runtime_names_the_extra(exports, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "ai_edge_litert", None)
    with pytest.raises(InputError, match=r'needs ai_edge_litert, not installed: pip install "\.\[litert\]"'):
        FixedSizeDepth(exports[1]["tflite"])


def test_deploys_class_still_gives_tensors_and_the_runtimes_arrays(exports, rng):
    """rmd_tf.export.deploy.FixedSizeDepth keeps its former API (tf.Tensor depth); the runtime's is numpy."""
    folder = exports[1]["onnx"]
    images = rng.random((1, 40, 50, 3), dtype=np.float32)
    tensor, array = deploy.FixedSizeDepth(folder).depth(images, [2.0]), FixedSizeDepth(folder).depth(images, [2.0])
    assert isinstance(tensor, tf.Tensor) and isinstance(array, np.ndarray)
    np.testing.assert_array_equal(tensor.numpy(), array)
