"""Multi-worker training without starting workers: TF_CONFIG roles, refusals before connecting, and
the per-worker shards of the data (`rmd_tf.data.pipeline.shard_positions`)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from rmd_tf import synthetic
from rmd_tf.data import pipeline as pl
from rmd_tf.data.manifest import Manifest, PairRecord, ViewRecord, write_manifest
from rmd_tf.errors import InputError
from rmd_tf.geometry import relative_pose
from rmd_tf.train.workers import SINGLE, WorkerFolder, role_for, role_from_environment

HEIGHT, WIDTH = 32, 64
K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])


def tf_config(index, workers=2, kind="worker", chief=0) -> dict:
    cluster = {"worker": [f"127.0.0.1:{2000 + i}" for i in range(workers)]}
    if chief:
        cluster["chief"] = ["127.0.0.1:1999"]
    return {"TF_CONFIG": json.dumps({"cluster": cluster, "task": {"type": kind, "index": index}})}


# ------------------------------------------------------------------- roles
def test_worker_0_is_the_chief_unless_the_cluster_has_a_chief_task():
    first, second = role_from_environment(tf_config(0)), role_from_environment(tf_config(1))
    assert (first.index, first.count, first.is_chief) == (0, 2, True)
    assert (second.index, second.count, second.is_chief) == (1, 2, False)
    chief = role_from_environment(tf_config(0, kind="chief", chief=1))
    worker0 = role_from_environment(tf_config(0, chief=1))
    assert chief.is_chief and (chief.index, chief.count) == (0, 3)
    assert not worker0.is_chief and worker0.index == 1
    assert role_for("mirrored", {}) is SINGLE and role_for("default", tf_config(1)) is SINGLE


@pytest.mark.parametrize("environ, expected", [
    ({}, "needs TF_CONFIG"),
    ({"TF_CONFIG": "{not json"}, "not JSON"),
    ({"TF_CONFIG": json.dumps({"task": {"type": "worker", "index": 0}})}, '"cluster" and "task"'),
    ({"TF_CONFIG": json.dumps({"cluster": {"worker": ["a:1"]}, "task": {"type": "worker", "index": 1}})},
     "index 1 is not in"),
    ({"TF_CONFIG": json.dumps({"cluster": {"worker": ["a:1"], "ps": ["b:1"]}, "task": {"type": "worker"}})},
     "no parameter servers"),
    ({"TF_CONFIG": json.dumps({"cluster": {"worker": ["a:1"]}, "task": {"type": "evaluator", "index": 0}})},
     '"chief" or "worker"'),
    ({"TF_CONFIG": json.dumps({"cluster": {"worker": []}, "task": {"type": "worker", "index": 0}})},
     "non-empty list"),
])
def test_a_tf_config_that_names_no_training_task_is_refused_naming_why(environ, expected):
    with pytest.raises(InputError, match=expected):
        role_from_environment(environ)


def test_a_worker_folder_is_its_own_and_is_deleted():
    folder = WorkerFolder(role_from_environment(tf_config(1)))
    assert os.path.isdir(folder.path) and "worker1" in os.path.basename(folder.path)
    open(os.path.join(folder.path, "x"), "w").close()
    folder.close()
    assert not os.path.exists(folder.path)


def run_train(tmp_path, environ, *flags):
    env = {**os.environ, **environ, "TF_CPP_MIN_LOG_LEVEL": "3"}
    return subprocess.run([sys.executable, "-m", "rmd_tf.train.main", *flags], capture_output=True, text=True,
                          env=env, timeout=300, cwd=tmp_path)


@pytest.mark.parametrize("problem", ["no TF_CONFIG", "batch", "manifest"])
def test_a_refused_multi_worker_run_is_refused_before_connecting(tmp_path, problem):
    """A worker whose peer never starts still refuses at once with one error line (exit 2): every
    check that can refuse runs before TensorFlow connects the workers (which would wait for all)."""
    manifest = tmp_path / "manifest.json"
    manifest.write_text('{"format": "rmd_tf.manifest", "version": 1, "dataset": "x", "pairs": []}\n')
    environ = {"TF_CONFIG": ""} if problem == "no TF_CONFIG" else tf_config(0)
    flags = [f"--manifests={manifest}", f"--model_dir={tmp_path / 'run'}", "--strategy=multi_worker",
             f"--batch_size={3 if problem == 'batch' else 2}", "--encoder_weights=none"]
    result = run_train(tmp_path, environ, *flags)
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert result.returncode == 2, result.stderr[-2000:]
    assert len(errors) == 1 and "Traceback" not in result.stderr
    assert {"no TF_CONFIG": "TF_CONFIG", "batch": "does not split over 2 workers",
            "manifest": "has 1 problem"}[problem] in errors[0]
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------- shards
def _png(directory, name, rng):
    synthetic.write_png(directory / name, rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8))
    return name


def _pose(number: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [0.1 * number, -0.02 * number, 0.01 * number]
    return T


@pytest.fixture(scope="module")
def two_manifests(tmp_path_factory):
    """A version-2 manifest (views drawn per epoch) and a version-1 one (fixed pairs)."""
    directory, rng = tmp_path_factory.mktemp("shards"), np.random.default_rng(0)
    views, pairs = [], []
    for s in range(3):
        for p in range(4):
            partners = [q for q in range(4) if q != p]
            views.append(ViewRecord(f"v{s}", _png(directory, f"v{s}/{p}.png", rng), K, _pose(4 * s + p),
                                    1.0 + 4 * s + p, HEIGHT, WIDTH, "sfm", partners))
        a, b = views[-4], views[-3]
        pairs.append(PairRecord(a.scene, a.image, b.image, K, K, relative_pose(b.cam_from_world, a.cam_from_world),
                                a.median_depth, b.median_depth, HEIGHT, WIDTH, "sfm"))
    write_manifest(directory / "views.json", Manifest("sfm", pairs, views=views))
    stereo = [PairRecord(f"k{i}", _png(directory, f"k{i}/l.png", rng), _png(directory, f"k{i}/r.png", rng), K, K,
                         _pose(1), 50.0 + i, 50.0 + i, HEIGHT, WIDTH, "kitti") for i in range(5)]
    write_manifest(directory / "kitti.json", Manifest("kitti", stereo))
    return [directory / "views.json", directory / "kitti.json"]


def batches(manifests, shard=(0, 1), skip_pairs=0, count=9, **changes):
    config = pl.PipelineConfig(height=HEIGHT, width=WIDTH, batch_size=4, views_per_scene=2, **changes)
    dataset = pl.make_dataset(manifests, config=config, views_per_scene=[2, None], mixing=pl.UNION,
                              skip_pairs=skip_pairs, shard=shard)
    return [{name: value.numpy() for name, value in batch.items()} for batch in dataset.take(count)]


@pytest.mark.parametrize("workers", [2])
def test_the_workers_shards_of_each_batch_are_disjoint_and_together_the_one_worker_batch(two_manifests, workers):
    """Over three epochs of the union (views redrawn, pairs reshuffled, augmentation keyed by position):
    worker k's batch j is pairs [k·b, (k+1)·b) of the one-worker batch j, images and all."""
    whole = batches(two_manifests)
    shards = [batches(two_manifests, (k, workers)) for k in range(workers)]
    for j, batch in enumerate(whole):
        parts = [shard[j] for shard in shards]
        assert all(len(part["record"]) == 4 // workers for part in parts)
        for name in ("record", "dataset", "image1", "image2", "network_image1", "T_2_from_1", "median_depth1"):
            np.testing.assert_array_equal(np.concatenate([part[name] for part in parts]), batch[name], err_msg=name)
    keys = [[(int(d), int(r), float(m)) for d, r, m in zip(p["dataset"], p["record"], p["median_depth2"])]
            for shard in shards for p in shard]
    assert sum(map(len, keys)) == 4 * len(whole)


def test_a_resumed_worker_reads_the_shard_of_the_batches_it_had_not_read(two_manifests):
    whole = batches(two_manifests, count=6)
    resumed = [batches(two_manifests, (k, 2), skip_pairs=8, count=4) for k in range(2)]
    for j in range(4):
        np.testing.assert_array_equal(np.concatenate([resumed[0][j]["image1"], resumed[1][j]["image1"]]),
                                      whole[j + 2]["image1"])


def test_a_batch_that_does_not_split_over_the_workers_is_refused(two_manifests):
    with pytest.raises(InputError, match="does not split into 3 worker"):
        batches(two_manifests, (0, 3))


def test_a_killed_workers_folder_is_deleted_by_the_next_worker_of_its_task(tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr("tempfile.tempdir", None)
    role = role_from_environment(tf_config(1))
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    abandoned, alive, other = tmp_path / "rmd-train-worker1-old", tmp_path / "rmd-train-worker1-live", tmp_path / "x"
    for folder, pid in ((abandoned, dead.pid), (alive, os.getpid()), (other, dead.pid)):
        folder.mkdir()
        (folder / WorkerFolder.OWNER).write_text(str(pid))
    folder = WorkerFolder(role)
    try:
        assert not abandoned.exists() and alive.exists() and other.exists()
    finally:
        folder.close()
