"""Tests for rmd_tf/devkits/kitti_calibration.py and mannequin.py: KITTI raw calibration and
Mannequin Challenge clip files."""

import math

import numpy as np
import pytest

from rmd_tf.devkits import kitti_calibration, mannequin
from rmd_tf.errors import FormatError, InputError

P_RECT_02 = (
    "7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
    "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03"
)
P_RECT_03 = (
    "7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 "
    "1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03"
)
IDENTITY = " ".join(f"{x:.6e}" for x in np.eye(3).ravel())


def camera_block(index: int, p_rect: str, x_offset: float) -> str:
    """The seven lines of one camera in calib_cam_to_cam.txt, with plausible values."""
    return "\n".join([
        f"S_{index:02d}: 1.392000e+03 5.120000e+02",
        f"K_{index:02d}: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 "
        "2.241806e+02 0.000000e+00 0.000000e+00 1.000000e+00",
        f"D_{index:02d}: -3.691481e-01 1.968681e-01 1.353473e-03 5.677587e-04 -6.770705e-02",
        f"R_{index:02d}: {IDENTITY}",
        f"T_{index:02d}: {x_offset:.6e} 5.954406e-03 -2.748786e-03",
        f"S_rect_{index:02d}: 1.242000e+03 3.750000e+02",
        f"R_rect_{index:02d}: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 "
        "-4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01",
        f"P_rect_{index:02d}: {p_rect}",
    ])


def cam_to_cam_text(p_rect_02: str = P_RECT_02, p_rect_03: str = P_RECT_03) -> str:
    plain = "7.215377e+02 0 6.095593e+02 {} 0 7.215377e+02 1.728540e+02 0 0 0 1 0"
    blocks = [
        camera_block(0, plain.format("0.000000e+00"), 0.0),
        camera_block(1, plain.format("-3.875744e+02"), -5.370000e-01),
        camera_block(2, p_rect_02, 5.956621e-02),
        camera_block(3, p_rect_03, -4.731050e-01),
    ]
    header = "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
    return header + "\n".join(blocks) + "\n"


def write(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# --------------------------------------------------------------------- KITTI
def test_read_kitti_calib_parses_every_key(tmp_path):
    path = write(tmp_path, "calib_cam_to_cam.txt", cam_to_cam_text())
    values = kitti_calibration.read_kitti_calib(path)
    assert values["calib_time"] == "09-Jan-2012 13:57:47"
    assert values["corner_dist"].tolist() == [0.0995]
    assert len(values) == 2 + 4 * 8
    assert values["P_rect_02"].shape == (12,)
    assert values["P_rect_02"][3] == pytest.approx(44.85728)
    assert values["D_03"].shape == (5,)
    assert values["S_rect_01"].tolist() == [1242.0, 375.0]


def test_stereo_calibration_from_real_kitti_values(tmp_path):
    path = write(tmp_path, "calib_cam_to_cam.txt", cam_to_cam_text())
    stereo = kitti_calibration.read_kitti_stereo(path)
    # (44.85728 + 339.5242) / 721.5377, computed by hand.
    assert stereo.baseline == pytest.approx(0.5327254279, abs=1e-6)
    expected_K = [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]]
    np.testing.assert_allclose(stereo.K_left, expected_K)
    np.testing.assert_allclose(stereo.K_right, expected_K)
    assert stereo.image_size == (1242, 375)
    T = stereo.T_right_from_left
    np.testing.assert_allclose(T[:3, :3], np.eye(3))
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    assert T[0, 3] == pytest.approx(-stereo.baseline, abs=2e-5)
    # The small P[1, 3], P[2, 3] entries give the y and z offsets (metres).
    dz = 2.729905e-3 - 2.745884e-3
    assert T[1, 3] == pytest.approx((2.199936 - 0.2163791 - 172.854 * dz) / 721.5377)
    assert T[2, 3] == pytest.approx(2.729905e-3 - 2.745884e-3)


def test_stereo_pose_reproduces_the_right_projection_matrix(tmp_path):
    stereo = kitti_calibration.read_kitti_stereo(write(tmp_path, "c.txt", cam_to_cam_text()))
    P2 = np.array(P_RECT_02.split(), float).reshape(3, 4)
    P3 = np.array(P_RECT_03.split(), float).reshape(3, 4)
    rng = np.random.default_rng(0)
    # Points in the rectified camera-0 frame, homogeneous.
    rect0 = np.c_[rng.uniform(-5, 5, (20, 2)), rng.uniform(2, 60, 20), np.ones(20)]
    left = (np.linalg.inv(stereo.K_left) @ (P2 @ rect0.T)).T  # the same points in the left camera
    right = (stereo.T_right_from_left @ np.c_[left, np.ones(20)].T).T[:, :3]
    via_pose = (stereo.K_right @ right.T).T
    via_P3 = (P3 @ rect0.T).T
    np.testing.assert_allclose(
        via_pose[:, :2] / via_pose[:, 2:], via_P3[:, :2] / via_P3[:, 2:], atol=1e-9
    )


