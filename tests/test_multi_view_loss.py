"""`multi_view_loss`: V views per sample, padding views, and the "min" and "mean" reductions."""

import numpy as np
import pytest
import tensorflow as tf

from rmd_tf import geometry, losses, synthetic

H, W = 32, 48
K = np.array([[40.0, 0.0, 23.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]], np.float32)
MIN, MEAN = losses.LossConfig(multi_view_reduction="min"), losses.LossConfig(multi_view_reduction="mean")


def random_views(rng, num_views=3, batch=2):
    """multi_view_loss's arguments: view 1 random, the others shifted and noisy, small motions."""
    first = rng.random((batch, H, W, 3), np.float32)
    images = [first] + [
        np.clip(np.roll(first, 2 * k, axis=2) + rng.normal(0, 0.05, first.shape), 0, 1).astype(np.float32)
        for k in range(1, num_views)
    ]
    poses = []
    for _ in range(1, num_views):
        angles = rng.normal(0, 0.02, 3)
        skew = np.array([[0, -angles[2], angles[1]], [angles[2], 0, -angles[0]], [-angles[1], angles[0], 0]])
        rotation = tf.linalg.expm(tf.constant(skew)).numpy()
        pose = geometry.pose_matrix(rotation, rng.normal(0, 0.1, 3))
        poses.append(np.repeat(pose[None], batch, 0).astype(np.float32))
    return dict(
        images=images,
        relative_depths=[
            [tf.Variable(rng.normal(0, 0.3, (batch, H // s, W // s, 1)).astype(np.float32)) for s in (1, 2, 4, 8)]
            for _ in range(num_views)
        ],
        Ks=[np.repeat(K[None], batch, 0)] * num_views,
        T_from_first=poses,
        median_depths=[rng.uniform(1.0, 5.0, batch).astype(np.float32) for _ in range(num_views)],
    )


def pair_of(views):
    """total_loss's arguments for views 1 and 2 of `random_views`."""
    return dict(
        image1=views["images"][0], image2=views["images"][1],
        relative_depths1=views["relative_depths"][0], relative_depths2=views["relative_depths"][1],
        K1=views["Ks"][0], K2=views["Ks"][1], T_2_from_1=views["T_from_first"][0],
        median_depth1=views["median_depths"][0], median_depth2=views["median_depths"][1],
    )


def assert_same(result, expected, samples=slice(None)):
    """Bit-identical total, terms and summary outputs (on the given samples)."""
    np.testing.assert_array_equal(result.total.numpy()[samples], expected.total.numpy()[samples])
    assert set(result.terms) == set(expected.terms)
    for name, value in expected.terms.items():
        np.testing.assert_array_equal(result.terms[name].numpy()[samples], value.numpy()[samples], err_msg=name)
    for name, value in expected.outputs.items():
        np.testing.assert_array_equal(result.outputs[name].numpy()[samples], value.numpy()[samples], err_msg=name)


@pytest.mark.parametrize("config", [MIN, MEAN], ids=["min", "mean"])
def test_a_padding_third_view_gives_exactly_the_pair(config):
    """Sample 0's third view is padding (valid 0) and has no effect, not even on the gradients;
    sample 1 has three real views. The padding view is unrelated to the others on purpose."""
    views = random_views(np.random.default_rng(3))
    valid = [np.ones(2, np.float32), np.ones(2, np.float32), np.array([0.0, 1.0], np.float32)]
    variables = [v for depths in views["relative_depths"] for v in depths]
    with tf.GradientTape(persistent=True) as tape:
        result = losses.multi_view_loss(**views, valid=valid, config=config)
        pair = losses.total_loss(**pair_of(views), config=config)
        first_sample, first_sample_pair = result.total[0], pair.total[0]
    assert_same(result, pair, samples=0)
    assert result.total.numpy()[1] != pair.total.numpy()[1]
    gradients = tape.gradient(first_sample, variables)
    pair_gradients = tape.gradient(first_sample_pair, variables[:8], unconnected_gradients="zero")
    for gradient, expected in zip(gradients[:8], pair_gradients):
        np.testing.assert_array_equal(gradient.numpy(), expected.numpy())
    for gradient in gradients[8:]:  # the padding view's depths
        assert gradient is None or not np.any(gradient.numpy())


def test_two_views_give_the_same_loss_with_either_reduction():
    views = random_views(np.random.default_rng(4), num_views=2)
    assert_same(losses.multi_view_loss(**views, config=MIN), losses.multi_view_loss(**views, config=MEAN))
    assert_same(losses.multi_view_loss(**views, config=MIN), losses.total_loss(**pair_of(views)))


def test_two_padding_views_of_four_give_exactly_the_pair():
    views = random_views(np.random.default_rng(5), num_views=4)
    valid = [np.ones(2, np.float32)] * 2 + [np.zeros(2, np.float32)] * 2
    assert_same(losses.multi_view_loss(**views, valid=valid), losses.total_loss(**pair_of(views)))


def test_three_views_with_mean_are_the_mean_of_their_three_pairs():
    """With "mean", target k is the mean of its two directions k <- j, so the three targets sum to half
    the three pairs' losses, and the factor 2 / 3 makes the mean of the pairs: a pair's scale. This also
    checks the pose between views 2 and 3, T_3_from_2 = T_3_from_1 T_2_from_1^-1."""
    views = random_views(np.random.default_rng(8))
    result = losses.multi_view_loss(**views, config=MEAN)
    T_from_first = [np.repeat(np.eye(4, dtype=np.float32)[None], 2, 0), *views["T_from_first"]]
    pairs = []
    for first, second in ((0, 1), (0, 2), (1, 2)):
        T = (T_from_first[second].astype(np.float64) @ np.linalg.inv(T_from_first[first].astype(np.float64)))
        pair = {key: [value[first], value[second]] for key, value in views.items() if key != "T_from_first"}
        pairs.append(losses.multi_view_loss(**pair, T_from_first=[T.astype(np.float32)], config=MEAN))
    np.testing.assert_allclose(result.total.numpy(), sum(pair.total for pair in pairs).numpy() / 3, rtol=1e-4)
    for name, value in result.terms.items():
        np.testing.assert_allclose(value.numpy(), sum(pair.terms[name] for pair in pairs).numpy() / 3, rtol=1e-4,
                                   atol=1e-7, err_msg=name)


# --------------------------------------------------------------- synthetic
def area_pool(x, factor):
    height, width = x.shape
    return x.reshape(height // factor, factor, width // factor, factor).mean((1, 3))


def sequence_views(sequence, depths, images=None):
    """multi_view_loss's arguments for every frame of `sequence` (batch 1) with the given depths.

    D_rel = log(D / μ) at full resolution, area-pooled to each scale; μ = median ground-truth depth.
    """
    images = sequence.images if images is None else images
    medians = [float(np.median(depth)) for depth in sequence.depths]
    first = np.linalg.inv(sequence.cam_from_world[0])
    return dict(
        images=[image[None] for image in images],
        relative_depths=[
            [tf.constant(area_pool(np.log(depth / median), s)[None, ..., None].astype(np.float32))
             for s in (1, 2, 4, 8)]
            for depth, median in zip(depths, medians)
        ],
        Ks=[sequence.K[None].astype(np.float32)] * len(images),
        T_from_first=[(pose @ first)[None].astype(np.float32) for pose in sequence.cam_from_world[1:]],
        median_depths=[np.array([median], np.float32) for median in medians],
    )


@pytest.fixture(scope="module")
def indoor():
    return synthetic.render_sequence("indoor", 3, 3, 48, 64)


# The suite's time budget: "mean" runs with the slow tests (`-m slow`), "min" (the default) always.
@pytest.mark.parametrize("config", [MIN, pytest.param(MEAN, marks=pytest.mark.slow)], ids=["min", "mean"])
def test_ground_truth_depth_gives_the_lowest_loss_on_three_frames(indoor, config):
    rows, columns = np.mgrid[:48, :64]
    bump = 1.0 + 0.5 * np.exp(-((rows - 24.0) ** 2 + (columns - 32.0) ** 2) / (2 * 10.0**2))

    def loss(depths):
        return float(losses.multi_view_loss(**sequence_views(indoor, depths), config=config).total[0])

    truth = loss(indoor.depths)
    for name, factor in (("x0.8", 0.8), ("x1.25", 1.25), ("bump", bump)):
        assert truth < 0.99 * loss(factor * indoor.depths), name


def occluded(sequence):
    """The frames with the right half of frame 3 hidden by noise that no other frame sees.

    The right half: what frame 1 sees of the scene there, frame 2 sees too (the points of frame 1
    that only frame 3 sees land in its left half), so a per-pixel choice can always avoid it.
    """
    images = sequence.images.copy()
    half = images.shape[2] // 2
    images[2, :, half:] = np.random.default_rng(0).random(images[2, :, half:].shape)
    return images


def test_min_ignores_an_occluded_source_per_pixel(indoor):
    """Target frame 1 from frame 2 (clean) and frame 3 (half occluded), ground-truth depth, scale 1:
    "min" stays at the clean source's value, "mean" takes in the occlusion."""
    views = sequence_views(indoor, indoor.depths, images=occluded(indoor))
    target, *sources = (
        losses.View(tf.constant(image), depths, median, K)
        for image, depths, median, K in zip(views["images"], views["relative_depths"], views["median_depths"],
                                            views["Ks"])
    )
    depths = [losses.real_depth(view, 0, MIN) for view in (target, *sources)]
    reconstructions = [
        losses.reconstruct(target, source, (depths[0], depth), tf.constant(T), 0)
        for source, depth, T in zip(sources, depths[1:], views["T_from_first"])
    ]
    ones = tf.ones([1])
    clean = losses.target_terms(reconstructions[:1], [ones], MIN)
    minimum = losses.target_terms(reconstructions, [ones, ones], MIN)
    mean = losses.target_terms(reconstructions, [ones, ones], MEAN)
    for name in ("photometric", "ssim"):
        assert float(minimum[name][0]) < 1.05 * float(clean[name][0]), name
        assert float(mean[name][0]) > 1.5 * float(clean[name][0]), name


@pytest.mark.slow  # the per-pixel check above runs in the default suite
def test_min_lowers_the_cost_of_an_occlusion_in_the_full_loss(indoor):
    def loss(config, images=None):
        return float(losses.multi_view_loss(**sequence_views(indoor, indoor.depths, images), config=config).total[0])

    images = occluded(indoor)
    increase_min = loss(MIN, images) - loss(MIN)
    increase_mean = loss(MEAN, images) - loss(MEAN)
    assert 0.0 < increase_min < 0.8 * increase_mean


# ------------------------------------------------------------------ checks
def test_bad_arguments_name_what_is_wrong():
    views = random_views(np.random.default_rng(6))
    with pytest.raises(ValueError, match="T_from_first needs V - 1 = 2 poses"):
        losses.multi_view_loss(**{**views, "T_from_first": views["T_from_first"][:1]})
    with pytest.raises(ValueError, match="Ks has 2 entries but images has 3"):
        losses.multi_view_loss(**{**views, "Ks": views["Ks"][:2]})
    with pytest.raises(ValueError, match="median_depths has 6 entries"):
        losses.multi_view_loss(**{**views, "median_depths": views["median_depths"] * 2})
    with pytest.raises(ValueError, match="valid has 2 entries"):
        losses.multi_view_loss(**views, valid=[np.ones(2, np.float32)] * 2)
    with pytest.raises(ValueError, match="at least 2 views"):
        losses.multi_view_loss(images=views["images"][:1], relative_depths=views["relative_depths"][:1],
                               Ks=views["Ks"][:1], T_from_first=[], median_depths=views["median_depths"][:1])
    with pytest.raises(ValueError, match="images must be a list"):
        losses.multi_view_loss(**{**views, "images": np.stack(views["images"])})
    with pytest.raises(ValueError, match="relative_depths\\[2\\] \\(view 3\\) has 1 scales"):
        one_scale = views["relative_depths"][:2] + [views["relative_depths"][2][:1]]
        losses.multi_view_loss(**{**views, "relative_depths": one_scale})
    with pytest.raises(ValueError, match="T_3_from_1"):
        losses.multi_view_loss(**{**views, "T_from_first": [views["T_from_first"][0], np.zeros((2, 4, 4), np.float32)]})
    with pytest.raises(ValueError, match="multi_view_reduction"):
        losses.LossConfig(multi_view_reduction="max")


@pytest.mark.parametrize("config", [MIN, MEAN], ids=["min", "mean"])
def test_finite_float32_for_bfloat16_network_outputs(config):
    views = random_views(np.random.default_rng(7))
    variables = [v for depths in views["relative_depths"] for v in depths]
    with tf.GradientTape() as tape:
        bfloat16 = [[tf.cast(v, tf.bfloat16) for v in depths] for depths in views["relative_depths"]]
        result = losses.multi_view_loss(**{**views, "relative_depths": bfloat16}, config=config)
        loss = tf.reduce_mean(result.total)
    assert result.total.dtype == tf.float32 and np.all(np.isfinite(result.total.numpy()))
    for value in result.terms.values():
        assert value.dtype == tf.float32 and np.all(np.isfinite(value.numpy()))
    for gradient in tape.gradient(loss, variables):  # every view's every scale is supervised
        assert gradient is not None and np.all(np.isfinite(gradient.numpy())) and np.any(gradient.numpy())


@pytest.mark.slow  # XLA compiling the loss: about 25 s on 2 cores
def test_compiles_with_xla_like_the_training_step():
    """The step compiles the loss with XLA (--loss_jit_compile): same values as eager, padding included.

    "min" only: its per-pixel selection is what "mean" lacks (one scale, to keep compiling short).
    """
    config = losses.LossConfig(num_scales=1, multi_view_reduction="min")
    views = random_views(np.random.default_rng(9))
    valid = [np.ones(2, np.float32), np.ones(2, np.float32), np.array([0.0, 1.0], np.float32)]
    compiled = tf.function(lambda views, valid: losses.multi_view_loss(**views, valid=valid, config=config).total,
                           jit_compile=True)
    eager = losses.multi_view_loss(**views, valid=valid, config=config).total
    np.testing.assert_allclose(compiled(views, valid).numpy(), eager.numpy(), rtol=1e-5)
