"""Every training setting, written once: nested configs whose fields carry their flag's help.

    TrainConfig
        data        DataConfig: manifests, their weights, views per scene, and the
                    PipelineConfig (size, batch, augmentation, seed)
        loss        LossConfig: one weight per registered term, c, scales, scale transform
        optimizer   OptimizerConfig: Adam and the learning-rate decay
        schedule    ScheduleConfig: how long (epochs, steps, minutes)
        runtime     RuntimeConfig: encoder weights, precision, XLA, tf.distribute
        run         RunConfig: the run folder, checkpoints, summaries, logs, safety stops

Flag names stay flat (`--height`, `--photometric_weight`): `rmd_tf.config_flags` derives one
flag per field, and a run's flags.json holds the same flat names. Defaults are the paper's
("Implementation Details"): Adam, lr 1e-4 decayed as lr (1 - it / max_it)^0.9, 25 epochs,
512x256, batch 12 pairs, λ_ph 0.15, λ_ssim 0.85, λ_gc 0.1, λ_s 0.01 / s, c 5, 40 views per
Mannequin scene, several manifests trained on as their union at natural sizes (MC + KITTI).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from absl import flags, logging

from rmd_tf import config_flags
from rmd_tf.config_flags import setting
from rmd_tf.data.config import PipelineConfig
from rmd_tf.loss_config import LossConfig
from rmd_tf.errors import FormatError, InputError
from rmd_tf.run_dir import RunDir
from rmd_tf.paths import absolute, is_file, is_url, join

PRECISIONS = ("auto", "float32", "mixed_bfloat16", "mixed_float16")
STRATEGIES = ("default", "mirrored", "multi_worker", "tpu")
@dataclasses.dataclass(frozen=True)
class DataConfig:
    """What is trained on, and how pairs are prepared."""

    manifests: list = setting(
        default_factory=list, help="Comma-separated manifest files to train on (see WORKSPACE.md): local paths or "
                                   "bucket URLs (gs://...), with their images beside them."
    )
    manifest_weights: list = setting(
        default_factory=list, item_type=float,
        help="Mixing weight of each manifest, e.g. 1,1 for MC+KITTI balanced: given, the manifests are mixed "
             "by these weights (--manifest_mixing=weights; not with union).",
    )
    manifest_mixing: str = setting(
        "union", "How several manifests are mixed: union (each epoch the union of the manifests' epochs at their "
                 "natural sizes, shuffled together: the paper's MC + KITTI) | weights (each pair from a manifest "
                 "drawn by --manifest_weights, equal when not given). Not given: weights when --manifest_weights "
                 "is, the mixing a resumed run was started with (weights for a flags.json from before the "
                 "union), else union.",
        choices=("weights", "union"),
    )
    views_per_scene: int = setting(
        40, "Pairs drawn per scene and epoch for moving-camera data sets (paper: 40 per MC scene).",
        lower_bound=1,
    )
    views_per_scene_datasets: list = setting(
        default_factory=lambda: ["mannequin", "sfm"],
        help="Manifest data-set names that --views_per_scene applies to.",
    )
    skip_bad_records: bool = setting(
        False, "Skip manifest records that fail validation (reported) instead of refusing to start; an image "
               "found unreadable during training is then dropped with a warning naming it."
    )
    startup_image_checks: int = setting(
        200, "Image files per manifest checked (exist, size, format, whole) before the first step: a sample "
             "spread evenly over the manifest; -1 checks every one. Every record's values are always checked; "
             "an unchecked image that turns out bad stops the run naming it when it is read (or is dropped "
             "with --skip_bad_records). rmd-validate-manifest checks every image.",
        lower_bound=-1,
    )
    pipeline: PipelineConfig = dataclasses.field(default_factory=PipelineConfig)


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """Adam with the paper's polynomial learning-rate decay."""

    learning_rate: float = setting(1e-4, "Initial Adam learning rate (paper: 1e-4).", above=0.0)
    lr_power: float = setting(
        0.9, "Power of the polynomial decay lr (1 - it / max_it)^power (paper: 0.9).", lower_bound=0.0
    )
    adam_beta1: float = setting(0.9, "Adam beta1.", lower_bound=0.0, below=1.0)
    adam_beta2: float = setting(0.999, "Adam beta2.", lower_bound=0.0, below=1.0)
    adam_epsilon: float = setting(1e-7, "Adam epsilon.", above=0.0)


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
    """How long a run trains."""

    epochs: int = setting(25, "Epochs, used when --max_steps is 0 (paper: 25).", lower_bound=1)
    max_steps: int = setting(0, "Training steps; 0 derives them from --epochs and the data size.", lower_bound=0)
    max_minutes: float = setting(
        0.0, "Stop with a checkpoint after this many minutes of stepping in this process (0: no "
             "limit); the learning-rate schedule still runs to --max_steps, and a rerun resumes.",
        lower_bound=0.0,
    )


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """Where and how the network runs."""

    encoder_weights: str = setting(
        "imagenet", "ResNet50 weights: imagenet (needs ~/.keras/models/ or network), none, or a file path.",
        validator=(lambda value: value.lower() in ("", "none", "imagenet") or os.path.isfile(os.path.expanduser(value)),
                   "imagenet, none, or the path of an existing ResNet50 weights file"),
    )
    precision: str = setting(
        "auto", "float32 | mixed_bfloat16 | mixed_float16 | auto (fp16 on GPUs, bf16 on CPUs with AMX/AVX512-BF16).",
        choices=PRECISIONS,
    )
    jit_compile: bool = setting(
        False, "Compile the whole forward/backward pass with XLA (slower on CPUs: XLA's convolutions "
               "are slower than oneDNN's).",
    )
    loss_jit_compile: bool = setting(
        True, "Compile only the loss and its gradient with XLA, the network on the regular "
              "kernels (faster on CPUs; no effect with --jit_compile).",
    )
    shared_loss_parts: bool = setting(
        False, "Trace and compile the loss as two functions that every target and scale shares "
               "(rmd_tf.losses.compiled_loss), not one over all of them: on 2 CPU cores tracing is a third "
               "shorter, the first step comes 6-26% sooner and each later step is 3-4% slower. For short runs "
               "(rmd-demo uses it); leave it off for long training.",
    )
    xla_cache_dir: str = setting(
        "auto", "Folder where XLA keeps the loss's compiled code between runs: a resumed or repeated run "
                "of the same size and precision then skips most of its compilation (the key is the compiled "
                "graph, so changed code is compiled anew; a subfolder per CPU feature set). Off by default: "
                "each reuse logs TensorFlow's error-level notes about the machine type. auto: "
                "$RMD_TF_XLA_CACHE_DIR when set, else none (off); about 10 MB per size and precision.",
    )
    strategy: str = setting(
        "default", "tf.distribute strategy: default | mirrored | multi_worker (one rmd-train per machine, "
                   "TF_CONFIG naming the cluster; docs/training.md) | tpu.", choices=STRATEGIES
    )
    devices: list = setting(
        default_factory=list, help="Devices for --strategy=mirrored (default: all GPUs, else the CPU)."
    )
    logical_cpu_devices: int = setting(
        0, "Split the CPU into this many logical devices (to try distribution on one machine).", lower_bound=0
    )
    tpu: str = setting("", "TPU name or address for --strategy=tpu.")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """The run folder and what is written into it, and when a run gives up."""

    model_dir: str = setting(
        "", "Run folder: checkpoints, flags.json, TensorBoard logs; a local path or a bucket URL (gs://...). "
            "Rerunning the same command resumes."
    )
    checkpoint_every_steps: int = setting(500, "Steps between checkpoints.", lower_bound=1)
    keep_checkpoints: int = setting(
        3, "Training checkpoints kept, the newest (model + Adam state + data position, ~390 MB each for "
           "ResNet50). The weights-only copy in serving/ (~130 MB, the newest checkpoint with recomputed "
           "batch-norm statistics, what rmd-predict, rmd-export and rmd-evaluate load) is kept apart.",
        lower_bound=1,
    )
    summary_every_steps: int = setting(50, "Steps between TensorBoard scalar summaries.", lower_bound=1)
    image_summary_every_steps: int = setting(1000, "Steps between TensorBoard image summaries.", lower_bound=1)
    log_every_seconds: float = setting(10.0, "Seconds between console progress lines.", lower_bound=0.0)
    max_consecutive_nonfinite: int = setting(
        20, "Stop after this many consecutive steps with a non-finite loss or gradient.", lower_bound=1
    )
    bn_recalibration_batches: int = setting(
        50, "At the end of training, recompute batch-norm statistics for the final weights "
            "over this many un-augmented batches (0: keep the moving averages). At most one epoch's "
            "batches are used: more would repeat pairs.",
        lower_bound=0,
    )
    checkpoint_bn_recalibration_batches: int = setting(
        8, "Before every other checkpoint (periodic, on a stop signal or time limit), recompute the "
           "batch-norm statistics over this many un-augmented batches, so that any checkpoint predicts "
           "as its weights allow (0: keep the moving averages there). Costs about a third of a training "
           "step per batch.",
        lower_bound=0,
    )


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A training run's settings; `rmd-train --helpfull` explains each one."""

    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    optimizer: OptimizerConfig = dataclasses.field(default_factory=OptimizerConfig)
    schedule: ScheduleConfig = dataclasses.field(default_factory=ScheduleConfig)
    runtime: RuntimeConfig = dataclasses.field(default_factory=RuntimeConfig)
    run: RunConfig = dataclasses.field(default_factory=RunConfig)


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> None:
    """Defines one flag per TrainConfig setting, with the paper's defaults and their ranges."""
    config_flags.define_flags(TrainConfig, flag_values)


