"""Synthetic data sets on disk: rendered stereo pairs with their manifest and ground-truth depth.

The manifest's μ is the median of the rendered depth of each view (a dense
stand-in for the sparse median that preprocessing computes on real data).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rmd_tf.data.manifest import Manifest, PairRecord, write_manifest
from rmd_tf.synthetic.render import render_stereo_pair
from rmd_tf.synthetic.writers import write_stereo_pair

MANIFEST_NAME = "manifest.json"


def write_stereo_dataset(
    folder: str | Path,
    kind: str,
    seeds: list[int],
    height: int,
    width: int,
    baseline: float | None = None,
    dataset: str = "synthetic",
) -> Path:
    """Renders one stereo pair per seed into `folder`/<kind>_<seed>/ and writes `folder`/manifest.json.

    Args:
        folder: created if missing.
        kind: "indoor" or "outdoor".
        seeds: one scene seed per pair.
        height, width: rendered (and stored) image size in pixels.
        baseline: metres between the cameras; None: `DEFAULT_BASELINE[kind]`.
        dataset: the manifest's and every record's data-set name.

    Returns:
        The manifest path. Ground-truth depth of each view is in
        <kind>_<seed>/depths/{left,right}.npy beside the images.
    """
    folder = Path(folder)
    records = []
    for seed in seeds:
        pair = render_stereo_pair(kind, seed, height=height, width=width, baseline=baseline)
        scene = f"{kind}_{seed}"
        write_stereo_pair(folder / scene, pair)
        records.append(
            PairRecord(
                scene=scene,
                image1=f"{scene}/images/left.png",
                image2=f"{scene}/images/right.png",
                K1=pair.K,
                K2=pair.K,
                T_2_from_1=pair.T_2_from_1,
                median_depth1=float(np.median(pair.depth1)),
                median_depth2=float(np.median(pair.depth2)),
                height=height,
                width=width,
                dataset=dataset,
            )
        )
    path = folder / MANIFEST_NAME
    write_manifest(path, Manifest(dataset, records))
    return path


def ground_truth_depth(manifest_path: str | Path, image: str) -> np.ndarray:
    """The rendered depth [H, W] of `image` (a manifest image path) of a synthetic data set."""
    image_path = Path(manifest_path).parent / image
    return np.load(image_path.parent.parent / "depths" / f"{image_path.stem}.npy")
