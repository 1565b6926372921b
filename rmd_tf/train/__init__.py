"""Training: the train step, the LR schedule, the absl-driven loop."""