def from_flags(flag_values: flags.FlagValues = flags.FLAGS) -> TrainConfig:
    """The TrainConfig of the parsed flags; --manifest_mixing, when not given, as `implied_mixing`."""
    config = config_flags.from_flags(TrainConfig, flag_values)
    if "manifest_mixing" in flag_values and not flag_values["manifest_mixing"].present:
        config = config_flags.override(config, manifest_mixing=implied_mixing(config))
    return config


def implied_mixing(config: TrainConfig) -> str:
    """The mixing of a command that does not name one: weights when --manifest_weights is given;
    else the one the run in --model_dir was started with, so that rerunning its command resumes it
    as it began (a flags.json without the setting predates the union: weights, its default then);
    else union, the paper's."""
    if config.data.manifest_weights:
        return "weights"
    run = RunDir(config.run.model_dir) if config.run.model_dir else None
    if run is not None and run.flags_file.is_file():
        try:
            saved = run.read_settings()
        except FormatError:
            return config.data.manifest_mixing  # refused with its reason by check_before_start
        mixing = saved.get("manifest_mixing", "weights")
        if mixing in ("weights", "union"):
            return mixing
    return config.data.manifest_mixing


def check_manifests_exist(config: DataConfig) -> None:
    """Refuses a manifest path that names no file (InputError naming it)."""
    for path in config.manifests:
        if not is_file(path):
            raise InputError(f"manifest {path} does not exist")


