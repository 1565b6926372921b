"""Flags shared by several preprocessing apps, defined once here.

Each app calls the `define_*` functions for the groups it uses, before `app.run`. A group may
be defined by several of them in one process: a flag that exists already is left alone.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from typing import Any

from absl import flags, logging

from preprocess.median_depth import MAX_REPROJECTION_ERROR_PX, MIN_POINTS
from preprocess.pairs import PairCriteria
from rmd_tf import config_flags
from rmd_tf.config_flags import setting

FLAGS = flags.FLAGS


@dataclasses.dataclass(frozen=True)
class MedianDepthSettings:
    """The thresholds of μ (`preprocess.median_depth.median_depth`), as flags."""

    min_points: int = setting(
        MIN_POINTS, "An image with fewer good sparse points gets no median depth and is dropped.", lower_bound=1
    )
    max_reprojection_error: float = setting(
        MAX_REPROJECTION_ERROR_PX, "Sparse points with a larger reprojection error (pixels) are outliers for μ.",
        above=0.0)


def _define_once(define, name: str, *args, **kwargs) -> None:
    if name not in FLAGS:
        define(name, *args, **kwargs)


def define_output_flags(default_dataset: str) -> None:
    _define_once(flags.DEFINE_string, "output_dir", None,
                 "Folder for this job's scenes/, manifest.json and report.json "
                 "(e.g. workspace/manifests/<name>). Rerunning with the same folder resumes.")
    _define_once(flags.DEFINE_string, "dataset", default_dataset,
                 "Data-set name written into the manifest and every record.")


def define_colmap_flags() -> None:
    """--min_registered_fraction, of the apps that run COLMAP on a scene's frames."""
    _define_once(flags.DEFINE_float, "min_registered_fraction", 0.5,
                 "A scene whose COLMAP reconstruction registers fewer of its frames fails (report.json's "
                 "scenes_failed: 'COLMAP registered only N of M images').", lower_bound=0.0, upper_bound=1.0)


def define_median_depth_flags() -> None:
    """--min_points and --max_reprojection_error (read as FLAGS.min_points, ...)."""
    config_flags.define_flags(MedianDepthSettings, FLAGS, skip_defined=True)


def define_pair_flags() -> None:
    """One flag per `PairCriteria` threshold, with its default; the baseline ratios must be in order."""
    names = ["min_baseline_ratio", "target_baseline_ratio", "max_baseline_ratio"]
    defined_before = names[0] in FLAGS
    config_flags.define_flags(PairCriteria, FLAGS, skip_defined=True)
    if defined_before:
        return
    flags.register_multi_flags_validator(
        names, lambda values: values[names[0]] <= values[names[1]] <= values[names[2]],
        "must be --min_baseline_ratio <= --target_baseline_ratio <= --max_baseline_ratio")


def register_check(name: str, problem: Callable[[Any], str | None]) -> None:
    """Makes flag `name` refused when parsed (one line naming it, exit 2) whenever `problem(value)`
    says what is wrong with its value (a str; None when it is fine)."""

    def check(value) -> bool:
        found = problem(value)
        if found:
            raise flags.ValidationError(found)
        return True

    flags.register_validator(name, check)


def pair_criteria() -> PairCriteria:
    """The pair criteria given on the command line."""
    return config_flags.from_flags(PairCriteria, FLAGS)


def define_engine_flags() -> None:
    """--num_workers, --unit_timeout_s, --threads_per_unit (alias --colmap_threads): `preprocess.engine.EngineSettings`."""
    from preprocess.engine import EngineSettings  # noqa: PLC0415  (the engine imports the runner)

    config_flags.define_flags(EngineSettings, FLAGS, skip_defined=True)
    if "colmap_threads" not in FLAGS:  # the name the cluster documentation of the job uses
        flags.DEFINE_alias("colmap_threads", "threads_per_unit")


def engine_settings():
    """The engine settings given on the command line, --num_workers and --threads_per_unit capped at
    `engine.MAX_THREADS_PER_CORE` times this machine's cores (one warning line for each capped)."""
    from preprocess.engine import MAX_THREADS_PER_CORE, EngineSettings  # noqa: PLC0415

    settings = config_flags.from_flags(EngineSettings, FLAGS)
    cap = MAX_THREADS_PER_CORE * (os.cpu_count() or 1)
    for name in ("num_workers", "threads_per_unit"):
        if getattr(settings, name) > cap:
            logging.warning("--%s=%d capped at %d (%d x this machine's %d cores)", name, getattr(settings, name), cap,
                            MAX_THREADS_PER_CORE, os.cpu_count() or 1)
            settings = dataclasses.replace(settings, **{name: cap})
    return settings
