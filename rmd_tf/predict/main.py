"""`rmd-predict`: depth for an image, a folder of images, a video or every view of a manifest.

    rmd-predict --model=workspace/exports/kitti --input=photos/ --output_dir=depth/
    rmd-predict --model=workspace/exports/kitti_onnx/model.onnx --input=photo.jpg --output_dir=depth/
    rmd-predict --model=workspace/runs/kitti --input=clip.mp4 --output_dir=depth/ --median_depth=4.2
    rmd-predict --model=workspace/exports/kitti --manifest=clip_sfm/manifest.json --output_dir=depth/ --point_cloud

--model is a SavedModel from rmd-export, a training run folder (both run with TensorFlow), or an
ONNX or TFLite export (its folder or the .onnx / .tflite file itself), run with onnxruntime or
LiteRT without importing TensorFlow. For each image <name> (file name with its extension, so
a.png and a.jpg never collide) it writes <name>.npy (float32 depth [H, W]) and <name>.png (the
input beside the colour-mapped depth, near = bright, and a colour bar in the depth's units or
"relative"); a video's frames are <video name>.<frame index>; a manifest's images keep their path
under the manifest's folder. With --point_cloud, <name>.ply holds the coloured 3-D points. Depth
is relative (exp(D_rel)) unless --median_depth (μ), --sparse_depth_file (a .npy of sparse depth
samples, 0 = none; μ is their median) or --manifest (each view's own μ, from its reconstruction:
one consistent scale across a video's frames) gives the scale.

Flags, the output folder (never the input folder, inside it, or one holding an
input), image sizes (--max_image_pixels, from the header), a single image's
end (a file cut short), every sparse-depth file (read: 2-D, the image's size,
finite, >= 0) and every manifest record's values are checked before the model loads: exit 2,
nothing written. An image of a folder or manifest that cannot be read, is cut short, is too large
or (a manifest's) is not of its record's size is reported and skipped; the exit status is then 1.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
from absl import flags, logging

from rmd_tf.cli import run_app
from rmd_tf.devkits.frames import is_video, video_frame_count
from rmd_tf.errors import FormatError, InputError
from rmd_tf.export.runtime import runtime_available
from rmd_tf.image_io import DEPTH_PNG_SCALE
from rmd_tf.paths import is_url
from rmd_tf.predict import point_cloud, visualize
from rmd_tf.predict.inputs import check_output_dir, check_sparse_depth, input_files, input_images
from rmd_tf.predict.inputs import manifest_frames, manifest_views, sparse_depth_for
from rmd_tf.predict.models import check_predictor, load_predictor, model_kind, open_depth_model
from rmd_tf.predict.outputs import DEPTH_FORMATS, Progress, duration, write_outputs

__all__ = ["check_median_depth", "check_output_dir", "check_predictor", "load_predictor", "main", "run"]

FLAGS = flags.FLAGS
#: Flags that a manifest's views replace (each has its own μ and K) and that cannot be given with it.
NOT_WITH_MANIFEST = ("median_depth", "sparse_depth_file", "intrinsics", "video_fps")


def define_flags() -> None:
    flags.DEFINE_string("model", None,
                        "SavedModel folder (rmd-export) or training run folder (TensorFlow); or an ONNX or "
                        "TFLite export folder, or its .onnx / .tflite file (no TensorFlow: onnxruntime, LiteRT).")
    flags.DEFINE_string("input", None, "An image, a folder of images, or a video file (or give --manifest).")
    flags.DEFINE_string("manifest", None,
                        "A manifest (rmd-sfm, rmd-kitti, rmd-mannequin): predicts every distinct image of it, "
                        "each scaled by its own μ, with its K for --point_cloud. Instead of --input.")
    flags.DEFINE_string("output_dir", None,
                        "Where <name>.npy and <name>.png are written; not the input folder, nor inside it.")
    flags.DEFINE_multi_enum("depth_format", ["npy"], list(DEPTH_FORMATS),
                            "Depth files per image (repeat the flag for several): npy = <name>.npy float32; "
                            "png16 = <name>.depth.png, 16-bit, value = depth x --depth_png_scale (millimetres); "
                            "pfm = <name>.pfm float32. rmd-evaluate's folder benchmark reads all three.")
    flags.DEFINE_float("depth_png_scale", DEPTH_PNG_SCALE,
                       "png16: PNG value per depth unit (1000: millimetres; depth above 65.535 m is clipped "
                       "to 65535, and counted).", lower_bound=1e-9)
    flags.DEFINE_enum("visualization", "bar", ["bar", "plain", "map", "none"],
                      "<name>.png: bar = input | depth map | colour bar (in --depth_unit, or \"relative\"); "
                      "plain = input | depth map; map = the depth map alone, the image's size; none = no PNG.")
    flags.DEFINE_enum("colormap", visualize.DEFAULT_COLORMAP, sorted(visualize.COLORMAPS),
                      "Colour map of the depth picture (of inverse depth: near = bright).")
    flags.DEFINE_string("depth_unit", "",
                        "The unit on the colour bar when the depth has a scale (empty: m with --median_depth or "
                        "--sparse_depth_file and for KITTI and synthetic manifests, else \"SfM units\": a "
                        "COLMAP reconstruction's own).")
    flags.DEFINE_boolean("point_cloud", False,
                         "Also write <name>.ply: the coloured 3-D point of every pixel (binary PLY, OpenCV "
                         "camera axes: x right, y down, z forward; the depth's units).")
    flags.DEFINE_string("intrinsics", "",
                        "fx,fy,cx,cy in pixels of the input images (for --point_cloud); a manifest brings its "
                        "own. Unset: --field_of_view, with a warning.")
    flags.DEFINE_float("field_of_view", point_cloud.DEFAULT_FIELD_OF_VIEW_DEG,
                       "Horizontal field of view in degrees assumed for --point_cloud when the intrinsics are "
                       "unknown (square pixels, principal point at the centre).")
    flags.DEFINE_integer("batch_size", 4, "Images per inference batch (same-size images are batched).", lower_bound=1)
    flags.DEFINE_float("median_depth", None,
                       "μ (finite, > 0): scale the depth to real units (unset: relative depth).")
    flags.DEFINE_string("sparse_depth_file", "",
                        "A .npy [H, W] of sparse depth samples (0 = none) for every image, or a folder "
                        "of <stem>.npy files (frame_<index>.npy for a video); μ = their median.")
    flags.DEFINE_float("video_fps", 0.0, "Frames per second taken from a video (0: every frame).", lower_bound=0.0)
    flags.DEFINE_integer("max_image_pixels", 100_000_000,
                         "Larger images (width x height, read from the header) are refused before decoding.", lower_bound=1)
    flags.mark_flags_as_required(["model", "output_dir"])


def check_median_depth(mu: float | None) -> None:
    """Raises InputError unless μ is None (relative depth) or a finite number > 0."""
    if mu is not None and not (math.isfinite(mu) and mu > 0):
        raise InputError(f"--median_depth={mu}: μ must be a finite number > 0 (leave it unset for relative depth)")


def check_flags(argv) -> None:
    """Raises InputError for a flag value that cannot work, before anything runs."""
    if len(argv) > 1:
        raise InputError(f"unexpected arguments: {argv[1:]}")
    if (FLAGS.input is None) == (FLAGS.manifest is None):
        raise InputError("give exactly one of --input (an image, a folder or a video) and --manifest")
    if FLAGS.manifest is not None:
        given = [f"--{name}" for name in NOT_WITH_MANIFEST if FLAGS[name].present]
        if given:
            raise InputError(f"{', '.join(given)}: not with --manifest, whose views bring their own μ and K")
        if is_url(FLAGS.manifest):
            raise InputError(f"--manifest={FLAGS.manifest}: rmd-predict reads local manifests and images only; "
                             "copy the data set here first")
    check_median_depth(FLAGS.median_depth)
    if FLAGS.batch_size < 1:
        raise InputError(f"--batch_size={FLAGS.batch_size}: must be >= 1")
    if FLAGS.max_image_pixels < 1:
        raise InputError(f"--max_image_pixels={FLAGS.max_image_pixels}: must be >= 1")
    if not (math.isfinite(FLAGS.video_fps) and FLAGS.video_fps >= 0):
        raise InputError(f"--video_fps={FLAGS.video_fps}: must be a finite number >= 0")
    if FLAGS.intrinsics:
        point_cloud.parse_intrinsics(FLAGS.intrinsics)
    if FLAGS.depth_unit and not (FLAGS.depth_unit.strip() and FLAGS.depth_unit.isascii()
                                 and FLAGS.depth_unit.isprintable()):
        raise InputError(f"--depth_unit={FLAGS.depth_unit!r}: a short printable ASCII name such as m or mm "
                         "(the colour bar's font has no other characters)")
    if not 0 < FLAGS.field_of_view < 180:
        raise InputError(f"--field_of_view={FLAGS.field_of_view}: must lie between 0 and 180 degrees")
    kind = model_kind(FLAGS.model)
    if kind != "tensorflow" and (problem := runtime_available(kind)):
        raise InputError(f"--model={FLAGS.model}: {problem}")


def intrinsics_for(frame, warned: list[bool]) -> np.ndarray | None:
    """K [3, 3] of `frame` for --point_cloud: the manifest's, --intrinsics, or --field_of_view (warned once)."""
    if not FLAGS.point_cloud:
        return None
    if frame.K is not None:
        return frame.K
    if FLAGS.intrinsics:
        return point_cloud.intrinsics_matrix(*point_cloud.parse_intrinsics(FLAGS.intrinsics))
    if not warned[0]:
        logging.warning("--point_cloud without --intrinsics: assuming a %g° horizontal field of view, square pixels "
                        "and a centred principal point (--field_of_view); the points' shape is only as right as "
                        "that guess", FLAGS.field_of_view)
        warned[0] = True
    height, width = frame.image.shape[:2]
    return point_cloud.intrinsics_from_field_of_view(height, width, FLAGS.field_of_view)


