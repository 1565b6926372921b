"""Records, manifests and images shared by the manifest tests (test_manifest*.py, test_validate_manifest.py),
and a written manifest in an order that does not depend on the preprocessing's workers (`sorted_manifest`)."""

import json
import math

import cv2
import numpy as np

from rmd_tf.data import manifest as mf

HEIGHT, WIDTH = 8, 16
K = np.array([[20.0, 0.0, 7.5], [0.0, 20.0, 3.5], [0.0, 0.0, 1.0]])


def pose(degrees: float, translation) -> np.ndarray:
    a = math.radians(degrees)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    T[:3, 3] = translation
    return T


def write_image(path, width: int = WIDTH, height: int = HEIGHT):
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.random.default_rng(0).integers(0, 255, (height, width, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), image)


def record(index: int, **changes) -> mf.PairRecord:
    values = dict(
        scene=f"scene{index}", image1=f"images/s{index}/a.png", image2=f"images/s{index}/b.jpg",
        K1=K, K2=K.copy(), T_2_from_1=pose(3.0, [0.1, 0.0, 0.02]), median_depth1=2.5,
        median_depth2=2.6, height=HEIGHT, width=WIDTH, dataset="synthetic",
        num_points1=40, num_points2=None,
    )
    values.update(changes)
    return mf.PairRecord(**values)


def good_manifest(root, count: int = 2) -> mf.Manifest:
    """A valid manifest of `count` pairs whose images exist under `root`."""
    pairs = [record(i) for i in range(count)]
    for pair in pairs:
        write_image(root / pair.image1)
        write_image(root / pair.image2)
    return mf.Manifest("demo", pairs)


def written(root, manifest: mf.Manifest, name: str = "manifest.json"):
    path = root / name
    mf.write_manifest(path, manifest)
    return path


def break_file(root, name: str, kind: str) -> None:
    path = root / name
    if kind == "missing":
        path.unlink()
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("not an image at all\n")
    elif kind == "truncated":
        path.write_bytes(path.read_bytes()[:60])


def sorted_manifest(path) -> dict:
    """manifest.json as JSON, its records sorted by image pair (a job's workers finish in any order)."""
    manifest = json.loads(path.read_text())
    manifest["pairs"] = sorted(manifest["pairs"], key=lambda record: (record["image1"], record["image2"]))
    return manifest
