"""The layout of a training run folder, written down once.

    <model_dir>/
        flags.json      the run's settings, flat flag names -> values (a rerun reports changes)
        checkpoints/    tf.train.CheckpointManager files (model, optimizer, data position)
          bn_statistics.json  per checkpoint: the step and batches its batch-norm statistics were
                          recomputed at, for its weights (a checkpoint missing here has the
                          training's moving averages: runs from before, or a save cut short)
        train/          TensorBoard summaries

Everything that reads or writes a run (the trainer, restore, export, predict, evaluate, the
demo) goes through `RunDir`, so the names live here alone.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from rmd_tf.errors import FormatError
from rmd_tf.fileio import write_text_atomic

FLAGS_FILE = "flags.json"
CHECKPOINTS = "checkpoints"
SUMMARIES = "train"
BN_STATISTICS_FILE = "bn_statistics.json"


class RunDir:
    """A training run folder (it need not exist yet)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    @property
    def flags_file(self) -> Path:
        return self.path / FLAGS_FILE

    @property
    def checkpoints(self) -> Path:
        return self.path / CHECKPOINTS

    @property
    def summaries(self) -> Path:
        return self.path / SUMMARIES

    def is_run(self) -> bool:
        """Whether the folder holds a run's saved settings."""
        return self.flags_file.is_file()

    def bn_statistics(self) -> dict[str, dict]:
        """Checkpoint name (ckpt-N) -> {"step", "batches"} of its recomputed batch-norm statistics."""
        try:
            data = json.loads((self.checkpoints / BN_STATISTICS_FILE).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def record_bn_statistics(self, checkpoint: str, step: int, batches: int) -> None:
        """Notes that `checkpoint` (its path prefix) holds statistics recomputed over `batches`
        batches for its weights; entries of checkpoints no longer on disk are dropped."""
        entries = {name: entry for name, entry in self.bn_statistics().items()
                   if (self.checkpoints / f"{name}.index").is_file()}
        entries[Path(checkpoint).name] = {"step": int(step), "batches": int(batches)}
        write_text_atomic(self.checkpoints / BN_STATISTICS_FILE, json.dumps(entries, indent=1, sort_keys=True))

    def latest_checkpoint(self) -> str | None:
        """The newest checkpoint's prefix, or None when the run has none yet."""
        import tensorflow as tf  # noqa: PLC0415  (readers of flags.json need no TensorFlow)

        return tf.train.latest_checkpoint(str(self.checkpoints))

    def checkpoint_list(self) -> list[tuple[int, str]]:
        """(step, prefix) of every checkpoint still kept, oldest first (the trainer numbers a
        checkpoint by its step)."""
        import tensorflow as tf  # noqa: PLC0415

        state = tf.train.get_checkpoint_state(str(self.checkpoints))
        if state is None:
            return []
        kept = [path for path in state.all_model_checkpoint_paths if os.path.isfile(f"{path}.index")]
        return sorted((int(path.rsplit("-", 1)[-1]), path) for path in kept)

    def read_settings(self) -> dict[str, Any]:
        """The saved settings (flat flag names -> values).

        Raises:
            FormatError: naming the file when it is missing or not a JSON object.
        """
        try:
            settings = json.loads(self.flags_file.read_text(encoding="utf-8"))
        except FileNotFoundError as error:
            raise FormatError(f"{self.path}: not a training run folder (no {FLAGS_FILE})") from error
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise FormatError(f"{self.flags_file}: not readable JSON ({error})") from error
        if not isinstance(settings, dict):
            raise FormatError(f"{self.flags_file}: expected a JSON object of settings")
        return settings

    def write_settings(self, settings: dict[str, Any]) -> None:
        """Writes the settings atomically (creating the folder)."""
        self.path.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.flags_file, json.dumps(settings, indent=1, sort_keys=True))
