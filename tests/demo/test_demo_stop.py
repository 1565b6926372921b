"""Ctrl-C or SIGTERM in `rmd-demo` outside training: one line, exit 1, and the stage redone on a rerun.

(Inside training the trainer saves a checkpoint: tests/faults/test_faults_training.py.)
"""

from __future__ import annotations

import sys

import pytest
from process_helpers import stop_once_ready

from rmd_tf.demo.workspace import DONE_FILE


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM"])
def test_a_stop_while_rendering_is_one_line_exit_1_and_leaves_the_stage_unfinished(tmp_path, signal_name):
    workspace = tmp_path / "demo"
    child = stop_once_ready([sys.executable, "-m", "rmd_tf.demo.main", f"--workspace={workspace}",
                             "--stereo_pairs=400"], "[rmd-demo] workspace", signal_name, timeout=120)
    stderr = child.stderr
    assert child.returncode == 1, stderr
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1] == (f"[rmd-demo] stopped by {signal_name}; finished stages are kept: "
                                               "rerun the same command to continue")
    assert not list(workspace.rglob(DONE_FILE))  # the rendering did not finish: a rerun redoes it
