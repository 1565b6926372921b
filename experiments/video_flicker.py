"""Flicker on video: per-frame μ = 1 against each frame's own μ from `rmd-sfm` (COLMAP).

    rmd-demo --workspace=/tmp/demo          # or any model of yours
    python experiments/video_flicker.py --model=/tmp/demo/export --work=/tmp/flicker

For each rendered moving-camera sequence (held-out scene seeds, ground-truth depth known), either
the scene's own walk (a slow pan and tilt: its median depth changes by a few per cent) or a dolly
(the camera drives along its optical axis, three quarters of the way to the surface at the centre
of the picture, which is free space: the median depth falls by up to a half):

1. the frames are written as a folder and reconstructed by the real `rmd-sfm` (COLMAP's global
   mapper, the rendered intrinsics given), which writes a manifest with each view's μ in the
   reconstruction's units;
2. `rmd-predict --input=<frames>` predicts each frame alone: relative depth, μ = 1;
   `rmd-predict --manifest=<manifest>` predicts every view with its own μ;
3. per frame, the scale to ground truth s_i = median(ground truth / prediction), and per mode:
   - spread: the standard deviation of log s_i over the frames (0: one consistent scale);
   - flicker: the median frame-to-frame |log(s_i+1 / s_i)| (how much the scale jumps);
   - Abs Rel with one scale for the whole sequence (the median of s_i), what a user sees who
     calibrates a video once; and with a scale per frame (median scaling), which both modes
     share, as a check that only the scale differs.
   A third row, for reference, scales each frame's relative depth by the median of its true depth:
   what a perfect μ would give (the dense median, where COLMAP's μ is a median of sparse points).

A Markdown table goes to stdout and <work>/flicker.md, with the CPU.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from absl import app, flags

from rmd_tf.bench.device import cpu_line
from rmd_tf.synthetic.raycast import default_intrinsics
from rmd_tf.synthetic.render import render, render_sequence
from rmd_tf.synthetic.scenes import make_scene
from rmd_tf.synthetic.writers import write_png

FLAGS = flags.FLAGS
flags.DEFINE_string("model", None, "The model rmd-predict runs (SavedModel, run folder, .onnx, .tflite).")
flags.DEFINE_string("work", "/tmp/rmd_flicker", "Working folder (emptied first).")
flags.DEFINE_list("scenes", ["walk:indoor:901", "walk:outdoor:901", "dolly:indoor:902", "dolly:outdoor:902",
                               "dolly:indoor:903", "dolly:outdoor:903"],
                  "Sequences as motion:kind:seed (motion: walk or dolly; kind: indoor or outdoor; seeds apart "
                  "from the demo's training scenes).")
flags.DEFINE_integer("frames", 12, "Frames per sequence.", lower_bound=2)
flags.DEFINE_integer("height", 240, "Frame height in pixels.", lower_bound=32)
flags.DEFINE_integer("width", 320, "Frame width in pixels.", lower_bound=32)
flags.mark_flag_as_required("model")


def run(command: list[str], what: str) -> None:
    finished = subprocess.run(command, capture_output=True, text=True)
    if finished.returncode != 0:
        raise SystemExit(f"{what} failed ({finished.returncode}): {finished.stderr[-2000:]}")


def frame_scales(ground_truth: dict[str, np.ndarray], predicted: dict[str, np.ndarray]) -> dict[str, float]:
    """s_i = median(ground truth / prediction) of every frame both have, by frame name."""
    return {name: float(np.median(ground_truth[name] / predicted[name])) for name in sorted(predicted)
            if name in ground_truth}


def metrics(ground_truth: dict[str, np.ndarray], predicted: dict[str, np.ndarray]) -> dict[str, float]:
    scales = frame_scales(ground_truth, predicted)
    logs = np.log(list(scales.values()))
    one_scale = float(np.median(list(scales.values())))

    def abs_rel(scale_of) -> float:
        return float(np.mean([np.mean(np.abs(scale_of(name) * predicted[name] - ground_truth[name])
                                      / ground_truth[name]) for name in scales]))

    return {"frames": len(scales), "spread": float(np.std(logs)), "flicker": float(np.median(np.abs(np.diff(logs)))),
            "abs_rel_one_scale": abs_rel(lambda name: one_scale), "abs_rel_per_frame": abs_rel(scales.get)}


def dolly(kind: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Images [N, H, W, 3], depths [N, H, W] and K of a camera driving along its optical axis from the
    scene's first view, 3/4 of the way to the surface the axis meets (the centre pixel's depth)."""
    scene, size = make_scene(kind, seed), (FLAGS.height, FLAGS.width)
    K = default_intrinsics(*size)
    first = scene.path.cam_from_world(0, FLAGS.frames)
    _, depth = render(scene, K, first, *size)
    ahead = float(depth[FLAGS.height // 2, FLAGS.width // 2])
    rotation, centre = first[:3, :3], -first[:3, :3].T @ first[:3, 3]
    views = []
    for index in range(FLAGS.frames):
        pose = first.copy()
        moved = centre + 0.75 * ahead * index / (FLAGS.frames - 1) * rotation.T @ np.array([0.0, 0.0, 1.0])
        pose[:3, 3] = -rotation @ moved
        views.append(render(scene, K, pose, *size))
    return np.stack([v[0] for v in views]), np.stack([v[1] for v in views]), K


def sequence(motion: str, kind: str, seed: int, work: Path) -> dict[str, dict[str, float]]:
    scene = f"{motion}_{kind}_{seed}"
    frames_dir, truth = work / "frames" / scene / scene, {}  # rmd-sfm's input: a folder of scene folders
    if motion == "walk":
        rendered = render_sequence(kind, seed, num_frames=FLAGS.frames, height=FLAGS.height, width=FLAGS.width)
        images, depths, K = rendered.images, rendered.depths, rendered.K
    else:
        images, depths, K = dolly(kind, seed)
    for index, (image, depth) in enumerate(zip(images, depths)):
        write_png(frames_dir / f"{index:06d}.png", image)
        truth[f"{index:06d}.png"] = depth
    sfm = work / "sfm" / scene
    run([sys.executable, "-m", "preprocess.sfm", f"--input_dir={frames_dir.parent}", f"--output_dir={sfm}",
         f"--intrinsics={K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}", "--dataset=sfm", "--matcher=exhaustive",
         "--num_workers=0"], f"rmd-sfm on {scene}")
    predict = [sys.executable, "-m", "rmd_tf.predict", f"--model={FLAGS.model}", "--visualization=none"]
    run([*predict, f"--input={frames_dir}", f"--output_dir={work / 'relative' / scene}"], "rmd-predict --input")
    run([*predict, f"--manifest={sfm / 'manifest.json'}", f"--output_dir={work / 'manifest' / scene}"],
        "rmd-predict --manifest")
    relative = {path.name[:-4]: np.load(path) for path in (work / "relative" / scene).glob("*.npy")}
    scaled = {path.name[:-4]: np.load(path) for path in (work / "manifest" / scene).rglob("*.npy")}
    # The same frames in both modes: those COLMAP registered (the others have no μ).
    relative = {name: depth for name, depth in relative.items() if name in scaled}
    # The reference: μ the median of each frame's true depth (the dense median a perfect reconstruction
    # would give), applied to the relative depth as the scale transform does.
    reference = {name: float(np.median(truth[name])) * depth for name, depth in relative.items()}
    return {"μ = 1": metrics(truth, relative), "manifest μ": metrics(truth, scaled),
            "true median μ (reference)": metrics(truth, reference)}


def main(argv) -> None:
    del argv
    work = Path(FLAGS.work)
    shutil.rmtree(work, ignore_errors=True)
    rows = ["| sequence | frames used | mode | spread of log s | flicker (median frame-to-frame \\|Δ log s\\|) | "
            "Abs Rel, one scale per video | Abs Rel, median-scaled per frame |", "| --- " * 7 + "|"]
    results = {}
    for item in FLAGS.scenes:
        motion, kind, seed = item.split(":")
        if motion not in ("walk", "dolly"):
            raise SystemExit(f"--scenes={item}: the motion must be walk or dolly")
        results[item] = sequence(motion, kind, int(seed), work)
        for mode, values in results[item].items():
            rows.append(f"| {item} | {values['frames']}/{FLAGS.frames} | {mode} | {values['spread']:.3f} | "
                        f"{values['flicker']:.3f} | {values['abs_rel_one_scale']:.3f} | {values['abs_rel_per_frame']:.3f} |")
        print(rows[-2], rows[-1], sep="\n", flush=True)
    text = "\n".join([f"CPU: {cpu_line()}", f"model: {FLAGS.model}", "", *rows]) + "\n"
    (work / "flicker.md").write_text(text, encoding="utf-8")
    (work / "flicker.json").write_text(json.dumps(results, indent=1), encoding="utf-8")
    print(text)


if __name__ == "__main__":
    app.run(main)
