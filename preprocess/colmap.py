"""COLMAP through pycolmap: structure from motion on a folder of frames, and model import.

Everything leaves this module in the project's conventions (`rmd_tf.geometry`):
COLMAP puts the centre of the top-left pixel at (0.5, 0.5), rmd_tf at (0, 0), so
principal points are shifted by half a pixel on the way in and out.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pycolmap

from rmd_tf.errors import FormatError, InputError

COLMAP_PIXEL_OFFSET = 0.5
MODEL_FILES = ("cameras", "images", "points3D")


@dataclasses.dataclass(frozen=True)
class SparseView:
    """One registered image of a reconstruction with the sparse points it observes.

    Attributes:
        name: image file name relative to the image folder.
        K: intrinsics [3, 3] in rmd_tf pixel convention.
        cam_from_world: world -> camera pose [4, 4].
        width, height: image size in pixels.
        point_ids: ids of the observed 3D points [N] (for covisibility).
        pixels: where this image observes them, (u, v) in rmd_tf convention [N, 2].
        depths: z of those points in this camera [N].
        errors: their mean reprojection errors in pixels [N].
    """

    name: str
    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int
    point_ids: np.ndarray
    pixels: np.ndarray
    depths: np.ndarray
    errors: np.ndarray


def intrinsics_to_colmap_params(K: np.ndarray) -> str:
    """PINHOLE parameters "fx,fy,cx,cy" in COLMAP's pixel convention."""
    K = np.asarray(K, np.float64)
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
    return ",".join(repr(float(v)) for v in (fx, fy, cx, cy))


def intrinsics_from_colmap(camera: pycolmap.Camera) -> np.ndarray:
    """K [3, 3] of a pinhole-like COLMAP camera, in rmd_tf's pixel convention."""
    K = np.array(camera.calibration_matrix(), np.float64)
    K[0, 2] -= COLMAP_PIXEL_OFFSET
    K[1, 2] -= COLMAP_PIXEL_OFFSET
    return K


def _pose4(rigid: pycolmap.Rigid3d) -> np.ndarray:
    T = np.eye(4)
    T[:3] = np.asarray(rigid.matrix(), np.float64)
    return T


# Threads of COLMAP's extraction, matching and mapping (-1: all cores); `preprocess.engine` sets it
# per unit process so that parallel workers share the cores.
num_threads = -1


