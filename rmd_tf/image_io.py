"""Reading images the way the whole project expects them: RGB float32 in [0, 1]."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rmd_tf.errors import FormatError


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
