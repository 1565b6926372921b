"""rmd-train's settings: the flags are those of before the nested config, flags.json round trips,
every experiment flag file parses, and the demo's and the preprocessing apps' flags come from
the same fields."""

import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest
from absl import flags

from preprocess.pairs import PairCriteria
from rmd_tf import config_flags
from rmd_tf.config_flags import override, to_flat_dict
from rmd_tf.errors import InputError
from rmd_tf.run_dir import RunDir
from rmd_tf.train.config import (
    TrainConfig, define_flags, differences, from_flags, read_run_config, resolved_settings, write_run_config,
)

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"

# rmd-train's flags before TrainConfig was nested (name: (type, default)), dumped from that code.
RMD_TRAIN_FLAGS = {
    "manifests": ("list", []),
    "manifest_weights": ("list", []),
    "manifest_mixing": ("enum", "union"),  # added with the union of manifests; the paper's default since #30
    "model_dir": ("string", ""),
    "height": ("int", 256),
    "width": ("int", 512),
    "batch_size": ("int", 12),
    "epochs": ("int", 25),
    "max_steps": ("int", 0),
    "max_minutes": ("float", 0.0),
    "learning_rate": ("float", 0.0001),
    "lr_power": ("float", 0.9),
    "adam_beta1": ("float", 0.9),
    "adam_beta2": ("float", 0.999),
    "adam_epsilon": ("float", 1e-07),
    "photometric_weight": ("float", 0.15),
    "ssim_weight": ("float", 0.85),
    "geometric_weight": ("float", 0.1),
    "smoothness_weight": ("float", 0.01),
    "smoothness_c": ("float", 5.0),
    "num_scales": ("int", 4),
    "scale_transform": ("bool", True),
    "multi_view_reduction": ("enum", "min"),  # added with the loss of V views per sample
    "augment": ("bool", True),
    "views_per_scene": ("int", 40),
    "views_per_scene_datasets": ("list", ["mannequin", "sfm"]),
    "views_per_sample": ("int", 2),  # added with V views per sample (2: the paper)
    "encoder_weights": ("string", "imagenet"),
    "precision": ("enum", "auto"),
    "jit_compile": ("bool", False),
    "loss_jit_compile": ("bool", True),
    "shared_loss_parts": ("bool", False),  # added with the start-up work
    "xla_cache_dir": ("string", "auto"),  # added with the start-up work
    "strategy": ("enum", "default"),
    "devices": ("list", []),
    "logical_cpu_devices": ("int", 0),
    "tpu": ("string", ""),
    "seed": ("int", 0),
    "skip_bad_records": ("bool", False),
    "startup_image_checks": ("int", 200),  # added with multi-worker training (#29): a sample, not every image
    "checkpoint_every_steps": ("int", 500),
    "keep_checkpoints": ("int", 3),
    "summary_every_steps": ("int", 50),
    "image_summary_every_steps": ("int", 1000),
    "log_every_seconds": ("float", 10.0),
    "max_consecutive_nonfinite": ("int", 20),
    "bn_recalibration_batches": ("int", 50),
    "checkpoint_bn_recalibration_batches": ("int", 8),
}
FLAG_TYPES = {"comma separated list of strings": "list", "string enum": "enum"}


def train_flags(*argv) -> flags.FlagValues:
    values = flags.FlagValues()
    define_flags(values)
    values(["rmd-train", *argv])
    return values


def test_the_flags_are_those_of_before():
    values = train_flags()
    defined = {name: (FLAG_TYPES.get(flag.flag_type(), flag.flag_type()), flag.default)
               for name, flag in values._flags().items()}
    assert defined == RMD_TRAIN_FLAGS
    assert {flag.name for flag in values.get_flags_for_module("rmd_tf.train.config")} == set(RMD_TRAIN_FLAGS)
    assert values["photometric_weight"].help == "λ_ph, weight of the masked L1 photometric loss (paper: 0.15)."
    assert values["ssim_weight"].help == "λ_ssim, weight of the 1 - SSIM loss (paper: 0.85)."
    assert values["geometric_weight"].help == "λ_gc, weight of the geometric consistency loss (paper: 0.1)."
    assert values["smoothness_weight"].help == "λ_s at full resolution; scale s uses λ_s / s (paper: 0.01)."
    assert values["precision"].help == ("<auto|float32|mixed_bfloat16|mixed_float16>: float32 | mixed_bfloat16 | "
                                        "mixed_float16 | auto (fp16 on GPUs, bf16 on CPUs with AMX/AVX512-BF16).")
    assert from_flags(values) == TrainConfig()


