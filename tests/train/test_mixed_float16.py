"""mixed_float16 training on a CPU: loss scaling, skipped overflows, the loss scale in checkpoints
and resume, batch-norm statistics and the export of an fp16-trained run.

No GPU here runs TensorFlow; these tests run the GPU's precision on the CPU (TensorFlow computes
float16 there too, slowly). The default tests use the small network of `training_helpers` (the
step, the trainer and its checkpoints are what they check); the slow ones train the full
Relative DepthNet at 64x128 and export it with `rmd-export`.

The fp16 tolerance. Under mixed_float16 every activation and every back-propagated gradient is
rounded to float16 (unit round-off u = 2^-11 ≈ 4.9e-4); the variables, the float32 depth heads,
the loss and the update stay float32. A kernel's gradient sums 10^4-10^5 products over pixels
with much cancellation, so its rounding error relative to its norm is u times that cancellation,
and grows with each float16 layer the gradient passes back through: measured at most 0.15% for
the float32 heads and 0.1-4.7% for the float16 layers of the small network (its first step at
64x128, the batch of test_train_step). `GRADIENT_TOLERANCE` = 10% per variable (relative L2
distance to the float32 gradient) is twice the worst measured. Without loss scaling the
per-pixel gradients reaching the first layers fall below float16's smallest normal number
(6.1e-5), lose their precision or vanish, and those layers' gradients are 9-60% off (measured), so
the check fails when the scaling is removed.
"""

import contextlib
import subprocess
import sys
from pathlib import Path

import keras
import numpy as np
import pytest
import tensorflow as tf
from test_train_step import make_batch
from training_helpers import evaluate, manifest_batch, small_depthnet, stop_after, tiny_config

from rmd_tf.config_flags import override
from rmd_tf.export.deploy import MODEL_FILES, FixedSizeDepth
from rmd_tf.model import build_relative_depthnet
from rmd_tf.synthetic import write_stereo_dataset
from rmd_tf.train import components
from rmd_tf.train.batch_norm import recalibrate_batch_norm
from rmd_tf.train.config import OptimizerConfig
from rmd_tf.train.restore import load_trained_model
from rmd_tf.train.step import TrainStep
from rmd_tf.train.trainer import Trainer

GRADIENT_TOLERANCE = 0.10  # per variable, relative L2 (module docstring)
INITIAL_SCALE = 2.0**15  # keras.optimizers.LossScaleOptimizer's initial loss scale
# Too high for the small network on the trainer's data (measured: its scaled gradients overflow
# above 2^22 on the first batch, above 2^19 after an update; 5 of the first 9 steps skipped), so a
# run starting there skips a few steps before the scale fits. The initial 2^15 does not overflow.
OVERFLOWING_SCALE = 2.0**24
SCALE_KEY = "optimizer/dynamic_scale/.ATTRIBUTES/VARIABLE_VALUE"
COUNTER_KEY = "optimizer/step_counter/.ATTRIBUTES/VARIABLE_VALUE"


@contextlib.contextmanager
def policy(name: str):
    """Keras' global dtype policy within the block (layers take it when they are made)."""
    keras.mixed_precision.set_global_policy(name)
    try:
        yield
    finally:
        keras.mixed_precision.set_global_policy("float32")


def snapshot(variables):
    return [np.array(v.numpy()) for v in variables]


@pytest.fixture(scope="module")
def steps():
    """The small network's step in float32 and in mixed_float16 with loss scaling, the same weights.

    The mixed_float16 step is rmd-train's with the optimizer rmd-train builds: the loss and its
    gradient with respect to the network's outputs compiled by XLA, then the network's backward
    pass from the scaled output gradients. The loss is compiled in its two shared parts, once for
    every step and trainer of this file (the network's outputs are float32 in both precisions, at
    the same shapes): each compilation avoided saves about 20 s on 2 cores.
    """
    with policy("float32"):
        keras.utils.set_random_seed(1)
        reference = TrainStep(small_depthnet(), keras.optimizers.SGD(0.1), shared_loss_parts=True)
    with policy("mixed_float16"):
        model = small_depthnet()
        optimizer = components.build_optimizer(OptimizerConfig(), 10, "mixed_float16", tf.distribute.get_strategy())
        mixed = TrainStep(model, optimizer, loss_jit_compile=True, shared_loss_parts=True)
    model.set_weights(reference.model.get_weights())
    return {"float32": reference, "mixed_float16": mixed}


