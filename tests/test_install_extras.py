"""The install: the `gpu` extra asks for the TensorFlow of the `cpu` extra, pip resolves both to one
version (slow: it needs the package index), and `import rmd_tf` refuses two TensorFlow
distributions, or none, with its one-line message (docs/install.md, "GPU")."""

import json
import os
import runpy
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import setuptools
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPOSITORY = Path(__file__).resolve().parents[1]


def declared_extras(monkeypatch) -> dict[str, list[Requirement]]:
    """setup.py's extras_require, read by running setup.py with setuptools.setup replaced."""
    captured = {}
    monkeypatch.setattr(setuptools, "setup", lambda **settings: captured.update(settings))
    monkeypatch.chdir(REPOSITORY)
    runpy.run_path(str(REPOSITORY / "setup.py"))
    return {name: [Requirement(text) for text in texts] for name, texts in captured["extras_require"].items()}


def test_the_gpu_extra_asks_for_the_cpu_extras_tensorflow_versions(monkeypatch):
    extras = declared_extras(monkeypatch)
    [cpu], [gpu] = extras["cpu"], extras["gpu"]
    assert (cpu.name, cpu.extras) == ("tensorflow-cpu", set())
    assert (gpu.name, gpu.extras) == ("tensorflow", {"and-cuda"})  # the CUDA libraries come with it
    assert cpu.specifier == gpu.specifier and "2.21.0" in cpu.specifier and "2.22.0" not in cpu.specifier


def resolved(python: Path, extra: str, report: Path) -> dict[str, str]:
    """Name -> version of everything `pip install ".[extra]"` would install into an empty environment."""
    finished = subprocess.run(
        [str(python), "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet", "--report", str(report),
         f"{REPOSITORY}[{extra}]"],
        capture_output=True, text=True, timeout=900)
    assert finished.returncode == 0, finished.stderr[-3000:]
    installs = json.loads(report.read_text(encoding="utf-8"))["install"]
    return {canonicalize_name(item["metadata"]["name"]): item["metadata"]["version"] for item in installs}


@pytest.mark.slow  # pip resolves both extras from the package index: about 2 minutes
def test_pip_resolves_the_gpu_extra_to_the_cpu_extras_tensorflow(tmp_path):
    subprocess.run([sys.executable, "-m", "venv", str(tmp_path / "venv")], check=True, timeout=300)
    python = tmp_path / "venv" / "bin" / "python"
    cpu = resolved(python, "cpu", tmp_path / "cpu.json")
    gpu = resolved(python, "gpu", tmp_path / "gpu.json")
    assert "tensorflow" not in cpu and "tensorflow-cpu" not in gpu  # one TensorFlow distribution each
    assert gpu["tensorflow"] == cpu["tensorflow-cpu"] and gpu["tensorflow"].startswith("2.21.")
    assert gpu["keras"] == cpu["keras"]
    assert any(name.startswith("nvidia-cudnn") for name in gpu)  # tensorflow[and-cuda] brought CUDA


def import_rmd_tf(path_entries: list[Path], isolated: bool = False) -> subprocess.CompletedProcess:
    """`import rmd_tf` in a child process with `path_entries` in front of its sys.path."""
    code = textwrap.dedent(f"""
        import sys
        sys.path[:0] = {[str(entry) for entry in path_entries]!r}
        import rmd_tf
    """)
    options = ["-I", "-S"] if isolated else []  # -S: no site-packages, so no TensorFlow at all
    environment = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    return subprocess.run([sys.executable, *options, "-c", code], capture_output=True, text=True, timeout=120,
                          env=environment)


def test_import_rmd_tf_refuses_two_tensorflow_distributions_with_one_line(tmp_path):
    """tensorflow-cpu is installed here; a `tensorflow` distribution's metadata (what `pip install
    ".[gpu]"` leaves) is put on the path beside it."""
    info = tmp_path / "tensorflow-2.21.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: tensorflow\nVersion: 2.21.0\n", encoding="utf-8")
    finished = import_rmd_tf([tmp_path, REPOSITORY])
    assert finished.returncode == 1
    last = finished.stderr.strip().splitlines()[-1]
    assert last == ("ImportError: rmd_tf: several TensorFlow distributions are installed (tensorflow, tensorflow-cpu); "
                    "they shadow each other. Keep one: `pip uninstall tensorflow tensorflow-cpu`, then "
                    '`pip install "rmd_tf[cpu]"` or `pip install "rmd_tf[gpu]"`.')
    assert import_rmd_tf([REPOSITORY]).returncode == 0  # without the second one it imports


def test_import_rmd_tf_without_tensorflow_names_the_extras():
    finished = import_rmd_tf([REPOSITORY], isolated=True)
    assert finished.returncode == 1
    assert finished.stderr.strip().splitlines()[-1] == (
        'ImportError: rmd_tf needs TensorFlow 2.21. Install the project with one extra: `pip install ".[cpu]"` '
        '(tensorflow-cpu) or `pip install ".[gpu]"` (CUDA build).')
