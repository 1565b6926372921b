"""Tests of the synthetic scene renderer: determinism, depth ranges, exact geometry, textures."""

import json

import cv2
import numpy as np
import pytest

from rmd_tf import geometry, synthetic
from rmd_tf.errors import InputError

HEIGHT, WIDTH = 240, 320
KINDS = ("indoor", "outdoor")


@pytest.fixture(scope="module")
def stereo_pairs():
    return {kind: synthetic.render_stereo_pair(kind, 0, HEIGHT, WIDTH) for kind in KINDS}


@pytest.fixture(scope="module")
def sequences():
    return {kind: synthetic.render_sequence(kind, 1, 12, HEIGHT, WIDTH) for kind in KINDS}


def view_pairs(stereo_pairs, sequences):
    """(name, image1, image2, depth1, depth2, K, T_2_from_1) for both captures of both kinds."""
    pairs = []
    for kind in KINDS:
        p = stereo_pairs[kind]
        pairs.append((f"{kind} stereo", p.image1, p.image2, p.depth1, p.depth2, p.K, p.T_2_from_1))
        s = sequences[kind]
        T = geometry.relative_pose(s.cam_from_world[3], s.cam_from_world[0])
        pairs.append(
            (f"{kind} frames 0-3", s.images[0], s.images[3], s.depths[0], s.depths[3], s.K, T)
        )
    return pairs


def reproject(depth1, K, T_2_from_1):
    """Pixel (u, v) [H, W] each view-1 pixel lands on in view 2, and its z there [H, W]."""
    height, width = depth1.shape
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).reshape(3, -1))
    points = T_2_from_1[:3, :3] @ (rays * depth1.reshape(1, -1)) + T_2_from_1[:3, 3:]
    pixels = K @ points
    shape = depth1.shape
    u2 = (pixels[0] / pixels[2]).reshape(shape)
    v2 = (pixels[1] / pixels[2]).reshape(shape)
    return u2, v2, points[2].reshape(shape)


def bilinear(values, u, v):
    """Bilinear samples [M] of values [H, W] at (u, v) [M] inside the image."""
    height, width = values.shape
    u0 = np.clip(np.floor(u).astype(int), 0, width - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, height - 2)
    fu, fv = u - u0, v - v0
    top = values[v0, u0] * (1 - fu) + values[v0, u0 + 1] * fu
    bottom = values[v0 + 1, u0] * (1 - fu) + values[v0 + 1, u0 + 1] * fu
    return top * (1 - fv) + bottom * fv


def masked_mean(values, mask):
    return float((values * mask).sum() / mask.sum())


