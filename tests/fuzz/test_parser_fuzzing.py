"""Parsers under fuzzing: each either parses or raises the project's own error, never anything else.

Inputs are valid files in each format with random edits (characters replaced, inserted or
deleted, lines dropped or duplicated, bytes that are not UTF-8) and plain random bytes.
"""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from preprocess.colmap import read_model, sparse_views
from rmd_tf.data.manifest import read_manifest
from rmd_tf.data.manifest_validation import validate_manifest
from rmd_tf.devkits.kitti_calibration import kitti_stereo_calibration, read_kitti_calib, read_kitti_velo_to_cam
from rmd_tf.devkits.mannequin import read_mannequin_clip
from rmd_tf.errors import RmdError
from rmd_tf.evaluation.benchmarks.folder import read_pfm
from rmd_tf.evaluation.benchmarks.kitti import read_eigen_split
from rmd_tf.evaluation.benchmarks.tum import read_frame_list

FUZZ = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

CAM_TO_CAM = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_00: 1 0 0 0 1 0 0 0 1
P_rect_02: 7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 0 0 1 2.745884e-03
P_rect_03: 7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.728540e+02 2.199936e+00 0 0 1 2.729905e-03
"""
VELO_TO_CAM = """calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
"""
MANNEQUIN = ("https://www.youtube.com/watch?v=xxxxxxxxxxx\n"
             "33400 0.5 0.9 0.5 0.5 0 0 1 0 0 0.1 0 1 0 0.2 0 0 1 0.3\n"
             "66800 0.5 0.9 0.5 0.5 0 0 1 0 0 0.2 0 1 0 0.2 0 0 1 0.3\n")
MANIFEST = json.dumps({"format": "rmd_tf.manifest", "version": 1, "dataset": "synthetic", "pairs": [{
    "scene": "s", "image1": "a.png", "image2": "b.png", "K1": [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]],
    "K2": [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]],
    "T_2_from_1": [[1, 0, 0, -0.2], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    "median_depth1": 3.0, "median_depth2": 3.1, "height": 48, "width": 64, "dataset": "synthetic"}]})
TUM_LIST = "# color images\n# file: 'x.bag'\n# timestamp filename\n1305031102.175304 rgb/1305031102.175304.png\n"
SPLIT = "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l\n2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000070.png\n"
COLMAP_CAMERAS = "# Camera list\n1 PINHOLE 64 48 50 50 32 24\n"
COLMAP_IMAGES = ("# Image list\n1 1 0 0 0 0 0 0 1 a.png\n10 20 1\n"
                 "2 1 0 0 0 -0.2 0 0 1 b.png\n12 20 1\n")
COLMAP_POINTS = "# 3D point list\n1 0 0 3 128 128 128 0.5 1 0 2 0\n"


@st.composite
def edited(draw, text: str):
    """`text` as bytes with a few random edits, or now and then random bytes altogether."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=300))
    data = bytearray(text.encode())
    for _ in range(draw(st.integers(1, 6))):
        kind = draw(st.sampled_from(["replace", "insert", "delete", "drop_line", "repeat_line"]))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if kind == "replace" and data:
            data[at] = draw(st.sampled_from(b"0123456789.-+eE :,\n\t#xnaNIf\xff\x00[]{}\""))
        elif kind == "insert":
            data[at:at] = draw(st.sampled_from([b" ", b"nan", b"inf", b"1e999", b"-", b"\n", b"\xc3", b"0" * 30]))
        elif kind == "delete":
            del data[at:at + draw(st.integers(1, 12))]
        else:
            lines = bytes(data).split(b"\n")
            index = draw(st.integers(0, len(lines) - 1))
            lines[index:index + 1] = [] if kind == "drop_line" else [lines[index]] * 2
            data = bytearray(b"\n".join(lines))
    return bytes(data)


def parses_or_raises_own_error(function, *args):
    try:
        function(*args)
    except RmdError:
        pass  # the project's own error: the message names the file


TEXT_PARSERS = {
    "kitti_cam_to_cam": (CAM_TO_CAM, lambda path: kitti_stereo_calibration(read_kitti_calib(path), path)),
    "kitti_velo_to_cam": (VELO_TO_CAM, read_kitti_velo_to_cam),
    "mannequin_clip": (MANNEQUIN, read_mannequin_clip),
    "manifest": (MANIFEST, lambda path: validate_manifest(read_manifest(path), path.parent, check_images=False)),
    "tum_frame_list": (TUM_LIST, read_frame_list),
    "kitti_split": (SPLIT, read_eigen_split),
    "pfm": ("Pf\n3 2\n-1.0\n" + "\x00" * 24, read_pfm),
}


@pytest.mark.parametrize("parser", sorted(TEXT_PARSERS))
@FUZZ
@given(data=st.data())
def test_text_parser(tmp_path, parser, data):
    seed, parse = TEXT_PARSERS[parser]
    path = tmp_path / "input.txt"
    path.write_bytes(data.draw(edited(seed)))
    parses_or_raises_own_error(parse, path)


@pytest.mark.parametrize("which", ["cameras", "images", "points3D"])
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_colmap_text_model(tmp_path, which, data):
    texts = {"cameras": COLMAP_CAMERAS, "images": COLMAP_IMAGES, "points3D": COLMAP_POINTS}
    texts[which] = data.draw(edited(texts[which]))
    for name, text in texts.items():
        (tmp_path / f"{name}.txt").write_bytes(text if isinstance(text, bytes) else text.encode())
    parses_or_raises_own_error(lambda: sparse_views(read_model(tmp_path)))


def test_the_valid_seeds_parse(tmp_path):
    """The unedited inputs are valid, so the fuzzing starts from files that parse."""
    (tmp_path / "c.txt").write_text(CAM_TO_CAM)
    assert kitti_stereo_calibration(read_kitti_calib(tmp_path / "c.txt")).baseline == pytest.approx(0.5327, abs=1e-3)
    (tmp_path / "v.txt").write_text(VELO_TO_CAM)
    assert read_kitti_velo_to_cam(tmp_path / "v.txt").shape == (4, 4)
    (tmp_path / "m.txt").write_text(MANNEQUIN)
    assert len(read_mannequin_clip(tmp_path / "m.txt").timestamps_us) == 2
    (tmp_path / "manifest.json").write_text(MANIFEST)
    assert len(read_manifest(tmp_path / "manifest.json").pairs) == 1
    (tmp_path / "rgb.txt").write_text(TUM_LIST)
    assert len(read_frame_list(tmp_path / "rgb.txt")) == 1
    (tmp_path / "split.txt").write_text(SPLIT)
    assert len(read_eigen_split(tmp_path / "split.txt")) == 2
    (tmp_path / "d.pfm").write_bytes(b"Pf\n3 2\n-1.0\n" + np.zeros(6, "<f4").tobytes())
    assert read_pfm(tmp_path / "d.pfm").shape == (2, 3)
    for name, text in (("cameras", COLMAP_CAMERAS), ("images", COLMAP_IMAGES), ("points3D", COLMAP_POINTS)):
        (tmp_path / f"{name}.txt").write_text(text)
    assert sorted(sparse_views(read_model(tmp_path))) == ["a.png", "b.png"]
