"""Checks shared by the text-format readers: numbers of a line, rotations read from a file."""

from __future__ import annotations

import numpy as np

from rmd_tf.errors import FormatError

# Largest accepted max |R^T R - I| of a rotation read from a file (values have ~7 digits).
ROTATION_TOLERANCE = 1e-3


def parse_numbers(tokens: list[str], where: str) -> np.ndarray:
    """The tokens as float64 [n].

    Args:
        tokens: the numbers of one line, as text.
        where: prefixes the error message (e.g. 'file:line: KEY').

    Raises:
        FormatError: for no tokens, a token that is not a number, or a non-finite value.
    """
    if not tokens:
        raise FormatError(f"{where}: no values")
    numbers = []
    for token in tokens:
        try:
            numbers.append(float(token))
        except ValueError:
            raise FormatError(f"{where}: {token!r} is not a number") from None
    numbers = np.array(numbers, dtype=np.float64)
    if not np.all(np.isfinite(numbers)):
        raise FormatError(f"{where}: non-finite value in {' '.join(tokens)[:80]!r}")
    return numbers


def is_number(text: str) -> bool:
    """Whether `float(text)` parses."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def rotation_problem(rotation: np.ndarray) -> str | None:
    """What is wrong with a [3, 3] rotation read from a file, or None when it is a rotation.

    Returns:
        'rotation is not orthonormal (...)' when max |R^T R - I| > ROTATION_TOLERANCE,
        'rotation is a reflection (det R < 0)', or None.
    """
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries: inf or nan, refused below
        error = float(np.max(np.abs(rotation.T @ rotation - np.eye(3))))
    if not error <= ROTATION_TOLERANCE:  # also catches nan
        return f"rotation is not orthonormal (max |R^T R - I| = {error:.3g})"
    if np.linalg.det(rotation) < 0:
        return "rotation is a reflection (det R < 0)"
    return None
