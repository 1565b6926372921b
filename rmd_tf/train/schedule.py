"""The paper's learning-rate schedule: LR(it) = lr · (1 - it / max_it)^0.9."""

from __future__ import annotations

import keras


def paper_learning_rate(
    initial_learning_rate: float, max_steps: int, power: float = 0.9
) -> keras.optimizers.schedules.LearningRateSchedule:
    """Polynomial decay from `initial_learning_rate` to 0 at `max_steps`.

    Keras' PolynomialDecay computes (lr - end) (1 - min(it, T) / T)^power + end,
    which with end = 0 is the paper's formula.
    """
    if max_steps <= 0:
        raise ValueError(f"max_steps must be positive, got {max_steps}")
    return keras.optimizers.schedules.PolynomialDecay(
        initial_learning_rate, decay_steps=max_steps, end_learning_rate=0.0, power=power
    )
