"""rmd-predict on ONNX and TFLite models (no TensorFlow), on a manifest's views, with point clouds and pictures.

The models are the small two-scale network of test_deploy_exports (the full ResNet50 converts in
minutes); what is tested here is the predictor around them: the depth equals the SavedModel's
of the same weights, TensorFlow is never imported for an export (the child reports its
`sys.modules` at exit), a manifest's views each get their own μ and K.
"""

import json
import subprocess
import sys

import cv2
import keras
import numpy as np
import pytest
import tensorflow as tf
from test_deploy_exports import TOLERANCE, small_depthnet

from rmd_tf.data.manifest import read_manifest, write_manifest
from rmd_tf.export.deploy import export_fixed_size
from rmd_tf.export.saved_model import export_saved_model
from rmd_tf.predict.point_cloud import read_ply
from rmd_tf.synthetic.dataset import write_stereo_dataset

HEIGHT, WIDTH = 64, 128
# rmd-predict in a child that prints, as its last line, whether TensorFlow or Keras was imported.
REPORTING_PREDICT = """
import atexit, sys
atexit.register(lambda: print("IMPORTED", sorted(m for m in ("tensorflow", "keras") if m in sys.modules)))
sys.argv = ["rmd-predict", *sys.argv[1:]]
from rmd_tf.predict.main import run
run()
"""


def predict(*flags):
    return subprocess.run([sys.executable, "-c", REPORTING_PREDICT, *flags], capture_output=True, text=True,
                          timeout=600)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """{"saved_model": loaded module, "onnx": the bare .onnx file, "tflite": the export folder} of one network."""
    keras.utils.set_random_seed(11)
    network = small_depthnet(HEIGHT, WIDTH)
    folder = tmp_path_factory.mktemp("models")
    saved = export_saved_model(network, folder / "saved", HEIGHT, WIDTH)
    onnx = export_fixed_size(network, folder / "onnx", HEIGHT, WIDTH, "onnx") / "model.onnx"
    tflite = export_fixed_size(network, folder / "tflite", HEIGHT, WIDTH, "tflite")
    return {"saved_model": tf.saved_model.load(str(saved)), "saved_path": saved, "onnx": onnx, "tflite": tflite}


@pytest.fixture(scope="module")
def photos(tmp_path_factory, motorcycle):
    """Two images of different sizes: Middlebury's left view (741 x 500) and a 120 x 90 crop of it."""
    folder = tmp_path_factory.mktemp("photos")
    left = np.round(motorcycle.left * 255).astype(np.uint8)
    cv2.imwrite(str(folder / "motorcycle.png"), cv2.cvtColor(left, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / "crop.png"), cv2.cvtColor(left[100:190, 300:420], cv2.COLOR_RGB2BGR))
    return folder


def saved_model_depth(models, image_path, mu):
    rgb = cv2.cvtColor(cv2.imread(str(image_path)), cv2.COLOR_BGR2RGB).astype(np.float32)[None] / 255.0
    out = models["saved_model"].signatures["with_median_depth"](images=tf.constant(rgb),
                                                                 median_depth=tf.constant([mu], tf.float32))
    return out["depth"].numpy()[0, ..., 0]


@pytest.mark.parametrize("model_format", ["onnx", "tflite"])
def test_an_export_predicts_the_saved_models_depth_without_tensorflow(model_format, models, photos, tmp_path):
    out = tmp_path / "out"
    result = predict(f"--model={models[model_format]}", f"--input={photos}", f"--output_dir={out}",
                     "--median_depth=7.5")
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().splitlines()[-1] == "IMPORTED []"
    for name in ("motorcycle.png", "crop.png"):
        depth = np.load(out / f"{name}.npy")
        reference = saved_model_depth(models, photos / name, 7.5)
        assert depth.shape == reference.shape and np.max(np.abs(depth - reference) / reference) < TOLERANCE


