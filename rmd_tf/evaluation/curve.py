"""Learning curves: a run's kept checkpoints evaluated on held-out benchmarks, step by step.

    rows = evaluate_checkpoints(run_dir, benchmarks, label="st", csv_path=work / "curve.csv")

Each checkpoint is scored exactly as `rmd-evaluate --model=<run> --checkpoint=<prefix>` scores
it: the weights and the batch-norm statistics saved with them (recomputed for those weights
before every save, `rmd_tf.train.trainer`), the serving module of an export, the benchmark's
protocol (median-scaled where the paper's tables are). One model is built per run and each
checkpoint restored into it in turn.

The CSV has one row per (run, step, benchmark): `run,step,benchmark,images,<METRICS...>`. It is
rewritten whole after each checkpoint, so a cut evaluation keeps what it finished, and a rerun
evaluates only the checkpoints that have no rows yet.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from collections.abc import Callable, Iterable
from pathlib import Path

from absl import logging

from rmd_tf.errors import FormatError
from rmd_tf.evaluation.evaluate import BenchmarkResult, evaluate_benchmark, serving_predictor
from rmd_tf.evaluation.metrics import METRICS
from rmd_tf.fileio import write_text_atomic
from rmd_tf.run_dir import RunDir

COLUMNS = ("run", "step", "benchmark", "images", *METRICS)


def read_curve(path: Path) -> list[dict]:
    """The rows of a curve CSV (numbers as numbers); [] when there is no file yet."""
    if not path.is_file():
        return []
    rows = []
    for row in csv.DictReader(io.StringIO(path.read_text(encoding="utf-8"))):
        if set(COLUMNS) - set(row):
            raise FormatError(f"{path}: not a learning-curve file (expected the columns {', '.join(COLUMNS)})")
        rows.append({"run": row["run"], "step": int(row["step"]), "benchmark": row["benchmark"],
                     "images": int(row["images"]), **{m: float(row[m]) for m in METRICS}})
    return rows


def write_curve(path: Path, rows: Iterable[dict]) -> None:
    """Writes the rows sorted by run, step and benchmark (atomically)."""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in sorted(rows, key=lambda r: (r["run"], r["step"], r["benchmark"])):
        writer.writerow({k: (f"{row[k]:.6g}" if k in METRICS else row[k]) for k in COLUMNS})
    write_text_atomic(path, out.getvalue())


def result_rows(label: str, step: int, results: Iterable[BenchmarkResult]) -> list[dict]:
    """One row per benchmark result of run `label` at `step`."""
    rows = []
    for result in results:
        if not result.scores:
            raise FormatError(f"benchmark {result.key}: no image could be evaluated")
        rows.append({"run": label, "step": step, "benchmark": result.key, "images": len(result.scores),
                     **result.mean})
    return rows


def score_rows(label: str, step: int, benchmarks: dict, module) -> list[dict]:
    """One row per benchmark for a serving `module` (an export or `DepthExport`) at `step`."""
    results = [dataclasses.replace(evaluate_benchmark(benchmark, serving_predictor(module), batch_size=8), key=key)
               for key, benchmark in benchmarks.items()]
    return result_rows(label, step, results)


def evaluate_checkpoints(run_dir: Path, benchmarks: dict, label: str, csv_path: Path,
                         select: Callable[[list[int]], list[int]] | None = None,
                         only_recalibrated: bool = False) -> list[dict]:
    """Evaluates every kept checkpoint of `run_dir` that `csv_path` has no rows for (as run `label`).

    Args:
        benchmarks: key -> benchmark reader (`rmd_tf.evaluation.benchmarks`).
        select: picks the steps to evaluate from the kept ones (default: all).
        only_recalibrated: leave out checkpoints not (yet) listed with recomputed batch-norm
            statistics: while a run trains, a checkpoint is listed just after it is written.

    Returns:
        All rows of the CSV after the update (as `read_curve` reads them).
    """
    from rmd_tf.export.saved_model import DepthExport
    from rmd_tf.train.restore import load_trained_model, restore_weights

    run = RunDir(run_dir)
    rows = read_curve(csv_path)
    done = {r["step"] for r in rows if r["run"] == label}
    kept = dict(run.checkpoint_list())
    if only_recalibrated:
        listed = run.bn_statistics()
        kept = {step: path for step, path in kept.items() if Path(path).name in listed}
    steps = [s for s in (select(sorted(kept)) if select else sorted(kept)) if s not in done]
    if not steps:
        return rows
    model, config = load_trained_model(run_dir, kept[steps[0]])
    module = DepthExport(model, config.data.pipeline.height, config.data.pipeline.width)
    for step in steps:
        restore_weights(model, run, kept[step])
        new = score_rows(label, step, benchmarks, module)
        rows += new
        write_curve(csv_path, rows)
        logging.info("%s step %d: %s", label, step,
                     ", ".join(f"{r['benchmark']} abs_rel {r['abs_rel']:.3f}" for r in new))
    return read_curve(csv_path)


def evenly_spaced(count: int) -> Callable[[list[int]], list[int]]:
    """A `select` keeping at most `count` steps spread over the run, the last one always."""
    def select(steps: list[int]) -> list[int]:
        if len(steps) <= count:
            return steps
        picks = {steps[round(i * (len(steps) - 1) / (count - 1))] for i in range(count)} if count > 1 else set()
        return sorted(picks | {steps[-1]})
    return select


def curve_table(rows: list[dict], metric: str = "abs_rel", titles: dict[str, str] | None = None,
                order: list[str] = ()) -> str:
    """A Markdown table: one line per step, one column per (benchmark, run), `metric` in the cells
    (a column is named by its benchmark alone when there is one run).

    Args:
        titles: benchmark key -> its column title (default: the key).
        order: benchmark keys and run names in the order wanted; others follow as they come.
    """
    def ordered(values):
        present = list(dict.fromkeys(values))
        return [v for v in order if v in present] + [v for v in present if v not in order]

    runs, keys = ordered(r["run"] for r in rows), ordered(r["benchmark"] for r in rows)
    cells = {(r["run"], r["step"], r["benchmark"]): r[metric] for r in rows}
    titles = titles or {}
    columns = [(run, key) for key in keys for run in runs]
    named = (lambda run, key: f"{titles.get(key, key)} {run}") if len(runs) > 1 else (lambda run, key: titles.get(key, key))
    lines = ["| step | " + " | ".join(named(run, key) for run, key in columns) + " |",
             "| ---: | " + " | ".join("---:" for _ in columns) + " |"]
    for step in sorted({r["step"] for r in rows}):
        values = [cells.get((run, step, key)) for run, key in columns]
        lines.append(f"| {step} | " + " | ".join("" if v is None else f"{v:.3f}" for v in values) + " |")
    return "\n".join(lines) + "\n"


def series(rows: list[dict], benchmark: str, metric: str = "abs_rel") -> dict[str, tuple[list[int], list[float]]]:
    """run -> (steps, values) of `metric` on `benchmark`, by step."""
    out: dict[str, tuple[list[int], list[float]]] = {}
    for row in sorted((r for r in rows if r["benchmark"] == benchmark), key=lambda r: (r["run"], r["step"])):
        steps, values = out.setdefault(row["run"], ([], []))
        steps.append(row["step"])
        values.append(row[metric])
    return out
