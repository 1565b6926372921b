"""--precision=auto picks by the devices TensorFlow reports (a GPU list replaced here: no GPU runs
TensorFlow on this machine), and --strategy=tpu without a TPU is refused as bad input."""

import subprocess
import sys

import keras
import pytest
import tensorflow as tf
from training_helpers import small_depthnet, tiny_config

from rmd_tf.errors import InputError
from rmd_tf.synthetic import write_stereo_dataset
from rmd_tf.train import components
from rmd_tf.train.config import RuntimeConfig
from rmd_tf.train.trainer import Trainer

A_GPU = tf.config.PhysicalDevice(name="/physical_device:GPU:0", device_type="GPU")


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    return write_stereo_dataset(tmp_path_factory.mktemp("data"), "indoor", [0, 1], 64, 64)


def reported_devices(monkeypatch, gpus: list) -> None:
    """Makes TensorFlow report `gpus` as the machine's GPUs (and its CPUs as they are)."""
    listed = tf.config.list_physical_devices

    def list_physical_devices(device_type=None):
        return list(gpus) if device_type == "GPU" else listed(device_type)

    monkeypatch.setattr(tf.config, "list_physical_devices", list_physical_devices)


@pytest.mark.parametrize("bfloat16_cpu", [True, False], ids=["AVX512-BF16 CPU", "other CPU"])
def test_auto_is_mixed_float16_on_a_gpu_machine_and_as_before_on_a_cpu(monkeypatch, bfloat16_cpu):
    monkeypatch.setattr(components, "cpu_has_bfloat16", lambda: bfloat16_cpu)
    reported_devices(monkeypatch, [A_GPU])
    assert components.choose_precision("auto") == "mixed_float16"
    reported_devices(monkeypatch, [])
    assert components.choose_precision("auto") == ("mixed_bfloat16" if bfloat16_cpu else "float32")
    for named in ("float32", "mixed_bfloat16", "mixed_float16"):  # a named precision is kept, GPU or not
        assert components.choose_precision(named) == named


def test_this_machines_own_choice_follows_its_cpu():
    if tf.config.list_physical_devices("GPU"):
        pytest.skip("this machine has a GPU")
    expected = "mixed_bfloat16" if components.cpu_has_bfloat16() else "float32"
    assert components.choose_precision("auto") == expected


def test_a_trainer_on_a_gpu_machine_trains_in_mixed_float16_with_loss_scaling(manifest, monkeypatch, tmp_path):
    """What the trainer builds before its first step, on a machine that reports a GPU (the small
    network of training_helpers in place of ResNet50, which takes 10 s to build)."""
    reported_devices(monkeypatch, [A_GPU])
    built = []

    def build_model(config, strategy):
        built.append(small_depthnet())
        return built[-1]

    monkeypatch.setattr(components, "build_model", build_model)
    trainer = Trainer(tiny_config(manifest, tmp_path / "run", height=64, width=64, precision="auto"))
    try:
        trainer._build()
        assert trainer.precision == "mixed_float16"
        assert keras.mixed_precision.global_policy().name == "mixed_float16"
        assert isinstance(trainer.optimizer, keras.optimizers.LossScaleOptimizer)
        assert trainer.model is built[0] and trainer.model.layers[1].compute_dtype == "float16"
    finally:
        keras.mixed_precision.set_global_policy("float32")


def test_strategy_tpu_without_a_tpu_is_bad_input():
    with pytest.raises(InputError, match=r"--strategy=tpu: no TPU to connect to with --tpu=''"):
        components.make_strategy(RuntimeConfig(strategy="tpu"))


def test_rmd_train_with_strategy_tpu_and_no_tpu_prints_one_error_line(manifest, tmp_path):
    finished = subprocess.run(
        [sys.executable, "-m", "rmd_tf.train.main", f"--manifests={manifest}", f"--model_dir={tmp_path / 'run'}",
         "--strategy=tpu", "--encoder_weights=none", "--height=64", "--width=64", "--max_steps=1"],
        capture_output=True, text=True, timeout=300)
    assert finished.returncode == 2, finished.stderr[-2000:]
    errors = [line for line in finished.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and errors[0].startswith("error: --strategy=tpu: no TPU to connect to"), errors
    assert "Traceback" not in finished.stderr
    assert not (tmp_path / "run").exists()  # a refused run leaves no folder