def test_sparse_depth_and_a_video_run_on_an_export(models, photos, tmp_path, rng):
    sparse = np.zeros((90, 120), np.float32)
    sparse[::7, ::5] = rng.uniform(2, 6, sparse[::7, ::5].shape)
    np.save(tmp_path / "sparse.npy", sparse)
    out = tmp_path / "out"
    result = predict(f"--model={models['onnx']}", f"--input={photos / 'crop.png'}", f"--output_dir={out}",
                     f"--sparse_depth_file={tmp_path / 'sparse.npy'}", "--visualization=none")
    assert result.returncode == 0, result.stderr[-3000:]
    depth = np.load(out / "crop.png.npy")
    mu = float(np.median(sparse[sparse > 0]))
    reference = saved_model_depth(models, photos / "crop.png", mu)
    assert np.max(np.abs(depth - reference) / reference) < TOLERANCE
    assert sorted(path.name for path in out.iterdir()) == ["crop.png.npy"]  # no picture
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for _ in range(3):
        writer.write((rng.random((48, 64, 3)) * 255).astype(np.uint8))
    writer.release()
    result = predict(f"--model={models['tflite']}", f"--input={video}", f"--output_dir={tmp_path / 'video'}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert sorted(p.name for p in (tmp_path / "video").glob("*.npy")) == [f"clip.avi.{i:06d}.npy" for i in range(3)]


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    """A synthetic stereo manifest of two scenes (μ in metres, from the rendered depth)."""
    return write_stereo_dataset(tmp_path_factory.mktemp("synthetic"), "indoor", [1, 2], 48, 64)


def test_a_manifest_gives_every_view_its_own_mu_and_k(models, manifest, tmp_path):
    out = tmp_path / "out"
    result = predict(f"--model={models['onnx']}", f"--manifest={manifest}", f"--output_dir={out}", "--point_cloud")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "field of view" not in result.stderr  # the manifest's K, no guess
    records = read_manifest(manifest).pairs
    relative = {}
    for record in records:
        for number in ("1", "2"):
            image = getattr(record, f"image{number}")
            depth = np.load(out / f"{image}.npy")  # the image's path under the manifest's folder
            rgb = cv2.cvtColor(cv2.imread(str(manifest.parent / image)), cv2.COLOR_BGR2RGB)
            relative[image] = predict_relative(models, rgb)
            mu = getattr(record, f"median_depth{number}")
            np.testing.assert_allclose(depth / relative[image], mu, rtol=1e-5)
            points, colours = read_ply((out / f"{image}.ply").read_bytes())
            K = getattr(record, f"K{number}")
            v, u = np.mgrid[0:48, 0:64]
            expected = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) * depth[..., None]
            np.testing.assert_allclose(points, expected.reshape(-1, 3), rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(colours, rgb.reshape(-1, 3))
    assert len(relative) == 4
    picture = cv2.imread(str(out / f"{records[0].image1}.png"))
    assert picture.shape[0] == 48 and picture.shape[1] > 2 * 64  # input | depth | colour bar


def predict_relative(models, rgb):
    images = tf.constant(rgb[None].astype(np.float32) / 255.0)
    return models["saved_model"].signatures["serving_default"](images=images)["relative_depth"].numpy()[0, ..., 0]


def test_manifest_problems_are_refused_before_the_model_loads_or_skipped(models, manifest, tmp_path):
    result = predict(f"--model={models['onnx']}", f"--manifest={manifest}", f"--output_dir={tmp_path / 'o'}",
                     "--median_depth=3")
    assert result.returncode == 2 and "error: --median_depth: not with --manifest" in result.stderr
    for flags in ([f"--manifest={manifest}", f"--input={manifest.parent}"], []):
        result = predict(f"--model={models['onnx']}", *flags, f"--output_dir={tmp_path / 'o'}")
        assert result.returncode == 2 and "give exactly one of --input" in result.stderr, result.stderr[-2000:]
    loaded = read_manifest(manifest)
    loaded.pairs[1].median_depth2 = -1.0
    bad = manifest.parent / "bad.json"
    write_manifest(bad, loaded)
    result = predict(f"--model={tmp_path / 'no_model'}", f"--manifest={bad}", f"--output_dir={tmp_path / 'o'}")
    assert result.returncode == 2 and "pairs[1]" in result.stderr and "median_depth2" in result.stderr, \
        result.stderr[-2000:]
    assert not (tmp_path / "o").exists()
    loaded = read_manifest(manifest)
    loaded.pairs[0].height, loaded.pairs[0].K1[1, 2] = 40, 19.5  # the record says 40 rows; the files have 48
    loaded.pairs[0].K2 = loaded.pairs[0].K1
    wrong = manifest.parent / "wrong_size.json"
    write_manifest(wrong, loaded)
    result = predict(f"--model={models['onnx']}", f"--manifest={wrong}", f"--output_dir={tmp_path / 'o'}")
    assert result.returncode == 1, result.stderr[-2000:]
    failed = [line for line in result.stderr.splitlines() if line.startswith("failed: ")]
    assert len(failed) == 2 and all("the manifest says 64x40" in line for line in failed), result.stderr[-2000:]
    assert "2 image(s) written" in result.stdout


def test_pictures_follow_visualization_and_colormap(models, photos, tmp_path):
    shapes = {}
    for layout in ("bar", "plain", "map"):
        out = tmp_path / layout
        result = predict(f"--model={models['onnx']}", f"--input={photos / 'crop.png'}", f"--output_dir={out}",
                         f"--visualization={layout}", "--colormap=viridis" if layout == "map" else "--colormap=magma")
        assert result.returncode == 0, result.stderr[-3000:]
        shapes[layout] = cv2.imread(str(out / "crop.png.png")).shape
    assert shapes["plain"] == (90, 240, 3) and shapes["map"] == (90, 120, 3)
    assert shapes["bar"][0] == 90 and shapes["bar"][1] > 240
    plain, coloured = cv2.imread(str(tmp_path / "plain" / "crop.png.png")), cv2.imread(str(tmp_path / "map" / "crop.png.png"))
    assert not np.array_equal(plain[:, 120:], coloured)  # viridis, not magma


def test_intrinsics_give_the_point_cloud_and_bad_ones_are_refused(models, photos, tmp_path):
    out = tmp_path / "out"
    result = predict(f"--model={models['tflite']}", f"--input={photos / 'crop.png'}", f"--output_dir={out}",
                     "--point_cloud", "--intrinsics=100,120,50.5,40", "--median_depth=2")
    assert result.returncode == 0, result.stderr[-3000:]
    depth = np.load(out / "crop.png.npy")
    points, _ = read_ply((out / "crop.png.ply").read_bytes())
    v, u = np.mgrid[0:90, 0:120]
    np.testing.assert_allclose(points[:, 0], ((u - 50.5) / 100 * depth).ravel(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(points[:, 1], ((v - 40) / 120 * depth).ravel(), rtol=1e-5, atol=1e-6)
    for flag in ("--intrinsics=100,120,50", "--intrinsics=0,1,2,3", "--intrinsics=a,b,c,d", "--depth_unit= ",
                 "--depth_unit=µm", "--field_of_view=180"):
        result = predict(f"--model={models['tflite']}", f"--input={photos}", f"--output_dir={tmp_path / 'o'}",
                         "--point_cloud", flag)
        assert result.returncode == 2 and flag.split("=")[0] in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / "o").exists()


def test_a_missing_runtime_or_damaged_model_is_refused_by_name(models, photos, tmp_path):
    hidden = REPORTING_PREDICT.replace("import atexit, sys", "import atexit, sys; sys.modules['onnxruntime'] = None")
    result = subprocess.run([sys.executable, "-c", hidden, f"--model={models['onnx']}", f"--input={photos}",
                             f"--output_dir={tmp_path / 'o'}"], capture_output=True, text=True, timeout=600)
    assert result.returncode == 2
    assert 'needs onnxruntime, not installed: pip install ".[onnx]"' in result.stderr, result.stderr[-2000:]
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(models["onnx"].read_bytes()[:5000])
    result = predict(f"--model={cut}", f"--input={photos}", f"--output_dir={tmp_path / 'o'}")
    assert result.returncode == 2 and f"error: {cut}: cannot load the model" in result.stderr, result.stderr[-2000:]
    other = tmp_path / "weights.h5"
    other.write_bytes(b"x")
    result = predict(f"--model={other}", f"--input={photos}", f"--output_dir={tmp_path / 'o'}")
    assert result.returncode == 2 and "not a .onnx or .tflite model" in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / "o").exists()
    info = json.loads((models["tflite"] / "rmd_tf_export.json").read_text())
    assert info["format"] == "tflite"


def test_rmd_evaluate_scores_an_onnx_model_as_its_saved_model(models, tmp_path):
    scores = {}
    for name in ("saved_path", "onnx"):
        result = subprocess.run([sys.executable, "-m", "rmd_tf.evaluation.main", f"--model={models[name]}",
                                 "--benchmark=middlebury", f"--output_dir={tmp_path / name}"],
                                capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
        (benchmark,) = json.loads((tmp_path / name / "summary.json").read_text())["benchmarks"]
        scores[name] = benchmark["metrics"]
    assert scores["onnx"].keys() == scores["saved_path"].keys()
    for metric, value in scores["saved_path"].items():
        assert scores["onnx"][metric] == pytest.approx(value, rel=1e-4, abs=1e-6), metric
    result = subprocess.run([sys.executable, "-m", "rmd_tf.evaluation.main", f"--model={models['onnx']}",
                             "--benchmark=middlebury", f"--output_dir={tmp_path / 'c'}", "--checkpoint=x"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 2 and "only with a run folder" in result.stderr, result.stderr[-2000:]
