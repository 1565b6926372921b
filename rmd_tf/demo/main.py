"""`rmd-demo`: the whole pipeline on data that ship with the packages — no download, no GPU.

    rmd-demo                                  # about 10 minutes of training on 2 cores
    rmd-demo --workspace=demo --minutes=30    # longer training, same steps otherwise

1. renders a workspace of synthetic indoor (≈1-10 m) and outdoor (≈2-150 m) scenes: stereo
   pairs (written as KITTI raw rigs) and moving-camera sequences (folders of frames);
2. runs the real preprocessing: `rmd-kitti` (calibrated triangulation) on the rigs and
   `rmd-sfm` (COLMAP) on the sequences, giving μ per image and the view-pair manifests;
3. trains Relative DepthNet with the scale transform on the mixture (stops at --max_steps
   or after --minutes, whichever comes first; a progress line with ETA every 10 s);
4. exports a SavedModel;
5. evaluates it, and the untrained network for reference, on held-out synthetic scenes of
   both ranges and on the real Middlebury Motorcycle pair (median-scaled metrics), and the
   run's other kept checkpoints too: the learning curve (results/curve.csv);
6. writes report.md and figures/ (examples.png, loss.png, curve.png) into the workspace.

Rerunning the same command continues: finished steps are skipped and training resumes from
its last checkpoint. The training flags are rmd-train's (same names and help) with the demo's
defaults (`DEMO_OVERRIDES`); --seed seeds the rendered scenes too.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from absl import flags

from rmd_tf import config_flags
from rmd_tf.cli import Stopped, run_app, stop_signals
from rmd_tf.demo import figures
from rmd_tf.demo.report import CURVE_TITLES, curve_section, report
from rmd_tf.demo.workspace import (
    KINDS,
    DataSize,
    preprocess,
    preprocessing_summary,
    write_stereo_rigs,
    write_test_scenes,
    write_videos,
)
from rmd_tf.errors import InputError
from rmd_tf.evaluation import curve
from rmd_tf.evaluation.benchmarks.folder import Folder
from rmd_tf.evaluation.benchmarks.middlebury import Middlebury
from rmd_tf.evaluation.evaluate import (
    BenchmarkResult,
    evaluate_benchmark,
    serving_predictor,
    write_benchmark_outputs,
)
from rmd_tf.fileio import write_text_atomic
from rmd_tf.run_dir import RunDir
from rmd_tf.train.config import TrainConfig

FLAGS = flags.FLAGS
TRAINING_SUMMARY = "demo_training.json"

# The demo's training: rmd-train's settings with these changes (minutes on 2 cores, no download).
DEMO_OVERRIDES = {
    "height": 96,
    "width": 128,
    "batch_size": 4,
    "max_steps": 2000,
    "max_minutes": 10.0,
    # The paper's 1e-4 is for 25 epochs from ImageNet weights; a short run from scratch learns faster.
    "learning_rate": 1e-3,
    # ImageNet weights need a download; a local .h5/.keras file works (see docs/install.md).
    "encoder_weights": "none",
    # A checkpoint every 50 steps, the last 5 kept (about 0.4 GB each): the report's learning curve.
    "checkpoint_every_steps": 50,
    "keep_checkpoints": 5,
    "summary_every_steps": 5,
    "image_summary_every_steps": 200,
    # A short run: its first step matters more than 3-4% per step (--shared_loss_parts).
    "shared_loss_parts": True,
}
DEMO_TRAINING = config_flags.override(TrainConfig(), **DEMO_OVERRIDES)
# rmd-train's flags the demo has as well (--minutes is its --max_minutes).
TRAINING_FLAGS = ("max_steps", "height", "width", "batch_size", "learning_rate", "encoder_weights", "precision",
                  "seed", "bn_recalibration_batches")
# What the demo's help adds to rmd-train's for the flags whose meaning or default differs here.
TRAINING_NOTES = {
    "learning_rate": "The demo's 1e-3: the paper's 1e-4 is for 25 epochs from ImageNet weights; a short run "
                     "from scratch learns faster.",
    "encoder_weights": "The demo's none: ImageNet weights need a download; a local .h5/.keras file works "
                       "(docs/install.md says how to get them onto an offline machine).",
    "seed": "In the demo it seeds the rendered scenes too.",
}


def define_flags() -> None:
    flags.DEFINE_string("workspace", "rmd_demo", "Workspace folder (created; a rerun continues in it).")
    flags.DEFINE_float("minutes", DEMO_TRAINING.schedule.max_minutes,
                       "Training time limit in minutes (0: until --max_steps).", lower_bound=0.0)
    config_flags.define_flags(DEMO_TRAINING, only=TRAINING_FLAGS, notes=TRAINING_NOTES)
    define_data_flags(DataSize())
    flags.DEFINE_integer("examples", 2, "Test images per range in figures/examples.png.", lower_bound=0)


def define_data_flags(size: DataSize) -> None:
    """The flags of how much synthetic data is rendered, with `size`'s values as defaults."""
    flags.DEFINE_integer("stereo_pairs", size.stereo_pairs, "Stereo pairs per depth range.", lower_bound=1)
    flags.DEFINE_integer("sequences", size.sequences, "Moving-camera sequences per depth range.", lower_bound=1)
    flags.DEFINE_integer("sequence_frames", size.sequence_frames, "Frames per sequence.", lower_bound=2)
    flags.DEFINE_integer("test_scenes", size.test_scenes, "Held-out test scenes per depth range.", lower_bound=1)
    flags.DEFINE_integer("render_height", size.height, "Height of the rendered raw images (preprocessing works "
                         "on them).", lower_bound=32)
    flags.DEFINE_integer("render_width", size.width, "Width of the rendered raw images.", lower_bound=32)


