"""Tests for rmd_tf/evaluation/benchmarks/kitti.py (and the split files and layout of
rmd_tf/devkits/kitti.py) on KITTI-format files written in tmp_path.

Calibration values are the real 2011_09_26 ones (1242 x 375 images); the Velodyne points are
placed by inverting that calibration here, so each lands on a pixel the test chooses.
"""

import cv2
import numpy as np
import pytest

from rmd_tf.devkits.kitti import SplitEntry, frames_by_drive, read_split, stereo_frames
from rmd_tf.errors import FormatError, InputError
from rmd_tf.evaluation.benchmarks import kitti
from rmd_tf.evaluation.metrics import evaluate_image

DATE = "2011_09_26"
DRIVE = "2011_09_26_drive_0002_sync"
FRAME = 69
WIDTH, HEIGHT = 1242, 375
NAME = f"{DRIVE}/image_02/{FRAME:010d}"

P_RECT = {
    0: "7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 "
       "1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00",
    1: "7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 "
       "1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00",
    2: "7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
       "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03",
    3: "7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 "
       "1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03",
}
R_RECT_00 = ("9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 "
             "7.402527e-03 4.351614e-03 9.999631e-01")
VELO_R = ("7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 "
          "9.998621e-01 7.523790e-03 1.480755e-02")
VELO_T = "-4.069766e-03 -7.631618e-02 -2.717806e-01"
K_RAW = "9.842439e+02 0 6.900000e+02 0 9.808141e+02 2.331966e+02 0 0 1"
IDENTITY = "1 0 0 0 1 0 0 0 1"


def matrix(text: str, rows: int) -> np.ndarray:
    return np.array(text.split(), dtype=np.float64).reshape(rows, -1)


def cam_to_cam_text() -> str:
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for camera in range(4):
        lines += [
            f"S_{camera:02d}: 1.392000e+03 5.120000e+02",
            f"K_{camera:02d}: {K_RAW}",
            f"D_{camera:02d}: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02",
            f"R_{camera:02d}: {IDENTITY}",
            f"T_{camera:02d}: 2.573699e-16 -1.059758e-16 1.614870e-16",
            f"S_rect_{camera:02d}: 1.242000e+03 3.750000e+02",
            f"R_rect_{camera:02d}: {R_RECT_00}",
            f"P_rect_{camera:02d}: {P_RECT[camera]}",
        ]
    return "\n".join(lines) + "\n"


VELO_TO_CAM_TEXT = (f"calib_time: 15-Mar-2012 11:37:16\nR: {VELO_R}\nT: {VELO_T}\n"
                    "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n")


def image_from_velo(camera: int) -> np.ndarray:
    """P_rect_0k · R_rect_00 · T_cam0_from_velo [3, 4], built here from the constants."""
    rect = np.eye(4)
    rect[:3, :3] = matrix(R_RECT_00, 3)
    velo = np.eye(4)
    velo[:3, :3], velo[:3, 3] = matrix(VELO_R, 3), matrix(VELO_T, 1)[0]
    return matrix(P_RECT[camera], 3) @ rect @ velo


def velo_point(u: float, v: float, z: float, camera: int = 2) -> list[float]:
    """Velodyne (x, y, z, reflectance) whose projection is (u, v) at projective depth z."""
    P = image_from_velo(camera)
    xyz = np.linalg.solve(P[:, :3], z * np.array([u, v, 1.0]) - P[:, 3])
    return [*xyz, 0.5]


def projective_z(point, camera: int = 2) -> float:
    """The camera_z ground truth of one point as stored in float32."""
    xyz = np.asarray(point[:3], np.float32).astype(np.float64)
    return float((image_from_velo(camera) @ np.append(xyz, 1.0))[2])


def write_scan(path, points) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.asarray(points, "<f4").reshape(-1, 4).tofile(path)


def write_image(path, seed: int = 0) -> np.ndarray:
    """A random RGB image written as BGR (as cv2 stores it); returns the RGB array."""
    rgb = np.random.default_rng(seed).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rgb[..., ::-1])
    return rgb


def frame_dir(root, kind: str):
    return root / DATE / DRIVE / kind / "data"


def make_kitti(root, points, split=f"{DATE}/{DRIVE} {FRAME:010d} l\n", cameras=(2,)):
    """One drive day with calibration, frame FRAME (scan and images) and eigen_test_files.txt."""
    (root / DATE).mkdir(parents=True, exist_ok=True)
    (root / DATE / "calib_cam_to_cam.txt").write_text(cam_to_cam_text())
    (root / DATE / "calib_velo_to_cam.txt").write_text(VELO_TO_CAM_TEXT)
    write_scan(frame_dir(root, "velodyne_points") / f"{FRAME:010d}.bin", points)
    images = {camera: write_image(frame_dir(root, f"image_0{camera}") / f"{FRAME:010d}.png", camera)
              for camera in cameras}
    (root / "eigen_test_files.txt").write_text(split)
    return images


