"""The demo's PNG figures, drawn with OpenCV (no plotting library needed).

`examples.png`: one row per test image — input | predicted depth | ground truth, the two depth
maps colour-mapped with the same range (inverse depth, near = bright), the prediction
median-scaled to the ground truth as the metrics are. `loss.png`: the training loss per step.
`metric_curves`: a held-out metric against the step, a panel per test set and a line per run.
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


COLOURS = ((180, 80, 20), (40, 120, 230), (60, 160, 60), (150, 60, 150))  # BGR, one per line


def _plot(image: np.ndarray, box: tuple[int, int, int, int], title: str,
          lines: list[tuple[str, np.ndarray, np.ndarray, tuple[int, int, int], int]], x_label: str = "step") -> None:
    """Draws `lines` (label, x, y, BGR colour, thickness) in `box` (left, top, right, bottom) of
    `image`, on shared axes labelled with their ranges; a label "" has no legend entry."""
    left, top, right, bottom = box
    cv2.putText(image, title, (left, top - 10), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(image, (left, top), (right, bottom), (0, 0, 0), 1)
    lines = [line for line in lines if len(line[1]) >= 1]
    if not lines or sum(len(line[1]) for line in lines) < 2:
        cv2.putText(image, "fewer than two points", (left + 10, (top + bottom) // 2), FONT, 0.5, (0, 0, 0), 1)
        return
    xs = np.concatenate([np.asarray(line[1], np.float64) for line in lines])
    ys = np.concatenate([np.asarray(line[2], np.float64) for line in lines])
    x_low, x_high, y_low, y_high = xs.min(), xs.max(), ys.min(), ys.max()
    x_span, y_span = max(x_high - x_low, 1e-12), max(y_high - y_low, 1e-12)
    legend_row = top + 16
    for label, x, y, colour, thickness in lines:
        px = left + (np.asarray(x, np.float64) - x_low) / x_span * (right - left)
        py = bottom - (np.asarray(y, np.float64) - y_low) / y_span * (bottom - top)
        points = np.stack([px, py], axis=1).round().astype(np.int32)
        cv2.polylines(image, [points], False, colour, thickness, cv2.LINE_AA)
        if len(points) <= 40:  # a few evaluated points: mark each
            for point in points:
                cv2.circle(image, tuple(int(v) for v in point), 3, colour, -1, cv2.LINE_AA)
        if label:
            cv2.line(image, (right - 110, legend_row - 4), (right - 90, legend_row - 4), colour, 2, cv2.LINE_AA)
            cv2.putText(image, label, (right - 85, legend_row), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
            legend_row += 16
    for value, row in ((y_high, top), (y_low, bottom)):
        cv2.putText(image, f"{value:.3f}", (left - 52, row + 4), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for value, column in ((x_low, left), (x_high, right - 40)):
        cv2.putText(image, f"{int(value)}", (column, bottom + 16), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(image, x_label, ((left + right) // 2 - 15, bottom + 32), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)


def loss_curve(path: Path, steps: np.ndarray, losses: np.ndarray, size: tuple[int, int] = (640, 360)) -> None:
    """Writes the loss-per-step figure (axes with min/max labels)."""
    width, height = size
    image = np.full((height, width, 3), 255, np.uint8)
    lines = []
    if len(steps) >= 2:
        lines = [("", steps, losses, (230, 200, 170), 1), ("", steps, _moving_average(losses), COLOURS[0], 2)]
    _plot(image, (60, 30, width - 20, height - 40), "training loss (light: per logged step; dark: moving average)",
          lines)
    _png(path, image)


def metric_curves(path: Path, panels: list[tuple[str, dict[str, tuple[list[int], list[float]]]]],
                  panel_size: tuple[int, int] = (420, 300)) -> None:
    """Writes one plot per panel side by side: (title, {run label: (steps, values)}), a line per run."""
    width, height = panel_size
    image = np.full((height, width * max(len(panels), 1), 3), 255, np.uint8)
    for index, (title, runs) in enumerate(panels):
        lines = [(label, steps, values, COLOURS[number % len(COLOURS)], 2)
                 for number, (label, (steps, values)) in enumerate(sorted(runs.items()))]
        offset = index * width
        _plot(image, (offset + 60, 30, offset + width - 15, height - 45), title, lines)
    _png(path, image)
