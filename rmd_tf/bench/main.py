"""`rmd-bench`: device peaks, training step, start-up, SavedModel inference and tf.data throughput in
one run, and on request `rmd-predict`'s wall time and the preprocessing's scaling over workers.

    rmd-bench                                    # the five default parts, 256x512 and 128x256
    rmd-bench --parts=train --precisions=float32 --xla=off,on --sizes=256x512 --output=train.json
    rmd-bench --parts=startup,predict_cli --sizes=256x512 --precisions=float32 --xla=off --repeats=3
    rmd-bench --parts=preprocess_kitti,preprocess_mc --preprocess_workers=1,2 --output=scaling.json

Parts (--parts):
    peaks      GFLOP/s of a 3x3 conv and a matmul in float32 and bfloat16 (float16 on a GPU)
    train      images/s of `rmd-train`'s full step (both views, warp, losses, Adam), per
               precision x XLA x size
    startup    seconds of that step's first two calls in a fresh process, per precision x XLA x
               size: model build, trace, first step (trace, compilation, first run), second
               step; from the train job's own first steps when train runs too (no extra cost)
    inference  images/s of the exported SavedModel's serving_default, per precision x size
    pipeline   pairs/s of the tf.data pipeline on synthetic PNGs, per size (augmented unless
               --nopipeline_augment; PNGs rendered at --pipeline_source_size, default each size),
               or on your own manifests (--pipeline_manifests)

Only when --parts names them (minutes each):
    predict_cli  wall seconds of the real `rmd-predict` on one 741x500 image (a SavedModel, an
               ONNX and a TFLite file of random weights exported at each size), of
               `python -c "import tensorflow"` and of `rmd-predict --help`, alternated over
               --warmup + --repeats rounds; medians (`rmd_tf.bench.latency`)
    preprocess_kitti  rmd-kitti on a synthetic KITTI raw tree, per --preprocess_workers value
    preprocess_mc     rmd-mannequin (COLMAP) on synthetic clips in the released txt format
               wall s, units/s, images/s, the speed-up over 1 worker and the projected time of
               the paper's data (23,488 KITTI pairs, 2,463 MC clips) here and on 100 workers
               (`rmd_tf.bench.preprocess_scaling`)

Training and inference rates are also given as GFLOP/s, from FLOPs counted on the model
(`rmd_tf.bench.flops`; a training step counts 3 x forward for 2 images per pair), and as a
fraction of the measured conv peak of the precision's compute dtype. The pipeline is given
relative to the fastest training configuration of the same size (pairs/s over pairs/s).

Memory: with --isolate (default) every measurement runs in its own process, so its peak
resident memory (and the growth over the process after start-up) belongs to it alone;
without it the peak of one process can only grow, and each row shows the running peak.
Tables are printed (rates, start-up, predict_cli) and everything, with the device description, is
written as JSON. --time_budget stops a run after so many seconds with what it has measured, and
--require_gpu refuses to measure a machine whose GPU TensorFlow does not see.

Modules: `jobs` plans and runs the measurements (`device`: the machine and its peaks; `measure`:
the training step, inference and the pipeline; `latency`, `preprocess_scaling`), `report` derives
GFLOP/s and fractions and makes the tables; `settings` reads the flags into `Settings`, which this
one drives.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from absl import flags, logging

from rmd_tf import config_flags
from rmd_tf.bench import preprocess_scaling
from rmd_tf.bench.choices import PREPROCESS_PARTS
from rmd_tf.bench.jobs import Job, JobTimeout, plan_jobs, run_job, run_planned
from rmd_tf.bench.settings import Settings, settings_from_flags
from rmd_tf.cli import run_app
from rmd_tf.errors import InputError

FLAGS = flags.FLAGS


# ---------------------------------------------------------------------- flags
def define_flags(flag_values: flags.FlagValues = FLAGS) -> None:
    """Defines rmd-bench's flags: one per `Settings` field, and the internal --job."""
    config_flags.define_flags(Settings, flag_values)
    flags.DEFINE_string("job", "", "Internal (used by --isolate): run the one job PART:PRECISION:XLA:HxW "
                        "('-' for not applicable) and write its records to --output.", flag_values=flag_values)