def depth_map(points, depth_kind: str, camera: int = 2) -> np.ndarray:
    stored = np.asarray(points, np.float32)
    return kitti.velodyne_depth_map(stored, image_from_velo(camera), (WIDTH, HEIGHT), depth_kind)


# ------------------------------------------------------------------ projection
def test_point_lands_on_its_pixel_with_either_depth():
    # Projects to (u, v) = (601.2, 200.8): column round(601.2) - 1 = 600, row round(200.8) - 1 = 200.
    point = velo_point(601.2, 200.8, 12.0)
    velodyne_x = float(np.float32(point[0]))
    assert velodyne_x == pytest.approx(12.27, abs=0.02)  # the Velodyne sits ~0.27 m behind camera 0
    for kind, expected in (("velodyne_x", velodyne_x), ("camera_z", projective_z(point))):
        depth = depth_map([point], kind)
        assert depth.shape == (HEIGHT, WIDTH) and depth.dtype == np.float32
        assert np.argwhere(depth > 0).tolist() == [[200, 600]]
        np.testing.assert_allclose(depth[200, 600], expected, rtol=1e-6)
    assert projective_z(point) == pytest.approx(12.0, abs=1e-5)


def test_pixel_is_rounded_then_shifted_by_one_at_the_borders():
    uv_kept = {(0.6, 0.6): (0, 0), (WIDTH + 0.4, HEIGHT + 0.4): (HEIGHT - 1, WIDTH - 1)}
    dropped = [(-0.4, 10.0), (10.0, -0.4), (WIDTH + 0.6, 10.0), (10.0, HEIGHT + 0.6)]
    points = [velo_point(u, v, 20.0) for u, v in [*uv_kept, *dropped]]
    depth = depth_map(points, "camera_z")
    assert sorted(map(tuple, np.argwhere(depth > 0).tolist())) == sorted(uv_kept.values())


def test_points_behind_are_dropped_and_the_nearest_point_wins():
    near, far = velo_point(601.2, 200.8, 10.0), velo_point(601.3, 200.7, 20.0)
    behind = velo_point(601.2, 200.8, -5.0)  # projects onto the same pixel from behind
    alone_behind = velo_point(300.0, 250.0, -5.0)
    assert behind[0] < 0 and alone_behind[0] < 0
    for order in ([far, behind, near, alone_behind], [near, alone_behind, far, behind]):
        for kind in kitti.DEPTH_KINDS:
            depth = depth_map(order, kind)
            assert np.argwhere(depth > 0).tolist() == [[200, 600]]
            expected = np.float32(near[0]) if kind == "velodyne_x" else projective_z(near)
            np.testing.assert_allclose(depth[200, 600], expected, rtol=1e-6)


def test_negative_projective_depth_becomes_zero():
    # Velodyne x >= 0 but 0.1 m behind the camera plane: kept by the x >= 0 rule (as in the
    # reference); camera_z is negative there and becomes unknown, velodyne_x stays positive.
    point = velo_point(700.2, 100.2, -0.1)
    assert point[0] > 0
    assert depth_map([point], "camera_z")[99, 699] == 0.0
    assert depth_map([point], "velodyne_x")[99, 699] == np.float32(point[0])


def test_garg_crop_truncates_like_the_reference():
    mask = kitti.garg_crop((375, 1242))
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (153, 371, 44, 1197)
    assert mask.sum() == (371 - 153) * (1197 - 44)
    # 0.99189189 * 370 = 366.99999... truncates to 366.
    rows, cols = np.nonzero(kitti.garg_crop((370, 1226)))
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (151, 366, 44, 1181)


