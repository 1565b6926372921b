"""Distorting cameras are undistorted before K, μ and the manifest are written (preprocess/colmap.py).

COLMAP estimates a SIMPLE_RADIAL camera for a video without known intrinsics; the warp is pinhole.
A sequence rendered through a known radial distortion, preprocessed by rmd-sfm and rmd-mannequin,
must warp as well near the image borders as an undistorted one: with the rendered depth, the
photometric error of the manifest's pairs there stays that of a pinhole sequence.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from preprocess import colmap
from rmd_tf import synthetic
from rmd_tf.data.manifest import read_manifest
from rmd_tf.data.manifest_validation import validate_manifest
from rmd_tf.synthetic.raycast import cast, pixel_rays

RADIAL_K1 = 0.15  # at the corners of a 60° view: 8% of the radius, about 15 px at 320x240
KIND, SEED, FRAMES, HEIGHT, WIDTH = "indoor", 8, 10, 240, 320
FOCAL = 280.0  # of the known model


# ------------------------------------------------------------- a known model, no SfM
def known_radial_model(tmp_path: Path) -> tuple[pycolmap.Reconstruction, Path]:
    """pycolmap's synthetic reconstruction (exact observations) with a SIMPLE_RADIAL camera, and
    blank images of its size for the undistorter to resample."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, 3, 200
    options.camera_width, options.camera_height = WIDTH, HEIGHT
    options.camera_params = [FOCAL, 160.0, 120.0, RADIAL_K1]
    reconstruction = pycolmap.synthesize_dataset(options)
    images = tmp_path / "images"
    for image in reconstruction.images.values():
        synthetic.write_png(images / image.name, np.full((HEIGHT, WIDTH, 3), 0.5))
    return reconstruction, images


def test_a_radial_model_is_undistorted_to_pinhole_and_its_points_reproject_exactly(tmp_path):
    reconstruction, images = known_radial_model(tmp_path)
    with pytest.raises(Exception, match="undistort it first"):
        colmap.sparse_views(reconstruction)  # K alone would misplace every pixel off the centre
    pinhole = colmap.undistort(reconstruction, images, tmp_path / "undistorted")
    assert pinhole.resampled and pinhole.image_dir == tmp_path / "undistorted" / "images"
    (camera,) = pinhole.cameras
    assert camera["model"] == "SIMPLE_RADIAL" and camera["params"][3] == pytest.approx(RADIAL_K1)
    assert camera["undistorted"]["model"] == "PINHOLE"
    assert sorted(p.name for p in pinhole.image_dir.iterdir()) == sorted(i.name for i in reconstruction.images.values())
    assert not (tmp_path / "undistorted" / "stereo").exists()  # only what the warp uses is kept
    views = colmap.sparse_views(pinhole.reconstruction)
    width, height = camera["undistorted"]["width"], camera["undistorted"]["height"]
    for image in reconstruction.images.values():
        view = views[image.name]
        assert (view.width, view.height) == (width, height)
        assert cv2.imread(str(pinhole.image_dir / image.name)).shape[:2] == (height, width)
        xyz = np.array([reconstruction.points3D[i].xyz for i in view.point_ids])
        camera_points = xyz @ view.cam_from_world[:3, :3].T + view.cam_from_world[:3, 3]
        projected = camera_points @ view.K.T
        # The pinhole projection with K (rmd_tf convention) lands on the stored pixels: the warp's model.
        np.testing.assert_allclose(view.pixels, projected[:, :2] / projected[:, 2:], atol=1e-6)
        np.testing.assert_allclose(view.depths, camera_points[:, 2], rtol=1e-12)
    # Without undistortion K's pinhole projection misses the observed (distorted) pixels, by far more
    # than the tolerance above (pycolmap's points lie near the axis; the rendered test below has borders).
    image = reconstruction.image(1)
    observed = [p for p in image.points2D if p.has_point3D()]
    f, cx, cy, _ = reconstruction.camera(image.camera_id).params
    T = np.eye(4)
    T[:3] = image.cam_from_world().matrix()
    xyz = np.array([reconstruction.points3D[p.point3D_id].xyz for p in observed]) @ T[:3, :3].T + T[:3, 3]
    pinhole_pixels = f * xyz[:, :2] / xyz[:, 2:] + [cx, cy]
    assert np.max(np.linalg.norm(pinhole_pixels - np.array([p.xy for p in observed]), axis=1)) > 0.05


def test_a_pinhole_model_is_used_as_it_is(tmp_path):
    reconstruction, images = known_radial_model(tmp_path)
    for camera in reconstruction.cameras.values():
        f, cx, cy, _ = camera.params
        reconstruction.cameras[camera.camera_id] = pycolmap.Camera(
            model="PINHOLE", width=camera.width, height=camera.height, params=[f, f, cx, cy],
            camera_id=camera.camera_id)
    stale = tmp_path / "undistorted" / "images"
    stale.mkdir(parents=True)  # from an earlier run with a distorting model
    pinhole = colmap.undistort(reconstruction, images, tmp_path / "undistorted")
    assert not pinhole.resampled and pinhole.image_dir == images and pinhole.reconstruction is reconstruction
    assert pinhole.cameras == [{"model": "PINHOLE", "width": WIDTH, "height": HEIGHT,
                                "params": [FOCAL, FOCAL, 160.0, 120.0], "undistorted": None}]
    assert not (tmp_path / "undistorted").exists()
    assert len(colmap.sparse_views(pinhole.reconstruction)) == 3


