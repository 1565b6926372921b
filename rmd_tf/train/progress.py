"""The training progress line's arithmetic: the step rate after the first step, and the ETA."""

from __future__ import annotations


def duration(seconds: float) -> str:
    """H:MM:SS of a number of seconds (0 for a negative one)."""
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class StepRate:
    """Steps per second from the end of this process's first step on: the first step traces and
    compiles the step function (tens of seconds on a CPU), which would drag the rate and inflate
    the ETA for most of a short run."""

    def __init__(self):
        self.first: tuple[int, float] | None = None  # (step, time) when the first step ended

    def update(self, step: int, now: float) -> float | None:
        """The rate after step `step` ended at `now`; None after the first step (no rate yet)."""
        if self.first is None:
            self.first = (step, now)
            return None
        return (step - self.first[0]) / max(now - self.first[1], 1e-9)


def remaining_seconds(max_steps: int, step: int, rate: float, elapsed: float, max_minutes: float) -> float:
    """Seconds to max_steps at `rate` steps/s, or to the time limit (`max_minutes` after the loop
    started, `elapsed` seconds ago) when that comes first."""
    remaining = (max_steps - step) / max(rate, 1e-9)
    if max_minutes:
        remaining = min(remaining, max(60.0 * max_minutes - elapsed, 0.0))
    return remaining