def test_blank_lines_are_allowed(tmp_path):
    path = write(tmp_path, "c.txt", "\n" + cam_to_cam_text().replace("\n", "\n\n") + "\n  \n")
    assert kitti_calibration.read_kitti_stereo(path).image_size == (1242, 375)


def test_missing_key_names_file_and_key(tmp_path):
    lines = cam_to_cam_text().splitlines()
    text = "\n".join(line for line in lines if not line.startswith("P_rect_03"))
    path = write(tmp_path, "calib_cam_to_cam.txt", text)
    with pytest.raises(FormatError, match="P_rect_03") as error:
        kitti_calibration.read_kitti_stereo(path)
    assert str(path) in str(error.value)


def test_missing_key_in_a_dict_names_the_key():
    with pytest.raises(FormatError, match="P_rect_02"):
        kitti_calibration.kitti_stereo_calibration({"calib_time": "x"})


@pytest.mark.parametrize(
    "replace, with_text",
    [
        (P_RECT_02, " ".join(P_RECT_02.split()[:11])),  # 11 numbers
        ("D_00: -3.691481e-01", "D_00: -3.691481e-01 1.0"),  # 6 numbers
        ("corner_dist: 9.950000e-02", "corner_dist: 9.950000e-02 oops"),  # not a number
        ("corner_dist: 9.950000e-02", "corner_dist: nan"),  # not finite
        ("corner_dist: 9.950000e-02", "this line has no key"),  # garbage
        ("corner_dist: 9.950000e-02", "corner_dist:"),  # no values
        ("corner_dist: 9.950000e-02", "calib_time: again"),  # duplicate key
    ],
)
def test_malformed_line_names_file_and_line(tmp_path, replace, with_text):
    text = cam_to_cam_text().replace(replace, with_text, 1)
    line = next(i for i, row in enumerate(text.splitlines(), 1) if with_text in row)
    path = write(tmp_path, "calib_cam_to_cam.txt", text)
    with pytest.raises(FormatError) as error:
        kitti_calibration.read_kitti_calib(path)
    assert f"{path}:{line}:" in str(error.value)


def test_empty_kitti_file_is_an_error(tmp_path):
    with pytest.raises(FormatError, match="no calibration entries"):
        kitti_calibration.read_kitti_calib(write(tmp_path, "c.txt", "\n\n"))


def test_unrectified_pair_is_rejected(tmp_path):
    other = P_RECT_03.replace("1.728540e+02", "1.800000e+02")
    path = write(tmp_path, "c.txt", cam_to_cam_text(p_rect_03=other))
    with pytest.raises(FormatError, match="not rectified"):
        kitti_calibration.read_kitti_stereo(path)


VELO_TO_CAM = """calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 \
9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
"""


def test_read_velo_to_cam(tmp_path):
    T = kitti_calibration.read_kitti_velo_to_cam(write(tmp_path, "calib_velo_to_cam.txt", VELO_TO_CAM))
    assert T.shape == (4, 4)
    assert T[0, 1] == pytest.approx(-0.9999714)
    assert T[2, 0] == pytest.approx(0.9998621)
    np.testing.assert_allclose(T[:3, 3], [-4.069766e-03, -7.631618e-02, -2.717806e-01])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_velo_to_cam_errors_name_the_file(tmp_path):
    no_t = write(tmp_path, "no_t.txt", VELO_TO_CAM.replace("T: ", "X: "))
    with pytest.raises(FormatError, match="'T'") as error:
        kitti_calibration.read_kitti_velo_to_cam(no_t)
    assert str(no_t) in str(error.value)
    short = write(tmp_path, "short.txt", VELO_TO_CAM.replace("T: -4.069766e-03 ", "T: "))
    with pytest.raises(FormatError, match=f"{short}:3:"):
        kitti_calibration.read_kitti_velo_to_cam(short)
    scaled = write(tmp_path, "scaled.txt", VELO_TO_CAM.replace("R: 7.533745e-03", "R: 2.0"))
    with pytest.raises(FormatError, match="orthonormal"):
        kitti_calibration.read_kitti_velo_to_cam(scaled)


