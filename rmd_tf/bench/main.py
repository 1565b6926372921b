"""`rmd-bench`: device peaks, training step, SavedModel inference and tf.data throughput in one run.

    rmd-bench                                    # everything, 256x512 and 128x256
    rmd-bench --parts=train --precisions=float32 --xla=off,on --sizes=256x512 --output=train.json

Parts (--parts):
    peaks      GFLOP/s of a 3x3 conv and a matmul in float32 and bfloat16 (float16 on a GPU)
    train      images/s of `rmd-train`'s full step (both views, warp, losses, Adam), per
               precision x XLA x size
    inference  images/s of the exported SavedModel's serving_default, per precision x size
    pipeline   pairs/s of the augmented tf.data pipeline on synthetic PNGs, per size

Training and inference rates are also given as GFLOP/s, from FLOPs counted on the model
(`rmd_tf.bench.flops`; a training step counts 3 x forward for 2 images per pair), and as a
fraction of the measured conv peak of the precision's compute dtype. The pipeline is given
relative to the fastest training configuration of the same size (pairs/s over pairs/s).

Memory: with --isolate (default) every measurement runs in its own process, so its peak
resident memory (and the growth over the process after start-up) belongs to it alone;
without it the peak of one process can only grow, and each row shows the running peak.
A table is printed and everything, with the device description, is written as JSON.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import keras
from absl import flags, logging

from rmd_tf.bench import measure
from rmd_tf.bench.flops import train_step_flops
from rmd_tf.cli import run_app
from rmd_tf.errors import InputError
from rmd_tf.model.depth_net import check_input_size

PARTS = ("peaks", "train", "inference", "pipeline")
PRECISIONS = ("float32", "mixed_bfloat16", "mixed_float16")
XLA = {"off": False, "on": True}
SIZE_PATTERN = re.compile(r"^(\d+)x(\d+)$")
CPU_CHAIN, GPU_CHAIN = 1, 8
# Peaks are measured in these dtypes everywhere, and in float16 too on a GPU.
PEAK_DTYPES = ("float32", "bfloat16")
# Flags a --isolate child gets from its parent, besides --job and --output.
FORWARDED_FLAGS = (
    "pairs", "inference_batch", "warmup", "repeats", "pipeline_batches", "synthetic_pairs",
    "conv_shape", "matmul_size", "peak_chain",
)
FLAGS = flags.FLAGS


def define_flags(flag_values: flags.FlagValues = FLAGS) -> None:
    """Defines rmd-bench's flags."""
    define = {"flag_values": flag_values}
    flags.DEFINE_list("parts", list(PARTS), f"What to measure, any of {', '.join(PARTS)}.", **define)
    flags.DEFINE_list(
        "precisions", list(PRECISIONS),
        "Keras dtype policies for train and inference; mixed_float16 is skipped without a GPU.", **define,
    )
    flags.DEFINE_list("xla", ["off", "on"], "jit_compile of the training step: off, on or both.", **define)
    flags.DEFINE_list(
        "sizes", ["256x512", "128x256"],
        "Image sizes HxW, multiples of 32 (the paper trains at 256x512).", **define,
    )
    flags.DEFINE_integer("pairs", 2, "View pairs per training step (2 images each) and per pipeline batch.",
                         lower_bound=1, **define)
    flags.DEFINE_integer("inference_batch", 4, "Images per SavedModel call.", lower_bound=1, **define)
    flags.DEFINE_integer("warmup", 2, "Untimed calls (batches for the pipeline) before timing.",
                         lower_bound=0, **define)
    flags.DEFINE_integer("repeats", 5, "Timed calls; the rate is over their median.", lower_bound=1, **define)
    flags.DEFINE_integer("pipeline_batches", 20, "Batches per timed pipeline repeat.", lower_bound=1, **define)
    flags.DEFINE_integer("synthetic_pairs", 4, "Synthetic stereo pairs rendered for the pipeline (cycled).",
                         lower_bound=1, **define)
    flags.DEFINE_list("conv_shape", ["8", "64", "128", "256", "256"],
                      "Peak conv: N,H,W,C_in,C_out of the 3x3 'SAME' convolution (NHWC).", **define)
    flags.DEFINE_integer("matmul_size", 4096, "Peak matmul: n of the n x n product.", lower_bound=1, **define)
    flags.DEFINE_integer(
        "peak_chain", 0,
        f"Peak ops chained in one timed call; 0: {CPU_CHAIN} on CPU, {GPU_CHAIN} on a GPU (hides call overhead).",
        lower_bound=0, **define,
    )
    flags.DEFINE_string("output", "bench.json", "JSON file with every measurement and the device.", **define)
    flags.DEFINE_boolean("isolate", True, "Run each measurement in its own process: exact memory per "
                         "configuration, no Keras policy shared between them.", **define)
    flags.DEFINE_string("job", "", "Internal (used by --isolate): run the one job PART:PRECISION:XLA:HxW "
                        "('-' for not applicable) and write its records to --output.", **define)


