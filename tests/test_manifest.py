"""Tests for rmd_tf/data/manifest.py: format, reader, atomic writer, validator and CLI."""

import dataclasses
import json
import math
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from absl import flags

from rmd_tf.data import manifest as mf
from rmd_tf.errors import FormatError, InputError

HEIGHT, WIDTH = 8, 16
K = np.array([[20.0, 0.0, 7.5], [0.0, 20.0, 3.5], [0.0, 0.0, 1.0]])


def pose(degrees: float, translation) -> np.ndarray:
    a = math.radians(degrees)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    T[:3, 3] = translation
    return T


def write_image(path, width: int = WIDTH, height: int = HEIGHT):
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.random.default_rng(0).integers(0, 255, (height, width, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), image)


def record(index: int, **changes) -> mf.PairRecord:
    values = dict(
        scene=f"scene{index}", image1=f"images/s{index}/a.png", image2=f"images/s{index}/b.jpg",
        K1=K, K2=K.copy(), T_2_from_1=pose(3.0, [0.1, 0.0, 0.02]), median_depth1=2.5,
        median_depth2=2.6, height=HEIGHT, width=WIDTH, dataset="synthetic",
        num_points1=40, num_points2=None,
    )
    values.update(changes)
    return mf.PairRecord(**values)


def good_manifest(root, count: int = 2) -> mf.Manifest:
    """A valid manifest of `count` pairs whose images exist under `root`."""
    pairs = [record(i) for i in range(count)]
    for pair in pairs:
        write_image(root / pair.image1)
        write_image(root / pair.image2)
    return mf.Manifest("demo", pairs)


def written(root, manifest: mf.Manifest):
    path = root / "manifest.json"
    mf.write_manifest(path, manifest)
    return path


# ------------------------------------------------------- round trip, writing
def test_round_trip(tmp_path):
    manifest = good_manifest(tmp_path)
    manifest.pairs[1].num_points2 = 17
    path = written(tmp_path, manifest)
    back = mf.read_manifest(path)
    assert back == manifest
    assert back.path == path and back.root == tmp_path
    assert back.pairs[0].K1.dtype == np.float64 and back.pairs[0].T_2_from_1.shape == (4, 4)
    assert back.pairs[0].num_points2 is None and back.pairs[1].num_points2 == 17
    assert back != mf.Manifest("demo", [manifest.pairs[0], record(1, median_depth2=2.7)])


def test_written_file_is_standard_json_one_record_per_line(tmp_path):
    path = written(tmp_path, good_manifest(tmp_path, 3))
    text = path.read_text(encoding="utf-8")
    data = json.loads(text, parse_constant=lambda name: pytest.fail(f"non-standard {name}"))
    assert (data["format"], data["version"], data["dataset"]) == ("rmd_tf.manifest", 1, "demo")
    assert sorted(data["pairs"][0]) == sorted([
        "scene", "image1", "image2", "K1", "K2", "T_2_from_1", "median_depth1", "median_depth2",
        "height", "width", "dataset", "num_points1",
    ])
    assert len(text.splitlines()) == 3 + 2


def test_write_is_atomic_and_leaves_no_temporary_files(tmp_path, monkeypatch):
    manifest = good_manifest(tmp_path)
    path = written(tmp_path, manifest)
    mf.write_manifest(path, manifest)  # overwriting works too
    assert [p.name for p in tmp_path.iterdir() if p.is_file()] == ["manifest.json"]
    before = path.read_bytes()

    def interrupted(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        mf.write_manifest(path, mf.Manifest("other", manifest.pairs[:1]))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir() if p.is_file()] == ["manifest.json"]


@pytest.mark.parametrize(
    "field, value", [("K1", K * np.nan), ("median_depth1", math.inf), ("K2", np.eye(4))]
)
def test_write_refuses_what_json_cannot_hold(tmp_path, field, value):
    manifest = mf.Manifest("demo", [record(0), record(1, **{field: value})])
    with pytest.raises(InputError, match=r"pairs\[1\]"):
        mf.write_manifest(tmp_path / "m.json", manifest)
    assert list(tmp_path.iterdir()) == []


# -------------------------------------------------------------- read errors
def raw(**overrides) -> dict:
    """A one-pair manifest as plain JSON data, written out field by field."""
    pair = {
        "scene": "scene0", "image1": "a.png", "image2": "b.png",
        "K1": K.tolist(), "K2": K.tolist(), "T_2_from_1": np.eye(4).tolist(),
        "median_depth1": 2.5, "median_depth2": 2, "height": HEIGHT, "width": WIDTH,
        "dataset": "kitti", "num_points2": 0,
    }
    data = {"format": "rmd_tf.manifest", "version": 1, "dataset": "demo", "pairs": [pair]}
    data.update(overrides)
    return data


