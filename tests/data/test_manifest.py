"""Tests for rmd_tf/data/manifest.py: format, reader, atomic writer, a record as JSON.

(The validator: test_manifest_validation.py; the CLI: test_validate_manifest.py.)
"""

import ast
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from manifest_helpers import HEIGHT, WIDTH, K, good_manifest, record, written

from rmd_tf.data import manifest as mf
from rmd_tf.data import manifest_validation as mv
from rmd_tf.errors import FormatError, InputError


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


def test_the_written_bytes_are_those_of_format_version_1(tmp_path):
    """Pins the bytes (key order, separators, one record per line, escaping) the writer has always made."""
    eye3 = "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]"
    eye4 = "[[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]"
    expected = (
        '{"format": "rmd_tf.manifest", "version": 1, "dataset": "d\\u00e9mo", "pairs": [\n'
        f'{{"scene": "scène", "image1": "a.png", "image2": "b.png", "K1": {eye3}, "K2": {eye3}, '
        f'"T_2_from_1": {eye4}, "median_depth1": 2.5, "median_depth2": 3, "height": 8, "width": 16, '
        '"dataset": "kitti", "num_points2": 7}\n]}\n'
    )
    pair = mf.PairRecord("scène", "a.png", "b.png", np.eye(3), np.eye(3), np.eye(4), 2.5, 3, 8, 16, "kitti",
                         num_points2=7)
    mf.write_manifest(tmp_path / "m.json", mf.Manifest("démo", [pair]))
    assert (tmp_path / "m.json").read_bytes() == expected.encode("utf-8")


@pytest.mark.parametrize(
    "field, value", [("K1", K * np.nan), ("median_depth1", math.inf), ("K2", np.eye(4))]
)
def test_write_refuses_what_json_cannot_hold(tmp_path, field, value):
    manifest = mf.Manifest("demo", [record(0), record(1, **{field: value})])
    with pytest.raises(InputError, match=r"pairs\[1\]"):
        mf.write_manifest(tmp_path / "m.json", manifest)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------- a record as JSON
def test_a_record_round_trips_through_its_json_object():
    numpy_scalars = record(1, num_points1=None, num_points2=np.int64(5), median_depth1=np.float32(2.5),
                           height=np.int64(HEIGHT))
    for original in (record(0), numpy_scalars):
        data = original.to_json()
        assert json.loads(json.dumps(data, allow_nan=False)) == data  # plain JSON values only
        back = mf.PairRecord.from_json(data, "here")
        assert back == original and back.K1.dtype == np.float64
    assert "num_points2" not in record(0).to_json() and "num_points1" not in numpy_scalars.to_json()


def test_to_json_names_the_record_and_matrix_of_the_wrong_shape():
    with pytest.raises(InputError, match=r"^pairs\[4\]\.T_2_from_1 must be 4x4, got \(3, 3\)$"):
        record(0, T_2_from_1=np.eye(3)).to_json("pairs[4]")


def test_from_json_is_the_readers_parser(tmp_path):
    data = raw()
    data["pairs"][0]["height"] = "8"
    message = read_error(tmp_path, data)
    with pytest.raises(FormatError) as error:
        mf.PairRecord.from_json(data["pairs"][0], f"{tmp_path / 'bad.json'}: pairs[0]")
    assert str(error.value) == message
    with pytest.raises(FormatError, match="^here: expected an object, got an array$"):
        mf.PairRecord.from_json([], "here")


def test_the_format_module_does_not_import_the_validator():
    """The dependency runs one way: the validator and its CLI import manifest.py, never the reverse."""
    tree = ast.parse(Path(mf.__file__).read_text(encoding="utf-8"))
    imported = []
    for node in ast.walk(tree):  # every import, also those inside functions
        if isinstance(node, ast.Import):
            imported += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            imported += [f"{node.module}.{alias.name}" for alias in node.names]
    assert imported and not [name for name in imported if "validat" in name], imported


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
    message = read_error(tmp_path, raw(version=3))
    assert "version 3" in message and "supported: 1, 2" in message
    assert "unknown field(s) views" in read_error(tmp_path, raw(views=[]))  # views came with version 2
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
    problems = mv.validate_manifest(mf.read_manifest(path), check_images=False)
    assert [(p.index, p.field) for p in problems] == [(0, "median_depth1")]


# ------------------------------------------------------------- version 2: views
def view(scene="scene0", image="a.png", partners=(1,), **changes) -> mf.ViewRecord:
    fields = dict(scene=scene, image=image, K=K, cam_from_world=np.eye(4), median_depth=2.5, height=HEIGHT,
                  width=WIDTH, dataset="sfm", partners=list(partners))
    fields.update(changes)
    return mf.ViewRecord(**fields)


def test_views_make_a_version_2_file_that_reads_back_and_without_views_version_1_stays(tmp_path):
    views = [view(image="a.png", partners=[1]), view(image="b.png", partners=[0], num_points=40,
                                                     cam_from_world=np.diag([1.0, 1.0, 1.0, 1.0]) + 0.5 * np.eye(4, k=3))]
    manifest = mf.Manifest("sfm", good_manifest(tmp_path).pairs, views=views)
    path = written(tmp_path, manifest)
    text = path.read_text(encoding="utf-8")
    assert text.startswith('{"format": "rmd_tf.manifest", "version": 2, "dataset": "sfm", "pairs": [\n')
    assert '"views": [\n{"scene": "scene0", "image": "a.png"' in text and text.count("\n") == 2 + 2 + 2 + 1
    back = mf.read_manifest(path)
    assert back == manifest and back.views[1].num_points == 40 and back.views[0].num_points is None
    assert back.views[1].cam_from_world[0, 3] == 0.5 and back.views[0].partners == [1]
    plain = written(tmp_path, mf.Manifest("sfm", manifest.pairs), "plain.json")
    assert json.loads(plain.read_text())["version"] == 1 and "views" not in json.loads(plain.read_text())


@pytest.mark.parametrize("field, value, expected", [
    ("partners", [0.5], "field 'partners'[0]: expected an integer"),
    ("partners", None, "field 'partners': expected an array of integers"),
    ("cam_from_world", np.eye(3).tolist(), "field 'cam_from_world': expected a 4x4 array"),
    ("image", None, "field 'image': expected a string"),
])
def test_a_bad_view_is_named(tmp_path, field, value, expected):
    item = view().to_json()
    item[field] = value
    message = read_error(tmp_path, raw(version=2, views=[item]))
    assert "views[0] (scene 'scene0')" in message and expected in message
