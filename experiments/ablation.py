"""The paper's ablation (Table 3) in miniature: with and without the scale transform, per training range.

    python experiments/ablation.py --workspace=ablation --steps=600

Data: the demo's workspace (rmd_tf.demo.workspace): synthetic indoor (≈1-10 m) and outdoor
(≈2-150 m) scenes as calibrated stereo pairs (metric μ and baseline, like KITTI) and as
moving-camera sequences reconstructed by COLMAP (each scene in its own arbitrary units, like
the Mannequin Challenge). Training sets: indoor alone, outdoor alone and both mixed 1:1,
each with the scale transform (D = μ·exp(D_rel)) and without (D = exp(D_rel)), all with the
same steps, seed and settings. Test sets: held-out indoor and outdoor scenes (seeds never
trained on), median-scaled as in the paper.

Writes <workspace>/ablation.md (the table, shaped like the paper's Table 3, plus for each
training set the per-image paired difference ST − w/o ST with ±2 standard errors) and
ablation.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from absl import app, flags

from rmd_tf import config_flags
from rmd_tf.data.manifest import Manifest, read_manifest, write_manifest
from rmd_tf.demo.main import DEMO_TRAINING, test_benchmarks, train_model
from rmd_tf.demo.workspace import (
    KINDS,
    DataSize,
    preprocess,
    write_stereo_rigs,
    write_videos,
)
from rmd_tf.evaluation.evaluate import evaluate_benchmark, serving_predictor
from rmd_tf.fileio import write_text_atomic

FLAGS = flags.FLAGS
TRAINING_SETS = {"indoor": ("indoor",), "outdoor": ("outdoor",), "indoor+outdoor": ("indoor", "outdoor")}
METRICS_SHOWN = (("abs_rel", "Abs Rel"), ("rmse", "RMS"))
# rmd-train's flags the ablation has as well, with the demo's defaults.
TRAINING_FLAGS = ("height", "width", "batch_size", "learning_rate", "seed")


def define_flags() -> None:
    flags.DEFINE_string("workspace", "ablation", "Workspace (data, manifests, runs, the table).")
    flags.DEFINE_integer("steps", 600, "Training steps of every run.")
    config_flags.define_flags(DEMO_TRAINING, only=TRAINING_FLAGS)
    flags.DEFINE_integer("stereo_pairs", 24, "Stereo pairs per range.")
    flags.DEFINE_integer("sequences", 3, "Sequences per range.")
    flags.DEFINE_integer("test_scenes", 12, "Held-out test scenes per range.")
    flags.DEFINE_list("training_sets", list(TRAINING_SETS), "Training sets to run.")


def range_manifests(manifests: dict[str, Path], kinds: tuple[str, ...]) -> list[Path]:
    """Per-capture manifests restricted to `kinds` (written beside the originals, so paths stay valid)."""
    out = []
    for path in manifests.values():
        manifest = read_manifest(path)
        records = [r for r in manifest.pairs if any(kind_of(r.image1) == k for k in kinds)]
        subset = path.with_name(f"manifest_{'_'.join(kinds)}.json")
        write_manifest(subset, Manifest(manifest.dataset, records))
        out.append(subset)
    return out


def kind_of(image_path: str) -> str:
    from rmd_tf.demo.workspace import RIG_DATES

    if RIG_DATES["indoor"] in image_path or "/indoor_" in image_path:
        return "indoor"
    return "outdoor"


def evaluate_run(run_dir: Path, benchmarks: dict) -> dict:
    from rmd_tf.export.saved_model import DepthExport
    from rmd_tf.train.restore import load_trained_model

    model, config = load_trained_model(run_dir)
    module = DepthExport(model, config.data.pipeline.height, config.data.pipeline.width)
    scores = {}
    for kind in KINDS:
        result = evaluate_benchmark(benchmarks[f"synthetic_{kind}"], serving_predictor(module), batch_size=8)
        scores[kind] = {"mean": result.mean, "per_image": {s.name: s.metrics for s in result.scores}}
    return scores


def paired(st: dict, nost: dict, metric: str) -> tuple[float, float]:
    """Mean and standard error of the per-image difference ST − w/o ST."""
    names = sorted(st["per_image"])
    diff = np.array([st["per_image"][n][metric] - nost["per_image"][n][metric] for n in names])
    return float(diff.mean()), float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else float("nan")


def table(results: dict, sets: list[str]) -> str:
    header = "| Test set | Error | " + " | ".join(f"{s} w/o ST | {s} ST" for s in sets) + " |"
    lines = [header, "| --- | --- | " + " | ".join("---" for _ in range(2 * len(sets))) + " |"]
    for kind in KINDS:
        for metric, label in METRICS_SHOWN:
            cells = []
            for name in sets:
                for st in (False, True):
                    cells.append(f"{results[f'{name}|{st}'][kind]['mean'][metric]:.3f}")
            lines.append(f"| {kind} | {label} | " + " | ".join(cells) + " |")
    lines += ["", "Paired per-image difference ST − w/o ST (mean ± 2 SE; negative: ST better):", "",
              "| Training set | Test set | Abs Rel | RMS |", "| --- | --- | --- | --- |"]
    for name in sets:
        for kind in KINDS:
            st, nost = results[f"{name}|True"][kind], results[f"{name}|False"][kind]
            cells = [f"{m:+.3f} ± {2 * se:.3f}" for m, se in (paired(st, nost, k) for k, _ in METRICS_SHOWN)]
            lines.append(f"| {name} | {kind} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    sets = [s for s in FLAGS.training_sets if s in TRAINING_SETS]
    if len(sets) != len(FLAGS.training_sets):
        raise app.UsageError(f"--training_sets: choose from {', '.join(TRAINING_SETS)}")
    root = Path(FLAGS.workspace)
    size = DataSize(FLAGS.stereo_pairs, FLAGS.sequences, 10, FLAGS.test_scenes)
    write_stereo_rigs(root, size, FLAGS.seed)
    manifests = preprocess(root, write_videos(root, size, FLAGS.seed))
    benchmarks = test_benchmarks(root, size, FLAGS.seed)
    training = config_flags.override(config_flags.from_flags(DEMO_TRAINING, FLAGS, only=TRAINING_FLAGS),
                                     max_steps=FLAGS.steps, max_minutes=0.0)
    results_path = root / "ablation.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    for name in sets:
        training_manifests = range_manifests(manifests, TRAINING_SETS[name])
        for st in (False, True):
            key = f"{name}|{st}"
            run_dir = root / "runs" / f"{name.replace('+', '_')}_{'st' if st else 'nost'}"
            print(f"[ablation] {key}: training {FLAGS.steps} steps in {run_dir}", flush=True)
            config = config_flags.override(training, scale_transform=st)
            if train_model(run_dir, training_manifests, config).get("stopped"):
                raise SystemExit(f"[ablation] {key}: training was stopped (SIGTERM); rerun the command to continue")
            results[key] = evaluate_run(run_dir, benchmarks)
            write_text_atomic(results_path, json.dumps(results, indent=1))
            print(f"[ablation] {key}: " + ", ".join(
                f"{kind} abs_rel {results[key][kind]['mean']['abs_rel']:.3f}" for kind in KINDS), flush=True)
    command = "python experiments/ablation.py " + " ".join(
        f"--{f}={FLAGS[f].value if not isinstance(FLAGS[f].value, list) else ','.join(FLAGS[f].value)}"
        for f in ("workspace", "steps", "height", "width", "batch_size", "learning_rate", "stereo_pairs",
                  "sequences", "test_scenes", "training_sets", "seed"))
    text = (f"# Ablation in miniature\n\n`{command}`\n\n{FLAGS.test_scenes} held-out scenes per test set; "
            "median-scaled metrics.\n\n" + table(results, sets))
    write_text_atomic(root / "ablation.md", text)
    print(text)


if __name__ == "__main__":
    define_flags()
    app.run(main)
