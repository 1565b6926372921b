"""The warp and its parts: conventions, exactness, sampler against NumPy, bad input."""

import numpy as np
import pytest
import tensorflow as tf

from rmd_tf import geometry
from rmd_tf.errors import InputError

H, W = 24, 40
K = np.array([[35.0, 0.0, 19.5], [0.0, 33.0, 11.5], [0.0, 0.0, 1.0]], np.float32)


def batch_of(array, size=2):
    return np.repeat(np.asarray(array, np.float32)[None], size, axis=0)


def translation(tx=0.0, ty=0.0, tz=0.0):
    return geometry.pose_matrix(np.eye(3), [tx, ty, tz]).astype(np.float32)


def numpy_bilinear(image, pixels):
    """float64 reference with tensorflow-addons resampler semantics (zero outside)."""
    image = image.astype(np.float64)
    b, h, w, c = image.shape
    out = np.zeros(pixels.shape[:-1] + (c,))
    for n in range(b):
        for idx in np.ndindex(pixels.shape[1:-1]):
            x, y = pixels[(n, *idx)].astype(np.float64)
            x0, y0 = np.floor(x), np.floor(y)
            for xc, yc, wt in (
                (x0, y0, (x0 + 1 - x) * (y0 + 1 - y)),
                (x0 + 1, y0, (x - x0) * (y0 + 1 - y)),
                (x0, y0 + 1, (x0 + 1 - x) * (y - y0)),
                (x0 + 1, y0 + 1, (x - x0) * (y - y0)),
            ):
                if 0 <= xc <= w - 1 and 0 <= yc <= h - 1:
                    out[(n, *idx)] += wt * image[n, int(yc), int(xc)]
    return out


def test_identity_pose_returns_source_exactly(rng):
    image = rng.random((2, H, W, 3), np.float32)
    depth = rng.uniform(0.5, 80.0, (2, H, W, 1)).astype(np.float32)
    result = geometry.warp(depth, image, batch_of(K), batch_of(K), batch_of(np.eye(4)))
    np.testing.assert_array_equal(result.mask.numpy(), 1.0)
    np.testing.assert_allclose(result.image.numpy()[:, 1:-1, 1:-1], image[:, 1:-1, 1:-1], atol=1e-5)
    np.testing.assert_allclose(result.projected_depth.numpy(), depth, rtol=1e-6)


@pytest.mark.parametrize("tx,z", [(-0.3, 2.0), (0.5, 7.0)])
def test_x_translation_shifts_by_f_t_over_z(rng, tx, z):
    image = rng.random((2, H, W, 3), np.float32)
    depth = np.full((2, H, W, 1), z, np.float32)
    result = geometry.warp(depth, image, batch_of(K), batch_of(K), batch_of(translation(tx)))
    shift = K[0, 0] * tx / z
    grid = geometry.pixel_grid(H, W).numpy()
    np.testing.assert_allclose(result.pixels.numpy()[0, ..., 0], grid[..., 0] + shift, atol=1e-4)
    np.testing.assert_allclose(result.pixels.numpy()[0, ..., 1], grid[..., 1], atol=1e-4)
    # Columns whose projection leaves the image are masked, the others are not.
    inside = (grid[..., 0] + shift >= 0) & (grid[..., 0] + shift <= W - 1)
    np.testing.assert_array_equal(result.mask.numpy()[0, ..., 0], inside.astype(np.float32))


def test_per_sample_intrinsics_and_poses():
    depth = np.full((2, H, W, 1), 4.0, np.float32)
    K2 = K.copy()
    K2[0, 0] *= 2.0
    poses = np.stack([translation(0.2), translation(-0.4)])
    result = geometry.warp(depth, np.zeros((2, H, W, 1)), np.stack([K, K2]), np.stack([K, K2]), poses)
    u = result.pixels.numpy()[:, 5, 10, 0]
    np.testing.assert_allclose(u, [10 + K[0, 0] * 0.2 / 4, 10 - K2[0, 0] * 0.4 / 4], atol=1e-4)


def test_points_behind_the_camera_are_masked():
    depth = np.full((1, H, W, 1), 1.0, np.float32)
    result = geometry.warp(depth, np.ones((1, H, W, 3)), K[None], K[None], translation(tz=-2.0)[None])
    assert result.mask.numpy().sum() == 0
    assert np.all(np.isfinite(result.pixels.numpy()))


def test_sampler_matches_float64_reference(rng):
    image = rng.random((2, 7, 9, 3))
    pixels = rng.uniform(-1.5, 10.5, (2, 5, 6, 2))
    pixels[0, 0, 0] = [3.0, 2.0]  # exact pixel centre
    pixels[0, 0, 1] = [8.0, 6.0]  # bottom-right corner pixel
    got = geometry.bilinear_sample(tf.constant(image, tf.float32), tf.constant(pixels, tf.float32))
    np.testing.assert_allclose(got.numpy(), numpy_bilinear(image, pixels), atol=1e-5)
    np.testing.assert_allclose(got.numpy()[0, 0, 0], image[0, 2, 3], atol=1e-6)


