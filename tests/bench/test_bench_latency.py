"""Tests for rmd-bench's latency parts (startup, predict_cli), its GPU plan, --time_budget and
--require_gpu, and experiments/gpu_check.sh.

No timing is asserted beyond order: a part of a time is not longer than the whole.
"""

import json
import os
import subprocess
import sys
import time
import types
from pathlib import Path

import keras
import numpy as np
import pytest
import tensorflow as tf

from rmd_tf.bench import device, jobs
from rmd_tf.bench import main as bench
from rmd_tf.bench.latency import first_steps, step_function
from rmd_tf.bench.measure import TrainSetup
from rmd_tf.bench.report import predict_cli_row, startup_row, tables
from rmd_tf.errors import InputError
from rmd_tf.train.step import TrainStep

GPU_CHECK = Path(__file__).resolve().parents[2] / "experiments" / "gpu_check.sh"
STARTUP_FIELDS = {"model_build_seconds", "step_build_seconds", "trace_seconds", "first_step_seconds",
                  "second_step_seconds", "first_step_overhead_seconds", "retraced", "pairs"}
PREDICT_FIELDS = {"import_tensorflow_seconds", "predict_seconds", "predict_onnx_seconds", "predict_tflite_seconds",
                  "help_seconds", "predict_over_import_seconds", "seconds_all", "left_out", "image", "commands",
                  "repeats", "exporter_off_gpu"}


def parsed(*argv):
    from absl import flags

    values = flags.FlagValues()
    bench.define_flags(values)
    values(["rmd-bench", *argv])
    return values


def settings(tmp_path, *argv):
    return bench.settings_from_flags(parsed(*argv, f"--output={tmp_path}/bench.json"))


def gpu_check_runs() -> dict[str, list[str]]:
    """The rmd-bench flags of each run of experiments/gpu_check.sh, by run name."""
    printed = subprocess.run(["bash", str(GPU_CHECK), "--print-bench-flags"], check=True, capture_output=True,
                             text=True)
    return {line.split()[0]: line.split()[1:] for line in printed.stdout.splitlines()}


# ------------------------------------------------------------------- planning
def test_the_gpu_check_plans_every_precision_with_12_pairs_and_startup_from_the_train_jobs(tmp_path):
    runs = gpu_check_runs()
    assert list(runs) == ["xla_off", "xla_on"]
    planned = {}
    for name, argv in runs.items():
        checked = settings(tmp_path, *argv)
        assert checked.require_gpu and checked.pairs == 12 and checked.sizes == ((256, 512),)
        assert "startup" in checked.parts
        planned[name], skipped = jobs.plan_jobs(checked, has_gpu=True)
        assert not skipped
        # The train jobs give the startup records: the step is compiled once for both.
        assert not [job for job in planned[name] if job.part == "startup"]
    trains = [(job.precision, job.xla) for run in planned.values() for job in run if job.part == "train"]
    assert sorted(trains) == sorted((p, x) for p in jobs.PRECISIONS for x in (False, True))
    # XLA's compilation, the slowest, runs last: it cannot crowd out the rest.
    assert {job.xla for job in planned["xla_on"]} == {True}
    assert {job.xla for job in planned["xla_off"]} == {None, False}
    assert {job.precision for job in planned["xla_off"] if job.part == "inference"} == set(jobs.PRECISIONS)
    assert [job.precision for job in planned["xla_off"] if job.part == "peaks"] == ["float32", "bfloat16", "float16"]
    assert [job.precision for job in planned["xla_off"] if job.part != "peaks"][:2] == ["mixed_float16"] * 2
    # On a CPU the same flags skip mixed_float16, with a record that says so.
    cpu, skipped = jobs.plan_jobs(settings(tmp_path, *runs["xla_off"]), has_gpu=False)
    assert all(job.precision != "mixed_float16" for job in cpu)
    assert [(r["part"], r["precision"]) for r in skipped] == [("train/startup/inference", "mixed_float16")]


def test_startup_alone_has_its_own_jobs_and_predict_cli_runs_only_when_named(tmp_path):
    alone = settings(tmp_path, "--parts=startup", "--precisions=float32,mixed_bfloat16", "--xla=off,on",
                     "--sizes=64x64")
    planned, _ = jobs.plan_jobs(alone, has_gpu=False)
    assert [job.spec() for job in planned] == [
        "startup:float32:off:64x64", "startup:float32:on:64x64",
        "startup:mixed_bfloat16:off:64x64", "startup:mixed_bfloat16:on:64x64"]
    assert all(jobs.Job.parse(job.spec()) == job for job in planned)
    defaults, _ = jobs.plan_jobs(settings(tmp_path), has_gpu=False)
    assert "startup" in jobs.PARTS and not [job for job in defaults if job.part in ("startup", "predict_cli")]
    named, _ = jobs.plan_jobs(settings(tmp_path, "--parts=predict_cli", "--sizes=64x64,32x64"), has_gpu=True)
    assert [job.spec() for job in named] == ["predict_cli:float32:-:64x64", "predict_cli:float32:-:32x64"]


