"""What a network that learned nothing but the training scenes' average layout would score.

    python experiments/layout_prior.py --workspace=rmd_demo

Reads a demo workspace's rendered ground truth (nothing is trained or rendered): the depth of
every training view (stereo rigs and sequences) of each range, and the held-out test scenes.
The "layout" of a range is exp(mean over its training views of log(depth / median depth)), one
fixed depth map. Each test set is scored (median-scaled Abs Rel, as rmd-evaluate) with

    constant       the same depth everywhere (what an untrained, flat prediction scores);
    layout         that range's average training layout, resized to the test image;
    vertical a     exp(-a · row / height): nearer towards the bottom of the image, no scene content.

A trained network that scores near "layout" has learned the scenes' average geometry; one that
scores well below it has learned something about each image. Middlebury is scored with both
ranges' layouts: whether the demo's scenes teach a layout that helps or hurts on a real photo.
"""

import json
from pathlib import Path

import cv2
import numpy as np
from absl import app, flags

from rmd_tf.data.middlebury import load_motorcycle

flags.DEFINE_string("workspace", "rmd_demo", "A demo workspace (rmd-demo --workspace) that has rendered its data.")
flags.DEFINE_list("vertical", ["0.2", "0.4"], "Slopes a of the vertical prior exp(-a · row / height).")
FLAGS = flags.FLAGS
KINDS = ("indoor", "outdoor")


def abs_rel(prediction: np.ndarray, truth: np.ndarray) -> float:
    """Median-scaled Abs Rel over the valid (finite, positive) ground truth."""
    valid = np.isfinite(truth) & (truth > 0)
    scaled = prediction[valid] * np.median(truth[valid]) / np.median(prediction[valid])
    return float(np.mean(np.abs(scaled - truth[valid]) / truth[valid]))


def training_depths(datasets: Path, kind: str) -> list[np.ndarray]:
    stereo = sorted((datasets / "synthetic_stereo_gt" / kind).glob("*.npy"))
    video = sorted((datasets / "synthetic_video_gt").glob(f"{kind}_*/depths/*.npy"))
    if not stereo and not video:
        raise SystemExit(f"{datasets}: no rendered {kind} training depth (run rmd-demo with this workspace first)")
    return [np.load(path) for path in stereo + video]


def layout(depths: list[np.ndarray]) -> np.ndarray:
    return np.exp(np.mean([np.log(d / np.median(d)) for d in depths], axis=0))


def vertical(shape: tuple[int, int], slope: float) -> np.ndarray:
    rows = np.linspace(0.0, 1.0, shape[0])[:, None]
    return np.broadcast_to(np.exp(-slope * rows), shape)


def scores(truths: list[np.ndarray], layouts: dict[str, np.ndarray], slopes: list[float]) -> dict:
    def mean(predict) -> float:
        return round(float(np.mean([abs_rel(predict(t), t) for t in truths])), 3)

    row = {"images": len(truths), "constant": mean(np.ones_like)}
    for kind, average in layouts.items():
        row[f"{kind} layout"] = mean(lambda t, a=average: cv2.resize(a, (t.shape[1], t.shape[0])))
    for slope in slopes:
        row[f"vertical {slope:g}"] = mean(lambda t, s=slope: vertical(t.shape, s))
    return row


def main(argv):
    del argv
    datasets = Path(FLAGS.workspace) / "datasets"
    slopes = [float(value) for value in FLAGS.vertical]
    layouts = {kind: layout(training_depths(datasets, kind)) for kind in KINDS}
    table = {}
    for kind in KINDS:
        folder = datasets / "benchmarks" / f"synthetic_{kind}" / "depth"
        tests = [np.load(path) for path in sorted(folder.glob("*.npy"))]
        table[f"held-out {kind}"] = scores(tests, {kind: layouts[kind]}, slopes)
    table["Middlebury"] = scores([load_motorcycle().depth], layouts, slopes)
    columns = sorted({key for row in table.values() for key in row} - {"images"},
                     key=lambda key: (key != "constant", not key.endswith("layout"), key))
    print("| test set | images | " + " | ".join(columns) + " |")
    print("| --- | ---: | " + " | ".join("---:" for _ in columns) + " |")
    for name, row in table.items():
        cells = [f"{row[c]:.3f}" if c in row else "" for c in columns]
        print(f"| {name} | {row['images']} | " + " | ".join(cells) + " |")
    print(json.dumps(table))


if __name__ == "__main__":
    app.run(main)
