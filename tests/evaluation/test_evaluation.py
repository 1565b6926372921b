"""The evaluator, the folder and Middlebury benchmarks, PFM, the tables, and rmd-evaluate end to end."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from process_helpers import stop_once_ready

from rmd_tf.errors import FormatError
from rmd_tf.evaluation.benchmarks import benchmark_class
from rmd_tf.evaluation.benchmarks.base import Benchmark, Protocol, Sample
from rmd_tf.evaluation.benchmarks.folder import Folder, read_depth_file, read_pfm, write_pfm
from rmd_tf.evaluation.benchmarks.middlebury import Middlebury
from rmd_tf.evaluation.evaluate import evaluate_benchmark, per_image_csv, read_benchmark_result, write_benchmark_outputs
from rmd_tf.evaluation.tables import all_metrics_table, coverage, paper_style_table
from rmd_tf.image_io import depth_png_bytes

H, W = 12, 16


def depth_map(seed: int, shape=(H, W)) -> np.ndarray:
    return np.random.default_rng(seed).uniform(1.0, 9.0, shape).astype(np.float32)


@pytest.fixture
def own_data(tmp_path):
    """A folder benchmark: one depth map in each format (PNG in millimetres, .npy, .pfm)."""
    (tmp_path / "image").mkdir()
    (tmp_path / "depth").mkdir()
    depths = {"a": depth_map(1), "b": depth_map(2), "c": depth_map(3, (6, 8))}
    depths["a"][0, 0] = 0.0  # unknown
    for stem in depths:
        cv2.imwrite(str(tmp_path / "image" / f"{stem}.png"), np.full((H, W, 3), 100, np.uint8))
    millimetres = np.round(depths["a"] * 1000).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "depth" / "a.png"), millimetres)
    depths["a"] = millimetres.astype(np.float32) / 1000
    np.save(tmp_path / "depth" / "b.npy", depths["b"])
    write_pfm(tmp_path / "depth" / "c.pfm", depths["c"])
    (tmp_path / "intrinsics.txt").write_text("10 11 7.5 5.5\n")
    return tmp_path, depths


class GroundTruthPredictor:
    """Predicts the ground truth (times a factor) at image size; counts its calls."""

    def __init__(self, benchmark: Benchmark, factor: float = 1.0):
        self.benchmark, self.factor, self.batches = benchmark, factor, []

    def __call__(self, images):
        self.batches.append(images.shape)
        return np.stack([self.factor * cv2.resize(self.truth(i), (images.shape[2], images.shape[1]),
                                                  interpolation=cv2.INTER_NEAREST) for i in range(len(images))])

    def truth(self, index: int) -> np.ndarray:
        names = self.benchmark.names()
        done = sum(shape[0] for shape in self.batches[:-1])
        depth = self.benchmark.load(names[done + index]).depth
        return np.where(depth > 0, depth, 1.0)


def test_folder_reads_every_depth_format_in_metres(own_data):
    folder, depths = own_data
    benchmark = Folder(folder)
    assert benchmark.names() == ["a", "b", "c"]
    for name, expected in depths.items():
        sample = benchmark.load(name)
        assert sample.image.shape == (H, W, 3) and sample.image.dtype == np.uint8
        np.testing.assert_allclose(sample.depth, expected, rtol=1e-6)
        np.testing.assert_array_equal(sample.mask, expected > 0)
    assert not benchmark.load("a").mask[0, 0]
    np.testing.assert_array_equal(benchmark.load("a").K, [[10, 0, 7.5], [0, 11, 5.5], [0, 0, 1]])


def test_pfm_rows_are_stored_bottom_up_and_both_byte_orders_read(tmp_path):
    depth = np.arange(6, dtype=np.float32).reshape(2, 3)
    write_pfm(tmp_path / "d.pfm", depth)
    raw = (tmp_path / "d.pfm").read_bytes()
    assert raw.startswith(b"Pf\n3 2\n-1.0\n")
    assert np.frombuffer(raw[-12:], "<f4").tolist() == [0.0, 1.0, 2.0]  # the top row is written last
    np.testing.assert_array_equal(read_pfm(tmp_path / "d.pfm"), depth)
    big = b"Pf\n3 2\n1.0\n" + np.flipud(depth).astype(">f4").tobytes()
    (tmp_path / "big.pfm").write_bytes(big)
    np.testing.assert_array_equal(read_pfm(tmp_path / "big.pfm"), depth)


@pytest.mark.parametrize(
    "content, message",
    [(b"", "empty file"), (b"P6\n3 2\n255\n", "not a PFM"), (b"PF\n1 1\n-1.0\n" + bytes(12), "three-channel"),
     (b"Pf\n3 2\n-1.0\n" + bytes(8), "truncated")],
)
def test_malformed_pfm_is_named(tmp_path, content, message):
    (tmp_path / "bad.pfm").write_bytes(content)
    with pytest.raises(FormatError, match=message) as error:
        read_pfm(tmp_path / "bad.pfm")
    assert "bad.pfm" in str(error.value)


def test_folder_errors_name_the_file(own_data):
    folder, _ = own_data
    (folder / "depth" / "b.npy").unlink()
    with pytest.raises(FormatError, match="no depth file for 'b'"):
        Folder(folder).load("b")
    np.save(folder / "depth" / "b.npy", np.zeros((2, 2, 2, 2)))
    with pytest.raises(FormatError, match="b.npy"):
        Folder(folder).load("b")
    (folder / "depth" / "a.png").write_bytes(b"not a png")
    with pytest.raises(FormatError, match="a.png"):
        Folder(folder).load("a")
    (folder / "intrinsics.txt").write_text("1 2 3\n")
    with pytest.raises(FormatError, match="intrinsics.txt"):
        Folder(folder)


def test_ground_truth_scores_zero_and_median_scaling_removes_a_global_scale(own_data):
    folder, _ = own_data
    benchmark = Folder(folder)
    exact = evaluate_benchmark(benchmark, GroundTruthPredictor(benchmark), batch_size=8)
    assert exact.mean["abs_rel"] == pytest.approx(0.0, abs=1e-6) and exact.mean["delta1"] == 1.0
    scaled = evaluate_benchmark(benchmark, GroundTruthPredictor(benchmark, factor=7.0))
    assert scaled.mean["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert [s.scale for s in scaled.scores] == pytest.approx([1 / 7.0] * 3)
    benchmark.protocol = Protocol(median_scaling=False)
    unscaled = evaluate_benchmark(benchmark, GroundTruthPredictor(benchmark, factor=2.0))
    assert unscaled.mean["abs_rel"] == pytest.approx(1.0, rel=1e-5)  # |g - 2g| / g


def test_same_size_images_are_batched(own_data):
    folder, _ = own_data
    benchmark = Folder(folder)
    predictor = GroundTruthPredictor(benchmark)
    evaluate_benchmark(benchmark, predictor, batch_size=2)
    assert predictor.batches == [(2, H, W, 3), (1, H, W, 3)]


def test_bad_samples_stop_the_job_unless_skipped(own_data):
    folder, _ = own_data
    (folder / "depth" / "b.npy").write_bytes(b"")
    benchmark = Folder(folder)
    with pytest.raises(FormatError, match="b.npy"):
        evaluate_benchmark(benchmark, GroundTruthPredictor(benchmark))
    result = evaluate_benchmark(benchmark, lambda images: np.ones(images.shape[:3]), skip_bad=True)
    assert [s.name for s in result.scores] == ["a", "c"]
    assert result.failures[0][0] == "b" and "b.npy" in result.failures[0][1]
    csv_text = per_image_csv(result)
    assert csv_text.splitlines()[0].startswith("name,status,pixels,median_scale,abs_rel")
    assert "b,failed: " in csv_text


def test_middlebury_ground_truth_is_exact_and_a_constant_has_a_known_error(motorcycle):
    benchmark = Middlebury()
    sample = benchmark.load("motorcycle")
    assert sample.image.shape == (500, 741, 3) and sample.depth.shape == (500, 741)
    exact = evaluate_benchmark(benchmark, lambda images: sample.depth[None] + (~sample.mask[None]))
    assert exact.mean["abs_rel"] == pytest.approx(0.0, abs=1e-7) and exact.mean["rmse"] < 1e-6
    constant = evaluate_benchmark(benchmark, lambda images: np.full(images.shape[:3], 3.0))
    g = motorcycle.depth[motorcycle.valid].astype(np.float64)
    m = np.median(g)  # median scaling turns any constant into the median
    assert constant.mean["abs_rel"] == pytest.approx(np.mean(np.abs(g - m) / g), rel=1e-6)
    assert constant.mean["rmse"] == pytest.approx(np.sqrt(np.mean((g - m) ** 2)), rel=1e-6)
    assert 0.05 < constant.mean["abs_rel"] < 0.5


def test_tables_show_the_paper_rows_and_this_model(own_data):
    folder, _ = own_data
    result = evaluate_benchmark(Folder(folder), lambda images: np.ones(images.shape[:3]))
    result.key, result.title = "nyu", "NYUDv2"  # render it as if it were NYU
    table = paper_style_table("nyu", "NYUDv2", [("rmd_tf test", "Pose", "synthetic", result.mean)],
                              coverage(result))
    assert "| Monodepth2 | Pose | KITTI | 0.342 | 1.183 |" in table
    assert f"| **rmd_tf test** | Pose | synthetic | **{result.mean['abs_rel']:.3f}** |" in table
    assert "3 of 3 images evaluated" in table
    assert all_metrics_table([result]).splitlines()[2].startswith("| NYUDv2 | 3 | 0 | ")


def test_every_registered_benchmark_is_a_benchmark():
    from rmd_tf.evaluation.benchmarks import BENCHMARKS

    for key in BENCHMARKS:
        cls = benchmark_class(key)
        assert issubclass(cls, Benchmark) and cls.key == key and cls.title


def test_sample_rejects_mismatched_arrays():
    with pytest.raises(ValueError, match="uint8"):
        Sample("x", np.zeros((2, 2, 3), np.float32), np.ones((2, 2)), np.ones((2, 2), bool))
    with pytest.raises(ValueError, match="mask"):
        Sample("x", np.zeros((2, 2, 3), np.uint8), np.ones((2, 2)), np.ones((3, 2), bool))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A training-run folder with a randomly initialised network at 64 × 96."""
    import keras
    import tensorflow as tf

    from rmd_tf.model import build_relative_depthnet
    from rmd_tf.config_flags import override
    from rmd_tf.run_dir import RunDir
    from rmd_tf.train.config import TrainConfig, write_run_config

    folder = tmp_path_factory.mktemp("run")
    keras.utils.set_random_seed(3)
    model = build_relative_depthnet((64, 96))
    write_run_config(RunDir(folder), override(TrainConfig(), height=64, width=96))
    tf.train.CheckpointManager(tf.train.Checkpoint(model=model), str(folder / "checkpoints"), 1).save(1)
    return folder


