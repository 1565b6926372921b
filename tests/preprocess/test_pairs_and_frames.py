"""Pair selection criterion, μ from sparse depths, and frame extraction from videos and folders."""

import cv2
import numpy as np
import pytest

from preprocess import frames
from preprocess.median_depth import median_depth
from preprocess.pairs import PairCriteria, PairView, covisibility, rotation_angle_deg, select_pairs
from rmd_tf.errors import FormatError
from rmd_tf.geometry import pose_matrix


def camera_at(x, yaw_deg=0.0):
    angle = np.radians(yaw_deg)
    rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    centre = np.array([x, 0.0, 0.0])
    return pose_matrix(rotation, -rotation @ centre)


def test_pairs_respect_baseline_rotation_and_covisibility():
    # Cameras 0.1 m apart along x, μ = 2 m: neighbours have baseline ratio 0.05.
    views = [PairView(camera_at(0.1 * i), 2.0, np.arange(100) + 10 * i) for i in range(5)]
    pairs = select_pairs(views, PairCriteria(target_baseline_ratio=0.1))
    assert pairs == [(0, 2), (1, 3), (2, 4)]  # ratio 0.1 is 0.2 m: two cameras apart
    # Too close (ratio 0.005) or too far (ratio 1.0): no pair.
    assert select_pairs([PairView(camera_at(0), 2.0), PairView(camera_at(0.01), 2.0)]) == []
    assert select_pairs([PairView(camera_at(0), 2.0), PairView(camera_at(2.0), 2.0)]) == []
    # Good baseline, but rotated 30 degrees: no pair.
    assert select_pairs([PairView(camera_at(0), 2.0), PairView(camera_at(0.2, 30.0), 2.0)]) == []
    # Good baseline, but only 10% shared points: no pair.
    lonely = [PairView(camera_at(0), 2.0, np.arange(100)), PairView(camera_at(0.2), 2.0, np.arange(90, 190))]
    assert select_pairs(lonely) == []


def test_pair_helpers():
    assert rotation_angle_deg(camera_at(0, 12.0), camera_at(0)) == pytest.approx(12.0)
    assert covisibility(np.arange(10), np.arange(5, 20)) == pytest.approx(0.5)
    assert covisibility(None, np.arange(3)) is None


def test_median_depth_needs_enough_good_points():
    depths = np.concatenate([np.full(30, 5.0), [-1.0, np.nan, np.inf]])
    errors = np.concatenate([np.full(30, 0.5), [0.1, 0.1, 0.1]])
    assert median_depth(depths, errors).value == 5.0
    assert median_depth(depths, errors).num_points == 30
    few = median_depth(depths[:10], errors[:10])
    assert few.value is None and "only 10" in few.reason
    noisy = median_depth(depths, np.full(33, 5.0))
    assert noisy.value is None  # every point is an outlier


def test_frames_from_a_video_and_a_folder(tmp_path, rng):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert writer.isOpened()
    for _ in range(20):
        writer.write(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    writer.release()
    names, scale = frames.copy_frames(video, tmp_path / "out" / "video_frames", max_size=32, fps=5.0)
    assert names == [f"{i:06d}.png" for i in range(0, 20, 2)]
    assert scale == 0.5
    assert cv2.imread(str(tmp_path / "out" / "video_frames" / names[0])).shape == (24, 32, 3)

    folder = tmp_path / "scene"
    folder.mkdir()
    for name in ("b.jpg", "a.png"):
        cv2.imwrite(str(folder / name), np.zeros((10, 20, 3), np.uint8))
    names, scale = frames.copy_frames(folder, tmp_path / "out" / "copied", max_size=0, fps=5.0)
    assert names == ["a.png", "b.jpg"] and scale == 1.0  # unscaled files keep their names
    assert frames.find_scenes(tmp_path) == {"scene": folder, "clip": video}


def test_unreadable_video_and_missing_folder_are_named(tmp_path):
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"not a video")
    with pytest.raises(FormatError, match="broken.mp4"):
        frames.copy_frames(broken, tmp_path / "out", max_size=0, fps=5.0)
    with pytest.raises(FormatError, match="does not exist"):
        frames.find_scenes(tmp_path / "missing")
