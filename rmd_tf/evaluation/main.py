"""`rmd-evaluate`: score a model on the paper's benchmarks (and your own data) in one job.

    rmd-evaluate --model=workspace/exports/mc_kitti --benchmark=kitti_eigen,make3d,nyu,tum \
        --data_dir=/data/kitti_raw,/data/make3d,/data/nyu,/data/tum --output_dir=eval/mc_kitti
    rmd-evaluate --model=workspace/runs/demo --benchmark=middlebury --output_dir=eval/demo

--data_dir gives one folder per benchmark (or per benchmark that needs data;
middlebury needs none), in --benchmark order; a single --data_dir for several
benchmarks is a root where each is looked for in <data_dir>/<benchmark>.
Writes, under --output_dir:

    <benchmark>/per_image.csv   every image's metrics (and each failed image with its reason)
    <benchmark>/summary.json    the protocol, counts and mean metrics
    summary.json                every benchmark; "complete": true only once the job has finished
    results.md                  every metric, and each benchmark in the layout of the paper's
                                table with the paper's published rows beside this model

A missing or malformed file stops the job with an error naming it, unless
--skip_bad: then bad images (and benchmarks whose index files are bad) are
recorded and the rest are evaluated; the exit status is 1 when anything failed.

With --resume, a benchmark that an earlier run of the same job finished in --output_dir
(the same model files, data folder, image list and options, which each
<benchmark>/summary.json records under "job") is read back instead of evaluated again;
any difference, or results written before the job was recorded, evaluates it anew.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from absl import flags, logging

from rmd_tf.cli import Stopped, run_app, stop_signals
from rmd_tf.errors import FormatError, InputError, RmdError
from rmd_tf.export.runtime import MODEL_FILES
from rmd_tf.paths import as_path, is_url
from rmd_tf.evaluation.benchmarks import (
    BENCHMARKS,
    NEEDS_NO_DATA,
    Benchmark,
    benchmark_class,
)
from rmd_tf.evaluation.evaluate import (
    BenchmarkResult,
    evaluate_benchmark,
    read_benchmark_result,
    serving_predictor,
    write_benchmark_outputs,
)
from rmd_tf.evaluation.tables import report_markdown
from rmd_tf.fileio import write_text_atomic
from rmd_tf.run_dir import RunDir

FLAGS = flags.FLAGS
PROGRESS_EVERY_S = 10.0


def define_flags() -> None:
    flags.DEFINE_string("model", None, "SavedModel folder (rmd-export) or training run folder; or an ONNX or "
                        "TFLite export folder, or its .onnx / .tflite file (run without TensorFlow).")
    flags.DEFINE_string("checkpoint", "", "With a run folder: a checkpoint prefix "
                        "(default: the run's newest model: its serving/ copy, with batch-norm statistics "
                        "recomputed, when that is as new as the latest checkpoint, else the latest checkpoint).")
    flags.DEFINE_list("benchmark", None, f"Benchmarks to evaluate, comma-separated: {', '.join(BENCHMARKS)}.")
    flags.DEFINE_list("data_dir", [], "One data folder per benchmark (same order), or one root holding "
                      "<root>/<benchmark> folders. middlebury needs none.")
    flags.DEFINE_string("output_dir", None, "Where the CSV, JSON and Markdown results are written.")
    flags.DEFINE_integer("batch_size", 8, "Images per inference batch (consecutive same-size images).", lower_bound=1)
    flags.DEFINE_boolean("skip_bad", False, "Record bad images/benchmarks and evaluate the rest, "
                         "instead of stopping at the first.")
    flags.DEFINE_boolean("resume", False, "Keep each benchmark that an earlier run of the same job (same model "
                         "files, data, image list and options) finished in --output_dir, and evaluate only the "
                         "rest. Without it every benchmark is evaluated and its results overwritten.")
    flags.DEFINE_integer("limit", 0, "Evaluate only the first N images of each benchmark (0: all).", lower_bound=0)
    flags.DEFINE_boolean("median_scaling", True, "Scale each prediction to the ground truth's median "
                         "(the paper's protocol). Without it the served depth is scored as it is, which is "
                         "meaningful only for a w/o-ST model, whose exp(D_rel) is in metres.")
    flags.DEFINE_string("method_name", "rmd_tf", "The method column of this model's row in the tables.")
    flags.DEFINE_string("supervision", "Pose", "The supervision column of this model's row.")
    flags.DEFINE_string("training_set", "", "The training-set column (default: the datasets of the "
                        "run's manifests, joined with '+').")
    # Benchmark options.
    flags.DEFINE_string("kitti_split_file", "", "Eigen test split file (default: eigen_test_files.txt "
                        "or test_files.txt in the KITTI folder).")
    flags.DEFINE_enum("kitti_depth", "velodyne_x", ["velodyne_x", "camera_z"],
                      "KITTI ground-truth depth: the legacy Velodyne x (the published protocol) or camera z.")
    flags.DEFINE_string("kitti_gt_cache", "", "A gt_depths.npz (Monodepth2 layout): read when it exists, "
                        "else written from the Velodyne scans first.")
    flags.DEFINE_string("nyu_mat_file", "nyu_depth_v2_labeled.mat", "NYUv2 labeled file in the NYU folder.")
    flags.DEFINE_string("nyu_splits_file", "splits.mat", "NYUv2 splits file in the NYU folder.")
    flags.DEFINE_list("tum_sequences", [], "TUM sequence folders (default: the dynamic-objects sequences).")
    flags.DEFINE_integer("tum_stride", 1, "Evaluate every N-th associated TUM frame.", lower_bound=1)
    flags.DEFINE_float("folder_png_scale", 1000.0, "folder benchmark: 16-bit PNG value per metre.")
    flags.DEFINE_float("folder_min_depth", 1e-3, "folder benchmark: smallest ground-truth depth evaluated (m).", lower_bound=0.0)
    flags.DEFINE_float("folder_max_depth", 0.0, "folder benchmark: largest depth evaluated (m; 0: no cap).", lower_bound=0.0)
    flags.mark_flags_as_required(["model", "benchmark", "output_dir"])


def data_dirs(benchmarks: list[str], given: list[str]) -> list[Path | None]:
    """The data folder of each benchmark from --data_dir (see the module docstring)."""
    needing = [b for b in benchmarks if b not in NEEDS_NO_DATA]
    if not given:
        if needing:
            raise InputError(f"--data_dir is needed for {', '.join(needing)}")
        return [None] * len(benchmarks)
    if len(given) == len(benchmarks):
        return [Path(d) for d in given]
    if len(given) == len(needing):
        folders = iter(given)
        return [None if b in NEEDS_NO_DATA else Path(next(folders)) for b in benchmarks]
    if len(given) == 1:
        return [None if b in NEEDS_NO_DATA else Path(given[0]) / b for b in benchmarks]
    raise InputError(f"--data_dir has {len(given)} folders for {len(benchmarks)} benchmarks: give one per "
                     "benchmark, one per benchmark that needs data, or a single root")


def benchmark_options(key: str) -> dict:
    """The reader's keyword arguments from this job's flags."""
    if key == "kitti_eigen":
        return {"split_file": FLAGS.kitti_split_file or None, "depth_kind": FLAGS.kitti_depth,
                "gt_cache": FLAGS.kitti_gt_cache or None}
    if key == "nyu":
        return {"mat_file": FLAGS.nyu_mat_file, "splits_file": FLAGS.nyu_splits_file}
    if key == "tum":
        options = {"stride": FLAGS.tum_stride}
        if FLAGS.tum_sequences:
            options["sequences"] = tuple(FLAGS.tum_sequences)
        return options
    if key == "folder":
        from rmd_tf.evaluation.benchmarks.base import Protocol

        upper = FLAGS.folder_max_depth or None
        return {"png_scale": FLAGS.folder_png_scale,
                "protocol": Protocol(min_depth=FLAGS.folder_min_depth, max_depth=upper)}
    return {}


def open_benchmark(key: str, data_dir: Path | None) -> Benchmark:
    if data_dir is not None and not data_dir.is_dir():
        raise FormatError(f"{data_dir}: no such data folder for {key}")
    benchmark = benchmark_class(key)(data_dir, **benchmark_options(key))
    if key == "kitti_eigen" and FLAGS.kitti_gt_cache and not Path(FLAGS.kitti_gt_cache).exists():
        from rmd_tf.evaluation.benchmarks.kitti import KittiEigen, export_gt_cache

        count = export_gt_cache(benchmark, Path(FLAGS.kitti_gt_cache))
        print(f"kitti_eigen: wrote {count} ground-truth maps to {FLAGS.kitti_gt_cache}")
        benchmark = KittiEigen(data_dir, **benchmark_options(key))
    if not FLAGS.median_scaling:
        benchmark.protocol = dataclasses.replace(benchmark.protocol, median_scaling=False)
    return benchmark


def open_predictor() -> Callable[[np.ndarray], np.ndarray]:
    """`predict` (uint8 images [B, H, W, 3] -> relative depth [B, H, W]) of --model: an ONNX or TFLite
    export through `rmd_tf.export.runtime` (no TensorFlow), else the SavedModel's `serve_uint8`."""
    from rmd_tf.predict import check_predictor, load_predictor
    from rmd_tf.predict.models import ExportDepth, model_kind

    if model_kind(FLAGS.model) != "tensorflow":
        if FLAGS.checkpoint:
            raise InputError(f"--checkpoint={FLAGS.checkpoint}: only with a run folder, not an ONNX or TFLite export")
        model = ExportDepth(FLAGS.model)
        return lambda images: model.predict(images)[0]
    module = load_predictor(FLAGS.model, FLAGS.checkpoint or None)
    check_predictor(module)
    return serving_predictor(module)


