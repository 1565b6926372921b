"""Learning curves with and without the scale transform: held-out Abs Rel against the step.

    python experiments/learning_curve.py --workspace=learning_curve            # hours on 2 cores
    python experiments/learning_curve.py --workspace=learning_curve --evaluate_only   # table so far

Data: the demo's workspace (rmd_tf.demo.workspace): synthetic indoor (≈1-10 m) and outdoor
(≈2-150 m) scenes as calibrated stereo rigs (rmd-kitti: metric μ) and as moving-camera sequences
reconstructed by COLMAP (rmd-sfm: each scene in its own units), mixed 1:1, rendered at
--render_height × --render_width (the training size's aspect). Runs: "st" (D = μ·exp(D_rel)) and
"nost" (D = exp(D_rel)), the same seed, steps and settings otherwise, a checkpoint every
--eval_every_steps (batch-norm statistics recomputed for its weights, as rmd-train does for
every checkpoint) and all of them kept.

Each kept checkpoint, and the untrained network (step 0), is scored as `rmd-evaluate
--checkpoint=...` scores it on the held-out synthetic indoor and outdoor scenes (seeds never
trained on) and on the real Middlebury Motorcycle pair, median-scaled as in the paper.

With --parallel (the default) the runs train at the same time, in processes of their own that
share the cores; this process evaluates each new checkpoint while they train. Everything
resumes: a rerun of the same command continues each run from its last checkpoint and evaluates
only checkpoints not yet in the CSV.

Writes into the workspace: curve.csv (`rmd_tf.evaluation.curve`), curve.md (the command and the
tables) and curve.png (Abs Rel against the step, a panel per test set); each run's log is
runs/<run>/train.log.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from absl import app, flags, logging

from rmd_tf import config_flags
from rmd_tf.demo import figures
from rmd_tf.demo.main import (
    CURVE_TITLES,
    DEMO_TRAINING,
    data_size,
    define_data_flags,
    test_benchmarks,
    train_model,
    untrained_module,
)
from rmd_tf.demo.workspace import DataSize, preprocess, write_stereo_rigs, write_videos
from rmd_tf.evaluation import curve
from rmd_tf.fileio import write_text_atomic

FLAGS = flags.FLAGS
RUNS = {"st": True, "nost": False}  # run name -> scale transform
TRAINING_FLAGS = ("height", "width", "batch_size", "learning_rate", "seed")
FIGURE_METRIC = "abs_rel"
SHOWN_METRICS = (("abs_rel", "Abs Rel"), ("rmse", "RMS"), ("delta1", "δ < 1.25"))
POLL_SECONDS = 60


def define_flags() -> None:
    flags.DEFINE_string("workspace", "learning_curve", "Workspace (data, manifests, runs, curve.*); a rerun "
                        "continues in it.")
    flags.DEFINE_integer("steps", 2000, "Training steps of every run (the learning-rate schedule's length).",
                         lower_bound=1)
    flags.DEFINE_integer("eval_every_steps", 200, "Steps between the checkpoints that are evaluated.",
                         lower_bound=1)
    flags.DEFINE_list("runs", list(RUNS), f"Runs to train and evaluate: {', '.join(RUNS)}.")
    config_flags.define_flags(config_flags.override(DEMO_TRAINING, height=128, width=256, batch_size=2),
                              only=TRAINING_FLAGS)
    define_data_flags(DataSize(test_scenes=12, height=192, width=384))
    flags.DEFINE_boolean("parallel", True, "Train the runs at the same time, each in its own process with an "
                         "equal share of the cores (else one after the other in this process).")
    flags.DEFINE_boolean("evaluate_only", False, "Train nothing: evaluate the checkpoints there are and "
                         "write the tables and figure.")
    flags.DEFINE_integer("threads", 0, "TensorFlow threads of this process (0: TensorFlow's default; the "
                         "--parallel runs get the cores divided among them).", lower_bound=0)
    flags.DEFINE_string("train_run", "", "Internal (--parallel): train only this run, then exit.")


def run_config(name: str):
    """The training settings of run `name`."""
    base = config_flags.from_flags(DEMO_TRAINING, FLAGS, only=TRAINING_FLAGS)
    return config_flags.override(
        base, max_steps=FLAGS.steps, max_minutes=0.0, scale_transform=RUNS[name],
        checkpoint_every_steps=FLAGS.eval_every_steps, keep_checkpoints=FLAGS.steps // FLAGS.eval_every_steps + 2,
        summary_every_steps=10, image_summary_every_steps=max(FLAGS.steps, 1))


def run_dir(root: Path, name: str) -> Path:
    return root / "runs" / name


def prepare(root: Path) -> dict:
    """The demo's data at this experiment's size, preprocessed; returns the held-out benchmarks."""
    size = data_size()
    write_stereo_rigs(root, size, FLAGS.seed)
    manifests = preprocess(root, write_videos(root, size, FLAGS.seed))
    assert [manifests["stereo"], manifests["video"]] == training_manifests(root)
    return test_benchmarks(root, size, FLAGS.seed)


def training_manifests(root: Path) -> list[Path]:
    """The stereo and video manifests `prepare` wrote, mixed 1:1 in training."""
    return [root / "manifests" / "stereo" / "manifest.json", root / "manifests" / "video" / "manifest.json"]


def set_threads(count: int) -> None:
    if count:
        import tensorflow as tf  # noqa: PLC0415

        tf.config.threading.set_intra_op_parallelism_threads(count)
        tf.config.threading.set_inter_op_parallelism_threads(count)


def child_command(name: str, threads: int) -> list[str]:
    """This script's command line for training run `name` alone, in a process of its own."""
    keep = [arg for arg in sys.argv[1:] if not arg.startswith(("--train_run", "--threads", "--parallel",
                                                                "--noparallel", "--evaluate_only"))]
    return [sys.executable, str(Path(__file__).resolve()), *keep, f"--train_run={name}", f"--threads={threads}"]


