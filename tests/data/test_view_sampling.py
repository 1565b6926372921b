"""Per-epoch view sampling of version-2 manifests, and the union of manifests (rmd_tf/data/epoch_sampling.py).

The paper samples 40 viewpoint images per Mannequin Challenge scene ("images are resampled for
scenes that have a lower number of viewpoints"); rmd_tf draws them afresh each epoch (our
reading, docs/paper_choices.md), and each drawn view is paired with
a partner drawn from the views that meet the pair criterion (with V > 2 views a sample, partners
that meet it with each other too). MC and KITTI are mixed as one set at their natural sizes.
"""

import collections
import dataclasses
import logging

import numpy as np
import pytest
import tensorflow as tf

from rmd_tf import synthetic
from rmd_tf.data import pipeline as pl
from rmd_tf.data.manifest import Manifest, PairRecord, ViewRecord, write_manifest
from rmd_tf.data.epoch_sampling import epoch_pairs
from rmd_tf.data.manifest_validation import ManifestError
from rmd_tf.data.view_tables import VIEWS, ViewTable
from rmd_tf.errors import InputError
from rmd_tf.geometry import relative_pose
from rmd_tf.train.components import pairs_per_epoch
from rmd_tf.train.config import DataConfig

HEIGHT, WIDTH = 32, 64
K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])
# scene -> candidate partners of each of its views (positions in the scene); "c" has a view
# without any partner, "d" none at all (its scene is never drawn).
SCENES = {"a": [[1, 2], [0, 2, 3], [0, 1], [1], [1, 2]], "b": [[1], [0]], "c": [[1], [0], []], "d": [[]]}


def pose(number: int) -> np.ndarray:
    """A distinct rigid cam_from_world per view: a rotation about an oblique axis and a shift."""
    angle, axis = 0.05 * number, np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation, [0.1 * number, -0.05 * number, 0.02 * number]
    return T


def views_manifest(directory, scenes=SCENES, name="views.json", missing=()) -> tuple:
    """A version-2 manifest of `scenes` (and one fixed pair per scene), with a PNG per view."""
    rng = np.random.default_rng(0)
    views, pairs, number = [], [], 0
    for scene, partner_lists in scenes.items():
        first = len(views)
        for position, partners in enumerate(partner_lists):
            image = f"{scene}/{position}.png"
            if image not in missing:
                synthetic.write_png(directory / image, rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8))
            views.append(ViewRecord(scene, image, K, pose(number), 1.0 + number, HEIGHT, WIDTH, "sfm", partners))
            number += 1
        a = views[first]
        if len(partner_lists) > 1:
            b = views[first + 1]
        else:  # a scene of one view: its fixed pair's other image is not a view (never the view itself)
            b = dataclasses.replace(a, image=f"{scene}/pair.png", cam_from_world=pose(number + 100))
            synthetic.write_png(directory / b.image, rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8))
        pairs.append(PairRecord(scene, a.image, b.image, K, K, relative_pose(b.cam_from_world, a.cam_from_world),
                                a.median_depth, b.median_depth, HEIGHT, WIDTH, "sfm"))
    path = directory / name
    write_manifest(path, Manifest("sfm", pairs, views=views))
    return path, views


def config(**changes) -> pl.PipelineConfig:
    return pl.PipelineConfig(**{"height": HEIGHT, "width": WIDTH, "batch_size": 4, "augment": False, **changes})


def served(dataset, batches: int) -> dict:
    out = collections.defaultdict(list)
    for batch in dataset.take(batches):
        for name, value in batch.items():
            out[name].append(value.numpy())
    return {name: np.concatenate(values) for name, values in out.items()}


def drawn_views(batch: dict) -> list[tuple[int, int]]:
    """(view1, view2) manifest indices of each served pair, found from the views' μ (1 + index)."""
    return [(int(round(m1 - 1)), int(round(m2 - 1))) for m1, m2 in zip(batch["median_depth1"], batch["median_depth2"])]


def test_each_epoch_draws_k_views_per_scene_each_with_a_partner_from_its_candidates(tmp_path):
    path, views = views_manifest(tmp_path)
    # 3 scenes with a partner to draw (a, b, c) x 4 views = 12 pairs an epoch = 3 batches
    epochs = served(pl.make_dataset([path], config=config(views_per_scene=4)), 15)
    pairs = drawn_views(epochs)
    first_of_scene = {"a": 0, "b": 5, "c": 7, "d": 10}
    for epoch in (pairs[:12], pairs[12:24]):
        scenes = collections.Counter(views[i].scene for i, _ in epoch)
        assert scenes == {"a": 4, "b": 4, "c": 4}  # "d" has no pair to offer
        for i, j in epoch:
            assert views[j].scene == views[i].scene
            assert j - first_of_scene[views[i].scene] in views[i].partners
        assert 9 not in {i for i, _ in epoch}  # c's view without partners is never view 1
        a = [i for i, _ in epoch if views[i].scene == "a"]
        assert len(set(a)) == 4  # a has 5 views: 4 distinct ones; b and c are drawn with replacement
    assert pairs[:12] != pairs[12:24]  # redrawn every epoch
    assert len(set(pairs)) >= 12  # of the 14 candidate pairs in 5 epochs: not one fixed partner per view
    assert set(epochs["record"][:12]) <= set(range(len(views)))  # a drawn view's index in the manifest