def model_fingerprint(model: Path, checkpoint: str) -> str:
    """SHA-256 over the files that fix a model's weights and graph: saved_model.pb, fingerprint.pb,
    flags.json and every checkpoint index (each holds its tensors' checksums) under the folder, plus
    --checkpoint and its index. A new checkpoint in a run folder changes it, which is deliberate."""
    digest = hashlib.sha256(f"checkpoint={checkpoint}\n".encode())
    files = [model / name for name in ("saved_model.pb", "fingerprint.pb", "flags.json", *MODEL_FILES.values())]
    files += sorted(model.rglob("*.index")) if model.is_dir() else [model]  # a bare .onnx / .tflite file
    files += [as_path(f"{checkpoint}.index")] if checkpoint else []
    for path in files:
        if path.is_file():
            inside = str(path).startswith(str(model).rstrip("/") + "/")
            digest.update(f"{str(path)[len(str(model).rstrip('/')) + 1:] if inside else path}\n".encode())
            digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()


def job_record(benchmark: Benchmark, data_dir: Path | None, model_sha256: str) -> dict:
    """What a benchmark's result depends on, JSON-normalised so that it compares with a stored one."""
    names = hashlib.sha256("\n".join(benchmark.names()).encode()).hexdigest()
    record = {
        "model_sha256": model_sha256,
        "data_dir": str(data_dir.resolve()) if data_dir else None,
        "image_list_sha256": names,
        "limit": FLAGS.limit,
        "skip_bad": FLAGS.skip_bad,
        "protocol": dataclasses.asdict(benchmark.protocol),
        "reader_options": benchmark_options(benchmark.key),
    }
    return json.loads(json.dumps(record, default=lambda value: dataclasses.asdict(value)
                                 if dataclasses.is_dataclass(value) else str(value)))


