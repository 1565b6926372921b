"""The tf.data pipeline of view pairs: manifests in, augmented batches for `rmd_tf.train.step` out.

    manifests ──validate──► per-record tensors (paths, K, pose, μ)
        per manifest: a stream of record indices, reshuffled each epoch
                      (or `views_per_scene` pairs drawn per scene and epoch)
        mixed by weight (`sample_from_datasets`) ──► read, decode, resize, augment (pure TF,
        parallel) ──► batches of B pairs ──► prefetch

Only record indices flow through the shuffling and mixing; the per-record metadata lives in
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
    record [B] int32: index of the record in its manifest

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
    augment_geometry,
    jitter_colour,
    resize_view,
    sample_augmentation,
)
from rmd_tf.data.config import SIZE_MULTIPLE, AugmentationConfig, PipelineConfig  # noqa: F401  (re-exported)
from rmd_tf.data.manifest import Manifest, read_manifest
from rmd_tf.data.manifest_validation import ManifestError, validate_manifest
from rmd_tf.errors import InputError

# Salts that give the index streams and the augmentation their own random streams.
_INDEX_STREAM, _AUGMENTATION_STREAM = 1, 2


# ------------------------------------------------------------------ records
def records_to_tensors(
    manifest: Manifest, root: str | os.PathLike | None = None
) -> dict[str, np.ndarray]:
    """Per-record metadata of a manifest as arrays, for the pure-TF map function.

    Args:
        manifest: the pairs.
        root: directory the image paths are relative to; defaults to the manifest's own.

    Returns:
        image1, image2: absolute paths [N] (str); K1, K2: float32 [N, 3, 3];
        T_2_from_1: float32 [N, 4, 4]; median_depth1, median_depth2: float32 [N];
        height, width: int32 [N] stored image sizes; scene: int32 [N], indices into the
        sorted scene names; record: int32 [N], 0..N-1.

    Raises:
        InputError: when no root is known (an in-memory manifest without `root`).
    """
    root = os.fspath(root) if root is not None else manifest.root
    if root is None:
        raise InputError("records_to_tensors needs root= for an in-memory manifest")
    pairs = manifest.pairs

    def stack(name: str, dtype) -> np.ndarray:
        return np.array([getattr(pair, name) for pair in pairs], dtype=dtype)

    def paths(name: str) -> np.ndarray:
        return np.array([os.path.abspath(os.path.join(root, getattr(p, name))) for p in pairs], str)

    _, scene = np.unique([pair.scene for pair in pairs], return_inverse=True)
    tensors = {name: paths(name) for name in ("image1", "image2")}
    tensors.update({name: stack(name, np.float32).reshape(-1, 3, 3) for name in ("K1", "K2")})
    tensors["T_2_from_1"] = stack("T_2_from_1", np.float32).reshape(-1, 4, 4)
    tensors.update({name: stack(name, np.float32) for name in ("median_depth1", "median_depth2")})
    tensors.update({name: stack(name, np.int32) for name in ("height", "width")})
    tensors["scene"] = scene.astype(np.int32)
    tensors["record"] = np.arange(len(pairs), dtype=np.int32)
    return tensors


def load_checked_records(
    source: Manifest | str | os.PathLike,
    skip_bad_records: bool = False,
    check_images: bool = True,
    min_size: tuple[int, int] | None = None,
) -> dict[str, np.ndarray]:
    """Reads and validates a manifest, then `records_to_tensors` of the records served.

    Args:
        source: a Manifest read from a file, or the file's path.
        skip_bad_records: drop records with problems (each logged with its problems) instead of
            refusing the manifest. Manifest-wide problems, or no good record left, still raise.
        check_images: also check the image files (see `validate_manifest`).
        min_size: (H, W) training size; smaller records are problems.

    Raises:
        ManifestError: listing every problem, when the manifest cannot be served.
        InputError: for a manifest built in memory (image paths need its directory).
    """
    manifest = source if isinstance(source, Manifest) else read_manifest(source)
    if manifest.root is None:
        raise InputError(f"manifest {manifest.dataset!r} has no path: its image paths are relative")
    problems = validate_manifest(manifest, check_images=check_images, min_size=min_size)
    bad = sorted({problem.index for problem in problems if problem.index is not None})
    wide = [problem for problem in problems if problem.index is None]
    if problems and (not skip_bad_records or wide or len(bad) == len(manifest.pairs)):
        raise ManifestError(problems, manifest.path)
    for index in bad:
        found = "; ".join(f"{p.field}: {p.message}" for p in problems if p.index == index)
        scene = manifest.pairs[index].scene
        logging.warning("%s: skipping pairs[%d] (scene %r): %s", manifest.path, index, scene, found)
    kept = sorted(set(range(len(manifest.pairs))) - set(bad))
    served = dataclasses.replace(manifest, pairs=[manifest.pairs[i] for i in kept])
    tensors = records_to_tensors(served)
    tensors["record"] = np.array(kept, np.int32)
    return tensors


# ------------------------------------------------------------ index streams
def _fold_in(seed: tf.Tensor, value) -> tf.Tensor:
    """A new stateless seed [2] from `seed` and an integer (cast to int64: the dtype matters)."""
    value = tf.cast(value, tf.int64)
    return tf.random.experimental.stateless_fold_in(seed, value, alg=RNG_ALGORITHM)


def epoch_indices(
    epoch: tf.Tensor, scene: np.ndarray, views_per_scene: int | None, shuffle: bool, seed: tf.Tensor
) -> tf.Tensor:
    """Record indices of one epoch of one manifest (pure TF, from a stateless seed).

    Args:
        epoch: int64 scalar, the epoch number (folded into the seed).
        scene: scene id of every record [N] (int, 0..S-1, every id present).
        views_per_scene: None for every record once; k for k records of every scene.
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


