"""Moving-camera scenes (image folders or videos) -> COLMAP -> μ per image -> manifest of pairs.

    python -m preprocess.sfm --input_dir=workspace/datasets/my_videos \\
        --output_dir=workspace/manifests/my_videos

Each sub-folder of images and each video under --input_dir is a scene. Frames
are copied into <output_dir>/scenes/<scene>/images at the working size; COLMAP
runs on the copies (or an existing model is imported with --import_model);
a model whose cameras distort (COLMAP's SIMPLE_RADIAL when --intrinsics is not
given) has its images undistorted to PINHOLE cameras into
<output_dir>/scenes/<scene>/undistorted/ (`preprocess.colmap.undistort`), and the
manifest names those images; each registered image gets μ, the median depth of
the sparse points it sees;
pairs are chosen, and each view's candidate partners listed (the manifest's
views), per `preprocess.pairs`. See WORKSPACE.md for the outputs. An image of an
imported model that is not among the scene's frames is dropped as missing (exit 1).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from absl import app, flags, logging

from preprocess import colmap, frames, shared_flags, storage
from preprocess.pairs import PairCriteria, scene_result
from preprocess import engine
from preprocess.runner import SceneResult, exit_status, missing_reason
from rmd_tf.cli import run_app
from rmd_tf.devkits.frames import is_video, read_bgr
from rmd_tf.errors import FormatError, InputError
from rmd_tf.fileio import write_text_atomic

FLAGS = flags.FLAGS
IMAGES_DIR = "images"
VIEWS_FILE = "views.json"


def define_flags() -> None:
    flags.DEFINE_string("input_dir", None, "Folder of scenes: sub-folders of frames and/or video files.")
    flags.DEFINE_float("video_fps", 5.0, "Frames per second extracted from videos.", lower_bound=0.0)
    flags.DEFINE_integer("max_image_size", 640,
                         "Frames are scaled so that their longer side is at most this (0: keep).", lower_bound=0)
    flags.DEFINE_enum("matcher", "auto", ["auto", "exhaustive", "sequential"],
                      "COLMAP matching; auto: sequential for videos and scenes over 50 frames.")
    flags.DEFINE_string("intrinsics", "",
                        "Known pinhole intrinsics 'fx,fy,cx,cy' at the original frame size "
                        "(integer = pixel centre; four finite numbers, fx, fy > 0, checked before any scene "
                        "starts; a scene whose frames do not hold (cx, cy) fails); empty: COLMAP estimates them.")
    flags.DEFINE_string("import_model", "",
                        "Path, relative to each scene's input folder, of an existing COLMAP sparse "
                        "model (cameras/images/points3D .bin or .txt) to import instead of running SfM.")
    flags.DEFINE_enum("mapper", "global", ["global", "incremental"],
                      "COLMAP mapper: global (GLOMAP; reliable on street scenes) or incremental.")
    flags.DEFINE_integer("seed", 0, "COLMAP's random seed.")
    shared_flags.define_output_flags("sfm")
    shared_flags.define_colmap_flags()
    shared_flags.define_median_depth_flags()
    shared_flags.define_engine_flags()
    shared_flags.define_pair_flags()
    flags.mark_flags_as_required(["input_dir", "output_dir"])


def intrinsics_problem(text: str) -> str | None:
    """What is wrong with an --intrinsics value, checked before any scene starts (None: nothing).

    Whether the principal point lies inside the frames is checked per scene, once their size is known.
    """
    if not text:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        return "must be four numbers 'fx,fy,cx,cy'"
    if len(values) != 4:
        return f"must be four numbers 'fx,fy,cx,cy', got {len(values)}"
    if not all(math.isfinite(v) for v in values):
        return "must be finite numbers"
    fx, fy, cx, cy = values
    if not (fx > 0 and fy > 0):
        return f"fx and fy must be > 0, got fx={fx:g}, fy={fy:g}"
    if not (cx >= -0.5 and cy >= -0.5):
        return f"the principal point ({cx:g}, {cy:g}) must lie in the image (cx, cy >= -0.5)"
    return None


def parse_intrinsics(text: str) -> np.ndarray | None:
    """K [3, 3] from 'fx,fy,cx,cy', None for an empty string.

    Raises:
        InputError: naming --intrinsics and what is wrong (`intrinsics_problem`).
    """
    problem = intrinsics_problem(text)
    if problem:
        raise InputError(f"--intrinsics={text}: {problem}")
    if not text:
        return None
    fx, fy, cx, cy = (float(v) for v in text.split(","))
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def check_principal_point(K: np.ndarray, frame: Path, scale: float) -> None:
    """Raises InputError unless the principal point of --intrinsics' K lies in the scene's frames.

    Args:
        K: at the original frame size.
        frame: a frame at the working size, `scale` times the original one.
    """
    height, width = (round(side / scale) for side in read_bgr(frame).shape[:2])
    if not (-0.5 <= K[0, 2] <= width - 0.5 and -0.5 <= K[1, 2] <= height - 0.5):
        raise InputError(f"--intrinsics: the principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside this "
                         f"scene's {width}x{height} frames")


def views_to_result(
    scene: str,
    scene_dir: Path,
    names: list[str],
    views: dict[str, colmap.SparseView],
    dataset: str,
    criteria: PairCriteria,
    image_prefix: str,
) -> SceneResult:
    """The scene's μ, dropped images, pairs and views (`preprocess.pairs.scene_result`); writes views.json.

    Args:
        image_prefix: the folder of the images the views were taken from, relative to the manifest.
    """
    result, medians = scene_result(
        scene, dataset, names, views, image_prefix, criteria, FLAGS.min_points, FLAGS.max_reprojection_error,
    )
    write_views(scene_dir / VIEWS_FILE, [views[name] for name in names if name in views], medians)
    return result


def write_views(path: Path, views: list[colmap.SparseView], medians: dict[str, float]) -> None:
    """Per-view K, pose, μ and point count of a scene, for inspection and tests."""
    data = [
        {
            "name": v.name,
            "K": v.K.tolist(),
            "cam_from_world": v.cam_from_world.tolist(),
            "median_depth": medians.get(v.name),
            "num_points": int(len(v.depths)),
        }
        for v in views
    ]
    write_text_atomic(path, json.dumps(data, indent=1))


def process_scene(scene: str, scene_dir: Path, source: Path | str) -> SceneResult:
    """COLMAP (or an imported model) on one scene's frames (a remote scene is copied here first)."""
    with storage.local_copy(source) as local_source:
        return _process_local_scene(scene, scene_dir, local_source)


