"""Checks the TensorFlow installation, with a clear message when it is missing or doubled.

`import rmd_tf` runs `check_tensorflow_installation`, which reads package metadata only: TensorFlow
itself is imported by the modules that use it, so a tool's `--help` answers without it.

rmd_tf does not depend on a TensorFlow distribution directly: the `cpu` extra
installs `tensorflow-cpu`, the `gpu` extra installs `tensorflow[and-cuda]`.
Both provide the same `tensorflow` module, so having both installed means one
silently shadows the other.
"""

import importlib.util
from importlib import metadata

_DISTRIBUTIONS = ("tensorflow", "tensorflow-cpu", "tensorflow-intel", "tensorflow-macos")


def installed_tensorflow_distributions() -> list[str]:
    """Names of the installed distributions that provide the `tensorflow` module."""
    found = []
    for name in _DISTRIBUTIONS:
        try:
            metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
        found.append(name)
    return found


def check_tensorflow_installation() -> None:
    """Raises ImportError naming the fix when no TensorFlow, or more than one, is installed."""
    found = installed_tensorflow_distributions()
    if len(found) > 1:
        raise ImportError(
            "rmd_tf: several TensorFlow distributions are installed "
            f"({', '.join(found)}); they shadow each other. Keep one: "
            "`pip uninstall " + " ".join(found) + "`, then "
            '`pip install "rmd_tf[cpu]"` or `pip install "rmd_tf[gpu]"`.'
        )
    if not found and importlib.util.find_spec("tensorflow") is None:
        raise ImportError(_MISSING)


_MISSING = (
    "rmd_tf needs TensorFlow 2.21. Install the project with one extra: "
    '`pip install ".[cpu]"` (tensorflow-cpu) or `pip install ".[gpu]"` (CUDA build).'
)