def _draw_per_scene(
    scene: np.ndarray, k: int, order_seed: tf.Tensor, draw_seed: tf.Tensor
) -> tf.Tensor:
    """k record indices per scene [S * k], grouped by scene."""
    counts_np = np.bincount(scene)
    counts = tf.constant(counts_np[:, None], tf.int32)
    starts = tf.constant((np.cumsum(counts_np) - counts_np)[:, None], tf.int32)
    grouped = np.argsort(scene, kind="stable").astype(np.int32)  # records grouped by scene
    # Sorting by scene id + a uniform key in [0, 1) shuffles within each scene only.
    keys = tf.random.stateless_uniform(
        [len(scene)], order_seed, dtype=tf.float64, alg=RNG_ALGORITHM
    )
    shuffled = tf.gather(grouped, tf.argsort(tf.constant(scene[grouped], tf.float64) + keys))
    slot = tf.range(k)[None, :]
    extra = tf.random.stateless_uniform([len(counts_np), k], draw_seed, alg=RNG_ALGORITHM)
    redraw = tf.minimum(tf.cast(extra * tf.cast(counts, tf.float32), tf.int32), counts - 1)
    # Slots beyond a small scene's size redraw one of its records (with replacement).
    local = tf.where(slot < counts, slot, redraw)
    return tf.reshape(tf.gather(shuffled, starts + local), [-1])


def _index_stream(
    tensors: dict[str, np.ndarray],
    dataset: int,
    offset: int,
    views_per_scene: int | None,
    config: PipelineConfig,
) -> tf.data.Dataset:
    """{"row": row in the concatenated tables, "dataset": d} for one manifest, epoch after epoch."""
    seed = _fold_in(tf.constant([config.seed, _INDEX_STREAM], tf.int64), dataset)
    scene = tensors["scene"]
    epochs = tf.data.Dataset.counter() if config.repeat else tf.data.Dataset.range(1)

    def one_epoch(epoch: tf.Tensor) -> tf.data.Dataset:
        indices = epoch_indices(epoch, scene, views_per_scene, config.shuffle, seed)
        return tf.data.Dataset.from_tensor_slices(indices + offset)

    rows = epochs.flat_map(one_epoch)
    return rows.map(lambda row: {"row": row, "dataset": tf.constant(dataset, tf.int32)})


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


def _make_loader(table: dict[str, tf.Tensor], config: PipelineConfig):
    """The map function: (position, {"row", "dataset"}) -> one augmented pair."""
    size = (config.height, config.width)

    def load(position: tf.Tensor, element: dict[str, tf.Tensor]) -> dict[str, tf.Tensor]:
        row = {name: tf.gather(values, element["row"]) for name, values in table.items()}
        image1, K1 = load_view(row["image1"], row["K1"], row["height"], row["width"], size)
        image2, K2 = load_view(row["image2"], row["K2"], row["height"], row["width"], size)
        T = row["T_2_from_1"]
        network1, network2 = image1, image2
        if config.augment:
            seed = augmentation_seed(config.seed, position)
            geometry, colour = sample_augmentation(seed, config.augmentation)
            views, K1, K2, T = augment_geometry({"1": image1, "2": image2}, K1, K2, T, geometry)
            image1, image2 = views["1"], views["2"]
            network1, network2 = jitter_colour(image1, colour), jitter_colour(image2, colour)
        return {
            "image1": image1, "image2": image2,
            "network_image1": network1, "network_image2": network2,
            "K1": K1, "K2": K2, "T_2_from_1": T,
            "median_depth1": row["median_depth1"], "median_depth2": row["median_depth2"],
            "scene": row["scene"], "dataset": element["dataset"], "record": row["record"],
        }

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
) -> tf.data.Dataset:
    """Batches of augmented view pairs mixed from one or several manifests.

    Args:
        manifests: Manifests read from files, or their paths.
        weights: relative sampling weight of each manifest (normalised); None: equal.
        config: sizes, batching, sampling and augmentation.
        skip_bad_records: drop (and log) bad records instead of refusing the manifest.
        check_images: validate the image files too before starting.
        views_per_scene: per manifest, pairs drawn per scene and epoch (None: every
            pair once); overrides `config.views_per_scene`, which applies to all
            manifests when this is None. The paper draws 40 per Mannequin scene
            and uses every KITTI pair.
        skip_pairs: start this many pairs into the stream. Only record indices
            are skipped (nothing is decoded), so a resumed training run continues
            with exactly the pairs an uninterrupted run would have seen.

    Returns:
        A dataset of batch dicts (see the module docstring).

    Raises:
        ManifestError: when a manifest has problems (listing all), unless skipped.
        InputError: for bad weights or an empty list.
    """
    if not manifests:
        raise InputError("make_dataset needs at least one manifest")
    weights = _normalised_weights(weights, len(manifests))
    if views_per_scene is None:
        views_per_scene = [config.views_per_scene] * len(manifests)
    elif len(views_per_scene) != len(manifests):
        raise InputError(f"got {len(views_per_scene)} views_per_scene for {len(manifests)} manifest(s)")
    size = (config.height, config.width)
    loaded = [load_checked_records(m, skip_bad_records, check_images, size) for m in manifests]
    offsets = np.cumsum([0] + [len(t["record"]) for t in loaded])
    streams = [
        _index_stream(t, d, int(offsets[d]), views_per_scene[d], config) for d, t in enumerate(loaded)
    ]
    mixed = streams[0] if len(streams) == 1 else tf.data.Dataset.sample_from_datasets(
        streams, weights, seed=config.seed
    )
    table = {name: tf.constant(np.concatenate([t[name] for t in loaded])) for name in loaded[0]}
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
