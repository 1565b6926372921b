"""Every training setting in one dataclass, and its absl flags (defined once, here).

Defaults are the paper's ("Implementation Details"): Adam, lr 1e-4 decayed as
lr (1 - it / max_it)^0.9, 25 epochs, 512x256, batch 12 pairs, λ_ph 0.15,
λ_ssim 0.85, λ_gc 0.1, λ_s 0.01 / s, c 5, 40 views per Mannequin scene.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from absl import flags

from rmd_tf.losses import LossConfig

PRECISIONS = ("auto", "float32", "mixed_bfloat16", "mixed_float16")
STRATEGIES = ("default", "mirrored", "multi_worker", "tpu")


@dataclasses.dataclass
class TrainConfig:
    """A training run's settings; `rmd-train --helpfull` explains each one."""

    manifests: list = dataclasses.field(default_factory=list)
    manifest_weights: list = dataclasses.field(default_factory=list)
    model_dir: str = ""
    height: int = 256
    width: int = 512
    batch_size: int = 12
    epochs: int = 25
    max_steps: int = 0
    max_minutes: float = 0.0
    learning_rate: float = 1e-4
    lr_power: float = 0.9
    adam_beta1: float = 0.9
    adam_beta2: float = 0.999
    adam_epsilon: float = 1e-7
    photometric_weight: float = 0.15
    ssim_weight: float = 0.85
    geometric_weight: float = 0.1
    smoothness_weight: float = 0.01
    smoothness_c: float = 5.0
    num_scales: int = 4
    scale_transform: bool = True
    augment: bool = True
    views_per_scene: int = 40
    views_per_scene_datasets: list = dataclasses.field(default_factory=lambda: ["mannequin", "sfm"])
    encoder_weights: str = "imagenet"
    precision: str = "auto"
    jit_compile: bool = False
    loss_jit_compile: bool = True
    strategy: str = "default"
    devices: list = dataclasses.field(default_factory=list)
    logical_cpu_devices: int = 0
    tpu: str = ""
    seed: int = 0
    skip_bad_records: bool = False
    checkpoint_every_steps: int = 500
    keep_checkpoints: int = 3
    summary_every_steps: int = 50
    image_summary_every_steps: int = 1000
    log_every_seconds: float = 10.0
    max_consecutive_nonfinite: int = 20
    bn_recalibration_batches: int = 50

    def loss_config(self) -> LossConfig:
        return LossConfig(
            photometric_weight=self.photometric_weight,
            ssim_weight=self.ssim_weight,
            geometric_weight=self.geometric_weight,
            smoothness_weight=self.smoothness_weight,
            smoothness_c=self.smoothness_c,
            num_scales=self.num_scales,
            scale_transform=self.scale_transform,
        )

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True)

    @classmethod
    def from_json_file(cls, path: str | Path) -> TrainConfig:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{key: value for key, value in data.items() if key in known})


