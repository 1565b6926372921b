"""The tf.data pipeline of view pairs: manifests in, augmented batches for `rmd_tf.train.step` out.

    manifests ──validate──► per-view tensors (paths, K, pose, μ; `ViewTable`)
        per manifest: a stream of (view1, view2) rows, epoch after epoch: its pairs
                      reshuffled (or `views_per_scene` pairs drawn per scene), or for a
                      version-2 manifest `views_per_scene` views per scene each paired with a
                      partner drawn from its candidates, afresh every epoch
        mixed by weight (`sample_from_datasets`) or as the union of the epochs ──► read,
        decode, resize, augment (pure TF, parallel) ──► batches of B pairs ──► prefetch

Only row indices flow through the shuffling and mixing; the per-view metadata lives in
constant tensors the map function gathers from, so the hot path has no Python in it.
All randomness is stateless and keyed by the seed and the element's position in the mixed
stream, which makes the output a function of the seed, whatever the parallelism.

Batch (every entry has a static shape, batch size B, training size H x W):
    image1, image2                 [B, H, W, 3] float32 in [0, 1], for the losses
    network_image1, network_image2 [B, H, W, 3]: the network's inputs (some pairs colour-jittered)
    K1, K2 [B, 3, 3], T_2_from_1 [B, 4, 4] float32: the cameras of the augmented views
    median_depth1, median_depth2   [B] float32 (μ; unchanged by resizing, flips and crops)
    scene [B] int32: index into the sorted scene names of the record's manifest
    dataset [B] int32: position of the record's manifest in the list given to `make_dataset`
    record [B] int32: index of the pair record (of view 1 for a version-2 manifest's drawn
                      views) in its manifest
With --views_per_sample V > 2, also image3..V, network_image3..V, K3..V, median_depth3..V,
T_3_from_1..T_V_from_1 and view_valid [B, V] (0 for a padding view).

Throughput: `rmd-bench --parts=pipeline` (rmd_tf.bench).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import numpy as np
import tensorflow as tf
from absl import logging

from rmd_tf.data.augment import (
    RNG_ALGORITHM,
    augment_views,
    jitter_colour,
    resize_view,
    sample_augmentation,
)
from rmd_tf.data.config import SIZE_MULTIPLE, AugmentationConfig, PipelineConfig  # noqa: F401  (re-exported)
from rmd_tf.data.manifest import Manifest, read_manifest
from rmd_tf.data.manifest_validation import ManifestError, validate_manifest
from rmd_tf.errors import InputError

# Salts that give the index streams and the augmentation their own random streams.
_INDEX_STREAM, _AUGMENTATION_STREAM, _PARTNER_STREAM, _UNION_STREAM = 1, 2, 3, 4


# ------------------------------------------------------------------ records
#: how a manifest's epochs are drawn: its fixed pairs, or (version 2) views and partners afresh
PAIRS, VIEWS = "pairs", "views"
#: how several manifests are mixed: by weight, or as the union of their epochs
WEIGHTS, UNION = "weights", "union"
MIXINGS = (WEIGHTS, UNION)
#: [B, V] float32 batch entry with V > 2: 1 for a view of its own, 0 for padding
VALID_VIEWS = "view_valid"
_VIEW_FIELDS = ("image", "K", "pose", "median_depth", "height", "width", "scene", "record")


@dataclasses.dataclass
class ViewTable:
    """One manifest's views as arrays, for the pure-TF map function, and how its epochs are drawn.

    Every training element is a pair of rows (view1, view2); the map function computes
    T_2_from_1 = pose2 · pose1⁻¹. With `sampling` "pairs" rows 2r and 2r+1 are pair record r
    (pose of view 1 the identity, of view 2 the record's T_2_from_1, so the product is the
    record's pose exactly). With "views" (a version-2 manifest, views drawn per epoch) the rows
    are the manifest's views with their poses, and `partner_start`/`partner_count`/`partners`
    list each row's candidate partners (rows of this table).

    Attributes:
        rows: image (absolute paths, str) [N]; K float32 [N, 3, 3] at the stored size; pose
            float32 [N, 4, 4]; median_depth float32 [N]; height, width int32 [N]; scene int32
            [N] (index into the sorted scene names of the manifest); record int32 [N] (the pair
            record's index, or the view's index, in the manifest).
        group_scene: the scene of each drawable unit: of each pair ("pairs"), of each view
            ("views").
    """

    rows: dict[str, np.ndarray]
    sampling: str
    group_scene: np.ndarray
    partner_start: np.ndarray | None = None
    partner_count: np.ndarray | None = None
    partners: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.rows["record"])


def _absolute(root: str, relative: str) -> str:
    return os.path.abspath(os.path.join(root, relative))


def pair_table(manifest: Manifest, root: str | os.PathLike | None = None,
               kept: Sequence[int] | None = None) -> ViewTable:
    """The pair records `kept` (default: all) of a manifest as a `ViewTable` of 2 rows per pair.

    Raises:
        InputError: when no root is known (an in-memory manifest without `root`).
    """
    root = _root(manifest, root)
    kept = list(range(len(manifest.pairs))) if kept is None else list(kept)
    pairs = [manifest.pairs[i] for i in kept]
    _, scene = np.unique([pair.scene for pair in pairs], return_inverse=True)
    rows = {
        "image": np.array([_absolute(root, getattr(p, name)) for p in pairs for name in ("image1", "image2")], str),
        "K": np.array([getattr(p, name) for p in pairs for name in ("K1", "K2")], np.float32).reshape(-1, 3, 3),
        "pose": np.array([m for p in pairs for m in (np.eye(4), p.T_2_from_1)], np.float32).reshape(-1, 4, 4),
        "median_depth": np.array([getattr(p, n) for p in pairs for n in ("median_depth1", "median_depth2")],
                                 np.float32),
        "height": np.repeat(np.array([p.height for p in pairs], np.int32), 2),
        "width": np.repeat(np.array([p.width for p in pairs], np.int32), 2),
        "scene": np.repeat(scene.astype(np.int32), 2),
        "record": np.repeat(np.array(kept, np.int32), 2),
    }
    return ViewTable(rows, PAIRS, scene.astype(np.int32))


def view_table(manifest: Manifest, root: str | os.PathLike | None = None,
               kept: Sequence[int] | None = None) -> ViewTable:
    """The views `kept` (default: all) of a version-2 manifest as a `ViewTable` drawn by view;
    partners that are not kept are left out.

    Raises:
        InputError: when no root is known, or no kept view has a partner.
    """
    root = _root(manifest, root)
    kept = list(range(len(manifest.views))) if kept is None else list(kept)
    position, per_scene = [], {}  # a view's position among its scene's views, in file order
    for view in manifest.views:
        position.append(per_scene.get(view.scene, 0))
        per_scene[view.scene] = position[-1] + 1
    row_of = {(manifest.views[i].scene, position[i]): row for row, i in enumerate(kept)}
    views = [manifest.views[i] for i in kept]
    partner_lists = [[row_of[(v.scene, p)] for p in v.partners if (v.scene, p) in row_of] for v in views]
    _, scene = np.unique([v.scene for v in views], return_inverse=True)
    count = np.array([len(p) for p in partner_lists], np.int32)
    if not count.any():
        raise InputError(f"{manifest.path or manifest.dataset}: no view has a partner to be paired with")
    rows = {
        "image": np.array([_absolute(root, v.image) for v in views], str),
        "K": np.array([v.K for v in views], np.float32).reshape(-1, 3, 3),
        "pose": np.array([v.cam_from_world for v in views], np.float32).reshape(-1, 4, 4),
        "median_depth": np.array([v.median_depth for v in views], np.float32),
        "height": np.array([v.height for v in views], np.int32),
        "width": np.array([v.width for v in views], np.int32),
        "scene": scene.astype(np.int32),
        "record": np.array(kept, np.int32),
    }
    flat = np.array([p for partners in partner_lists for p in partners], np.int32)
    return ViewTable(rows, VIEWS, scene.astype(np.int32), (np.cumsum(count) - count).astype(np.int32), count, flat)


def _root(manifest: Manifest, root: str | os.PathLike | None) -> str:
    root = os.fspath(root) if root is not None else manifest.root
    if root is None:
        raise InputError("a manifest built in memory needs root= (its image paths are relative)")
    return os.fspath(root)


def load_checked_table(
    source: Manifest | str | os.PathLike,
    skip_bad_records: bool = False,
    check_images: bool = True,
    min_size: tuple[int, int] | None = None,
    sample_views: bool = False,
) -> ViewTable:
    """Reads and validates a manifest, then the `ViewTable` of what is served.

    Args:
        source: a Manifest read from a file, or the file's path.
        skip_bad_records: drop records (pairs or views) with problems (each logged with its
            problems) instead of refusing the manifest. Manifest-wide problems, or no good
            record left, still raise.
        check_images: also check the image files (see `validate_manifest`).
        min_size: (H, W) training size; smaller records are problems.
        sample_views: serve the manifest's views (version 2), drawn per epoch, when it has
            them; otherwise (or without views) its pairs.

    Raises:
        ManifestError: listing every problem, when the manifest cannot be served.
        InputError: for a manifest built in memory (image paths need its directory).
    """
    manifest = source if isinstance(source, Manifest) else read_manifest(source)
    if manifest.root is None:
        raise InputError(f"manifest {manifest.dataset!r} has no path: its image paths are relative")
    use_views = sample_views and bool(manifest.views)
    problems = validate_manifest(manifest, check_images=check_images, min_size=min_size)
    section = VIEWS if use_views else PAIRS
    records = manifest.views if use_views else manifest.pairs
    # Problems of the part not served do not stop training (they are the validator's to report).
    served = [p for p in problems if p.index is None or p.section == section]
    bad = sorted({problem.index for problem in served if problem.index is not None})
    wide = [problem for problem in served if problem.index is None]
    if served and (not skip_bad_records or wide or len(bad) == len(records)):
        raise ManifestError(served, manifest.path)
    for index in bad:
        found = "; ".join(f"{p.field}: {p.message}" for p in served if p.index == index)
        logging.warning("%s: skipping %s[%d] (scene %r): %s", manifest.path, section, index,
                        records[index].scene, found)
    kept = sorted(set(range(len(records))) - set(bad))
    if use_views:
        drawn = {manifest.views[i].scene for i in kept if manifest.views[i].partners}
        left_out = sorted({pair.scene for pair in manifest.pairs} - drawn)
        if left_out:
            logging.warning("%s: %d scene(s) with pairs have no view with a partner (written before version 2, "
                            "or their views were skipped) and are left out of the per-epoch view draws: %s",
                            manifest.path, len(left_out), ", ".join(left_out[:5]) + (" ..." if len(left_out) > 5 else ""))
    return (view_table if use_views else pair_table)(manifest, kept=kept)


# ------------------------------------------------------------ index streams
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
    with V - 1 of its candidate partners drawn uniformly (distinct while it has enough, then
    with replacement), afresh every epoch.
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
    slots = _distinct_slots(count, views_per_sample - 1, partner_seed)
    return tf.concat([first[:, None], tf.gather(table.partners, start[:, None] + slots)], axis=1)


def _distinct_slots(count: tf.Tensor, draws: int, seed: tf.Tensor) -> tf.Tensor:
    """`draws` slots in [0, count) per element [M, draws]: distinct while count allows, the rest
    drawn with replacement.

    Draw m picks uniformly among the count - m slots not taken yet (the m-th smallest free slot
    is found by stepping past the taken ones in increasing order).
    """
    u = tf.random.stateless_uniform(tf.stack([tf.shape(count)[0], draws]), seed, alg=RNG_ALGORITHM)
    taken = []
    for m in range(draws):
        free = tf.maximum(count - m, 1)
        pick = tf.minimum(tf.cast(u[:, m] * tf.cast(free, tf.float32), tf.int32), free - 1)
        if m > 0:
            for earlier in _sorted_slots(taken):
                pick = tf.where(pick >= earlier, pick + 1, pick)
        # beyond the candidates: with replacement
        pick = tf.where(count > m, pick, tf.minimum(tf.cast(u[:, m] * tf.cast(count, tf.float32), tf.int32),
                                                    count - 1))
        taken.append(pick)
    return tf.stack(taken, axis=1)


def _sorted_slots(taken: list[tf.Tensor]) -> list[tf.Tensor]:
    """The slots taken so far, per element in increasing order (a list of [M] tensors)."""
    stacked = tf.sort(tf.stack(taken, axis=1), axis=1)
    return [stacked[:, i] for i in range(len(taken))]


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


# ------------------------------------------------------------- map function
def load_view(
    path: tf.Tensor, K: tf.Tensor, height: tf.Tensor, width: tf.Tensor, size: tuple[int, int]
) -> tuple[tf.Tensor, tf.Tensor]:
    """Reads one image (8-bit RGB PNG or JPEG, as validated) and `resize_view`s it to the training size.

    Args:
        path: string scalar; K: float32 [3, 3] at the stored size; height, width: int32 scalars,
            the stored size from the manifest (checked against the decoded image).
        size: (H, W) training size.

    Returns:
        image float32 [H, W, 3] in [0, 1], and K [3, 3] at [H, W].
    """
    contents = tf.io.read_file(path)
    image = tf.io.decode_image(contents, channels=3, dtype=tf.float32, expand_animations=False)
    decoded = tf.shape(image)[:2]
    # K is only right at the stored size; the validator checks sizes, this catches later edits.
    check = tf.debugging.Assert(
        tf.reduce_all(tf.equal(decoded, tf.stack([height, width]))),
        ["image size (H, W) differs from the manifest's:", path, decoded, height, width],
    )
    with tf.control_dependencies([check]):
        image, K = resize_view(image, K, size)
    return tf.clip_by_value(image, 0.0, 1.0), K  # float round-off of the resize kernel


def augmentation_seed(seed: int, position: tf.Tensor) -> tf.Tensor:
    """The stateless seed [2] of the pair at `position` (0, 1, ...) of the mixed stream."""
    base = tf.constant([seed, _AUGMENTATION_STREAM], tf.int64)
    return _fold_in(base, position)


def _rigid_inverse(pose: tf.Tensor) -> tf.Tensor:
    """[R | t]⁻¹ = [Rᵀ | -Rᵀt] of a 4x4 rigid pose (exact for the identity)."""
    rotation = tf.transpose(pose[:3, :3])
    translation = -tf.linalg.matvec(rotation, pose[:3, 3])
    top = tf.concat([rotation, translation[:, None]], axis=1)
    return tf.concat([top, tf.constant([[0.0, 0.0, 0.0, 1.0]], pose.dtype)], axis=0)


def _make_loader(table: dict[str, tf.Tensor], config: PipelineConfig):
    """The map function: (position, [view1, view2, ...] rows) -> one augmented sample."""
    size, count = (config.height, config.width), config.views_per_sample

    def load(position: tf.Tensor, element: tf.Tensor) -> dict[str, tf.Tensor]:
        rows = [{name: tf.gather(values, element[k]) for name, values in table.items()} for k in range(count)]
        loaded = [load_view(r["image"], r["K"], r["height"], r["width"], size) for r in rows]
        images, Ks = [image for image, _ in loaded], [K for _, K in loaded]
        first_inverse = _rigid_inverse(rows[0]["pose"])
        poses = [tf.linalg.matmul(r["pose"], first_inverse) for r in rows[1:]]  # T_k_from_1, k = 2..V
        networks = images
        if config.augment:
            seed = augmentation_seed(config.seed, position)
            geometry, colour = sample_augmentation(seed, config.augmentation)
            views, Ks, poses = augment_views({str(k): image for k, image in enumerate(images)}, Ks, poses, geometry)
            images = [views[str(k)] for k in range(count)]
            networks = [jitter_colour(image, colour) for image in images]
        sample = {"scene": rows[0]["scene"], "dataset": rows[0]["dataset"], "record": rows[0]["record"]}
        for k in range(count):
            n = k + 1
            sample.update({f"image{n}": images[k], f"network_image{n}": networks[k], f"K{n}": Ks[k],
                           f"median_depth{n}": rows[k]["median_depth"]})
            if k:
                sample[f"T_{n}_from_1"] = poses[k - 1]
        if count > 2:
            # A view that repeats an earlier one (a stereo pair's padding, a partner drawn twice)
            # is no view of its own: the loss leaves it out.
            sample[VALID_VIEWS] = tf.stack([tf.constant(1.0)] + [
                tf.cast(tf.reduce_all(tf.not_equal(element[k], element[:k])), tf.float32) for k in range(1, count)])
        return sample

    return load


# ---------------------------------------------------------------- datasets
def make_dataset(
    manifests: Sequence[Manifest | str | os.PathLike],
    weights: Sequence[float] | None = None,
    config: PipelineConfig = PipelineConfig(),
    skip_bad_records: bool = False,
    check_images: bool = True,
    views_per_scene: Sequence[int | None] | None = None,
    skip_pairs: int = 0,
    mixing: str = WEIGHTS,
) -> tf.data.Dataset:
    """Batches of augmented view pairs mixed from one or several manifests.

    Args:
        manifests: Manifests read from files, or their paths.
        weights: relative sampling weight of each manifest (normalised); None: equal.
            Only with `mixing` "weights".
        config: sizes, batching, sampling and augmentation.
        skip_bad_records: drop (and log) bad records instead of refusing the manifest.
        check_images: validate the image files too before starting.
        views_per_scene: per manifest, units drawn per scene and epoch (None: every pair
            once); overrides `config.views_per_scene`, which applies to all manifests when
            this is None. A version-2 manifest (with views) then draws that many views per
            scene and a partner for each from its candidates, afresh every epoch; a version-1
            manifest draws that many of its pairs. The paper draws 40 views per Mannequin
            scene and uses every KITTI pair.
        skip_pairs: start this many pairs into the stream. Only record indices
            are skipped (nothing is decoded), so a resumed training run continues
            with exactly the pairs an uninterrupted run would have seen.
        mixing: "weights": each pair comes from a manifest drawn by `weights`; "union":
            each epoch is the union of the manifests' epochs at their natural sizes,
            shuffled together (the paper's MC + KITTI).

    Returns:
        A dataset of batch dicts (see the module docstring).

    Raises:
        ManifestError: when a manifest has problems (listing all), unless skipped.
        InputError: for bad weights, an unknown mixing, weights with "union", or an empty list.
    """
    if not manifests:
        raise InputError("make_dataset needs at least one manifest")
    if mixing not in MIXINGS:
        raise InputError(f"mixing must be one of {', '.join(MIXINGS)}, got {mixing!r}")
    if mixing == UNION and weights is not None:
        raise InputError("weights mix the manifests by ratio; the union mixes them at their natural sizes: "
                         "give one or the other")
    weights = _normalised_weights(weights, len(manifests))
    if views_per_scene is None:
        views_per_scene = [config.views_per_scene] * len(manifests)
    elif len(views_per_scene) != len(manifests):
        raise InputError(f"got {len(views_per_scene)} views_per_scene for {len(manifests)} manifest(s)")
    size = (config.height, config.width)
    tables = [load_checked_table(m, skip_bad_records, check_images, size, sample_views=k is not None)
              for m, k in zip(manifests, views_per_scene)]
    offsets = np.cumsum([0] + [len(t) for t in tables])
    if mixing == UNION:
        mixed = _union_stream(tables, offsets, views_per_scene, config)
    else:
        streams = [_index_stream(t, d, int(offsets[d]), views_per_scene[d], config) for d, t in enumerate(tables)]
        mixed = streams[0] if len(streams) == 1 else tf.data.Dataset.sample_from_datasets(
            streams, weights, seed=config.seed
        )
    columns = {name: np.concatenate([t.rows[name] for t in tables]) for name in _VIEW_FIELDS}
    columns["dataset"] = np.concatenate([np.full(len(t), d, np.int32) for d, t in enumerate(tables)])
    table = {name: tf.constant(values) for name, values in columns.items()}
    pairs = mixed.enumerate().skip(skip_pairs).map(
        _make_loader(table, config),
        num_parallel_calls=config.num_parallel_calls,
        deterministic=config.deterministic,
    )
    return pairs.batch(config.batch_size, drop_remainder=True).prefetch(tf.data.AUTOTUNE)


def _normalised_weights(weights: Sequence[float] | None, count: int) -> list[float]:
    if weights is None:
        return [1.0 / count] * count
    weights = [float(w) for w in weights]
    if len(weights) != count:
        raise InputError(f"got {len(weights)} weight(s) for {count} manifest(s)")
    if not all(np.isfinite(w) and w >= 0 for w in weights) or sum(weights) <= 0:
        raise InputError(f"weights must be finite, >= 0 and not all 0, got {weights}")
    return [w / sum(weights) for w in weights]
