"""Textures of synthetic surfaces: scikit-image photographs, whole or in disjoint quadrants.

Each surface is covered by its own photograph, or by a distinct quadrant of one, stretched
once over the surface: structure from motion needs textures that do not repeat.
"""

from __future__ import annotations

import functools

import numpy as np
import skimage.data

# Real photographs scikit-image ships with its wheel (no download needed).
# Left out: synthetic or binary images (checkerboard, horse, colorwheel) and
# photos too smooth for SIFT (moon, clock, cell, retina: under 200 keypoints;
# rocket: its sky quadrants under 30), and the Middlebury motorcycle, which is a test image
# (rmd_tf.evaluation.benchmarks.middlebury) and must not appear in training data.
PHOTOS = (
    "astronaut", "coffee", "chelsea", "brick", "grass", "gravel",
    "camera", "coins", "page", "text", "immunohistochemistry",
    "hubble_deep_field",
)


@functools.lru_cache(maxsize=None)
def _photo(name: str) -> np.ndarray:
    """A scikit-image photograph as float32 RGB [h, w, 3] in [0, 1] (read-only)."""
    image = getattr(skimage.data, name)()
    image = np.asarray(image, np.float32) / 255.0
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    image = np.ascontiguousarray(image[..., :3])
    image.setflags(write=False)
    return image


def _quadrants(name: str) -> list[np.ndarray]:
    """The four disjoint quadrants [h/2, w/2, 3] of a photo."""
    photo = _photo(name)
    h, w = photo.shape[0] // 2, photo.shape[1] // 2
    return [photo[:h, :w], photo[:h, w:], photo[h:, :w], photo[h:, w:]]


def distinct_textures(coverage: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """One texture per surface, distinct for every surface the cameras see.

    Photos are cut into disjoint quadrants. The surfaces that cover the most
    pixels get whole photos for as long as enough quadrants of the remaining
    photos are left for every other seen surface; surfaces no camera sees (and
    any beyond 4 x len(PHOTOS)) get mirrored quadrants, whose SIFT
    descriptors differ from the originals'.

    Args:
        coverage: pixel count of each surface in the scene's preview views [S].
        rng: draws which photos and quadrants go where.

    Returns:
        S textures, float32 RGB [h, w, 3] in [0, 1] (read-only views of the photos).
    """
    seen = int(np.count_nonzero(coverage))
    names = [PHOTOS[i] for i in rng.permutation(len(PHOTOS))]
    whole = int(np.clip((4 * len(names) - seen) // 3, 0, len(names)))
    quadrants = [_quadrants(name) for name in names]
    distinct = [q for four in quadrants[whole:] for q in four]
    distinct = [distinct[i] for i in rng.permutation(len(distinct))]
    mirrored = [q[:, ::-1] for four in quadrants for q in four]
    mirrored = [mirrored[i] for i in rng.permutation(len(mirrored))]
    pool = [_photo(name) for name in names[:whole]] + distinct[: max(seen - whole, 0)]
    while len(pool) < len(coverage):
        pool += mirrored
    textures: list[np.ndarray] = [np.empty(0)] * len(coverage)
    # Stable sort: ties (unseen surfaces) keep the scene's own order.
    for rank, surface in enumerate(np.argsort(-coverage, kind="stable")):
        textures[surface] = pool[rank]
    return textures