# -------------------------------------------------------- Mannequin Challenge
def rotation_y(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def frame_line(timestamp: int, degrees: float, translation) -> str:
    pose = np.c_[rotation_y(degrees), translation]
    numbers = [0.9, 1.6, 0.5, 0.48, 0.0, 0.0] + pose.ravel().tolist()
    return f"{timestamp} " + " ".join(repr(x) for x in numbers)


def clip_text() -> str:
    lines = [
        "https://www.youtube.com/watch?v=abcdefghijk",
        frame_line(66733, 0.0, [0.0, 0.0, 0.0]),
        frame_line(100100, 2.0, [0.1, -0.02, 0.05]),
        frame_line(133466, 4.0, [0.2, -0.04, 0.1]),
    ]
    return "\n".join(lines) + "\n"


def test_read_mannequin_clip(tmp_path):
    clip = mannequin.read_mannequin_clip(write(tmp_path, "clip.txt", clip_text()))
    assert clip.url == "https://www.youtube.com/watch?v=abcdefghijk"
    assert clip.timestamps_us.dtype == np.int64
    assert clip.timestamps_us.tolist() == [66733, 100100, 133466]
    np.testing.assert_allclose(clip.intrinsics_normalised, [[0.9, 1.6, 0.5, 0.48]] * 3)
    np.testing.assert_array_equal(clip.distortion, np.zeros((3, 2)))
    assert clip.cam_from_world.shape == (3, 4, 4)
    np.testing.assert_allclose(clip.cam_from_world[2, :3, :3], rotation_y(4.0), atol=1e-15)
    np.testing.assert_allclose(clip.cam_from_world[1, :3, 3], [0.1, -0.02, 0.05])
    np.testing.assert_array_equal(clip.cam_from_world[:, 3], [[0, 0, 0, 1]] * 3)


def test_mannequin_pixel_intrinsics():
    K = mannequin.mannequin_pixel_intrinsics(np.array([0.9, 1.6, 0.5, 0.48]), 1920, 1080)
    # cx = 0.5 is the image centre: pixel (W - 1) / 2 = 959.5 with integer = pixel centre.
    np.testing.assert_allclose(K, [[1728.0, 0, 959.5], [0, 1728.0, 517.9], [0, 0, 1]])
    normalised = np.tile([0.9, 1.6, 0.5, 0.48], (3, 1))
    batch = mannequin.mannequin_pixel_intrinsics(normalised, 1920, 1080)
    assert batch.shape == (3, 3, 3)
    np.testing.assert_allclose(batch[2], K)
    with pytest.raises(InputError):
        mannequin.mannequin_pixel_intrinsics(np.zeros(3), 1920, 1080)
    with pytest.raises(InputError):
        mannequin.mannequin_pixel_intrinsics(np.zeros(4), 0, 1080)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda tokens: tokens[:18], "got 18"),
        (lambda tokens: tokens + ["0"], "got 20"),
        (lambda tokens: tokens[:9] + ["nan"] + tokens[10:], "non-finite"),
        (lambda tokens: tokens[:9] + ["inf"] + tokens[10:], "non-finite"),
        (lambda tokens: tokens[:3] + ["abc"] + tokens[4:], "'abc' is not a number"),
        (lambda tokens: ["1.5"] + tokens[1:], "timestamp"),
        (lambda tokens: tokens[:1] + ["-0.9"] + tokens[2:], "fx and fy"),
        (lambda tokens: tokens[:7] + ["3.0"] + tokens[8:], "orthonormal"),
    ],
)
def test_malformed_mannequin_line_names_file_and_line(tmp_path, mutate, message):
    lines = clip_text().splitlines()
    lines[2] = " ".join(mutate(lines[2].split()))
    path = write(tmp_path, "clip.txt", "\n".join(lines))
    with pytest.raises(FormatError, match=message) as error:
        mannequin.read_mannequin_clip(path)
    assert f"{path}:3:" in str(error.value)


@pytest.mark.parametrize(
    "text", ["", "\n", "https://www.youtube.com/watch?v=x\n\n", clip_text().split("\n", 1)[1]]
)
def test_mannequin_file_without_url_or_frames(tmp_path, text):
    path = write(tmp_path, "clip.txt", text)
    with pytest.raises(FormatError) as error:
        mannequin.read_mannequin_clip(path)
    assert str(path) in str(error.value)


def test_an_ideal_rig_written_by_the_demo_reads_back(tmp_path):
    K = np.array([[200.0, 0.0, 127.5], [0.0, 210.0, 95.5], [0.0, 0.0, 1.0]])
    path = tmp_path / kitti_calibration.CAM_TO_CAM
    path.write_text(kitti_calibration.rectified_rig_calibration_text(K, 0.54, 256, 192))
    stereo = kitti_calibration.read_kitti_stereo(path)
    np.testing.assert_allclose(stereo.K_left, K, rtol=1e-8)
    np.testing.assert_allclose(stereo.K_right, K, rtol=1e-8)
    assert stereo.baseline == pytest.approx(0.54, rel=1e-8)
    np.testing.assert_allclose(stereo.T_right_from_left[:3, 3], [-0.54, 0.0, 0.0], atol=1e-9)
    assert stereo.image_size == (256, 192)


def test_a_rotation_with_overflowing_entries_is_refused_without_a_warning():
    import warnings

    from rmd_tf.devkits.parsing import rotation_problem

    huge = np.array([[1e200, -1e200, 0.0], [1e200, 1e200, 0.0], [0.0, 0.0, 1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert "not orthonormal" in rotation_problem(huge)
    assert rotation_problem(np.eye(3)) is None
