"""Tests for preprocess/runner.py's result.json: its records are manifest records, read strictly.

(Failing and interrupted scenes, and a torn result.json: test_faults.py.)
"""

import json
import logging
import re

import numpy as np
import pytest

from preprocess import runner
from rmd_tf.data.manifest import PairRecord, ViewRecord, read_manifest
from rmd_tf.errors import FormatError


def pair(scene: str) -> PairRecord:
    K = np.array([[20.0, 0.0, 7.5], [0.0, 20.0, 3.5], [0.0, 0.0, 1.0]])
    return PairRecord(scene, f"{scene}/0.png", f"{scene}/1.png", K, K, np.eye(4), 2.5, 2.6, 8, 16, "fake",
                      num_points1=np.int64(30))


def views(scene: str) -> list[ViewRecord]:
    K = np.array([[20.0, 0.0, 7.5], [0.0, 20.0, 3.5], [0.0, 0.0, 1.0]])
    return [ViewRecord(scene, f"{scene}/{i}.png", K, np.eye(4), 2.5 + 0.1 * i, 8, 16, "fake", [1 - i],
                       num_points=np.int64(30) if i else None) for i in (0, 1)]


def run(output_dir, scenes, calls, with_views=False):
    def process(scene, scene_dir):
        calls.append(scene)
        pairs = [pair(scene)]
        return runner.SceneResult(scene, num_images=2, num_used=2, num_points={"0.png": 30}, pairs=pairs,
                                  views=views(scene) if with_views else [])

    return runner.run_scenes(output_dir, scenes, process, "fake")


def result_file(output_dir, scene):
    return output_dir / "scenes" / scene / runner.RESULT_FILE


def test_a_result_round_trips_and_its_records_are_those_of_the_manifest(tmp_path):
    results = run(tmp_path, ["a", "b"], [])
    data = json.loads(result_file(tmp_path, "a").read_text(encoding="utf-8"))
    assert data["pairs"] == [pair("a").to_json()]  # no null for the absent point count
    assert runner.SceneResult.from_json(data) == results[0]
    assert read_manifest(tmp_path / runner.MANIFEST_FILE).pairs == [pair("a"), pair("b")]


def test_a_result_with_views_round_trips_and_the_manifest_holds_them(tmp_path):
    results = run(tmp_path, ["a", "b"], [], with_views=True)
    data = json.loads(result_file(tmp_path, "a").read_text(encoding="utf-8"))
    assert data["views"] == [view.to_json() for view in views("a")]
    assert "num_points" not in data["views"][0]  # absent, not null
    assert runner.SceneResult.from_json(data) == results[0]
    manifest = read_manifest(tmp_path / runner.MANIFEST_FILE)
    assert manifest.views == views("a") + views("b")
    report = json.loads((tmp_path / runner.REPORT_FILE).read_text(encoding="utf-8"))
    assert (report["pairs"], report["views"]) == (2, 4)
    assert [(scene["pairs"], scene["views"]) for scene in report["per_scene"]] == [(1, 2), (1, 2)]


def test_a_result_written_before_views_reads_with_none(tmp_path):
    calls = []
    run(tmp_path, ["a", "b"], calls)
    path = result_file(tmp_path, "b")
    data = json.loads(path.read_text(encoding="utf-8"))
    assert data.pop("views") == []
    path.write_text(json.dumps(data, indent=1), encoding="utf-8")
    calls.clear()
    results = run(tmp_path, ["a", "b"], calls)
    assert calls == [] and results[1].views == [] and results[1].pairs == [pair("b")]
    assert json.loads((tmp_path / runner.MANIFEST_FILE).read_text(encoding="utf-8"))["version"] == 1


def test_a_bad_view_in_a_result_is_refused_with_the_manifest_parsers_message(tmp_path):
    run(tmp_path, ["a"], [], with_views=True)
    path = result_file(tmp_path, "a")
    data = json.loads(path.read_text(encoding="utf-8"))
    data["views"][1]["partners"] = [0, "1"]
    expected = "r.json: views[1] (scene 'a'), field 'partners'[1]: expected an integer, got a string"
    with pytest.raises(FormatError, match="^" + re.escape(expected) + "$"):
        runner.SceneResult.from_json(data, "r.json")
    with pytest.raises(FormatError, match=r"^r\.json: field 'views' must be an array$"):
        runner.SceneResult.from_json({"scene": "a", "views": {"scene": "a"}}, "r.json")


