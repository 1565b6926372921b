"""Synthetic scenes with exact z-depth, intrinsics and poses, for tests, benchmarks and the demo.

A scene is a set of textured axis-aligned rectangles (room walls, ground, facades, the faces
of boxes). Every pixel's ray is intersected with every rectangle and the nearest hit wins, so
depth is exact and every pixel hits a surface because each scene is closed (a room, or a
street inside a far box).

World axes follow the camera convention of `rmd_tf.geometry` (x right, y down, z forward):
the floor or ground is the plane y = 0 and "up" is -y. Each surface is covered by its own
scikit-image photograph, or by a distinct quadrant of one, stretched once over the surface:
structure from motion needs textures that do not repeat.

Two captures are offered, as in the paper's training data: calibrated stereo pairs
(KITTI-like rig, right camera translated by +B along x) and moving-camera sequences with
rotation and translation (Mannequin-Challenge-like).

Modules, each importing only those above it:
    raycast   pinhole cameras (or COLMAP's SIMPLE_RADIAL lens, `radial_k1`), pixel rays, nearest hits
    textures  photographs and their quadrants, one distinct texture per surface
    scenes    Scene, Surface, CameraPath; rooms and streets drawn from a seed (`make_scene`)
    render    one view (`render`), `render_stereo_pair`, `render_sequence`
    writers   views on disk: PNGs, depth .npy, cameras.json (`write_stereo_pair`, `write_sequence`),
              a sequence as a Mannequin Challenge clip (`write_mannequin_clip`), a pair as a
              KITTI raw frame (`write_kitti_frame`)
    dataset   stereo pairs plus their manifest (`write_stereo_dataset`, `ground_truth_depth`)
"""

from rmd_tf.synthetic.dataset import MANIFEST_NAME, ground_truth_depth, write_stereo_dataset
from rmd_tf.synthetic.raycast import DEFAULT_FOV_DEG, Rectangle, default_intrinsics, look_pose
from rmd_tf.synthetic.render import DEFAULT_BASELINE, Sequence, StereoPair, render, render_sequence, render_stereo_pair
from rmd_tf.synthetic.scenes import KINDS, CameraPath, Scene, Surface, make_scene
from rmd_tf.synthetic.textures import PHOTOS
from rmd_tf.synthetic.writers import (
    MANNEQUIN_FRAME_INTERVAL_US,
    mannequin_clip_text,
    write_kitti_frame,
    write_mannequin_clip,
    write_png,
    write_sequence,
    write_stereo_pair,
)

__all__ = [
    "DEFAULT_BASELINE", "DEFAULT_FOV_DEG", "KINDS", "MANIFEST_NAME", "MANNEQUIN_FRAME_INTERVAL_US", "PHOTOS",
    "CameraPath", "Rectangle", "Scene", "Sequence", "StereoPair", "Surface",
    "default_intrinsics", "ground_truth_depth", "look_pose", "make_scene", "mannequin_clip_text", "render",
    "render_sequence", "render_stereo_pair", "write_kitti_frame", "write_mannequin_clip", "write_png", "write_sequence",
    "write_stereo_dataset", "write_stereo_pair",
]