# ------------------------------------------------------------------ settings
@dataclasses.dataclass(frozen=True)
class Settings:
    """The validated flags."""

    parts: tuple[str, ...]
    precisions: tuple[str, ...]
    xla: tuple[bool, ...]
    sizes: tuple[tuple[int, int], ...]
    pairs: int
    inference_batch: int
    warmup: int
    repeats: int
    pipeline_batches: int
    synthetic_pairs: int
    conv_shape: tuple[int, ...]
    matmul_size: int
    peak_chain: int
    output: str
    isolate: bool


def _choices(flag: str, values: Sequence[str], allowed: Sequence[str]) -> tuple[str, ...]:
    values = tuple(dict.fromkeys(v.strip() for v in values))
    unknown = [v for v in values if v not in allowed]
    if unknown or not values:
        raise InputError(f"--{flag} takes a comma-separated list of {', '.join(allowed)}; got {list(values)}")
    return values


def parse_size(text: str) -> tuple[int, int]:
    """'256x512' -> (256, 512); both sides positive multiples of 32."""
    match = SIZE_PATTERN.match(text.strip())
    if not match:
        raise InputError(f"--sizes: {text!r} is not HEIGHTxWIDTH, e.g. 256x512")
    height, width = int(match.group(1)), int(match.group(2))
    try:
        check_input_size(height, width)
    except InputError as error:
        raise InputError(f"--sizes: {text}: {error}") from error
    return height, width


def settings_from_flags(flag_values: flags.FlagValues = FLAGS) -> Settings:
    """Checks the flags; raises InputError naming the flag and what it takes."""
    try:
        conv_shape = tuple(int(v) for v in flag_values.conv_shape)
    except ValueError:
        conv_shape = ()
    if len(conv_shape) != 5 or min(conv_shape) < 1:
        raise InputError(f"--conv_shape takes 5 positive integers N,H,W,C_in,C_out; got {flag_values.conv_shape}")
    sizes = tuple(dict.fromkeys(parse_size(s) for s in flag_values.sizes))
    if not sizes:
        raise InputError("--sizes needs at least one HxW")
    output = Path(flag_values.output)
    if not output.parent.is_dir():
        raise InputError(f"--output: folder {output.parent} does not exist")
    # Integer flags are checked by their lower_bound when parsed.
    integers = {name: getattr(flag_values, name) for name in FORWARDED_FLAGS if name != "conv_shape"}
    return Settings(
        parts=_choices("parts", flag_values.parts, PARTS),
        precisions=_choices("precisions", flag_values.precisions, PRECISIONS),
        xla=tuple(XLA[v] for v in _choices("xla", flag_values.xla, tuple(XLA))),
        sizes=sizes,
        conv_shape=conv_shape,
        output=str(output),
        isolate=flag_values.isolate,
        **integers,
    )


