"""Middlebury 2014 Motorcycle (shipped by scikit-image): a real benchmark that needs no download.

One image, the left view at quarter resolution (741 × 500), with metric depth
from the ground-truth disparity and the calibration (rmd_tf.data.middlebury).
It is a smoke test of the whole evaluation path on real data, not a
benchmark of the paper: its one scene says little about a model.
"""

from __future__ import annotations

import numpy as np

from rmd_tf.errors import FormatError
from rmd_tf.evaluation.benchmarks.base import Benchmark, Protocol, Sample

NAME = "motorcycle"


class Middlebury(Benchmark):
    key = "middlebury"
    title = "Middlebury 2014 Motorcycle"

    def __init__(self, data_dir=None, protocol: Protocol | None = None):
        """`data_dir` is ignored: the data come with scikit-image."""
        super().__init__(protocol or Protocol(min_depth=1e-3, max_depth=None))

    def names(self) -> list[str]:
        return [NAME]

    def load(self, name: str) -> Sample:
        if name != NAME:
            raise FormatError(f"Middlebury has one sample, {NAME!r}; got {name!r}")
        from rmd_tf.data.middlebury import load_motorcycle

        pair = load_motorcycle()
        image = np.round(pair.left * 255.0).astype(np.uint8)
        return Sample(name=NAME, image=image, depth=pair.depth, mask=pair.valid, K=pair.K_left)