def test_the_first_steps_unscaled_gradients_are_the_float32_gradients(steps):
    mixed, reference = steps["mixed_float16"], steps["float32"]
    assert isinstance(mixed.optimizer, keras.optimizers.LossScaleOptimizer)
    assert mixed.model.layers[1].compute_dtype == "float16" and mixed.model.outputs[0].dtype == "float32"
    assert mixed.compiled_loss.jit_compile
    batch = make_batch(np.random.default_rng(0))
    _, expected, _, _ = reference._gradients(batch)
    _, scaled, _, _ = mixed._gradients(batch)
    scale = float(mixed.optimizer.dynamic_scale.numpy())
    assert scale == INITIAL_SCALE
    for variable, gradient, want in zip(mixed.model.trainable_variables, scaled, expected):
        assert variable.dtype == "float32"  # the variables stay float32 under mixed precision
        unscaled, want = gradient.numpy() / scale, want.numpy()
        distance = np.linalg.norm(unscaled - want) / np.linalg.norm(want)
        assert distance < GRADIENT_TOLERANCE, (variable.path, distance)


def test_an_overflowing_step_is_skipped_the_scale_halves_and_the_next_step_trains(steps):
    step = steps["mixed_float16"]
    model, optimizer = step.model, step.optimizer
    batch = make_batch(np.random.default_rng(1))
    trainable, statistics = snapshot(model.trainable_variables), snapshot(model.non_trainable_variables)
    iterations = int(optimizer.iterations.numpy())
    optimizer.dynamic_scale.assign(2.0**100)  # every scaled gradient overflows float16
    logs = step(batch)
    assert np.isfinite(float(logs["loss"])) and not bool(logs["finite"])  # a finite loss, skipped
    assert float(optimizer.dynamic_scale.numpy()) == 2.0**99
    assert int(optimizer.iterations.numpy()) == iterations and int(optimizer.step_counter.numpy()) == 0
    for before, variable in zip(trainable, model.trainable_variables):
        np.testing.assert_array_equal(before, variable.numpy())
    for before, variable in zip(statistics, model.non_trainable_variables):  # batch norm's too
        np.testing.assert_array_equal(before, variable.numpy())

    optimizer.dynamic_scale.assign(INITIAL_SCALE)
    assert bool(step(batch)["finite"])
    assert int(optimizer.iterations.numpy()) == iterations + 1 and int(optimizer.step_counter.numpy()) == 1
    assert float(optimizer.dynamic_scale.numpy()) == INITIAL_SCALE
    assert all(not np.array_equal(b, v.numpy()) for b, v in zip(trainable, model.trainable_variables))


# ------------------------------------------------------------ the trainer, small network
@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    return write_stereo_dataset(tmp_path_factory.mktemp("synthetic"), "indoor", [0, 1, 2, 3], 64, 128)


def small_network_trainer(config, monkeypatch, initial_scale: float | None = None) -> Trainer:
    """A Trainer of the small network; a run that does not resume starts at `initial_scale`."""
    def build_model(config, strategy):
        with strategy.scope():
            return small_depthnet()

    monkeypatch.setattr(components, "build_model", build_model)
    trainer = Trainer(config)
    build = trainer._build

    def build_then_set_the_scale():
        build()
        trainer.restored_scale = (float(trainer.optimizer.dynamic_scale.numpy()),
                                  int(trainer.optimizer.step_counter.numpy()))
        if initial_scale is not None and not trainer.resumed_from:
            trainer.optimizer.dynamic_scale.assign(initial_scale)

    trainer._build = build_then_set_the_scale
    return trainer


def fp16_config(manifest, model_dir, **changes):
    """The trainer's settings: 64x128 and the XLA-compiled shared loss, as the `steps` fixture's."""
    return tiny_config(manifest, model_dir, height=64, width=128, precision="mixed_float16", loss_jit_compile=True,
                       checkpoint_every_steps=100, image_summary_every_steps=100, max_consecutive_nonfinite=40,
                       **changes)


@pytest.fixture(scope="module")
def straight(manifest, tmp_path_factory):
    """An uninterrupted run of 4 steps that starts with a loss scale too high."""
    monkeypatch = pytest.MonkeyPatch()
    try:
        trainer = small_network_trainer(fp16_config(manifest, tmp_path_factory.mktemp("run") / "run", max_steps=4),
                                        monkeypatch, OVERFLOWING_SCALE)
        with policy("float32"):  # the trainer sets mixed_float16; the next test file gets float32 back
            result = trainer.run()
    finally:
        monkeypatch.undo()
    return trainer, result


def test_overflowing_steps_are_skipped_counted_and_the_scale_is_checkpointed(straight):
    trainer, result = straight
    skipped = result["nonfinite_steps"]
    assert trainer.precision == "mixed_float16" and isinstance(trainer.optimizer, keras.optimizers.LossScaleOptimizer)
    assert skipped >= 1  # the scale started too high
    assert result["step"] == 4 and int(trainer.optimizer.iterations.numpy()) == 4  # the step counts updates
    assert int(trainer.batches_seen.numpy()) == 4 + skipped  # a skipped step used its batch
    scale = OVERFLOWING_SCALE / 2**skipped  # halved once per skipped step
    assert float(trainer.optimizer.dynamic_scale.numpy()) == scale
    saved = tf.train.load_checkpoint(result["checkpoint"])
    assert float(saved.get_tensor(SCALE_KEY)) == scale
    counter = int(saved.get_tensor(COUNTER_KEY))  # updates since the scale last changed
    assert counter == int(trainer.optimizer.step_counter.numpy()) and 1 <= counter <= 4
    assert int(saved.get_tensor("nonfinite_steps/.ATTRIBUTES/VARIABLE_VALUE")) == skipped


