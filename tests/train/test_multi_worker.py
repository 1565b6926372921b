"""Two `rmd-train --strategy=multi_worker` processes on 127.0.0.1 (TF_CONFIG, free ports), against one
process with the same global batch: the same losses and weights, only the chief's files, a stop
signal to either worker, a worker that dies, and resuming.

Slow (ResNet50 traced in every process; about 10-15 minutes on 2 cores):
    python -m pytest -m slow tests/train/test_multi_worker.py
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import tensorflow as tf

from rmd_tf.synthetic.dataset import write_stereo_dataset

pytestmark = pytest.mark.slow

STEPS = 6
ONE_PROCESS = ["--strategy=mirrored", "--logical_cpu_devices=2"]
FLAGS = ["--height=64", "--width=128", "--batch_size=2", f"--max_steps={STEPS}", "--checkpoint_every_steps=2",
         "--bn_recalibration_batches=1", "--checkpoint_bn_recalibration_batches=1", "--encoder_weights=none",
         "--precision=float32", "--loss_jit_compile=false", "--learning_rate=1e-3", "--log_every_seconds=0",
         "--summary_every_steps=1", "--image_summary_every_steps=1000"]
# The one-process run with the same global batch is --strategy=mirrored over two logical CPUs: the
# same two replicas of one pair each, the same synchronised batch norm and gradient sums, in one
# process instead of two. Measured here, the two-worker run equals it bit for bit (losses and
# weights after 3 steps); the bounds allow for a reduction order that changes between machines.
# (Against ONE device the replicas' arithmetic differs: there the first step's loss agrees to 1e-4
# and Adam amplifies the difference over the steps; docs/training.md gives the numbers.)
LOSS_TOLERANCE = 1e-6
RELATIVE_TOLERANCE = 1e-5


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_workers(manifest, model_dir, temp, extra=()):
    ports = [free_port(), free_port()]
    processes = []
    for index in range(2):
        config = {"cluster": {"worker": [f"127.0.0.1:{p}" for p in ports]}, "task": {"type": "worker", "index": index}}
        env = {**os.environ, "TF_CONFIG": json.dumps(config), "TMPDIR": str(temp), "TF_CPP_MIN_LOG_LEVEL": "2",
               "OMP_NUM_THREADS": "1"}
        command = [sys.executable, "-m", "rmd_tf.train.main", f"--manifests={manifest}", f"--model_dir={model_dir}",
                   "--strategy=multi_worker", *FLAGS, *extra]
        processes.append(subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    return processes


def finish(processes, timeout=900):
    results = []
    for process in processes:
        out, err = process.communicate(timeout=timeout)
        results.append((process.returncode, out, err))
    return results


def wait_for(path, processes, timeout=900):
    start = time.monotonic()
    while not os.path.exists(path):
        assert all(p.poll() is None for p in processes), "a worker ended before " + str(path)
        assert time.monotonic() - start < timeout, f"no {path} after {timeout} s"
        time.sleep(0.2)


class Weights:
    """The network's variables at a checkpoint, read through the network itself (a training
    checkpoint saves a trained variable under the optimizer's path; the object graph finds it)."""

    def __init__(self):
        import keras  # noqa: PLC0415

        from rmd_tf.model import build_relative_depthnet  # noqa: PLC0415

        keras.utils.set_random_seed(0)  # as the trainer does with --seed=0: the start of every run here
        self.model = build_relative_depthnet((64, 128), None)
        self.initial = self._values()
        self.trained = [not ("moving_mean" in w.path or "moving_variance" in w.path) for w in self.model.weights]

    def _values(self) -> list:
        return [w.numpy() for w in self.model.weights]

    def at(self, prefix) -> list:
        tf.train.Checkpoint(model=self.model).restore(str(prefix)).expect_partial()
        return self._values()

    def relative_difference(self, a: list, b: list) -> float:
        """|a - b| over the trained variables, relative to how far training moved a from the start."""
        pick = [i for i, trained in enumerate(self.trained) if trained]
        moved = np.sqrt(sum(float(np.sum((a[i] - self.initial[i]) ** 2)) for i in pick))
        return np.sqrt(sum(float(np.sum((a[i] - b[i]) ** 2)) for i in pick)) / moved


