"""Damaged data never passes as good: every tool's file inputs, damaged, through the real tool.

Each case damages one file of a copy of a small good workspace (`damaged_workspace`: a run
folder with a Relative DepthNet checkpoint, a SavedModel, photos, sparse depth, a manifest, a
folder of each benchmark, a clip) in one way: cut short, random bytes, a valid header with
random bytes after it, or a file of another type. It runs one tool on it as a child process,
offline, the way a user does, and asserts: the exit status is 1 (skipped and counted) or 2
(refused), never 0 (passed as good) nor 4 (a bug of ours); no traceback; the damaged file is
named in the tool's own lines (an exit 1 may name it in its output folder instead: rmd-evaluate's
summary.json or per_image.csv, the preprocessing tools' report.json).

The default suite runs the 22 cases of DEFAULT_CASES (a few seconds each); `-m slow` sweeps
every damage of every input. The tools run as `python -m <module>`, so PYTHONPATH picks the code tested.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from damaged_workspace import DAMAGES, KITTI_DRIVE, KITTI_FRAME, TUM_SEQUENCE, damaged, write_workspace
from test_cli_contract import TOOLS, offline_environment, own_lines

from rmd_tf.cli import BAD_INPUT_EXIT, STOPPED_EXIT

TEXT = ("random", "wrong_type")  # a text file cut short is often a shorter valid one
JSON_TEXT = ("truncated", "random", "wrong_type")
# Random bytes after a header pass as data in formats without checksums (.npy, .pfm, JPEG).
UNCHECKED = ("truncated", "random", "wrong_type")
RAW = ("truncated", "wrong_type")  # a Velodyne scan has no header: random bytes are points
CKPT = "run/checkpoints/ckpt-1"
VARIABLES = "export/variables/variables"
TRAIN = ("--manifests=data/manifest.json", "--height=64", "--width=64", "--encoder_weights=none", "--batch_size=1",
         "--max_steps=1", "--precision=float32")
RESUME = (*TRAIN, "--model_dir=run")
# The fixes of other parts these cases wait for (they fail on HEAD with this part's changes alone).


def evaluate(benchmark: str, *extra: str, model: str = "export") -> tuple[str, ...]:
    options = (f"--tum_sequences={TUM_SEQUENCE}",) if benchmark == "tum" else ()
    return (f"--model={model}", f"--benchmark={benchmark}", f"--data_dir=bench/{benchmark}", "--output_dir=out",
            *options, *extra)


@dataclass(frozen=True)
class Input:
    """A file a tool reads (relative to the workspace), the damages it gets, those of the default suite."""

    tool: str
    target: str
    args: tuple[str, ...]
    damages: tuple[str, ...] = DAMAGES
    default: tuple[str, ...] = ()


INPUTS = (
    # Checkpoints of a run folder: the shared loader (rmd_tf/train/restore.py) and the resume check.
    Input("rmd-export", f"{CKPT}.data-00000-of-00001", ("--model_dir=run", "--output_dir=out"),
          default=("truncated", "random")),
    Input("rmd-export", f"{CKPT}.index", ("--model_dir=run", "--output_dir=out"), default=("random",)),
    Input("rmd-export", "run/checkpoints/checkpoint", ("--model_dir=run", "--output_dir=out"),
          damages=("random", "wrong_type", "names_a_missing_checkpoint"), default=("random", "names_a_missing_checkpoint")),
    Input("rmd-export", "run/flags.json", ("--model_dir=run", "--output_dir=out"), damages=JSON_TEXT),
    Input("rmd-predict", f"{CKPT}.data-00000-of-00001", ("--model=run", "--input=photos/a.png", "--output_dir=out"),
          default=("truncated",)),
    Input("rmd-predict", f"{CKPT}.index", ("--model=run", "--input=photos/a.png", "--output_dir=out")),
    Input("rmd-evaluate", f"{CKPT}.data-00000-of-00001", evaluate("folder", model="run"), default=("truncated",)),
    Input("rmd-evaluate", "run/checkpoints/checkpoint", evaluate("folder", model="run"),
          damages=("random", "names_a_missing_checkpoint")),
    Input("rmd-train", f"{CKPT}.data-00000-of-00001", RESUME, default=("truncated",)),
    Input("rmd-train", f"{CKPT}.index", RESUME),
    Input("rmd-train", "run/checkpoints/checkpoint", RESUME, damages=("random", "names_a_missing_checkpoint"),
          default=("random",)),
    # SavedModels (rmd_tf/export/saved_model.py's loader).
    Input("rmd-predict", "export/saved_model.pb", ("--model=export", "--input=photos/a.png", "--output_dir=out"),
          default=("truncated", "wrong_type")),
    Input("rmd-predict", f"{VARIABLES}.data-00000-of-00001", ("--model=export", "--input=photos/a.png",
                                                             "--output_dir=out"), default=("truncated",)),
    Input("rmd-predict", f"{VARIABLES}.index", ("--model=export", "--input=photos/a.png", "--output_dir=out")),
    Input("rmd-evaluate", f"{VARIABLES}.data-00000-of-00001", evaluate("folder"), default=("random",)),
    # rmd-predict's own inputs (the 'images' part).
    Input("rmd-predict", "photos/a.png", ("--model=export", "--input=photos/a.png", "--output_dir=out"),
          default=("truncated", "wrong_type")),
    Input("rmd-predict", "photos/b.jpg", ("--model=export", "--input=photos", "--output_dir=out"), damages=UNCHECKED,
          default=("truncated",)),
    Input("rmd-predict", "sparse/a.npy", ("--model=export", "--input=photos/a.png", "--output_dir=out",
                                          "--sparse_depth_file=sparse/a.npy"), damages=UNCHECKED,
          default=("truncated",)),
    # ONNX and TFLite models (rmd_tf/export/runtime.py), and a manifest's views (--manifest).
    Input("rmd-predict", "onnx/model.onnx", ("--model=onnx/model.onnx", "--input=photos/a.png", "--output_dir=out"),
          default=("truncated", "random")),
    Input("rmd-predict", "tflite/model.tflite", ("--model=tflite", "--input=photos/a.png", "--output_dir=out"),
          default=("truncated", "random")),
    Input("rmd-predict", "onnx/rmd_tf_export.json", ("--model=onnx", "--input=photos/a.png", "--output_dir=out"),
          damages=JSON_TEXT, default=("random",)),
    Input("rmd-predict", "data/manifest.json", ("--model=onnx", "--manifest=data/manifest.json", "--output_dir=out"),
          damages=JSON_TEXT, default=("truncated",)),
    Input("rmd-predict", "data/indoor_0/images/left.png", ("--model=onnx", "--manifest=data/manifest.json",
                                                           "--output_dir=out"), default=("truncated",)),
    # Benchmark files (rmd_tf/evaluation/benchmarks/).
    Input("rmd-evaluate", "bench/nyu/splits.mat", evaluate("nyu"), default=("garbage_after_header", "wrong_type")),
    Input("rmd-evaluate", "bench/nyu/splits.mat", evaluate("nyu", "--skip_bad"), default=("garbage_after_header",)),
    Input("rmd-evaluate", "bench/nyu/nyu_depth_v2_labeled.mat", evaluate("nyu"), default=("truncated",)),
    Input("rmd-evaluate", "bench/make3d/Gridlaserdata/depth_sph_corr-op1.mat", evaluate("make3d"),
          default=("garbage_after_header",)),
    Input("rmd-evaluate", "bench/make3d/Test134/img-op1.jpg", evaluate("make3d"), damages=UNCHECKED),
    Input("rmd-evaluate", f"bench/tum/{TUM_SEQUENCE}/rgb.txt", evaluate("tum"), damages=TEXT, default=("random",)),
    Input("rmd-evaluate", f"bench/tum/{TUM_SEQUENCE}/depth/1.001000.png", evaluate("tum"), default=("truncated",)),
    Input("rmd-evaluate", "bench/folder/depth/a.npy", evaluate("folder"),
          damages=(*UNCHECKED, "other_aspect_ratio"), default=("truncated", "other_aspect_ratio")),
    Input("rmd-evaluate", "bench/folder/depth/a.npy", evaluate("folder", "--skip_bad"),
          damages=("other_aspect_ratio",), default=("other_aspect_ratio",)),
    Input("rmd-evaluate", "bench/folder/depth/b.png", evaluate("folder")),
    Input("rmd-evaluate", "bench/folder/depth/c.pfm", evaluate("folder"), damages=UNCHECKED),
    Input("rmd-evaluate", "bench/folder/intrinsics.txt", evaluate("folder"), damages=TEXT, default=("random",)),
    Input("rmd-evaluate", "bench/folder/image/a.png", evaluate("folder")),
    Input("rmd-evaluate", "bench/kitti_eigen/eigen_test_files.txt", evaluate("kitti_eigen"), damages=TEXT,
          default=("random",)),
    Input("rmd-evaluate", "bench/kitti_eigen/2011_09_26/calib_cam_to_cam.txt", evaluate("kitti_eigen"),
          damages=TEXT, default=("random",)),
    Input("rmd-evaluate", f"bench/kitti_eigen/{KITTI_DRIVE}/velodyne_points/data/{KITTI_FRAME}.bin",
          evaluate("kitti_eigen"), damages=RAW, default=("truncated",)),
    # Manifests and their images, flag files, preprocessing inputs.
    Input("rmd-train", "data/manifest.json", (*TRAIN, "--model_dir=new_run"), damages=JSON_TEXT, default=("truncated",)),
    Input("rmd-train", "data/indoor_0/images/left.png", (*TRAIN, "--model_dir=new_run")),
    Input("rmd-validate-manifest", "data/manifest.json", ("--manifest=data/manifest.json",), damages=JSON_TEXT,
          default=("random",)),
    Input("rmd-validate-manifest", "data/indoor_0/images/left.png", ("--manifest=data/manifest.json", "--decode"),
          default=("truncated",)),
    Input("rmd-kitti", "bench/kitti_eigen/2011_09_26/calib_cam_to_cam.txt",
          ("--kitti_root=bench/kitti_eigen", "--output_dir=out"), damages=TEXT, default=("random",)),
    Input("rmd-mannequin", "mannequin/clips/clip_a.txt", ("--clips_dir=mannequin/clips",
          "--frames_dir=mannequin/frames", "--output_dir=out", "--poses=released"), damages=TEXT,
          default=("random",)),
    Input("rmd-sfm", "mannequin/frames/clip_a/33366667.png", ("--input_dir=mannequin/frames", "--output_dir=out"),
          default=("wrong_type",)),
    Input("rmd-bench", "flags.txt", ("--flagfile=flags.txt",), damages=TEXT, default=("random",)),
    Input("rmd-demo", "flags.txt", ("--flagfile=flags.txt", "--workspace=demo"), damages=TEXT, default=("random",)),
)


@dataclass(frozen=True)
class Case:
    tool: str
    target: str
    damage: str
    args: tuple[str, ...]

    def id(self) -> str:
        skip = "+skip_bad" if "--skip_bad" in self.args else ""
        return f"{self.tool}{skip}:{self.target}:{self.damage}"


# The default suite's share (the suite's 15-minute budget): every tool once, and each damaged file
# that was once an "unexpected error"; the rest of `default` and every other damage run with -m slow.
DEFAULT_CASES = frozenset({
    "rmd-export:run/checkpoints/ckpt-1.data-00000-of-00001:truncated",
    "rmd-predict:run/checkpoints/ckpt-1.data-00000-of-00001:truncated",
    "rmd-train:run/checkpoints/checkpoint:random",
    "rmd-predict:export/saved_model.pb:truncated",
    "rmd-predict:photos/b.jpg:truncated",
    "rmd-predict:sparse/a.npy:truncated",
    "rmd-predict:onnx/model.onnx:truncated",
    "rmd-predict:tflite/model.tflite:random",
    "rmd-predict:onnx/rmd_tf_export.json:random",
    "rmd-predict:data/manifest.json:truncated",
    "rmd-predict:data/indoor_0/images/left.png:truncated",
    "rmd-evaluate:bench/nyu/splits.mat:garbage_after_header",
    "rmd-evaluate+skip_bad:bench/nyu/splits.mat:garbage_after_header",
    "rmd-evaluate:bench/make3d/Gridlaserdata/depth_sph_corr-op1.mat:garbage_after_header",
    "rmd-evaluate:bench/folder/depth/a.npy:other_aspect_ratio",
    "rmd-train:data/manifest.json:truncated",
    "rmd-validate-manifest:data/indoor_0/images/left.png:truncated",
    "rmd-kitti:bench/kitti_eigen/2011_09_26/calib_cam_to_cam.txt:random",
    "rmd-mannequin:mannequin/clips/clip_a.txt:random",
    "rmd-sfm:mannequin/frames/clip_a/33366667.png:wrong_type",
    "rmd-bench:flags.txt:random",
    "rmd-demo:flags.txt:random",
})


def cases() -> list:
    params = []
    for given in INPUTS:
        for damage in given.damages:
            case = Case(given.tool, given.target, damage, given.args)
            marks = [] if damage in given.default and case.id() in DEFAULT_CASES else [pytest.mark.slow]
            params.append(pytest.param(case, marks=marks, id=case.id()))
    return params


@pytest.fixture(scope="module")
def good_workspace(tmp_path_factory) -> Path:
    return write_workspace(tmp_path_factory.mktemp("good") / "workspace")


def linked_copy(good: Path, folder: Path) -> Path:
    """The good workspace as hard links (no copy of the 100 MB checkpoint); `damaged` replaces a file."""
    shutil.copytree(good, folder, copy_function=os.link, symlinks=True)
    return folder


def run(tool: str, args: tuple[str, ...], workspace: Path) -> subprocess.CompletedProcess:
    home = workspace.parent / "home"
    home.mkdir(exist_ok=True)
    # Offline, but Beam's workers talk gRPC on localhost, which would go to the closed proxy.
    environment = {**offline_environment(home), "no_proxy": "localhost,127.0.0.1", "NO_PROXY": "localhost,127.0.0.1"}
    return subprocess.run([sys.executable, "-m", TOOLS[tool], *args], cwd=workspace, env=environment,
                          capture_output=True, text=True, timeout=600, check=False)


def recorded(workspace: Path) -> str:
    """What a tool that skipped something recorded in --output_dir=out: rmd-evaluate's summary.json and
    per_image.csv files, the preprocessing tools' report.json."""
    out = workspace / "out"
    files = [out / "summary.json", *sorted(out.glob("*/per_image.csv")), out / "report.json"]
    return "\n".join(path.read_text(encoding="utf-8") for path in files if path.is_file())


