"""`rmd-predict`: depth for an image, a folder of images or a video.

    rmd-predict --model=workspace/exports/kitti --input=photos/ --output_dir=depth/
    rmd-predict --model=workspace/runs/kitti --input=clip.mp4 --output_dir=depth/ --median_depth=4.2

--model is a SavedModel from rmd-export or a training run folder. For each
image <stem> it writes <stem>.npy (float32 depth [H, W]) and <stem>.png (the
input beside the colour-mapped depth, near = bright). Depth is relative
(exp(D_rel)) unless --median_depth (μ) or --sparse_depth_file (a .npy of
sparse depth samples, 0 = none; μ is their median) gives the scale.
A file that cannot be read is reported and skipped; the exit status is then 1.
"""

from __future__ import annotations

import io
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import tensorflow as tf
from absl import flags, logging

from rmd_tf.cli import run_app
from rmd_tf.devkits.frames import IMAGE_SUFFIXES, image_files, is_video, video_frames
from rmd_tf.errors import FormatError, InputError
from rmd_tf.fileio import write_bytes_atomic
from rmd_tf.run_dir import FLAGS_FILE, RunDir

FLAGS = flags.FLAGS


def define_flags() -> None:
    flags.DEFINE_string("model", None, "SavedModel folder (rmd-export) or training run folder.")
    flags.DEFINE_string("input", None, "An image, a folder of images, or a video file.")
    flags.DEFINE_string("output_dir", None, "Where <stem>.npy and <stem>.png are written.")
    flags.DEFINE_integer("batch_size", 4, "Images per inference batch (same-size images are batched).")
    flags.DEFINE_float("median_depth", 0.0, "μ: scale the depth to real units (0: relative depth).")
    flags.DEFINE_string("sparse_depth_file", "",
                        "A .npy [H, W] of sparse depth samples (0 = none) for a single image, or a folder "
                        "of <stem>.npy files; μ = their median.")
    flags.DEFINE_float("video_fps", 0.0, "Frames per second taken from a video (0: every frame).")
    flags.mark_flags_as_required(["model", "input", "output_dir"])


def load_predictor(path: str | Path, checkpoint: str | None = None):
    """The serving module: a loaded SavedModel, or a run's checkpoint wrapped the same way.

    Args:
        path: a SavedModel folder (saved_model.pb) or a training run folder (flags.json).
        checkpoint: with a run folder, a checkpoint prefix (default: the run's latest).
    """
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: no such model folder")
    if (path / "saved_model.pb").is_file():
        try:
            return tf.saved_model.load(str(path))
        except Exception as error:  # TensorFlow raises several types for a bad SavedModel
            raise FormatError(f"{path}: cannot load the SavedModel: {error}") from error
    from rmd_tf.export.saved_model import DepthExport
    from rmd_tf.train.restore import load_trained_model

    if not RunDir(path).is_run():
        raise FormatError(f"{path}: neither a SavedModel (saved_model.pb) nor a training run ({FLAGS_FILE})")
    model, config = load_trained_model(path, checkpoint)
    return DepthExport(model, config.data.pipeline.height, config.data.pipeline.width)


def check_predictor(module) -> None:
    for name in ("serve_float", "serve_uint8", "with_median_depth", "with_sparse_depth"):
        if not hasattr(module, name):
            raise FormatError(f"the model has no {name} signature: not an rmd-export SavedModel")


def input_files(source: Path) -> list[Path]:
    """The image files to predict (a video is [source]); checked before the model loads.

    Raises:
        FormatError: the input does not exist, is a folder without images, or is a video
            whose first frame cannot be read.
    """
    if source.is_dir():
        files = image_files(source)
        if not files:
            raise FormatError(f"{source}: no images ({', '.join(IMAGE_SUFFIXES)})")
        return files
    if source.is_file():
        if is_video(source):
            next(video_frames(source, 0.0), None)  # raises FormatError for an unreadable video
        return [source]
    raise FormatError(f"{source}: no such image, folder or video")


