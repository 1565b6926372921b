"""The training step's plumbing for V views per sample (rmd_tf/train/step.py), without a network:
the batch's views in one network input, the outputs split back, the loss of the V views."""

import numpy as np
import pytest
import tensorflow as tf

from rmd_tf.losses import LossConfig, total_loss
from rmd_tf.train.step import (
    VALID_VIEWS,
    batch_is_valid,
    check_batch,
    loss_from_outputs,
    network_input,
    split_views,
    view_count,
)

B, H, W = 2, 32, 64
CONFIG = LossConfig(num_scales=1)  # the plumbing, not the loss: one scale is enough (and fast eagerly)


def batch(views: int, valid=None) -> dict:
    rng = np.random.default_rng(views)
    K = np.array([[40.0, 0, 31.5], [0, 40.0, 15.5], [0, 0, 1]], np.float32)
    out = {}
    for n in range(1, views + 1):
        out[f"image{n}"] = rng.random((B, H, W, 3), np.float32)
        out[f"network_image{n}"] = out[f"image{n}"] * 0.5
        out[f"K{n}"] = np.repeat(K[None], B, 0)
        out[f"median_depth{n}"] = np.full(B, 3.0 + n, np.float32)
        if n > 1:
            T = np.repeat(np.eye(4, dtype=np.float32)[None], B, 0)
            T[:, 0, 3] = -0.1 * (n - 1)
            out[f"T_{n}_from_1"] = T
    if views > 2:
        out[VALID_VIEWS] = np.array(valid if valid is not None else [[1.0] * views] * B, np.float32)
    return {key: tf.constant(value) for key, value in out.items()}


def outputs_for(data: dict, seed: int = 0) -> list:
    """Relative depths [V·B, H/s, W/s, 1] for the 4 scales, as the network would give them."""
    rng = np.random.default_rng(seed)
    count = view_count(data)
    return [tf.constant(rng.normal(0, 0.1, (count * B, H // s, W // s, 1)).astype(np.float32)) for s in (1, 2, 4, 8)]


def test_every_view_goes_through_the_network_in_order_and_comes_back_split():
    data = batch(3)
    assert view_count(data) == 3 and view_count(batch(2)) == 2
    images = network_input(data)
    assert images.shape == (3 * B, H, W, 3)
    np.testing.assert_array_equal(images[2 * B:], data["network_image3"])  # the jittered input, view 3 last
    outputs = outputs_for(data)
    views = split_views(outputs, data)
    assert len(views) == 3 and all(len(v) == 4 for v in views)
    np.testing.assert_array_equal(views[1][0], outputs[0][B:2 * B])


def test_a_padding_third_view_gives_the_pair_loss_through_the_step():
    pair, triple = batch(2), dict(batch(2))
    triple.update({"image3": pair["image2"], "network_image3": pair["network_image2"], "K3": pair["K2"],
                   "T_3_from_1": pair["T_2_from_1"], "median_depth3": pair["median_depth2"],
                   VALID_VIEWS: tf.constant([[1.0, 1.0, 0.0]] * B)})
    outputs = outputs_for(pair)
    padded = [tf.concat([o, o[B:]], 0) for o in outputs]  # view 3's outputs: view 2's
    expected = loss_from_outputs(pair, outputs, CONFIG)
    got = loss_from_outputs(triple, padded, CONFIG)
    np.testing.assert_array_equal(got.total, expected.total)
    relative = split_views(outputs, pair)
    direct = total_loss(pair["image1"], pair["image2"], relative[0], relative[1], pair["K1"], pair["K2"],
                        pair["T_2_from_1"], pair["median_depth1"], pair["median_depth2"], CONFIG)
    np.testing.assert_array_equal(expected.total, direct.total)
    three = loss_from_outputs(batch(3), outputs_for(batch(3)), CONFIG)
    assert three.total.shape == (B,) and np.all(np.isfinite(three.total))


def test_a_batch_of_three_views_is_checked_whole():
    data = batch(3)
    check_batch(data)
    assert bool(batch_is_valid(data))
    broken = dict(data)
    broken["median_depth3"] = tf.constant([3.0, 0.0])
    assert not bool(batch_is_valid(broken))  # a third view's μ counts like the first two
    missing = {key: value for key, value in data.items() if key != "T_3_from_1"}
    with pytest.raises(KeyError, match="T_3_from_1"):
        check_batch(missing)
