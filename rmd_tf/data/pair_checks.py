"""Pairs that teach nothing: duplicated pairs and views, and degenerate pairs, of a manifest.

A record can be valid on its own and still harm training:

* a **duplicated pair** (the same two images as an earlier pair, in either order; anywhere in the
  manifest) trains twice as often on that pair; a **duplicated view** (the image of an earlier
  view) draws that image twice as often; a partner list naming a view twice draws that partner
  twice as often;
* a **degenerate pair** (the same image on both sides, or a zero baseline with an identity
  rotation) warps trivially: its photometric loss is near 0 whatever the depth, so it pulls
  training towards nothing.

Zero baseline means |t| <= ZERO_BASELINE_RATIO · min(μ1, μ2), relative to μ because the
reconstruction's units are arbitrary (the pair criterion keeps baseline ratios of 0.02 to 0.3,
`preprocess.pairs`), together with a rotation angle <= IDENTITY_ROTATION_DEG: at a focal length
of 1000 px such a warp moves a pixel at depth μ by at most 0.1 px through the baseline and
0.17 px through the rotation (an identity pose written with 6 digits is still inside both). A
pure rotation (zero baseline, rotated) is left alone: its warp is not trivial.

The later record of a duplicate (or of a degenerate pair of views) is the one named, so that
`--skip_bad_records` keeps the first. `rmd_tf.data.manifest_validation` turns what is found
here into its problems; records with value problems (non-finite poses, μ <= 0) are skipped here,
as those are reported there. The motions of all pairs (and of all views with their partners) are
measured first in one numpy pass; only those it cannot tell from a clear motion are measured again
one by one (`_zero_motion`), which decides and words what is reported.
"""

from __future__ import annotations

import itertools
import math
import posixpath
from collections.abc import Iterator

import numpy as np

from rmd_tf.data.manifest import Manifest, ViewRecord
from rmd_tf.data.value_checks import is_plain_relative, plain_floats, stacked_matrices
from rmd_tf.poses import relative_pose

#: Largest |t| / min(μ1, μ2) of a zero baseline.
ZERO_BASELINE_RATIO = 1e-4
#: Largest rotation angle (degrees) of an identity rotation.
IDENTITY_ROTATION_DEG = 0.01
# How far (relative) beyond a limit a motion measured in bulk must be to be left unchecked.
_BULK_MARGIN = 0.01

#: (section "pairs" or "views", index in it, field, message)
Found = tuple[str, int, str, str]


def redundancy_problems(manifest: Manifest) -> list[Found]:
    """The duplicated and degenerate pairs and views of `manifest` (see the module docstring)."""
    return list(_pair_problems(manifest)) + list(_view_problems(manifest.views))


def _pair_problems(manifest: Manifest) -> Iterator[Found]:
    first_of: dict[frozenset, int] = {}
    pairs = manifest.pairs
    still = _may_be_still(*stacked_matrices([r.T_2_from_1 for r in pairs], 4),
                          plain_floats([r.median_depth1 for r in pairs]), plain_floats([r.median_depth2 for r in pairs]))
    for index, record in enumerate(pairs):
        image1, image2 = _normal(record.image1), _normal(record.image2)
        if image1 is None or image2 is None:
            continue  # a path problem, reported by the validator
        if image1 == image2:
            yield "pairs", index, "image2", f"is image1 ({record.image2!r}): a degenerate pair (a trivial warp)"
        key = frozenset((image1, image2))
        if key in first_of:
            yield ("pairs", index, "image1", f"pairs[{first_of[key]}] has the same two images (in either "
                   "order): a duplicated pair")
        first_of.setdefault(key, index)
        motion = _zero_motion(record.T_2_from_1, record.median_depth1, record.median_depth2) if still[index] else None
        if motion:
            yield "pairs", index, "T_2_from_1", f"{motion}: a degenerate pair (a trivial warp)"


def _view_problems(views: list[ViewRecord]) -> Iterator[Found]:
    first_of: dict[str, int] = {}
    in_scene: dict[object, list[int]] = {}  # scene -> its views' indices, in file order
    for index, view in enumerate(views):
        in_scene.setdefault(view.scene, []).append(index)
        image = _normal(view.image)
        if image is None:
            continue
        if image in first_of:
            yield "views", index, "image", f"is the image of views[{first_of[image]}]: a duplicated view"
        first_of.setdefault(image, index)
    partners = [_integers(view.partners) for view in views]
    still = _views_may_be_still(views, in_scene, partners)
    for index, view in enumerate(views):
        if len(set(partners[index])) < len(partners[index]):
            repeated = sorted({p for p in partners[index] if partners[index].count(p) > 1})
            yield "views", index, "partners", f"{repeated} named more than once"
        for other in _earlier(in_scene[view.scene], partners[index], index) if index in still else ():
            motion = _zero_motion(_pose(view, views[other]), view.median_depth, views[other].median_depth)
            if motion:
                yield ("views", index, "cam_from_world", f"relative to its partner views[{other}], {motion}: "
                       "a degenerate pair (a trivial warp)")