# ---------------------------------------------------------------------- jobs
@dataclasses.dataclass(frozen=True)
class Job:
    """One measurement: a part at one configuration (None where it does not apply)."""

    part: str
    precision: str | None = None
    xla: bool | None = None
    size: tuple[int, int] | None = None

    def spec(self) -> str:
        xla = "-" if self.xla is None else ("on" if self.xla else "off")
        size = "-" if self.size is None else f"{self.size[0]}x{self.size[1]}"
        return f"{self.part}:{self.precision or '-'}:{xla}:{size}"

    @classmethod
    def parse(cls, spec: str) -> Job:
        fields = spec.split(":")
        known = len(fields) == 4 and fields[0] in PARTS and fields[2] in ("-", *XLA)
        if not known or fields[1] not in ("-", *PRECISIONS, *PEAK_DTYPES, "float16"):
            raise InputError(f"--job takes PART:PRECISION:XLA:HxW, got {spec!r}")
        part, precision, xla, size = (None if f == "-" else f for f in fields)
        return cls(part, precision, None if xla is None else XLA[xla], None if size is None else parse_size(size))

    def fields(self) -> dict:
        """The configuration columns of this job's records."""
        size = None if self.size is None else f"{self.size[0]}x{self.size[1]}"
        return {"part": self.part, "precision": self.precision, "xla": self.xla, "size": size}


def plan_jobs(settings: Settings, has_gpu: bool) -> tuple[list[Job], list[dict]]:
    """The jobs to run, and a 'skipped' record for each precision this device cannot run.

    A peaks job's `precision` is the dtype of its conv and matmul.
    """
    jobs, skipped = [], []
    if "peaks" in settings.parts:
        jobs.extend(Job("peaks", dtype) for dtype in PEAK_DTYPES + (("float16",) if has_gpu else ()))
    precisions = list(settings.precisions)
    if "mixed_float16" in precisions and not has_gpu and {"train", "inference"} & set(settings.parts):
        precisions.remove("mixed_float16")
        skipped.append({"part": "train/inference", "precision": "mixed_float16", "xla": None, "size": None,
                        "status": "skipped", "note": "mixed_float16 needs a GPU (CPUs emulate float16)"})
    for size in settings.sizes:
        if "pipeline" in settings.parts:
            jobs.append(Job("pipeline", size=size))
        for precision in precisions:
            if "inference" in settings.parts:
                jobs.append(Job("inference", precision, size=size))
            if "train" in settings.parts:
                jobs.extend(Job("train", precision, xla, size) for xla in settings.xla)
    return jobs, skipped


def _measure(job: Job, settings: Settings) -> list[dict]:
    s = settings
    if job.part == "peaks":
        chain = s.peak_chain or (GPU_CHAIN if measure.gpus() else CPU_CHAIN)
        records = [measure.conv_peak(s.conv_shape, job.precision, chain, s.warmup, s.repeats),
                   measure.matmul_peak(s.matmul_size, job.precision, chain, s.warmup, s.repeats)]
        return [{**r, "chain": chain} for r in records]
    height, width = job.size
    if job.part == "train":
        return [measure.train_rate(height, width, job.precision, job.xla, s.pairs, s.warmup, s.repeats)]
    if job.part == "inference":
        return [measure.inference_rate(height, width, job.precision, s.inference_batch, s.warmup, s.repeats)]
    return [measure.pipeline_rate(height, width, s.pairs, s.synthetic_pairs, s.pipeline_batches,
                                  s.warmup, s.repeats)]


def run_job(job: Job, settings: Settings) -> list[dict]:
    """Runs `job` in this process; restores the global Keras policy afterwards."""
    policy = keras.mixed_precision.global_policy()
    start_peak = measure.peak_rss_mib()
    measure.reset_gpu_memory_peak()
    start = time.perf_counter()
    try:
        records = _measure(job, settings)
    finally:
        keras.mixed_precision.set_global_policy(policy)
        gc.collect()
    memory = {
        "peak_rss_mib": measure.peak_rss_mib(),
        # Exact only in a fresh process (--isolate): an earlier, higher peak hides a later one.
        "rss_growth_mib": measure.peak_rss_mib() - start_peak,
        "gpu_peak_mib": measure.gpu_memory_peak_mib(),
        "isolated": settings.isolate,
        "wall_seconds": time.perf_counter() - start,
    }
    return [{**job.fields(), **record, **memory, "status": "ok"} for record in records]