# ---------------------------------------------------------- rendered sequences, end to end
def run_app(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=900)


def read_rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def border_warp_error(manifest_path: Path, sequence: synthetic.Sequence, frame_of) -> float:
    """Mean photometric error, over the pixels of the outer fifth of each side, of image 1 against
    image 2 warped into it by the record's K1, K2, T_2_from_1 and the true depth along K1's rays.

    The depth is what the record's pinhole camera K1 sees from the true pose, in the
    reconstruction's units (the true relative translation's length against the record's).
    """
    scene = synthetic.make_scene(sequence.kind, sequence.seed)
    manifest = read_manifest(manifest_path)
    errors = []
    for record in manifest.pairs:
        i, j = frame_of(record.image1), frame_of(record.image2)
        height, width = record.height, record.width
        directions, centre = pixel_rays(record.K1, sequence.cam_from_world[i], height, width, [0.0])
        depth, _ = cast(scene.surfaces, centre, directions)
        true = sequence.cam_from_world[j] @ np.linalg.inv(sequence.cam_from_world[i])
        scale = np.linalg.norm(record.T_2_from_1[:3, 3]) / np.linalg.norm(true[:3, 3])
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        rays = np.linalg.solve(record.K1, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
        points = rays * (scale * depth.astype(np.float64))
        moved = record.T_2_from_1[:3, :3] @ points + record.T_2_from_1[:3, 3:]
        pixels = record.K2 @ moved
        u2, v2 = (pixels[:2] / pixels[2]).reshape(2, height, width).astype(np.float32)
        image1 = read_rgb(manifest_path.parent / record.image1)
        image2 = read_rgb(manifest_path.parent / record.image2)
        warped = cv2.remap(image2, u2, v2, cv2.INTER_LINEAR)
        inside = (u2 >= 0) & (u2 <= width - 1) & (v2 >= 0) & (v2 <= height - 1) & (pixels[2].reshape(height, width) > 0)
        border = (np.abs(u - (width - 1) / 2) > 0.3 * width) | (np.abs(v - (height - 1) / 2) > 0.3 * height)
        keep = inside & border
        errors.append(np.abs(warped - image1).mean(axis=2)[keep].mean())
    return float(np.mean(errors))


@pytest.fixture(scope="module")
def rendered():
    """The same walk through a pinhole lens and through a radial one (k1 = RADIAL_K1)."""
    return {k1: synthetic.render_sequence(KIND, SEED, num_frames=FRAMES, height=HEIGHT, width=WIDTH, radial_k1=k1)
            for k1 in (0.0, RADIAL_K1)}


@pytest.fixture(scope="module")
def sfm_outputs(rendered, tmp_path_factory):
    """rmd-sfm (COLMAP estimates the camera) on both sequences, as two scenes of one job."""
    root = tmp_path_factory.mktemp("undistortion_sfm")
    for name, k1 in (("pinhole", 0.0), ("radial", RADIAL_K1)):
        written = synthetic.write_sequence(root / "rendered" / name, rendered[k1])
        shutil.copytree(written.parent / "images", root / "input" / name)
    result = run_app("preprocess.sfm", f"--input_dir={root / 'input'}", f"--output_dir={root / 'out'}",
                     "--num_workers=2", "--threads_per_unit=1")
    assert result.returncode == 0, result.stderr[-3000:]
    return root / "out"


def sfm_frame(image: str) -> int:
    return int(Path(image).stem)


def mannequin_frame(image: str) -> int:
    return int(Path(image).stem) // synthetic.MANNEQUIN_FRAME_INTERVAL_US


def test_rmd_sfm_undistorts_an_estimated_radial_camera(sfm_outputs, rendered):
    # Measured (AMD EPYC, 2026-12-20): 0.0120 against 0.0123; with K alone (no undistortion) 0.034.
    pinhole_error = border_warp_error_of_scene(sfm_outputs, rendered[0.0], "pinhole", sfm_frame)
    radial_error = border_warp_error_of_scene(sfm_outputs, rendered[RADIAL_K1], "radial", sfm_frame)
    assert radial_error < 1.25 * pinhole_error + 0.003, (radial_error, pinhole_error)
    manifest = read_manifest(sfm_outputs / "manifest.json")
    assert validate_manifest(manifest, sfm_outputs) == []
    radial = [r for r in manifest.pairs if r.scene == "radial"]
    assert radial and all(r.image1.startswith("scenes/radial/undistorted/images/") for r in radial)
    assert all(v.image.startswith("scenes/radial/undistorted/images/") for v in manifest.views if v.scene == "radial")
    (camera,) = json.loads((sfm_outputs / "scenes" / "radial" / "result.json").read_text())["cameras"]
    assert camera["model"] == "SIMPLE_RADIAL" and camera["undistorted"]["model"] == "PINHOLE"
    assert camera["params"][3] == pytest.approx(RADIAL_K1, abs=0.05)  # COLMAP found the lens


def test_an_imported_radial_model_is_undistorted_as_a_reconstructed_one(sfm_outputs, tmp_path):
    """--import_model of the radial scene's own COLMAP model (SIMPLE_RADIAL) gives the same manifest."""
    scene = tmp_path / "input" / "radial"
    shutil.copytree(sfm_outputs / "scenes" / "radial" / "images", scene)
    model = colmap.read_model(sfm_outputs / "scenes" / "radial" / "colmap" / "model")
    assert not colmap.is_pinhole(model)
    (scene / "sparse").mkdir()
    model.write_binary(str(scene / "sparse"))
    out = tmp_path / "imported"
    result = run_app("preprocess.sfm", f"--input_dir={scene.parent}", f"--output_dir={out}", "--import_model=sparse",
                     "--max_image_size=0", "--num_workers=0")
    assert result.returncode == 0, result.stderr[-3000:]
    original = [r for r in read_manifest(sfm_outputs / "manifest.json").pairs if r.scene == "radial"]
    again = read_manifest(out / "manifest.json").pairs
    assert again == original and again[0].image1.startswith("scenes/radial/undistorted/images/")
    assert json.loads((out / "scenes" / "radial" / "result.json").read_text())["cameras"] == json.loads(
        (sfm_outputs / "scenes" / "radial" / "result.json").read_text())["cameras"]


def border_warp_error_of_scene(output: Path, sequence, scene: str, frame_of) -> float:
    """`border_warp_error` of the records of one scene of a job's manifest."""
    manifest = read_manifest(output / "manifest.json")
    kept = [r for r in manifest.pairs if r.scene == scene]
    only = output / f"manifest_{scene}.json"
    data = json.loads((output / "manifest.json").read_text())
    data["pairs"] = [p for p in data["pairs"] if p["scene"] == scene]
    data.pop("views", None)
    data["version"] = 1
    only.write_text(json.dumps(data))
    assert len(read_manifest(only).pairs) == len(kept) >= 3
    return border_warp_error(only, sequence, frame_of)


def test_rmd_mannequin_undistorts_the_clips_colmap_camera(rendered, sfm_outputs, tmp_path):
    """The MC path (--poses=colmap, the default) as rmd-sfm: undistorted frames in the manifest."""
    sequence = rendered[RADIAL_K1]
    synthetic.write_mannequin_clip(tmp_path / "clips", tmp_path / "frames", "clip_a", sequence)
    out = tmp_path / "mc"
    result = run_app("preprocess.mannequin", f"--clips_dir={tmp_path / 'clips'}", f"--frames_dir={tmp_path / 'frames'}",
                     f"--output_dir={out}", "--num_workers=1")
    assert result.returncode == 0, result.stderr[-3000:]
    pinhole_error = border_warp_error_of_scene(sfm_outputs, rendered[0.0], "pinhole", sfm_frame)
    radial_error = border_warp_error_of_scene(out, sequence, "clip_a", mannequin_frame)
    assert radial_error < 1.25 * pinhole_error + 0.003, (radial_error, pinhole_error)
    manifest = read_manifest(out / "manifest.json")
    assert validate_manifest(manifest, out) == []
    assert all(r.image1.startswith("scenes/clip_a/undistorted/images/") for r in manifest.pairs)
    (camera,) = json.loads((out / "scenes" / "clip_a" / "result.json").read_text())["cameras"]
    assert camera["model"] == "SIMPLE_RADIAL" and camera["undistorted"]["model"] == "PINHOLE"


def test_the_undistorted_images_of_a_remote_job_are_in_the_bucket(rendered, tmp_path, monkeypatch):
    """rmd-sfm with its input and output in a bucket: the undistorted images go up with the unit."""
    import fake_bucket

    from preprocess import storage

    fake_bucket.use(monkeypatch, tmp_path / "bucket")
    written = synthetic.write_sequence(tmp_path / "rendered", rendered[RADIAL_K1])
    storage.upload_tree(written.parent / "images", "fakebucket://sfm/in/radial")
    result = run_app("preprocess.sfm", "--input_dir=fakebucket://sfm/in", "--output_dir=fakebucket://sfm/out",
                     "--num_workers=1", "--beam_plugins=fake_bucket")
    assert result.returncode == 0, result.stderr[-3000:]
    copy = storage.download("fakebucket://sfm/out", tmp_path / "copied")
    manifest = read_manifest(copy / "manifest.json")
    assert manifest.pairs and all(r.image1.startswith("scenes/radial/undistorted/images/") for r in manifest.pairs)
    assert validate_manifest(manifest, copy) == []  # every named image is there, at the size the records say
