"""Evaluate one or more models on every benchmark found under a data root; assemble the paper's tables.

    python experiments/evaluate_all.py --data_root=/data/benchmarks --output_dir=eval \
        --model=MC+KITTI=workspace/exports/mc_kitti_st --model=KITTI=workspace/exports/kitti_st

Each --model is LABEL=PATH (a SavedModel or a training run folder); LABEL is the
training-set column of its row. The benchmarks are found by these folder names
under --data_root (anything missing is left out and listed):

    kitti/    KITTI raw root with eigen_test_files.txt (or test_files.txt); a gt_depths.npz
              there is used as the ground-truth cache (written on first use)
    make3d/   Test134/ and Gridlaserdata/
    nyu/      nyu_depth_v2_labeled.mat and splits.mat
    tum/      rgbd_dataset_freiburg*/ sequences (the dynamic-objects ones by default)
    folder/   image/ and depth/ (your own data, see rmd_tf.evaluation.benchmarks.folder)

Middlebury Motorcycle (built in) is always evaluated. Each model is run by
`rmd-evaluate` into <output_dir>/<LABEL>/; then <output_dir>/comparison.md puts
every model's row into each benchmark's paper table.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

from absl import app, flags

from rmd_tf.evaluation.tables import paper_style_table
from rmd_tf.fileio import write_text_atomic

FLAGS = flags.FLAGS
def define_flags() -> None:
    flags.DEFINE_string("data_root", "", "Folder holding kitti/, make3d/, nyu/, tum/, folder/ (any subset).")
    flags.DEFINE_multi_string("model", [], "LABEL=PATH of a SavedModel or run folder; repeat for several models.")
    flags.DEFINE_string("output_dir", None, "Per-model results go to <output_dir>/<LABEL>/, tables to comparison.md.")
    flags.DEFINE_boolean("skip_bad", True, "Evaluate what can be read; record the rest.")
    flags.DEFINE_integer("batch_size", 8, "Images per inference batch.")
    flags.DEFINE_integer("limit", 0, "Images per benchmark (0: all), for a quick look.")
    flags.DEFINE_boolean("resume", False, "Pass --resume to each rmd-evaluate: keep the benchmarks an earlier "
                         "run of the same job finished (after a stop, or to add a model or a benchmark).")
    flags.mark_flags_as_required(["output_dir"])


DETECTORS = {
    "kitti_eigen": ("kitti", lambda d: (d / "eigen_test_files.txt").is_file() or (d / "test_files.txt").is_file()),
    "make3d": ("make3d", lambda d: (d / "Test134").is_dir()),
    "nyu": ("nyu", lambda d: (d / "nyu_depth_v2_labeled.mat").is_file()),
    "tum": ("tum", lambda d: any(d.glob("rgbd_dataset_freiburg*"))),
    "folder": ("folder", lambda d: (d / "image").is_dir() and (d / "depth").is_dir()),
}


def found_benchmarks(root: Path | None) -> tuple[list[str], list[str], list[str]]:
    """(benchmark keys, their data folders, a line per benchmark not found)."""
    keys, folders, missing = [], [], []
    for key, (name, present) in DETECTORS.items():
        folder = root / name if root else None
        if folder is not None and folder.is_dir() and present(folder):
            keys.append(key)
            folders.append(str(folder))
        else:
            missing.append(f"{key}: no {name}/ with its files under {root}")
    return [*keys, "middlebury"], folders, missing


def parse_models(specs: list[str]) -> list[tuple[str, str]]:
    models = []
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise app.UsageError(f"--model must be LABEL=PATH, got {spec!r}")
        models.append((label, path))
    if not models:
        raise app.UsageError("give at least one --model=LABEL=PATH")
    return models


def evaluate_model(label: str, path: str, keys: list[str], folders: list[str], output: Path) -> dict:
    command = [sys.executable, "-m", "rmd_tf.evaluation.main", f"--model={path}",
               f"--benchmark={','.join(keys)}", f"--output_dir={output}", f"--training_set={label}",
               f"--batch_size={FLAGS.batch_size}", f"--limit={FLAGS.limit}",
               "--skip_bad" if FLAGS.skip_bad else "--noskip_bad", "--resume" if FLAGS.resume else "--noresume"]
    if folders:
        command.append(f"--data_dir={','.join(folders)}")
    if "kitti_eigen" in keys:
        command.append(f"--kitti_gt_cache={Path(folders[keys.index('kitti_eigen')]) / 'gt_depths.npz'}")
    print(f"[{label}] {' '.join(command[1:])}", flush=True)
    returned = subprocess.run(command, check=False)
    summary_path = output / "summary.json"
    if returned.returncode not in (0, 1) or not summary_path.is_file():
        raise SystemExit(f"[{label}] rmd-evaluate failed (exit {returned.returncode}); see its output above")
    return json.loads(summary_path.read_text(encoding="utf-8"))


def main(argv) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    models = parse_models(FLAGS.model)
    output_dir = Path(FLAGS.output_dir)
    keys, folders, missing = found_benchmarks(Path(FLAGS.data_root) if FLAGS.data_root else None)
    for line in missing:
        print(f"not found: {line}")
    summaries = {label: evaluate_model(label, path, keys, folders, output_dir / re.sub(r"[^\w.+-]", "_", label))
                 for label, path in models}
    sections = ["# Comparison with the paper's tables", "",
                "Bold rows: models evaluated here (training-set column = the model's label).", ""]
    for key in keys:
        entries, title = [], key
        for label, summary in summaries.items():
            for bench in summary["benchmarks"]:
                if bench["benchmark"] == key:
                    title = bench["title"]
                    entries.append(("rmd_tf", "Pose", label, bench["metrics"]))
        if entries:
            sections.append(paper_style_table(key, title, entries))
    sections += [f"- not found: {line}" for line in missing]
    write_text_atomic(output_dir / "comparison.md", "\n".join(sections) + "\n")
    print(f"tables in {output_dir / 'comparison.md'}")


if __name__ == "__main__":
    define_flags()
    app.run(main)
