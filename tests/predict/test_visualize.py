"""Depth pictures (`rmd_tf.predict.visualize`): today's picture kept byte for byte, the bar's
ramp and labels agree with the map, every colormap and layout, and bad or degenerate depth."""

import subprocess
import sys
import warnings

import cv2
import numpy as np
import pytest

from rmd_tf.errors import InputError
from rmd_tf.predict.visualize import (
    COLORMAPS,
    DEFAULT_COLORMAP,
    INVALID_BGR,
    LAYOUTS,
    DepthScale,
    bar_title,
    colour_bar,
    colour_depth,
    depth_picture,
    tick_labels,
)


def todays_colour_depth(depth):
    """rmd_tf/predict/main.py's colour_depth before this module, copied as the reference."""
    inverse = 1.0 / np.maximum(depth, 1e-6)
    low, high = np.percentile(inverse, [1, 99])
    scaled = np.clip((inverse - low) / max(high - low, 1e-12), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)


def known_depth(rng):
    """[73, 137] depth whose inverse has 1st percentile exactly 1/50 and 99th exactly 1/2.

    10001 values: 100 far outliers (depth 100), 9801 inverse depths evenly from 1/50 to 1/2 (sorted
    positions 100..9900, where np.percentile's 1st and 99th fall), 100 near outliers (depth 1).
    """
    inverse = np.concatenate([np.full(100, 0.01), np.linspace(1 / 50, 1 / 2, 9801), np.full(100, 1.0)])
    return rng.permutation(1.0 / inverse).reshape(73, 137)


def ramp_depth(height, width):
    rows = np.linspace(2.0, 50.0, height)[:, None]
    return np.repeat(rows, width, axis=1) + np.linspace(0.0, 1.0, width)[None, :]


def test_magma_plain_is_todays_picture_byte_for_byte(rng):
    image = (rng.random((40, 56, 3)) * 255).astype(np.uint8)
    for depth in (rng.random((40, 56)).astype(np.float32) * 80, np.exp(rng.normal(size=(40, 56))),
                  np.where(rng.random((40, 56)) < 0.1, 0.0, rng.random((40, 56)) * 10)):  # zeros: clamped
        expected = np.concatenate([cv2.cvtColor(image, cv2.COLOR_RGB2BGR), todays_colour_depth(depth)], axis=1)
        np.testing.assert_array_equal(colour_depth(depth).image, todays_colour_depth(depth))
        np.testing.assert_array_equal(depth_picture(image, depth, layout="plain"), expected)
        np.testing.assert_array_equal(depth_picture(image, depth, layout="map"), todays_colour_depth(depth))
    assert DEFAULT_COLORMAP == "magma"


def test_the_scale_is_the_depth_at_the_1st_and_99th_inverse_percentiles(rng):
    scale = colour_depth(known_depth(rng)).scale
    assert scale.near == pytest.approx(2.0, rel=1e-12) and scale.far == pytest.approx(50.0, rel=1e-12)


def test_tick_labels_are_one_over_the_inverse_depth_at_their_positions(rng):
    ticks = tick_labels(colour_depth(known_depth(rng)).scale, 5)
    # inverse from 1/2 (top) to 1/50 (bottom): 0.5 - f * 0.48 at fraction f
    assert [f for f, _ in ticks] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert [text for _, text in ticks] == ["2", "2.63", "3.85", "7.14", "50"]


def test_the_bar_ramp_runs_from_the_nearest_colour_at_the_top_to_the_farthest_at_the_bottom():
    depth = ramp_depth(120, 90)
    coloured = colour_depth(depth)
    nearest = coloured.image[np.unravel_index(np.argmin(depth), depth.shape)]
    farthest = coloured.image[np.unravel_index(np.argmax(depth), depth.shape)]
    assert not np.array_equal(nearest, farthest)
    bar = colour_bar(120, coloured.scale, "magma", "m")
    ramp_columns = [x for x in range(bar.shape[1])
                    if np.array_equal(bar[0, x], nearest) and np.array_equal(bar[-1, x], farthest)]
    assert len(ramp_columns) >= 8, "no column of the bar runs from the near colour down to the far colour"
    assert not any(np.array_equal(bar[0, x], farthest) for x in range(bar.shape[1]))
    assert (bar[:, -1] == 255).all(), "the bar's background is white"


def test_the_relative_title_differs_from_the_metric_one():
    assert bar_title("m") == "depth (m)" and bar_title("units") == "depth (units)"
    assert bar_title(None) == "relative depth"
    scale = DepthScale(near=1.0, far=20.0)
    assert not np.array_equal(colour_bar(200, scale, "magma", None)[:, -40:], colour_bar(200, scale, "magma", "m")[:, -40:])
    with pytest.raises(InputError, match="unit"):
        bar_title(" ")


