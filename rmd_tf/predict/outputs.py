"""What `rmd-predict` writes per image, each file atomically, and its progress line.

<name>.png          the picture (--visualization: input | depth map | colour bar, input | depth
                    map, or the map alone), colour map --colormap, near = bright
<name>.npy ...      the depth (--depth_format: npy, png16, pfm)
<name>.ply          with --point_cloud: the coloured 3-D points (`rmd_tf.predict.point_cloud`)
"""

from __future__ import annotations

import io
import math
import time
from pathlib import Path

import cv2
import numpy as np
from absl import flags

from rmd_tf.errors import FormatError
from rmd_tf.fileio import write_bytes_atomic
from rmd_tf.image_io import depth_png_bytes, pfm_bytes
from rmd_tf.predict.point_cloud import point_cloud_ply
from rmd_tf.predict.visualize import depth_picture

FLAGS = flags.FLAGS
# --depth_format -> the depth file's name after <name>.
DEPTH_FORMATS = {"npy": ".npy", "png16": ".depth.png", "pfm": ".pfm"}
PROGRESS_SECONDS = 5.0


def output_files(name: str, image: np.ndarray, depth: np.ndarray, unit: str | None,
                 K: np.ndarray | None) -> tuple[dict[str, bytes], int]:
    """The files of one image: {file name: bytes}, and the pixels clipped in the 16-bit PNG.

    Args:
        image: RGB uint8 [H, W, 3]; depth: [H, W].
        unit: the depth's unit for the colour bar, None for relative depth.
        K: [3, 3] intrinsics at the image's size, needed with --point_cloud.
    """
    files, clipped = {}, 0
    if FLAGS.visualization != "none":
        ok, png = cv2.imencode(".png", depth_picture(image, depth, FLAGS.colormap, unit, FLAGS.visualization))
        if not ok:
            raise FormatError(f"cannot encode {name}.png")
        files[f"{name}.png"] = png.tobytes()
    for kind in dict.fromkeys(FLAGS.depth_format):
        if kind == "npy":
            buffer = io.BytesIO()
            np.save(buffer, depth.astype(np.float32))
            files[f"{name}{DEPTH_FORMATS[kind]}"] = buffer.getvalue()
        elif kind == "png16":
            files[f"{name}{DEPTH_FORMATS[kind]}"], clipped = depth_png_bytes(depth, FLAGS.depth_png_scale)
        else:
            files[f"{name}{DEPTH_FORMATS[kind]}"] = pfm_bytes(depth)
    if FLAGS.point_cloud:
        files[f"{name}.ply"] = point_cloud_ply(image, depth, K)
    return files, clipped


def write_outputs(output_dir: Path, name: str, image: np.ndarray, depth: np.ndarray, unit: str | None = None,
                  K: np.ndarray | None = None) -> int:
    """Writes `output_files` under `output_dir` (a manifest's name may hold sub-folders).

    Returns:
        The pixels clipped in the 16-bit PNG (0 without png16).

    Raises:
        FormatError: naming the folder when a file cannot be written (full disk, permissions).
    """
    files, clipped = output_files(name, image, depth, unit, K)
    try:
        for file_name, content in files.items():
            target = output_dir / file_name
            target.parent.mkdir(parents=True, exist_ok=True)  # only once there is something to write
            write_bytes_atomic(target, content)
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