# ------------------------------------------------------------ the GPU guards
def test_require_gpu_refuses_a_machine_without_one(tmp_path, monkeypatch):
    monkeypatch.setattr(device, "gpus", lambda: [])
    with pytest.raises(InputError, match="--require_gpu: TensorFlow sees no GPU .*TensorFlow 2"):
        bench.main(["rmd-bench"], parsed("--require_gpu", "--parts=peaks", f"--output={tmp_path}/b.json"))
    assert not (tmp_path / "b.json").exists()


def test_gpu_check_sh_parses_and_refuses_to_measure_without_a_gpu(tmp_path):
    assert subprocess.run(["bash", "-n", str(GPU_CHECK)], check=False).returncode == 0
    if tf.config.list_physical_devices("GPU"):
        pytest.skip("this machine has a GPU: the script would measure it")
    results = tmp_path / "results"
    environment = {**os.environ, "GPU_CHECK_SKIP_INSTALL": "1", "PYTHON": sys.executable}
    finished = subprocess.run(["bash", str(GPU_CHECK), str(results)], check=False, capture_output=True, text=True,
                              env=environment, cwd=tmp_path)
    assert finished.returncode == 3, finished.stderr
    assert "TensorFlow sees no GPU; nothing measured" in finished.stderr
    assert "== TensorFlow" in (results / "device.txt").read_text()
    assert not (results / "bench.json").exists()


# ---------------------------------------------------------------- time budget
def test_the_time_budget_stops_the_running_job_and_skips_the_rest(tmp_path, monkeypatch):
    # A clock of its own, so that a busy machine cannot change the verdict: each job takes 0.2 s
    # of it, and one given less is stopped at its timeout, as run_isolated stops it.
    now = [1000.0]

    def run_planned(job, settings, timeout):
        now[0] += min(timeout, 0.2)
        if timeout < 0.2:
            raise jobs.JobTimeout(f"stopped after {timeout:.0f} s")
        return [{**job.fields(), "status": "ok", "note": ""}]

    monkeypatch.setattr(bench, "run_planned", run_planned)
    monkeypatch.setattr(bench, "time", types.SimpleNamespace(perf_counter=lambda: now[0]))
    budget = settings(tmp_path, "--time_budget=0.3")
    planned = [jobs.Job("peaks", dtype) for dtype in ("float32", "bfloat16", "float16", "float32")]
    records = bench.run_all(planned, budget, lambda record: record["status"])
    assert [r["status"] for r in records] == ["ok", "stopped", "skipped", "skipped"]
    assert all("--time_budget=0.3 s" in r["note"] for r in records[1:])


def test_an_isolated_job_past_its_time_is_stopped(tmp_path):
    start = time.perf_counter()
    with pytest.raises(jobs.JobTimeout, match="stopped after 1 s"):
        jobs.run_isolated(jobs.Job("peaks", "float32"), settings(tmp_path), timeout=1.0)
    assert time.perf_counter() - start < 10


# -------------------------------------------------------------------- startup
class TinyStep:
    """A stand-in for TrainStep with its `_step` tf.function: one traced function, no loss."""

    def __init__(self):
        self._step = tf.function(lambda batch: {"loss": tf.reduce_sum(batch["image1"]), "finite": tf.constant(True)})

    def __call__(self, batch):
        return self._step(batch)


def tiny_setup(step, batch=None) -> TrainSetup:
    batch = batch or {"image1": tf.ones([1, 4, 4, 3])}
    return TrainSetup(None, step, batch, (4, 4), 1, {"model_build_seconds": 0.5, "step_build_seconds": 0.25})


def test_first_steps_time_the_trace_as_part_of_the_first_call_and_no_retrace():
    setup = tiny_setup(TinyStep())
    timed = first_steps(setup)
    assert set(timed) == STARTUP_FIELDS
    assert 0 < timed["trace_seconds"] <= timed["first_step_seconds"]
    assert timed["first_step_overhead_seconds"] == pytest.approx(
        timed["first_step_seconds"] - timed["second_step_seconds"])
    assert not timed["retraced"] and setup.step._step.experimental_get_tracing_count() == 1
    assert timed["model_build_seconds"] == 0.5 and timed["pairs"] == 1


