"""Learning-curve files, tables and figures (`rmd_tf.evaluation.curve`, `figures.metric_curves`).

A run's checkpoints evaluated for real are tested with the early-checkpoint statistics, in
tests/train/test_checkpoint_statistics.py, which trains the run.
"""

import cv2
import numpy as np
import pytest

from rmd_tf.demo import figures
from rmd_tf.errors import FormatError
from rmd_tf.evaluation import curve
from rmd_tf.evaluation.metrics import METRICS


def row(run, step, benchmark, abs_rel):
    return {"run": run, "step": step, "benchmark": benchmark, "images": 3,
            **{m: (abs_rel if m == "abs_rel" else 0.5) for m in METRICS}}


ROWS = [row("st", 200, "indoor", 0.20), row("st", 0, "indoor", 0.30), row("nost", 0, "indoor", 0.30),
        row("st", 0, "outdoor", 0.70), row("st", 200, "outdoor", 0.50)]


def test_a_curve_file_reads_back_sorted_and_a_foreign_file_is_refused(tmp_path):
    path = tmp_path / "curve.csv"
    assert curve.read_curve(path) == []
    curve.write_curve(path, ROWS)
    back = curve.read_curve(path)
    assert [(r["run"], r["step"], r["benchmark"]) for r in back] == [
        ("nost", 0, "indoor"), ("st", 0, "indoor"), ("st", 0, "outdoor"), ("st", 200, "indoor"),
        ("st", 200, "outdoor")]
    assert back[3]["abs_rel"] == pytest.approx(0.20) and back[3]["images"] == 3
    (tmp_path / "other.csv").write_text("name,abs_rel\na,0.1\n")
    with pytest.raises(FormatError, match="other.csv: not a learning-curve file"):
        curve.read_curve(tmp_path / "other.csv")


def test_the_table_has_a_line_per_step_and_a_column_per_test_set_and_run():
    table = curve.curve_table(ROWS, "abs_rel", {"indoor": "in"}, order=["st", "nost", "indoor"]).splitlines()
    assert table[0] == "| step | in st | in nost | outdoor st | outdoor nost |"
    assert table[2] == "| 0 | 0.300 | 0.300 | 0.700 |  |"
    assert table[3] == "| 200 | 0.200 |  | 0.500 |  |"  # a step a run has no row for stays blank
    single = curve.curve_table([r for r in ROWS if r["run"] == "st"], "abs_rel").splitlines()
    assert single[0] == "| step | indoor | outdoor |"


def test_series_and_evenly_spaced_steps():
    assert curve.series(ROWS, "indoor") == {"nost": ([0], [0.30]), "st": ([0, 200], [0.30, 0.20])}
    pick = curve.evenly_spaced(3)
    assert pick([50, 100, 150, 200, 250]) == [50, 150, 250]
    assert pick([50, 100]) == [50, 100]
    assert curve.evenly_spaced(1)([50, 100, 150]) == [150]  # the last is always kept


def test_metric_curves_draw_a_panel_per_test_set_and_a_line_per_run(tmp_path):
    path = tmp_path / "curve.png"
    figures.metric_curves(path, [("indoor", curve.series(ROWS, "indoor")), ("outdoor", curve.series(ROWS, "outdoor"))],
                          panel_size=(420, 300))
    image = cv2.imread(str(path))
    assert image.shape == (300, 840, 3)
    for colour in figures.COLOURS[:2]:  # st and nost, in the left panel
        assert np.any(np.all(image[:, :420] == colour, axis=-1))
    assert np.any(np.all(image[:, 420:] == figures.COLOURS[0], axis=-1))
    assert not np.any(np.all(image[:, 420:] == figures.COLOURS[1], axis=-1))  # outdoor has one run
