"""`rmd-predict`: depth for an image, a folder of images or a video.

    rmd-predict --model=workspace/exports/kitti --input=photos/ --output_dir=depth/
    rmd-predict --model=workspace/runs/kitti --input=clip.mp4 --output_dir=depth/ --median_depth=4.2

--model is a SavedModel from rmd-export or a training run folder. For each
image <name> (file name with its extension, so a.png and a.jpg never collide)
it writes <name>.npy (float32 depth [H, W]) and <name>.png (the input beside
the colour-mapped depth, near = bright); a video's frames are <video
name>.<frame index>. Depth is relative (exp(D_rel)) unless --median_depth (μ)
or --sparse_depth_file (a .npy of sparse depth samples, 0 = none; μ is their
median) gives the scale.

Flags, the output folder (never the input folder, inside it, or one holding an
input), image sizes (--max_image_pixels, from the header), a single image's
end (a file cut short) and every sparse-depth file (read: 2-D, the image's size,
finite, >= 0) are checked before the model loads: exit 2, nothing written. An
image of a folder that cannot be read, is cut short or is too large is reported
and skipped; the exit status is then 1.
"""

from __future__ import annotations

import io
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from absl import flags, logging

from rmd_tf.cli import run_app
from rmd_tf.devkits.frames import IMAGE_SUFFIXES, image_files, is_video, read_bgr, video_frames
from rmd_tf.devkits.frames import video_frame_count, video_size
from rmd_tf.errors import FormatError, InputError
from rmd_tf.fileio import write_bytes_atomic
from rmd_tf.image_io import DEPTH_PNG_SCALE, depth_png_bytes, header_size, pfm_bytes, read_sparse_depth
from rmd_tf.image_io import require_complete_image
from rmd_tf.paths import as_path
from rmd_tf.run_dir import FLAGS_FILE, RunDir

FLAGS = flags.FLAGS
# --depth_format -> the depth file's name after <name>.
DEPTH_FORMATS = {"npy": ".npy", "png16": ".depth.png", "pfm": ".pfm"}
PROGRESS_SECONDS = 5.0


def define_flags() -> None:
    flags.DEFINE_string("model", None, "SavedModel folder (rmd-export) or training run folder.")
    flags.DEFINE_string("input", None, "An image, a folder of images, or a video file.")
    flags.DEFINE_string("output_dir", None,
                        "Where <name>.npy and <name>.png are written; not the input folder, nor inside it.")
    flags.DEFINE_multi_enum("depth_format", ["npy"], list(DEPTH_FORMATS),
                            "Depth files per image (repeat the flag for several): npy = <name>.npy float32; "
                            "png16 = <name>.depth.png, 16-bit, value = depth x --depth_png_scale (millimetres); "
                            "pfm = <name>.pfm float32. rmd-evaluate's folder benchmark reads all three.")
    flags.DEFINE_float("depth_png_scale", DEPTH_PNG_SCALE,
                       "png16: PNG value per depth unit (1000: millimetres; depth above 65.535 m is clipped "
                       "to 65535, and counted).", lower_bound=1e-9)
    flags.DEFINE_integer("batch_size", 4, "Images per inference batch (same-size images are batched).", lower_bound=1)
    flags.DEFINE_float("median_depth", None,
                       "μ (finite, > 0): scale the depth to real units (unset: relative depth).")
    flags.DEFINE_string("sparse_depth_file", "",
                        "A .npy [H, W] of sparse depth samples (0 = none) for every image, or a folder "
                        "of <stem>.npy files (frame_<index>.npy for a video); μ = their median.")
    flags.DEFINE_float("video_fps", 0.0, "Frames per second taken from a video (0: every frame).", lower_bound=0.0)
    flags.DEFINE_integer("max_image_pixels", 100_000_000,
                         "Larger images (width x height, read from the header) are refused before decoding.", lower_bound=1)
    flags.mark_flags_as_required(["model", "input", "output_dir"])


def check_median_depth(mu: float | None) -> None:
    """Raises InputError unless μ is None (relative depth) or a finite number > 0."""
    if mu is not None and not (math.isfinite(mu) and mu > 0):
        raise InputError(f"--median_depth={mu}: μ must be a finite number > 0 (leave it unset for relative depth)")