def evaluate_cli(*args):
    return subprocess.run([sys.executable, "-m", "rmd_tf.evaluation.main", *args],
                          check=False, capture_output=True, text=True, timeout=600)


def test_cli_evaluates_several_benchmarks_and_skips_bad_files(run_dir, own_data, tmp_path):
    folder, _ = own_data
    (folder / "depth" / "b.npy").write_bytes(b"junk")
    out = tmp_path / "eval"
    done = evaluate_cli(f"--model={run_dir}", "--benchmark=folder,middlebury", f"--data_dir={folder}",
                        f"--output_dir={out}", "--skip_bad", "--training_set=none")
    assert done.returncode == 1, done.stderr  # one image failed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True
    folder_summary, middlebury_summary = summary["benchmarks"]
    assert (folder_summary["images_evaluated"], folder_summary["images_failed"]) == (2, 1)
    assert middlebury_summary["images_evaluated"] == 1
    assert 0 < middlebury_summary["metrics"]["abs_rel"] < 1
    rows = (out / "middlebury" / "per_image.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("motorcycle,ok,")
    report = (out / "results.md").read_text()
    assert "Middlebury 2014 Motorcycle" in report and "| rmd_tf | Pose | none |" in report

    missing = evaluate_cli(f"--model={run_dir}", "--benchmark=folder", f"--data_dir={tmp_path / 'nowhere'}",
                           f"--output_dir={tmp_path / 'eval2'}")
    assert missing.returncode == 2 and "nowhere: no such data folder" in missing.stderr


# A child `rmd-evaluate` with a stand-in model (no TensorFlow: the tests take seconds): the
# script is STAND_IN_MODEL + a `serving_predictor(module)` of the test's own + RUN_EVALUATION.
STAND_IN_MODEL = """
import os, sys, time
import numpy as np
import rmd_tf.evaluation.main as evaluation
import rmd_tf.predict as predict

predict.load_predictor = lambda path, checkpoint=None: object()
predict.check_predictor = lambda module: None
"""
RUN_EVALUATION = """
evaluation.serving_predictor = serving_predictor
sys.argv = ["rmd-evaluate", *sys.argv[1:]]
evaluation.run()
"""

# Answers at once on small images and, on Middlebury's large one, waits for the parent's Ctrl-C.
STOPPED_EVALUATION = STAND_IN_MODEL + """
def serving_predictor(module):
    def run(images):
        if images.shape[1] > 100:
            print("WAITING", flush=True)
            time.sleep(120)
        return np.full(images.shape[:3], 3.0, np.float32)
    return run
""" + RUN_EVALUATION


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM"])
def test_a_stopped_evaluation_keeps_the_finished_benchmarks_and_exits_1(own_data, tmp_path, signal_name):
    folder, _ = own_data
    out = tmp_path / "eval"
    child = stop_once_ready(
        [sys.executable, "-c", STOPPED_EVALUATION, "--model=unused", "--benchmark=folder,middlebury",
         f"--data_dir={folder}", f"--output_dir={out}", "--training_set=none"], "WAITING", signal_name, timeout=60)
    stderr = child.stderr
    assert child.returncode == 1, stderr
    assert "Traceback" not in stderr
    stop_lines = [line for line in stderr.splitlines() if line.startswith("stopped by")]
    assert len(stop_lines) == 1 and stop_lines[0].startswith(f"stopped by {signal_name} during middlebury")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False
    assert [b["benchmark"] for b in summary["benchmarks"]] == ["folder"]
    assert summary["benchmarks_failed"] == [{"benchmark": "middlebury", "reason": f"stopped by {signal_name}"}]
    assert (out / "folder" / "per_image.csv").is_file() and not (out / "middlebury").exists()
    assert (out / "results.md").read_text().startswith("**Incomplete")
    assert "rerun the same command with --resume" in stderr


def test_a_written_result_reads_back_with_the_same_metrics(own_data, tmp_path):
    folder, _ = own_data
    (folder / "depth" / "b.npy").write_bytes(b"junk")
    benchmark = Folder(folder)
    result = evaluate_benchmark(benchmark, lambda images: np.full(images.shape[:3], 3.0, np.float32), skip_bad=True)
    result.job = {"model_sha256": "x"}
    write_benchmark_outputs(result, tmp_path)
    back = read_benchmark_result(benchmark, tmp_path)
    assert [s.name for s in back.scores] == [s.name for s in result.scores] and back.failures == result.failures
    assert (back.total, back.job, len(back.scores), len(back.failures)) == (3, {"model_sha256": "x"}, 2, 1)
    for metric, value in result.mean.items():
        assert back.mean[metric] == pytest.approx(value, abs=2e-6), metric
    csv_path = tmp_path / "folder" / "per_image.csv"
    csv_path.write_text(csv_path.read_text().splitlines()[0] + "\n")  # the rows lost
    with pytest.raises(FormatError, match="0 evaluated rows"):
        read_benchmark_result(benchmark, tmp_path)


# Predicts a constant and appends each image's height to the file named by RMD_TEST_PREDICTIONS.
COUNTING_EVALUATION = STAND_IN_MODEL + """
def serving_predictor(module):
    def run(images):
        with open(os.environ["RMD_TEST_PREDICTIONS"], "a") as log:
            log.write(f"{images.shape[1]}\\n" * len(images))
        return np.full(images.shape[:3], 3.0, np.float32)
    return run
""" + RUN_EVALUATION


def test_resume_keeps_the_benchmarks_of_the_same_job_and_redoes_any_other(own_data, tmp_path):
    folder, _ = own_data
    model = tmp_path / "model"
    model.mkdir()
    (model / "saved_model.pb").write_bytes(b"one")
    out, log = tmp_path / "eval", tmp_path / "predictions.txt"

    def evaluate(*args):
        log.unlink(missing_ok=True)
        done = subprocess.run([sys.executable, "-c", COUNTING_EVALUATION, f"--model={model}", f"--output_dir={out}",
                               f"--data_dir={folder}", "--training_set=none", *args], capture_output=True,
                              text=True, timeout=120, check=False, env={**os.environ, "RMD_TEST_PREDICTIONS": str(log)})
        assert done.returncode == 0, done.stderr
        return done.stdout, (log.read_text().split() if log.exists() else [])

    _, predicted = evaluate("--benchmark=folder")
    assert len(predicted) == 3
    first = json.loads((out / "folder" / "summary.json").read_text())
    assert first["job"]["model_sha256"] and first["job"]["limit"] == 0

    stdout, predicted = evaluate("--benchmark=folder,middlebury", "--resume")
    assert len(predicted) == 1 and int(predicted[0]) > 100  # only Middlebury (its one large image) ran
    assert "folder: 3/3 images" in stdout and "kept from the earlier run" in stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and [b["benchmark"] for b in summary["benchmarks"]] == ["folder", "middlebury"]
    assert summary["benchmarks"][0]["metrics"]["abs_rel"] == pytest.approx(first["metrics"]["abs_rel"], abs=2e-6)

    _, predicted = evaluate("--benchmark=folder,middlebury")  # no --resume: everything again
    assert len(predicted) == 4

    (model / "saved_model.pb").write_bytes(b"two")  # another model in the same folder
    stdout, predicted = evaluate("--benchmark=folder", "--resume")
    assert len(predicted) == 3 and "the earlier run had another model_sha256\n" in stdout

    stdout, predicted = evaluate("--benchmark=folder", "--resume", "--limit=2")
    assert len(predicted) == 2 and "the earlier run had another limit\n" in stdout

    stdout, predicted = evaluate("--benchmark=folder", "--resume", "--limit=2")
    assert predicted == [] and "kept from the earlier run" in stdout


def test_the_model_fingerprint_follows_the_weights_files_of_a_run(tmp_path):
    from rmd_tf.evaluation.main import model_fingerprint

    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "flags.json").write_text("{}")
    (tmp_path / "checkpoints" / "ckpt-1.index").write_bytes(b"a")
    (tmp_path / "checkpoints" / "ckpt-1.data-00000-of-00001").write_bytes(b"big")
    first = model_fingerprint(tmp_path, "")
    assert model_fingerprint(tmp_path, "") == first
    (tmp_path / "checkpoints" / "ckpt-1.data-00000-of-00001").write_bytes(b"not read: the index has its checksums")
    assert model_fingerprint(tmp_path, "") == first
    assert model_fingerprint(tmp_path, str(tmp_path / "checkpoints" / "ckpt-1")) != first
    (tmp_path / "checkpoints" / "ckpt-2.index").write_bytes(b"b")  # training went on
    assert model_fingerprint(tmp_path, "") != first


def test_depth_png_bytes_round_to_millimetres_keep_unknown_and_count_the_clipped(tmp_path):
    depth = np.array([[0.0, 1.2344], [65.535, 70.0]], np.float32)
    content, clipped = depth_png_bytes(depth)
    assert clipped == 1
    (tmp_path / "d.png").write_bytes(content)
    np.testing.assert_allclose(read_depth_file(tmp_path / "d.png", 1000.0), [[0.0, 1.234], [65.535, 65.535]], atol=1e-6)

