"""Markdown tables: this model beside the paper's published rows, and every metric per benchmark."""

from __future__ import annotations

from rmd_tf.evaluation.evaluate import BenchmarkResult
from rmd_tf.evaluation.metrics import METRICS
from rmd_tf.evaluation.paper_tables import COLUMN_NAMES, PAPER_TABLES

METRIC_HEADERS = {
    **COLUMN_NAMES,
    "log10": "log10",
    "delta1": "δ<1.25",
    "delta2": "δ<1.25²",
    "delta3": "δ<1.25³",
}


def _row(cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _table(headers, rows) -> list[str]:
    return [_row(headers), _row(["---"] * len(headers)), *(_row(r) for r in rows)]


def _value(value: float) -> str:
    return f"{value:.3f}"


def coverage(result: BenchmarkResult) -> str:
    """'n of N images evaluated; depth range, scaling; failures'."""
    protocol = result.protocol
    upper = "∞" if protocol.max_depth is None else f"{protocol.max_depth:g}"
    scaling = "median scaling" if protocol.median_scaling else "no scaling"
    text = (f"{len(result.scores)} of {result.total} images evaluated; depth "
            f"{protocol.min_depth:g}–{upper} m, {scaling}.")
    if result.failures:
        text += f" {len(result.failures)} failed (see per_image.csv)."
    return text


def paper_style_table(key: str, title: str, entries: list[tuple[str, str, str, dict | None]],
                      note: str = "") -> str:
    """The paper's table for benchmark `key` with `entries` added in bold.

    Args:
        entries: (method, supervision, training set, mean metrics or None) per evaluated model.
        note: a line printed under the table (coverage, protocol).

    Benchmarks without a table in the paper (folder, middlebury) get every metric.
    """
    lines = [f"### {title}", ""]
    if key in PAPER_TABLES:
        number, (columns, published) = PAPER_TABLES[key]
        rows = [[m, s, t, *(_value(v) for v in values)] for m, s, t, values in published]
        for method, supervision, training_set, mean in entries:
            rows.append([f"**{method}**", supervision, training_set,
                         *(f"**{_value(mean[c])}**" if mean else "—" for c in columns)])
        headers = ["Method", "Supervision", "Training set", *(COLUMN_NAMES[c] for c in columns)]
        lines += [f"Published rows from the paper's {number}; bold rows are evaluations made here.", ""]
    else:
        rows = [[method, supervision, training_set, *(_value(mean[m]) if mean else "—" for m in METRICS)]
                for method, supervision, training_set, mean in entries]
        headers = ["Method", "Supervision", "Training set", *(METRIC_HEADERS[m] for m in METRICS)]
    lines += _table(headers, rows)
    return "\n".join([*lines, "", note, ""] if note else [*lines, ""])


def all_metrics_table(results: list[BenchmarkResult]) -> str:
    """One row per benchmark with every metric and the image counts."""
    headers = ["Benchmark", "Images", "Failed", *(METRIC_HEADERS[m] for m in METRICS)]
    rows = []
    for result in results:
        mean = result.mean
        rows.append([result.title, len(result.scores), len(result.failures),
                     *(_value(mean[m]) if mean else "—" for m in METRICS)])
    return "\n".join(_table(headers, rows)) + "\n"


def report_markdown(results: list[BenchmarkResult], method: str, supervision: str, training_set: str,
                    header: str = "") -> str:
    """The whole results.md: every metric, then one paper-style table per benchmark."""
    parts = ["# Evaluation results", ""]
    if header:
        parts += [header, ""]
    parts += ["## All metrics (lower is better except δ)", "", all_metrics_table(results)]
    parts += ["## Beside the paper's tables", ""]
    parts += [paper_style_table(r.key, r.title, [(method, supervision, training_set, r.mean)], coverage(r))
              for r in results]
    return "\n".join(parts)