@pytest.mark.slow  # about a minute on 2 cores (two more trainers); docs/structure.md's Tests section lists it
def test_a_resumed_fp16_run_continues_with_the_loss_scale_and_ends_as_the_uninterrupted_one(
        straight, manifest, tmp_path, monkeypatch):
    config = fp16_config(manifest, tmp_path / "run", max_steps=4)
    stopped = stop_after(small_network_trainer(config, monkeypatch, OVERFLOWING_SCALE), 2)
    with policy("float32"):
        assert stopped.run()["step"] == 2
        saved = tf.train.load_checkpoint(str(tmp_path / "run" / "checkpoints" / "ckpt-2"))
        resumed = small_network_trainer(config, monkeypatch, OVERFLOWING_SCALE)
        result = resumed.run()
    assert resumed.resumed_from.endswith("ckpt-2")
    assert resumed.restored_scale == (float(saved.get_tensor(SCALE_KEY)), int(saved.get_tensor(COUNTER_KEY)))
    assert resumed.restored_scale[0] < OVERFLOWING_SCALE  # what the stopped run had lowered it to
    trainer, expected = straight
    assert (result["step"], result["nonfinite_steps"]) == (expected["step"], expected["nonfinite_steps"])
    assert float(resumed.optimizer.dynamic_scale.numpy()) == float(trainer.optimizer.dynamic_scale.numpy())
    for a, b in zip(resumed.model.weights, trainer.model.weights):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-4, atol=1e-6, err_msg=a.path)


def test_the_checkpoints_statistics_of_an_fp16_run_are_those_of_its_weights(straight, manifest):
    """The trainer recomputed them in float16 (bn_recalibration_batches=2); float32 over the same
    un-augmented batches gives the same statistics, within float16's round-off, and the same score."""
    trainer, result = straight
    model = small_depthnet()  # float32
    tf.train.Checkpoint(model=model).restore(result["checkpoint"]).expect_partial().assert_existing_objects_matched()
    scored = evaluate(model, manifest)["abs_rel"]
    saved = snapshot(model.non_trainable_variables)
    batches = components.build_dataset(override(trainer.config.data, augment=False), 0)
    assert recalibrate_batch_norm(model, tf.distribute.get_strategy(), iter(batches), count=2) == 2
    for before, variable in zip(saved, model.non_trainable_variables):
        np.testing.assert_allclose(before, variable.numpy(), rtol=1e-2, atol=1e-3, err_msg=variable.path)
    assert scored == pytest.approx(evaluate(model, manifest)["abs_rel"], rel=0.02)


# ------------------------------------------------------ the full network, trained and exported
# Max relative difference of the exports' relative depth exp(D_rel) from the fp16 model's, on the
# held-out images at the trained size, which is |ΔD_rel|: the fp16 network's own rounding in its
# ~60 float16 convolutions against the float32 network of the same weights. Measured 5.2e-4 (TFLite and
# ONNX, after 3 steps), about float16's unit round-off; the tolerance is ten times that.
EXPORT_TOLERANCE = 5e-3
# The float32 exports against the float32 network they were made from (test_deploy_exports: ~3e-7).
FLOAT32_TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def network_runs(tmp_path_factory):
    """Relative DepthNet trained in mixed_float16 at 64x128 for 3 steps of 2 pairs: straight, and
    stopped after 2 (a checkpoint with statistics recomputed in float16), then resumed.
    About 5 minutes on 2 cores: a float16 step takes ~11 s on this CPU, its first ~60 s."""
    root = tmp_path_factory.mktemp("network")
    manifest = write_stereo_dataset(root / "data", "indoor", [0, 1, 2, 3], 64, 128)
    held_out = write_stereo_dataset(root / "held_out", "indoor", [40, 41], 64, 128)

    def config(name):
        return tiny_config(manifest, root / name, height=64, width=128, precision="mixed_float16", max_steps=3,
                           loss_jit_compile=True, checkpoint_every_steps=100, image_summary_every_steps=100)

    with policy("float32"):
        straight = Trainer(config("straight"))
        straight.run()
        stop_after(Trainer(config("resumed")), 2).run()
        resumed = Trainer(config("resumed"))
        resumed.run()
    return {"straight": straight, "resumed": resumed, "manifest": manifest, "held_out": held_out}


