"""Peak memory and time of `rmd-export` for each format, each export in a fresh process.

The exports are of a training-run folder made here (flags.json and one checkpoint of a randomly
initialised Relative DepthNet at --height x --width), so each is the command a user runs:

    rmd-export --model_dir=<work>/run --output_dir=<work>/<format> --format=<format>

Memory is the resident set (RSS) of `rmd-export` and of every process it starts (the ONNX and
TFLite conversions run in one of their own), summed and read from /proc every --poll_seconds:
what the machine has to hold. The largest single process's peak (`os.wait4`'s ru_maxrss, exact
but blind to the sum) is shown beside it.

    python experiments/export_memory.py                      # 256 x 512, the paper's size
    python experiments/export_memory.py --height=64 --width=128 --formats=onnx
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from absl import app, flags

FLAGS = flags.FLAGS
FORMATS = ("saved_model", "tflite", "onnx")
flags.DEFINE_integer("height", 256, "Height of the network exported (the run's training height).")
flags.DEFINE_integer("width", 512, "Width of the network exported (the run's training width).")
flags.DEFINE_list("formats", list(FORMATS), f"rmd-export --format values to measure, in order: any of {FORMATS}.")
flags.DEFINE_string("work", "", "Folder for the run and the exports (created, and kept); default: a temporary "
                                "folder, removed at the end.")
flags.DEFINE_float("poll_seconds", 0.05, "How often the process tree's RSS is read from /proc.")


def tree_rss_mib(root: int) -> float:
    """RSS of process `root` and all its descendants, MiB (0 once it has gone)."""
    children: dict[int, list[int]] = {}
    rss = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", encoding="ascii") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the process ended while being read
        pid = int(entry.name)
        children.setdefault(int(fields[1]), []).append(pid)  # fields[1]: the parent's pid
        rss[pid] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")  # fields[21]: resident pages
    total, stack = 0, [root]
    while stack:
        pid = stack.pop()
        total += rss.get(pid, 0)
        stack.extend(children.get(pid, []))
    return total / 2**20


def measure(command: list[str]) -> dict:
    """Runs `command`; its wall time, the peak RSS of its process tree and of its largest process."""
    start = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = [0.0]
    done = threading.Event()

    def poll():
        while not done.wait(FLAGS.poll_seconds):
            peak[0] = max(peak[0], tree_rss_mib(process.pid))

    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    # communicate() reaps the child, which loses its rusage; read the pipes, then wait4 it.
    outputs = {}
    readers = [threading.Thread(target=lambda name=name: outputs.__setitem__(name, getattr(process, name).read()))
               for name in ("stdout", "stderr")]
    for reader in readers:
        reader.start()
    _, status, usage = os.wait4(process.pid, 0)
    seconds = time.perf_counter() - start
    done.set()
    poller.join()
    for reader in readers:
        reader.join()
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode:
        sys.exit(f"{' '.join(command)} failed ({process.returncode}):\n{outputs['stderr'][-3000:]}")
    return {"seconds": seconds, "tree_mib": peak[0], "largest_mib": usage.ru_maxrss / 1024}  # KiB on Linux


def make_run(folder: Path, height: int, width: int) -> None:
    """A training-run folder (flags.json + one checkpoint) of a randomly initialised network, made in
    a process of its own so that this one stays small."""
    code = ("import sys, keras, tensorflow as tf\n"
            "from rmd_tf.config_flags import override\n"
            "from rmd_tf.model import build_relative_depthnet\n"
            "from rmd_tf.run_dir import RunDir\n"
            "from rmd_tf.train.config import TrainConfig, write_run_config\n"
            "folder, height, width = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])\n"
            "keras.utils.set_random_seed(0)\n"
            "model = build_relative_depthnet((height, width))\n"
            "write_run_config(RunDir(folder), override(TrainConfig(), height=height, width=width))\n"
            "tf.train.CheckpointManager(tf.train.Checkpoint(model=model), folder + '/checkpoints', 1)"
            ".save(checkpoint_number=1)\n")
    subprocess.run([sys.executable, "-c", code, str(folder), str(height), str(width)], check=True,
                   capture_output=True)


def folder_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6


def cpu_description() -> str:
    """The CPU as rmd-bench names it (model, cores, the flags that decide speed)."""
    code = "from rmd_tf.bench.device import cpu_line; print(cpu_line())"
    return subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip()


def table(rows: dict[str, dict]) -> str:
    lines = ["| format | peak RSS, rmd-export and its children (MiB) | largest process (MiB) | wall (s) | export (MB) |",
             "| --- | --- | --- | --- | --- |"]
    for name, row in rows.items():
        lines.append(f"| {name} | {row['tree_mib']:.0f} | {row['largest_mib']:.0f} | {row['seconds']:.1f} | "
                     f"{row['export_mb']:.1f} |")
    return "\n".join(lines)


def main(argv) -> None:
    del argv
    unknown = sorted(set(FLAGS.formats) - set(FORMATS))
    if unknown:
        sys.exit(f"--formats: unknown {unknown}; expected some of {list(FORMATS)}")
    work = Path(FLAGS.work) if FLAGS.work else Path(tempfile.mkdtemp(prefix="export_memory_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        run = work / "run"
        if not (run / "checkpoints").is_dir():
            make_run(run, FLAGS.height, FLAGS.width)
        rows = {}
        for model_format in FLAGS.formats:
            output = work / model_format
            shutil.rmtree(output, ignore_errors=True)
            rows[model_format] = measure([sys.executable, "-m", "rmd_tf.export.main", f"--model_dir={run}",
                                          f"--output_dir={output}", f"--format={model_format}"])
            rows[model_format]["export_mb"] = folder_mb(output)
        print(f"CPU: {cpu_description()}; Relative DepthNet {FLAGS.height}x{FLAGS.width}, random weights; "
              f"RSS polled every {FLAGS.poll_seconds:g} s")
        print(table(rows))
    finally:
        if not FLAGS.work:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    app.run(main)
