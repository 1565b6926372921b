"""Point clouds from depth: known points, planes that stay planes (analytic and rendered), PLY bytes, bad input."""

import math
import struct
import subprocess
import sys

import numpy as np
import pytest

from rmd_tf.errors import FormatError, InputError
from rmd_tf.predict import point_cloud as pc
from rmd_tf.synthetic.raycast import default_intrinsics, look_pose
from rmd_tf.synthetic.render import render
from rmd_tf.synthetic.scenes import Scene, Surface

# Not centred (the centre of 3 x 4 is (1.5, 1)) and fx != fy: catches half-pixel shifts and swaps.
K_SMALL = np.array([[2.0, 0.0, 1.0], [0.0, 4.0, 0.5], [0.0, 0.0, 1.0]])
HEADER = (
    "ply\n"
    "format binary_little_endian 1.0\n"
    "comment rmd_tf camera frame: OpenCV axes (x right, y down, z forward); units: those of the depth map\n"
    "element vertex {}\n"
    "property float x\nproperty float y\nproperty float z\n"
    "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    "end_header\n"
)


def fit_plane(points):
    """Unit normal [3], offset d (n . X = d) and RMS residual of a least-squares plane."""
    points = points.astype(np.float64)
    centroid = points.mean(axis=0)
    normal = np.linalg.svd(points - centroid, full_matrices=False)[2][-1]
    residual = (points - centroid) @ normal
    return normal, float(normal @ centroid), float(np.sqrt(np.mean(residual**2)))


def test_known_depth_gives_hand_computed_points():
    points, pixel_index = pc.points_from_depth(np.full((3, 4), 2.0, np.float32), K_SMALL)
    # X = (u - 1) / 2 * 2 per column, Y = (v - 0.5) / 4 * 2 per row, Z = depth (z-depth, not ray length).
    np.testing.assert_array_equal(pixel_index, np.arange(12))
    np.testing.assert_allclose(points[:, 0].reshape(3, 4), [[-1.0, 0.0, 1.0, 2.0]] * 3)
    np.testing.assert_allclose(points[:, 1].reshape(3, 4), [[-0.25] * 4, [0.25] * 4, [0.75] * 4])
    np.testing.assert_array_equal(points[:, 2], 2.0)
    assert points.dtype == np.float32

    depth = np.arange(1.0, 13.0).reshape(3, 4)
    points, _ = pc.points_from_depth(depth, K_SMALL)
    np.testing.assert_array_equal(points[:, 2], depth.ravel())
    assert points[11].tolist() == pytest.approx([12.0 * 2 / 2, 12.0 * 1.5 / 4, 12.0])  # u = 3, v = 2


def test_skewed_intrinsics_match_a_general_inverse():
    """geometry.backproject's depth * K^-1 [u, v, 1] with skew, against np.linalg.solve (no TensorFlow here)."""
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 20.0, (7, 9)).astype(np.float32)
    K = np.array([[11.0, 0.7, 3.2], [0.0, 13.0, 4.1], [0.0, 0.0, 1.0]])
    v, u = np.mgrid[0:7, 0:9].reshape(2, -1).astype(np.float64)
    expected = (np.linalg.solve(K, np.stack([u, v, np.ones_like(u)])) * depth.ravel()).T
    points, _ = pc.points_from_depth(depth, K)
    np.testing.assert_allclose(points, expected, rtol=1e-6, atol=1e-6)


def test_tilted_plane_comes_back_as_plane():
    height, width = 120, 160
    K = pc.intrinsics_from_field_of_view(height, width)
    normal, offset = np.array([0.3, -0.5, 1.0]) / np.linalg.norm([0.3, -0.5, 1.0]), 3.0
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.einsum("ij,hwj->hwi", np.linalg.inv(K), np.stack([u, v, np.ones_like(u)], -1))
    depth = (offset / (rays @ normal)).astype(np.float32)  # z(u, v) = d / (n . K^-1 [u, v, 1])
    points, _ = pc.points_from_depth(depth, K)
    assert len(points) == height * width
    fitted, fitted_offset, rms = fit_plane(points)
    sign = np.sign(fitted @ normal)
    np.testing.assert_allclose(sign * fitted, normal, atol=1e-5)
    assert sign * fitted_offset == pytest.approx(offset, rel=1e-5)
    assert rms < 1e-5 * offset