def evaluate(root: Path, benchmarks: dict, names: list[str]) -> list[dict]:
    """Step 0 (the untrained network) and every new checkpoint of each run into curve.csv."""
    csv_path = root / "curve.csv"
    rows = curve.read_curve(csv_path)
    for name in names:
        if not any(r["run"] == name and r["step"] == 0 for r in rows):
            rows += curve.score_rows(name, 0, benchmarks, untrained_module(run_config(name)))
            curve.write_curve(csv_path, rows)
        if run_dir(root, name).is_dir():
            rows = curve.evaluate_checkpoints(run_dir(root, name), benchmarks, name, csv_path,
                                              only_recalibrated=True)
    return rows


def command_line() -> str:
    shown = ("workspace", "steps", "eval_every_steps", "runs", *TRAINING_FLAGS, "stereo_pairs", "sequences",
             "sequence_frames", "test_scenes", "render_height", "render_width")
    values = {f: FLAGS[f].value for f in shown}
    return "python experiments/learning_curve.py " + " ".join(
        f"--{f}={','.join(v) if isinstance(v, list) else v}" for f, v in values.items())


def write_outputs(root: Path, rows: list[dict], benchmarks: dict) -> None:
    titles = {key: benchmark.title for key, benchmark in benchmarks.items()}
    panels = [(f"{CURVE_TITLES.get(key, key)}: Abs Rel (median-scaled)", curve.series(rows, key, FIGURE_METRIC))
              for key in benchmarks if any(r["benchmark"] == key for r in rows)]
    figures.metric_curves(root / "curve.png", panels)
    text = [f"# Learning curves\n\n`{command_line()}`\n",
            f"Held-out test sets: {', '.join(titles[k] for k in benchmarks)}; median-scaled; step 0 is the "
            "untrained network. Runs: st = with the scale transform, nost = without.\n"]
    for metric, label in SHOWN_METRICS:
        text.append(f"## {label}\n\n" + curve.curve_table(rows, metric, CURVE_TITLES, order=[*RUNS, *benchmarks]))
    write_text_atomic(root / "curve.md", "\n".join(text))


def train_parallel(root: Path, names: list[str], benchmarks: dict) -> list[dict]:
    """Trains `names` in processes of their own, evaluating new checkpoints meanwhile."""
    threads = max(1, (os.cpu_count() or 1) // len(names))
    children = {}
    for name in names:
        run_dir(root, name).mkdir(parents=True, exist_ok=True)
        log = open(run_dir(root, name) / "train.log", "a", encoding="utf-8")  # noqa: SIM115  (the child's)
        children[name] = (subprocess.Popen(child_command(name, threads), stdout=log, stderr=subprocess.STDOUT), log)
        logging.info("training %s in process %d (%d threads); log %s", name, children[name][0].pid, threads,
                     log.name)

    def forward(signum, frame):  # a stop reaches the runs, which save a checkpoint and exit
        del frame
        for process, _ in children.values():
            if process.poll() is None:
                process.send_signal(signum)

    previous = {number: signal.signal(number, forward) for number in (signal.SIGTERM, signal.SIGINT)}
    try:
        rows = []
        while True:
            running = [name for name, (process, _) in children.items() if process.poll() is None]
            rows = evaluate(root, benchmarks, names)
            write_outputs(root, rows, benchmarks)
            if not running:
                break
            time.sleep(POLL_SECONDS)
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        for _, log in children.values():
            log.close()
    failed = {name: process.returncode for name, (process, _) in children.items() if process.returncode}
    if failed:
        raise SystemExit(f"[learning_curve] runs that did not finish: {failed} (see runs/<run>/train.log); "
                         "rerun the same command to continue")
    return rows


def main(argv) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    names = list(dict.fromkeys(FLAGS.runs))
    if not names or any(n not in RUNS for n in names):
        raise app.UsageError(f"--runs: choose from {', '.join(RUNS)}")
    set_threads(FLAGS.threads)
    root = Path(FLAGS.workspace)
    if FLAGS.train_run:  # a --parallel run's own process: the data are ready
        result = train_model(run_dir(root, FLAGS.train_run), training_manifests(root), run_config(FLAGS.train_run))
        raise SystemExit(1 if result.get("stopped") else 0)
    benchmarks = prepare(root)
    manifests = training_manifests(root)
    if FLAGS.evaluate_only:
        rows = evaluate(root, benchmarks, names)
    elif FLAGS.parallel and len(names) > 1:
        rows = train_parallel(root, names, benchmarks)
    else:
        for name in names:
            if train_model(run_dir(root, name), manifests, run_config(name)).get("stopped"):
                raise SystemExit(f"[learning_curve] {name}: stopped; rerun the same command to continue")
            rows = evaluate(root, benchmarks, names)
            write_outputs(root, rows, benchmarks)
    write_outputs(root, rows, benchmarks)
    print((root / "curve.md").read_text(encoding="utf-8"))


if __name__ == "__main__":
    define_flags()
    app.run(main)