def test_flags_reach_their_nested_settings():
    config = from_flags(train_flags("--height=128", "--batch_size=3", "--manifest_weights=1,2",
                                    "--smoothness_weight=0.02", "--noscale_transform", "--lr_power=1",
                                    "--strategy=mirrored", "--max_minutes=5", "--keep_checkpoints=7"))
    assert config.data.pipeline.height == 128 and config.data.pipeline.batch_size == 3
    assert config.data.manifest_weights == [1.0, 2.0]
    assert config.loss.weights["smoothness"] == 0.02 and config.loss.weights["photometric"] == 0.15
    assert config.loss.scale_transform is False and config.optimizer.lr_power == 1.0
    assert config.runtime.strategy == "mirrored" and config.schedule.max_minutes == 5.0
    assert config.run.keep_checkpoints == 7


def test_bad_values_fail_when_the_config_is_built():
    with pytest.raises(InputError, match="height must be a positive multiple of 32"):
        override(TrainConfig(), height=100)
    with pytest.raises(flags.IllegalFlagValueError):
        train_flags("--precision=float8")


@pytest.mark.parametrize("flag", [
    "--learning_rate=0", "--learning_rate=-1e-4", "--num_scales=0", "--num_scales=5", "--batch_size=0",
    "--height=100", "--width=0", "--height=-32", "--epochs=0", "--max_steps=-1", "--max_minutes=-1",
    "--keep_checkpoints=0", "--checkpoint_every_steps=0", "--summary_every_steps=0",
    "--image_summary_every_steps=0", "--photometric_weight=-0.1", "--ssim_weight=-1",
    "--geometric_weight=-0.1", "--smoothness_weight=-0.01", "--views_per_scene=0", "--lr_power=-0.9",
    "--adam_beta1=1", "--adam_beta2=-0.1", "--adam_epsilon=0", "--max_consecutive_nonfinite=0",
    "--bn_recalibration_batches=-1", "--log_every_seconds=-1",
])
def test_nonsense_is_refused_when_the_flags_are_parsed(flag):
    name = flag.split("=")[0]
    with pytest.raises(flags.IllegalFlagValueError, match=f"flag {name}="):
        train_flags(flag)


def test_the_edges_of_the_ranges_are_accepted():
    config = from_flags(train_flags("--learning_rate=1e-9", "--num_scales=1", "--batch_size=1", "--height=32",
                                    "--width=32", "--epochs=1", "--max_steps=0", "--keep_checkpoints=1",
                                    "--ssim_weight=0", "--adam_beta1=0", "--lr_power=0", "--views_per_scene=1"))
    assert config.loss.num_scales == 1 and config.data.pipeline.height == 32
    assert from_flags(train_flags("--num_scales=4")).loss.num_scales == 4


def test_the_cli_refuses_a_bad_flag_with_one_line_exit_2_and_writes_nothing(tmp_path):
    run = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "rmd_tf.train.main", "--manifests=m.json", f"--model_dir={run}",
                             "--learning_rate=-1"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr[-3000:]
    assert "error: flag --learning_rate=-1.0: must be > 0\n" in result.stderr
    assert "Traceback" not in result.stderr and not run.exists()


def test_flags_json_keeps_its_flat_format_and_old_runs_load(tmp_path):
    config = override(TrainConfig(), height=96, learning_rate=5e-4, manifests=["a.json"], ssim_weight=0.5)
    flat = to_flat_dict(config)
    assert set(flat) == set(RMD_TRAIN_FLAGS)
    assert flat["height"] == 96 and flat["ssim_weight"] == 0.5 and flat["manifests"] == ["a.json"]
    # A run written before: flat names, a setting retired since, one added since (its default).
    saved = {**flat, "retired_setting": 1}
    del saved["keep_checkpoints"]
    RunDir(tmp_path).write_settings(saved)
    assert read_run_config(RunDir(tmp_path)) == override(config, manifests=[str(tmp_path / "a.json")])


