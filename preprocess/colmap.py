"""COLMAP through pycolmap: structure from motion on a folder of frames, model import, undistortion.

Everything leaves this module in the project's conventions (`rmd_tf.geometry`):
COLMAP puts the centre of the top-left pixel at (0.5, 0.5), rmd_tf at (0, 0), so
principal points are shifted by half a pixel on the way in and out.

The warp is pinhole. A reconstruction whose cameras distort (COLMAP's SIMPLE_RADIAL when
the intrinsics are not given, any model of an imported one) is undistorted first
(`undistort`, COLMAP's image_undistorter): its images are resampled to PINHOLE cameras and
the sparse points' pixels re-mapped, and K, μ and the manifest come from that model.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pycolmap

from rmd_tf.errors import FormatError, InputError

COLMAP_PIXEL_OFFSET = 0.5
MODEL_FILES = ("cameras", "images", "points3D")
# Camera models without distortion terms: their images are used as they are.
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
# Under a scene's folder: the undistorted images (images/) and their PINHOLE model (sparse/).
UNDISTORTED_DIR = "undistorted"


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
    """K [3, 3] of a pinhole COLMAP camera, in rmd_tf's pixel convention."""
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


def registration_failure(reconstruction: pycolmap.Reconstruction | None, num_images: int,
                         min_fraction: float) -> str | None:
    """Why a scene's reconstruction is refused (--min_registered_fraction), None when it is kept.

    A reconstruction that registered only a few of the scene's frames would be kept as if whole.
    """
    if reconstruction is None:
        return "COLMAP registered no images"
    registered = reconstruction.num_reg_images()
    if registered < max(2, min_fraction * num_images):
        return f"COLMAP registered only {registered} of {num_images} images"
    return None


def camera_record(camera: pycolmap.Camera) -> dict:
    """A camera as result.json records it: model, size and parameters in COLMAP's convention
    (principal point with the top-left pixel centre at (0.5, 0.5); SIMPLE_RADIAL: f, cx, cy, k)."""
    return {"model": camera.model.name, "width": int(camera.width), "height": int(camera.height),
            "params": [float(v) for v in camera.params]}


def is_pinhole(reconstruction: pycolmap.Reconstruction) -> bool:
    """Whether every camera of the model is free of distortion terms (used as it is)."""
    return all(camera.model.name in PINHOLE_MODELS for camera in reconstruction.cameras.values())


@dataclasses.dataclass(frozen=True)
class Undistorted:
    """A reconstruction ready for the pinhole warp.

    Attributes:
        reconstruction: the PINHOLE model (the input itself when it was pinhole already).
        image_dir: where its images are: the input folder, or <output_dir>/images.
        cameras: per camera of the input, `camera_record` of it and, under "undistorted", of the
            PINHOLE camera its images were resampled to (None when used as it was).
    """

    reconstruction: pycolmap.Reconstruction
    image_dir: Path
    cameras: list

    @property
    def resampled(self) -> bool:
        return any(camera["undistorted"] is not None for camera in self.cameras)


def undistort(reconstruction: pycolmap.Reconstruction, image_dir: str | os.PathLike,
              output_dir: str | os.PathLike) -> Undistorted:
    """The reconstruction with PINHOLE cameras: a pinhole one as it is, any other undistorted.

    Undistortion is COLMAP's (`pycolmap.undistort_images`): every registered image is resampled
    to a PINHOLE camera of the same focal length, cropped so that no pixel is blank (the size
    changes), into <output_dir>/images under its own name; the model with the re-mapped 2-D
    points is <output_dir>/sparse. Poses and 3-D points are unchanged, so are the depths.

    Args:
        reconstruction: from `reconstruct` or `read_model`.
        image_dir: the folder its image names are relative to.
        output_dir: replaced (a stale one from an earlier run is removed first).

    Raises:
        FormatError: when COLMAP wrote no model (an image it could not read).
    """
    image_dir, output_dir = Path(image_dir), Path(output_dir)
    if output_dir.exists():
        shutil.rmtree(output_dir)
    if is_pinhole(reconstruction):
        cameras = [camera_record(c) | {"undistorted": None} for _, c in sorted(reconstruction.cameras.items())]
        return Undistorted(reconstruction, image_dir, cameras)
    output_dir.mkdir(parents=True)
    names = [reconstruction.image(i).name for i in sorted(reconstruction.reg_image_ids())]
    present = [name for name in names if (image_dir / name).is_file()]  # an absent one is dropped later
    if not present:
        raise FormatError(f"{image_dir}: none of the model's {len(names)} registered images is there")
    with tempfile.TemporaryDirectory(dir=output_dir) as distorted:
        reconstruction.write(distorted)
        pycolmap.undistort_images(output_dir, distorted, image_dir, image_names=present, num_threads=num_threads)
    for extra in ("stereo", "run-colmap-geometric.sh", "run-colmap-photometric.sh"):  # for dense MVS only
        path = output_dir / extra
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    undistorted = read_model(output_dir / "sparse")
    cameras = [camera_record(camera) | {"undistorted": camera_record(undistorted.camera(camera_id))}
               for camera_id, camera in sorted(reconstruction.cameras.items())]
    return Undistorted(undistorted, output_dir / "images", cameras)


def sparse_views(reconstruction: pycolmap.Reconstruction) -> dict[str, SparseView]:
    """Every registered image with the camera-space depths of the points it observes.

    The cameras must be pinhole (`undistort` first): K is all the warp knows of them.

    Raises:
        InputError: for a camera with distortion terms (the warp would misplace its pixels).
        FormatError: for a model that refers to missing points or cameras, or whose image
            names are not UTF-8 (an imported model that pycolmap read without complaint).
    """
    if not is_pinhole(reconstruction):
        models = sorted({camera.model.name for camera in reconstruction.cameras.values()} - set(PINHOLE_MODELS))
        raise InputError(f"a model with {', '.join(models)} cameras: undistort it first (`undistort`)")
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