# ---------------------------------------------------------------------- main
def run_all(jobs: list[Job], settings: Settings, progress_line: Callable[[dict], str]) -> list[dict]:
    """Runs `jobs` in order, printing a progress line per record, within --time_budget.

    A failed job gives a 'failed' record and the run goes on; past the budget, the job still
    running gives a 'stopped' record and every later one a 'skipped' record.
    """
    records, budget = [], settings.time_budget
    deadline = time.perf_counter() + budget if budget else None
    for index, job in enumerate(jobs, 1):
        label = f"[rmd-bench {index}/{len(jobs)}] {job.spec()}"
        start = time.perf_counter()
        remaining = None if deadline is None else deadline - start
        if remaining is not None and remaining <= 0:
            done = [{**job.fields(), "status": "skipped", "note": f"over --time_budget={budget:g} s"}]
        else:
            print(f"{label} ...", flush=True)
            try:
                done = run_planned(job, settings, remaining)
            except JobTimeout as error:
                done = [{**job.fields(), "status": "stopped", "note": f"over --time_budget={budget:g} s: {error}"}]
            except Exception as error:  # noqa: BLE001  (one failed configuration must not end a long run)
                logging.warning("%s failed", job.spec(), exc_info=not settings.isolate)
                done = [{**job.fields(), "status": "failed", "note": f"{type(error).__name__}: {error}"}]
        for record in done:
            print(f"{label} {progress_line(record)} [{time.perf_counter() - start:.0f} s]", flush=True)
        records.extend(done)
    return records


def main(argv: Sequence[str], flag_values: flags.FlagValues = FLAGS) -> int:
    """Runs the planned jobs, prints the tables and writes the JSON; 1 when a job failed."""
    if len(argv) > 1:
        raise InputError(f"unexpected arguments: {list(argv[1:])}")
    settings = settings_from_flags(flag_values)
    # TensorFlow is imported once the flags are checked, so `--help` and flag errors are instant.
    from rmd_tf.bench import device  # noqa: PLC0415
    from rmd_tf.bench.report import CONVENTIONS, add_derived_figures, progress_line, tables  # noqa: PLC0415

    if flag_values.job:
        records = run_job(Job.parse(flag_values.job), settings)
        Path(settings.output).write_text(json.dumps({"records": records}), encoding="utf-8")
        return 0
    has_gpu = bool(device.gpus())
    if settings.require_gpu and not has_gpu:
        raise InputError(f"--require_gpu: TensorFlow sees no GPU ({device.gpu_support()}); "
                         "check nvidia-smi, and that TensorFlow came from `pip install \".[gpu]\"`")
    jobs, records = plan_jobs(settings, has_gpu)
    records += run_all(jobs, settings, progress_line)
    add_derived_figures(records, settings.pairs)
    model_flops = {r["size"]: r["model_flops"] for r in records if "model_flops" in r}
    for size, counted in model_flops.items():
        split = f" (encoder {counted['encoder'] / 1e9:.2f}, decoder {counted['decoder'] / 1e9:.2f})" \
            if "encoder" in counted else ""
        print(f"Relative DepthNet at {size}: {counted['forward'] / 1e9:.2f} GFLOP forward per image{split}")
    machine = device.describe_device()
    scaling = [r for r in records if r["part"] in PREPROCESS_PARTS]
    printed = tables([r for r in records if r["part"] not in PREPROCESS_PARTS])
    if printed:
        print("\n\n".join(printed), flush=True)
    projections = []
    if scaling:
        cpu = f"{machine['cpu_cores_usable']} usable of {machine['cpu_cores']} x {machine['cpu_model']}"
        projections = preprocess_scaling.projection_summary(scaling, cpu)
        print("\n".join([preprocess_scaling.scaling_table(scaling), *projections]), flush=True)
    not_run = [r for r in records if r["status"] in ("skipped", "stopped") and "time_budget" in r.get("note", "")]
    if not_run:
        print(f"{len(not_run)} job(s) stopped or skipped: over --time_budget={settings.time_budget:g} s")
    report = {
        "device": machine,
        "settings": dataclasses.asdict(settings),
        "conventions": {**CONVENTIONS, "preprocess": preprocess_scaling.CONVENTIONS},
        "preprocess_projections": projections,
        "model_flops": model_flops,
        "records": records,
    }
    Path(settings.output).write_text(json.dumps(report, indent=1), encoding="utf-8")
    print(f"written {settings.output}")
    return 1 if any(r["status"] == "failed" for r in records) else 0


def run() -> None:
    """Console entry point `rmd-bench`."""
    run_app(main, define_flags)


if __name__ == "__main__":
    run()
