"""Multi-worker training speed-up on one machine: two rmd-train workers on 127.0.0.1, each pinned to
one core (taskset), against one worker on one core, at the same per-replica batch, alternating.

Each run trains --steps steps of a synthetic stereo data set (random encoder, float32, no XLA);
images/s is rmd-train's own rate over the steps after the first (the first traces the step
function). The two-worker run's global batch is twice the one-worker batch, so the per-replica
work is the same and the speed-up is the ratio of images per second.

    python experiments/multi_worker_scaling.py --work=/tmp/scaling
    python experiments/multi_worker_scaling.py --work=/tmp/scaling512 --height=256 --width=512
    python experiments/multi_worker_scaling.py --work=/tmp/scaling --rounds=1 --steps=6   # quick
    python experiments/multi_worker_scaling.py --work=/tmp/scaling512 --height=256 --width=512 \
        --batch_per_replica=6 --independent   # the paper's batch of 12 over two workers; the ceiling
    python experiments/multi_worker_scaling.py --all_reduce_only   # the gradients' all-reduce alone

--independent adds two one-worker runs started together, one per core, which share nothing but the
machine: their summed images/s over one worker's is the speed-up two workers would reach if
communicating cost nothing (what running two jobs at once costs each of them, memory bandwidth and
caches, is in it).

--all_reduce_only times what every step of a two-worker run has to move: one all-reduce of as
many float32 values as the network has trainable weights (32.6 million, 130 MB), between two
processes on 127.0.0.1 pinned to one core each, with nothing else computing.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

from absl import app, flags

from rmd_tf.bench.device import cpu_line
from rmd_tf.synthetic.dataset import write_stereo_dataset

FLAGS = flags.FLAGS
flags.DEFINE_string("work", "", "Folder for the data and the runs (created).")
flags.DEFINE_integer("rounds", 2, "Alternations of (one worker, two workers).")
flags.DEFINE_integer("steps", 12, "Training steps per run (the first is left out of the rate).")
flags.DEFINE_integer("batch_per_replica", 2, "Pairs per replica (the one-worker batch; two workers train twice it).")
flags.DEFINE_integer("height", 128, "Training height.")
flags.DEFINE_integer("width", 256, "Training width.")
flags.DEFINE_bool("independent", False, "Also time two independent one-worker runs at once (one core each, no "
                  "communication): the speed-up two workers would reach if communicating cost nothing.")
flags.DEFINE_bool("all_reduce_only", False, "Time the gradients' all-reduce between two workers alone, no training.")
flags.DEFINE_integer("repeats", 5, "--all_reduce_only: all-reduces timed (after one untimed).")
flags.DEFINE_integer("values", 0, "--all_reduce_only: float32 values per all-reduce; 0: the network's trainable "
                                  "weights at --height x --width.")

_WORKER_VARIABLE = "RMD_SCALING_ALL_REDUCE_WORKER"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _command(manifest: Path, model_dir: Path, batch: int, strategy: str) -> list[str]:
    return ["rmd-train", f"--manifests={manifest}", f"--model_dir={model_dir}", f"--height={FLAGS.height}",
            f"--width={FLAGS.width}", f"--batch_size={batch}", f"--max_steps={FLAGS.steps}", "--encoder_weights=none",
            "--precision=float32", "--checkpoint_every_steps=100000", "--bn_recalibration_batches=0",
            "--summary_every_steps=100000", "--image_summary_every_steps=100000", f"--strategy={strategy}"]


def _rate(stdout: str) -> float:
    result = json.loads(stdout.strip().splitlines()[-1])
    return result["steps_per_second"]


def one_worker(manifest: Path, work: Path) -> float:
    return independent_workers(manifest, work, 1)


def independent_workers(manifest: Path, work: Path, count: int) -> float:
    """Images/s of `count` one-worker runs at once, one core each, summed."""
    runs = [work / f"one_{time.time_ns()}_{core}" for core in range(count)]
    processes = [subprocess.Popen(["taskset", "-c", str(core),
                                   *_command(manifest, run, FLAGS.batch_per_replica, "default")],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for core, run in enumerate(runs)]
    outputs = [p.communicate() for p in processes]
    for run in runs:
        shutil.rmtree(run, ignore_errors=True)
    for process, (_, stderr) in zip(processes, outputs):
        if process.returncode:
            sys.exit(f"one worker failed:\n{stderr[-3000:]}")
    return sum(_rate(stdout) for stdout, _ in outputs) * 2 * FLAGS.batch_per_replica  # two views per pair


def two_workers(manifest: Path, work: Path) -> float:
    run = work / f"two_{time.time_ns()}"
    ports = [_free_port(), _free_port()]
    processes = []
    for index in range(2):
        config = {"cluster": {"worker": [f"127.0.0.1:{p}" for p in ports]}, "task": {"type": "worker", "index": index}}
        env = {**os.environ, "TF_CONFIG": json.dumps(config)}
        command = ["taskset", "-c", str(index), *_command(manifest, run, 2 * FLAGS.batch_per_replica, "multi_worker")]
        processes.append(subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outputs = [p.communicate() for p in processes]
    shutil.rmtree(run, ignore_errors=True)
    if any(p.returncode for p in processes):
        sys.exit(f"two workers failed:\n{outputs[0][1][-3000:]}\n{outputs[1][1][-3000:]}")
    return _rate(outputs[0][0]) * 2 * 2 * FLAGS.batch_per_replica


def all_reduce_worker() -> None:
    """One of the two --all_reduce_only processes (TF_CONFIG set by the parent): prints one JSON line."""
    import tensorflow as tf

    strategy = tf.distribute.MultiWorkerMirroredStrategy()
    values = tf.random.uniform([FLAGS.values])

    def replica():
        return tf.distribute.get_replica_context().all_reduce(tf.distribute.ReduceOp.SUM, values)

    @tf.function
    def all_reduce():
        return strategy.experimental_local_results(strategy.run(replica))[0][0]

    float(all_reduce())
    seconds = []
    for _ in range(FLAGS.repeats):
        start = time.perf_counter()
        float(all_reduce())
        seconds.append(time.perf_counter() - start)
    print(json.dumps({"seconds": seconds}), flush=True)


def all_reduce_only() -> None:
    if not FLAGS.values:
        from rmd_tf.model import build_relative_depthnet

        model = build_relative_depthnet((FLAGS.height, FLAGS.width), None)
        FLAGS.values = sum(int(w.shape.num_elements()) for w in model.trainable_weights)
    ports = [_free_port(), _free_port()]
    processes = []
    for index in range(2):
        config = {"cluster": {"worker": [f"127.0.0.1:{p}" for p in ports]}, "task": {"type": "worker", "index": index}}
        env = {**os.environ, "TF_CONFIG": json.dumps(config), _WORKER_VARIABLE: "1"}
        command = ["taskset", "-c", str(index), sys.executable, __file__, f"--values={FLAGS.values}",
                   f"--repeats={FLAGS.repeats}"]
        processes.append(subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outputs = [p.communicate() for p in processes]
    if any(p.returncode for p in processes):
        sys.exit(f"an all-reduce worker failed:\n{outputs[0][1][-3000:]}\n{outputs[1][1][-3000:]}")
    seconds = json.loads(outputs[0][0].strip().splitlines()[-1])["seconds"]
    print(f"CPU: {cpu_line()}; one all-reduce of {FLAGS.values:,} float32 values ({FLAGS.values * 4 / 1e6:.0f} MB) "
          f"between two workers on 127.0.0.1, one core each: median {statistics.median(seconds):.3g} s "
          f"(each: {', '.join(f'{s:.3g}' for s in seconds)})")


def main(argv) -> None:
    del argv
    if os.environ.get(_WORKER_VARIABLE):
        all_reduce_worker()
        return
    if FLAGS.all_reduce_only:
        all_reduce_only()
        return
    if not FLAGS.work:
        sys.exit("give --work=FOLDER")
    work = Path(FLAGS.work)
    manifest = work / "data" / "manifest.json"
    if not manifest.is_file():
        write_stereo_dataset(work / "data", "indoor", list(range(8)), FLAGS.height, FLAGS.width)
    print(f"CPU: {cpu_line()}; {FLAGS.height}x{FLAGS.width}, {FLAGS.batch_per_replica} pair(s) per replica, "
          f"{FLAGS.steps} steps per run", flush=True)
    extra = " 2 independent runs, 1 core each (img/s) | ceiling |" if FLAGS.independent else ""
    print(f"| round | 1 worker, 1 core (img/s) | 2 workers, 1 core each (img/s) | speed-up |{extra}")
    print("| --- | --- | --- | --- |" + (" --- | --- |" if FLAGS.independent else ""))
    ones, twos, unconnected = [], [], []
    for round_ in range(FLAGS.rounds):
        ones.append(one_worker(manifest, work))
        twos.append(two_workers(manifest, work))
        if FLAGS.independent:
            unconnected.append(independent_workers(manifest, work, 2))
        print(_row(str(round_ + 1), ones[-1], twos[-1], unconnected[-1:]), flush=True)
    print(_row("median", statistics.median(ones), statistics.median(twos),
               [statistics.median(unconnected)] if unconnected else []))


def _row(label: str, one: float, two: float, independent: list[float]) -> str:
    row = f"| {label} | {one:.2f} | {two:.2f} | {two / one:.2f}x |"
    if independent:
        row += f" {independent[0]:.2f} | {independent[0] / one:.2f}x |"
    return row


if __name__ == "__main__":
    app.run(main)
