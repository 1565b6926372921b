"""TUM RGB-D reader on a tiny sequence in the distributed format (lists, 8-bit colour, 16-bit depth PNGs)."""

import cv2
import numpy as np
import pytest

from rmd_tf.errors import FormatError, InputError
from rmd_tf.evaluation.benchmarks.tum import (
    Frame,
    Tum,
    associate,
    intrinsics,
    read_frame_list,
)
from rmd_tf.evaluation.metrics import evaluate_image

SEQUENCE = "rgbd_dataset_freiburg3_walking_xyz"
T0 = 1341846313.0
# rgb +0.000 pairs depth +0.005; depth +0.050 is nearest to rgb +0.033 (0.017) and rgb +0.066 (0.016):
# the closer one takes it and +0.033 has no partner left (depth +0.005 is 0.028 away); rgb +0.300 and
# depth +0.200 have no partner within 0.02 s; rgb 1.000 is nearest to depth 0.995 but 1.010 also
# matches rgb 1.025. Listed out of order on purpose: the association sorts by rgb time.
RGB_OFFSETS = ("0.000000", "0.066000", "0.033000", "0.100000", "0.300000", "1.000000", "1.025000")
DEPTH_OFFSETS = ("0.005000", "0.050000", "0.110000", "0.200000", "0.995000", "1.010000")
PAIRS = [("0.000000", "0.005000"), ("0.066000", "0.050000"), ("0.100000", "0.110000"),
         ("1.000000", "0.995000"), ("1.025000", "1.010000")]
H, W = 12, 16


def stamp(offset: str) -> str:
    """The timestamp as TUM writes it, six decimals."""
    return f"{T0 + float(offset):.6f}"


def depth_raw(offset: str) -> np.ndarray:
    """uint16 [12, 16] depth * 5000, zero (unknown) in the first column."""
    raw = np.arange(H * W, dtype=np.uint16).reshape(H, W) * 100 + int(float(offset) * 1000) + 5000
    raw[:, 0] = 0
    return raw


def colour(offset: str) -> np.ndarray:
    """RGB [12, 16, 3]: red 255, green from the timestamp, blue 0."""
    image = np.zeros((H, W, 3), np.uint8)
    image[..., 0] = 255
    image[..., 1] = int(float(offset) * 100) % 256
    return image


def write_list(path, kind, offsets):
    lines = [f"# {kind} maps", f"# file: '{SEQUENCE}.bag'", "# timestamp filename"]
    for i, offset in enumerate(offsets):
        lines.append(f"{stamp(offset)} {kind}/{stamp(offset)}.png")
        if i == 2:
            lines.append("")
    path.write_text("\n".join(lines) + "\n")


def write_sequence(root, name=SEQUENCE):
    folder = root / name
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    write_list(folder / "rgb.txt", "rgb", RGB_OFFSETS)
    write_list(folder / "depth.txt", "depth", DEPTH_OFFSETS)
    for offset in RGB_OFFSETS:
        cv2.imwrite(str(folder / "rgb" / f"{stamp(offset)}.png"), cv2.cvtColor(colour(offset), cv2.COLOR_RGB2BGR))
    for offset in DEPTH_OFFSETS:
        cv2.imwrite(str(folder / "depth" / f"{stamp(offset)}.png"), depth_raw(offset))
    return folder


def test_association_is_greedy_by_time_difference(tmp_path):
    folder = write_sequence(tmp_path)
    pairs = associate(read_frame_list(folder / "rgb.txt"), read_frame_list(folder / "depth.txt"), 0.02)
    assert [(rgb.stamp, depth.stamp) for rgb, depth in pairs] == [(stamp(a), stamp(b)) for a, b in PAIRS]
    assert pairs[0][1].file == f"depth/{stamp('0.005000')}.png"


def test_association_threshold_is_strict_like_associate_py():
    rgb, depth = [Frame("10.0", 10.0, "a.png")], [Frame("10.25", 10.25, "b.png")]
    assert associate(rgb, depth, 0.25) == []
    assert associate(rgb, depth, 0.5) == [(rgb[0], depth[0])]


def test_names_stride_and_protocol(tmp_path):
    write_sequence(tmp_path)
    benchmark = Tum(tmp_path, sequences=(SEQUENCE,))
    assert benchmark.names() == [f"{SEQUENCE}/{stamp(a)}" for a, _ in PAIRS]
    strided = Tum(tmp_path, sequences=(SEQUENCE,), stride=2)
    assert strided.names() == [f"{SEQUENCE}/{stamp(a)}" for a, _ in PAIRS[::2]]
    assert (benchmark.key, benchmark.title) == ("tum", "TUM RGB-D (dynamic objects)")
    p = benchmark.protocol
    assert (p.min_depth, p.max_depth, p.median_scaling) == (1e-3, 10.0, True)
    with pytest.raises(InputError, match="stride"):
        Tum(tmp_path, stride=0)
    with pytest.raises(InputError, match="tuple of folder names"):
        Tum(tmp_path, sequences=SEQUENCE)


