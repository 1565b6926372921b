"""The settings of the data pipeline, importable without TensorFlow (so `--help` is instant).

`rmd_tf.data.pipeline` and `rmd_tf.data.augment` use them; both re-export the names.
"""

from __future__ import annotations

import dataclasses
import math

from rmd_tf.config_flags import setting
from rmd_tf.errors import InputError
from rmd_tf.sizes import SIZE_MULTIPLE

MAX_VIEWS_PER_SAMPLE = 8
# tf.data.AUTOTUNE: the runtime chooses the parallelism.
AUTOTUNE = -1
# Checked when a size flag is parsed (`rmd_tf.config_flags`), and again in `__post_init__`.
_MULTIPLE_OF_SIZE = (lambda value: value % SIZE_MULTIPLE == 0, f"a multiple of {SIZE_MULTIPLE}")


@dataclasses.dataclass(frozen=True)
class AugmentationConfig:
    """Probabilities and ranges of the augmentation.

    Attributes:
        flip_probability: chance that a pair is flipped horizontally.
        scale_crop_probability: chance that a pair is scaled up and cropped; the other pairs
            are colour-jittered (the paper's 50/50 split). 1.0 scales every pair, 0.0 jitters all.
        scale_range: (low, high) of the upscaling factor s. Both views are resized by s and
            cropped back to the training size at the same random offset; s >= 1 so the crop
            always lies inside the scaled image (no padding that would carry no depth).
        brightness_range, contrast_range, saturation_range: (low, high) blend factors of
            torchvision's ColorJitter, as Monodepth2 uses them.
        hue_delta: the hue is rotated by a fraction of the colour circle in [-delta, delta].
    """

    flip_probability: float = 0.5
    scale_crop_probability: float = 0.5
    scale_range: tuple[float, float] = (1.0, 1.2)
    brightness_range: tuple[float, float] = (0.8, 1.2)
    contrast_range: tuple[float, float] = (0.8, 1.2)
    saturation_range: tuple[float, float] = (0.8, 1.2)
    hue_delta: float = 0.1

    def __post_init__(self) -> None:
        for name in ("flip_probability", "scale_crop_probability"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise InputError(f"{name} must lie in [0, 1], got {value}")
        ranges = ("scale_range", "brightness_range", "contrast_range", "saturation_range")
        for name in ranges:
            low, high = getattr(self, name)
            if not (math.isfinite(low) and math.isfinite(high) and 0.0 < low <= high):
                raise InputError(f"{name} must be (low, high), 0 < low <= high: {(low, high)}")
        if self.scale_range[0] < 1.0:
            raise InputError(f"scale_range must start at >= 1 (no padding): {self.scale_range}")
        if not 0.0 <= self.hue_delta <= 0.5:
            raise InputError(f"hue_delta must lie in [0, 0.5], got {self.hue_delta}")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """How pairs are sampled, prepared and batched.

    The fields with a help text are `rmd-train` flags as well (`rmd_tf.config_flags`).

    Attributes:
        height, width: training size (the paper: 256 x 512), multiples of 32.
        batch_size: pairs per batch; the last partial batch is dropped (static shapes).
        augment: apply `augmentation`; when False, network images equal the images.
        augmentation: probabilities and ranges (see `rmd_tf.data.augment`).
        views_per_sample: views of one scene per sample (see its help; 2 = a pair).
        views_per_scene: when set, each epoch draws this many pairs from every scene (the paper
            uses 40 per Mannequin Challenge scene): without replacement from scenes that have
            at least that many, otherwise all of the scene's pairs plus draws with replacement.
        shuffle: reshuffle the pairs of each manifest every epoch (a full permutation of the
            record indices, so no shuffle buffer is needed).
        seed: seeds the index streams, the mixing and the augmentation.
        repeat: cycle through epochs forever; when False the dataset ends after one epoch.
        num_parallel_calls: parallelism of the decode + augment map.
        deterministic: keep the element order under parallelism (content is seeded either way).
    """

    height: int = setting(256, "Training image height (multiple of 32).", lower_bound=SIZE_MULTIPLE,
                          validator=_MULTIPLE_OF_SIZE)
    width: int = setting(512, "Training image width (multiple of 32).", lower_bound=SIZE_MULTIPLE,
                         validator=_MULTIPLE_OF_SIZE)
    batch_size: int = setting(12, "View pairs per step over all replicas (paper: 12 pairs = 24 images).",
                              lower_bound=1)
    augment: bool = setting(True, "Flip, scale+crop and colour augmentation (paper's recipe).")
    augmentation: AugmentationConfig = AugmentationConfig()
    views_per_scene: int | None = None
    views_per_sample: int = setting(
        2, "Views of one scene per sample (paper: 2). With V > 2 each view is a target reconstructed from "
           "the other V-1 (--multi_view_reduction); a manifest with views (version 2, drawn per "
           "--views_per_scene) gives view 1 and V-1 of its candidate partners; a stereo pair stays 2 views "
           "(the others are padding the loss leaves out).",
        lower_bound=2, upper_bound=MAX_VIEWS_PER_SAMPLE,
    )
    shuffle: bool = True
    seed: int = setting(0, "Seed of the weights' initialisation and the data pipeline.")
    repeat: bool = True
    num_parallel_calls: int = AUTOTUNE
    deterministic: bool = True

    def __post_init__(self) -> None:
        for name in ("height", "width"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value > 0 and value % SIZE_MULTIPLE == 0):
                raise InputError(f"{name} must be a positive multiple of {SIZE_MULTIPLE}: {value}")
        if self.batch_size < 1:
            raise InputError(f"batch_size must be >= 1, got {self.batch_size}")
        if not 2 <= self.views_per_sample <= MAX_VIEWS_PER_SAMPLE:
            raise InputError(f"views_per_sample must lie in [2, {MAX_VIEWS_PER_SAMPLE}], got {self.views_per_sample}")
        if self.views_per_scene is not None and self.views_per_scene < 1:
            raise InputError(f"views_per_scene must be None or >= 1, got {self.views_per_scene}")
