"""Evaluation: metrics (pure functions), benchmark readers, the batch evaluation job."""
