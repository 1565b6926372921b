"""The manifest's version-2 views from preprocessing: every usable view of a moving-camera scene with
its candidate partners (preprocess/pairs.py), and the runner's manifest and report of them."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from preprocess import runner
from preprocess.pairs import (
    PairCriteria, PairView, pair_score, scene_pairs_and_views, scene_records, scene_result, select_pairs,
)
from rmd_tf.data.manifest import read_manifest
from rmd_tf.data.manifest_validation import validate_manifest
from rmd_tf.poses import pose_matrix

HEIGHT, WIDTH = 48, 64
K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
SHARED = np.arange(100)


@dataclasses.dataclass
class View:
    """What `scene_records` reads of a view (as `preprocess.colmap.SparseView`)."""

    name: str
    cam_from_world: np.ndarray
    point_ids: np.ndarray | None = None
    width: int = WIDTH
    height: int = HEIGHT
    depths: np.ndarray = dataclasses.field(default_factory=lambda: np.full(30, 2.0))
    K: np.ndarray = dataclasses.field(default_factory=lambda: K.copy())


def camera_at(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    angle = np.radians(yaw_deg)
    rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    return pose_matrix(rotation, -rotation @ np.array([x, 0.0, 0.0]))


def hand_made_scene() -> tuple[list[View], dict[str, float]]:
    """Cameras on the x axis, μ = 2 m: a baseline ratio is the distance / 2, valid in [0.02, 0.3],
    so cameras 0.04 to 0.6 apart pass unless turned more than 20° or sharing under 30% of points."""
    views = [
        View("a", camera_at(0.0), SHARED),
        View("no_mu", camera_at(0.05), SHARED),  # no μ: not a view of the manifest
        View("b", camera_at(0.1), SHARED),
        View("c", camera_at(0.2), SHARED),
        View("d", camera_at(0.3), SHARED),
        View("far", camera_at(1.5), SHARED),  # 1.2 m or more from all: ratio > 0.3
        View("turned", camera_at(0.4, 30.0), SHARED),  # rotated 30° from all
        View("lonely", camera_at(0.25), np.arange(500, 600)),  # no shared point
        View("small", camera_at(0.5), SHARED, width=32, height=24),  # another image size
        View("close", camera_at(0.31), SHARED),  # 0.01 from d: ratio 0.005
    ]
    return views, {view.name: 2.0 for view in views if view.name != "no_mu"}


# Positions among the usable views: a 0, b 1, c 2, d 3, far 4, turned 5, lonely 6, small 7, close 8.
EXPECTED_PARTNERS = [[1, 2, 3, 8], [0, 2, 3, 8], [0, 1, 3, 8], [0, 1, 2], [], [], [], [], [0, 1, 2]]


def views_of(scene: str, views, medians, criteria=PairCriteria()):
    return scene_pairs_and_views(scene, "sfm", views, medians, f"scenes/{scene}/images", criteria)


def test_partners_are_exactly_the_views_that_meet_the_criterion():
    views, medians = hand_made_scene()
    pairs, records = views_of("s", views, medians)
    usable = [view for view in views if view.name in medians]
    assert [r.image for r in records] == [f"scenes/s/images/{v.name}" for v in usable]
    assert [r.partners for r in records] == EXPECTED_PARTNERS
    for record, view in zip(records, usable):
        assert (record.scene, record.dataset, record.height, record.width) == ("s", "sfm", view.height, view.width)
        assert record.median_depth == 2.0 and record.num_points == 30
        np.testing.assert_array_equal(record.K, view.K)
        np.testing.assert_array_equal(record.cam_from_world, view.cam_from_world)
    # The fixed pairs are scene_records' own, unchanged by the views.
    assert pairs == scene_records("s", "sfm", views, medians, "scenes/s/images", PairCriteria())


def random_scene(rng, count: int) -> tuple[list[View], dict[str, float]]:
    """Cameras scattered along a path, turned, with overlapping point sets, some of another size or
    without μ: many pairs near each threshold."""
    views = []
    for index in range(count):
        start = rng.integers(0, 60)
        size = (WIDTH, HEIGHT) if rng.random() < 0.8 else (32, 24)
        views.append(View(f"{index:03d}.png", camera_at(rng.uniform(0, 1.0), rng.uniform(-25, 25)),
                          np.arange(start, start + 100), width=size[0], height=size[1]))
    medians = {v.name: float(rng.uniform(1.0, 3.0)) for v in views if rng.random() < 0.9}
    return views, medians


def test_partners_are_symmetric_and_match_pair_score_on_random_scenes(rng):
    criteria = PairCriteria()
    for _ in range(5):
        views, medians = random_scene(rng, 25)
        usable = [v for v in views if v.name in medians]
        pair_views = [PairView(v.cam_from_world, medians[v.name], v.point_ids) for v in usable]
        _, records = views_of("s", views, medians, criteria)
        assert len(records) == len(usable)
        for i, record in enumerate(records):
            expected = [j for j in range(len(usable)) if j != i
                        and pair_score(pair_views[i], pair_views[j], criteria) is not None
                        and (usable[i].width, usable[i].height) == (usable[j].width, usable[j].height)]
            assert record.partners == expected
            assert all(i in records[j].partners for j in record.partners)  # symmetric


def select_pairs_before_views(views: list[PairView], criteria: PairCriteria) -> list[tuple[int, int]]:
    """`select_pairs` as it was before it could take precomputed scores."""
    chosen = set()
    for i, view in enumerate(views):
        best, best_score = None, np.inf
        for j, other in enumerate(views):
            if i == j:
                continue
            score = pair_score(view, other, criteria)
            if score is not None and score < best_score:
                best, best_score = j, score
        if best is not None:
            chosen.add((min(i, best), max(i, best)))
    return sorted(chosen)


def test_the_chosen_pairs_are_unchanged(rng):
    criteria = PairCriteria()
    for _ in range(5):
        views, medians = random_scene(rng, 25)
        pair_views = [PairView(v.cam_from_world, medians[v.name], v.point_ids) for v in views if v.name in medians]
        assert select_pairs(pair_views, criteria) == select_pairs_before_views(pair_views, criteria)
    views, medians = hand_made_scene()
    pair_views = [PairView(v.cam_from_world, medians[v.name], v.point_ids) for v in views if v.name in medians]
    assert select_pairs(pair_views) == select_pairs_before_views(pair_views, PairCriteria())
    # The records are the pairs chosen as before, less those of two image sizes ("small"'s).
    usable = [v for v in views if v.name in medians]
    expected = [(usable[i].name, usable[j].name) for i, j in select_pairs_before_views(pair_views, PairCriteria())
                if (usable[i].width, usable[i].height) == (usable[j].width, usable[j].height)]
    pairs, _ = views_of("s", views, medians)
    assert [(p.image1.split("/")[-1], p.image2.split("/")[-1]) for p in pairs] == expected
    # Distance 0.16 is the target ratio 0.08: a's closest is c, b's d, close's small (a pair of two
    # sizes, so no record).
    assert [(usable[i].name, usable[j].name) for i, j in select_pairs(pair_views)] == [
        ("a", "c"), ("b", "d"), ("small", "close")]
    assert expected == [("a", "c"), ("b", "d")]


def scene_process(scene: str, scene_dir) -> runner.SceneResult:
    """A job's unit: the hand-made scene through `scene_result`, as rmd-sfm and rmd-mannequin call it."""
    views, medians = hand_made_scene()
    names = [view.name for view in views]
    by_name = {view.name: view for view in views if view.name in medians}
    if scene == "b":
        names = names[2:]  # another scene: fewer views (b, c, d, ..., close), so other positions
    result, _ = scene_result(scene, "sfm", names, by_name, f"scenes/{scene}/images", PairCriteria(),
                             min_points=20, max_reprojection_error=2.0)
    return result


