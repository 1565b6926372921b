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

`--views_per_sample=2,3` adds runs with 3 views of a scene per sample (each view reconstructed
from the other two, `--multi_view_reduction`), same steps, seed and data, and a table of the
paired differences V=3 − V=2 with the step-time ratio. The moving-camera manifests must then be
version 2 (with views and candidate partners, what rmd-sfm writes now); stereo pairs stay
2 views. For example:

    python experiments/ablation.py --workspace=ablation_views --training_sets=indoor+outdoor \
        --scale_transforms=st --views_per_sample=2,3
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
    flags.DEFINE_list("scale_transforms", ["nost", "st"], "Runs without (nost) and with (st) the scale transform.")
    flags.DEFINE_list("views_per_sample", ["2"], "Views of a scene per sample of the runs (2 = the paper; e.g. "
                      "2,3 adds the V=3 runs and their table).")


def range_manifests(manifests: dict[str, Path], kinds: tuple[str, ...]) -> list[Path]:
    """Per-capture manifests restricted to `kinds`, pairs and (version 2) views, written beside the
    originals so that paths stay valid."""
    out = []
    for path in manifests.values():
        manifest = read_manifest(path)
        records = [r for r in manifest.pairs if any(kind_of(r.image1) == k for k in kinds)]
        # Whole scenes are kept or dropped, so the views' partner positions (per scene) stay valid.
        views = [v for v in manifest.views if any(kind_of(v.image) == k for k in kinds)]
        subset = path.with_name(f"manifest_{'_'.join(kinds)}.json")
        write_manifest(subset, Manifest(manifest.dataset, records, views=views))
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
    if not FLAGS.scale_transforms or set(FLAGS.scale_transforms) - {"st", "nost"}:
        raise app.UsageError("--scale_transforms: choose from st, nost")
    if not all(v.isdigit() and 2 <= int(v) <= 8 for v in FLAGS.views_per_sample) or not FLAGS.views_per_sample:
        raise app.UsageError("--views_per_sample: whole numbers from 2 to 8")
    if len(FLAGS.views_per_sample) > 1 and "2" not in FLAGS.views_per_sample:
        raise app.UsageError("--views_per_sample: include 2, the runs the others are compared with")
    root = Path(FLAGS.workspace)
    size = DataSize(FLAGS.stereo_pairs, FLAGS.sequences, 10, FLAGS.test_scenes)
    write_stereo_rigs(root, size, FLAGS.seed)
    manifests = preprocess(root, write_videos(root, size, FLAGS.seed))
    benchmarks = test_benchmarks(root, size, FLAGS.seed)
    training = config_flags.override(config_flags.from_flags(DEMO_TRAINING, FLAGS, only=TRAINING_FLAGS),
                                     max_steps=FLAGS.steps, max_minutes=0.0)
    results_path = root / "ablation.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    transforms = [{"nost": False, "st": True}[t] for t in FLAGS.scale_transforms]
    views = sorted({int(v) for v in FLAGS.views_per_sample})
    for name in sets:
        training_manifests = range_manifests(manifests, TRAINING_SETS[name])
        for count in views:
            for st in transforms:
                key = run_key(name, st, count)
                run_dir = root / "runs" / (f"{name.replace('+', '_')}_{'st' if st else 'nost'}"
                                           + ("" if count == 2 else f"_v{count}"))
                print(f"[ablation] {key}: training {FLAGS.steps} steps in {run_dir}", flush=True)
                config = config_flags.override(training, scale_transform=st, views_per_sample=count)
                trained = train_model(run_dir, training_manifests, config)
                if trained.get("stopped"):
                    raise SystemExit(f"[ablation] {key}: training was stopped (SIGTERM); rerun the command to continue")
                results[key] = evaluate_run(run_dir, benchmarks)
                if trained.get("steps_per_second"):  # of the steps after the first, checkpoints included
                    results[key]["seconds_per_step"] = 1.0 / trained["steps_per_second"]
                write_text_atomic(results_path, json.dumps(results, indent=1))
                print(f"[ablation] {key}: " + ", ".join(
                    f"{kind} abs_rel {results[key][kind]['mean']['abs_rel']:.3f}" for kind in KINDS), flush=True)
    command = "python experiments/ablation.py " + " ".join(
        f"--{f}={FLAGS[f].value if not isinstance(FLAGS[f].value, list) else ','.join(FLAGS[f].value)}"
        for f in ("workspace", "steps", "height", "width", "batch_size", "learning_rate", "stereo_pairs",
                  "sequences", "test_scenes", "training_sets", "scale_transforms", "views_per_sample", "seed"))
    text = (f"# Ablation in miniature\n\n`{command}`\n\n{FLAGS.test_scenes} held-out scenes per test set; "
            "median-scaled metrics.\n\n")
    if len(transforms) == 2 and 2 in views:
        text += table(results, sets)
    if len(views) > 1:
        text += "\n" + views_table(results, sets, FLAGS.scale_transforms, views)
    write_text_atomic(root / "ablation.md", text)
    print(text)


def run_key(name: str, st: bool, views: int) -> str:
    """The run's key in ablation.json (2 views: the key of the runs from before --views_per_sample)."""
    return f"{name}|{st}" + ("" if views == 2 else f"|V{views}")


def views_table(results: dict, sets: list[str], transforms: list[str], views: list[int]) -> str:
    """Held-out metrics per views-per-sample, the paired differences against V = 2 and the step times."""
    lines = ["Views per sample: the same runs with V views of a scene per sample.", "",
             "| Training set | ST | V | Test set | Abs Rel | RMS | Abs Rel − V2 (± 2 SE) | RMS − V2 (± 2 SE) "
             "| s/step | step time / V2 |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name in sets:
        for transform in transforms:
            st = transform == "st"
            base = results[run_key(name, st, 2)]
            for count in views:
                run = results[run_key(name, st, count)]
                for kind in KINDS:
                    means = [f"{run[kind]['mean'][m]:.3f}" for m, _ in METRICS_SHOWN]
                    if count == 2:
                        differences = ["", ""]
                    else:
                        differences = [f"{m:+.3f} ± {2 * se:.3f}"
                                       for m, se in (paired(run[kind], base[kind], k) for k, _ in METRICS_SHOWN)]
                    seconds, base_seconds = run.get("seconds_per_step"), base.get("seconds_per_step")
                    ratio = f"{seconds / base_seconds:.2f}" if seconds and base_seconds else ""
                    lines.append(f"| {name} | {transform} | {count} | {kind} | {' | '.join(means)} | "
                                 f"{' | '.join(differences)} | {seconds or float('nan'):.2f} | {ratio} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    define_flags()
    app.run(main)
