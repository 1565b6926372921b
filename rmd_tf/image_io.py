"""Reading images the way the whole project expects them: RGB float32 in [0, 1]."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from rmd_tf.errors import FormatError


def header_size(path: str | Path) -> tuple[int, int] | None:
    """(width, height) of an image file read from its header, without decoding the pixels.

    Returns None when the header cannot be read (missing, empty or not an image file); decoding
    then names the file.
    """
    limit = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # Pillow's own size check would raise before telling the size
    try:
        with Image.open(path) as image:  # lazy: reads the header only
            return image.size
    except Exception:  # Pillow raises several types (OSError, SyntaxError, struct.error) for a bad header
        return None
    finally:
        Image.MAX_IMAGE_PIXELS = limit


def read_rgb(path: str | Path) -> np.ndarray:
    """RGB float32 [H, W, 3] in [0, 1] from an 8- or 16-bit image file (alpha dropped, gray expanded).

    Raises:
        FormatError: naming the file when it is missing, empty or not an image.
    """
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FormatError(f"{path}: missing or not a readable image")
    scale = 65535.0 if image.dtype == np.uint16 else 255.0
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) / scale


# ------------------------------------------------------------- depth files
# The 16-bit PNG depth convention (KITTI, TUM, rmd-evaluate's folder benchmark): value / scale = metres.
DEPTH_PNG_SCALE = 1000.0  # millimetres
UINT16_MAX = 65535


def pfm_bytes(depth: np.ndarray) -> bytes:
    """Float [H, W] as a little-endian one-channel PFM file (rows bottom up, as the format says)."""
    depth = np.asarray(depth, "<f4")
    header = f"Pf\n{depth.shape[1]} {depth.shape[0]}\n-1.0\n".encode("ascii")
    return header + np.flipud(depth).tobytes()


def depth_png_bytes(depth: np.ndarray, scale: float = DEPTH_PNG_SCALE) -> tuple[bytes, int]:
    """Depth [H, W] as a 16-bit PNG of round(depth * scale), and how many pixels were clipped to 65535.

    0 stays 0 (unknown), as the readers take it.
    """
    values = np.rint(np.nan_to_num(np.asarray(depth, np.float64) * scale, nan=0.0, posinf=UINT16_MAX))
    clipped = int(np.count_nonzero(values > UINT16_MAX))
    ok, png = cv2.imencode(".png", np.clip(values, 0, UINT16_MAX).astype(np.uint16))
    if not ok:
        raise FormatError("cannot encode a 16-bit depth PNG")
    return png.tobytes(), clipped
