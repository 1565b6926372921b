"""What the workers of a multi-worker run agree on while they train (`rmd_tf.train.workers` says
who is who): whether to stop, and that one of them is gone.

Each worker runs the same steps; a stop asked of one of them (SIGTERM, SIGINT, its time limit)
is voted on after every step with one small all-reduce, so all save the same step and stop
together. A worker that dies breaks the collectives: TensorFlow reports it to the others as one
of `LOST_WORKER_ERRORS` (at once when its connection closes; through the coordination service's
heartbeats when its machine is gone), and every worker stops naming it.
"""

from __future__ import annotations

import tensorflow as tf

from rmd_tf.train.workers import WorkerRole

#: What the workers vote on after each step, in this order.
STOP_REASONS = ("SIGTERM", "SIGINT", "time limit")
#: How TensorFlow reports a peer that died or cannot be reached (collectives aborted).
LOST_WORKER_ERRORS = (tf.errors.UnavailableError, tf.errors.DeadlineExceededError, tf.errors.AbortedError,
                      tf.errors.CancelledError)


class StopVote:
    """The reasons to stop that any worker has, after each step (an all-reduce of 3 numbers)."""

    def __init__(self, strategy: tf.distribute.Strategy):
        @tf.function
        def summed(local: tf.Tensor) -> tf.Tensor:
            return strategy.reduce(tf.distribute.ReduceOp.SUM, strategy.run(tf.identity, args=(local,)), axis=None)

        self._summed = summed

    def __call__(self, sigterm: bool = False, sigint: bool = False, time_limit: bool = False) -> list[str]:
        """The `STOP_REASONS` some worker voted for (this one's are the arguments)."""
        votes = self._summed(tf.constant([float(sigterm), float(sigint), float(time_limit)]))
        return [reason for reason, count in zip(STOP_REASONS, votes.numpy()) if count > 0]

    def barrier(self) -> None:
        """Returns once every worker got here (a vote for nothing)."""
        self()


def lost_message(role: WorkerRole, step: int, error: tf.errors.OpError, latest_checkpoint: str | None) -> str:
    """The one line a worker stops with when another one is lost."""
    reason = next((line.strip() for line in (error.message or "").splitlines() if line.strip()), type(error).__name__)
    kept = f"The last checkpoint is {latest_checkpoint}" if latest_checkpoint else "The run folder's last checkpoint stays"
    return (f"{role.name}: lost contact with another worker at step {step} ({type(error).__name__}: {reason[:200]}); "
            f"every worker stops. {kept}: rerun every worker's command to resume")