def test_rendered_wall_and_floor_lie_on_their_planes():
    """The project's renderer: a wall z = 5 and a floor y = 1 (world), seen by a turned, tilted camera."""
    rng = np.random.default_rng(1)
    wall = Surface(np.array([-100.0, -100.0, 5.0]), np.array([100.0, 1.0, 5.0]), 2, -1,
                   rng.uniform(0, 1, (8, 8, 3)).astype(np.float32), 1.0)
    floor = Surface(np.array([-100.0, 1.0, -100.0]), np.array([100.0, 1.0, 5.0]), 1, -1,
                    rng.uniform(0, 1, (8, 8, 3)).astype(np.float32), 0.5)
    scene = Scene("indoor", 0, (wall, floor), path=None)
    height, width = 48, 64
    K = pc.intrinsics_from_field_of_view(height, width)
    cam_from_world = look_pose(np.array([0.4, 0.0, 0.5]), yaw_deg=20.0, pitch_deg=-15.0)
    image, depth = render(scene, K, cam_from_world, height, width, supersampling=1)
    image_rgb = np.round(image * 255).astype(np.uint8)

    points, colours = pc.read_ply(pc.point_cloud_ply(image_rgb, depth, K))
    rotation, translation = cam_from_world[:3, :3], cam_from_world[:3, 3]
    world = (points.astype(np.float64) - translation) @ rotation  # R^T (X - t), row-wise
    on_wall, on_floor = np.abs(world[:, 2] - 5.0) < 1e-4, np.abs(world[:, 1] - 1.0) < 1e-4
    assert np.all(on_wall | on_floor)
    assert 0.1 < on_floor.mean() < 0.9  # both surfaces seen
    np.testing.assert_array_equal(colours, image_rgb.reshape(-1, 3))


def test_invalid_pixels_are_dropped_and_colours_stay_with_their_pixels():
    height, width = 5, 7
    depth = np.random.default_rng(2).uniform(1.0, 9.0, (height, width)).astype(np.float32)
    for (row, column), bad in zip([(0, 0), (1, 3), (2, 6), (4, 2), (4, 6), (3, 3)],
                                  [0.0, -1.0, np.nan, np.inf, -np.inf, -0.0]):
        depth[row, column] = bad
    rows, columns = np.mgrid[0:height, 0:width]
    image = np.stack([rows * 40, columns * 30, np.full_like(rows, 7)], -1).astype(np.uint8)

    points, pixel_index = pc.points_from_depth(depth, K_SMALL)
    valid = np.isfinite(depth) & (depth > 0)
    np.testing.assert_array_equal(pixel_index, np.flatnonzero(valid))
    points, colours = pc.read_ply(pc.point_cloud_ply(image, depth, K_SMALL))
    assert len(points) == valid.sum() == height * width - 6
    # Project each point back: its colour names the pixel it came from.
    u = K_SMALL[0, 0] * points[:, 0] / points[:, 2] + K_SMALL[0, 2]
    v = K_SMALL[1, 1] * points[:, 1] / points[:, 2] + K_SMALL[1, 2]
    np.testing.assert_allclose(u, colours[:, 1] / 30, atol=1e-4)
    np.testing.assert_allclose(v, colours[:, 0] / 40, atol=1e-4)


def test_ply_round_trip_and_exact_bytes():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(1000, 3)).astype(np.float32)
    colours = rng.integers(0, 256, (1000, 3), dtype=np.uint8)
    data = pc.ply_bytes(points, colours)
    header = HEADER.format(1000).encode("ascii")
    assert data.startswith(header) and len(data) == len(header) + 1000 * 15
    assert data[len(header):len(header) + 15] == struct.pack("<fffBBB", *points[0], *colours[0])
    read_points, read_colours = pc.read_ply(data)
    np.testing.assert_array_equal(read_points, points)
    np.testing.assert_array_equal(read_colours, colours)

    empty = pc.ply_bytes(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))
    assert empty == HEADER.format(0).encode("ascii")
    read_points, read_colours = pc.read_ply(empty)
    assert read_points.shape == read_colours.shape == (0, 3)
    assert len(pc.read_ply(pc.point_cloud_ply(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2)), K_SMALL))[0]) == 0

    with_scale = pc.ply_bytes(points, colours, comments=["depth scaled by median 4.2"])
    assert b"comment depth scaled by median 4.2\nelement vertex 1000\n" in with_scale
    np.testing.assert_array_equal(pc.read_ply(with_scale)[0], points)


def test_one_megapixel_cloud_round_trips():
    depth = np.random.default_rng(4).uniform(1.0, 50.0, (1000, 1000)).astype(np.float32)
    image = np.zeros((1000, 1000, 3), np.uint8)
    data = pc.point_cloud_ply(image, depth, pc.intrinsics_from_field_of_view(1000, 1000))
    points, _ = pc.read_ply(data)
    np.testing.assert_array_equal(points[:, 2], depth.ravel())