def test_a_drawn_pair_has_the_relative_pose_of_its_two_views(tmp_path):
    path, views = views_manifest(tmp_path)
    batch = served(pl.make_dataset([path], config=config(views_per_scene=4)), 2)
    for (i, j), T in zip(drawn_views(batch), batch["T_2_from_1"]):
        expected = relative_pose(views[j].cam_from_world, views[i].cam_from_world)
        np.testing.assert_allclose(T, expected, atol=1e-6)
        np.testing.assert_allclose(batch["K1"][0], K, atol=1e-5)  # stored at the training size


def test_the_seed_fixes_the_draws_and_a_resumed_stream_continues_them(tmp_path):
    path, views = views_manifest(tmp_path)

    def stream(seed=0, skip=0, batches=5):
        dataset = pl.make_dataset([path], config=config(views_per_scene=4, seed=seed), skip_pairs=skip)
        return drawn_views(served(dataset, batches))

    whole = stream()
    assert stream() == whole and stream(seed=1) != whole
    assert stream(skip=7, batches=3) == whole[7:19]  # resuming mid-epoch, as the trainer does


def test_without_views_per_scene_a_version_2_manifest_serves_its_fixed_pairs(tmp_path):
    path, views = views_manifest(tmp_path)
    batch = served(pl.make_dataset([path], config=config(batch_size=4, shuffle=False)), 1)
    assert sorted(batch["record"]) == [0, 1, 2, 3] and list(batch["median_depth1"]) == [1.0, 6.0, 8.0, 11.0]


def test_a_bad_view_is_named_or_skipped_with_the_partners_that_name_it(tmp_path, caplog):
    path, views = views_manifest(tmp_path, missing=("a/3.png",))
    with pytest.raises(ManifestError, match=r"views\[3\] \(scene 'a'\) image: file does not exist"):
        pl.make_dataset([path], config=config(views_per_scene=4))
    pl.make_dataset([path], config=config())  # the fixed pairs do not use it
    with caplog.at_level(logging.WARNING):
        dataset = pl.make_dataset([path], config=config(views_per_scene=4), skip_bad_records=True)
    assert "skipping views[3] (scene 'a')" in caplog.text
    pairs = drawn_views(served(dataset, 9))
    assert 3 not in {view for pair in pairs for view in pair}  # neither drawn nor a partner


def test_a_manifest_whose_views_have_no_partner_is_refused(tmp_path):
    path, _ = views_manifest(tmp_path, scenes={"d": [[]], "e": [[], []]})
    with pytest.raises(InputError, match="no view has a partner"):
        pl.make_dataset([path], config=config(views_per_scene=4))


def test_the_union_serves_every_pair_of_every_manifest_once_an_epoch(tmp_path):
    path, views = views_manifest(tmp_path)  # 4 fixed pairs, and 3 scenes x 2 drawn views
    other, _ = views_manifest(tmp_path, scenes={"x": [[1], [0]], "y": [[1], [0]]}, name="other.json")
    dataset = pl.make_dataset([path, other], config=config(batch_size=4), views_per_scene=[2, None], mixing="union")
    batch = served(dataset, 4)  # 8 pairs an epoch: 6 drawn views of the first, both pairs of the second
    for epoch in (slice(0, 8), slice(8, 16)):
        sources = collections.Counter(batch["dataset"][epoch].tolist())
        assert sources == {0: 6, 1: 2}
        assert sorted(batch["record"][epoch][batch["dataset"][epoch] == 1]) == [0, 1]
    assert not np.array_equal(batch["dataset"][:8], batch["dataset"][8:]) or \
        not np.array_equal(batch["record"][:8], batch["record"][8:])  # shuffled together, anew each epoch
    data = DataConfig(manifests=[str(path), str(other)], views_per_scene=2, views_per_scene_datasets=["sfm"])
    assert pairs_per_epoch(data) == 3 * 2 + 2 * 2  # the trainer's epoch: both are "sfm" here


def test_mixing_is_checked(tmp_path):
    path, _ = views_manifest(tmp_path)
    with pytest.raises(InputError, match="give one or the other"):
        pl.make_dataset([path, path], [1.0, 1.0], config(), mixing="union")
    with pytest.raises(InputError, match="mixing must be one of weights, union"):
        pl.make_dataset([path], config=config(), mixing="natural")