def reconstruct(
    image_dir: str | os.PathLike,
    work_dir: str | os.PathLike,
    image_names: list[str] | None = None,
    K: np.ndarray | None = None,
    sequential: bool = False,
    seed: int = 0,
    mapper: str = "global",
) -> pycolmap.Reconstruction | None:
    """Runs feature extraction, matching and incremental mapping.

    Args:
        image_dir: folder of the frames.
        work_dir: where the database and the sparse models are written.
        image_names: the frames to use (default: all images in `image_dir`).
        K: known intrinsics [3, 3] (one camera for all frames, kept fixed), or
            None to let COLMAP estimate a SIMPLE_RADIAL camera.
        sequential: sequential matching (video) instead of exhaustive (small sets).
        seed: COLMAP's random seed.
        mapper: "global" (GLOMAP) or "incremental". Global is the default: on the
            synthetic street sequences incremental mapping returned wrong poses
            (rotation errors of 12-44°) on about half the seeds without an error,
            global mapping was right on all 16 seeds tried.

    Returns:
        The reconstruction with the most registered images, or None when
        COLMAP registered nothing. It is also written to `work_dir/model`
        (binary COLMAP format); every model COLMAP found is in `work_dir/sparse/`.
    """
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    database = work_dir / "database.db"
    if database.exists():
        database.unlink()  # a stale database from an interrupted run would be reused silently
    reader = pycolmap.ImageReaderOptions()
    if K is not None:
        reader.camera_model = "PINHOLE"
        reader.camera_params = intrinsics_to_colmap_params(K)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    extraction.num_threads = num_threads
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=list(image_names or []),
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    if sequential:
        pycolmap.match_sequential(database, matching_options=matching, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    sparse = work_dir / "sparse"
    sparse.mkdir(exist_ok=True)
    if mapper == "global":
        models = pycolmap.global_mapping(database, image_dir, sparse, options=_global_options(K, seed))
    elif mapper == "incremental":
        models = pycolmap.incremental_mapping(
            database, image_dir, sparse, options=_incremental_options(K, seed)
        )
    else:
        raise InputError(f"mapper must be 'global' or 'incremental', got {mapper!r}")
    if not models:
        return None
    best = max(models.values(), key=lambda model: model.num_reg_images())
    (work_dir / "model").mkdir(exist_ok=True)
    best.write(str(work_dir / "model"))
    return best


def _incremental_options(K, seed: int) -> pycolmap.IncrementalPipelineOptions:
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = seed
    options.num_threads = num_threads
    if K is not None:  # known intrinsics stay fixed
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
    return options


def _global_options(K, seed: int) -> pycolmap.GlobalPipelineOptions:
    options = pycolmap.GlobalPipelineOptions()
    options.random_seed = seed
    options.num_threads = num_threads
    options.mapper.random_seed = seed
    adjustment = options.mapper.bundle_adjustment
    adjustment.ceres.use_gpu = False
    options.mapper.global_positioning.use_gpu = False
    if K is not None:  # known intrinsics stay fixed
        adjustment.refine_focal_length = False
        adjustment.refine_principal_point = False
        adjustment.refine_extra_params = False
    return options


def read_model(path: str | os.PathLike) -> pycolmap.Reconstruction:
    """Reads a COLMAP sparse model folder (cameras/images/points3D, .bin or .txt).

    Raises:
        FormatError: naming the folder when the files are missing or unreadable.
    """
    path = Path(path)
    present = [
        name for name in MODEL_FILES if (path / f"{name}.bin").is_file() or (path / f"{name}.txt").is_file()
    ]
    if len(present) != len(MODEL_FILES):
        missing = sorted(set(MODEL_FILES) - set(present))
        raise FormatError(f"{path}: not a COLMAP sparse model (missing {', '.join(missing)} .bin/.txt)")
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as error:  # pycolmap raises RuntimeError or ValueError on bad files
        raise FormatError(f"{path}: cannot read the COLMAP model: {error}") from error


def sparse_views(reconstruction: pycolmap.Reconstruction) -> dict[str, SparseView]:
    """Every registered image with the camera-space depths of the points it observes.

    Lens distortion of an estimated SIMPLE_RADIAL camera is ignored (K only): the
    warp is pinhole. Give the intrinsics to `reconstruct` to get a PINHOLE model.

    Raises:
        FormatError: for a model that refers to missing points or cameras, or whose image
            names are not UTF-8 (an imported model that pycolmap read without complaint).
    """
    try:
        return _sparse_views(reconstruction)
    except (KeyError, IndexError, UnicodeDecodeError, RuntimeError, ValueError) as error:
        raise FormatError(f"inconsistent COLMAP model: {type(error).__name__}: {error}") from error


def _sparse_views(reconstruction: pycolmap.Reconstruction) -> dict[str, SparseView]:
    points = reconstruction.points3D
    views = {}
    for image_id in sorted(reconstruction.reg_image_ids()):
        image = reconstruction.image(image_id)
        camera = reconstruction.camera(image.camera_id)
        cam_from_world = _pose4(image.cam_from_world())
        observed = [p for p in image.points2D if p.has_point3D()]
        ids = np.array([p.point3D_id for p in observed], np.int64)
        pixels = np.array([p.xy for p in observed], np.float64).reshape(-1, 2) - COLMAP_PIXEL_OFFSET
        xyz = np.array([points[i].xyz for i in ids], np.float64).reshape(-1, 3)
        errors = np.array([points[i].error for i in ids], np.float64)
        depths = xyz @ cam_from_world[2, :3] + cam_from_world[2, 3]
        views[image.name] = SparseView(
            name=image.name,
            K=intrinsics_from_colmap(camera),
            cam_from_world=cam_from_world,
            width=int(camera.width),
            height=int(camera.height),
            point_ids=ids,
            pixels=pixels,
            depths=np.asarray(depths, np.float64),
            errors=errors,
        )
    return views