def input_images(source: Path) -> Iterator[tuple[str, np.ndarray | None, str]]:
    """(stem, RGB uint8 image or None, error) for every input image or video frame."""
    if is_video(source):
        for index, frame in video_frames(source, FLAGS.video_fps):
            yield f"frame_{index:06d}", cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), ""
        return
    for path in input_files(source):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.stat().st_size else None
        if image is None:
            yield path.stem, None, f"{path}: not a readable image"
        else:
            yield path.stem, cv2.cvtColor(image, cv2.COLOR_BGR2RGB), ""


def sparse_depth_for(stem: str, shape: tuple[int, int]) -> np.ndarray | None:
    if not FLAGS.sparse_depth_file:
        return None
    path = Path(FLAGS.sparse_depth_file)
    path = path / f"{stem}.npy" if path.is_dir() else path
    try:
        samples = np.load(path).astype(np.float32)
    except (OSError, ValueError) as error:
        raise FormatError(f"{path}: cannot read sparse depth: {error}") from error
    if samples.shape != shape:
        raise FormatError(f"{path}: sparse depth is {samples.shape}, the image is {shape}")
    if not np.any(samples > 0):
        raise FormatError(f"{path}: no positive depth sample")
    return samples


def predict_batch(module, images: np.ndarray, stems: list[str]) -> np.ndarray:
    """Depth [B, H, W] of a batch of same-size RGB uint8 images."""
    floats = tf.constant(images.astype(np.float32) / 255.0)
    sparse = [sparse_depth_for(stem, images.shape[1:3]) for stem in stems]
    if sparse[0] is not None:
        out = module.with_sparse_depth(floats, tf.constant(np.stack(sparse)))["depth"]
    elif FLAGS.median_depth > 0:
        out = module.with_median_depth(floats, tf.fill([len(stems)], float(FLAGS.median_depth)))["depth"]
    else:
        out = module.serve_float(floats)["relative_depth"]
    return out.numpy()[..., 0]


def colour_depth(depth: np.ndarray) -> np.ndarray:
    """BGR colour map of inverse depth (near = bright), normalised per image."""
    inverse = 1.0 / np.maximum(depth, 1e-6)
    low, high = np.percentile(inverse, [1, 99])
    scaled = np.clip((inverse - low) / max(high - low, 1e-12), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)


def write_outputs(output_dir: Path, stem: str, image: np.ndarray, depth: np.ndarray) -> None:
    buffer = io.BytesIO()
    np.save(buffer, depth.astype(np.float32))
    write_bytes_atomic(output_dir / f"{stem}.npy", buffer.getvalue())
    side_by_side = np.concatenate([cv2.cvtColor(image, cv2.COLOR_RGB2BGR), colour_depth(depth)], axis=1)
    ok, png = cv2.imencode(".png", side_by_side)
    if not ok:
        raise FormatError(f"cannot encode {stem}.png")
    write_bytes_atomic(output_dir / f"{stem}.png", png.tobytes())


def main(argv) -> int:
    if len(argv) > 1:
        raise InputError(f"unexpected arguments: {argv[1:]}")
    if FLAGS.median_depth < 0:
        raise InputError("--median_depth must be > 0 (or 0 for relative depth)")
    input_files(Path(FLAGS.input))  # a wrong input fails before the (slow) model load
    module = load_predictor(FLAGS.model)
    check_predictor(module)
    output_dir = Path(FLAGS.output_dir)
    done, failed, pending = 0, [], []

    def flush():
        nonlocal done
        if pending:
            output_dir.mkdir(parents=True, exist_ok=True)  # only once there is something to write
            depths = predict_batch(module, np.stack([p[1] for p in pending]), [p[0] for p in pending])
            for (stem, image), depth in zip(pending, depths):
                write_outputs(output_dir, stem, image, depth)
            done += len(pending)
            logging.info("%d image(s) done", done)
            pending.clear()

    for stem, image, error in input_images(Path(FLAGS.input)):
        if image is None:
            logging.error("skipped %s", error)
            failed.append(error)
            continue
        if pending and (image.shape != pending[0][1].shape or len(pending) >= FLAGS.batch_size):
            flush()
        pending.append((stem, image))
    flush()
    print(f"{done} image(s) written to {output_dir}, {len(failed)} failed")
    for error in failed:
        print(f"failed: {error}", file=sys.stderr)
    return 1 if failed or not done else 0


def run() -> None:
    """Console entry point `rmd-predict`."""
    run_app(main, define_flags)


if __name__ == "__main__":
    run()