def check_before_start(config: TrainConfig) -> None:
    """The checks that need no TensorFlow, made before it is imported: the manifests exist, the run
    folder is a folder and a run already there has readable settings (InputError/FormatError)."""
    check_manifests_exist(config.data)
    if config.data.manifest_mixing == "union" and config.data.manifest_weights:
        raise InputError("--manifest_weights mixes the manifests by ratio, --manifest_mixing=union at their "
                         "natural sizes: give one or the other")
    run = RunDir(config.run.model_dir)
    if run.path.exists() and not run.path.is_dir():
        raise InputError(f"--model_dir={run.path} is a file, not a run folder")
    if run.flags_file.exists():
        read_run_config(run)


def read_run_config(run: RunDir) -> TrainConfig:
    """The settings a run was started with; settings added since take their defaults.

    The manifests come back as paths that work from the current working directory: a stored
    relative path is taken relative to the run folder (`write_run_config`). A flags.json written
    before paths were stored that way holds them relative to the directory its run was started
    in: such a path, found from the current directory but not from the run folder, is used as it
    is, with a warning (`rmd-train --model_dir=...` rewrites it the new way when the run resumes).

    Raises:
        FormatError: naming the file when the folder holds no readable flags.json.
    """
    settings = run.read_settings()
    if isinstance(settings.get("manifests"), list):
        settings["manifests"] = [_from_run_folder(run, str(path)) for path in settings["manifests"]]
    return config_flags.from_flat_dict(TrainConfig, settings)


def write_run_config(run: RunDir, config: TrainConfig) -> None:
    """Writes the run's flags.json: the flat flag names and values `read_run_config` reads.

    The manifests are stored relative to the run folder (WORKSPACE.md: a stored path is relative
    to its file's folder), so the run reads back from any working directory and moves with its
    workspace; absolute paths would break when the workspace moves.
    """
    settings = config_flags.to_flat_dict(config)
    settings["manifests"] = [_to_run_folder(run, path) for path in settings["manifests"]]
    run.write_settings(settings)


def _to_run_folder(run: RunDir, path: str) -> str:
    if is_url(path) or is_url(run.path):  # a bucket: stored whole (a relative path cannot cross schemes)
        return absolute(path)
    return Path(os.path.relpath(os.path.abspath(path), os.path.abspath(run.path))).as_posix()


def _from_run_folder(run: RunDir, path: str) -> str:
    if os.path.isabs(path) or is_url(path):
        return path
    if is_url(run.path):
        return join(run.path, path)
    in_run = os.path.normpath(os.path.join(run.path, path))
    if not os.path.exists(in_run) and os.path.exists(path):
        logging.warning("%s: manifest %s is relative to the working directory (a flags.json written "
                        "before paths were stored relative to the run folder)", run.flags_file, path)
        return path
    return in_run


def resolved_settings(config: TrainConfig) -> dict[str, Any]:
    """The flat settings with the manifests as absolute paths: one manifest, however spelt, compares equal."""
    settings = config_flags.to_flat_dict(config)
    settings["manifests"] = [absolute(path) for path in settings["manifests"]]
    return settings


def differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> dict:
    """Flat name -> (saved, current) for every setting of `current` whose saved value differs."""
    return {key: (saved.get(key), value) for key, value in current.items() if saved.get(key) != value}