@pytest.mark.slow
def test_a_resumed_fp16_network_run_ends_with_the_uninterrupted_weights(network_runs):
    straight, resumed = network_runs["straight"], network_runs["resumed"]
    assert resumed.resumed_from.endswith("ckpt-2") and resumed.precision == "mixed_float16"
    saved = tf.train.load_checkpoint(resumed.resumed_from)
    assert float(saved.get_tensor(SCALE_KEY)) == float(straight.optimizer.dynamic_scale.numpy())
    assert int(saved.get_tensor(COUNTER_KEY)) == 2
    assert int(resumed.optimizer.step_counter.numpy()) == int(straight.optimizer.step_counter.numpy()) == 3
    assert int(resumed.nonfinite_steps.numpy()) == int(straight.nonfinite_steps.numpy())
    for a, b in zip(resumed.model.weights, straight.model.weights):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-4, atol=1e-6, err_msg=a.path)


@pytest.mark.slow
def test_the_statistics_of_an_fp16_checkpoint_score_as_its_weights(network_runs):
    """The checkpoint of step 2, its statistics recomputed in float16 before it was written,
    scores on held-out scenes as the same weights with statistics recomputed afresh in float32."""
    from test_checkpoint_statistics import pair_batches

    run = network_runs["resumed"].run_dir.path
    model, _ = load_trained_model(run, str(run / "checkpoints" / "ckpt-2"))
    scored = evaluate(model, network_runs["held_out"])["abs_rel"]
    batches = iter(pair_batches(network_runs["manifest"]))
    assert recalibrate_batch_norm(model, tf.distribute.get_strategy(), batches, count=10) == 2
    assert scored == pytest.approx(evaluate(model, network_runs["held_out"])["abs_rel"], rel=0.02)


@pytest.fixture(scope="module")
def fp16_network(network_runs):
    """The straight run's served weights in the network as it trained: mixed_float16."""
    run = network_runs["straight"].run_dir
    with policy("mixed_float16"):
        model = build_relative_depthnet((64, 128))
    tf.train.Checkpoint(model=model).read(run.serving_weights()["prefix"]).assert_consumed()
    assert model.get_layer("iconv1_conv").compute_dtype == "float16"
    return model


@pytest.mark.slow  # rmd-export three times: about 3 minutes on 2 cores
@pytest.mark.parametrize("model_format", ["saved_model", "tflite", "onnx"])
def test_rmd_export_of_an_fp16_run_is_float32_with_the_fp16_models_depth(model_format, network_runs, fp16_network,
                                                                           tmp_path):
    run = network_runs["straight"].run_dir.path
    folder = tmp_path / "export"
    finished = subprocess.run([sys.executable, "-m", "rmd_tf.export.main", f"--model_dir={run}",
                               f"--output_dir={folder}", f"--format={model_format}"],
                              capture_output=True, text=True, timeout=600)
    assert finished.returncode == 0, finished.stderr[-2000:]
    images = manifest_batch(network_runs["held_out"])["image1"]
    if model_format == "saved_model":
        stored = tf.train.load_checkpoint(str(folder / "variables" / "variables")).get_variable_to_dtype_map()
        assert {dtype for name, dtype in stored.items() if not name.startswith("_CHECKPOINTABLE")} == {tf.float32}
        depth = tf.saved_model.load(str(folder)).signatures["serving_default"](images=images)["relative_depth"]
    else:
        assert not float16_tensors(folder / MODEL_FILES[model_format], model_format)
        depth = FixedSizeDepth(folder).relative_depth(images)
    assert depth.dtype == tf.float32
    depth = depth.numpy()
    float32_network, _ = load_trained_model(run)
    assert max_relative_difference(depth, np.exp(float32_network(images, training=False)[0])) < FLOAT32_TOLERANCE
    fp16_depth = np.exp(fp16_network(images, training=False)[0].numpy())
    difference = max_relative_difference(depth, fp16_depth)
    print(f"{model_format}: max relative difference from the fp16 model's depth {difference:.3g}")
    assert difference < EXPORT_TOLERANCE


def float16_tensors(path: Path, model_format: str) -> list[str]:
    """The names of the float16 tensors of a TFLite or ONNX file."""
    if model_format == "tflite":
        from ai_edge_litert.interpreter import Interpreter

        details = Interpreter(model_path=str(path)).get_tensor_details()
        return [detail["name"] for detail in details if detail["dtype"] == np.float16]
    import onnx

    graph = onnx.load(str(path)).graph
    return [tensor.name for tensor in graph.initializer if tensor.data_type == onnx.TensorProto.FLOAT16]


def max_relative_difference(depth, reference) -> float:
    return float(np.max(np.abs(np.asarray(depth) - reference) / reference))