def data_size() -> DataSize:
    """The `DataSize` of the parsed `define_data_flags` flags."""
    return DataSize(FLAGS.stereo_pairs, FLAGS.sequences, FLAGS.sequence_frames, FLAGS.test_scenes,
                    FLAGS.render_height, FLAGS.render_width)


def training_config() -> TrainConfig:
    """The demo's training settings with the values of its command line."""
    config = config_flags.from_flags(DEMO_TRAINING, FLAGS, only=TRAINING_FLAGS)
    return config_flags.override(config, max_minutes=FLAGS.minutes)


def train_model(run_dir: Path, manifests: list[Path], config: TrainConfig,
                weights: list[float] | None = None) -> dict:
    """rmd-train's Trainer with `config` on `manifests` (mixed by `weights`, default equal) in `run_dir`.

    Resumes a cut run; a finished run returns its earlier summary.

    Returns:
        The trainer's result, with "seconds" of training over every call.
    """
    from rmd_tf.train.trainer import Trainer

    config = config_flags.override(config, manifests=[str(m) for m in manifests], model_dir=str(run_dir),
                                   manifest_weights=list(weights or [1.0] * len(manifests)), manifest_mixing="weights")
    summary_path = run_dir / TRAINING_SUMMARY
    start = time.monotonic()
    trainer = Trainer(config)
    result = trainer.run()
    if result["step"] == trainer.start_step and summary_path.is_file():  # finished before: nothing ran now
        return json.loads(summary_path.read_text(encoding="utf-8"))
    previous = json.loads(summary_path.read_text(encoding="utf-8")) if summary_path.is_file() else {}
    result["seconds"] = previous.get("seconds", 0.0) + time.monotonic() - start
    write_text_atomic(summary_path, json.dumps(result, indent=1) + "\n")
    return result