def check_flags(argv) -> None:
    """Raises InputError for a flag value that cannot work, before anything runs."""
    if len(argv) > 1:
        raise InputError(f"unexpected arguments: {argv[1:]}")
    check_median_depth(FLAGS.median_depth)
    if FLAGS.batch_size < 1:
        raise InputError(f"--batch_size={FLAGS.batch_size}: must be >= 1")
    if FLAGS.max_image_pixels < 1:
        raise InputError(f"--max_image_pixels={FLAGS.max_image_pixels}: must be >= 1")
    if not (math.isfinite(FLAGS.video_fps) and FLAGS.video_fps >= 0):
        raise InputError(f"--video_fps={FLAGS.video_fps}: must be a finite number >= 0")


def load_predictor(path: str | Path, checkpoint: str | None = None):
    """The serving module: a loaded SavedModel, or a run's checkpoint wrapped the same way.

    Args:
        path: a SavedModel folder (saved_model.pb) or a training run folder (flags.json).
        checkpoint: with a run folder, a checkpoint prefix (default: the run's latest).
    """
    path = as_path(path)  # a local folder, or a run in a bucket (gs://...)
    if not path.exists():
        raise FormatError(f"{path}: no such model folder")
    saved_model = (path / "saved_model.pb").is_file()
    if not saved_model and not RunDir(path).is_run():
        raise FormatError(f"{path}: neither a SavedModel (saved_model.pb) nor a training run ({FLAGS_FILE})")
    # TensorFlow is imported once the inputs are checked, so `--help` and bad input are instant.
    from rmd_tf.export.saved_model import DepthExport, load_saved_model  # noqa: PLC0415

    if saved_model:
        return load_saved_model(path)  # a damaged file is refused by name
    from rmd_tf.train.restore import load_trained_model  # noqa: PLC0415

    model, config = load_trained_model(path, checkpoint)
    return DepthExport(model, config.data.pipeline.height, config.data.pipeline.width)


def check_predictor(module) -> None:
    for name in ("serve_float", "serve_uint8", "with_median_depth", "with_sparse_depth"):
        if not hasattr(module, name):
            raise FormatError(f"the model has no {name} signature: not an rmd-export SavedModel")


def size_problem(path: Path) -> str:
    """Why an image or video is too large to decode ("" when it is not), from its header."""
    size = video_size(path) if is_video(path) else header_size(path)
    if size is None or size[0] * size[1] <= FLAGS.max_image_pixels:
        return ""
    return (f"{path}: {size[0]}x{size[1]} pixels ({size[0] * size[1] / 1e6:.0f} MP) is over "
            f"--max_image_pixels={FLAGS.max_image_pixels}")


def input_files(source: Path) -> list[Path]:
    """The image files to predict (a video is [source]); checked before the model loads.

    Raises:
        FormatError: the input does not exist, is a folder without images, is an image or a video
            over --max_image_pixels, is an image cut short, or is a video whose first frame cannot
            be read.
    """
    if source.is_dir():
        files = image_files(source)
        if not files:
            raise FormatError(f"{source}: no images ({', '.join(IMAGE_SUFFIXES)})")
        return files
    if source.is_file():
        if problem := size_problem(source):
            raise FormatError(problem)
        if is_video(source):
            next(video_frames(source, 0.0), None)  # raises FormatError for an unreadable video
        else:
            require_complete_image(source)
        return [source]
    raise FormatError(f"{source}: no such image, folder or video")


def check_output_dir(output_dir: Path, source: Path, files: list[Path]) -> None:
    """Refuses an output folder where the outputs would replace or mix with the inputs.

    The visualisations are .png files: in the input folder they could overwrite an input and a
    rerun would read them as inputs.

    Raises:
        InputError: `output_dir` is a file, the input folder, inside it, or holds an input file.
    """
    if output_dir.exists() and not output_dir.is_dir():
        raise InputError(f"--output_dir={output_dir}: exists and is not a folder")
    out = output_dir.resolve()
    if source.is_dir() and out.is_relative_to(source.resolve()):
        where = "is the input folder" if out == source.resolve() else "is inside the input folder"
        raise InputError(f"--output_dir={output_dir} {where} {source}: choose a folder apart from the inputs")
    for path in files:
        if out in (path.absolute().parent.resolve(), path.resolve().parent):
            raise InputError(f"--output_dir={output_dir} holds the input {path}: "
                             "choose a folder apart from the inputs")