# ------------------------------------------------------------------ benchmark
def test_load_gives_velodyne_ground_truth_mask_and_K(tmp_path):
    inside = [velo_point(u + 1.2, v + 0.8, z) for u, v, z in ((600, 200, 12.0), (100, 300, 30.0), (900, 360, 55.0))]
    above_crop = velo_point(601.2, 50.8, 40.0)
    images = make_kitti(tmp_path, [*inside, above_crop])
    benchmark = kitti.KittiEigen(tmp_path)
    assert benchmark.names() == [NAME] and len(benchmark) == 1
    assert benchmark.protocol == kitti.Protocol(min_depth=1e-3, max_depth=80.0, median_scaling=True)
    sample = benchmark.load(NAME)
    assert sample.name == NAME
    np.testing.assert_array_equal(sample.image, images[2])
    assert sample.depth.shape == sample.mask.shape == (HEIGHT, WIDTH)
    assert sample.depth[50, 600] == np.float32(above_crop[0]) and not sample.mask[50, 600]
    assert np.argwhere(sample.mask).tolist() == [[200, 600], [300, 100], [360, 900]]
    assert [sample.depth[200, 600], sample.depth[300, 100], sample.depth[360, 900]] == [
        np.float32(p[0]) for p in inside
    ]
    np.testing.assert_array_equal(sample.K, matrix(P_RECT[2], 3)[:, :3])

    prediction = np.where(sample.depth > 0, sample.depth, 1.0)
    protocol = benchmark.protocol
    scores = evaluate_image(prediction, sample.depth, sample.mask, median_scaling=True,
                            min_depth=protocol.min_depth, max_depth=protocol.max_depth)
    assert scores["abs_rel"] == 0.0 and scores["delta1"] == 1.0


def test_camera_z_kind_through_the_benchmark(tmp_path):
    point = velo_point(601.2, 200.8, 12.0)
    make_kitti(tmp_path, [point])
    depth = kitti.KittiEigen(tmp_path, depth_kind="camera_z").load(NAME).depth
    np.testing.assert_allclose(depth[200, 600], projective_z(point), rtol=1e-6)
    assert depth[200, 600] != np.float32(point[0])


def test_right_camera_lines_use_image_03_and_P_rect_03(tmp_path):
    point = velo_point(401.2, 250.8, 15.0, camera=3)
    images = make_kitti(tmp_path, [point], split=f"{DATE}/{DRIVE} {FRAME} r\n", cameras=(2, 3))
    benchmark = kitti.KittiEigen(tmp_path, depth_kind="camera_z")
    name = f"{DRIVE}/image_03/{FRAME:010d}"
    assert benchmark.names() == [name]
    sample = benchmark.load(name)
    np.testing.assert_array_equal(sample.image, images[3])
    np.testing.assert_array_equal(sample.K, matrix(P_RECT[3], 3)[:, :3])
    assert np.argwhere(sample.depth > 0).tolist() == [[250, 400]]
    np.testing.assert_allclose(sample.depth[250, 400], projective_z(point, camera=3), rtol=1e-6)


def test_jpg_is_accepted_and_png_preferred(tmp_path):
    images = make_kitti(tmp_path, [velo_point(601.2, 200.8, 12.0)])
    png = frame_dir(tmp_path, "image_02") / f"{FRAME:010d}.png"
    jpg = png.with_suffix(".jpg")
    assert cv2.imwrite(str(jpg), np.zeros((HEIGHT, WIDTH, 3), np.uint8))
    np.testing.assert_array_equal(kitti.KittiEigen(tmp_path).load(NAME).image, images[2])
    png.unlink()
    np.testing.assert_array_equal(kitti.KittiEigen(tmp_path).load(NAME).image, 0)


# ------------------------------------------------------------------ split file
def test_both_split_formats_keep_line_order(tmp_path):
    monodepth2 = tmp_path / "md2.txt"
    monodepth2.write_text(f"{DATE}/{DRIVE} 0000000069 l\n\n{DATE}/{DRIVE} 5 r\n{DATE}/{DRIVE} 0000000003\n")
    eigen = tmp_path / "eigen.txt"
    eigen.write_text(
        f"{DATE}/{DRIVE}/image_02/data/0000000069.png {DATE}/{DRIVE}/image_03/data/0000000069.png\n"
        f"{DATE}/{DRIVE}/image_03/data/0000000005.jpg\n"
        f"{DATE}/{DRIVE}/image_02/data/0000000003.jpg\n"
    )
    expected = [f"{DRIVE}/image_02/0000000069", f"{DRIVE}/image_03/0000000005", f"{DRIVE}/image_02/0000000003"]
    for split in (monodepth2, eigen):
        assert kitti.KittiEigen(tmp_path / "absent", split_file=split).names() == expected
    assert kitti.read_eigen_split(eigen)[1] == SplitEntry(DATE, DRIVE, 5, 3)


def test_default_split_file_and_its_absence(tmp_path):
    (tmp_path / "test_files.txt").write_text(f"{DATE}/{DRIVE} 1 l\n")
    assert kitti.KittiEigen(tmp_path).names() == [f"{DRIVE}/image_02/0000000001"]
    (tmp_path / "eigen_test_files.txt").write_text(f"{DATE}/{DRIVE} 2 l\n")
    assert kitti.KittiEigen(tmp_path).names() == [f"{DRIVE}/image_02/0000000002"]
    with pytest.raises(FormatError, match="eigen_test_files.txt or test_files.txt"):
        kitti.KittiEigen(tmp_path / "empty")