def test_a_first_call_that_traces_again_is_flagged():
    class Reshaping(TinyStep):
        def __call__(self, batch):  # another shape than the one traced: a second trace
            return self._step({"image1": tf.ones([2, 4, 4, 3])})

    assert first_steps(tiny_setup(Reshaping()))["retraced"]


def test_the_train_step_still_has_the_tf_function_the_trace_is_timed_on():
    inputs = keras.Input((32, 32, 3))
    model = keras.Model(inputs, [keras.layers.Conv2D(1, 1)(inputs)])
    step = TrainStep(model, keras.optimizers.Adam())
    assert step_function(tiny_setup(step)) is step._step
    assert step_function(tiny_setup(object())) is None


def test_startup_and_predict_cli_rows_show_their_seconds_or_why_not():
    startup = {"part": "startup", "precision": "float32", "xla": False, "size": "64x64", "status": "ok",
               "model_build_seconds": 4.0, "step_build_seconds": 1.0, "trace_seconds": None,
               "first_step_seconds": 90.0, "second_step_seconds": 1.5, "first_step_overhead_seconds": 88.5,
               "retraced": False, "peak_rss_mib": 2000.0}
    assert startup_row(startup)[:9] == ["float32, XLA off", "64x64", "4", "1", "-", "90", "1.5", "88.5", "-"]
    failed = {**startup, "status": "failed", "note": "RuntimeError: out of memory"}
    assert startup_row(failed)[2] == "failed: RuntimeError: out of memory"
    printed = tables([startup, {"part": "predict_cli", "precision": "float32", "xla": None, "size": "64x64",
                                "status": "failed", "note": "RuntimeError: rmd-predict ended"}])
    assert len(printed) == 2 and "| 64x64 | failed: RuntimeError: rmd-predict ended |" in printed[1]


@pytest.mark.slow  # traces and compiles the full training step in a child: about 3 minutes on 2 cores
def test_a_train_job_gives_the_startup_record_from_its_own_fresh_process(tmp_path):
    both = settings(tmp_path, "--parts=train,startup", "--sizes=64x64", "--pairs=1", "--warmup=0", "--repeats=1")
    startup, train = jobs.run_isolated(jobs.Job("train", "float32", False, (64, 64)), both)
    assert startup["part"] == "startup" and train["part"] == "train"
    assert STARTUP_FIELDS <= set(startup) and startup["isolated"] and startup["status"] == "ok"
    assert 0 < startup["trace_seconds"] < startup["first_step_seconds"] < startup["process_seconds"]
    assert startup["second_step_seconds"] < startup["first_step_seconds"] and not startup["retraced"]
    assert startup["model_build_seconds"] > 0 and startup["pairs"] == 1
    assert train["rate"] > 0 and train["nonfinite_timed_steps"] == 0


# ---------------------------------------------------------------- predict_cli
@pytest.mark.slow  # exports three models and starts two TensorFlow processes: about 3 minutes on 2 cores
def test_predict_cli_times_the_real_rmd_predict_against_import_tensorflow(tmp_path, capsys):
    # In this process (--isolate=false): two TensorFlow processes started, the floor and rmd-predict
    # with the SavedModel, and two without TensorFlow (.onnx, .tflite).
    output = tmp_path / "bench.json"
    argv = ["--parts=predict_cli", "--sizes=64x64", "--warmup=0", "--repeats=1", "--isolate=false"]
    assert bench.main(["rmd-bench"], parsed(*argv, f"--output={output}")) == 0
    (record,) = json.loads(output.read_text())["records"]
    assert PREDICT_FIELDS <= set(record) and record["status"] == "ok" and record["size"] == "64x64"
    assert record["image"].startswith("500x741") and record["repeats"] == 1 and record["left_out"] == {}
    assert {name: len(runs) for name, runs in record["seconds_all"].items()} == {
        "import_tensorflow": 1, "predict": 1, "predict_onnx": 1, "predict_tflite": 1, "help": 1}
    # rmd-predict imports TensorFlow for a SavedModel; its --help and the exports' commands do not.
    assert record["help_seconds"] < record["import_tensorflow_seconds"] < record["predict_seconds"]
    assert max(record["predict_onnx_seconds"], record["predict_tflite_seconds"]) < record["import_tensorflow_seconds"]
    assert record["commands"]["predict_onnx"].endswith("--output_dir=<tmp>/depth_0/predict_onnx")
    assert record["predict_over_import_seconds"] == pytest.approx(
        record["predict_seconds"] - record["import_tensorflow_seconds"])
    assert record["commands"]["predict"].startswith("python -m rmd_tf.predict --model=<tmp>/model")
    table = capsys.readouterr().out
    assert "| model size | python -c \"import tensorflow\" s |" in table
    assert predict_cli_row(record)[0] == "64x64" and np.isfinite(record["predict_seconds"])
