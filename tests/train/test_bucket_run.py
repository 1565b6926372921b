"""A run whose manifest, images and --model_dir are all in a bucket: TensorFlow's in-memory ram://
file system, which `tf.io.gfile` reads and writes as it does gs:// (ram:// lives in this process,
so everything here runs in it). It must train, resume, validate, export and predict as the same
run on local files does."""

import os
import uuid

import numpy as np
import pytest
import tensorflow as tf

from rmd_tf.data.validate_manifest import check_file
from rmd_tf.evaluation.main import model_fingerprint
from rmd_tf.image_io import read_rgb
from rmd_tf.paths import as_path
from rmd_tf.predict import load_predictor
from rmd_tf.run_dir import RunDir
from rmd_tf.synthetic.dataset import write_stereo_dataset
from rmd_tf.train.trainer import Trainer
from training_helpers import HEIGHT, WIDTH, tiny_config


def upload(local, url):
    """Copies the folder `local` to the URL `url`, file by file."""
    for folder, _, names in os.walk(local):
        inside = os.path.relpath(folder, local)
        target = url if inside == "." else url + "/" + inside.replace(os.sep, "/")
        tf.io.gfile.makedirs(target)
        for name in names:
            tf.io.gfile.copy(os.path.join(folder, name), f"{target}/{name}", overwrite=True)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same 2-step run twice: data and run folder on local disk, and both in ram://."""
    local = tmp_path_factory.mktemp("bucket_run")
    manifest = write_stereo_dataset(local / "data", "indoor", [0, 1], HEIGHT, WIDTH)
    bucket = f"ram://rmd-test-{uuid.uuid4().hex[:8]}"
    upload(str(local / "data"), f"{bucket}/data")
    # One save per step: ram:// appends to a file written again (gs:// and local disks replace it),
    # and a periodic save at the last step followed by the final one would write ckpt-2 twice.
    settings = dict(max_steps=2, checkpoint_every_steps=100, bn_recalibration_batches=1)
    on_disk = Trainer(tiny_config(manifest, local / "run", **settings)).run()
    in_bucket = Trainer(tiny_config(f"{bucket}/data/manifest.json", f"{bucket}/run", **settings)).run()
    return {"local": local, "bucket": bucket, "on_disk": on_disk, "in_bucket": in_bucket, "settings": settings}


def test_a_run_on_ram_gives_the_loss_of_the_same_run_on_local_files(runs):
    for name in ("loss", "photometric", "ssim", "smoothness", "geometric"):
        assert runs["in_bucket"][name] == pytest.approx(runs["on_disk"][name], rel=1e-5), name
    assert runs["in_bucket"]["step"] == 2 and runs["in_bucket"]["checkpoint"].startswith(runs["bucket"])


def test_the_run_folder_in_the_bucket_holds_what_a_local_one_holds(runs):
    run = RunDir(f"{runs['bucket']}/run")
    assert run.is_run() and run.latest_checkpoint().endswith("ckpt-2")
    assert run.serving_weights()["step"] == 2
    assert tf.io.gfile.glob(f"{runs['bucket']}/run/train/events.out.tfevents.*")
    # the manifests are stored whole (a path relative to the run folder cannot cross file systems)
    assert run.read_settings()["manifests"] == [f"{runs['bucket']}/data/manifest.json"]
    local = sorted(str(p.relative_to(runs["local"] / "run")) for p in (runs["local"] / "run").rglob("*")
                   if p.is_file() and "events.out" not in p.name and "weights-" not in p.name)
    remote = sorted(str(p)[len(runs["bucket"]) + 5:] for p in as_path(f"{runs['bucket']}/run").rglob("*")
                    if "events.out" not in p.name and "weights-" not in p.name)
    assert remote == local


def test_the_validator_reads_a_manifest_in_the_bucket(runs, capsys):
    assert check_file(f"{runs['bucket']}/data/manifest.json", check_images=True, decode=True) == 0
    tf.io.gfile.remove(f"{runs['bucket']}/data/indoor_1/images/right.png")
    try:
        assert check_file(f"{runs['bucket']}/data/manifest.json", check_images=True) == 1
        assert "indoor_1/images/right.png" in capsys.readouterr().out
    finally:
        tf.io.gfile.copy(str(runs["local"] / "data/indoor_1/images/right.png"),
                         f"{runs['bucket']}/data/indoor_1/images/right.png")


def test_prediction_and_evaluation_read_the_run_in_the_bucket(runs):
    image = read_rgb(runs["local"] / "data/indoor_0/images/left.png")[None]
    from_bucket = load_predictor(f"{runs['bucket']}/run")
    from_disk = load_predictor(runs["local"] / "run")
    relative = [module.serve_float(tf.constant(image, tf.float32))["relative_depth"].numpy()
                for module in (from_bucket, from_disk)]
    assert np.all(np.isfinite(relative[0]))
    # the two runs trained on the same data with the same seed: the same network up to float noise
    np.testing.assert_allclose(relative[0], relative[1], atol=1e-3)
    assert len(model_fingerprint(as_path(f"{runs['bucket']}/run"), "")) == 64


@pytest.mark.slow  # a third trainer: 90 s on 2 cores; python -m pytest -m slow tests/train/test_bucket_run.py
def test_a_run_in_the_bucket_resumes(runs):
    settings = {**runs["settings"], "max_steps": 3}
    resumed = Trainer(tiny_config(f"{runs['bucket']}/data/manifest.json", f"{runs['bucket']}/run", **settings))
    result = resumed.run()
    assert resumed.start_step == 2 and result["step"] == 3
