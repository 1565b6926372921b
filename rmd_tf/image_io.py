"""Reading images the way the whole project expects them: RGB float32 in [0, 1], and whole.

OpenCV decodes a JPEG cut short into grey rows with only a libjpeg warning on stderr, so every
reader of the project also checks that the file is whole (`incomplete_image`): by its end marker
for JPEG and PNG (a few small reads), by a full Pillow decode for the other formats.
"""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from rmd_tf.errors import FormatError
from rmd_tf.paths import RemotePath, as_path

JPEG_START, JPEG_END = b"\xff\xd8", b"\xff\xd9"  # SOI and EOI markers
JPEG_START_OF_SCAN = 0xDA  # the SOS marker's second byte: entropy-coded data follows its header
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_END = b"IEND\xaeB`\x82"  # the IEND chunk's type and CRC (after its length, 0): the file's last chunk
_NO_LENGTH_MARKERS = frozenset({0x01, *range(0xD0, 0xD8)})  # TEM and RST0-7 carry no segment length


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


def incomplete_image(path: str | os.PathLike, decode: bool = True) -> str:
    """Why the image file at `path` is cut short, or "" when it is whole (or cannot be opened:
    its reader names that).

    JPEG: an end-of-image marker (FF D9) after the start of scan, found by walking the header's
    segments, so the end of an EXIF thumbnail does not count and data after the image (a motion
    photo's video) does not matter; entropy-coded data never holds FF D9. PNG: the IEND chunk.
    Both read the file's last bytes, and the rest only when those are not the marker. Another
    format Pillow knows is decoded in full with `decode` (else passed); one it does not is passed.
    """
    file = as_path(path)
    try:
        with file.open("rb") as handle:
            head = handle.read(8)
            size = file.stat_size() if isinstance(file, RemotePath) else os.fstat(handle.fileno()).st_size
            if head[:2] == JPEG_START:
                problem = _jpeg_problem(handle, size)
            elif head == PNG_SIGNATURE:
                problem = _png_problem(handle, size)
            else:
                problem = None
    except OSError:
        return ""
    if problem is None and decode:  # another format, or a JPEG of a structure not walked here
        return _decode_problem(io.BytesIO(file.read_bytes()) if isinstance(file, RemotePath) else path)
    return problem or ""


def _jpeg_problem(handle, size: int) -> str | None:
    """The JPEG's problem, "" when whole, None when its header is not one walked here."""
    position = 2
    while True:
        handle.seek(position)
        segment = handle.read(4)
        if len(segment) < 4:
            return "truncated JPEG: the file ends inside its header"
        if segment[0] != 0xFF or segment[1] in (0xD8, 0xD9):
            return None  # bytes between segments or an image without a scan: Pillow judges
        if segment[1] == 0xFF:  # a fill byte before a marker
            position += 1
        elif segment[1] == JPEG_START_OF_SCAN:
            break
        else:
            position += 2 if segment[1] in _NO_LENGTH_MARKERS else 2 + int.from_bytes(segment[2:], "big")
    handle.seek(size - 2)
    if handle.read(2) == JPEG_END:
        return ""
    handle.seek(position + 2)
    if JPEG_END in handle.read():
        return ""
    return "truncated JPEG: no end-of-image marker (FF D9) after the image data"


def _png_problem(handle, size: int) -> str:
    handle.seek(max(size - len(PNG_END), 0))
    if handle.read() == PNG_END:
        return ""
    handle.seek(len(PNG_SIGNATURE))
    return "" if PNG_END in handle.read() else "truncated PNG: no IEND chunk after the image data"


def _decode_problem(path: str | os.PathLike | io.BytesIO) -> str:
    limit = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # the tools check sizes from the header themselves
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow warns about a TIFF's broken EXIF before it fails
            with Image.open(path) as image:
                image.load()  # raises on data cut short (Image.LOAD_TRUNCATED_IMAGES is False)
    except (UnidentifiedImageError, OSError) as error:
        if isinstance(error, UnidentifiedImageError) or error.filename is not None:
            return ""  # not Pillow's format, or not openable: the reader says what it is
        return f"does not decode completely ({error})"
    except Exception as error:  # noqa: BLE001  (Pillow's plug-ins raise several types for bad data)
        return f"does not decode completely ({type(error).__name__}: {error})"
    finally:
        Image.MAX_IMAGE_PIXELS = limit
    return ""


def require_complete_image(path: str | os.PathLike) -> None:
    """Raises FormatError naming `path` when the image file is cut short (`incomplete_image`)."""
    if problem := incomplete_image(path):
        raise FormatError(f"{path}: {problem}")


def read_rgb(path: str | Path) -> np.ndarray:
    """RGB float32 [H, W, 3] in [0, 1] from an 8- or 16-bit image file (alpha dropped, gray expanded).

    Raises:
        FormatError: naming the file when it is missing, empty, not an image or cut short.
    """
    require_complete_image(path)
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


def read_sparse_depth(path: str | os.PathLike, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Sparse depth samples float32 [H, W] from a .npy file (0 = no sample at that pixel).

    Args:
        shape: (H, W) of the image the samples belong to; None: any 2-D shape.

    Raises:
        FormatError: naming the file when it does not load as a numeric array, is not 2-D (of
            `shape`), holds a non-finite or negative value, or has no positive sample.
    """
    try:
        samples = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        raise FormatError(f"{path}: cannot read sparse depth: {error}") from error
    if not isinstance(samples, np.ndarray) or samples.dtype.kind not in "fiu":
        raise FormatError(f"{path}: sparse depth must be a numeric .npy array [H, W], got {type(samples).__name__}"
                          f"{f' of {samples.dtype}' if isinstance(samples, np.ndarray) else ''}")
    if samples.ndim != 2 or (shape is not None and samples.shape != tuple(shape)):
        expected = f"the image is {tuple(shape)}" if shape is not None else "expected [H, W]"
        raise FormatError(f"{path}: sparse depth is {samples.shape}, {expected}")
    samples = samples.astype(np.float32)
    if not np.all(np.isfinite(samples)) or np.any(samples < 0):
        bad = int(np.count_nonzero(~np.isfinite(samples) | (samples < 0)))
        raise FormatError(f"{path}: sparse depth has {bad} non-finite or negative value(s); depth is >= 0 (0 = none)")
    if not np.any(samples > 0):
        raise FormatError(f"{path}: no positive depth sample")
    return samples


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
