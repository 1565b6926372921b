"""NYUv2 reader on a 3-image labeled file in the real layout (HDF5 as h5py sees MATLAB v7.3) and splits.mat."""

import contextlib
import functools
import gc
import shutil
import sys

import h5py
import numpy as np
import pytest
import scipy.io

from rmd_tf.errors import FormatError, InputError
from rmd_tf.evaluation.benchmarks.nyu import NyuV2
from rmd_tf.evaluation.metrics import evaluate_image

H, W, N = 480, 640, 3


@functools.cache
def image_and_depth(i: int) -> tuple[np.ndarray, np.ndarray]:
    """RGB [480, 640, 3] and depth [480, 640] whose transposes or channel swaps are all different."""
    rows, cols = np.mgrid[:H, :W]
    image = np.stack([rows % 256, cols % 256, np.full_like(rows, 10 * i)], -1).astype(np.uint8)
    depth = (1 + i + rows / 100 + cols / 1000).astype(np.float32)
    depth[100, 50:60] = 0  # unknown depth inside the Eigen crop
    depth[10, 10] = 0  # and outside it
    return image, depth


def write_labeled(path, images=None, depths=None):
    """The labeled file as h5py sees MATLAB's column-major arrays: [N, 3, W, H] and [N, W, H]."""
    pairs = [image_and_depth(i) for i in range(N)]
    with h5py.File(path, "w") as f:
        if images is not False:
            f["images"] = np.stack([im.transpose(2, 1, 0) for im, _ in pairs]) if images is None else images
        if depths is not False:
            f["depths"] = np.stack([d.T for _, d in pairs]) if depths is None else depths


@pytest.fixture(scope="module")
def labeled_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("nyu") / "nyu_depth_v2_labeled.mat"
    write_labeled(path)
    return path


def write_nyu(root, labeled_file, test_indices=(3, 1)):
    shutil.copyfile(labeled_file, root / "nyu_depth_v2_labeled.mat")
    ndxs = np.array(test_indices, dtype=np.float64).reshape(-1, 1)  # MATLAB doubles, 1-based
    scipy.io.savemat(root / "splits.mat", {"testNdxs": ndxs, "trainNdxs": np.array([[2.0]])})


def test_names_follow_test_indices_in_file_order(tmp_path, labeled_file):
    write_nyu(tmp_path, labeled_file)
    benchmark = NyuV2(tmp_path)
    assert benchmark.names() == ["nyu_0003", "nyu_0001"]
    assert (benchmark.key, benchmark.title) == ("nyu", "NYUDv2")
    p = benchmark.protocol
    assert (p.min_depth, p.max_depth, p.median_scaling) == (1e-3, 10.0, True)


def test_orientation_units_crop_and_intrinsics(tmp_path, labeled_file):
    write_nyu(tmp_path, labeled_file)
    with contextlib.closing(NyuV2(tmp_path)) as benchmark:
        sample = benchmark.load("nyu_0003")
    image, depth = image_and_depth(2)
    np.testing.assert_array_equal(sample.image, image)
    np.testing.assert_array_equal(sample.depth, depth)
    assert sample.depth.dtype == np.float32
    expected_mask = np.zeros((H, W), bool)
    expected_mask[44:471, 40:601] = True
    expected_mask[100, 50:60] = False
    np.testing.assert_array_equal(sample.mask, expected_mask)
    assert sample.mask.sum() == 427 * 561 - 10
    np.testing.assert_array_equal(sample.K, [[518.8579, 0, 325.5824], [0, 519.4696, 253.7362], [0, 0, 1]])


def test_perfect_prediction_scores_zero(tmp_path, labeled_file):
    write_nyu(tmp_path, labeled_file)
    benchmark = NyuV2(tmp_path)
    p = benchmark.protocol
    sample = benchmark.load("nyu_0001")
    m = evaluate_image(sample.depth * 0.2, sample.depth, sample.mask, median_scaling=True,
                       min_depth=p.min_depth, max_depth=p.max_depth)
    assert m["abs_rel"] == pytest.approx(0, abs=1e-6) and m["delta1"] == 1.0
    benchmark.close()


def test_close_reopens_and_garbage_collection_is_silent(tmp_path, labeled_file, monkeypatch):
    write_nyu(tmp_path, labeled_file)
    benchmark = NyuV2(tmp_path)
    first = benchmark.load("nyu_0001")
    benchmark.close()
    benchmark.close()
    np.testing.assert_array_equal(benchmark.load("nyu_0001").image, first.image)
    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    del benchmark
    gc.collect()
    assert unraisable == []


def test_index_out_of_range_names_the_file(tmp_path, labeled_file):
    write_nyu(tmp_path, labeled_file, test_indices=(1, 4))
    benchmark = NyuV2(tmp_path)
    assert benchmark.names() == ["nyu_0001", "nyu_0004"]
    with pytest.raises(FormatError, match="nyu_depth_v2_labeled.mat: index 4 out of range"):
        benchmark.load("nyu_0004")
    with pytest.raises(InputError, match="nyu_NNNN"):
        benchmark.load("0004")


@pytest.mark.parametrize("content", [b"", b"MATLAB 5.0 MAT-file, but not HDF5" * 20])
def test_unreadable_labeled_file_is_named(tmp_path, labeled_file, content):
    write_nyu(tmp_path, labeled_file)
    (tmp_path / "nyu_depth_v2_labeled.mat").write_bytes(content)
    with pytest.raises(FormatError, match="nyu_depth_v2_labeled.mat"):
        NyuV2(tmp_path).load("nyu_0001")


def test_missing_files_are_named(tmp_path):
    with pytest.raises(FormatError, match="splits.mat: missing"):
        NyuV2(tmp_path).names()
    with pytest.raises(FormatError, match="nyu_depth_v2_labeled.mat: missing"):
        NyuV2(tmp_path).load("nyu_0001")


@pytest.mark.parametrize(
    "images, depths, message",
    [
        (False, None, "no dataset 'images'"),
        (None, False, "no dataset 'depths'"),
        (np.zeros((N, 3, H, W), np.uint8), None, "images must be uint8"),  # not transposed
        (None, np.zeros((N, H, W), np.float32), "depths must be float"),
        (None, np.zeros((N, W, H), np.uint16), "depths must be float"),
        (None, np.zeros((N - 1, W, H), np.float32), "depths must be float"),
    ],
)
def test_malformed_labeled_file_is_named(tmp_path, labeled_file, images, depths, message):
    write_nyu(tmp_path, labeled_file)
    write_labeled(tmp_path / "nyu_depth_v2_labeled.mat", images, depths)
    with pytest.raises(FormatError, match=f"nyu_depth_v2_labeled.mat: {message}"):
        NyuV2(tmp_path).load("nyu_0001")


def test_malformed_splits_are_named(tmp_path, labeled_file):
    write_nyu(tmp_path, labeled_file)
    (tmp_path / "splits.mat").write_bytes(b"")
    with pytest.raises(FormatError, match="splits.mat: empty"):
        NyuV2(tmp_path).names()
    scipy.io.savemat(tmp_path / "splits.mat", {"trainNdxs": np.array([[1.0]])})
    with pytest.raises(FormatError, match="splits.mat: no variable 'testNdxs'"):
        NyuV2(tmp_path).names()
    scipy.io.savemat(tmp_path / "splits.mat", {"testNdxs": np.array([[0.0], [1.5]])})
    with pytest.raises(FormatError, match="splits.mat: testNdxs must be"):
        NyuV2(tmp_path).names()
