"""Depth metrics against hand-computed values (the evaluation issue builds on these)."""

import numpy as np
import pytest

from rmd_tf.errors import InputError
from rmd_tf.evaluation.metrics import METRICS, depth_metrics, evaluate_image, mean_metrics

GT = np.array([1.0, 2.0, 4.0, 10.0])
PRED = np.array([1.0, 2.5, 3.0, 20.0])


def test_metrics_match_hand_computed_values():
    m = depth_metrics(PRED, GT)
    assert m["abs_rel"] == pytest.approx((0 + 0.5 / 2 + 1 / 4 + 10 / 10) / 4)
    assert m["sq_rel"] == pytest.approx((0 + 0.25 / 2 + 1 / 4 + 100 / 10) / 4)
    assert m["rmse"] == pytest.approx(np.sqrt((0 + 0.25 + 1 + 100) / 4))
    logs = np.log([1, 2.5 / 2, 4 / 3, 2])
    assert m["rmse_log"] == pytest.approx(np.sqrt(np.mean(logs**2)))
    assert m["log10"] == pytest.approx(np.mean(np.abs(np.log10([1, 1.25, 4 / 3, 2]))))
    # max(g/p, p/g) = 1, 1.25, 1.333, 2: below 1.25 strictly, below 1.5625, below 1.953125.
    assert (m["delta1"], m["delta2"], m["delta3"]) == (0.25, 0.75, 0.75)


def test_perfect_prediction_and_median_scaling_invariance():
    perfect = evaluate_image(GT, GT, median_scaling=False)
    assert perfect["abs_rel"] == 0 and perfect["delta1"] == 1
    scaled = evaluate_image(PRED * 37.0, GT)
    np.testing.assert_allclose([scaled[k] for k in METRICS], [evaluate_image(PRED, GT)[k] for k in METRICS])


def test_masks_caps_and_clamping():
    gt = np.array([[0.0, 5.0], [90.0, 10.0]])
    pred = np.array([[3.0, 200.0], [1.0, 10.0]])
    # gt 0 (unknown) and 90 (> 80 cap) are left out; the prediction 200 is clamped to 80.
    m = evaluate_image(pred, gt, median_scaling=False, max_depth=80.0)
    assert m["abs_rel"] == pytest.approx((75 / 5 + 0) / 2)
    with pytest.raises(InputError, match="no valid"):
        evaluate_image(pred, np.zeros((2, 2)))
    with pytest.raises(InputError, match="differ"):
        evaluate_image(pred, gt[:1])


def test_mean_over_images():
    per_image = [depth_metrics(GT, GT), depth_metrics(PRED, GT)]
    assert mean_metrics(per_image)["abs_rel"] == pytest.approx(depth_metrics(PRED, GT)["abs_rel"] / 2)
