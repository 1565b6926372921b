"""Make3D reader on tiny files in the distributed formats (JPEG photo, MATLAB v5 laser grid)."""

import cv2
import numpy as np
import pytest
import scipy.io

from rmd_tf.errors import FormatError
from rmd_tf.evaluation.benchmarks.base import resize_to
from rmd_tf.evaluation.benchmarks.make3d import Make3D, central_rows
from rmd_tf.evaluation.metrics import evaluate_image

WIDTH, HEIGHT = 40, 60  # portrait 2:3 like 1704 x 2272; the 2:1 crop is rows 20:40
IDS = ("op1-p-001t000", "op2-p-002t000")


def photo() -> np.ndarray:
    """RGB [60, 40, 3]: red encodes the row (4 per row), green the column, blue constant."""
    rows, cols = np.mgrid[:HEIGHT, :WIDTH]
    return np.stack([4 * rows, 5 * cols, np.full_like(rows, 200)], -1).astype(np.uint8)


def prediction_at_crop(rng) -> np.ndarray:
    """A depth map on the image crop grid [20, 40], all values distinct."""
    return rng.permutation(np.arange(1, WIDTH * WIDTH // 2 + 1)).reshape(WIDTH // 2, WIDTH).astype(np.float32) / 10


def laser_grid(central: np.ndarray) -> np.ndarray:
    """Position3DGrid [55, 305, 4]: `central` in rows 17:38 of channel 3, decoys elsewhere."""
    grid = np.full((55, 305, 4), -7.0)
    grid[:, :, 3] = 500.0  # outside the central band: must be cropped away
    grid[17:38, :, 3] = central
    return grid


def write_make3d(root, rng, image_dir="Test134", depth_dir="Gridlaserdata"):
    """Two image/depth pairs; the ground truth is the nearest resize of a known prediction."""
    (root / image_dir).mkdir(parents=True)
    (root / depth_dir).mkdir(parents=True)
    predictions = {}
    for name in IDS:
        cv2.imwrite(str(root / image_dir / f"img-{name}.jpg"), cv2.cvtColor(photo(), cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 100])
        predictions[name] = prediction_at_crop(rng)
        central = resize_to(predictions[name], (21, 305), "nearest").astype(np.float64)
        central[0, :5] = 0.0  # unknown laser returns
        central[1, :3] = 80.0  # beyond 70 m: masked by the protocol's range, not by the reader
        scipy.io.savemat(root / depth_dir / f"depth_sph_corr-{name}.mat", {"Position3DGrid": laser_grid(central)})
    return predictions


def test_central_rows_match_the_protocol_at_full_size():
    assert central_rows(2272, 1704 // 2) == slice(710, 1562)
    assert central_rows(55, 21) == slice(17, 38)
    assert central_rows(HEIGHT, WIDTH // 2) == slice(20, 40)
    assert central_rows(5, 2) == slice(1, 3)  # an odd margin: the extra row goes below


def test_names_and_protocol(tmp_path, rng):
    write_make3d(tmp_path, rng)
    benchmark = Make3D(tmp_path)
    assert benchmark.names() == sorted(IDS)
    assert (benchmark.key, benchmark.title) == ("make3d", "Make3D")
    p = benchmark.protocol
    assert (p.min_depth, p.max_depth, p.median_scaling, p.resize) == (1e-3, 70.0, True, "nearest")


def test_crops_units_and_mask(tmp_path, rng):
    predictions = write_make3d(tmp_path, rng)
    sample = Make3D(tmp_path).load(IDS[0])
    decoded = cv2.cvtColor(cv2.imread(str(tmp_path / "Test134" / f"img-{IDS[0]}.jpg")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(sample.image, decoded[20:40])
    # Red encodes the source row (JPEG at quality 100 is within a few levels): rows 20..39, RGB order.
    np.testing.assert_allclose(sample.image[:, :, 0].mean(1), 4 * np.arange(20, 40), atol=3)
    assert abs(float(sample.image[:, :, 2].mean()) - 200) < 3
    assert sample.depth.shape == (21, 305) and sample.depth.dtype == np.float32
    expected = resize_to(predictions[IDS[0]], (21, 305), "nearest")
    np.testing.assert_array_equal(sample.depth[2:], expected[2:])
    assert sample.depth[0, :5].tolist() == [0.0] * 5 and sample.depth[1, :3].tolist() == [80.0] * 3
    np.testing.assert_array_equal(sample.mask, sample.depth > 0)
    assert sample.mask.sum() == 21 * 305 - 5
    assert sample.K is None


def test_perfect_prediction_scores_zero_after_nearest_resize(tmp_path, rng):
    predictions = write_make3d(tmp_path, rng)
    benchmark = Make3D(tmp_path)
    p = benchmark.protocol
    sample = benchmark.load(IDS[1])
    prediction = predictions[IDS[1]] * 3.5  # unknown scale: median scaling recovers it
    assert prediction.shape == sample.image.shape[:2]
    resized = resize_to(prediction, sample.depth.shape, p.resize)
    assert set(np.unique(resized)) <= set(np.unique(prediction))  # nearest: no blended values
    m = evaluate_image(resized, sample.depth, sample.mask, median_scaling=True, min_depth=p.min_depth,
                       max_depth=p.max_depth)
    assert m["abs_rel"] == pytest.approx(0, abs=1e-6) and m["delta1"] == 1.0
    bilinear = evaluate_image(resize_to(prediction, sample.depth.shape, "bilinear"), sample.depth, sample.mask,
                              min_depth=p.min_depth, max_depth=p.max_depth)
    assert bilinear["abs_rel"] > 0.01  # the test would notice a protocol that interpolates


def test_folders_one_level_deeper(tmp_path, rng):
    write_make3d(tmp_path, rng, image_dir="Test134/Test134", depth_dir="Test134Depth/Gridlaserdata")
    benchmark = Make3D(tmp_path)
    assert benchmark.names() == sorted(IDS)
    assert benchmark.load(IDS[0]).depth.shape == (21, 305)


def test_missing_image_folder_is_named(tmp_path):
    with pytest.raises(FormatError, match="Test134"):
        Make3D(tmp_path).names()


def test_missing_depth_partner_fails_at_load(tmp_path, rng):
    write_make3d(tmp_path, rng)
    (tmp_path / "Gridlaserdata" / f"depth_sph_corr-{IDS[0]}.mat").unlink()
    benchmark = Make3D(tmp_path)
    assert benchmark.names() == sorted(IDS)
    with pytest.raises(FormatError, match=f"depth_sph_corr-{IDS[0]}.mat: missing"):
        benchmark.load(IDS[0])
    assert benchmark.load(IDS[1]).depth.shape == (21, 305)


@pytest.mark.parametrize("content", [b"", b"not a MATLAB file" * 20])
def test_unreadable_mat_is_named(tmp_path, rng, content):
    write_make3d(tmp_path, rng)
    (tmp_path / "Gridlaserdata" / f"depth_sph_corr-{IDS[0]}.mat").write_bytes(content)
    with pytest.raises(FormatError, match=f"depth_sph_corr-{IDS[0]}.mat"):
        Make3D(tmp_path).load(IDS[0])


def test_mat_without_the_grid_or_of_the_wrong_shape_is_named(tmp_path, rng):
    write_make3d(tmp_path, rng)
    path = tmp_path / "Gridlaserdata" / f"depth_sph_corr-{IDS[0]}.mat"
    scipy.io.savemat(path, {"Depth": np.ones((55, 305))})
    with pytest.raises(FormatError, match=f"{path.name}: no variable 'Position3DGrid'"):
        Make3D(tmp_path).load(IDS[0])
    scipy.io.savemat(path, {"Position3DGrid": np.ones((55, 305, 3))})
    with pytest.raises(FormatError, match=f"{path.name}: Position3DGrid must be"):
        Make3D(tmp_path).load(IDS[0])


def test_corrupt_jpeg_is_named(tmp_path, rng):
    write_make3d(tmp_path, rng)
    (tmp_path / "Test134" / f"img-{IDS[1]}.jpg").write_bytes(b"\xff\xd8 truncated")
    with pytest.raises(FormatError, match=f"img-{IDS[1]}.jpg"):
        Make3D(tmp_path).load(IDS[1])