def _process_local_scene(scene: str, scene_dir: Path, source: Path) -> SceneResult:
    images_dir = scene_dir / IMAGES_DIR
    # An imported model fixes the image names and size: its frames are copied unchanged.
    max_size = 0 if FLAGS.import_model else FLAGS.max_image_size
    names, scale = frames.copy_frames(source, images_dir, max_size, FLAGS.video_fps)
    if FLAGS.import_model:
        reconstruction = colmap.read_model(source / FLAGS.import_model)
    else:
        K = parse_intrinsics(FLAGS.intrinsics)
        if K is not None:
            check_principal_point(K, images_dir / names[0], scale)
            from rmd_tf.geometry import scale_intrinsics  # noqa: PLC0415  (TensorFlow: only with --intrinsics)

            K = scale_intrinsics(K, scale, scale).numpy()
        sequential = FLAGS.matcher == "sequential" or (
            FLAGS.matcher == "auto" and (is_video(source) or len(names) > 50)
        )
        reconstruction = colmap.reconstruct(
            images_dir,
            scene_dir / "colmap",
            image_names=names,
            K=K,
            sequential=sequential,
            seed=FLAGS.seed,
            mapper=FLAGS.mapper,
        )
    failure = colmap.registration_failure(reconstruction, len(names), FLAGS.min_registered_fraction)
    if failure:
        return SceneResult(scene, "failed", failure, num_images=len(names))
    pinhole = colmap.undistort(reconstruction, images_dir, scene_dir / colmap.UNDISTORTED_DIR)
    views = colmap.sparse_views(pinhole.reconstruction)
    prefix = f"scenes/{scene}/{colmap.UNDISTORTED_DIR}/images" if pinhole.resampled else f"scenes/{scene}/{IMAGES_DIR}"
    result = views_to_result(scene, scene_dir, names, views, FLAGS.dataset, shared_flags.pair_criteria(), prefix)
    result.cameras = pinhole.cameras
    registered = {reconstruction.image(i).name for i in reconstruction.reg_image_ids()}
    for name in sorted(registered - set(names)):  # an imported model's image absent from the scene's frames
        result.dropped[name] = missing_reason(str(source / name))
        result.num_images += 1
    return result


def main(argv) -> int:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    parse_intrinsics(FLAGS.intrinsics)  # refused here, before any scene starts
    settings = shared_flags.engine_settings()
    job = engine.job_spec("preprocess.sfm", "process_scene", FLAGS.output_dir, settings)
    input_dir = FLAGS.input_dir
    scenes = frames.find_scenes(input_dir)
    if not scenes:
        raise FormatError(f"{input_dir}: no scene (no image folder, no video)")
    logging.info("%d scene(s) under %s", len(scenes), input_dir)
    results = engine.run_units(dict(scenes), job, FLAGS.dataset, settings)
    return exit_status(results)


def run() -> None:
    """Console entry point `rmd-sfm`."""
    run_app(main, define_flags, passthrough=engine.keep_beam_args)


if __name__ == "__main__":
    run()