def run_isolated(job: Job, settings: Settings) -> list[dict]:
    """Runs `job` in a fresh `python -m rmd_tf.bench.main --job=...` and reads its records."""
    with tempfile.TemporaryDirectory() as folder:
        output = Path(folder) / "job.json"
        command = [sys.executable, "-m", "rmd_tf.bench.main", f"--job={job.spec()}", f"--output={output}"]
        for name in FORWARDED_FLAGS:
            value = getattr(settings, name)
            command.append(f"--{name}={','.join(map(str, value)) if isinstance(value, tuple) else value}")
        # The child imports this very rmd_tf, wherever the parent found it.
        package_root = str(Path(__file__).resolve().parents[2])
        search_path = os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")]))
        environment = {"TF_CPP_MIN_LOG_LEVEL": "2", **os.environ, "PYTHONPATH": search_path}
        finished = subprocess.run(command, check=False, capture_output=True, text=True, env=environment)
        if finished.returncode != 0 or not output.is_file():
            lines = [line for line in finished.stderr.splitlines() if line.strip()]
            reason = f"signal {-finished.returncode} (out of memory?)" if finished.returncode < 0 else \
                f"exit status {finished.returncode}"
            raise RuntimeError(f"the child process ended with {reason}: " + " | ".join(lines[-3:]))
        return json.loads(output.read_text(encoding="utf-8"))["records"]


def progress_line(record: dict) -> str:
    """One finished measurement in words."""
    what = " ".join(str(record[key]) for key in ("op", "dtype") if key in record)
    if record["status"] != "ok":
        return f"{what} {record['status']}: {record['note']}".strip()
    return (f"{what} {_number(record['rate'])} {record['unit']} ({_number(record['rate_low'])}-"
            f"{_number(record['rate_high'])}), peak RSS {_number(record['peak_rss_mib'])} MiB").strip()


# -------------------------------------------------------------------- report
def add_derived_figures(records: list[dict], pairs: int) -> None:
    """Adds GFLOP/s and the fraction of the conv peak (train, inference) and the pipeline's
    rate relative to training, in place."""
    ok = [r for r in records if r["status"] == "ok"]
    conv_peaks = {r["dtype"]: r["rate"] for r in ok if r["part"] == "peaks" and r["op"] == "conv3x3"}
    for record in ok:
        if record["part"] not in ("train", "inference"):
            continue
        forward = record["model_flops"]["forward"]
        # Per image: a training image costs forward + backward = 3 x forward.
        per_image = train_step_flops(forward, pairs) // (2 * pairs) if record["part"] == "train" else forward
        record["flops_per_image"] = per_image
        for key in ("rate", "rate_low", "rate_high"):
            record[key.replace("rate", "gflops")] = record[key] * per_image / 1e9
        peak = conv_peaks.get(measure.POLICY_COMPUTE_DTYPE[record["precision"]])
        record["fraction_of_conv_peak"] = None if peak is None else record["gflops"] / peak
    for record in ok:
        if record["part"] != "pipeline":
            continue
        trained = [r for r in ok if r["part"] == "train" and r["size"] == record["size"]]
        if trained:
            fastest = max(trained, key=lambda r: r["rate"])
            record["relative_to_training"] = record["rate"] / (fastest["rate"] / 2)  # images -> pairs
            record["training_reference"] = config_label(fastest)


def config_label(record: dict) -> str:
    if record["part"] == "peaks":
        return record["precision"]
    if record["part"] == "pipeline":
        return "augmented"
    label = record["precision"]
    return label if record.get("xla") is None else f"{label}, XLA {'on' if record['xla'] else 'off'}"


def _number(value: float) -> str:
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.3g}"