def test_hand_written_json_reads(tmp_path):
    path = tmp_path / "m.json"
    path.write_text(json.dumps(raw()), encoding="utf-8")
    pair = mf.read_manifest(path).pairs[0]
    assert pair.median_depth2 == 2.0 and isinstance(pair.median_depth2, float)
    assert pair.num_points1 is None and pair.num_points2 == 0
    np.testing.assert_array_equal(pair.K1, K)


def read_error(tmp_path, data) -> str:
    path = tmp_path / "bad.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data), encoding="utf-8")
    with pytest.raises(FormatError) as error:
        mf.read_manifest(path)
    assert str(path) in str(error.value)
    return str(error.value)


def test_read_errors_name_the_problem(tmp_path):
    assert ":2:" in read_error(tmp_path, '{"format": "rmd_tf.manifest",\n "version": 1,,}')
    assert "'format'" in read_error(tmp_path, raw(format="something.else"))
    message = read_error(tmp_path, raw(version=2))
    assert "version 2" in message and "supported: 1" in message
    assert "version 1.0" in read_error(tmp_path, raw(version=1.0))
    assert "object" in read_error(tmp_path, "[1, 2]")
    assert "unknown field(s) extra" in read_error(tmp_path, raw(extra=1))
    assert "field 'pairs'" in read_error(tmp_path, raw(pairs={}))


@pytest.mark.parametrize(
    "field, value, expected",
    [
        ("K1", None, "missing field(s) K1"),
        ("height", "8", "field 'height': expected an integer, got a string"),
        ("height", 8.0, "field 'height': expected an integer"),
        ("median_depth1", True, "field 'median_depth1': expected a number, got a boolean"),
        ("K2", [[1, 0, 0], [0, 1, 0]], "field 'K2': expected a 3x3 array"),
        ("T_2_from_1", [[1, 0, 0, "0"]] * 4, "field 'T_2_from_1': expected a 4x4 array"),
        ("image1", 3, "field 'image1': expected a string"),
        ("num_point1", 3, "unknown field(s) num_point1"),
    ],
)
def test_read_errors_name_record_and_field(tmp_path, field, value, expected):
    data = raw()
    data["pairs"].append(dict(data["pairs"][0]))
    if value is None:
        del data["pairs"][1][field]
    else:
        data["pairs"][1][field] = value
    message = read_error(tmp_path, data)
    assert "pairs[1] (scene 'scene0')" in message and expected in message


def test_read_rejects_non_utf8(tmp_path):
    path = tmp_path / "bad.json"
    path.write_bytes(b'{"dataset": "\xff"}')
    with pytest.raises(FormatError, match="UTF-8"):
        mf.read_manifest(path)


def test_read_accepts_nan_so_the_validator_can_name_it(tmp_path):
    data = raw()
    data["pairs"][0]["median_depth1"] = math.nan
    path = tmp_path / "m.json"
    path.write_text(json.dumps(data))
    problems = mf.validate_manifest(mf.read_manifest(path), check_images=False)
    assert [(p.index, p.field) for p in problems] == [(0, "median_depth1")]


# ---------------------------------------------------------------- validator
def break_file(root, name: str, kind: str) -> None:
    path = root / name
    if kind == "missing":
        path.unlink()
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("not an image at all\n")
    elif kind == "truncated":
        path.write_bytes(path.read_bytes()[:60])


def rewrite(name: str, pixels: np.ndarray):
    """Replaces the record's image `name` (keeping its path and size) with `pixels`."""

    def apply(r, root):
        path = root / getattr(r, name)
        assert cv2.imwrite(str(path), pixels), path

    return apply


GRAY = np.full((HEIGHT, WIDTH), 128, np.uint8)
SIXTEEN_BIT = np.full((HEIGHT, WIDTH, 3), 40000, np.uint16)
RGBA = np.full((HEIGHT, WIDTH, 4), 200, np.uint8)


def set_value(name: str, value):
    return lambda r, root: setattr(r, name, value)


def set_entry(name: str, index, value):
    return lambda r, root: getattr(r, name).__setitem__(index, value)


def flip_first_row(r, root):
    r.T_2_from_1[0, :3] *= -1.0