def depth_unit(frame) -> str:
    """The colour bar's unit of `frame`'s scaled depth (--depth_unit, else the manifest's or "m")."""
    return FLAGS.depth_unit or frame.unit or "m"


def main(argv) -> int:
    check_flags(argv)
    output_dir = Path(FLAGS.output_dir)
    # A wrong input fails before the (slow) model load.
    if FLAGS.manifest is not None:
        views = manifest_views(FLAGS.manifest)
        check_output_dir(output_dir, Path(FLAGS.manifest).parent, [view.path for view in views])
        frames, total, estimated = manifest_frames(views), len(views), False
    else:
        source = Path(FLAGS.input)
        files = input_files(source)
        check_output_dir(output_dir, source, files)
        check_sparse_depth(source, files)
        video = is_video(source)
        frames = input_images(source)
        total, estimated = (video_frame_count(source, FLAGS.video_fps), True) if video else (len(files), False)
    model = open_depth_model(FLAGS.model)
    progress = Progress(total, estimated)
    done, failed, pending, clipped, warned = 0, [], [], 0, [False]

    def flush():
        nonlocal done, clipped
        if not pending:
            return
        images = np.stack([frame.image for frame, _ in pending])
        sparse = None if pending[0][1] is None else np.stack([samples for _, samples in pending])
        mu = [frame.median_depth if frame.median_depth is not None else FLAGS.median_depth for frame, _ in pending]
        depths, scales = model.predict(images, None if mu[0] is None else np.asarray(mu, np.float32), sparse)
        for (frame, _), depth in zip(pending, depths):
            unit = None if scales is None else depth_unit(frame)
            clipped += write_outputs(output_dir, frame.name, frame.image, depth, unit, intrinsics_for(frame, warned))
        done += len(pending)
        pending.clear()
        progress.update(done, len(failed))

    for frame in frames:
        sparse = None
        if frame.image is not None and FLAGS.manifest is None:
            try:
                sparse = sparse_depth_for(frame.key, frame.image.shape[:2])
            except FormatError as error:
                frame.error = str(error)
        if frame.error:
            logging.error("skipped %s", frame.error)
            failed.append(frame.error)
            continue
        if pending and (frame.image.shape != pending[0][0].image.shape or len(pending) >= FLAGS.batch_size):
            flush()
        pending.append((frame, sparse))
    flush()
    elapsed = duration(time.monotonic() - progress.start)
    print(f"{done} image(s) written to {output_dir}, {len(failed)} failed, in {elapsed}")
    if clipped:
        logging.warning("png16: %d pixels deeper than %.3f units were clipped to 65535; the .npy/.pfm keep them "
                        "(or lower --depth_png_scale)", clipped, 65535 / FLAGS.depth_png_scale)
    for error in failed:
        print(f"failed: {error}", file=sys.stderr)
    return 1 if failed or not done else 0


def run() -> None:
    """Console entry point `rmd-predict`."""
    run_app(main, define_flags)


if __name__ == "__main__":
    run()
