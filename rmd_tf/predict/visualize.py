"""Depth pictures: a colour map of inverse depth (near = bright) and a labelled colour bar.

The map is linear in inverse depth between its 1st and 99th percentile, so a bar's evenly spaced
ticks read depth = 1 / inverse at their positions. numpy and OpenCV only (no TensorFlow), so tools
that only draw can import it cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rmd_tf.errors import InputError

#: --colormap name -> OpenCV colormap (each in OpenCV 4.8 and later).
COLORMAPS = {
    "magma": cv2.COLORMAP_MAGMA, "inferno": cv2.COLORMAP_INFERNO, "plasma": cv2.COLORMAP_PLASMA,
    "viridis": cv2.COLORMAP_VIRIDIS, "cividis": cv2.COLORMAP_CIVIDIS, "turbo": cv2.COLORMAP_TURBO,
    "jet": cv2.COLORMAP_JET, "bone": cv2.COLORMAP_BONE, "hot": cv2.COLORMAP_HOT,
}
DEFAULT_COLORMAP = "magma"
#: bar = input | map | colour bar; plain = input | map; map = the colour map alone.
LAYOUTS = ("bar", "plain", "map")
INVALID_BGR = (0, 0, 0)  # non-finite depth pixels are drawn black
FONT = cv2.FONT_HERSHEY_SIMPLEX
_MIN_DEPTH = 1e-6  # depth below this (also <= 0) is drawn as if this near


@dataclass(frozen=True)
class DepthScale:
    """The depths at the two ends of a colour map: `near` at the bright end (top of the bar), `far` at the dark."""

    near: float
    far: float

    def __post_init__(self):
        if not (0 < self.near <= self.far < np.inf):
            raise InputError(f"DepthScale(near={self.near}, far={self.far}): need 0 < near <= far < inf")


@dataclass(frozen=True, eq=False)
class ColouredDepth:
    """A colour-mapped depth: `image` BGR uint8 [H, W, 3]; `scale` None when no pixel is finite."""

    image: np.ndarray
    scale: DepthScale | None


def _colormap(name: str) -> int:
    if name not in COLORMAPS:
        raise InputError(f"colormap {name!r}: expected one of {', '.join(COLORMAPS)}")
    return COLORMAPS[name]


def _depth_map(depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2 or not (np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)):
        raise InputError(f"depth: expected a real [H, W] array, got {depth.dtype} of shape {depth.shape}")
    return depth


def colour_depth(depth: np.ndarray, colormap: str = DEFAULT_COLORMAP) -> ColouredDepth:
    """Colour map of inverse depth (near = bright), normalised between its 1st and 99th percentile.

    Non-finite pixels (NaN, ±inf) are left out of the percentiles and drawn `INVALID_BGR`; depth
    below 1e-6 (also <= 0) counts as 1e-6. Constant depth is drawn in the far (dark) colour.

    Args:
        depth: [H, W] depth, any real dtype.
        colormap: a name of `COLORMAPS`.

    Returns:
        The BGR uint8 [H, W, 3] map and its `DepthScale` (near = 1 / 99th, far = 1 / 1st percentile).

    Raises:
        InputError: depth not 2-D or not real numbers; an unknown colormap name.
    """
    code, depth = _colormap(colormap), _depth_map(depth)
    valid = np.isfinite(depth)
    if not valid.any():
        return ColouredDepth(np.full(depth.shape + (3,), INVALID_BGR, np.uint8), None)
    inverse = 1.0 / np.maximum(depth, _MIN_DEPTH)
    low, high = np.percentile(inverse if valid.all() else inverse[valid], [1, 99])
    inverse[~valid] = low
    scaled = np.clip((inverse - low) / max(high - low, 1e-12), 0, 1)
    image = cv2.applyColorMap((scaled * 255).astype(np.uint8), code)
    image[~valid] = INVALID_BGR
    return ColouredDepth(image, DepthScale(near=1.0 / float(high), far=1.0 / float(low)))


def bar_title(unit: str | None) -> str:
    """'depth (<unit>)', or 'relative depth' when `unit` is None (the values are exp(D_rel))."""
    if unit is None:
        return "relative depth"
    if not unit.strip():
        raise InputError("unit: expected a name such as 'm' (or None for relative depth), got an empty string")
    return f"depth ({unit})"


def tick_labels(scale: DepthScale | None, count: int) -> list[tuple[float, str]]:
    """Evenly spaced ticks down a bar, linear in inverse depth: depth = 1 / (1/near - f (1/near - 1/far)).

    Args:
        scale: the map's `DepthScale`; None (no finite depth) gives no ticks.
        count: ticks from top to bottom, >= 2; a constant scale (near == far) has one, at the
            bottom, as its map is all the far colour.

    Returns:
        (fraction f down the bar 0..1, the depth at f as '%.3g') per tick, nearest first.
    """
    if count < 2:
        raise InputError(f"count={count}: a bar needs at least 2 ticks")
    if scale is None:
        return []
    if scale.near == scale.far:
        return [(1.0, f"{scale.far:.3g}")]
    high, low = 1.0 / scale.near, 1.0 / scale.far
    return [(f, f"{1.0 / (high - f * (high - low)):.3g}") for f in np.linspace(0.0, 1.0, count).tolist()]


def _font(height: int) -> tuple[float, int]:
    """Font scale and stroke for a bar `height` px tall: about 1/30 of it, never under ~8 px."""
    font_scale = min(max(height / 800, 0.3), 3.0)
    return font_scale, max(1, round(font_scale * 1.4))


def _rotated_text(text: str, font_scale: float, thickness: int) -> np.ndarray:
    """`text` in black on white, turned to read bottom to top: BGR uint8 [text width, text height, 3]."""
    (width, height), baseline = cv2.getTextSize(text, FONT, font_scale, thickness)
    canvas = np.full((height + baseline + 2, width + 2, 3), 255, np.uint8)
    cv2.putText(canvas, text, (1, height + 1), FONT, font_scale, (0, 0, 0), thickness, cv2.LINE_AA)
    return np.ascontiguousarray(np.rot90(canvas))


def colour_bar(height: int, scale: DepthScale | None, colormap: str = DEFAULT_COLORMAP,
               unit: str | None = None) -> np.ndarray:
    """A vertical colour bar for a map `height` px tall: the ramp (near = top), ticks, labels, title.

    Args:
        height: the bar's height in pixels (the map's).
        scale: the map's `DepthScale` (None: a bar with no ticks, for a map with no finite depth).
        colormap: a name of `COLORMAPS`, the map's.
        unit: the depth unit for the title, e.g. 'm'; None for relative depth.

    Returns:
        BGR uint8 [height, bar width, 3] on white; the width grows with the height.

    Raises:
        InputError: height < 1, an unknown colormap, an empty unit.
    """
    code, title = _colormap(colormap), bar_title(unit)
    if height < 1:
        raise InputError(f"height={height}: expected a positive number of pixels")
    font_scale, thickness = _font(height)
    (_, text_height), baseline = cv2.getTextSize("0", FONT, font_scale, thickness)
    ticks = tick_labels(scale, int(np.clip(height // (4 * text_height), 2, 6)))
    label_width = max([cv2.getTextSize(t, FONT, font_scale, thickness)[0][0] for _, t in ticks], default=0)
    gap, ramp_width, tick_length = max(2, text_height // 2), max(8, height // 20), max(3, text_height // 2)

    # The title is turned on its side, shrunk until it fits the height.
    title_scale, title_image = font_scale, _rotated_text(title, font_scale, thickness)
    while title_image.shape[0] > height - 2 and title_scale > 0.1:
        title_scale *= 0.9
        title_image = _rotated_text(title, title_scale, max(1, thickness - 1))
    title_image = title_image[:height]

    label_x = gap + ramp_width + tick_length + gap // 2
    title_x = label_x + label_width + gap
    bar = np.full((height, title_x + title_image.shape[1] + gap, 3), 255, np.uint8)
    ramp = (np.linspace(1.0, 0.0, height) * 255).astype(np.uint8)[:, None]
    bar[:, gap:gap + ramp_width] = cv2.applyColorMap(np.repeat(ramp, ramp_width, axis=1), code)
    top = (height - title_image.shape[0]) // 2
    bar[top:top + title_image.shape[0], title_x:title_x + title_image.shape[1]] = title_image
    for fraction, text in ticks:
        y = round(fraction * (height - 1))
        cv2.line(bar, (gap + ramp_width, y), (gap + ramp_width + tick_length - 1, y), (0, 0, 0), thickness)
        # Labels sit centred on their tick, moved inside the bar at its two ends.
        base = min(max(y + text_height // 2, text_height), height - 1 - baseline // 2)
        cv2.putText(bar, text, (label_x, base), FONT, font_scale, (0, 0, 0), thickness, cv2.LINE_AA)
    return bar


def depth_picture(image_rgb: np.ndarray, depth: np.ndarray, colormap: str = DEFAULT_COLORMAP,
                  unit: str | None = None, layout: str = "bar") -> np.ndarray:
    """The picture rmd-predict writes as <name>.png.

    Args:
        image_rgb: the input, RGB uint8 [H, W, 3].
        depth: its depth [H, W] (see `colour_depth`).
        colormap: a name of `COLORMAPS`.
        unit: the depth unit for the bar's title ('m', 'units'); None for relative depth.
        layout: one of `LAYOUTS`: 'bar' input | map | colour bar; 'plain' input | map; 'map' the map alone.

    Returns:
        BGR uint8 [H, W', 3]: W' = 2 W + bar width, 2 W, or W.

    Raises:
        InputError: an unknown layout or colormap; an image that is not RGB uint8; sizes that differ.
    """
    if layout not in LAYOUTS:
        raise InputError(f"layout {layout!r}: expected one of {', '.join(LAYOUTS)}")
    image_rgb, depth = np.asarray(image_rgb), _depth_map(depth)
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise InputError(f"image_rgb: expected RGB uint8 [H, W, 3], got {image_rgb.dtype} {image_rgb.shape}")
    if image_rgb.shape[:2] != depth.shape:
        raise InputError(f"image_rgb {image_rgb.shape[:2]} and depth {depth.shape}: expected the same height and width")
    coloured = colour_depth(depth, colormap)
    if layout == "map":
        return coloured.image
    panels = [cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), coloured.image]
    if layout == "bar":
        panels.append(colour_bar(depth.shape[0], coloured.scale, colormap, unit))
    return np.concatenate(panels, axis=1)
