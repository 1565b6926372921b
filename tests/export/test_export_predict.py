"""rmd-export's SavedModel (loaded with plain TensorFlow) and rmd-predict on folders and videos."""

import subprocess
import sys

import cv2
import keras
import numpy as np
import pytest
import tensorflow as tf
from predict_helpers import cli, png_header_only
from rmd_tf.evaluation.benchmarks.folder import read_depth_file

from rmd_tf.export.saved_model import export_saved_model
from rmd_tf.model import build_relative_depthnet
from rmd_tf.config_flags import override
from rmd_tf.run_dir import RunDir
from rmd_tf.train.config import TrainConfig, write_run_config

HEIGHT, WIDTH = 64, 96


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A training-run folder (flags.json + a checkpoint) of a randomly initialised network."""
    folder = tmp_path_factory.mktemp("run")
    keras.utils.set_random_seed(5)
    model = build_relative_depthnet((HEIGHT, WIDTH))
    write_run_config(RunDir(folder), override(TrainConfig(), height=HEIGHT, width=WIDTH))
    manager = tf.train.CheckpointManager(tf.train.Checkpoint(model=model), str(folder / "checkpoints"), 1)
    manager.save(checkpoint_number=1)
    return folder, model


@pytest.fixture(scope="module")
def exported(run_dir, tmp_path_factory):
    _, model = run_dir
    path = tmp_path_factory.mktemp("exports") / "model"
    export_saved_model(model, path, HEIGHT, WIDTH)
    return path, model, tf.saved_model.load(str(path))


def test_saved_model_matches_the_keras_model(exported, rng):
    _, model, loaded = exported
    images = rng.random((2, HEIGHT, WIDTH, 3), np.float32)
    served = loaded.signatures["serving_default"](images=tf.constant(images))["relative_depth"].numpy()
    expected = np.exp(model(images, training=False)[0].numpy())
    np.testing.assert_allclose(served, expected, rtol=1e-4)


def test_signature_accepts_another_size_and_uint8(exported, rng):
    _, model, loaded = exported
    images = (rng.random((1, 50, 70, 3)) * 255).astype(np.uint8)
    as_uint8 = loaded.signatures["serve_uint8"](images=tf.constant(images))["relative_depth"].numpy()
    as_float = loaded.signatures["serving_default"](images=tf.constant(images / 255.0, tf.float32))
    assert as_uint8.shape == (1, 50, 70, 1)
    np.testing.assert_allclose(as_uint8, as_float["relative_depth"].numpy(), rtol=1e-5)
    resized = tf.image.resize(images / 255.0, [HEIGHT, WIDTH], antialias=True)
    expected = np.exp(tf.image.resize(model(resized, training=False)[0], [50, 70]).numpy())
    np.testing.assert_allclose(as_uint8, expected, rtol=1e-4)


def test_median_depth_and_sparse_samples_scale_exactly(exported, rng):
    _, _, loaded = exported
    images = tf.constant(rng.random((2, 40, 60, 3), np.float32))
    relative = loaded.signatures["serving_default"](images=images)["relative_depth"].numpy()
    scaled = loaded.signatures["with_median_depth"](images=images, median_depth=tf.constant([2.0, 50.0]))
    np.testing.assert_allclose(scaled["depth"].numpy(), relative * np.array([2.0, 50.0])[:, None, None, None], rtol=1e-6)
    sparse = np.zeros((2, 40, 60), np.float32)
    sparse[0, 1, 1], sparse[0, 5, 9], sparse[0, 20, 30] = 3.0, 4.0, 100.0  # median 4
    sparse[1, 2, 2], sparse[1, 3, 3] = 1.0, 2.0  # median 1.5
    out = loaded.signatures["with_sparse_depth"](images=images, sparse_depth=tf.constant(sparse))
    np.testing.assert_allclose(out["median_depth"].numpy(), [4.0, 1.5])
    np.testing.assert_allclose(out["depth"].numpy(), relative * np.array([4.0, 1.5])[:, None, None, None], rtol=1e-6)
    with pytest.raises(tf.errors.InvalidArgumentError, match="no positive sample"):
        loaded.signatures["with_sparse_depth"](images=images, sparse_depth=tf.zeros((2, 40, 60)))


def test_the_saved_model_holds_the_network_once_and_no_keras_layers(exported):
    """What keeps `tf.saved_model.load` fast: one copy of the network's graph, which the four
    signatures call, and the variables tracked without the Keras layer objects around them."""
    from tensorflow.core.protobuf import saved_model_pb2

    path, model, _ = exported
    saved = saved_model_pb2.SavedModel.FromString((path / "saved_model.pb").read_bytes())
    graph = saved.meta_graphs[0]
    convolutions = {function.signature.name: sum(node.op == "Conv2D" for node in function.node_def)
                    for function in graph.graph_def.library.function}
    with_network = [name for name, count in convolutions.items() if count]
    assert len(with_network) == 1, with_network
    layers = model._flatten_layers()  # noqa: SLF001  (every nested layer, the encoder's too)
    assert convolutions[with_network[0]] == sum(isinstance(layer, keras.layers.Conv2D) for layer in layers)
    kinds = [node.WhichOneof("kind") for node in graph.object_graph_def.nodes]
    assert kinds.count("variable") == len(model.variables)
    assert len(kinds) < len(model.variables) + 60, "the Keras layers are in the object graph"


@pytest.mark.slow  # docs/structure.md's Tests section lists the slow tests
def test_loading_needs_only_tensorflow(exported):
    path = exported[0]
    code = (
        "import sys; sys.modules['rmd_tf'] = None; sys.modules['preprocess'] = None\n"
        "import tensorflow as tf\n"
        f"m = tf.saved_model.load({str(path)!r})\n"
        "out = m.signatures['serving_default'](images=tf.zeros((1, 33, 47, 3)))\n"
        "print(out['relative_depth'].shape)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "(1, 33, 47, 1)" in result.stdout


@pytest.mark.slow  # minutes on 2 cores; docs/structure.md's Tests section lists the slow tests
def test_export_cli_and_its_errors(run_dir, tmp_path):
    folder, _ = run_dir
    result = cli("rmd_tf.export.main", f"--model_dir={folder}", f"--output_dir={tmp_path / 'export'}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "export" / "saved_model.pb").is_file()
    again = cli("rmd_tf.export.main", f"--model_dir={folder}", f"--output_dir={tmp_path / 'export'}")
    assert again.returncode == 2 and "exists already" in again.stderr
    wrong = cli("rmd_tf.export.main", f"--model_dir={tmp_path}", f"--output_dir={tmp_path / 'other'}")
    assert wrong.returncode == 2 and "not a training run folder" in wrong.stderr
    assert not (tmp_path / "other").exists()


def test_predict_on_a_folder_with_a_corrupt_file(exported, tmp_path, rng):
    """Same-stem inputs get their own outputs; a corrupt and an over-large file are reported, exit 1."""
    images = tmp_path / "images"
    images.mkdir()
    for name in ("a.png", "a.jpg", "b.jpg"):
        cv2.imwrite(str(images / name), (rng.random((48, 80, 3)) * 255).astype(np.uint8))
    (images / "c.png").write_bytes(b"\x89PNG broken")
    (images / "huge.png").write_bytes(png_header_only(20000, 20000))
    before = {path.name: path.read_bytes() for path in images.iterdir()}
    out = tmp_path / "out"
    result = cli("rmd_tf.predict", f"--model={exported[0]}", f"--input={images}", f"--output_dir={out}",
                 "--median_depth=3.0", "--batch_size=2", "--depth_format=npy", "--depth_format=png16",
                 "--depth_format=pfm")
    assert result.returncode == 1, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    failed = [line for line in result.stderr.splitlines() if line.startswith("failed: ")]
    assert len(failed) == 2 and "c.png: not a readable image" in failed[0]
    assert "huge.png: 20000x20000 pixels (400 MP) is over --max_image_pixels=100000000" in failed[1]
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"{stem}{suffix}" for stem in ("a.jpg", "a.png", "b.jpg") for suffix in (".npy", ".png", ".depth.png", ".pfm"))
    assert {path.name: path.read_bytes() for path in images.iterdir()} == before
    assert "/5 images (" in result.stdout and "left" in result.stdout  # progress: total and time left
    assert "3 image(s) written" in result.stdout and "2 failed" in result.stdout
    depth = np.load(out / "a.png.npy")
    assert depth.shape == (48, 80) and depth.dtype == np.float32 and np.all(depth > 0)
    assert not np.array_equal(depth, np.load(out / "a.jpg.npy"))  # two images, two outputs
    picture = cv2.imread(str(out / "a.png.png"))  # input | depth | colour bar (--visualization=bar)
    assert picture.shape[0] == 48 and picture.shape[1] > 160
    # The other depth formats, read back as rmd-evaluate's folder benchmark reads them.
    np.testing.assert_array_equal(read_depth_file(out / "a.png.pfm", 1000.0), depth)
    np.testing.assert_allclose(read_depth_file(out / "a.png.depth.png", 1000.0), depth, atol=0.5e-3)


@pytest.mark.slow  # docs/structure.md's Tests section lists the slow tests
def test_predict_on_a_video_writes_one_output_per_frame(run_dir, tmp_path, rng):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for _ in range(5):
        writer.write((rng.random((48, 64, 3)) * 255).astype(np.uint8))
    writer.release()
    out = tmp_path / "out"
    result = cli("rmd_tf.predict", f"--model={run_dir[0]}", f"--input={video}", f"--output_dir={out}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert sorted(p.name for p in out.glob("*.npy")) == [f"clip.avi.{i:06d}.npy" for i in range(5)]


def test_predict_errors_are_clear(tmp_path, exported):
    empty = tmp_path / "empty"
    empty.mkdir()
    result = cli("rmd_tf.predict", f"--model={exported[0]}", f"--input={empty}", f"--output_dir={tmp_path / 'o'}")
    assert result.returncode == 2 and "no images" in result.stderr
    image = tmp_path / "one.png"
    cv2.imwrite(str(image), np.zeros((8, 8, 3), np.uint8))
    result = cli("rmd_tf.predict", f"--model={tmp_path}", f"--input={image}", f"--output_dir={tmp_path / 'o'}")
    assert result.returncode == 2 and "neither a SavedModel" in result.stderr