def test_sampler_gradients_match_finite_differences(rng):
    image = tf.constant(rng.random((1, 6, 7, 2)))
    pixels = tf.constant(rng.uniform(0.2, 5.3, (1, 4, 3, 2)) + 0.013)

    def sample(img, pix):
        return tf.reduce_sum(geometry.bilinear_sample(img, pix) ** 2)

    theoretical, numerical = tf.test.compute_gradient(sample, [image, pixels], delta=1e-6)
    for t, n in zip(theoretical, numerical):
        np.testing.assert_allclose(t, n, atol=1e-5)


def test_flip_and_crop_keep_the_warp_consistent(rng):
    """Flipping both views and a crop, with K and pose updated, warps the same content."""
    image = rng.random((1, H, W, 3), np.float32)
    depth = rng.uniform(2.0, 5.0, (1, H, W, 1)).astype(np.float32)
    pose = geometry.pose_matrix(
        tf.linalg.expm(tf.constant([[0.0, -0.05, 0.02], [0.05, 0.0, -0.03], [-0.02, 0.03, 0.0]])).numpy(),
        [0.2, -0.05, 0.1],
    )[None].astype(np.float32)
    plain = geometry.warp(depth, image, K[None], K[None], pose)
    flipped = geometry.warp(
        depth[:, :, ::-1],
        image[:, :, ::-1],
        geometry.flip_intrinsics(K[None], W),
        geometry.flip_intrinsics(K[None], W),
        geometry.flip_pose(pose),
    )
    u_plain = plain.pixels.numpy()[0, :, ::-1]
    u_flip = flipped.pixels.numpy()[0]
    np.testing.assert_allclose(u_flip[..., 0], W - 1 - u_plain[..., 0], atol=1e-3)
    np.testing.assert_allclose(u_flip[..., 1], u_plain[..., 1], atol=1e-3)

    x0, y0 = 5, 3
    cropped_K = geometry.crop_intrinsics(K[None], x0, y0)
    cropped = geometry.warp(depth[:, y0:, x0:], image, cropped_K, K[None], pose)
    np.testing.assert_allclose(cropped.pixels.numpy(), plain.pixels.numpy()[:, y0:, x0:], atol=1e-3)


def test_scale_intrinsics_follows_half_pixel_resize():
    # A 2x downsample maps pixel centres u -> (u + 0.5) / 2 - 0.5.
    scaled = geometry.scale_intrinsics(K, 0.5, 0.5).numpy()
    point = np.array([0.3, -0.2, 2.0])
    u_full = (K @ point)[:2] / point[2]
    u_half = (scaled @ point)[:2] / point[2]
    np.testing.assert_allclose(u_half, (u_full + 0.5) / 2 - 0.5, atol=1e-5)


def test_inverse_pose_and_relative_pose():
    rotation = tf.linalg.expm(
        tf.constant([[0.0, -0.3, 0.1], [0.3, 0.0, -0.2], [-0.1, 0.2, 0.0]], tf.float64)
    )
    T = geometry.pose_matrix(rotation.numpy(), [1.0, -2.0, 0.5])
    np.testing.assert_allclose(geometry.inverse_pose(tf.constant(T)).numpy() @ T, np.eye(4), atol=1e-6)
    np.testing.assert_allclose(geometry.invert_pose(T) @ T, np.eye(4), atol=1e-12)
    cam1 = geometry.pose_matrix(np.eye(3), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(geometry.relative_pose(T, cam1) @ cam1, T, atol=1e-12)


@pytest.mark.parametrize(
    "argument,kwargs",
    [
        ("target_depth", {"target_depth": np.ones((H, W, 1), np.float32)}),
        ("target_depth", {"target_depth": np.ones((1, H, W, 3), np.float32)}),
        ("source_image", {"source_image": np.ones((H, W, 3), np.float32)}),
        ("K_target", {"K_target": np.ones((1, 4, 4), np.float32)}),
        ("K_source", {"K_source": np.zeros((1, 3, 3), np.float32)}),
        ("T_source_from_target", {"T_source_from_target": np.full((1, 4, 4), np.nan, np.float32)}),
        ("T_source_from_target", {"T_source_from_target": np.eye(3, dtype=np.float32)[None]}),
    ],
)
def test_bad_input_names_the_argument(argument, kwargs):
    arguments = {
        "target_depth": np.ones((1, H, W, 1), np.float32),
        "source_image": np.ones((1, H, W, 3), np.float32),
        "K_target": K[None],
        "K_source": K[None],
        "T_source_from_target": np.eye(4, dtype=np.float32)[None],
    }
    arguments.update(kwargs)
    with pytest.raises(ValueError, match=argument):
        geometry.warp(**arguments)
    with pytest.raises(InputError):
        geometry.warp(**arguments)