def table_row(record: dict) -> list[str]:
    part = f"{record['op']} peak" if "op" in record else record["part"]
    size = record.get("shape") if record["part"] == "peaks" else record.get("size")
    cells = [config_label(record), size or "all", part]
    if record["status"] != "ok":
        return cells + [f"{record['status']}: {record['note']}", "", "", "", ""]
    gflops = record["rate"] if record["part"] == "peaks" else record.get("gflops")
    if record["part"] == "pipeline":
        relative = record.get("relative_to_training")
        fraction = "-" if relative is None else f"{relative:.2f}x training"
    else:
        fraction = record.get("fraction_of_conv_peak")
        fraction = "-" if fraction is None or record["part"] == "peaks" else f"{fraction:.1%}"
    memory = _number(record["peak_rss_mib"])
    if record.get("isolated"):
        memory += f" (+{_number(record['rss_growth_mib'])})"
    if record.get("gpu_peak_mib") is not None:
        memory += f", GPU {_number(record['gpu_peak_mib'])}"
    return cells + [
        f"{_number(record['rate'])} {record['unit']}",
        f"{_number(record['rate_low'])}-{_number(record['rate_high'])}",
        "-" if gflops is None else _number(gflops),
        fraction,
        memory,
    ]


def markdown_table(records: list[dict]) -> str:
    header = ["config", "size", "part", "rate", "spread", "GFLOP/s", "of peak", "peak RSS MiB"]
    rows = [header, ["---"] * len(header)] + [table_row(r) for r in records]
    return "\n".join("| " + " | ".join(row) + " |" for row in rows)


CONVENTIONS = {
    "rate": "work / median call time over --repeats calls after --warmup; spread: slowest..fastest call",
    "flops": "multiply-adds x 2 of conv and dense layers, counted on the model (rmd_tf.bench.flops); "
             "bias, batch norm, activations and the warp/loss are left out",
    "train_flops": "3 x forward FLOPs per image, 2 images per pair",
    "inference_flops": "forward FLOPs per image (the signature's resize and exp are left out)",
    "fraction_of_conv_peak": "GFLOP/s over the measured 3x3 conv peak of the policy's compute dtype",
    "pipeline": "pairs/s over the fastest training configuration's pairs/s at the same size",
    "memory": "peak_rss_mib: the process's peak resident memory after the measurement; with "
              "--isolate each measurement has its own process and rss_growth_mib is its growth over "
              "the process's start-up; without, the peak is a running one over all earlier measurements",
}


def main(argv: Sequence[str], flag_values: flags.FlagValues = FLAGS) -> int:
    """Runs the planned jobs, prints the table and writes the JSON; 1 when a job failed."""
    if len(argv) > 1:
        raise InputError(f"unexpected arguments: {list(argv[1:])}")
    settings = settings_from_flags(flag_values)
    if flag_values.job:
        records = run_job(Job.parse(flag_values.job), settings)
        Path(settings.output).write_text(json.dumps({"records": records}), encoding="utf-8")
        return 0
    jobs, records = plan_jobs(settings, bool(measure.gpus()))
    for index, job in enumerate(jobs, 1):
        label = f"[rmd-bench {index}/{len(jobs)}] {job.spec()}"
        print(f"{label} ...", flush=True)
        start = time.perf_counter()
        try:
            done = run_isolated(job, settings) if settings.isolate else run_job(job, settings)
        except Exception as error:  # noqa: BLE001  (one failed configuration must not end a long run)
            logging.warning("%s failed", job.spec(), exc_info=not settings.isolate)
            done = [{**job.fields(), "status": "failed", "note": f"{type(error).__name__}: {error}"}]
        for record in done:
            print(f"{label} {progress_line(record)} [{time.perf_counter() - start:.0f} s]", flush=True)
        records.extend(done)
    add_derived_figures(records, settings.pairs)
    model_flops = {r["size"]: r["model_flops"] for r in records if "model_flops" in r}
    for size, counted in model_flops.items():
        split = f" (encoder {counted['encoder'] / 1e9:.2f}, decoder {counted['decoder'] / 1e9:.2f})" \
            if "encoder" in counted else ""
        print(f"Relative DepthNet at {size}: {counted['forward'] / 1e9:.2f} GFLOP forward per image{split}")
    print(markdown_table(records), flush=True)
    report = {
        "device": measure.describe_device(),
        "settings": dataclasses.asdict(settings),
        "conventions": CONVENTIONS,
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
