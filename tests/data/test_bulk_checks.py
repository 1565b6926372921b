"""The fast paths of reading and validating a manifest (rmd_tf/data/json_fields.py, value_checks.py,
pair_checks.py) find exactly what the record-by-record checks find.

Each test runs the same manifest twice: as the code runs, and with every fast path switched off (the
bulk checks pass no record, every path and join takes the slow way), and asserts the same problems
in the same order with the same messages. A bulk check that skipped a rule would let a broken record
through and fail them.
"""

import json
from pathlib import Path

import numpy as np
import pytest
from manifest_helpers import HEIGHT, WIDTH, K, break_file, good_manifest, pose, record, written

from rmd_tf.data import json_fields
from rmd_tf.data import manifest as mf
from rmd_tf.data import manifest_validation as mv
from rmd_tf.data import pair_checks, value_checks
from rmd_tf.errors import FormatError
from rmd_tf.paths import RemotePath, join

SCENES, PER_SCENE, PAIRS = 30, 20, 300


def slow_paths(monkeypatch) -> None:
    """Every fast path off: the record-by-record checks decide for every record."""
    monkeypatch.setattr(mv, "passing_pairs", lambda pairs: [False] * len(pairs))
    monkeypatch.setattr(mv, "passing_views", lambda views, position, count: [False] * len(views))
    monkeypatch.setattr(pair_checks, "_may_be_still", lambda T, *_: np.ones(len(T), bool))
    monkeypatch.setattr(value_checks, "is_plain_relative", lambda relative: False)
    monkeypatch.setattr(pair_checks, "is_plain_relative", lambda relative: False)
    monkeypatch.setattr(json_fields, "plain_fields", lambda *_: None)
    monkeypatch.setattr(mf, "plain_fields", lambda *_: None)


def large_manifest() -> mf.Manifest:
    """PAIRS valid pairs, and SCENES scenes of PER_SCENE valid views, each the partner of its
    neighbours two either side (2° and 0.1 apart: no zero motion)."""
    views = []
    for s in range(SCENES):
        for i in range(PER_SCENE):
            partners = [j for j in (i - 2, i - 1, i + 1, i + 2) if 0 <= j < PER_SCENE]
            views.append(mf.ViewRecord(f"scene{s}", f"views/scene{s}/{i:03d}.png", K.copy(),
                                       pose(2.0 * i, [0.1 * i, 0.0, 0.01 * i]), 2.5 + 0.01 * i, HEIGHT, WIDTH,
                                       "synthetic", partners, num_points=40))
    return mf.Manifest("demo", [record(i) for i in range(PAIRS)], views=views)


def scale(name: str, index, factor: float):
    return lambda r: getattr(r, name).__setitem__(index, getattr(r, name)[index] * factor)


def entry(name: str, index, value):
    return lambda r: getattr(r, name).__setitem__(index, value)


def value(name: str, new):
    return lambda r: setattr(r, name, new)


def flip_first_row(r):
    r.T_2_from_1[0, :3] *= -1.0


# index -> how to break that pair record; one case per rule, several at the edge of a bulk comparison.
BAD_PAIRS = {
    7: entry("K1", (1, 0), 0.5), 19: entry("K2", (0, 0), -1.0), 31: entry("K1", (0, 2), WIDTH - 0.5 + 1e-9),
    38: entry("K2", (1, 2), -0.5 - 1e-9), 45: entry("T_2_from_1", (3, 0), 2e-9),
    58: scale("T_2_from_1", (0, 0), 1.000502),  # max |R^T R - I| just over 1e-3
    66: flip_first_row, 72: entry("T_2_from_1", (1, 3), np.nan), 80: value("median_depth1", 0.0),
    93: value("median_depth2", np.nan), 101: value("num_points1", -3), 115: value("height", 0), 127: value("scene", ""),
    139: value("image1", "/abs/a.png"), 150: value("image2", "images/../../b.jpg"),
    162: value("image1", "images\\s\\a.png"), 170: value("image1", "C:images/a.png"),
    175: value("T_2_from_1", np.eye(4)),  # a zero baseline: degenerate
    188: lambda r: setattr(r, "image2", r.image1), 199: lambda r: (setattr(r, "image1", "images/s3/b.jpg"),
                                                                      setattr(r, "image2", "images/s3/./a.png")),
    250: value("width", 16.0), 260: value("dataset", None), 270: value("K2", np.eye(3)[:2]),
    280: value("median_depth2", np.inf), 290: value("num_points2", True),
}
# Irregular but valid: the bulk checks leave them to the per-record checks, which find nothing.
ODD_PAIRS = {
    211: value("median_depth1", 3), 222: value("K1", K.astype(np.float32)), 233: value("height", np.int64(HEIGHT)),
    244: scale("T_2_from_1", (0, 0), 1.000498),  # max |R^T R - I| just under 1e-3
    255: value("image1", "images/s255//a.png"),
}


