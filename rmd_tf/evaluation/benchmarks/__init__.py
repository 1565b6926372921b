"""Benchmark readers, by key. Each is imported when first asked for (h5py, scipy, scikit-image load lazily).

    kitti_eigen  KITTI raw, Eigen test split, Velodyne ground truth      (kitti.KittiEigen)
    make3d       Make3D Test134 + Gridlaserdata                          (make3d.Make3D)
    nyu          NYUv2 labeled .mat (HDF5) + splits.mat                  (nyu.NyuV2)
    tum          TUM RGB-D sequences, dynamic-objects subset by default  (tum.Tum)
    folder       your own images + depth (16-bit PNG, .npy, .pfm)        (folder.Folder)
    middlebury   Middlebury 2014 Motorcycle from scikit-image, no data   (middlebury.Middlebury)
"""

from __future__ import annotations

import importlib

from rmd_tf.errors import InputError
from rmd_tf.evaluation.benchmarks.base import Benchmark, Protocol, Sample

_READERS = {
    "kitti_eigen": ("kitti", "KittiEigen"),
    "make3d": ("make3d", "Make3D"),
    "nyu": ("nyu", "NyuV2"),
    "tum": ("tum", "Tum"),
    "folder": ("folder", "Folder"),
    "middlebury": ("middlebury", "Middlebury"),
}
BENCHMARKS = tuple(_READERS)
#: benchmarks that read nothing from a data folder
NEEDS_NO_DATA = ("middlebury",)


def benchmark_class(key: str) -> type[Benchmark]:
    """The reader class registered under `key`."""
    if key not in _READERS:
        raise InputError(f"unknown benchmark {key!r}; choose from {', '.join(BENCHMARKS)}")
    module, name = _READERS[key]
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


__all__ = ["BENCHMARKS", "NEEDS_NO_DATA", "Benchmark", "Protocol", "Sample", "benchmark_class"]
