"""Mannequin Challenge clips -> COLMAP (as the paper) or the released poses -> μ per frame -> pairs.

    python -m preprocess.mannequin --clips_dir=workspace/datasets/mannequin/train \\
        --frames_dir=workspace/datasets/mannequin/frames --output_dir=workspace/manifests/mc

--clips_dir holds the released txt files (one per clip: URL, then per frame the
timestamp, normalised intrinsics and world->camera pose). The frames must be
extracted by the user from their own copy of each video into
<frames_dir>/<clip name>/, one image per txt line, named by the timestamp in
microseconds (e.g. 33366667.png) or, with --frame_naming=order, in sorted order. A txt line
whose frame is absent is dropped and named (report.json's dropped, one console line); the clip's
other frames are processed and the job exits 1.

--poses=colmap (the default, the paper's: "For data sets with unknown calibration (e.g.
Mannequin data set), off-the-shelf SFM method COLMAP is used to solve for camera calibration
and sparse correspondences between views") runs COLMAP on each clip: features, sequential
matching, the global mapper; K, poses and sparse points (so μ) all come from that
reconstruction, in the clip's own scale. COLMAP estimates a SIMPLE_RADIAL camera, so the
frames are undistorted to PINHOLE into <output_dir>/scenes/<clip>/undistorted/images, which
the manifest names (`preprocess.colmap.undistort`); a clip whose reconstruction registers
fewer than --min_registered_fraction of its frames fails, as in rmd-sfm. --poses=released
keeps the released intrinsics and poses instead and triangulates SIFT matches between frames
`--triangulation_gap` apart (faster, no mapping; the released poses fix the scale). The old --full_sfm still works
(true: colmap, false: released). <output_dir>/frames links to --frames_dir.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from absl import flags, logging

from preprocess import colmap, shared_flags, storage
from preprocess.pairs import scene_result
from preprocess import engine, scene_settings
from preprocess.runner import SceneResult, exit_status, link_root, missing_reason
from preprocess.triangulation import calibrated_pair_points
from rmd_tf.cli import run_app
from rmd_tf.devkits.frames import image_files, read_bgr
from rmd_tf.devkits.mannequin import mannequin_pixel_intrinsics, read_mannequin_clip
from rmd_tf.errors import FormatError
from rmd_tf.poses import relative_pose
from rmd_tf.image_io import read_rgb

FLAGS = flags.FLAGS
LINK_NAME = "frames"


@dataclasses.dataclass
class Frame:
    """A frame with its known camera, in the shape `preprocess.pairs.scene_records` expects."""

    name: str
    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int
    depths: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    point_ids: None = None


def define_flags() -> None:
    flags.DEFINE_string("clips_dir", None, "Folder of Mannequin Challenge clip txt files.")
    flags.DEFINE_string("frames_dir", None, "Folder with one sub-folder of extracted frames per clip.")
    flags.DEFINE_enum("frame_naming", "timestamp", ["timestamp", "order"],
                      "Frame files are named by the txt timestamp (µs), or match the txt lines in sorted order.")
    flags.DEFINE_integer("triangulation_gap", 2, "Frames this many txt lines apart are matched and triangulated.", lower_bound=1)
    flags.DEFINE_enum("poses", "colmap", ["colmap", "released"],
                      "colmap: COLMAP solves each clip's calibration, poses and points (the paper); released: "
                      "the released intrinsics and poses, with points triangulated between frames.")
    flags.DEFINE_bool("full_sfm", None, "Deprecated, the same as --poses: true is colmap, false is released.")
    flags.DEFINE_float("max_epipolar_px", 2.0, "Matches further from their epipolar line are dropped.",
                       lower_bound=0.0)
    shared_flags.define_output_flags("mannequin")
    shared_flags.define_colmap_flags()
    shared_flags.define_median_depth_flags()
    shared_flags.define_engine_flags()
    shared_flags.define_pair_flags()
    flags.mark_flags_as_required(["clips_dir", "frames_dir", "output_dir"])


def clip_frames(clip_path: Path, frame_dir: Path) -> tuple[list[Frame], list[int]]:
    """The clip's frames with pixel intrinsics (at the extracted size) and poses, and the timestamps
    of the txt lines that have no frame file (--frame_naming=timestamp; those lines are left out).

    Raises:
        FormatError: when no txt line has its frame, or (--frame_naming=order) the counts differ.
    """
    clip = read_mannequin_clip(clip_path)
    files = image_files(frame_dir) if frame_dir.is_dir() else []
    lines = range(len(clip.timestamps_us))
    missing = []
    if FLAGS.frame_naming == "order":
        if len(files) != len(clip.timestamps_us):
            raise FormatError(f"{frame_dir}: {len(files)} frames for {len(clip.timestamps_us)} txt lines")
        chosen = files
    else:
        by_stem = {p.stem: p for p in files}
        missing = [int(t) for t in clip.timestamps_us if str(t) not in by_stem]
        if len(missing) == len(clip.timestamps_us):
            raise FormatError(f"{frame_dir}: no frame for any of the clip's {len(missing)} timestamps, "
                              f"e.g. {missing[0]}.png")
        lines = [i for i, t in enumerate(clip.timestamps_us) if str(t) in by_stem]
        chosen = [by_stem[str(clip.timestamps_us[i])] for i in lines]
    height, width = read_bgr(chosen[0]).shape[:2]
    Ks = mannequin_pixel_intrinsics(clip.intrinsics_normalised[list(lines)], width, height)
    frames = [Frame(path.name, K, pose, width, height)
              for path, K, pose in zip(chosen, Ks, clip.cam_from_world[list(lines)])]
    return frames, missing


def triangulate_clip(clip_frames_: list[Frame], frame_dir: Path) -> list[Frame]:
    """Each frame with the depths of the points triangulated with its gap-neighbours."""
    depths = [[] for _ in clip_frames_]
    gap = FLAGS.triangulation_gap
    images = {}
    for i in range(len(clip_frames_) - gap):
        j = i + gap
        first, second = clip_frames_[i], clip_frames_[j]
        for k in (i, j):
            if k not in images:
                images[k] = read_rgb(frame_dir / clip_frames_[k].name)
        points = calibrated_pair_points(
            images[i],
            images[j],
            first.K,
            second.K,
            relative_pose(second.cam_from_world, first.cam_from_world),
            max_epipolar_px=FLAGS.max_epipolar_px,
            max_reprojection_px=FLAGS.max_reprojection_error,
        )
        depths[i].append(points.depth1)
        depths[j].append(points.depth2)
        images.pop(i)
    return [
        dataclasses.replace(frame, depths=np.concatenate(d) if d else np.zeros(0))
        for frame, d in zip(clip_frames_, depths)
    ]


def poses_setting() -> str:
    """--poses, or what the deprecated --full_sfm asked for."""
    if FLAGS.full_sfm is None:
        return FLAGS.poses
    return "colmap" if FLAGS.full_sfm else "released"


def sfm_clip(clip_frames_: list[Frame], frame_dir: Path,
             scene_dir: Path) -> tuple[colmap.Undistorted | None, str]:
    """COLMAP on the clip's frames: it estimates the camera (one per clip) as well as the poses.

    Returns:
        The reconstruction undistorted to PINHOLE (None when refused) and why it was refused
        (`colmap.registration_failure`; empty when kept).
    """
    reconstruction = colmap.reconstruct(
        frame_dir, scene_dir / "colmap", [f.name for f in clip_frames_], K=None, sequential=True
    )
    failure = colmap.registration_failure(reconstruction, len(clip_frames_), FLAGS.min_registered_fraction)
    if failure:
        return None, failure
    return colmap.undistort(reconstruction, frame_dir, scene_dir / colmap.UNDISTORTED_DIR), ""


def process_clip(scene: str, scene_dir: Path, clip_path: Path | str) -> SceneResult:
    """One clip's μ, pairs and views; a remote clip and its frames are copied here first."""
    with storage.local_copy(clip_path) as local_clip, \
            storage.local_copy(storage.join(FLAGS.frames_dir, scene)) as frame_dir:
        return _process_local_clip(scene, scene_dir, local_clip, frame_dir)