def kept_result(benchmark: Benchmark, output_dir: Path, job: dict) -> BenchmarkResult | None:
    """With --resume: the earlier result of this same job, or None (and why) when it must be evaluated."""
    if not (output_dir / benchmark.key / "summary.json").is_file():
        return None
    try:
        result = read_benchmark_result(benchmark, output_dir)
    except FormatError as error:
        print(f"{benchmark.key}: evaluated anew: the earlier results do not read ({error})")
        return None
    if result.job is None:
        print(f"{benchmark.key}: evaluated anew: the earlier results do not record their job "
              "(written before --resume existed)")
        return None
    if result.job != job:
        differing = ", ".join(key for key in sorted({*job, *result.job}) if result.job.get(key) != job.get(key))
        print(f"{benchmark.key}: evaluated anew: the earlier run had another {differing}")
        return None
    return result


def training_set_label(model: Path) -> str:
    """'+'-joined datasets of the run's manifests, from flags.json (found through an export's metadata)."""
    from rmd_tf.export.saved_model import METADATA_FILE

    run = RunDir(model)
    if (model / METADATA_FILE).is_file():
        run = RunDir(json.loads((model / METADATA_FILE).read_text(encoding="utf-8")).get("model_dir", ""))
    try:
        manifests = run.read_settings().get("manifests", [])
        names = []
        for manifest in manifests:
            path = as_path(manifest) if is_url(manifest) or Path(manifest).is_absolute() else run.path / manifest
            if not path.is_file():
                path = as_path(manifest)
            names.append(json.loads(path.read_text(encoding="utf-8")).get("dataset", path.parent.name))
        return "+".join(dict.fromkeys(names)) or "?"
    except (OSError, ValueError, AttributeError):
        return "?"


class ProgressLine:
    """Logs 'key: done/total images, rate, ETA' at most every PROGRESS_EVERY_S seconds, and at the end."""

    def __init__(self, key: str):
        self.key, self.last = key, -PROGRESS_EVERY_S

    def __call__(self, done: int, total: int, seconds: float) -> None:
        if seconds - self.last < PROGRESS_EVERY_S and done < total:
            return
        self.last = seconds
        rate = done / max(seconds, 1e-9)
        eta = (total - done) / rate if rate > 0 else float("inf")
        logging.info("%s: %d/%d images, %.2f img/s, ETA %.0f s", self.key, done, total, rate, eta)