# --------------------------------------------------------------- determinism
def test_same_seed_gives_identical_views_and_other_seeds_differ():
    first = synthetic.render_stereo_pair("outdoor", 7, 48, 64)
    again = synthetic.render_stereo_pair("outdoor", 7, 48, 64)
    other = synthetic.render_stereo_pair("outdoor", 8, 48, 64)
    for name in ("image1", "image2", "depth1", "depth2", "cam_from_world1"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert not np.allclose(first.image1, other.image1)
    assert not np.allclose(first.depth1, other.depth1)

    sequence = synthetic.render_sequence("indoor", 7, 3, 48, 64)
    again = synthetic.render_sequence("indoor", 7, 3, 48, 64)
    other = synthetic.render_sequence("indoor", 8, 3, 48, 64)
    np.testing.assert_array_equal(sequence.images, again.images)
    np.testing.assert_array_equal(sequence.cam_from_world, again.cam_from_world)
    assert not np.allclose(sequence.depths, other.depths)


def test_unknown_kind_and_bad_arguments_raise_input_error():
    with pytest.raises(InputError, match="kind"):
        synthetic.make_scene("forest", 0)
    with pytest.raises(InputError, match="num_frames"):
        synthetic.render_sequence("indoor", 0, num_frames=1)
    with pytest.raises(InputError, match="baseline"):
        synthetic.render_stereo_pair("indoor", 0, 48, 64, baseline=-0.1)
    with pytest.raises(InputError):
        synthetic.default_intrinsics(0, 64)


# ------------------------------------------------------------- depth ranges
@pytest.mark.parametrize("seed", range(5))
def test_depth_has_no_holes_and_the_range_of_its_kind(seed):
    for kind in KINDS:
        sequence = synthetic.render_sequence(kind, seed, 6, 60, 80)
        pair = synthetic.render_stereo_pair(kind, seed, 60, 80)
        depth = np.concatenate([sequence.depths.ravel(), pair.depth1.ravel(), pair.depth2.ravel()])
        assert np.all(np.isfinite(depth)) and np.all(depth > 0.0)
        if kind == "indoor":
            assert 1.0 <= np.percentile(depth, 1) and np.percentile(depth, 99) <= 10.0
            assert 0.5 <= depth.min() and depth.max() <= 12.0
        else:
            assert depth.min() < 10.0 and depth.max() > 80.0
            assert depth.min() > 1.0 and depth.max() <= 160.0


def test_long_sequences_stay_inside_the_scene():
    sequence = synthetic.render_sequence("indoor", 3, 30, 36, 48)
    assert sequence.images.shape == (30, 36, 48, 3) and sequence.depths.min() > 0.5


def test_depth_comes_from_pixel_centres_whatever_the_supersampling():
    scene = synthetic.make_scene("indoor", 2)
    K = synthetic.default_intrinsics(48, 64)
    pose = scene.path.cam_from_world(0, 1)
    image1, depth1 = synthetic.render(scene, K, pose, 48, 64, supersampling=1)
    image3, depth3 = synthetic.render(scene, K, pose, 48, 64, supersampling=3)
    np.testing.assert_array_equal(depth1, depth3)
    assert image1.dtype == np.float32 and image1.shape == (48, 64, 3)
    assert 0.0 <= image3.min() and image3.max() <= 1.0
    assert 0.0 < np.abs(image1 - image3).mean() < 0.05  # anti-aliasing changes edges only


# ------------------------------------------------------------ cameras, poses
def test_default_intrinsics_put_the_principal_point_at_the_centre():
    K = synthetic.default_intrinsics(240, 320, fov_deg=90.0)
    np.testing.assert_allclose(K, [[160.0, 0, 159.5], [0, 160.0, 119.5], [0, 0, 1]])


def test_stereo_rig_moves_the_right_camera_by_the_baseline_along_x(stereo_pairs):
    pair = stereo_pairs["outdoor"]
    assert pair.baseline == pytest.approx(0.54)
    np.testing.assert_allclose(pair.T_2_from_1, geometry.pose_matrix(np.eye(3), [-0.54, 0, 0]))
    np.testing.assert_allclose(
        geometry.relative_pose(pair.cam_from_world2, pair.cam_from_world1), pair.T_2_from_1,
        atol=1e-12,
    )
    centre1 = geometry.invert_pose(pair.cam_from_world1)[:3, 3]
    centre2 = geometry.invert_pose(pair.cam_from_world2)[:3, 3]
    right = pair.cam_from_world1[0, :3]  # camera 1's x axis in world coordinates
    np.testing.assert_allclose(centre2 - centre1, 0.54 * right, atol=1e-12)
    narrow = synthetic.render_stereo_pair("indoor", 0, 48, 64, baseline=0.1)
    assert narrow.T_2_from_1[0, 3] == pytest.approx(-0.1)


def test_sequences_move_and_turn_like_a_handheld_camera(sequences):
    for kind, (low, high) in (("indoor", (0.05, 0.35)), ("outdoor", (0.3, 1.5))):
        poses = sequences[kind].cam_from_world
        centres = geometry.invert_pose(poses)[:, :3, 3]
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        assert np.all((low < steps) & (steps < high)), steps
        relative = geometry.relative_pose(poses[-1], poses[0])[:3, :3]
        turned = np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1)))
        assert 1.0 < turned < 20.0


# ---------------------------------------------------------- exact geometry
def test_reprojected_depth_matches_the_other_view(stereo_pairs, sequences):
    """Points of view 1 moved into view 2 have the z that view 2 renders there."""
    for name, _, _, depth1, depth2, K, T in view_pairs(stereo_pairs, sequences):
        u, v, z = reproject(depth1, K, T)
        lands = (u >= 0) & (u <= WIDTH - 1) & (v >= 0) & (v <= HEIGHT - 1) & (z > 0)
        assert lands.mean() > 0.5, name
        u, v, z = u[lands], v[lands], z[lands]
        nearest = depth2[np.round(v).astype(int), np.round(u).astype(int)]
        near_error = np.abs(z - nearest) / z
        # 1/z is affine in (u, v) over a plane, so its bilinear interpolation is
        # exact away from depth edges: a sharp test of poses and intrinsics.
        inverse_error = np.abs(1.0 / bilinear(1.0 / depth2, u, v) - z) / z
        assert np.mean(near_error < 0.05) > 0.95, name
        assert np.mean(inverse_error < 1e-4) > 0.9, name
        assert np.median(inverse_error) < 1e-6, name


