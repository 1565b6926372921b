"""Every checkpoint predicts as its weights allow, and the progress line's rate leaves out the first step.

Batch norm's moving averages (momentum 0.99) lag the weights early in a run, so the trainer
recomputes the statistics before each checkpoint (`Trainer.save`). The test takes the
checkpoint of step 2 of a run at lr 1e-3 from a random encoder, where the moving averages are
furthest off, and scores it on held-out scenes against the same weights with statistics
recomputed afresh over every training pair, both as the loss's evaluation sees it and as a
learning curve (`rmd_tf.evaluation.curve`, what `rmd-evaluate --checkpoint=` does) scores it.
"""

import json

import pytest
import tensorflow as tf

from rmd_tf.demo.workspace import DataSize, write_test_scenes
from rmd_tf.evaluation import curve
from rmd_tf.evaluation.benchmarks.folder import Folder
from rmd_tf.export.saved_model import DepthExport
from rmd_tf.model.depth_net import batch_norm_layers
from rmd_tf.run_dir import RunDir
from rmd_tf.synthetic import write_stereo_dataset
from rmd_tf.train.batch_norm import distinct_batches, recalibrate_batch_norm
from rmd_tf.train import restore
from rmd_tf.train.restore import load_trained_model
from rmd_tf.train.trainer import StepRate, Trainer
from training_helpers import HEIGHT, WIDTH, evaluate, manifest_batch, tiny_config


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("statistics")
    train = write_stereo_dataset(root / "train", "indoor", [0, 1, 2, 3], HEIGHT, WIDTH)
    held_out = write_stereo_dataset(root / "held_out", "indoor", [40, 41], HEIGHT, WIDTH)
    return train, held_out


def pair_batches(manifest, size=2):
    """The manifest's pairs, un-augmented, in batches of `size` (the run's batch size)."""
    whole = manifest_batch(manifest)
    count = int(whole["image1"].shape[0])
    return [{key: value[start:start + size] for key, value in whole.items()} for start in range(0, count, size)]


def test_an_early_checkpoint_scores_as_its_weights_with_fresh_statistics(data, tmp_path, monkeypatch):
    train, held_out = data
    run = tmp_path / "run"
    # weights mixing: one manifest's stream in its own order, so that the trainer's first batches
    # group the pairs as `pair_batches` does (the union reshuffles them; batch-norm statistics
    # averaged over other groupings differ by a few percent at this size)
    config = tiny_config(train, run, max_steps=3, checkpoint_every_steps=2, learning_rate=1e-3,
                         checkpoint_bn_recalibration_batches=8, bn_recalibration_batches=50, manifest_mixing="weights")
    Trainer(config).run()
    # 4 pairs in batches of 2: 2 distinct batches, however many were asked for.
    listed = json.loads((run / "checkpoints" / "bn_statistics.json").read_text())
    assert listed == {"ckpt-2": {"step": 2, "batches": 2}, "ckpt-3": {"step": 3, "batches": 2}}

    early = str(run / "checkpoints" / "ckpt-2")
    warnings = []
    monkeypatch.setattr(restore.logging, "warning", lambda message, *args: warnings.append(message % args))
    scenes = {"indoor": Folder(write_test_scenes(tmp_path, DataSize(test_scenes=2, height=HEIGHT, width=WIDTH),
                                                 seed=40)["indoor"])}
    rows = curve.evaluate_checkpoints(run, scenes, "run", tmp_path / "curve.csv")
    assert [(r["step"], r["benchmark"]) for r in rows] == [(2, "indoor"), (3, "indoor")]
    model, _ = load_trained_model(run, early)  # one model, its statistics changed in place below
    assert warnings == []  # listed in bn_statistics.json
    scored = evaluate(model, held_out)["abs_rel"]
    assert recalibrate_batch_norm(model, tf.distribute.get_strategy(), iter(pair_batches(train)), count=10) == 2
    expected = evaluate(model, held_out)["abs_rel"]
    assert scored == pytest.approx(expected, rel=0.02)
    fresh = curve.score_rows("fresh", 2, scenes, DepthExport(model, HEIGHT, WIDTH))[0]["abs_rel"]
    assert rows[0]["abs_rel"] == pytest.approx(fresh, rel=0.02)  # the curve's point at step 2
    monkeypatch.setattr(curve, "score_rows", lambda *args: pytest.fail("evaluated again"))
    assert curve.evaluate_checkpoints(run, scenes, "run", tmp_path / "curve.csv") == rows  # a rerun: nothing new

    # What the moving averages hold after 2 steps at momentum 0.99: 0.98 of the initial (0, 1),
    # 0.02 of batch statistics (here: the recomputed ones).
    for layer in batch_norm_layers(model):
        layer.moving_mean.assign(0.0199 * layer.moving_mean.numpy())
        layer.moving_variance.assign(0.9801 + 0.0199 * layer.moving_variance.numpy())
    assert abs(evaluate(model, held_out)["abs_rel"] - expected) > 0.1 * expected  # the check above can fail

    (run / "checkpoints" / "bn_statistics.json").unlink()
    assert restore.warn_if_statistics_are_stale(RunDir(run), early)
    load_trained_model(run, early)
    assert len(warnings) == 2 and warnings[0] == warnings[1]
    assert "batch-norm statistics are the training's moving averages" in warnings[0]


def test_distinct_batches_cap_the_statistics_at_one_epoch():
    assert distinct_batches(4, 2) == 2 and distinct_batches(5, 2) == 3 and distinct_batches(1, 12) == 1
    assert distinct_batches(23_488, 12) == 1958


def test_the_eta_at_step_10_leaves_the_first_steps_tracing_out(tmp_path):
    """A fake clock: the first step takes 60 s (tracing), every later one 1 s, 100 steps in all."""
    trainer = Trainer(tiny_config(tmp_path / "manifest.json", tmp_path / "run", max_steps=100))
    trainer.max_steps = 100
    rate, clock = StepRate(), 60.0
    assert rate.update(1, clock) is None  # no rate from the first step alone
    for step in range(2, 11):
        clock += 1.0
        steps_per_second = rate.update(step, clock)
    eta = trainer._remaining_seconds(10, steps_per_second, clock)  # noqa: SLF001
    assert eta == pytest.approx(90.0, rel=0.3)  # 90 steps of 1 s remain
    averaged_in = 10 / clock  # the old rate, the first step included: an ETA of about 620 s
    assert trainer._remaining_seconds(10, averaged_in, clock) > 1.3 * 90.0  # noqa: SLF001