@pytest.mark.parametrize("case", cases())
def test_a_damaged_file_is_refused_or_skipped_and_named(case, good_workspace, tmp_path):
    workspace = linked_copy(good_workspace, tmp_path / "workspace")
    damaged(workspace / case.target, case.damage)
    done = run(case.tool, case.args, workspace)
    lines = own_lines(done.stderr) + done.stdout.splitlines()
    report = f"exit {done.returncode}\nstdout: {done.stdout[-2000:]}\nstderr: {done.stderr[-4000:]}"
    assert "Traceback" not in done.stdout + done.stderr, report
    assert done.returncode in (STOPPED_EXIT, BAD_INPUT_EXIT), report  # not 0 (passed as good), not 4 (a bug)
    if done.returncode == BAD_INPUT_EXIT:  # refused: one error, the file named in it or in the lines after it
        assert sum(line.startswith("error:") for line in lines) == 1, report
        assert any(case.target in line for line in lines), report
    else:  # skipped and counted: named on the terminal or in the records of the output folder
        named = any(case.target in line for line in lines) or case.target in recorded(workspace)
        assert named, report + "\nrecorded: " + recorded(workspace)[-3000:]


@pytest.mark.parametrize("tool, args", [
    ("rmd-evaluate", ("--model=export", "--benchmark=folder,nyu,make3d,tum,kitti_eigen", "--data_dir=bench",
                      f"--tum_sequences={TUM_SEQUENCE}", "--output_dir=out")),
    ("rmd-predict", ("--model=export", "--input=photos", "--output_dir=out", "--depth_format=npy")),
    ("rmd-predict", ("--model=onnx/model.onnx", "--manifest=data/manifest.json", "--output_dir=out", "--point_cloud")),
    ("rmd-predict", ("--model=tflite", "--input=photos", "--output_dir=out")),
    pytest.param("rmd-export", ("--model_dir=run", "--output_dir=out"), marks=pytest.mark.slow),
    pytest.param("rmd-validate-manifest", ("--manifest=data/manifest.json", "--decode"), marks=pytest.mark.slow),
])
def test_the_good_workspace_passes(tool, args, good_workspace, tmp_path):
    """The control: undamaged, every file reads, so each damage case fails by its damage alone."""
    workspace = linked_copy(good_workspace, tmp_path / "workspace")
    done = run(tool, args, workspace)
    assert done.returncode == 0, f"exit {done.returncode}\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
    if tool == "rmd-evaluate":
        summary = json.loads((workspace / "out" / "summary.json").read_text())
        assert [b["images_failed"] for b in summary["benchmarks"]] == [0] * 5
        assert [b["images_evaluated"] for b in summary["benchmarks"]] == [3, 1, 1, 1, 1]