@pytest.mark.parametrize("name", sorted(COLORMAPS))
def test_every_colormap_gives_a_picture_of_its_own(name, rng):
    depth = ramp_depth(64, 96)
    picture = depth_picture((rng.random((64, 96, 3)) * 255).astype(np.uint8), depth, colormap=name, unit="m")
    assert picture.dtype == np.uint8 and picture.shape[0] == 64 and picture.shape[1] > 2 * 96
    others = [colour_depth(depth, other).image for other in COLORMAPS if other != name]
    assert not any(np.array_equal(colour_depth(depth, name).image, other) for other in others)


def test_an_unknown_colormap_or_layout_is_refused_naming_the_choices(rng):
    image, depth = np.zeros((8, 8, 3), np.uint8), ramp_depth(8, 8)
    with pytest.raises(InputError, match=r"'Magma'.*magma, inferno.*turbo"):
        colour_depth(depth, "Magma")
    with pytest.raises(InputError, match="'parula'"):
        colour_bar(64, DepthScale(1.0, 2.0), "parula", None)
    with pytest.raises(InputError, match="'side'.*bar, plain, map"):
        depth_picture(image, depth, layout="side")
    assert LAYOUTS == ("bar", "plain", "map")


@pytest.mark.parametrize("depth, image, expected", [
    (np.ones((8, 8, 1)), np.zeros((8, 8, 3), np.uint8), r"depth: expected a real \[H, W\].*\(8, 8, 1\)"),
    (np.ones((8, 9)), np.zeros((8, 8, 3), np.uint8), r"image_rgb \(8, 8\) and depth \(8, 9\)"),
    (np.ones((8, 8)), np.zeros((8, 8)), r"image_rgb: expected RGB uint8"),
    (np.ones((8, 8)), np.zeros((8, 8, 3)), r"image_rgb: expected RGB uint8 .*float64"),
    (np.full((8, 8), "a"), np.zeros((8, 8, 3), np.uint8), r"depth: expected a real"),
])
def test_bad_inputs_are_refused_naming_them(depth, image, expected):
    with pytest.raises(InputError, match=expected):
        depth_picture(image, depth)


def test_non_finite_pixels_are_black_and_leave_the_scale_alone(rng):
    finite = known_depth(rng).reshape(1, -1)
    depth = np.concatenate([finite, [[np.nan, np.inf, -np.inf, np.nan]]], axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        coloured = colour_depth(depth)
        picture = depth_picture(np.zeros(depth.shape + (3,), np.uint8), depth, unit="m")
    assert coloured.scale == colour_depth(finite).scale
    assert (coloured.image[0, -4:] == INVALID_BGR).all()
    np.testing.assert_array_equal(coloured.image[:, :-4], colour_depth(finite).image)
    assert picture.shape[0] == 1


def test_depth_with_no_finite_pixel_gives_a_black_map_and_a_bar_without_ticks():
    depth = np.full((64, 96), np.nan)
    depth[0, 0] = np.inf
    coloured = colour_depth(depth)
    assert coloured.scale is None and (coloured.image == 0).all()
    assert tick_labels(None, 4) == []
    assert depth_picture(np.zeros((64, 96, 3), np.uint8), depth).shape[0] == 64


def test_constant_depth_is_the_far_colour_with_one_tick_at_the_bottom():
    depth = np.full((32, 48), 5.0)
    coloured = colour_depth(depth)
    np.testing.assert_array_equal(coloured.image, todays_colour_depth(depth))
    assert coloured.scale == DepthScale(5.0, 5.0)
    assert tick_labels(coloured.scale, 6) == [(1.0, "5")]
    far = cv2.applyColorMap(np.zeros((1, 1), np.uint8), COLORMAPS["magma"])[0, 0]
    assert (coloured.image == far).all()


@pytest.mark.parametrize("height, width", [(64, 96), (1000, 1500)])
def test_the_bar_has_the_image_height_and_the_map_layout_the_depth_shape(height, width):
    depth = ramp_depth(height, width)
    image = np.zeros((height, width, 3), np.uint8)
    bar = colour_bar(height, colour_depth(depth).scale, "magma", "m")
    assert bar.shape[0] == height and bar.dtype == np.uint8
    assert depth_picture(image, depth).shape == (height, 2 * width + bar.shape[1], 3)
    assert depth_picture(image, depth, layout="map").shape == (height, width, 3)


def test_the_bar_text_grows_with_the_height():
    scale = DepthScale(2.0, 50.0)
    assert colour_bar(2000, scale, "magma", "m").shape[1] > 3 * colour_bar(64, scale, "magma", "m").shape[1]
    with pytest.raises(InputError, match="height=0"):
        colour_bar(0, scale, "magma", "m")


def test_a_scale_and_a_tick_count_are_checked():
    with pytest.raises(InputError, match="near=5.0, far=2.0"):
        DepthScale(5.0, 2.0)
    with pytest.raises(InputError, match="count=1"):
        tick_labels(DepthScale(1.0, 2.0), 1)


def test_the_module_imports_no_tensorflow():
    code = ("import sys, rmd_tf.predict.visualize; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('tensorflow', 'keras', 'tf_keras')))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]", result.stdout