# (description, how to break a record in place, field the problem names, words in its message)
BAD_RECORDS = [
    ("missing image", lambda r, root: break_file(root, r.image1, "missing"), "image1", "not exist"),
    ("zero-byte image", lambda r, root: break_file(root, r.image2, "empty"), "image2", "0 bytes"),
    ("text as .png", lambda r, root: break_file(root, r.image1, "text"), "image1", "decoded"),
    ("text as .jpg", lambda r, root: break_file(root, r.image2, "text"), "image2", "decoded"),
    ("absolute", lambda r, root: setattr(r, "image1", str(root / r.image1)), "image1", "absolute"),
    ("escapes root", set_value("image2", "images/../../b.jpg"), "image2", "escapes"),
    ("backslash", set_value("image2", "images\\s0\\b.jpg"), "image2", "separator"),
    ("NaN in K", set_entry("K1", (0, 2), np.nan), "K1", "non-finite"),
    ("K not upper triangular", set_entry("K2", (1, 0), 0.5), "K2", "form"),
    ("fx <= 0", set_entry("K2", (0, 0), -20.0), "K2", "fx and fy"),
    ("K of a larger image", set_entry("K1", (0, 2), 31.5), "K1", "principal point"),
    ("NaN in pose", set_entry("T_2_from_1", (1, 3), np.nan), "T_2_from_1", "non-finite"),
    ("pose last row", set_entry("T_2_from_1", (3, 0), 0.1), "T_2_from_1", "last row"),
    ("scaled rotation", set_entry("T_2_from_1", (0, 0), 1.1), "T_2_from_1", "orthonormal"),
    ("reflection", flip_first_row, "T_2_from_1", "reflection"),
    ("mu zero", set_value("median_depth1", 0.0), "median_depth1", "> 0"),
    ("mu negative", set_value("median_depth2", -1.0), "median_depth2", "> 0"),
    ("mu NaN", set_value("median_depth2", math.nan), "median_depth2", "finite"),
    ("height zero", set_value("height", 0), "height", "positive integer"),
    ("width float", set_value("width", 16.0), "width", "positive integer"),
    ("size mismatch", set_value("width", WIDTH + 1), "image1", "on disk"),
    ("jpeg size", lambda r, root: write_image(root / r.image2, WIDTH, 16), "image2", "16x16"),
    ("negative point count", set_value("num_points1", -3), "num_points1", "non-negative"),
    ("grayscale PNG", rewrite("image1", GRAY), "image1", "grayscale"),
    ("grayscale JPEG", rewrite("image2", GRAY), "image2", "grayscale"),
    ("16-bit PNG", rewrite("image1", SIXTEEN_BIT), "image1", "16-bit"),
    ("RGBA PNG", rewrite("image1", RGBA), "image1", "RGBA"),
]


def test_good_manifest_has_no_problems(tmp_path):
    path = written(tmp_path, good_manifest(tmp_path, 3))
    assert mf.validate_manifest(mf.read_manifest(path)) == []
    mf.require_valid(mf.read_manifest(path))


@pytest.mark.parametrize("name, breaks, field, words", BAD_RECORDS, ids=[b[0] for b in BAD_RECORDS])
def test_validator_finds_each_kind_of_bad_record(tmp_path, name, breaks, field, words):
    manifest = good_manifest(tmp_path)
    breaks(manifest.pairs[0], tmp_path)
    problems = mf.validate_manifest(manifest, root=tmp_path)
    assert problems, name
    assert all(p.index == 0 and p.scene == "scene0" for p in problems), problems
    assert any(p.field == field and words in p.message for p in problems), problems


def test_validator_reports_every_bad_record_in_one_call(tmp_path):
    manifest = good_manifest(tmp_path, len(BAD_RECORDS) + 1)
    for pair, (_, breaks, _, _) in zip(manifest.pairs, BAD_RECORDS):
        breaks(pair, tmp_path)
    problems = mf.validate_manifest(manifest, root=tmp_path)
    assert len(problems) >= len(BAD_RECORDS)
    assert {p.index for p in problems} == set(range(len(BAD_RECORDS)))  # the last record is good
    for index, (_, _, field, _) in enumerate(BAD_RECORDS):
        assert any(p.index == index and p.field == field for p in problems), BAD_RECORDS[index][0]
    assert str(problems[0]).startswith("pairs[0] (scene 'scene0') image1:")


def test_require_valid_lists_all_problems(tmp_path):
    manifest = good_manifest(tmp_path, 3)
    manifest.pairs[0].median_depth1 = -1.0
    manifest.pairs[2].K1[0, 0] = np.nan
    with pytest.raises(mf.ManifestError) as error:
        mf.require_valid(manifest, root=tmp_path)
    assert isinstance(error.value, FormatError) and len(error.value.problems) == 2
    assert "2 problem(s)" in str(error.value)
    assert "pairs[0] (scene 'scene0') median_depth1" in str(error.value)
    assert "pairs[2] (scene 'scene2') K1" in str(error.value)


def test_empty_manifest_is_a_problem():
    problems = mf.validate_manifest(mf.Manifest("demo", []), check_images=False)
    assert [(p.index, p.field) for p in problems] == [(None, "pairs")]


def test_image_checks_need_a_root(tmp_path):
    manifest = good_manifest(tmp_path)
    with pytest.raises(InputError, match="root"):
        mf.validate_manifest(manifest)
    break_file(tmp_path, manifest.pairs[0].image1, "missing")
    assert mf.validate_manifest(manifest, check_images=False) == []