def manifest_file(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("{}", encoding="utf-8")
    return path


def test_manifests_are_stored_relative_to_the_run_and_read_from_any_directory(tmp_path, monkeypatch):
    manifest_file(tmp_path / "ws" / "manifests" / "kitti" / "manifest.json")
    monkeypatch.chdir(tmp_path / "ws")
    run = RunDir("runs/kitti")
    config = override(TrainConfig(), manifests=["manifests/kitti/manifest.json"], model_dir="runs/kitti")
    write_run_config(run, config)
    stored = json.loads(run.flags_file.read_text(encoding="utf-8"))["manifests"]
    assert stored == ["../../manifests/kitti/manifest.json"]

    monkeypatch.chdir(tmp_path)  # another working directory, the run named from there
    elsewhere = read_run_config(RunDir("ws/runs/kitti"))
    assert [Path(m).resolve() for m in elsewhere.data.manifests] == [
        (tmp_path / "ws" / "manifests" / "kitti" / "manifest.json").resolve()]
    # The same manifest spelt another way is no changed setting; another manifest is.
    spelt_otherwise = override(config, manifests=[str(tmp_path / "ws" / "manifests" / "kitti" / "manifest.json")])
    assert differences(resolved_settings(elsewhere), resolved_settings(spelt_otherwise)) == {}
    other = override(config, manifests=["ws/manifests/mc/manifest.json"])
    assert set(differences(resolved_settings(elsewhere), resolved_settings(other))) == {"manifests"}


def test_an_old_flags_json_with_paths_relative_to_its_working_directory_still_reads(tmp_path, monkeypatch, caplog):
    manifest_file(tmp_path / "manifests" / "kitti" / "manifest.json")
    monkeypatch.chdir(tmp_path)
    run = RunDir("runs/kitti")
    run.write_settings({**to_flat_dict(TrainConfig()), "manifests": ["manifests/kitti/manifest.json"]})
    with caplog.at_level(logging.WARNING):
        assert read_run_config(run).data.manifests == ["manifests/kitti/manifest.json"]
    assert "relative to the working directory" in caplog.text
    write_run_config(run, read_run_config(run))  # a resumed run rewrites it the new way
    assert json.loads(run.flags_file.read_text(encoding="utf-8"))["manifests"] == [
        "../../manifests/kitti/manifest.json"]


def test_differences_name_each_changed_setting():
    saved = to_flat_dict(TrainConfig())
    current = to_flat_dict(override(TrainConfig(), learning_rate=5e-4, geometric_weight=0.2))
    assert differences(saved, current) == {"learning_rate": (1e-4, 5e-4), "geometric_weight": (0.1, 0.2)}
    assert differences(current, current) == {}


@pytest.mark.parametrize("path", sorted(EXPERIMENTS.glob("*.flags")), ids=lambda path: path.name)
def test_every_experiment_flag_file_builds_a_config(path):
    config = from_flags(train_flags(f"--flagfile={path}"))
    text = path.read_text(encoding="utf-8")
    assert config.loss.scale_transform is ("--noscale_transform" not in text)
    assert config.run.model_dir == f"workspace/runs/{path.stem}"
    assert config.data.manifests and all(m.endswith("manifest.json") for m in config.data.manifests)
    height = next(line for line in text.splitlines() if line.startswith("--height="))
    assert config.data.pipeline.height == int(height.split("=")[1])
    if "--manifest_weights=1,1" in text:
        assert config.data.manifest_weights == [1.0, 1.0]
    if len(config.data.manifests) > 1 and not path.stem.startswith("cpu_"):
        # The paper's MC + KITTI: one set at the natural sizes ("their sizes are comparable").
        assert config.data.manifest_mixing == "union" and not config.data.manifest_weights


def test_the_demo_trains_with_overrides_of_rmd_trains_settings():
    from rmd_tf.demo.main import DEMO_TRAINING, TRAINING_FLAGS

    assert DEMO_TRAINING == override(TrainConfig(), height=96, width=128, batch_size=4, max_steps=2000,
                                     max_minutes=10.0, learning_rate=1e-3, encoder_weights="none",
                                     checkpoint_every_steps=50, keep_checkpoints=5, summary_every_steps=5,
                                     image_summary_every_steps=200, shared_loss_parts=True)
    values = flags.FlagValues()
    config_flags.define_flags(DEMO_TRAINING, values, only=TRAINING_FLAGS)
    values(["rmd-demo", "--width=160"])
    assert values["height"].default == 96 and values["height"].help == train_flags()["height"].help
    demo = config_flags.from_flags(DEMO_TRAINING, values, only=TRAINING_FLAGS)
    assert demo == override(DEMO_TRAINING, width=160)


def test_pair_criteria_flags_come_from_its_fields():
    values = flags.FlagValues()
    config_flags.define_flags(PairCriteria, values)
    config_flags.define_flags(PairCriteria, values, skip_defined=True)  # a second app in one process
    values(["rmd-sfm", "--max_rotation_deg=10"])
    assert config_flags.from_flags(PairCriteria, values) == PairCriteria(max_rotation_deg=10.0)
    assert values["min_covisibility"].help == "Smallest fraction of shared sparse points of a training pair."


def test_weights_and_the_union_are_refused_together_before_anything_starts(tmp_path):
    from rmd_tf.errors import InputError
    from rmd_tf.train.config import check_before_start

    manifest = tmp_path / "manifest.json"
    manifest.write_text("{}")
    config = override(TrainConfig(), manifests=[str(manifest)] * 2, manifest_weights=[1.0, 1.0],
                      manifest_mixing="union", model_dir=str(tmp_path / "run"))
    with pytest.raises(InputError, match="--manifest_weights mixes the manifests by ratio"):
        check_before_start(config)
    check_before_start(override(config, manifest_weights=[]))
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------ how several manifests are mixed (#30)
def test_several_manifests_without_a_mixing_train_on_their_union_and_weights_select_weights():
    two = "--manifests=mc/manifest.json,kitti/manifest.json"
    assert from_flags(train_flags(two)).data.manifest_mixing == "union"  # the paper's MC + KITTI
    weighted = from_flags(train_flags(two, "--manifest_weights=1,1"))
    assert weighted.data.manifest_mixing == "weights" and weighted.data.manifest_weights == [1.0, 1.0]
    assert from_flags(train_flags(two, "--manifest_mixing=weights")).data.manifest_mixing == "weights"
    assert TrainConfig().data.manifest_mixing == "union"


@pytest.mark.parametrize("saved, resumed", [(None, "weights"), ("weights", "weights"), ("union", "union")])
def test_a_resumed_run_keeps_the_mixing_it_was_started_with(tmp_path, saved, resumed):
    """A flags.json without manifest_mixing predates the union (weights, the default then); one
    written since holds what the run used. Rerunning the command without the flag keeps it."""
    settings = to_flat_dict(TrainConfig())
    settings["manifest_mixing"] = saved
    if saved is None:
        del settings["manifest_mixing"]
    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    run.write_settings(settings)
    command = ("--manifests=mc/manifest.json,kitti/manifest.json", f"--model_dir={run.path}")
    assert from_flags(train_flags(*command)).data.manifest_mixing == resumed
    other = "union" if resumed == "weights" else "weights"
    assert from_flags(train_flags(*command, f"--manifest_mixing={other}")).data.manifest_mixing == other


def test_the_flag_files_mix_as_before():
    """cpu_synthetic_*: weighted 1:1 (their --manifest_weights); mc_kitti_*: the union (named)."""
    for path in sorted(EXPERIMENTS.glob("*.flags")):
        data = from_flags(train_flags(f"--flagfile={path}")).data
        if "--manifest_weights=" in path.read_text(encoding="utf-8"):
            assert data.manifest_mixing == "weights", path.name
        elif len(data.manifests) > 1:
            assert data.manifest_mixing == "union", path.name
