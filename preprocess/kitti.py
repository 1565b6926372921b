"""KITTI raw stereo -> μ per image from calibrated triangulation -> manifest of left/right pairs.

    python -m preprocess.kitti --kitti_root=workspace/datasets/kitti_raw \\
        --split_file=splits/eigen_train_files.txt --output_dir=workspace/manifests/kitti

--kitti_root holds the raw data as distributed: <date>/calib_cam_to_cam.txt and
<date>/<date>_drive_NNNN_sync/image_02|image_03/data/NNNNNNNNNN.png. The split
file has one frame per line, `<date>/<drive> <frame index> <l|r>` (the Eigen
split files in Monodepth2's format, or the Eigen path form: `rmd_tf.devkits.kitti`);
a frame listed for either side, or twice, is used once. Without it every frame of
every drive is used.
Each drive is a scene. The calibration gives the rectified K of cameras 02/03
and their pose; SIFT features matched along rectified rows are triangulated, and
μ of each image is the median depth of those points in its camera.

The images stay where they are: <output_dir>/kitti_raw is a symbolic link to
--kitti_root and the manifest refers to the images through it.
"""

from __future__ import annotations

from pathlib import Path

from absl import flags, logging

from preprocess import shared_flags
from preprocess.median_depth import median_depth
from preprocess import engine
from preprocess.runner import SceneResult, exit_status, link_root
from preprocess.triangulation import calibrated_pair_points
from rmd_tf.cli import run_app
from rmd_tf.data.manifest import PairRecord
from rmd_tf.devkits.kitti import (
    LEFT_CAMERA,
    RIGHT_CAMERA,
    frame_path,
    frames_by_drive,
    image_folder,
    read_split,
    stereo_frames,
)
from rmd_tf.devkits.kitti_calibration import CAM_TO_CAM, read_kitti_stereo
from rmd_tf.errors import FormatError
from rmd_tf.image_io import read_rgb

FLAGS = flags.FLAGS
LINK_NAME = "kitti_raw"
PROGRESS_EVERY = 50


def define_flags() -> None:
    flags.DEFINE_string("kitti_root", None, "KITTI raw data root (folders named by date).")
    flags.DEFINE_string("split_file", "",
                        "Frames to use, one '<date>/<drive> <index> <l|r>' per line; empty: all frames.")
    flags.DEFINE_string("image_ext", ".png", "Image file extension (.png as distributed, .jpg if converted).")
    flags.DEFINE_float("max_epipolar_px", 1.0,
                       "Matches further than this from the epipolar line (the rectified row) are dropped.", lower_bound=0.0)
    shared_flags.define_output_flags("kitti")
    shared_flags.define_median_depth_flags()
    shared_flags.define_engine_flags()
    flags.mark_flags_as_required(["kitti_root", "output_dir"])


def process_drive(drive: str, root: Path, indices: list[int]) -> SceneResult:
    """μ for the left and right image of every listed frame of one drive."""
    date = drive.split("/")[0]
    calibration = read_kitti_stereo(root / date / CAM_TO_CAM)
    result = SceneResult(drive.replace("/", "__"), num_images=2 * len(indices))
    for count, index in enumerate(indices, 1):
        relative = [frame_path(drive, image_folder(camera), index, FLAGS.image_ext)
                    for camera in (LEFT_CAMERA, RIGHT_CAMERA)]
        try:
            left, right = (read_rgb(root / path) for path in relative)
        except FormatError as error:
            result.dropped[relative[0]] = str(error)
            continue
        if left.shape != right.shape:
            result.dropped[relative[0]] = f"left {left.shape} and right {right.shape} differ in size"
            continue
        points = calibrated_pair_points(
            left,
            right,
            calibration.K_left,
            calibration.K_right,
            calibration.T_right_from_left,
            max_epipolar_px=FLAGS.max_epipolar_px,
            max_reprojection_px=FLAGS.max_reprojection_error,
        )
        mu_left = median_depth(points.depth1, min_points=FLAGS.min_points)
        mu_right = median_depth(points.depth2, min_points=FLAGS.min_points)
        result.num_points[relative[0]] = mu_left.num_points
        if mu_left.value is None or mu_right.value is None:
            result.dropped[relative[0]] = mu_left.reason or mu_right.reason
            continue
        result.num_used += 2
        result.pairs.append(
            PairRecord(
                scene=drive,
                image1=f"{LINK_NAME}/{relative[0]}",
                image2=f"{LINK_NAME}/{relative[1]}",
                K1=calibration.K_left,
                K2=calibration.K_right,
                T_2_from_1=calibration.T_right_from_left,
                median_depth1=mu_left.value,
                median_depth2=mu_right.value,
                height=left.shape[0],
                width=left.shape[1],
                dataset=FLAGS.dataset,
                num_points1=mu_left.num_points,
                num_points2=mu_right.num_points,
            )
        )
        if count % PROGRESS_EVERY == 0:
            logging.info("  %s: %d/%d frames", drive, count, len(indices))
    if not result.pairs:
        result.status, result.reason = "failed", "no frame got a median depth"
    return result


def main(argv) -> int:
    del argv
    root = Path(FLAGS.kitti_root)
    if not root.is_dir():
        raise FormatError(f"{root}: KITTI root does not exist")
    if FLAGS.split_file:
        frames = frames_by_drive(read_split(Path(FLAGS.split_file), allow_repeats=True))
    else:
        frames = stereo_frames(root, FLAGS.image_ext)
    if not frames:
        raise FormatError(f"{root}: no drive with image_02 and image_03 frames")
    output_dir = Path(FLAGS.output_dir)
    link_root(output_dir, root, LINK_NAME)
    logging.info("%d drive(s), %d frame(s)", len(frames), sum(map(len, frames.values())))
    units = {drive.replace("/", "__"): (drive, frames[drive]) for drive in frames}
    settings = shared_flags.engine_settings()
    job = engine.job_spec("preprocess.kitti", "process_unit", output_dir, settings)
    results = engine.run_units(units, job, FLAGS.dataset, settings)
    return exit_status(results)


def process_unit(scene: str, scene_dir: Path, payload: tuple[str, list[int]]) -> SceneResult:
    """One unit of the job (`preprocess.engine`): a drive and its frame indices."""
    del scene, scene_dir
    drive, indices = payload
    return process_drive(drive, Path(FLAGS.kitti_root), indices)


def run() -> None:
    """Console entry point `rmd-kitti`."""
    run_app(main, define_flags, passthrough=engine.keep_beam_args)


if __name__ == "__main__":
    run()
