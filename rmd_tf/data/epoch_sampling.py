"""Per-epoch sampling: the streams of row indices of one manifest, or of the union of several.

Each epoch of a manifest is drawn afresh from its `ViewTable` (pure TF, from stateless seeds
keyed by the seed, the manifest's position and the epoch): its pairs reshuffled (or
`views_per_scene` pairs drawn per scene), or for a version-2 manifest `views_per_scene` views per
scene each paired with partners drawn from its candidates. Only row indices flow here;
`rmd_tf.data.pipeline` mixes the streams and loads the rows.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import tensorflow as tf

from rmd_tf.data.augment import RNG_ALGORITHM
from rmd_tf.data.config import PipelineConfig
from rmd_tf.data.view_tables import PAIRS, ViewTable

# Salts that give the index streams and the augmentation their own random streams.
_INDEX_STREAM, _AUGMENTATION_STREAM, _PARTNER_STREAM, _UNION_STREAM = 1, 2, 3, 4


def _fold_in(seed: tf.Tensor, value) -> tf.Tensor:
    """A new stateless seed [2] from `seed` and an integer (cast to int64: the dtype matters)."""
    value = tf.cast(value, tf.int64)
    return tf.random.experimental.stateless_fold_in(seed, value, alg=RNG_ALGORITHM)


def epoch_indices(
    epoch: tf.Tensor, scene: np.ndarray, views_per_scene: int | None, shuffle: bool, seed: tf.Tensor
) -> tf.Tensor:
    """Indices of the units (pairs, or views to pair) of one epoch of one manifest (pure TF,
    from a stateless seed).

    Args:
        epoch: int64 scalar, the epoch number (folded into the seed).
        scene: scene id of every unit [N] (int, 0..S-1, every id present).
        views_per_scene: None for every unit once; k for k units of every scene.
        shuffle: return the indices in random order (otherwise grouped by scene / in order).
        seed: int [2], this manifest's stream seed.

    Returns:
        int32 [N], or [S * k] with `views_per_scene` = k.
    """
    epoch_seed = _fold_in(seed, epoch)
    seeds = tf.random.experimental.stateless_split(epoch_seed, 3, alg=RNG_ALGORITHM)
    if views_per_scene is None:
        indices = tf.range(len(scene), dtype=tf.int32)
    else:
        indices = _draw_per_scene(scene, views_per_scene, seeds[0], seeds[1])
    if shuffle:
        keys = tf.random.stateless_uniform(tf.shape(indices), seeds[2], alg=RNG_ALGORITHM)
        indices = tf.gather(indices, tf.argsort(keys))
    return indices


def epoch_pairs(epoch: tf.Tensor, table: ViewTable, views_per_scene: int | None, shuffle: bool,
                seed: tf.Tensor, views_per_sample: int = 2) -> tf.Tensor:
    """The rows [M, V] of `table` (view 1, view 2, ...) that make one epoch, V = `views_per_sample`.

    "pairs": the pair records of `epoch_indices` (every pair once, or k pairs per scene); with
    V > 2 the views after the second repeat view 2 (padding: `VALID_VIEWS` marks them).
    "views": k views per scene (`epoch_indices` over the views that have a partner), each
    with V - 1 partners drawn afresh every epoch: with V = 2 one of its candidates, uniformly;
    with V > 2 the partners meet the pair criterion with each other too (`_mutual_partners`), so
    that every pair of the sample's views is a candidate pair. A slot no candidate can fill repeats
    view 2: padding, which `VALID_VIEWS` marks and the loss leaves out.
    """
    if table.sampling == PAIRS:
        pairs = epoch_indices(epoch, table.group_scene, views_per_scene, shuffle, seed)
        return tf.stack([2 * pairs] + [2 * pairs + 1] * (views_per_sample - 1), axis=1)
    eligible = np.flatnonzero(table.partner_count > 0).astype(np.int32)
    _, scene = np.unique(table.group_scene[eligible], return_inverse=True)
    first = tf.gather(eligible, epoch_indices(epoch, scene.astype(np.int32), views_per_scene, shuffle, seed))
    partner_seed = _fold_in(_fold_in(seed, epoch), _PARTNER_STREAM)
    count = tf.gather(table.partner_count, first)
    start = tf.gather(table.partner_start, first)
    if views_per_sample == 2:
        draw = tf.random.stateless_uniform(tf.shape(first), partner_seed, alg=RNG_ALGORITHM)
        slot = tf.minimum(tf.cast(draw * tf.cast(count, tf.float32), tf.int32), count - 1)
        return tf.stack([first, tf.gather(table.partners, start + slot)], axis=1)
    return tf.concat([first[:, None], _mutual_partners(table, first, views_per_sample - 1, partner_seed)], axis=1)


def _mutual_partners(table: ViewTable, first: tf.Tensor, draws: int, seed: tf.Tensor) -> tf.Tensor:
    """`draws` partners [M, draws] of each view `first` [M] that are also partners of each other.

    Draw m picks uniformly among the candidates of view 1 that are candidates of every partner
    drawn before it (the candidates they share) and not drawn yet. Where none is left (a scene
    too small or too sparse for V mutually valid views) the slot repeats the first partner: a
    padding view, never a pair that fails the criterion.
    """
    padded, edges = _partner_matrix(table)
    candidates = tf.gather(padded, first)  # [M, P], -1 beyond a view's candidates
    keys = tf.random.stateless_uniform(tf.stack([tf.shape(first)[0], draws, padded.shape[1]]), seed,
                                       alg=RNG_ALGORITHM)
    free = candidates >= 0
    taken = []
    for m in range(draws):
        pick = tf.gather(candidates, tf.argmax(tf.where(free, keys[:, m], -1.0), axis=1), batch_dims=1)
        pick = tf.where(tf.reduce_any(free, axis=1), pick, taken[0]) if taken else pick
        taken.append(pick)
        # both ways: a hand-written manifest's lists need not be symmetric, preprocessing's are
        free &= (tf.not_equal(candidates, pick[:, None]) & _are_partners(edges, len(table), candidates, pick[:, None])
                 & _are_partners(edges, len(table), pick[:, None], candidates))
    return tf.stack(taken, axis=1)


def _partner_matrix(table: ViewTable) -> tuple[tf.Tensor, tf.Tensor]:
    """Each row's candidates padded with -1 [N, P], and every candidate pair as a sorted key [E]."""
    count, start = table.partner_count, table.partner_start
    width = max(1, int(count.max()))
    slot = np.arange(width)[None, :]
    within = slot < count[:, None]
    padded = np.full(within.shape, -1, np.int32)
    padded[within] = table.partners[(start[:, None] + slot)[within]]
    source = np.repeat(np.arange(len(count), dtype=np.int64), count)
    edges = np.sort(source * len(count) + table.partners.astype(np.int64))
    return tf.constant(padded), tf.constant(edges)