def view_at(scene: int, position: int) -> int:
    return scene * PER_SCENE + position


BAD_VIEWS = {
    5: entry("K", (2, 2), 1.0001), 23: entry("K", (1, 2), -0.5 - 1e-9), 40: entry("cam_from_world", (2, 2), 1.5),
    61: lambda v: v.partners.append(1), 77: lambda v: v.partners.append(PER_SCENE),
    90: lambda v: v.partners.append(v.partners[0]), 104: value("median_depth", -1.0), 118: value("num_points", -1),
    134: value("image", "views/scene6/./013.png"),  # the image of views[133]
    150: value("cam_from_world", pose(2.0 * 9, [0.1 * 9 + 1e-6, 0.0, 0.01 * 9])),  # at its partner views[149]
    170: entry("cam_from_world", (0, 3), np.nan), 185: entry("cam_from_world", (3, 3), 1.0001),
    200: value("height", True), 220: value("partners", [True]), 240: value("dataset", ""),
    260: value("image", "../outside.png"),
}
ODD_VIEWS = {300: value("median_depth", 2), 310: value("partners", [np.int64(8)]), 320: value("width", np.int64(WIDTH)),
             330: value("K", K.astype(np.float32))}


def broken_manifest() -> mf.Manifest:
    manifest = large_manifest()
    for records, changes in ((manifest.pairs, BAD_PAIRS | ODD_PAIRS), (manifest.views, BAD_VIEWS | ODD_VIEWS)):
        for index, change in changes.items():
            change(records[index])
    assert view_at(3, 1) == 61 and view_at(6, 13) == 133 and view_at(7, 9) == 149  # the cases above
    return manifest


def test_a_large_manifest_reports_exactly_its_few_bad_records(monkeypatch):
    fast = mv.validate_manifest(broken_manifest(), check_images=False)
    assert {p.index for p in fast if p.section == "pairs"} == set(BAD_PAIRS)
    assert {p.index for p in fast if p.section == "views"} == set(BAD_VIEWS)
    slow_paths(monkeypatch)
    assert fast == mv.validate_manifest(broken_manifest(), check_images=False)


def test_a_large_valid_manifest_has_no_problems():
    assert mv.validate_manifest(large_manifest(), check_images=False) == []


def test_the_image_checks_name_the_same_files_on_both_paths(tmp_path, monkeypatch):
    manifest = good_manifest(tmp_path, 6)
    manifest.pairs[1].image1 = "images/s1/./a.png"  # joined by pathlib
    break_file(tmp_path, manifest.pairs[2].image2, "missing")
    manifest.pairs[3].width = WIDTH + 1
    fast = [mv.validate_manifest(manifest, tmp_path, image_sample=sample) for sample in (None, 3, 0)]
    assert {(p.index, p.field) for p in fast[0]} == {(2, "image2"), (3, "image1"), (3, "image2")}
    assert str(tmp_path / "images/s2/b.jpg") in fast[0][0].message
    assert fast[2] == []  # no file checked: the sample's keys are the checked files' keys
    assert mv.image_file_names(manifest, tmp_path)[2] == str(tmp_path / "images/s1/a.png")
    assert mv.image_files(manifest, tmp_path)[2] == tmp_path / "images/s1/a.png"
    slow_paths(monkeypatch)
    assert fast == [mv.validate_manifest(manifest, tmp_path, image_sample=sample) for sample in (None, 3, 0)]


