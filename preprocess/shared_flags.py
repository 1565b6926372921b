"""Flags shared by several preprocessing apps, defined once here.

Each app calls the `define_*` functions for the groups it uses, before `app.run`.
"""

from __future__ import annotations

from absl import flags

from preprocess.median_depth import MAX_REPROJECTION_ERROR_PX, MIN_POINTS
from preprocess.pairs import PairCriteria

FLAGS = flags.FLAGS


def _define_once(define, name: str, *args, **kwargs) -> None:
    if name not in FLAGS:
        define(name, *args, **kwargs)


def define_output_flags(default_dataset: str) -> None:
    _define_once(flags.DEFINE_string, "output_dir", None,
                 "Folder for this job's scenes/, manifest.json and report.json "
                 "(e.g. workspace/manifests/<name>). Rerunning with the same folder resumes.")
    _define_once(flags.DEFINE_string, "dataset", default_dataset,
                 "Data-set name written into the manifest and every record.")


def define_median_depth_flags() -> None:
    _define_once(flags.DEFINE_integer, "min_points", MIN_POINTS,
                 "An image with fewer good sparse points gets no median depth and is dropped.")
    _define_once(flags.DEFINE_float, "max_reprojection_error", MAX_REPROJECTION_ERROR_PX,
                 "Sparse points with a larger reprojection error (pixels) are outliers for μ.")


def define_pair_flags() -> None:
    defaults = PairCriteria()
    _define_once(flags.DEFINE_float, "min_baseline_ratio", defaults.min_baseline_ratio,
                 "Smallest camera distance / median depth of a training pair.")
    _define_once(flags.DEFINE_float, "max_baseline_ratio", defaults.max_baseline_ratio,
                 "Largest camera distance / median depth of a training pair.")
    _define_once(flags.DEFINE_float, "target_baseline_ratio", defaults.target_baseline_ratio,
                 "Each view is paired with the valid view whose baseline ratio is closest to this.")
    _define_once(flags.DEFINE_float, "max_rotation_deg", defaults.max_rotation_deg,
                 "Largest relative rotation of a training pair, degrees.")
    _define_once(flags.DEFINE_float, "min_covisibility", defaults.min_covisibility,
                 "Smallest fraction of shared sparse points of a training pair.")


def pair_criteria() -> PairCriteria:
    """The pair criteria given on the command line."""
    return PairCriteria(
        min_baseline_ratio=FLAGS.min_baseline_ratio,
        max_baseline_ratio=FLAGS.max_baseline_ratio,
        target_baseline_ratio=FLAGS.target_baseline_ratio,
        max_rotation_deg=FLAGS.max_rotation_deg,
        min_covisibility=FLAGS.min_covisibility,
    )