def _are_partners(edges: tf.Tensor, rows: int, a: tf.Tensor, b: tf.Tensor) -> tf.Tensor:
    """Whether b is a candidate of a, elementwise with broadcasting (False where a is -1)."""
    key = tf.cast(a, tf.int64) * rows + tf.cast(b, tf.int64)
    flat = tf.reshape(key, [-1])
    at = tf.minimum(tf.searchsorted(edges, flat), tf.size(edges) - 1)
    found = tf.reshape(tf.equal(tf.gather(edges, at), flat), tf.shape(key))
    return found & (a >= 0)


def _draw_per_scene(
    scene: np.ndarray, k: int, order_seed: tf.Tensor, draw_seed: tf.Tensor
) -> tf.Tensor:
    """k unit indices per scene [S * k], grouped by scene."""
    counts_np = np.bincount(scene)
    counts = tf.constant(counts_np[:, None], tf.int32)
    starts = tf.constant((np.cumsum(counts_np) - counts_np)[:, None], tf.int32)
    grouped = np.argsort(scene, kind="stable").astype(np.int32)  # units grouped by scene
    # Sorting by scene id + a uniform key in [0, 1) shuffles within each scene only.
    keys = tf.random.stateless_uniform(
        [len(scene)], order_seed, dtype=tf.float64, alg=RNG_ALGORITHM
    )
    shuffled = tf.gather(grouped, tf.argsort(tf.constant(scene[grouped], tf.float64) + keys))
    slot = tf.range(k)[None, :]
    extra = tf.random.stateless_uniform([len(counts_np), k], draw_seed, alg=RNG_ALGORITHM)
    redraw = tf.minimum(tf.cast(extra * tf.cast(counts, tf.float32), tf.int32), counts - 1)
    # Slots beyond a small scene's size redraw one of its units (with replacement).
    local = tf.where(slot < counts, slot, redraw)
    return tf.reshape(tf.gather(shuffled, starts + local), [-1])


def _epochs(config: PipelineConfig) -> tf.data.Dataset:
    return tf.data.Dataset.counter() if config.repeat else tf.data.Dataset.range(1)


def _manifest_seed(config: PipelineConfig, dataset: int) -> tf.Tensor:
    return _fold_in(tf.constant([config.seed, _INDEX_STREAM], tf.int64), dataset)


def _index_stream(table: ViewTable, dataset: int, offset: int, views_per_scene: int | None,
                  config: PipelineConfig) -> tf.data.Dataset:
    """[view1, view2, ...] rows of the concatenated tables for one manifest, epoch after epoch."""
    seed = _manifest_seed(config, dataset)

    def one_epoch(epoch: tf.Tensor) -> tf.data.Dataset:
        rows = epoch_pairs(epoch, table, views_per_scene, config.shuffle, seed, config.views_per_sample)
        return tf.data.Dataset.from_tensor_slices(rows + offset)

    return _epochs(config).flat_map(one_epoch)


def _union_stream(tables: list[ViewTable], offsets: np.ndarray, views_per_scene: Sequence[int | None],
                  config: PipelineConfig) -> tf.data.Dataset:
    """Each epoch the union of every manifest's epoch (natural sizes), shuffled together."""
    union_seed = tf.constant([config.seed, _UNION_STREAM], tf.int64)

    def one_epoch(epoch: tf.Tensor) -> tf.data.Dataset:
        parts = [epoch_pairs(epoch, table, views_per_scene[d], config.shuffle, _manifest_seed(config, d),
                             config.views_per_sample) + int(offsets[d]) for d, table in enumerate(tables)]
        rows = tf.concat(parts, axis=0)
        if config.shuffle:
            keys = tf.random.stateless_uniform([tf.shape(rows)[0]], _fold_in(union_seed, epoch), alg=RNG_ALGORITHM)
            rows = tf.gather(rows, tf.argsort(keys))
        return tf.data.Dataset.from_tensor_slices(rows)

    return _epochs(config).flat_map(one_epoch)
