"""Guards of the video preprocessing (#30): rmd-mannequin refuses a clip COLMAP registered only in part,
as rmd-sfm does, and a rerun with a setting that changes a scene's result redoes that scene."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from rmd_tf import synthetic


def run_mannequin(clips, frames, out, *args):
    command = [sys.executable, "-m", "preprocess.mannequin", f"--clips_dir={clips}", f"--frames_dir={frames}",
               f"--output_dir={out}", "--num_workers=0", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    root = tmp_path_factory.mktemp("clip")
    sequence = synthetic.render_sequence("indoor", 5, num_frames=8, height=240, width=320)
    synthetic.write_mannequin_clip(root / "clips", root / "frames", "clip_a", sequence)
    return root / "clips", root / "frames"


def test_a_clip_colmap_registers_in_part_fails_as_in_rmd_sfm(tmp_path, clip):
    clips, frames = clip
    partial = tmp_path / "frames"
    sequence = synthetic.render_sequence("indoor", 8, num_frames=10, height=240, width=320)
    synthetic.write_mannequin_clip(clips.parent / "partial_clips", partial, "clip_b", sequence)
    for index in range(3, 10):  # texture-less: nothing to register; 3 of 10 frames at most
        synthetic.write_png(partial / "clip_b" / f"{index * synthetic.MANNEQUIN_FRAME_INTERVAL_US}.png",
                            np.full((240, 320, 3), 0.5))
    out = tmp_path / "mc"
    result = run_mannequin(clips.parent / "partial_clips", partial, out, "--min_registered_fraction=0.5")
    assert result.returncode == 1, result.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    reason = report["scenes_failed"]["clip_b"]
    assert re.fullmatch(r"COLMAP registered (no images|only [0-3] of 10 images)", reason), reason  # 3 when measured
    assert report["manifest"] is None and not (out / "manifest.json").exists()


def test_a_rerun_with_a_setting_changed_redoes_the_scene_and_one_with_the_same_keeps_it(tmp_path, clip):
    clips, frames = clip
    out = tmp_path / "mc"
    result_file = out / "scenes" / "clip_a" / "result.json"
    first = run_mannequin(clips, frames, out, "--poses=released")
    assert first.returncode == 0, first.stderr[-2000:]
    recorded = json.loads(result_file.read_text())["settings"]
    assert recorded["poses"] == "released" and recorded["triangulation_gap"] == 2 and "full_sfm" not in recorded
    assert not {"output_dir", "clips_dir", "frames_dir", "num_workers"} & set(recorded)  # where and how, not what
    before = result_file.stat().st_mtime_ns

    same = run_mannequin(clips, frames, out, "--nofull_sfm")  # the old spelling of --poses=released
    assert "clip_a: finished before, skipped" in same.stderr and result_file.stat().st_mtime_ns == before

    changed = run_mannequin(clips, frames, out, "--poses=released", "--triangulation_gap=3")
    assert changed.returncode == 0, changed.stderr[-2000:]
    assert "clip_a: redone, made with other settings: --triangulation_gap was 2, now 3" in changed.stderr
    assert json.loads(result_file.read_text())["settings"]["triangulation_gap"] == 3

    data = json.loads(result_file.read_text())
    del data["settings"]  # as a result.json written before settings were recorded
    result_file.write_text(json.dumps(data))
    old = run_mannequin(clips, frames, out, "--poses=released", "--triangulation_gap=4")
    assert "1 unit(s) finished before result.json recorded its settings, kept as they are" in old.stderr
    assert "clip_a: finished before, skipped" in old.stderr
