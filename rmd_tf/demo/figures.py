"""The demo's PNG figures, drawn with OpenCV (no plotting library needed).

`examples.png`: one row per test image — input | predicted depth | ground truth, the two depth
maps colour-mapped with the same range (inverse depth, near = bright), the prediction
median-scaled to the ground truth as the metrics are. `loss.png`: the training loss per step.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rmd_tf.errors import RmdError
from rmd_tf.fileio import write_bytes_atomic

FONT = cv2.FONT_HERSHEY_SIMPLEX
LABEL_HEIGHT = 22


def _png(path: Path, image_bgr: np.ndarray) -> None:
    ok, encoded = cv2.imencode(".png", image_bgr)
    if not ok:
        raise RmdError(f"cannot encode {path}")
    write_bytes_atomic(path, encoded.tobytes())


def colour_depth_pair(prediction: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """BGR images of a prediction (median-scaled) and its ground truth on one inverse-depth colour scale."""
    prediction = prediction * (np.median(truth[valid]) / np.median(prediction[valid]))
    low, high = np.percentile(1.0 / truth[valid], [1, 99])

    def colour(depth, mask):
        inverse = 1.0 / np.maximum(depth, 1e-6)
        scaled = np.clip((inverse - low) / max(high - low, 1e-12), 0, 1)
        image = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
        image[~mask] = 0
        return image

    return colour(prediction, np.ones_like(valid)), colour(truth, valid)


def _labelled(image_bgr: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((LABEL_HEIGHT, image_bgr.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (4, LABEL_HEIGHT - 7), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, image_bgr])


def example_grid(path: Path, rows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                 width: int = 256) -> None:
    """Writes the examples figure.

    Args:
        rows: (title, RGB uint8 image, predicted depth, ground-truth depth, valid mask) per test image.
        width: width of each panel; heights follow the images' aspect ratios.
    """
    strips = []
    for title, image, prediction, truth, valid in rows:
        height = round(image.shape[0] * width / image.shape[1])
        predicted, expected = colour_depth_pair(prediction, truth, valid)
        panels = [cv2.cvtColor(image, cv2.COLOR_RGB2BGR), predicted, expected]
        panels = [cv2.resize(p, (width, height), interpolation=cv2.INTER_AREA) for p in panels]
        labels = [f"{title}: input", "predicted (median-scaled)", "ground truth"]
        strips.append(np.hstack([_labelled(p, label) for p, label in zip(panels, labels)]))
    _png(path, np.vstack(strips))


def _moving_average(values: np.ndarray, window: int = 9) -> np.ndarray:
    """Centred moving average, the window shrinking at the ends."""
    half = window // 2
    return np.array([values[max(0, i - half): i + half + 1].mean() for i in range(len(values))])


def loss_curve(path: Path, steps: np.ndarray, losses: np.ndarray, size: tuple[int, int] = (640, 360)) -> None:
    """Writes the loss-per-step figure (axes with min/max labels)."""
    width, height = size
    image = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 30, 40
    cv2.putText(image, "training loss (light: per logged step; dark: moving average)", (left, 20), FONT, 0.45,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(image, (left, top), (width - right, height - bottom), (0, 0, 0), 1)
    if len(steps) >= 2:
        low, high = float(np.min(losses)), float(np.max(losses))
        span = max(high - low, 1e-12)
        x = left + (steps - steps[0]) / max(steps[-1] - steps[0], 1) * (width - left - right)
        y = height - bottom - (losses - low) / span * (height - top - bottom)
        smooth = _moving_average(losses)
        y_smooth = height - bottom - (smooth - low) / span * (height - top - bottom)
        for values, colour, thickness in ((y, (230, 200, 170), 1), (y_smooth, (180, 80, 20), 2)):
            points = np.stack([x, values], axis=1).round().astype(np.int32)
            cv2.polylines(image, [points], False, colour, thickness, cv2.LINE_AA)
        for value, row in ((high, top), (low, height - bottom)):
            cv2.putText(image, f"{value:.3f}", (4, row + 4), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for step, column in ((steps[0], left), (steps[-1], width - right - 40)):
            cv2.putText(image, f"{int(step)}", (column, height - bottom + 16), FONT, 0.4, (0, 0, 0), 1,
                        cv2.LINE_AA)
        cv2.putText(image, "step", (width // 2, height - 8), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    else:
        cv2.putText(image, "fewer than two logged steps", (left + 10, height // 2), FONT, 0.5, (0, 0, 0), 1)
    _png(path, image)