@pytest.mark.parametrize("bad_line", [f"{DATE}/{DRIVE} 0x45 l", f"{DATE}/{DRIVE} 69 x", f"{DRIVE} 69 l",
                                      f"{DATE}/{DRIVE}/image_01/data/0000000069.png", f"{DATE}/{DRIVE}/1/2"])
def test_malformed_split_line_names_file_and_line(tmp_path, bad_line):
    split = tmp_path / "split.txt"
    split.write_text(f"{DATE}/{DRIVE} 1 l\n{DATE}/{DRIVE} 2 l\n{bad_line}\n")
    with pytest.raises(FormatError, match=r"split\.txt:3: expected"):
        kitti.KittiEigen(tmp_path, split_file=split).names()


def test_duplicate_and_empty_splits_are_refused(tmp_path):
    split = tmp_path / "split.txt"
    split.write_text(f"{DATE}/{DRIVE} 69 l\n{DATE}/{DRIVE}/image_02/data/0000000069.png\n")
    with pytest.raises(FormatError, match="split.txt:2: .* already listed on line 1"):
        kitti.read_eigen_split(split)
    split.write_text("\n\n")
    with pytest.raises(FormatError, match="lists no images"):
        kitti.read_eigen_split(split)


def test_preprocessing_reads_a_split_as_frames_per_drive(tmp_path):
    # rmd-kitti uses both cameras of every listed frame: sides and repeated lines collapse.
    other = "2011_09_28_drive_0001_sync"
    split = tmp_path / "train_files.txt"
    split.write_text(f"2011_09_28/{other} 7 r\n{DATE}/{DRIVE} 12 l\n\n{DATE}/{DRIVE} 3 r\n"
                     f"{DATE}/{DRIVE} 12 r\n{DATE}/{DRIVE} 12 l\n{DATE}/{DRIVE}/image_02/data/0000000004.png\n")
    entries = read_split(split, allow_repeats=True)
    assert len(entries) == 5  # the second '12 l' counts once
    assert frames_by_drive(entries) == {f"2011_09_28/{other}": [7], f"{DATE}/{DRIVE}": [3, 4, 12]}
    with pytest.raises(FormatError, match=r"train_files\.txt:6: .* already listed on line 2"):
        read_split(split)
    split.write_text(f"{DATE}/{DRIVE} 12 l\n{DATE}/{DRIVE} twelve l\n")
    with pytest.raises(FormatError, match=r"train_files\.txt:2: expected"):
        read_split(split, allow_repeats=True)
    with pytest.raises(FormatError, match="absent.txt: missing"):
        read_split(tmp_path / "absent.txt", allow_repeats=True)


def test_stereo_frames_lists_frames_with_both_images(tmp_path):
    for camera, frames in ((2, (0, 1, 2)), (3, (1, 2, 3))):
        for frame in frames:
            write_image(frame_dir(tmp_path, f"image_0{camera}") / f"{frame:010d}.png")
    (frame_dir(tmp_path, "image_02") / "0000000005.jpg").write_bytes(b"")
    assert stereo_frames(tmp_path, ".png") == {f"{DATE}/{DRIVE}": [1, 2]}
    assert stereo_frames(tmp_path, ".jpg") == {}


def test_unknown_depth_kind_and_name(tmp_path):
    make_kitti(tmp_path, [velo_point(601.2, 200.8, 12.0)])
    with pytest.raises(InputError, match="depth_kind"):
        kitti.KittiEigen(tmp_path, depth_kind="range")
    with pytest.raises(FormatError, match="does not list"):
        kitti.KittiEigen(tmp_path).load(f"{DRIVE}/image_02/0000000070")


