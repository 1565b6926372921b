"""The report of `rmd-bench`: derived figures (GFLOP/s, fraction of peak), progress lines, the tables."""

from __future__ import annotations

from rmd_tf.bench.device import POLICY_COMPUTE_DTYPE
from rmd_tf.bench.flops import train_step_flops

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
    "process_seconds": "with --isolate: the job's process from its start to its exit, imports included",
    "startup": "one fresh process per configuration (with --isolate): seconds of the model build, of the "
               "optimizer and TrainStep build, of tracing the step, of its first call (trace included) and "
               "of its second; each call until its loss is on the host; overhead = first - second; with train "
               "also asked for, the train job's own first two steps",
    "predict_cli": "wall seconds of whole commands (start to exit), medians over --repeats rounds after "
                   "--warmup rounds, each round running import tensorflow, rmd-predict with the SavedModel, "
                   "with the .onnx and with the .tflite file (no TensorFlow), rmd-predict --help",
}


def progress_line(record: dict) -> str:
    """One finished measurement in words."""
    what = " ".join(str(record[key]) for key in ("op", "dtype") if key in record)
    if "workers" in record:  # a preprocessing part
        what = f"--num_workers={record['workers']}: {_number(record['wall_seconds_median'])} s,"
    if record["status"] != "ok":
        return f"{what} {record['status']}: {record['note']}".strip()
    memory = f", peak RSS {_number(record['peak_rss_mib'])} MiB" if "peak_rss_mib" in record else ""
    if record["part"] == "startup":
        trace = "" if record["trace_seconds"] is None else f" (trace {_number(record['trace_seconds'])} s)"
        return (f"first step {_number(record['first_step_seconds'])} s{trace}, second "
                f"{_number(record['second_step_seconds'])} s, model build {_number(record['model_build_seconds'])} s"
                f"{memory}")
    if record["part"] == "predict_cli":
        exports = "".join(f", {kind} {_number(record[f'predict_{kind}_seconds'])} s" for kind in ("onnx", "tflite")
                          if record.get(f"predict_{kind}_seconds") is not None)
        return (f"rmd-predict SavedModel {_number(record['predict_seconds'])} s{exports}, import tensorflow "
                f"{_number(record['import_tensorflow_seconds'])} s, --help {_number(record['help_seconds'])} s "
                f"(medians of {record['repeats']})")
    return (f"{what} {_number(record['rate'])} {record['unit']} ({_number(record['rate_low'])}-"
            f"{_number(record['rate_high'])}){memory}").strip()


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
        peak = conv_peaks.get(POLICY_COMPUTE_DTYPE[record["precision"]])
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
    """The configuration of a record in words: 'float32, XLA on', 'augmented', 'bfloat16' (peaks)."""
    if record["part"] == "peaks":
        return record["precision"]
    if record["part"] == "pipeline":
        if "augment" not in record:  # a failed job: nothing was measured
            return "-"
        label = "augmented" if record["augment"] else "not augmented"
        if record.get("manifests"):
            return f"{label}, from {len(record['manifests'])} manifest(s)"
        return label if record["source_size"] == record["size"] else f"{label}, from {record['source_size']} PNGs"
    label = record["precision"]
    return label if record.get("xla") is None else f"{label}, XLA {'on' if record['xla'] else 'off'}"


def _number(value: float) -> str:
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.3g}"


def table_row(record: dict) -> list[str]:
    """The cells of one record in `markdown_table`'s columns."""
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
    return cells + [
        f"{_number(record['rate'])} {record['unit']}",
        f"{_number(record['rate_low'])}-{_number(record['rate_high'])}",
        "-" if gflops is None else _number(gflops),
        fraction,
        _memory_cell(record),
    ]


def _memory_cell(record: dict) -> str:
    """'2100 (+1450), GPU 9000': the peak RSS, its growth in an isolated process, the GPU's peak (MiB)."""
    memory = _number(record["peak_rss_mib"])
    if record.get("isolated"):
        memory += f" (+{_number(record['rss_growth_mib'])})"
    if record.get("gpu_peak_mib") is not None:
        memory += f", GPU {_number(record['gpu_peak_mib'])}"
    return memory


def _seconds(value: float | None) -> str:
    return "-" if value is None else _number(value)


def startup_row(record: dict) -> list[str]:
    """The cells of one startup record in `startup_table`'s columns."""
    cells = [config_label(record), record["size"] or "all"]
    if record["status"] != "ok":
        return cells + [f"{record['status']}: {record['note']}"] + [""] * 7
    keys = ("model_build_seconds", "step_build_seconds", "trace_seconds", "first_step_seconds",
            "second_step_seconds", "first_step_overhead_seconds", "process_seconds")
    cells += [_seconds(record.get(key)) for key in keys]
    if record["retraced"]:
        cells[4] += " (traced again at the first call)"
    return cells + [_memory_cell(record)]


def predict_cli_row(record: dict) -> list[str]:
    """The cells of one predict_cli record in `predict_cli_table`'s columns: medians (slowest-fastest run)."""
    cells = [record["size"]]
    if record["status"] != "ok":
        return cells + [f"{record['status']}: {record['note']}"] + [""] * 5
    runs = record["seconds_all"]

    def spread(name: str) -> str:
        if record.get(f"{name}_seconds") is None:
            return "not run: " + record.get("left_out", {}).get(name, "no such variant in this record")
        return f"{_number(record[f'{name}_seconds'])} ({_number(min(runs[name]))}-{_number(max(runs[name]))})"

    return cells + [spread("import_tensorflow"), spread("predict"), _number(record["predict_over_import_seconds"]),
                    spread("predict_onnx"), spread("predict_tflite"), spread("help")]


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    return "\n".join("| " + " | ".join(row) + " |" for row in [header, ["---"] * len(header), *rows])


def markdown_table(records: list[dict]) -> str:
    """Every record as a row of a Markdown table (config, size, part, rate, spread, GFLOP/s, ...)."""
    header = ["config", "size", "part", "rate", "spread", "GFLOP/s", "of peak", "peak RSS MiB"]
    return _markdown(header, [table_row(r) for r in records])


def startup_table(records: list[dict]) -> str:
    """Startup records as a Markdown table of seconds."""
    header = ["config", "size", "model build s", "step build s", "trace s", "first step s", "second step s",
              "first-step overhead s", "process s", "peak RSS MiB"]
    return _markdown(header, [startup_row(r) for r in records])


def predict_cli_table(records: list[dict]) -> str:
    """predict_cli records as a Markdown table of wall seconds (model size: the SavedModel's)."""
    header = ["model size", 'python -c "import tensorflow" s', "rmd-predict SavedModel s (one 741x500 image)",
              "SavedModel - import s", "rmd-predict .onnx s", "rmd-predict .tflite s", "rmd-predict --help s"]
    return _markdown(header, [predict_cli_row(r) for r in records])


def tables(records: list[dict]) -> list[str]:
    """The tables of `records` (no preprocessing records): rates, then start-up, then predict_cli; none empty."""
    startup = [r for r in records if r["part"] == "startup"]
    predict = [r for r in records if r["part"] == "predict_cli"]
    rates = [r for r in records if r["part"] not in ("startup", "predict_cli")]
    made = [markdown_table(rates)] if rates else []
    made += [startup_table(startup)] if startup else []
    return made + ([predict_cli_table(predict)] if predict else [])