@pytest.mark.parametrize("decode", [False, True], ids=["header", "decoded"])
def test_pixel_formats_are_found_from_the_header_and_by_decoding(tmp_path, decode):
    manifest = good_manifest(tmp_path, 4)
    for index, pixels in enumerate([GRAY, SIXTEEN_BIT, RGBA]):
        rewrite("image1", pixels)(manifest.pairs[index], tmp_path)
    problems = mf.validate_manifest(manifest, root=tmp_path, decode=decode)
    assert [(p.index, p.field) for p in problems] == [(0, "image1"), (1, "image1"), (2, "image1")]
    assert ["grayscale" in problems[0].message, "16-bit" in problems[1].message, "RGBA" in problems[2].message] == [
        True, True, True
    ]


def test_a_palette_png_is_colour_and_accepted(tmp_path):
    from PIL import Image  # scikit-image's dependency; OpenCV writes no palette PNGs

    manifest = good_manifest(tmp_path, 1)
    pixels = np.random.default_rng(1).integers(0, 255, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    Image.fromarray(pixels).quantize(16).save(tmp_path / manifest.pairs[0].image1)
    assert (tmp_path / manifest.pairs[0].image1).read_bytes()[25] == 3  # IHDR colour type: palette
    assert mf.validate_manifest(manifest, root=tmp_path) == []


def test_images_smaller_than_the_training_size_are_named(tmp_path):
    manifest = good_manifest(tmp_path, 2)
    assert mf.validate_manifest(manifest, root=tmp_path, min_size=(HEIGHT, WIDTH)) == []
    problems = mf.validate_manifest(manifest, root=tmp_path, min_size=(HEIGHT, WIDTH + 16))
    assert [(p.index, p.field) for p in problems] == [(0, "height"), (1, "height")]
    assert "smaller than the training size 32x8" in problems[0].message


def test_decode_catches_a_truncated_png(tmp_path):
    manifest = good_manifest(tmp_path)
    break_file(tmp_path, manifest.pairs[1].image1, "truncated")
    assert mf.validate_manifest(manifest, root=tmp_path) == []  # the header is intact
    problems = mf.validate_manifest(manifest, root=tmp_path, decode=True)
    assert [(p.index, p.field) for p in problems] == [(1, "image1")]


def test_shared_images_are_reported_for_every_record(tmp_path):
    manifest = good_manifest(tmp_path, 1)
    manifest.pairs.append(dataclasses.replace(manifest.pairs[0], scene="again"))
    break_file(tmp_path, manifest.pairs[0].image1, "empty")
    problems = mf.validate_manifest(manifest, root=tmp_path)
    assert [(p.index, p.field) for p in problems] == [(0, "image1"), (1, "image1")]


# ---------------------------------------------------------------------- CLI
def bad_manifest_file(root):
    manifest = good_manifest(root, 3)
    path = written(root, manifest)
    break_file(root, manifest.pairs[1].image2, "missing")
    return path


def test_check_file(tmp_path, capsys):
    good = written(tmp_path / "good", good_manifest(tmp_path / "good"))
    assert mf.check_file(good) == 0
    assert "0 problem(s)" in capsys.readouterr().out
    assert mf.check_file(bad_manifest_file(tmp_path / "bad")) == 1
    out = capsys.readouterr().out
    assert "pairs[1] (scene 'scene1') image2: file does not exist" in out and "1 problem(s)" in out
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    assert mf.check_file(broken) == 1
    assert "invalid JSON" in capsys.readouterr().out


def test_main_in_process(tmp_path, capsys):
    good = written(tmp_path / "good", good_manifest(tmp_path / "good"))
    bad = bad_manifest_file(tmp_path / "bad")
    for path, status in ((good, 0), (bad, 1)):
        flag_values = flags.FlagValues()
        mf.define_flags(flag_values)
        argv = flag_values(["manifest", f"--manifest={path}"])
        assert mf.main(argv, flag_values) == status
    assert "pairs[1] (scene 'scene1') image2" in capsys.readouterr().out
    flag_values = flags.FlagValues()
    mf.define_flags(flag_values)
    with pytest.raises(flags.IllegalFlagValueError):
        flag_values(["manifest"])  # --manifest is required


def test_cli_exits_1_on_a_bad_manifest(tmp_path):
    bad = bad_manifest_file(tmp_path)
    result = subprocess.run(
        [sys.executable, "-m", "rmd_tf.data.manifest", f"--manifest={bad}"],
        capture_output=True, text=True, timeout=120,
        env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"},
    )
    assert result.returncode == 1, result.stdout + result.stderr
    assert "pairs[1] (scene 'scene1') image2" in result.stdout