def sparse_depth_keys(source: Path, files: list[Path]) -> list[str]:
    """The file stems looked up in a sparse-depth folder, one per image or video frame."""
    if is_video(source):
        return [f"frame_{index:06d}" for index, _ in video_frames(source, FLAGS.video_fps)]
    return [path.stem for path in files]


def check_sparse_depth(source: Path, files: list[Path]) -> None:
    """Reads every sparse-depth file and checks it against its image's size (from the header).

    Raises:
        FormatError: --sparse_depth_file is missing, is a folder lacking an input's file (or
            whose stems are ambiguous), or names a file `read_sparse_depth` refuses.
    """
    if not FLAGS.sparse_depth_file:
        return
    folder = Path(FLAGS.sparse_depth_file)
    if not folder.exists():
        raise FormatError(f"{folder}: no such sparse-depth file or folder")
    video = is_video(source)
    sizes = {source.name: video_size(source)} if video else {path.name: header_size(path) for path in files}
    shapes = {name: (size[1], size[0]) for name, size in sizes.items() if size is not None}  # (H, W)
    if not folder.is_dir():
        shape = read_sparse_depth(folder).shape
        for name, size in shapes.items():
            if size != shape:
                raise FormatError(f"{folder}: sparse depth is {shape}, the image {name} is {size}")
        return
    keys = sparse_depth_keys(source, files)
    shared = sorted({key for key in keys if keys.count(key) > 1})
    if shared:
        raise FormatError(f"{folder}: inputs share the stem(s) {', '.join(shared)}: whose <stem>.npy is which "
                          "is ambiguous; rename them")
    missing = [key for key in keys if not (folder / f"{key}.npy").is_file()]
    if missing:
        listed = ", ".join(f"{key}.npy" for key in missing[:10]) + (", ..." if len(missing) > 10 else "")
        raise FormatError(f"{folder}: no sparse depth for {len(missing)} of {len(keys)} input(s): {listed}")
    for key, name in zip(keys, [source.name] * len(keys) if video else [path.name for path in files]):
        read_sparse_depth(folder / f"{key}.npy", shapes.get(name))


@dataclass
class Frame:
    """One image to predict: its output name, its sparse-depth stem, and the pixels or why not."""

    name: str  # outputs are <name>.npy and <name>.png
    key: str
    image: np.ndarray | None  # RGB uint8 [H, W, 3]
    error: str = ""