def test_sample_units_mask_colour_and_intrinsics(tmp_path):
    write_sequence(tmp_path)
    rgb_offset, depth_offset = PAIRS[1]
    sample = Tum(tmp_path, sequences=(SEQUENCE,)).load(f"{SEQUENCE}/{stamp(rgb_offset)}")
    np.testing.assert_array_equal(sample.image, colour(rgb_offset))
    raw = depth_raw(depth_offset)
    np.testing.assert_array_equal(sample.depth, raw.astype(np.float32) / np.float32(5000))
    assert sample.depth[0, 1] == pytest.approx((100 + 50 + 5000) / 5000)
    np.testing.assert_array_equal(sample.mask, raw > 0)
    assert sample.mask.sum() == H * (W - 1)
    np.testing.assert_array_equal(sample.K, [[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])


def test_intrinsics_per_camera():
    assert intrinsics("rgbd_dataset_freiburg1_xyz")[0, 0] == 517.3
    np.testing.assert_array_equal(intrinsics("rgbd_dataset_freiburg2_desk_with_person"),
                                  [[520.9, 0, 325.1], [0, 521.0, 249.7], [0, 0, 1]])
    assert intrinsics("my_own_sequence") is None


def test_perfect_prediction_scores_zero(tmp_path):
    write_sequence(tmp_path)
    benchmark = Tum(tmp_path, sequences=(SEQUENCE,))
    p = benchmark.protocol
    sample = benchmark.load(benchmark.names()[-1])
    m = evaluate_image(sample.depth * 4.0, sample.depth, sample.mask, median_scaling=True,
                       min_depth=p.min_depth, max_depth=p.max_depth)
    assert m["abs_rel"] == pytest.approx(0, abs=1e-6) and m["delta1"] == 1.0


def test_missing_sequence_folder_is_named(tmp_path):
    write_sequence(tmp_path)
    benchmark = Tum(tmp_path, sequences=(SEQUENCE, "rgbd_dataset_freiburg3_sitting_rpy"))
    with pytest.raises(FormatError, match="rgbd_dataset_freiburg3_sitting_rpy: missing TUM sequence folder"):
        benchmark.names()
    with pytest.raises(InputError):
        benchmark.load(f"rgbd_dataset_freiburg1_xyz/{stamp('0.000000')}")


@pytest.mark.parametrize("line", ["1341846313.5 rgb/a.png extra", "rgb/a.png", "13418x6313.5 rgb/a.png", "nan a.png"])
def test_malformed_list_line_is_named(tmp_path, line):
    folder = write_sequence(tmp_path)
    with open(folder / "rgb.txt", "a") as handle:
        handle.write(line + "\n")
    with pytest.raises(FormatError, match=r"rgb\.txt:12: expected 'timestamp filename'"):
        Tum(tmp_path, sequences=(SEQUENCE,)).names()


def test_repeated_timestamp_and_missing_list_are_named(tmp_path):
    folder = write_sequence(tmp_path)
    with open(folder / "depth.txt", "a") as handle:
        handle.write(f"{stamp('0.005000')} depth/again.png\n")
    with pytest.raises(FormatError, match=r"depth\.txt:11: timestamp .* appears twice"):
        Tum(tmp_path, sequences=(SEQUENCE,)).names()
    (folder / "depth.txt").unlink()
    with pytest.raises(FormatError, match=r"depth\.txt: missing"):
        Tum(tmp_path, sequences=(SEQUENCE,)).names()


def test_corrupt_or_8_bit_depth_png_is_named(tmp_path):
    folder = write_sequence(tmp_path)
    benchmark = Tum(tmp_path, sequences=(SEQUENCE,))
    first, second = benchmark.names()[:2]
    (folder / "depth" / f"{stamp(PAIRS[0][1])}.png").write_bytes(b"\x89PNG\r\n\x1a\n corrupt")
    with pytest.raises(FormatError, match=f"{stamp(PAIRS[0][1])}.png"):
        benchmark.load(first)
    cv2.imwrite(str(folder / "depth" / f"{stamp(PAIRS[1][1])}.png"), np.ones((H, W), np.uint8))
    with pytest.raises(FormatError, match=f"{stamp(PAIRS[1][1])}.png: expected a 16-bit"):
        benchmark.load(second)


def test_depth_of_another_size_is_named(tmp_path):
    folder = write_sequence(tmp_path)
    benchmark = Tum(tmp_path, sequences=(SEQUENCE,))
    cv2.imwrite(str(folder / "depth" / f"{stamp(PAIRS[2][1])}.png"), np.ones((H, W + 1), np.uint16))
    with pytest.raises(FormatError, match=f"{stamp(PAIRS[2][1])}.png: depth"):
        benchmark.load(benchmark.names()[2])
