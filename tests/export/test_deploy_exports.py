"""rmd-export's TFLite and ONNX files, run on the Middlebury image, against the SavedModel.

The default tests use a small network made of Relative DepthNet's own kinds of layer: converting
the full ResNet50 takes ~30 s (TFLite) and ~40 s (ONNX) on two shared cores, which the default
suite cannot spend; the slow test runs `rmd-export` on the full network for both formats.
"""

import json
import subprocess
import sys
from pathlib import Path

import keras
import numpy as np
import pytest
import tensorflow as tf
from predict_helpers import cli
from test_export_predict import HEIGHT, WIDTH, exported, run_dir  # noqa: F401  (fixtures of a trained run)

from rmd_tf.errors import FormatError, InputError
from rmd_tf.export import deploy
from rmd_tf.export.deploy import FixedSizeDepth, export_fixed_size, fixed_size_function, tflite_bytes
from rmd_tf.export.saved_model import METADATA_FILE, export_saved_model
from rmd_tf.model.encoder import ImageNetNormalization
from rmd_tf.model.fused_batch_norm import FusedBatchNormalization

FORMATS = ("tflite", "onnx")
# Max relative difference of relative depth exp(D_rel) from the SavedModel's, on the 741 x 500
# image: measured 3.4e-7 to 4.3e-7 with the small network and 3.3e-7 to 3.5e-7 with the full one
# (random weights, both formats). A wrong resize convention gives 1.7e-3 to 0.6.
TOLERANCE = 1e-5


def small_depthnet(height: int, width: int) -> keras.Model:
    """A two-scale U-Net from Relative DepthNet's layer kinds; outputs [D_rel at 1, D_rel at 1/2]."""
    images = keras.Input((height, width, 3), name="image")
    x = ImageNetNormalization()(images)
    x = keras.layers.Conv2D(8, 3, strides=2, padding="same", use_bias=False)(x)
    x = keras.layers.ReLU()(FusedBatchNormalization()(x))
    half = keras.layers.Conv2D(1, 3, padding="same")(x)
    x = keras.layers.Concatenate()([keras.layers.UpSampling2D(2)(x), images])
    # D_rel spreads about ±0.5 on Middlebury, as much as the full network's at random weights.
    full = keras.layers.Conv2D(1, 3, padding="same", kernel_initializer=keras.initializers.RandomNormal(stddev=1e-3))(x)
    return keras.Model(images, [full, half])


@pytest.fixture(scope="module")
def network():
    keras.utils.set_random_seed(7)
    return small_depthnet(HEIGHT, WIDTH)


@pytest.fixture(scope="module")
def serving(network, tmp_path_factory):
    """The SavedModel of the same weights, loaded back."""
    path = tmp_path_factory.mktemp("saved") / "model"
    export_saved_model(network, path, HEIGHT, WIDTH)
    return path, tf.saved_model.load(str(path))


@pytest.fixture(scope="module")
def exports(network, tmp_path_factory):
    folder = tmp_path_factory.mktemp("deploy")
    return {name: export_fixed_size(network, folder / name, HEIGHT, WIDTH, name, {"model_dir": "runs/x"})
            for name in FORMATS}


def max_relative_difference(depth, reference) -> float:
    return float(np.max(np.abs(np.asarray(depth) - reference) / reference))


@pytest.mark.parametrize("model_format", FORMATS)
def test_the_exports_give_the_saved_models_depth_on_middlebury(model_format, exports, serving, motorcycle):
    image = tf.constant(motorcycle.left[None])
    exported_depth = FixedSizeDepth(exports[model_format])
    relative = serving[1].signatures["serving_default"](images=image)["relative_depth"].numpy()
    assert exported_depth.relative_depth(image).shape == relative.shape == (1, 500, 741, 1)
    assert max_relative_difference(exported_depth.relative_depth(image), relative) < TOLERANCE
    scaled = serving[1].signatures["with_median_depth"](images=image, median_depth=tf.constant([7.5]))["depth"]
    assert max_relative_difference(exported_depth.depth(image, tf.constant([7.5])), scaled.numpy()) < TOLERANCE


def test_a_wrong_resize_convention_is_far_outside_the_tolerance(exports, serving, motorcycle):
    image = tf.constant(motorcycle.left[None])
    relative = serving[1].signatures["serving_default"](images=image)["relative_depth"].numpy()
    exported_depth = FixedSizeDepth(exports["tflite"])

    def log_relative_depth(antialias: bool) -> tf.Tensor:
        return exported_depth.run_at_trained_size(tf.image.resize(image, [HEIGHT, WIDTH], antialias=antialias).numpy())

    aliased = tf.exp(tf.image.resize(log_relative_depth(antialias=False), [500, 741]))
    exp_resized = tf.image.resize(tf.exp(log_relative_depth(antialias=True)), [500, 741])
    assert max_relative_difference(aliased, relative) > 100 * TOLERANCE
    assert max_relative_difference(exp_resized, relative) > 100 * TOLERANCE