def loss_history(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(steps, total loss) from the run's TensorBoard scalars, sorted by step (last write wins)."""
    import tensorflow as tf  # noqa: PLC0415  (imported by training already; `--help` needs none)

    values = {}
    for events in sorted(RunDir(run_dir).summaries.glob("events.out.tfevents.*")):
        for event in tf.compat.v1.train.summary_iterator(str(events)):
            for value in event.summary.value:
                if value.tag == "loss/loss":
                    values[int(event.step)] = float(tf.make_ndarray(value.tensor))
    steps = np.array(sorted(values), np.float64)
    return steps, np.array([values[int(s)] for s in steps])


def export_model(run_dir: Path, export_dir: Path) -> Path:
    """The run's latest checkpoint as a SavedModel at <export_dir>/step_<N> (reused when present)."""
    from rmd_tf.export.saved_model import export_saved_model
    from rmd_tf.train.restore import load_trained_model

    model, config = load_trained_model(run_dir)
    checkpoint = RunDir(run_dir).latest_checkpoint()
    path = export_dir / f"step_{checkpoint.rsplit('-', 1)[-1]}"
    if not (path / "saved_model.pb").is_file():
        export_saved_model(model, path, config.data.pipeline.height, config.data.pipeline.width,
                           {"model_dir": str(run_dir), "scale_transform": config.loss.scale_transform})
    return path


def untrained_module(config: TrainConfig):
    """The same network before training (same seed and encoder weights), served like an export."""
    import keras

    from rmd_tf.export.saved_model import DepthExport
    from rmd_tf.model import build_relative_depthnet
    from rmd_tf.train.components import encoder_weights

    pipeline = config.data.pipeline
    keras.utils.set_random_seed(pipeline.seed)
    model = build_relative_depthnet((pipeline.height, pipeline.width),
                                    encoder_weights=encoder_weights(config.runtime.encoder_weights))
    return DepthExport(model, pipeline.height, pipeline.width)


def test_benchmarks(root: Path, size: DataSize, seed: int) -> dict:
    folders = write_test_scenes(root, size, seed)
    benchmarks = {}
    for kind in KINDS:
        benchmark = Folder(folders[kind])
        benchmark.key, benchmark.title = f"synthetic_{kind}", f"Held-out synthetic {kind} scenes"
        benchmarks[benchmark.key] = benchmark
    benchmarks["middlebury"] = Middlebury()
    return benchmarks


def evaluate_all(benchmarks: dict, module, output_dir: Path) -> list[BenchmarkResult]:
    results = []
    for benchmark in benchmarks.values():
        result = evaluate_benchmark(benchmark, serving_predictor(module), batch_size=8)
        write_benchmark_outputs(result, output_dir)
        results.append(result)
    return results


def example_rows(benchmarks: dict, module, per_range: int) -> list:
    rows = []
    for key, benchmark in benchmarks.items():
        names = benchmark.names()[: 1 if key == "middlebury" else per_range]
        for name in names:
            sample = benchmark.load(name)
            depth = serving_predictor(module)(sample.image[None])[0]
            rows.append((name, sample.image, depth, sample.depth, sample.mask & (sample.depth > 0)))
    return rows


def learning_curve(run_dir: Path, benchmarks: dict, csv_path: Path, step: int,
                   trained: list[BenchmarkResult], untrained: list[BenchmarkResult]) -> list[dict]:
    """Abs Rel and the rest at step 0 (untrained), at each other kept checkpoint and at the end
    (`step`, the export's results), into `csv_path`."""
    rows = [r for r in curve.read_curve(csv_path) if r["step"] not in (0, step)]
    rows += curve.result_rows("demo", 0, untrained) + curve.result_rows("demo", step, trained)
    curve.write_curve(csv_path, rows)
    return curve.evaluate_checkpoints(run_dir, benchmarks, "demo", csv_path)


def main(argv) -> int:
    if len(argv) > 1:
        raise InputError(f"unexpected arguments: {argv[1:]}")
    config = training_config()  # checked before anything is rendered or written
    if config.runtime.encoder_weights.lower() == "imagenet":  # offline: refused now, not after rendering
        from rmd_tf.model.encoder import check_imagenet_weights  # noqa: PLC0415  (TensorFlow)

        check_imagenet_weights()
    # SIGTERM or Ctrl-C: every stage writes its outputs before marking itself done, so a stop
    # anywhere keeps the finished stages (training saves a checkpoint) and a rerun goes on.
    with stop_signals():
        try:
            return run_demo(config)
        except Stopped as stop:
            print(f"[rmd-demo] stopped by {stop.signal_name}; finished stages are kept: rerun the same "
                  "command to continue", file=sys.stderr, flush=True)
            return 1


def run_demo(config: TrainConfig) -> int:
    """The demo's stages (module docstring), each skipped when a previous run finished it."""
    size = data_size()
    root = Path(FLAGS.workspace)
    root.mkdir(parents=True, exist_ok=True)
    timings, clock = {}, time.monotonic()

    def lap(stage: str):
        nonlocal clock
        now = time.monotonic()
        timings[stage] = now - clock
        clock = now
        print(f"[rmd-demo] {stage}: done in {timings[stage]:.0f} s", flush=True)

    print(f"[rmd-demo] workspace {root.resolve()}", flush=True)
    data = {"stereo": write_stereo_rigs(root, size, FLAGS.seed), "video": write_videos(root, size, FLAGS.seed)}
    benchmarks = test_benchmarks(root, size, FLAGS.seed)
    lap("render synthetic data")
    manifests = preprocess(root, data["video"])
    preprocessing = preprocessing_summary(root)
    lap("preprocess (rmd-kitti, rmd-sfm)")
    schedule = config.schedule
    print(f"[rmd-demo] training for at most {schedule.max_minutes:g} min / {schedule.max_steps} steps", flush=True)
    run_dir = root / "runs" / "demo"
    training = train_model(run_dir, [manifests["stereo"], manifests["video"]], config)
    if training.get("stopped"):
        print(f"[rmd-demo] training was stopped by {training.get('stopped_by', 'a signal')} at step "
              f"{training['step']}; its checkpoint is saved: rerun the same command to continue", flush=True)
        return 1
    lap("train")
    export = export_model(run_dir, root / "exports" / "demo")
    lap("export")
    import tensorflow as tf  # noqa: PLC0415  (imported by training already; `--help` needs none)

    module = tf.saved_model.load(str(export))
    untrained = untrained_module(config)
    trained_results = evaluate_all(benchmarks, module, root / "results" / "trained")
    untrained_results = evaluate_all(benchmarks, untrained, root / "results" / "untrained")
    curve_rows = learning_curve(run_dir, benchmarks, root / "results" / "curve.csv", training["step"],
                                trained_results, untrained_results)
    summary = {
        "trained": {r.key: r.mean for r in trained_results},
        "untrained": {r.key: r.mean for r in untrained_results},
        "training": {k: v for k, v in training.items() if k != "checkpoint"},
        "export": str(export),
        "curve": {key: dict(zip(*curve.series(curve_rows, key)["demo"])) for key in benchmarks},
    }
    write_text_atomic(root / "results" / "summary.json", json.dumps(summary, indent=1) + "\n")
    lap("evaluate")
    (root / "figures").mkdir(exist_ok=True)
    figures.example_grid(root / "figures" / "examples.png", example_rows(benchmarks, module, FLAGS.examples))
    figures.loss_curve(root / "figures" / "loss.png", *loss_history(run_dir))
    figures.metric_curves(root / "figures" / "curve.png",
                          [(f"{CURVE_TITLES.get(key, key)}: Abs Rel (median-scaled)", curve.series(curve_rows, key))
                           for key in benchmarks])
    lap("figures")
    write_text_atomic(root / "report.md", report(root, timings, data, preprocessing, training, export,
                                                 trained_results, untrained_results, config,
                                                 curve_section(curve_rows, benchmarks)))
    print(f"[rmd-demo] report:      {root / 'report.md'}")
    print(f"[rmd-demo] figures:     {root / 'figures'}")
    print(f"[rmd-demo] SavedModel:  {export}")
    print(f"[rmd-demo] results:     {root / 'results'} (per-image CSV, summary.json)")
    for trained_result, untrained_result in zip(trained_results, untrained_results):
        print(f"[rmd-demo] {trained_result.title}: abs_rel {trained_result.mean['abs_rel']:.3f} "
              f"(untrained {untrained_result.mean['abs_rel']:.3f})")
    return 0


def run() -> None:
    """Console entry point `rmd-demo`."""
    run_app(main, define_flags)


if __name__ == "__main__":
    run()