def input_images(source: Path) -> Iterator[Frame]:
    """Every input image or video frame; one that cannot be read or is too large has an error."""
    if is_video(source):
        for index, frame in video_frames(source, FLAGS.video_fps):
            rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            yield Frame(f"{source.name}.{index:06d}", f"frame_{index:06d}", rgb)
        return
    for path in input_files(source):
        if problem := size_problem(path):
            yield Frame(path.name, path.stem, None, problem)
            continue
        try:
            image = read_bgr(path)  # refuses a file cut short
        except FormatError as error:
            yield Frame(path.name, path.stem, None, str(error))
        else:
            yield Frame(path.name, path.stem, cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def sparse_depth_for(key: str, shape: tuple[int, int]) -> np.ndarray | None:
    """The sparse depth samples [H, W] of one image, or None without --sparse_depth_file.

    Raises:
        FormatError: the file changed since `check_sparse_depth` and `read_sparse_depth` refuses it.
    """
    if not FLAGS.sparse_depth_file:
        return None
    path = Path(FLAGS.sparse_depth_file)
    return read_sparse_depth(path / f"{key}.npy" if path.is_dir() else path, shape)


def predict_batch(module, images: np.ndarray, sparse: list[np.ndarray | None]) -> np.ndarray:
    """Depth [B, H, W] of a batch of same-size RGB uint8 images (and their sparse depth or None)."""
    import tensorflow as tf  # noqa: PLC0415  (loaded already by `load_predictor`)

    floats = tf.constant(images.astype(np.float32) / 255.0)
    if sparse[0] is not None:
        out = module.with_sparse_depth(floats, tf.constant(np.stack(sparse)))["depth"]
    elif FLAGS.median_depth is not None:
        out = module.with_median_depth(floats, tf.fill([len(sparse)], float(FLAGS.median_depth)))["depth"]
    else:
        out = module.serve_float(floats)["relative_depth"]
    return out.numpy()[..., 0]


def colour_depth(depth: np.ndarray) -> np.ndarray:
    """BGR colour map of inverse depth (near = bright), normalised per image."""
    inverse = 1.0 / np.maximum(depth, 1e-6)
    low, high = np.percentile(inverse, [1, 99])
    scaled = np.clip((inverse - low) / max(high - low, 1e-12), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)


def write_outputs(output_dir: Path, name: str, image: np.ndarray, depth: np.ndarray) -> int:
    """Writes <name>.png (the image beside its colour-mapped depth) and the --depth_format files,
    each atomically.

    Returns:
        The pixels clipped in the 16-bit PNG (0 without png16).

    Raises:
        FormatError: naming the folder when a file cannot be written (full disk, permissions).
    """
    side_by_side = np.concatenate([cv2.cvtColor(image, cv2.COLOR_RGB2BGR), colour_depth(depth)], axis=1)
    ok, png = cv2.imencode(".png", side_by_side)
    if not ok:
        raise FormatError(f"cannot encode {name}.png")
    files, clipped = {f"{name}.png": png.tobytes()}, 0
    for kind in dict.fromkeys(FLAGS.depth_format):
        if kind == "npy":
            buffer = io.BytesIO()
            np.save(buffer, depth.astype(np.float32))
            files[f"{name}{DEPTH_FORMATS[kind]}"] = buffer.getvalue()
        elif kind == "png16":
            files[f"{name}{DEPTH_FORMATS[kind]}"], clipped = depth_png_bytes(depth, FLAGS.depth_png_scale)
        else:
            files[f"{name}{DEPTH_FORMATS[kind]}"] = pfm_bytes(depth)
    try:
        output_dir.mkdir(parents=True, exist_ok=True)  # only once there is something to write
        for file_name, content in files.items():
            write_bytes_atomic(output_dir / file_name, content)
    except OSError as error:
        raise FormatError(f"{output_dir}: cannot write the outputs of {name}: {error}") from error
    return clipped


def duration(seconds: float) -> str:
    minutes, seconds = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min" if hours else f"{minutes} min {seconds:02d} s" if minutes else f"{seconds} s"


class Progress:
    """Prints `done/total, time per image, time left` after the first batch, then every PROGRESS_SECONDS."""

    def __init__(self, total: int, estimated: bool):
        self.total, self.estimated = total, estimated
        self.start, self.last = time.monotonic(), -math.inf

    def update(self, done: int, failed: int) -> None:
        now = time.monotonic()
        if now - self.last < PROGRESS_SECONDS:
            return
        self.last = now
        per_image = (now - self.start) / max(done + failed, 1)
        left = max(self.total - done - failed, 0) * per_image
        about = "about " if self.estimated else ""
        print(f"{done + failed}/{about}{self.total} images ({failed} failed), {per_image:.2f} s/image, "
              f"about {duration(left)} left", flush=True)


def main(argv) -> int:
    check_flags(argv)
    source, output_dir = Path(FLAGS.input), Path(FLAGS.output_dir)
    files = input_files(source)  # a wrong input fails before the (slow) model load
    check_output_dir(output_dir, source, files)
    check_sparse_depth(source, files)
    module = load_predictor(FLAGS.model)
    check_predictor(module)
    video = is_video(source)
    progress = Progress(video_frame_count(source, FLAGS.video_fps) if video else len(files), estimated=video)
    done, failed, pending, clipped = 0, [], [], 0

    def flush():
        nonlocal done, clipped
        if pending:
            depths = predict_batch(module, np.stack([f.image for f, _ in pending]), [s for _, s in pending])
            for (frame, _), depth in zip(pending, depths):
                clipped += write_outputs(output_dir, frame.name, frame.image, depth)
            done += len(pending)
            pending.clear()
            progress.update(done, len(failed))

    for frame in input_images(source):
        if frame.image is not None:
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