@pytest.mark.parametrize("model_format", FORMATS)
def test_the_export_folder_holds_the_file_and_what_it_computes(model_format, exports, network):
    folder = exports[model_format]
    assert sorted(path.name for path in folder.parent.iterdir() if path.name.startswith(f".{model_format}")) == []
    assert sorted(path.name for path in folder.iterdir()) == sorted([deploy.MODEL_FILES[model_format], METADATA_FILE])
    info = json.loads((folder / METADATA_FILE).read_text(encoding="utf-8"))
    assert (info["format"], info["height"], info["width"], info["model_dir"]) == (model_format, HEIGHT, WIDTH, "runs/x")
    assert info["input"]["shape"] == [1, HEIGHT, WIDTH, 3] and info["output"]["name"] == "log_relative_depth"
    assert "antialias=True" in info["to_any_size"]
    with pytest.raises(InputError, match="exists already"):
        export_fixed_size(network, folder, HEIGHT, WIDTH, model_format)


def test_a_conversion_that_changes_the_network_is_refused(network, tmp_path, monkeypatch):
    """A converter that writes another network's weights (as TFLite's does with unfrozen Keras 3
    variables: it drops them) is caught by the check against the Keras model; nothing is left."""
    keras.utils.set_random_seed(8)
    other = small_depthnet(HEIGHT, WIDTH)
    other_file = tflite_bytes(fixed_size_function(other, HEIGHT, WIDTH))
    monkeypatch.setitem(deploy._CONVERTERS, "tflite", lambda function: other_file)
    with pytest.raises(RuntimeError, match="changed the network's output"):
        export_fixed_size(network, tmp_path / "export", HEIGHT, WIDTH, "tflite")
    assert list(tmp_path.iterdir()) == []


def test_a_conversion_that_fails_in_its_process_is_reported_and_leaves_nothing(network, tmp_path, monkeypatch):
    """The child's error reaches the caller with its output, and the SavedModel written beside the
    export for it is removed."""
    monkeypatch.setattr(deploy, "save_network", lambda model, path, height, width: Path(path).mkdir())
    with pytest.raises(RuntimeError, match=r"the tflite conversion failed \(exit status 1\):(.|\n)*SavedModel"):
        export_fixed_size(network, tmp_path / "export", HEIGHT, WIDTH, "tflite")
    assert list(tmp_path.iterdir()) == []


def test_bad_formats_are_refused(tmp_path, serving):
    result = cli("rmd_tf.export.main", f"--model_dir={tmp_path}", f"--output_dir={tmp_path / 'out'}", "--format=coreml")
    assert result.returncode == 2 and "error: flag --format=coreml: value should be one of" in result.stderr
    with pytest.raises(InputError, match="model_format must be one of"):
        export_fixed_size(None, tmp_path / "out", HEIGHT, WIDTH, "saved_model")
    with pytest.raises(FormatError, match="not a TFLite or ONNX export"):
        FixedSizeDepth(serving[0])
    assert not (tmp_path / "out").exists()


def test_onnx_without_its_packages_is_refused_first(tmp_path):
    code = ("import sys; sys.modules['tf2onnx'] = None; sys.argv = sys.argv[1:]\n"
            "from rmd_tf.export.main import run; run()")
    result = subprocess.run([sys.executable, "-c", code, "rmd-export", f"--model_dir={tmp_path}",
                             f"--output_dir={tmp_path / 'out'}", "--format=onnx"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr[-2000:]
    assert result.stderr.strip() == 'error: --format=onnx needs tf2onnx, not installed: pip install ".[onnx]"'
    assert not (tmp_path / "out").exists()


@pytest.mark.slow  # 1.5 minutes on 2 cores, the full ResNet50 converted twice; docs/structure.md's Tests section lists it
@pytest.mark.parametrize("model_format", FORMATS)
def test_rmd_export_writes_the_trained_network(model_format, run_dir, exported, tmp_path, motorcycle):
    folder = tmp_path / "export"
    result = cli("rmd_tf.export.main", f"--model_dir={run_dir[0]}", f"--output_dir={folder}",
                 f"--format={model_format}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert sorted(path.name for path in tmp_path.iterdir()) == ["export"]
    assert json.loads((folder / METADATA_FILE).read_text(encoding="utf-8"))["model_dir"] == str(run_dir[0])
    image = tf.constant(motorcycle.left[None])
    relative = exported[2].signatures["serving_default"](images=image)["relative_depth"].numpy()
    assert max_relative_difference(FixedSizeDepth(folder).relative_depth(image), relative) < TOLERANCE
