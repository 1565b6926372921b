"""experiments/export_memory.py: it counts the memory of every process an export starts, and
`rmd-export` of the full network at 256 x 512 stays under 3 GB for TFLite and ONNX (slow)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "export_memory.py"
MIB = 2**20
TARGET_BYTES = 3e9  # the target peak for rmd-export of a 256 x 512 model


def run_script(*args: str, timeout: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout,
                          check=False)


def table_rows(stdout: str) -> dict[str, list[float]]:
    """{format: [tree MiB, largest process MiB, wall s, export MB]} of the script's Markdown table."""
    rows = {}
    for line in stdout.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if len(cells) == 5 and re.fullmatch(r"[\d.]+", cells[1]):
            rows[cells[0]] = [float(cell) for cell in cells[1:]]
    return rows


def test_the_peak_sums_a_process_and_its_child_and_the_largest_is_one_of_them():
    """A process holding 300 MiB that starts a child holding 300 MiB: the tree's peak is both, the
    largest process's peak one (a sum of the root alone, or KiB read as bytes, fails)."""
    hold = "b = b'x' * (300 << 20); import time; time.sleep(1.5)"
    command = [sys.executable, "-c",
               f"import subprocess, sys; {hold.split(';')[0]}; subprocess.run([sys.executable, '-c', {hold!r}])"]
    code = ("import importlib.util, json, sys\n"
            f"spec = importlib.util.spec_from_file_location('export_memory', {str(SCRIPT)!r})\n"
            "module = importlib.util.module_from_spec(spec); spec.loader.exec_module(module)\n"
            "module.FLAGS(['export_memory'])\n"
            f"print(json.dumps(module.measure({command!r})))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert 600 < result["tree_mib"] < 800, result
    assert 300 < result["largest_mib"] < 400, result
    assert result["seconds"] > 1.5


def test_a_format_it_does_not_know_is_refused():
    done = run_script("--formats=tflite,coreml", timeout=60)
    assert done.returncode == 1 and "--formats: unknown ['coreml']" in done.stderr, done.stderr[-2000:]


@pytest.mark.slow  # about 2 minutes on 2 cores: the full network, exported in the three formats
def test_rmd_export_of_the_full_network_at_256x512_peaks_under_3_gb():
    done = run_script("--height=256", "--width=512", timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = table_rows(done.stdout)
    assert sorted(rows) == ["onnx", "saved_model", "tflite"], done.stdout
    for name, (tree, largest, seconds, export_mb) in rows.items():
        assert largest <= tree and seconds > 0 and 120 < export_mb < 140, (name, done.stdout)
    for name in ("tflite", "onnx"):
        assert rows[name][0] * MIB < TARGET_BYTES, (name, done.stdout)