# ------------------------------------------------------------ V views per sample
def drawn_rows(batch: dict, count: int) -> list[tuple[int, ...]]:
    return [tuple(int(round(batch[f"median_depth{n}"][i] - 1)) for n in range(1, count + 1))
            for i in range(len(batch["median_depth1"]))]


def test_three_views_are_view_1_and_two_candidates_that_are_candidates_of_each_other(tmp_path):
    """Every two views of a sample meet the pair criterion (the pair view 2 - view 3 too); a slot
    no shared candidate can fill repeats view 2 as padding (scene a's view 1 with partner 3)."""
    path, views = views_manifest(tmp_path)
    batch = served(pl.make_dataset([path], config=config(views_per_scene=4, views_per_sample=3)), 30)
    first_of_scene = {"a": 0, "b": 5, "c": 7}
    seen = collections.Counter()
    for row, valid, T2, T3 in zip(drawn_rows(batch, 3), batch["view_valid"], batch["T_2_from_1"], batch["T_3_from_1"]):
        first, *others = row
        start = first_of_scene[views[first].scene]
        candidates = [set(views[v].partners) for v in range(len(views))]
        assert all(other - start in candidates[first] for other in others)
        shared = {c for c in candidates[first] & candidates[others[0]] if others[0] in candidates[c]}
        if shared:
            assert others[0] != others[1] and list(valid) == [1.0, 1.0, 1.0]
            assert others[1] - start in shared  # view 3 is a candidate of view 2 as well
        else:  # no view fits both: view 2 repeated, the repeat is padding
            assert others[0] == others[1] and list(valid) == [1.0, 1.0, 0.0]
        seen[(first, *sorted(others))] += 1
        for other, T in zip(others, (T2, T3)):
            np.testing.assert_allclose(T, relative_pose(views[other].cam_from_world, views[first].cam_from_world),
                                       atol=1e-6)
    assert batch["image3"].shape == (120, HEIGHT, WIDTH, 3) and batch["K3"].shape == (120, 3, 3)
    assert not seen[(1, 0, 3)] and not seen[(1, 2, 3)]  # a's view 3 is no candidate of views 0 and 2


def scene_table(scenes=SCENES) -> ViewTable:
    """The ViewTable of `scenes` (rows numbered across scenes), without images."""
    lists, scene_of = [], []
    for number, partner_lists in enumerate(scenes.values()):
        first = len(lists)
        lists += [[first + p for p in partners] for partners in partner_lists]
        scene_of += [number] * len(partner_lists)
    count = np.array([len(p) for p in lists], np.int32)
    return ViewTable({"record": np.arange(len(lists), dtype=np.int32)}, VIEWS, np.array(scene_of, np.int32),
                     (np.cumsum(count) - count).astype(np.int32), count,
                     np.array([p for partners in lists for p in partners], np.int32))


@pytest.mark.parametrize("views_per_sample", [3, 4])
def test_v_views_are_drawn_from_the_candidates_they_share_and_padded_where_none_is_left(views_per_sample):
    table = scene_table({"a": SCENES["a"], "e": [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]})  # e: all pairs valid
    candidates = [set(table.partners[s:s + c]) for s, c in zip(table.partner_start, table.partner_count)]
    seed = tf.constant([0, 1], tf.int64)
    samples = collections.Counter()
    for epoch in range(60):
        for row in epoch_pairs(tf.constant(epoch, tf.int64), table, 4, True, seed, views_per_sample).numpy():
            first, second, *rest = row.tolist()
            views = [first, second] + [v for v in rest if v != second]  # a repeat of view 2 is padding
            assert len(set(views)) == len(views)
            assert all(b in candidates[first] for b in views[1:])
            assert all(b in candidates[a] for a in views[1:] for b in views[1:] if a != b)
            if len(views) < views_per_sample:  # padded only where no view fits all drawn ones
                assert not {c for c in candidates[first] - set(views)
                            if all(c in candidates[v] and v in candidates[c] for v in views[1:])}
            samples[(first, frozenset(views))] += 1
    assert samples[(1, frozenset({1, 0, 2}))] and samples[(1, frozenset({1, 3}))]  # a's view 1: both ways
    e_full = [views for (_, views), n in samples.items() if min(views) >= 5]
    assert all(len(views) == views_per_sample for views in e_full)  # e never needs padding


def test_a_stereo_pair_among_three_views_keeps_two_and_pads_the_third(tmp_path):
    path, _ = views_manifest(tmp_path)
    batch = served(pl.make_dataset([path], config=config(views_per_sample=3)), 1)  # the fixed pairs
    assert batch["view_valid"].tolist() == [[1.0, 1.0, 0.0]] * 4
    np.testing.assert_array_equal(batch["T_3_from_1"], batch["T_2_from_1"])
    np.testing.assert_array_equal(batch["image3"], batch["image2"])
    two = served(pl.make_dataset([path], config=config()), 1)
    assert "view_valid" not in two and "image3" not in two  # V = 2: the batch of before
    np.testing.assert_array_equal(two["image2"], batch["image2"])