def losses(run) -> list[float]:
    """loss/loss per step from the run's TensorBoard events."""
    found = {}
    for path in sorted((run / "train").glob("events.out.tfevents.*")):
        for event in tf.compat.v1.train.summary_iterator(str(path)):
            for value in event.summary.value:
                if value.tag == "loss/loss":
                    found[event.step] = float(tf.make_ndarray(value.tensor))
    return [found[step] for step in sorted(found)]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("multi_worker")
    manifest = write_stereo_dataset(root / "data", "indoor", [0, 1, 2, 3], 64, 128)
    temp = root / "tmp"
    temp.mkdir()
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"}
    single = subprocess.run([sys.executable, "-m", "rmd_tf.train.main", f"--manifests={manifest}",
                             f"--model_dir={root / 'single'}", *FLAGS, *ONE_PROCESS], env=env, capture_output=True,
                            text=True, timeout=900)
    assert single.returncode == 0, single.stderr[-3000:]
    two = finish(start_workers(manifest, root / "two", temp))
    return {"root": root, "manifest": manifest, "temp": temp, "single": single, "two": two, "weights": Weights()}


def test_two_workers_train_as_one_process_with_the_same_global_batch(setup):
    for status, _, err in setup["two"]:
        assert status == 0, err[-3000:]
    chief, other = (json.loads(out.strip().splitlines()[-1]) for _, out, _ in setup["two"])
    assert other["loss"] == chief["loss"] and chief["step"] == other["step"] == STEPS
    root = setup["root"]
    one, two = losses(root / "single"), losses(root / "two")
    assert len(one) == len(two) == STEPS
    assert two == pytest.approx(one, rel=LOSS_TOLERANCE)
    weights = setup["weights"]
    final_single, final_two = (weights.at(root / f"{run}/checkpoints/ckpt-{STEPS}") for run in ("single", "two"))
    assert weights.relative_difference(final_two, final_single) < RELATIVE_TOLERANCE


def test_only_the_chief_writes_the_run_folder(setup):
    root = setup["root"] / "two"
    assert len(list((root / "train").glob("events.out.tfevents.*"))) == 1
    assert not [p for p in root.rglob("*") if "_temp" in p.name]
    assert (root / "serving/serving.json").is_file() and (root / "flags.json").is_file()
    assert not list(setup["temp"].glob("rmd-train-*")), "a worker's temporary folder was left behind"
    chief_err, other_err = setup["two"][0][2], setup["two"][1][2]
    assert "step 6/6" in chief_err and "step 6/6" not in other_err  # the progress line: the chief's alone


def test_a_stop_signal_to_one_worker_stops_both_with_the_chiefs_checkpoint_and_a_dead_worker_stops_the_other(setup):
    root, manifest, temp = setup["root"], setup["manifest"], setup["temp"]
    run = root / "interrupted"
    workers = start_workers(manifest, run, temp)
    wait_for(run / "checkpoints/ckpt-2.index", workers)
    workers[1].send_signal(signal.SIGTERM)  # to the worker that is not the chief
    stopped = finish(workers)
    assert [status for status, _, _ in stopped] == [1, 1], stopped[0][2][-2000:] + stopped[1][2][-2000:]
    step = json.loads(stopped[0][1].strip().splitlines()[-1])["step"]
    assert (run / f"checkpoints/ckpt-{step}.index").is_file() and 2 <= step < STEPS
    assert "SIGTERM" in stopped[0][2] and "rerun" in stopped[0][2]

    following = step + 2 - step % 2  # the next periodic checkpoint
    assert following < STEPS
    workers = start_workers(manifest, run, temp)  # resumes; then worker 1 dies
    wait_for(run / f"checkpoints/ckpt-{following}.index", workers)
    killed_at = time.monotonic()
    workers[1].kill()
    status, _, err = finish(workers[:1], timeout=300)[0]
    assert status == 3 and time.monotonic() - killed_at < 120, err[-3000:]
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "lost contact with another worker" in errors[0] and "Traceback" not in err
    workers[1].communicate()

    resumed = finish(start_workers(manifest, run, temp))
    assert [status for status, _, _ in resumed] == [0, 0], resumed[0][2][-3000:]
    weights = setup["weights"]
    final, uninterrupted = weights.at(run / f"checkpoints/ckpt-{STEPS}"), weights.at(root / f"two/checkpoints/ckpt-{STEPS}")
    assert weights.relative_difference(final, uninterrupted) < RELATIVE_TOLERANCE
    assert not list(temp.glob("rmd-train-*"))