def test_reading_gives_the_same_records_on_both_paths(tmp_path, monkeypatch):
    manifest = large_manifest()
    manifest.pairs[4].median_depth1 = 3  # an integer in the file, a float once read
    path = written(tmp_path, manifest)
    fast = mf.read_manifest(path)
    slow_paths(monkeypatch)
    slow = mf.read_manifest(path)
    assert fast == slow == manifest
    for a, b in zip(fast.pairs + fast.views, slow.pairs + slow.views):
        assert [type(v) for v in vars(a).values()] == [type(v) for v in vars(b).values()]
    assert type(fast.pairs[4].median_depth1) is float


@pytest.mark.parametrize("relative", ["a.png", "d/e/f.jpg", "a..b.png", "x/.hidden.png", "./a.png", "d//a.png",
                                      "d/./a.png", "d/../a.png", "d/", "..", ".", "/abs.png", "a:b.png", "C:a.png",
                                      "d\\a.png", "gs://b/a.png", "ä/ö.png", " sp ace.png"])
@pytest.mark.parametrize("root", ["/data/set", "/", "relative/dir", ".", "/data/../set/", "gs://bucket/data",
                                  "gs://bucket"])
def test_fast_joins_and_path_checks_agree_with_the_slow_ones(root, relative, monkeypatch):
    is_url = root.startswith("gs://")
    as_path = RemotePath(root) if is_url else Path(root)
    fast = (value_checks.fast_join(lambda r: join(root, r))(relative),
            value_checks.fast_join(lambda r: str(as_path / r))(relative),
            value_checks.path_problem(relative), pair_checks._normal(relative))
    slow_paths(monkeypatch)
    slow = (join(root, relative), str(as_path / relative), value_checks.path_problem(relative),
            pair_checks._normal(relative))
    assert fast == slow


BAD_FIELDS = [("pairs", "median_depth1", "2.5"), ("pairs", "median_depth2", True), ("pairs", "height", 8.0),
              ("pairs", "K1", [[20.0, 0.0, 7.5], [0.0, 20.0, 3.5], [0.0, False, 1.0]]),
              ("pairs", "T_2_from_1", np.eye(4)[:3].tolist()), ("pairs", "scene", 5), ("pairs", "extra", 1),
              ("pairs", "num_points1", None), ("views", "partners", [1.0]), ("views", "partners", 3),
              ("views", "K", [[20, 0, 7.5], [0, 20, 3.5], [0, 0]]), ("views", "median_depth", None),
              ("views", "image", ["a.png"]), ("views", "num_points", "4")]


@pytest.mark.parametrize("section, field, bad", BAD_FIELDS, ids=[f"{s}.{f}={b!r}" for s, f, b in BAD_FIELDS])
def test_a_record_of_the_wrong_type_in_a_large_file_is_named_on_both_paths(tmp_path, monkeypatch, section, field, bad):
    text = mf.manifest_text(large_manifest()).splitlines()
    start = 1 if section == "pairs" else text.index('], "views": [') + 1
    line = start + 123
    data = json.loads(text[line].rstrip(","))
    data[field] = bad
    text[line] = json.dumps(data) + ","
    path = tmp_path / "manifest.json"
    path.write_text("\n".join(text) + "\n")
    with pytest.raises(FormatError) as fast:
        mf.read_manifest(path)
    slow_paths(monkeypatch)
    with pytest.raises(FormatError) as slow:
        mf.read_manifest(path)
    assert str(fast.value) == str(slow.value)
    assert f"{section}[123]" in str(fast.value) and field in str(fast.value)