def test_project_warp_reconstructs_the_first_view(stereo_pairs, sequences):
    """rmd_tf.geometry.warp with the true depth and pose turns view 2 into view 1."""
    for name, image1, image2, depth1, depth2, K, T in view_pairs(stereo_pairs, sequences):
        result = geometry.warp(
            target_depth=depth1[None, ..., None],
            source_image=image2[None],
            K_target=K[None].astype(np.float32),
            K_source=K[None].astype(np.float32),
            T_source_from_target=T[None].astype(np.float32),
            source_depth=depth2[None, ..., None],
        )
        mask = result.mask.numpy()[0, ..., 0]
        projected = result.projected_depth.numpy()[0, ..., 0]
        sampled = result.sampled_depth.numpy()[0, ..., 0]
        visible = mask * (np.abs(projected - sampled) < 0.01 * projected)  # not occluded
        warped_l1 = np.abs(result.image.numpy()[0] - image1).mean(-1)
        identity_l1 = np.abs(image2 - image1).mean(-1)
        assert mask.mean() > 0.5, name
        assert masked_mean(warped_l1, mask) < 0.03, name
        assert masked_mean(warped_l1, visible) < 0.025, name
        assert masked_mean(identity_l1, mask) > 4.0 * masked_mean(warped_l1, mask), name


# ----------------------------------------------------------------- textures
def sift_keypoints(image):
    gray = cv2.cvtColor(np.round(image * 255.0).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    return cv2.SIFT_create().detectAndCompute(gray, None)


def test_textures_give_sift_enough_keypoints(stereo_pairs, sequences):
    for kind in KINDS:
        frames = [stereo_pairs[kind].image1] + list(sequences[kind].images[::5])
        counts = [len(sift_keypoints(frame)[0]) for frame in frames]
        assert min(counts) >= 300, (kind, counts)


def test_sift_matches_of_a_stereo_pair_follow_the_epipolar_lines(stereo_pairs):
    """Unique textures: ratio-test matches of a rectified pair lie on the same row."""
    for kind in KINDS:
        pair = stereo_pairs[kind]
        keys1, descriptors1 = sift_keypoints(pair.image1)
        keys2, descriptors2 = sift_keypoints(pair.image2)
        candidates = cv2.BFMatcher().knnMatch(descriptors1, descriptors2, k=2)
        matches = [m for m, n in candidates if m.distance < 0.8 * n.distance]
        dy = np.array([keys1[m.queryIdx].pt[1] - keys2[m.trainIdx].pt[1] for m in matches])
        dx = np.array([keys1[m.queryIdx].pt[0] - keys2[m.trainIdx].pt[0] for m in matches])
        assert len(matches) >= 100, kind
        assert np.mean((np.abs(dy) < 1.0) & (dx > -1.0)) > 0.9, kind


# ------------------------------------------------------------------ writing
def test_written_sequence_reads_back_with_its_ground_truth(tmp_path):
    sequence = synthetic.render_sequence("outdoor", 4, 3, 48, 64)
    cameras_path = synthetic.write_sequence(tmp_path / "seq", sequence)
    cameras = json.loads(cameras_path.read_text())
    assert (cameras["kind"], cameras["seed"], cameras["capture"]) == ("outdoor", 4, "sequence")
    assert (cameras["height"], cameras["width"]) == (48, 64)
    np.testing.assert_allclose(cameras["K"], sequence.K)
    fx, fy, cx, cy = cameras["colmap_pinhole_params"]
    assert (fx, fy, cx, cy) == pytest.approx(
        (sequence.K[0, 0], sequence.K[1, 1], sequence.K[0, 2] + 0.5, sequence.K[1, 2] + 0.5)
    )
    assert len(cameras["frames"]) == 3
    for i, frame in enumerate(cameras["frames"]):
        bgr = cv2.imread(str(cameras_path.parent / frame["image"]), cv2.IMREAD_COLOR)
        expected = np.round(sequence.images[i] * 255.0).astype(np.uint8)
        np.testing.assert_array_equal(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), expected)
        depth = np.load(cameras_path.parent / frame["depth"])
        assert depth.dtype == np.float32
        np.testing.assert_array_equal(depth, sequence.depths[i])
        np.testing.assert_allclose(frame["cam_from_world"], sequence.cam_from_world[i])


def test_written_stereo_pair_names_left_and_right(tmp_path):
    pair = synthetic.render_stereo_pair("indoor", 5, 48, 64)
    cameras = json.loads(synthetic.write_stereo_pair(tmp_path, pair).read_text())
    names = [frame["image"] for frame in cameras["frames"]]
    assert names == ["images/left.png", "images/right.png"]
    assert cameras["baseline"] == pytest.approx(pair.baseline)
    np.testing.assert_allclose(cameras["frames"][1]["cam_from_world"], pair.cam_from_world2)
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == ["left.png", "right.png"]