# name -> help. The default and the flag type come from TrainConfig.
HELP = {
    "manifests": "Comma-separated manifest files to train on (see WORKSPACE.md).",
    "manifest_weights": "Mixing weight of each manifest (default: equal), e.g. 1,1 for MC+KITTI balanced.",
    "model_dir": "Run folder: checkpoints, flags.json, TensorBoard logs. Rerunning the same command resumes.",
    "height": "Training image height (multiple of 32).",
    "width": "Training image width (multiple of 32).",
    "batch_size": "View pairs per step over all replicas (paper: 12 pairs = 24 images).",
    "epochs": "Epochs, used when --max_steps is 0 (paper: 25).",
    "max_steps": "Training steps; 0 derives them from --epochs and the data size.",
    "max_minutes": "Stop with a checkpoint after this many minutes of stepping in this process (0: no "
                   "limit); the learning-rate schedule still runs to --max_steps, and a rerun resumes.",
    "learning_rate": "Initial Adam learning rate (paper: 1e-4).",
    "lr_power": "Power of the polynomial decay lr (1 - it / max_it)^power (paper: 0.9).",
    "adam_beta1": "Adam beta1.",
    "adam_beta2": "Adam beta2.",
    "adam_epsilon": "Adam epsilon.",
    "photometric_weight": "λ_ph, weight of the masked L1 photometric loss (paper: 0.15).",
    "ssim_weight": "λ_ssim, weight of the 1 - SSIM loss (paper: 0.85).",
    "geometric_weight": "λ_gc, weight of the geometric consistency loss (paper: 0.1).",
    "smoothness_weight": "λ_s at full resolution; scale s uses λ_s / s (paper: 0.01).",
    "smoothness_c": "c of the adaptive smoothness weight exp(-c L_ph / σ) (paper: 5).",
    "num_scales": "Output scales supervised (1, 1/2, 1/4, 1/8).",
    "scale_transform": "Real depth D = μ exp(D_rel); --noscale_transform is the paper's 'w/o ST' ablation.",
    "augment": "Flip, scale+crop and colour augmentation (paper's recipe).",
    "views_per_scene": "Pairs drawn per scene and epoch for moving-camera data sets (paper: 40 per MC scene).",
    "views_per_scene_datasets": "Manifest data-set names that --views_per_scene applies to.",
    "encoder_weights": "ResNet50 weights: imagenet (needs ~/.keras/models/ or network), none, or a file path.",
    "precision": "float32 | mixed_bfloat16 | mixed_float16 | auto (fp16 on GPUs, bf16 on CPUs with AMX/AVX512-BF16).",
    "jit_compile": "Compile the whole forward/backward pass with XLA (slower on CPUs: XLA's convolutions "
                   "are slower than oneDNN's).",
    "loss_jit_compile": "Compile only the loss and its gradient with XLA, the network on the regular "
                        "kernels (faster on CPUs; no effect with --jit_compile).",
    "strategy": "tf.distribute strategy: default | mirrored | multi_worker | tpu.",
    "devices": "Devices for --strategy=mirrored (default: all GPUs, else the CPU).",
    "logical_cpu_devices": "Split the CPU into this many logical devices (to try distribution on one machine).",
    "tpu": "TPU name or address for --strategy=tpu.",
    "seed": "Seed of the weights' initialisation and the data pipeline.",
    "skip_bad_records": "Skip manifest records that fail validation (reported) instead of refusing to start.",
    "checkpoint_every_steps": "Steps between checkpoints.",
    "keep_checkpoints": "Checkpoints kept.",
    "summary_every_steps": "Steps between TensorBoard scalar summaries.",
    "image_summary_every_steps": "Steps between TensorBoard image summaries.",
    "log_every_seconds": "Seconds between console progress lines.",
    "bn_recalibration_batches": "At the end of training, recompute batch-norm statistics for the final weights "
                                "over this many un-augmented batches (0: keep the moving averages).",
    "max_consecutive_nonfinite": "Stop after this many consecutive steps with a non-finite loss or gradient.",
}


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> None:
    """Defines one flag per TrainConfig field, with the paper's defaults."""
    defaults = TrainConfig()
    for field in dataclasses.fields(TrainConfig):
        name, default = field.name, getattr(defaults, field.name)
        if field.name in ("precision", "strategy"):
            choices = PRECISIONS if name == "precision" else STRATEGIES
            flags.DEFINE_enum(name, default, choices, HELP[name], flag_values=flag_values)
        elif isinstance(default, bool):
            flags.DEFINE_bool(name, default, HELP[name], flag_values=flag_values)
        elif isinstance(default, int):
            flags.DEFINE_integer(name, default, HELP[name], flag_values=flag_values)
        elif isinstance(default, float):
            flags.DEFINE_float(name, default, HELP[name], flag_values=flag_values)
        elif isinstance(default, list):
            flags.DEFINE_list(name, default, HELP[name], flag_values=flag_values)
        else:
            flags.DEFINE_string(name, default, HELP[name], flag_values=flag_values)


def from_flags(flag_values: flags.FlagValues = flags.FLAGS) -> TrainConfig:
    values = {field.name: flag_values[field.name].value for field in dataclasses.fields(TrainConfig)}
    values["manifest_weights"] = [float(w) for w in values["manifest_weights"]]
    return TrainConfig(**values)


def differences(saved: TrainConfig, current: TrainConfig) -> dict:
    """Field -> (saved, current) for every setting that differs."""
    old, new = dataclasses.asdict(saved), dataclasses.asdict(current)
    return {key: (old[key], new[key]) for key in old if old[key] != new[key]}
