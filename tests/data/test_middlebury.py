"""The warp and the loss on real data: the Middlebury 2014 Motorcycle pair (scikit-image)."""

import numpy as np
import pytest

from rmd_tf import geometry, losses


def warp_right_into_left(sample, depth):
    return geometry.warp(
        depth[None, ..., None],
        sample.right[None],
        sample.K_left[None],
        sample.K_right[None],
        sample.T_right_from_left[None],
    )


def test_calibration_facts(motorcycle):
    assert motorcycle.left.shape == (500, 741, 3)
    assert 0.9 < motorcycle.valid.mean() < 0.95
    assert np.median(motorcycle.depth[motorcycle.valid]) == pytest.approx(2.75, abs=0.02)
    assert motorcycle.depth[motorcycle.valid].min() > 2.0
    assert motorcycle.depth[motorcycle.valid].max() < 5.1


def test_ground_truth_depth_reconstructs_the_left_view(motorcycle):
    result = warp_right_into_left(motorcycle, motorcycle.depth)
    mask = result.mask.numpy()[0, ..., 0]
    residual = np.abs(result.image.numpy()[0] - motorcycle.left).mean(-1)
    warped_l1 = (residual * mask).sum() / mask.sum()
    no_warp_l1 = np.abs(motorcycle.right - motorcycle.left).mean()
    assert warped_l1 <= 0.035
    assert no_warp_l1 > 0.15
    # Unknown ground truth is never counted as valid.
    assert not np.any(mask[~motorcycle.valid])


def test_mask_is_false_where_the_projection_leaves_the_image(motorcycle):
    result = warp_right_into_left(motorcycle, motorcycle.depth)
    u = result.pixels.numpy()[0, ..., 0]
    mask = result.mask.numpy()[0, ..., 0].astype(bool)
    outside = motorcycle.valid & (u < 0)
    assert outside.sum() > 1000  # the left border is not seen by the right camera
    assert not np.any(mask[outside])
    assert np.all(mask[motorcycle.valid & (u > 1) & (u < 739)])


def photometric_and_ssim(sample, depth):
    result = warp_right_into_left(sample, depth)
    target = sample.left[None]
    photometric = losses.photometric_map(target, result.image, result.mask)
    l1 = losses.masked_mean(photometric, result.mask).numpy()[0]
    dssim = losses.ssim_loss(target, result.image, result.mask).numpy()[0]
    return 0.15 * l1 + 0.85 * dssim


@pytest.mark.parametrize("factor", [0.8, 1.25])
def test_true_depth_minimises_photometric_and_ssim(motorcycle, factor):
    at_truth = photometric_and_ssim(motorcycle, motorcycle.depth)
    at_wrong = photometric_and_ssim(motorcycle, motorcycle.depth * factor)
    assert at_truth < 0.9 * at_wrong
