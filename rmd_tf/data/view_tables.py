"""The row tables of the pipeline: a manifest's served views as arrays (`ViewTable`), validated.

A `ViewTable` holds one manifest's per-view metadata (paths, K, pose, μ, size, scene, record)
as numpy arrays, and how its epochs are drawn: its fixed pairs (2 rows per pair record) or, for
a version-2 manifest, its views with each one's candidate partners. `rmd_tf.data.epoch_sampling`
draws the rows of each epoch from it; `rmd_tf.data.pipeline` gathers from its columns.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence

import numpy as np
from absl import logging

from rmd_tf.data.manifest import Manifest, read_manifest
from rmd_tf.data.manifest_validation import (
    ManifestError, Problem, image_file_names, sampled_images, validate_manifest)
from rmd_tf.data.value_checks import fast_join
from rmd_tf.errors import InputError
from rmd_tf.image_io import incomplete_image
from rmd_tf.paths import absolute, join

#: how a manifest's epochs are drawn: its fixed pairs, or (version 2) views and partners afresh
PAIRS, VIEWS = "pairs", "views"
#: the columns of `ViewTable.rows`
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
    return join(root, relative)  # a local path made absolute, or a URL (a manifest in a bucket)


def _absolute_under(root: str | os.PathLike) -> Callable[[str], str]:
    """`_absolute(root, relative)` of each relative path, quickly (`fast_join`)."""
    return fast_join(lambda relative: join(root, relative))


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
    absolute_path = _absolute_under(root)
    rows = {
        "image": np.array([absolute_path(getattr(p, name)) for p in pairs for name in ("image1", "image2")], str),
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
        "image": np.array(list(map(_absolute_under(root), (v.image for v in views))), str),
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


def _image_fields(section: str) -> tuple[str, ...]:
    return ("image",) if section == VIEWS else ("image1", "image2")


def _cut_short(root: str, records: Sequence, section: str, problems: list[Problem],
               sample: set[str] | None = None) -> list[Problem]:
    """The served images that are cut short (the validator decodes, and so checks, every image
    but a PNG, whose header it reads), each file read once; fields with a problem, and files
    not in `sample` (when given), are passed."""
    known, cut, found = {(p.index, p.field) for p in problems if p.section == section}, {}, []
    absolute_path = _absolute_under(root)
    for index, record in enumerate(records):
        for field in _image_fields(section):
            file = absolute_path(getattr(record, field)) if isinstance(getattr(record, field), str) else None
            if (index, field) not in known and (sample is None or file in sample):
                cut[file] = cut[file] if file in cut else incomplete_image(file, decode=False)
                if cut[file]:
                    scene = record.scene if isinstance(record.scene, str) else None
                    found.append(Problem(index, scene, field, f"{cut[file]}: {file}", section))
    return found


def records_using_image(manifests: Sequence[str | os.PathLike], image: str) -> list[tuple[str, str]]:
    """(manifest, "pairs[i] (scene 's') image1") of each record of `manifests` that uses the image
    file `image`; [] when none does (or a manifest no longer reads)."""
    image, found = absolute(image), []
    for source in manifests:
        try:
            manifest = read_manifest(source)
        except (OSError, ValueError):  # FormatError too: the error being reported matters more
            continue
        for section, records in ((PAIRS, manifest.pairs), (VIEWS, manifest.views)):
            for index, record in enumerate(records):
                found += [(os.fspath(source), f"{section}[{index}] (scene {record.scene!r}) {field}")
                          for field in _image_fields(section) if isinstance(getattr(record, field), str)
                          and _absolute(manifest.root, getattr(record, field)) == image]
    return found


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
    image_sample: int | None = None,
) -> ViewTable:
    """Reads and validates a manifest, then the `ViewTable` of what is served.

    Args:
        source: a Manifest read from a file, or the file's path.
        skip_bad_records: drop records (pairs or views) with problems (each logged with its
            problems) instead of refusing the manifest. Manifest-wide problems, or no good
            record left, still raise.
        check_images: also check the image files (see `validate_manifest`), and that each is
            whole by its end marker (`rmd_tf.image_io.incomplete_image`: a few small reads).
        min_size: (H, W) training size; smaller records are problems.
        sample_views: serve the manifest's views (version 2), drawn per epoch, when it has
            them; otherwise (or without views) its pairs.
        image_sample: with `check_images`, check at most this many distinct image files, spread
            evenly over the manifest (`sampled_images`); None: every one. Every record's values
            are checked whatever this is; an unchecked file that turns out bad is caught when
            the pipeline reads it (`rmd_tf.data.pipeline.load_view`).

    Raises:
        ManifestError: listing every problem, when the manifest cannot be served.
        InputError: for a manifest built in memory (image paths need its directory).
    """
    manifest = source if isinstance(source, Manifest) else read_manifest(source)
    if manifest.root is None:
        raise InputError(f"manifest {manifest.dataset!r} has no path: its image paths are relative")
    use_views = sample_views and bool(manifest.views)
    problems = validate_manifest(manifest, check_images=check_images, min_size=min_size, image_sample=image_sample)
    section = VIEWS if use_views else PAIRS
    records = manifest.views if use_views else manifest.pairs
    if check_images:
        sample = None if image_sample is None else {
            absolute(file) for file in sampled_images(image_file_names(manifest, manifest.root), image_sample)}
        problems += _cut_short(manifest.root, records, section, problems, sample)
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
