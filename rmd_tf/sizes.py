"""The image sizes Relative DepthNet takes: multiples of the encoder's total stride.

Free of TensorFlow, so the size flags are checked when parsed and `--help` stays instant.
"""

from __future__ import annotations

from rmd_tf.errors import InputError

# The encoder's total stride (ResNet50: five halvings).
SIZE_MULTIPLE = 32


def check_input_size(height: int | None, width: int | None) -> None:
    """Raises InputError unless both sides are positive multiples of 32 (None: not fixed)."""
    for name, size in (("height", height), ("width", width)):
        if size is not None and (size <= 0 or size % SIZE_MULTIPLE):
            raise InputError(
                f"input {name} must be a positive multiple of {SIZE_MULTIPLE}, got {size}"
            )
