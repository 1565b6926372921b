"""Imports TensorFlow once, with a clear message when it is missing or doubled.

rmd_tf does not depend on a TensorFlow distribution directly: the `cpu` extra
installs `tensorflow-cpu`, the `gpu` extra installs `tensorflow[and-cuda]`.
Both provide the same `tensorflow` module, so having both installed means one
silently shadows the other.
"""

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


def import_tensorflow():
    found = installed_tensorflow_distributions()
    if len(found) > 1:
        raise ImportError(
            "rmd_tf: several TensorFlow distributions are installed "
            f"({', '.join(found)}); they shadow each other. Keep one: "
            "`pip uninstall " + " ".join(found) + "`, then "
            '`pip install "rmd_tf[cpu]"` or `pip install "rmd_tf[gpu]"`.'
        )
    try:
        import tensorflow as tf  # noqa: PLC0415
    except ImportError as error:
        raise ImportError(
            "rmd_tf needs TensorFlow 2.21. Install the project with one extra: "
            '`pip install ".[cpu]"` (tensorflow-cpu) or `pip install ".[gpu]"` '
            "(CUDA build)."
        ) from error
    return tf
