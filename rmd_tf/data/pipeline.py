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

The row tables are built in `rmd_tf.data.view_tables`, the per-epoch index streams drawn in
`rmd_tf.data.epoch_sampling`; this module mixes them, loads and augments the rows, and batches.

Throughput: `rmd-bench --parts=pipeline` (rmd_tf.bench).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import tensorflow as tf

from rmd_tf.data.augment import (  # noqa: F401  (RNG_ALGORITHM re-exported)
    RNG_ALGORITHM,
    augment_views,
    jitter_colour,
    resize_view,
    sample_augmentation,
)
from rmd_tf.data.config import SIZE_MULTIPLE, AugmentationConfig, PipelineConfig  # noqa: F401  (re-exported)
from rmd_tf.data.epoch_sampling import (  # noqa: F401  (re-exported)
    _AUGMENTATION_STREAM,
    _fold_in,
    _index_stream,
    _union_stream,
    epoch_indices,
    epoch_pairs,
)
from rmd_tf.data.image_check import check_whole_image
from rmd_tf.data.manifest import Manifest, read_manifest  # noqa: F401  (re-exported)
from rmd_tf.data.manifest_validation import ManifestError, validate_manifest  # noqa: F401  (re-exported)
from rmd_tf.data.view_tables import (  # noqa: F401  (re-exported)
    _VIEW_FIELDS,
    PAIRS,
    VIEWS,
    ViewTable,
    load_checked_table,
    pair_table,
    view_table,
)
from rmd_tf.errors import InputError

#: how several manifests are mixed: by weight, or as the union of their epochs
WEIGHTS, UNION = "weights", "union"
MIXINGS = (WEIGHTS, UNION)
#: [B, V] float32 batch entry with V > 2: 1 for a view of its own, 0 for padding
VALID_VIEWS = "view_valid"


# ------------------------------------------------------------- map function
def load_view(
    path: tf.Tensor, K: tf.Tensor, height: tf.Tensor, width: tf.Tensor, size: tuple[int, int]
) -> tuple[tf.Tensor, tf.Tensor]:
    """Reads one image (8-bit RGB PNG or JPEG, as validated) and `resize_view`s it to the training size.

    A JPEG or PNG cut short (after the start-up check) fails with its path (`check_whole_image`).

    Args:
        path: string scalar; K: float32 [3, 3] at the stored size; height, width: int32 scalars,
            the stored size from the manifest (checked against the decoded image).
        size: (H, W) training size.

    Returns:
        image float32 [H, W, 3] in [0, 1], and K [3, 3] at [H, W].
    """
    contents = tf.io.read_file(path)
    with tf.control_dependencies([check_whole_image(contents, path)]):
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
    shard: tuple[int, int] = (0, 1),
    image_sample: int | None = None,
    replicas_per_shard: int = 1,
    tables: Sequence[ViewTable] | None = None,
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
        shard: (index, count): this input pipeline's share of every batch of
            `config.batch_size` pairs (`shard_positions`), for multi-worker training; its
            batches hold batch_size / count pairs. Together the `count` shards hold exactly
            the pairs of the unsharded stream, and nothing outside a shard is read.
        replicas_per_shard: the shard's batches are split into this many consecutive
            per-replica batches (a worker with several GPUs).
        tables: the manifests' `load_tables`, when already made (multi-worker training checks
            the manifests before the workers connect); None: made here.
        image_sample: check at most this many image files per manifest before starting
            (`load_checked_table`); None: every one. With `skip_bad_records`, a record
            whose image turns out unreadable when it is read is then dropped, with a warning
            naming the file; without, reading it fails naming the file.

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
    views_per_scene = _views_per_scene(views_per_scene, len(manifests), config)
    shard_index, shard_count = shard
    parts = shard_count * replicas_per_shard
    if not (shard_count >= 1 and 0 <= shard_index < shard_count and replicas_per_shard >= 1
            and config.batch_size % parts == 0):
        raise InputError(f"--batch_size={config.batch_size} does not split into {shard_count} worker(s) of "
                         f"{replicas_per_shard} replica(s)")
    if tables is None:
        tables = load_tables(manifests, config, skip_bad_records, check_images, views_per_scene, image_sample)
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
    positions = mixed.enumerate().skip(skip_pairs)
    if shard_count > 1:
        positions = positions.filter(shard_positions(config.batch_size, shard_index, shard_count))
    pairs = positions.map(
        _make_loader(table, config),
        num_parallel_calls=config.num_parallel_calls,
        deterministic=config.deterministic,
    )
    if skip_bad_records and image_sample is not None:
        pairs = pairs.ignore_errors(log_warning=True)  # an image left out of the start-up sample
    return pairs.batch(config.batch_size // parts, drop_remainder=True).prefetch(tf.data.AUTOTUNE)


def shard_positions(batch_size: int, index: int, count: int):
    """The filter keeping shard `index` of `count` of a stream of (position, rows): of every
    batch of `batch_size` consecutive positions, the `index`-th run of batch_size / count.

    Worker k of N thus gets pairs [k·b, (k+1)·b) of each global batch (b = batch_size / N), so
    the workers' batches, taken together in worker order, are the one-worker batches exactly,
    and a resumed run (`skip_pairs`, a multiple of batch_size) stays exact.
    """
    share = batch_size // count

    def keep(position: tf.Tensor, element: tf.Tensor) -> tf.Tensor:
        del element
        return tf.equal((position % batch_size) // share, index)

    return keep


def load_tables(
    manifests: Sequence[Manifest | str | os.PathLike],
    config: PipelineConfig = PipelineConfig(),
    skip_bad_records: bool = False,
    check_images: bool = True,
    views_per_scene: Sequence[int | None] | None = None,
    image_sample: int | None = None,
) -> list[ViewTable]:
    """Each manifest read, validated and turned into its `ViewTable` (`load_checked_table`), as
    `make_dataset` serves it; numpy only, no TensorFlow op runs."""
    views_per_scene = _views_per_scene(views_per_scene, len(manifests), config)
    size = (config.height, config.width)
    return [load_checked_table(m, skip_bad_records, check_images, size, sample_views=k is not None,
                               image_sample=image_sample)
            for m, k in zip(manifests, views_per_scene)]


def _views_per_scene(views_per_scene, count: int, config: PipelineConfig) -> list[int | None]:
    if views_per_scene is None:
        return [config.views_per_scene] * count
    if len(views_per_scene) != count:
        raise InputError(f"got {len(views_per_scene)} views_per_scene for {count} manifest(s)")
    return list(views_per_scene)


def _normalised_weights(weights: Sequence[float] | None, count: int) -> list[float]:
    if weights is None:
        return [1.0 / count] * count
    weights = [float(w) for w in weights]
    if len(weights) != count:
        raise InputError(f"got {len(weights)} weight(s) for {count} manifest(s)")
    if not all(np.isfinite(w) and w >= 0 for w in weights) or sum(weights) <= 0:
        raise InputError(f"weights must be finite, >= 0 and not all 0, got {weights}")
    return [w / sum(weights) for w in weights]