def test_the_runners_manifest_holds_every_scenes_views_with_positions_per_scene(tmp_path):
    results = runner.run_scenes(tmp_path, ["a", "b"], scene_process, "sfm")
    assert [r.status for r in results] == ["done", "done"]
    text = (tmp_path / runner.MANIFEST_FILE).read_text(encoding="utf-8")
    assert json.loads(text)["version"] == 2
    manifest = read_manifest(tmp_path / runner.MANIFEST_FILE)
    assert validate_manifest(manifest, check_images=False) == []
    assert manifest.pairs == results[0].pairs + results[1].pairs
    assert manifest.views == results[0].views + results[1].views
    scenes = [view.scene for view in manifest.views]
    assert scenes == ["a"] * 9 + ["b"] * 8
    assert [v.partners for v in manifest.views[:9]] == EXPECTED_PARTNERS
    # Scene b's positions count from its own first view: b 0, c 1, d 2, far 3, ..., close 7.
    assert [v.partners for v in manifest.views[9:]] == [[1, 2, 7], [0, 2, 7], [0, 1], [], [], [], [], [0, 1]]
    report = json.loads((tmp_path / runner.REPORT_FILE).read_text(encoding="utf-8"))
    assert (report["pairs"], report["views"]) == (len(manifest.pairs), 17)
    assert [(s["pairs"], s["views"]) for s in report["per_scene"]] == [(len(r.pairs), len(r.views)) for r in results]
    # The runner reads the views back from result.json on a rerun and writes the same manifest.
    (tmp_path / runner.MANIFEST_FILE).unlink()
    runner.run_scenes(tmp_path, ["a", "b"], lambda scene, _: pytest.fail(f"{scene} redone"), "sfm")
    assert (tmp_path / runner.MANIFEST_FILE).read_text(encoding="utf-8") == text


def test_views_of_two_results_of_one_scene_keep_naming_the_same_views():
    first, _ = scene_result("s", "sfm", ["a", "b"], {n: View(n, camera_at(x), SHARED) for n, x in
                                                      (("a", 0.0), ("b", 0.1))}, "i", PairCriteria(), 20, 2.0)
    views = runner.manifest_views([first, dataclasses.replace(first)])  # both hold views of scene s
    assert [v.partners for v in views] == [[1], [0], [3], [2]]