@pytest.mark.parametrize("data, message", [
    (b"not a ply", "not a PLY"),
    (HEADER.format(0).replace("ply", "plx", 1).encode(), "not a PLY"),
    (HEADER.format(1).replace("binary_little_endian", "ascii").encode() + b"0 0 0 1 2 3\n", "expected"),
    (HEADER.format(1).replace("uchar blue", "float blue").encode() + bytes(15), "expected"),
    (HEADER.format(1).replace("end_header", "element face 0\nend_header").encode() + bytes(15), "expected"),
    (HEADER.format(2).encode() + bytes(15), "2 vertices need 30 bytes, got 15"),
    (HEADER.format(1).encode() + bytes(16), "1 vertices need 15 bytes, got 16"),
])
def test_read_ply_refuses_other_layouts(data, message):
    with pytest.raises(FormatError, match=f"cloud.ply: .*{message}"):
        pc.read_ply(data, name="cloud.ply")


def test_field_of_view_intrinsics():
    K = pc.intrinsics_from_field_of_view(120, 160, 90.0)
    np.testing.assert_allclose(K, [[80.0, 0.0, 79.5], [0.0, 80.0, 59.5], [0.0, 0.0, 1.0]])
    assert pc.DEFAULT_FIELD_OF_VIEW_DEG == 60.0
    np.testing.assert_allclose(pc.intrinsics_from_field_of_view(120, 160), default_intrinsics(120, 160))
    np.testing.assert_allclose(pc.intrinsics_from_field_of_view(1, 1, 90.0)[:2, 2], [0.0, 0.0])


@pytest.mark.parametrize("size, fov", [((120, 160), 0.0), ((120, 160), 180.0), ((120, 160), -30.0),
                                       ((120, 160), math.nan), ((0, 160), 60.0), ((120, 0), 60.0),
                                       ((12.5, 160), 60.0)])
def test_bad_field_of_view_or_size(size, fov):
    with pytest.raises(InputError, match="field of view|image size"):
        pc.intrinsics_from_field_of_view(*size, fov)


def test_parse_intrinsics():
    assert pc.parse_intrinsics("500,510.5,319.5,239.5") == (500.0, 510.5, 319.5, 239.5)
    assert pc.parse_intrinsics(" 500, 500, -3, 1e2") == (500.0, 500.0, -3.0, 100.0)
    np.testing.assert_array_equal(pc.intrinsics_matrix(2.0, 4.0, 1.0, 0.5), K_SMALL)


@pytest.mark.parametrize("text", ["", "1,2,3", "1,2,3,4,5", "a,b,c,d", "1;2;3;4", "0,1,2,3", "1,-1,2,3",
                                  "nan,1,1,1", "1,inf,1,1", "1,1,1,-inf"])
def test_bad_intrinsics_text_names_the_flag(text):
    with pytest.raises(InputError, match="--intrinsics must be fx,fy,cx,cy"):
        pc.parse_intrinsics(text)


@pytest.mark.parametrize("K, message", [
    (np.eye(3)[:2], "real \\[3, 3\\]"),
    (np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 2]]), "last row"),
    (np.array([[1.0, 0, 0], [0.5, 1, 0], [0, 0, 1]]), "K\\[1, 0\\]"),
    (np.array([[1.0, 0, 0], [0, 1, 0], [0.1, 0, 1]]), "last row"),
    (np.diag([0.0, 1.0, 1.0]), "fx, fy > 0"),
    (np.diag([1.0, -1.0, 1.0]), "fx, fy > 0"),
    (np.array([[1.0, 0, np.nan], [0, 1, 0], [0, 0, 1]]), "non-finite"),
])
def test_bad_intrinsics_matrix(K, message):
    with pytest.raises(InputError, match=f"intrinsics K .*{message}"):
        pc.points_from_depth(np.ones((3, 4)), K)


def test_bad_arrays():
    with pytest.raises(InputError, match="depth must be a real \\[H, W\\]"):
        pc.points_from_depth(np.ones((3, 4, 1)), K_SMALL)
    with pytest.raises(InputError, match="same size"):
        pc.point_cloud_ply(np.zeros((3, 5, 3), np.uint8), np.ones((3, 4)), K_SMALL)
    with pytest.raises(InputError, match="image must be uint8 RGB"):
        pc.point_cloud_ply(np.zeros((3, 4, 3), np.float32), np.ones((3, 4)), K_SMALL)
    with pytest.raises(InputError, match="colours must be uint8"):
        pc.ply_bytes(np.zeros((2, 3), np.float32), np.zeros((2, 3), np.int64))
    with pytest.raises(InputError, match="points must be a float"):
        pc.ply_bytes(np.zeros((2, 2), np.float32), np.zeros((2, 2), np.uint8))
    with pytest.raises(InputError, match="points must be finite"):
        pc.ply_bytes(np.array([[0.0, np.nan, 1.0]]), np.zeros((1, 3), np.uint8))
    with pytest.raises(InputError, match="one line"):
        pc.ply_bytes(np.zeros((1, 3)), np.zeros((1, 3), np.uint8), comments=["two\nlines"])


def test_import_is_tensorflow_free():
    code = "import rmd_tf.predict.point_cloud, sys; assert 'tensorflow' not in sys.modules, 'TensorFlow imported'"
    result = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