def _process_local_clip(scene: str, scene_dir: Path, clip_path: Path, frame_dir: Path) -> SceneResult:
    known, missing = clip_frames(clip_path, frame_dir)
    prefix, cameras = f"{LINK_NAME}/{scene}", []
    if poses_setting() == "colmap":
        pinhole, failure = sfm_clip(known, frame_dir, scene_dir)
        if pinhole is None:
            result = SceneResult(scene, "failed", failure, num_images=len(known))
            _add_missing(result, scene, missing)
            return result
        views = list(colmap.sparse_views(pinhole.reconstruction).values())
        cameras = pinhole.cameras
        if pinhole.resampled:
            prefix = f"scenes/{scene}/{colmap.UNDISTORTED_DIR}/images"
    else:
        views = triangulate_clip(known, frame_dir)
    by_name = {view.name: view for view in views}
    result, _ = scene_result(
        scene, FLAGS.dataset, [f.name for f in known], by_name, prefix,
        shared_flags.pair_criteria(), FLAGS.min_points, FLAGS.max_reprojection_error,
    )
    result.cameras = cameras
    _add_missing(result, scene, missing)
    return result


def _add_missing(result: SceneResult, scene: str, missing: list[int]) -> None:
    """The clip's txt lines without a frame, as dropped images of `result`."""
    for timestamp in missing:  # named by the clip's txt file, absent from its frames
        result.dropped[f"{timestamp}.*"] = missing_reason(storage.join(FLAGS.frames_dir, scene, f"{timestamp}.*"))
    result.num_images += len(missing)