# ------------------------------------------------------------------ gt cache
def test_gt_cache_round_trips_and_replaces_the_scans(tmp_path):
    points = [velo_point(601.2, 200.8, 12.0), velo_point(100.2, 300.8, 30.0)]
    make_kitti(tmp_path, points, split=f"{DATE}/{DRIVE} {FRAME} l\n{DATE}/{DRIVE} 70 l\n")
    write_scan(frame_dir(tmp_path, "velodyne_points") / "0000000070.bin", points[:1])
    write_image(frame_dir(tmp_path, "image_02") / "0000000070.png")
    cache = tmp_path / "gt_depths.npz"
    benchmark = kitti.KittiEigen(tmp_path, gt_cache=cache)
    expected = [benchmark.load(name).depth for name in benchmark.names()]  # no file yet: from the scans
    calls = []
    assert kitti.export_gt_cache(benchmark, cache, progress=lambda *a: calls.append(a)) == 2
    assert calls == [(1, 2), (2, 2)]
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    with np.load(cache, allow_pickle=True) as archive:  # Monodepth2's layout
        data = archive["data"]
    assert data.dtype == object and data.shape == (2,) and data[0].dtype == np.float32
    for path in frame_dir(tmp_path, "velodyne_points").iterdir():
        path.unlink()
    cached = kitti.KittiEigen(tmp_path, gt_cache=cache)
    for name, depth in zip(cached.names(), expected):
        np.testing.assert_array_equal(cached.load(name).depth, depth)
    assert np.count_nonzero(expected[1]) == 1


def test_gt_cache_of_wrong_length_or_shape_is_refused(tmp_path):
    make_kitti(tmp_path, [velo_point(601.2, 200.8, 12.0)])
    cache = tmp_path / "gt_depths.npz"
    maps = np.empty(2, dtype=object)
    maps[0], maps[1] = np.zeros((HEIGHT, WIDTH), np.float32), np.zeros((HEIGHT, WIDTH), np.float32)
    np.savez_compressed(cache, data=maps)
    with pytest.raises(FormatError, match=r"gt_depths\.npz: 2 depth maps for the 1 images"):
        kitti.KittiEigen(tmp_path, gt_cache=cache).load(NAME)
    np.savez_compressed(cache, data=np.zeros((1, HEIGHT, WIDTH - 1), np.float32))
    with pytest.raises(FormatError, match=r"gt_depths\.npz: entry 0 is \(375, 1241\)"):
        kitti.KittiEigen(tmp_path, gt_cache=cache).load(NAME)
    cache.write_bytes(b"not an archive")
    with pytest.raises(FormatError, match=r"gt_depths\.npz: not a gt_depths\.npz"):
        kitti.KittiEigen(tmp_path, gt_cache=cache).load(NAME)


# ------------------------------------------------------------------ bad files
def test_names_reads_only_the_split_file(tmp_path):
    (tmp_path / "eigen_test_files.txt").write_text(f"{DATE}/{DRIVE} {FRAME} l\n")
    benchmark = kitti.KittiEigen(tmp_path)
    assert benchmark.names() == [NAME]
    with pytest.raises(FormatError, match="calib_cam_to_cam.txt: missing"):
        benchmark.load(NAME)


@pytest.mark.parametrize("relative", [
    f"{DATE}/calib_cam_to_cam.txt",
    f"{DATE}/calib_velo_to_cam.txt",
    f"{DATE}/{DRIVE}/image_02/data/{FRAME:010d}.png",
    f"{DATE}/{DRIVE}/velodyne_points/data/{FRAME:010d}.bin",
])
def test_missing_file_is_named(tmp_path, relative):
    make_kitti(tmp_path, [velo_point(601.2, 200.8, 12.0)])
    (tmp_path / relative).unlink()
    with pytest.raises(FormatError, match=f"{tmp_path / relative}: missing"):
        kitti.KittiEigen(tmp_path).load(NAME)


def test_truncated_scan_and_bad_calibration_are_named(tmp_path):
    make_kitti(tmp_path, [velo_point(601.2, 200.8, 12.0)])
    scan = frame_dir(tmp_path, "velodyne_points") / f"{FRAME:010d}.bin"
    scan.write_bytes(scan.read_bytes() + b"\0" * 4)
    with pytest.raises(FormatError, match=f"{scan}: 20 bytes is not a whole number of 16-byte points"):
        kitti.KittiEigen(tmp_path).load(NAME)
    calib = tmp_path / DATE / "calib_cam_to_cam.txt"
    calib.write_text(cam_to_cam_text().replace("P_rect_02:", "P_rect_2x:"))
    with pytest.raises(FormatError, match="calib_cam_to_cam.txt: missing key 'P_rect_02'"):
        kitti.KittiEigen(tmp_path).load(NAME)


def test_image_of_another_size_than_S_rect_is_refused(tmp_path):
    make_kitti(tmp_path, [velo_point(601.2, 200.8, 12.0)])
    png = frame_dir(tmp_path, "image_02") / f"{FRAME:010d}.png"
    assert cv2.imwrite(str(png), np.zeros((HEIGHT, WIDTH - 2, 3), np.uint8))
    with pytest.raises(FormatError, match=r"0000000069\.png: image is 1240x375, S_rect_02 of 2011_09_26 says 1242x375"):
        kitti.KittiEigen(tmp_path).load(NAME)