def _integers(partners: list) -> list:
    """The partners that are integers (others are the validator's to report)."""
    if set(map(type, partners)) <= {int}:
        return partners
    return [p for p in partners if isinstance(p, (int, np.integer)) and not isinstance(p, bool)]


def _earlier(scene: list[int], partners: list[int], index: int) -> list[int]:
    """The views (indices) that the partners of view `index` name, those before it only: a pair is
    checked from its later view; partners out of range are the validator's to report."""
    return [scene[p] for p in set(partners) if 0 <= p < len(scene) and scene[p] < index]


def _views_may_be_still(views: list[ViewRecord], in_scene: dict[object, list[int]],
                        partners: list[list[int]]) -> set[int]:
    """The views that may be a zero motion from one of their earlier partners (`_may_be_still`);
    view i names `partners[i]`: positions among its scene's views, `in_scene[scene]`."""
    view = np.repeat(np.arange(len(views)), [len(named) for named in partners])
    try:
        position = np.fromiter(itertools.chain.from_iterable(partners), np.int64, len(view))
    except OverflowError:  # a partner beyond int64 (the validator's to report): check every view exactly
        return set(range(len(views)))
    start_of = dict(zip(in_scene, np.cumsum([0] + [len(members) for members in in_scene.values()]).tolist()))
    start = np.array([start_of[v.scene] for v in views], np.int64)[view]
    size = np.array([len(in_scene[v.scene]) for v in views], np.int64)[view]
    members = np.fromiter(itertools.chain.from_iterable(in_scene.values()), np.int64)
    named = (position >= 0) & (position < size)
    other = members[start + np.where(named, position, 0)]
    earlier = named & (other < view)
    view, other = view[earlier], other[earlier]
    if not len(view):
        return set()
    poses, shaped = stacked_matrices([v.cam_from_world for v in views], 4)
    depth = plain_floats([v.median_depth for v in views])
    with np.errstate(all="ignore"):  # poses that are not rigid are the validator's to report
        motion = relative_pose(poses[view], poses[other])
    still = _may_be_still(motion, shaped[view] & shaped[other], depth[view], depth[other])
    return set(view[still].tolist())


def _may_be_still(T: np.ndarray, shaped: np.ndarray, mu1: np.ndarray, mu2: np.ndarray) -> np.ndarray:
    """Which of the motions T [N, 4, 4] (`shaped`: really [4, 4] float64 poses) at depths μ [N] may
    be a zero motion; False only where the baseline or the rotation is clearly beyond its limit,
    so that `_zero_motion` (asked for the rest) would find nothing."""
    with np.errstate(all="ignore"):  # NaN and non-positive μ stay 'may be still': `_zero_motion` decides
        ratio = np.linalg.norm(T[:, :3, 3], axis=1) / np.minimum(mu1, mu2)
        cosine = (np.trace(T[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0
        moves = ((ratio > ZERO_BASELINE_RATIO * (1 + _BULK_MARGIN))
                 | (cosine < math.cos(math.radians(IDENTITY_ROTATION_DEG * (1 + _BULK_MARGIN)))))
    return ~(shaped & moves)


def _normal(path: object) -> str | None:
    if isinstance(path, str) and path:
        return path if is_plain_relative(path) else posixpath.normpath(path)
    return None


def _pose(view: ViewRecord, other: ViewRecord) -> np.ndarray | None:
    """T_view_from_other, or None when a pose is not a finite 4x4 rigid transform."""
    poses = [np.asarray(v.cam_from_world, np.float64) for v in (view, other)]
    if any(p.shape != (4, 4) or not np.all(np.isfinite(p)) for p in poses):
        return None
    return relative_pose(poses[0], poses[1])


def _zero_motion(T: object, mu1: object, mu2: object) -> str | None:
    """'baseline ... and rotation ...' when `T` is a zero baseline with an identity rotation, else None."""
    T = None if T is None else np.asarray(T, np.float64)
    depths = [float(m) for m in (mu1, mu2) if isinstance(m, (int, float, np.number)) and not isinstance(m, bool)]
    if T is None or T.shape != (4, 4) or not np.all(np.isfinite(T)) or len(depths) != 2:
        return None
    mu = min(depths)
    if not (math.isfinite(mu) and mu > 0):
        return None  # μ is the validator's to report
    ratio = float(np.linalg.norm(T[:3, 3])) / mu
    cosine = np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.degrees(math.acos(cosine))
    if ratio > ZERO_BASELINE_RATIO or angle > IDENTITY_ROTATION_DEG:
        return None
    return (f"baseline |t| = {ratio:.2g} μ (<= {ZERO_BASELINE_RATIO:g} μ) and rotation {angle:.2g}° "
            f"(<= {IDENTITY_ROTATION_DEG:g}°)")