def test_a_result_written_by_the_earlier_runner_still_reads(tmp_path):
    """Results written before PairRecord.to_json hold null for absent point counts."""
    calls = []
    run(tmp_path, ["a", "b"], calls)
    path = result_file(tmp_path, "b")
    data = json.loads(path.read_text(encoding="utf-8"))
    data["pairs"][0]["num_points2"] = None
    path.write_text(json.dumps(data, indent=1), encoding="utf-8")
    calls.clear()
    results = run(tmp_path, ["a", "b"], calls)
    assert calls == [] and results[1].pairs == [pair("b")]


# (field, bad value, the parser's message after "<file>: pairs[0] (scene 'b')")
BAD_RECORDS = [
    ("height", "8", ", field 'height': expected an integer, got a string"),
    ("K1", [[1.0, 0.0], [0.0, 1.0]], ", field 'K1': expected a 3x3 array of numbers"),
    ("num_point1", 3, ": unknown field(s) num_point1"),
]


@pytest.mark.parametrize("field, value, message", BAD_RECORDS, ids=[b[0] for b in BAD_RECORDS])
def test_a_bad_record_in_a_result_is_refused_with_the_manifest_parsers_message(
    tmp_path, caplog, field, value, message
):
    calls = []
    run(tmp_path, ["a", "b"], calls)
    path = result_file(tmp_path, "b")
    data = json.loads(path.read_text(encoding="utf-8"))
    data["pairs"][0][field] = value
    path.write_text(json.dumps(data), encoding="utf-8")
    expected = f"{path}: pairs[0] (scene 'b'){message}"
    with pytest.raises(FormatError) as error:
        runner.SceneResult.from_json(data, str(path))
    assert str(error.value) == expected
    with pytest.raises(FormatError, match="^" + re.escape(expected) + "$"):
        PairRecord.from_json(data["pairs"][0], f"{path}: pairs[0]")
    calls.clear()
    with caplog.at_level(logging.WARNING):
        results = run(tmp_path, ["a", "b"], calls)
    assert calls == ["b"]  # the scene is redone, as for a torn file
    assert f"{path} does not read, the scene is redone: {expected}" in caplog.text
    assert results[1].pairs == [pair("b")]
    assert json.loads(path.read_text(encoding="utf-8"))["pairs"] == [pair("b").to_json()]


def test_a_result_whose_pairs_are_not_an_array_is_refused(tmp_path):
    with pytest.raises(FormatError, match=r"^r\.json: field 'pairs' must be an array$"):
        runner.SceneResult.from_json({"scene": "a", "pairs": {"scene": "a"}}, "r.json")


def test_exit_status_is_1_when_any_scene_failed():
    done = runner.SceneResult("a")
    assert runner.exit_status([done, done]) == 0
    assert runner.exit_status([done, runner.SceneResult("b", "failed", "too few points")]) == 1


def test_a_failed_scene_is_one_line_and_an_unexpected_failure_keeps_its_traceback_in_a_file(tmp_path, caplog):
    def process(scene, scene_dir):
        if scene == "known":
            raise FormatError(f"{scene_dir}/x.png: not a readable image")
        raise RuntimeError("a bug")

    with caplog.at_level(logging.INFO):
        results = runner.run_scenes(tmp_path, ["known", "bug"], process, "sfm")
    known, bug = results
    assert known.status == bug.status == "failed"
    assert known.reason.startswith("FormatError: ") and "x.png: not a readable image" in known.reason
    assert not (tmp_path / "scenes" / "known" / runner.ERROR_LOG).exists()
    log = tmp_path / "scenes" / "bug" / runner.ERROR_LOG
    assert bug.reason == "RuntimeError: a bug"
    assert "bug: failed in " in caplog.text and f"RuntimeError: a bug (traceback in {log})" in caplog.text
    assert "Traceback (most recent call last)" in log.read_text() and 'raise RuntimeError("a bug")' in log.read_text()
    assert "Traceback" not in caplog.text
    failed_lines = [r for r in caplog.records if "failed in" in r.getMessage()]
    assert len(failed_lines) == 2 and all(r.levelno == logging.WARNING for r in failed_lines)