def write_job_outputs(output_dir: Path, results: list[BenchmarkResult], failed: dict[str, str],
                      complete: bool, labels: tuple[str, str, str], header: str) -> None:
    summary = {
        "complete": complete,
        "model": str(FLAGS.model),
        "benchmarks": [r.summary() for r in results],
        "benchmarks_failed": [{"benchmark": k, "reason": v} for k, v in failed.items()],
    }
    write_text_atomic(output_dir / "summary.json", json.dumps(summary, indent=1) + "\n")
    status = "" if complete else "**Incomplete: the job is still running or was interrupted.**\n\n"
    failures = "".join(f"\n- {key} not evaluated: {reason}" for key, reason in failed.items())
    write_text_atomic(output_dir / "results.md", status + report_markdown(results, *labels, header + failures))


def open_benchmarks(keys: list[str], folders: list[Path | None]) -> tuple[dict[str, Benchmark], dict[str, str]]:
    """Every reader opened and listed before the model loads, so a bad index file fails fast."""
    opened, failed = {}, {}
    for key, folder in zip(keys, folders):
        try:
            benchmark = open_benchmark(key, folder)
            logging.info("%s: %d images in %s", key, len(benchmark), folder or "(built in)")
            opened[key] = benchmark
        except RmdError as error:
            if not FLAGS.skip_bad:
                raise
            logging.error("%s not evaluated: %s", key, error)
            failed[key] = str(error)
    return opened, failed


def evaluate_one(key: str, benchmark: Benchmark, predict, output_dir: Path, results: list[BenchmarkResult],
                 failed: dict[str, str], labels: tuple[str, str, str], header: str, job: dict) -> BenchmarkResult:
    """Evaluates one benchmark (or with --resume keeps an earlier run's result of the same job),
    writes its outputs and the job's (still incomplete) summary."""
    result = kept_result(benchmark, output_dir, job) if FLAGS.resume else None
    kept = result is not None
    if not kept:
        try:
            result = evaluate_benchmark(benchmark, predict, FLAGS.batch_size, FLAGS.skip_bad, FLAGS.limit,
                                        ProgressLine(key))
        except RmdError as error:
            write_job_outputs(output_dir, results, {**failed, key: str(error)}, False, labels, header)
            raise
        result.job = job
        write_benchmark_outputs(result, output_dir)
    mean = result.mean or {}
    print(f"{key}: {len(result.scores)}/{result.total} images, abs_rel "
          f"{mean.get('abs_rel', float('nan')):.4f}, rmse {mean.get('rmse', float('nan')):.4f}, "
          f"{len(result.failures)} failed" + (" (kept from the earlier run of this job: --resume)" if kept else ""))
    write_job_outputs(output_dir, [*results, result], failed, False, labels, header)
    return result


def main(argv) -> int:
    if len(argv) > 1:
        raise InputError(f"unexpected arguments: {argv[1:]}")
    keys = list(dict.fromkeys(FLAGS.benchmark))
    for key in keys:
        benchmark_class(key)
    output_dir = Path(FLAGS.output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise InputError(f"--output_dir={output_dir} is a file, not a folder")
    folders = dict(zip(keys, data_dirs(keys, FLAGS.data_dir)))
    benchmarks, failed = open_benchmarks(keys, list(folders.values()))
    model_sha256 = model_fingerprint(as_path(FLAGS.model), FLAGS.checkpoint)
    predict = open_predictor()
    output_dir.mkdir(parents=True, exist_ok=True)
    labels = (FLAGS.method_name, FLAGS.supervision, FLAGS.training_set or training_set_label(as_path(FLAGS.model)))
    header = f"Model: `{FLAGS.model}`; evaluated {time.strftime('%Y-%m-%d %H:%M')}."
    results, key = [], "the first benchmark"
    with stop_signals():
        try:
            for key, benchmark in benchmarks.items():
                job = job_record(benchmark, folders[key], model_sha256)
                results.append(evaluate_one(key, benchmark, predict, output_dir, results, failed, labels, header,
                                            job))
        except Stopped as stop:  # the benchmarks finished so far are written; this one is not
            write_job_outputs(output_dir, results, {**failed, key: f"stopped by {stop.signal_name}"}, False, labels,
                              header)
            print(f"stopped by {stop.signal_name} during {key}: the benchmarks finished before it are in "
                  f"{output_dir / 'summary.json'} (\"complete\": false); rerun the same command with --resume to keep "
                  "them and evaluate the rest", file=sys.stderr)
            return 1
    write_job_outputs(output_dir, results, failed, True, labels, header)
    print(f"results in {output_dir} (results.md, summary.json, <benchmark>/per_image.csv)")
    anything_failed = failed or any(r.failures for r in results)
    if anything_failed:
        print("some images or benchmarks failed; see summary.json", file=sys.stderr)
    return 1 if anything_failed else 0


def run() -> None:
    """Console entry point `rmd-evaluate`."""
    run_app(main, define_flags)


if __name__ == "__main__":
    run()