def clip_files(clips_dir: str) -> dict[str, Path | str]:
    """Clip name -> its txt file directly in `clips_dir` (local or remote), sorted by name."""
    if not storage.is_remote(clips_dir):
        return {clip.stem: clip for clip in sorted(Path(clips_dir).glob("*.txt"))}
    names = [f for f in storage.list_files(clips_dir) if "/" not in f and f.endswith(".txt")]
    return {name[: -len(".txt")]: storage.join(clips_dir, name) for name in names}


def main(argv) -> int:
    del argv
    settings = shared_flags.engine_settings()
    # --full_sfm is recorded as the --poses it means, so that either spelling redoes the same clips
    unit_settings = scene_settings.result_settings({"full_sfm": None, "poses": poses_setting()})
    job = engine.job_spec("preprocess.mannequin", "process_clip", FLAGS.output_dir, settings, unit_settings)
    by_scene = clip_files(FLAGS.clips_dir)
    if not by_scene:
        raise FormatError(f"{FLAGS.clips_dir}: no clip txt files")
    output_dir, frames_dir = FLAGS.output_dir, FLAGS.frames_dir
    if not storage.is_dir(frames_dir):
        raise FormatError(f"{frames_dir}: frames folder does not exist")
    link_root(output_dir, frames_dir, LINK_NAME)
    logging.info("%d clip(s)", len(by_scene))
    if FLAGS.full_sfm is not None:
        logging.warning("--full_sfm is deprecated: it means --poses=%s", poses_setting())
    logging.info("poses: %s", poses_setting())
    results = engine.run_units(by_scene, job, FLAGS.dataset, settings)
    return exit_status(results)


def run() -> None:
    """Console entry point `rmd-mannequin`."""
    run_app(main, define_flags, passthrough=engine.keep_beam_args)


if __name__ == "__main__":
    run()
