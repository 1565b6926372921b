"""The layout of a training run folder, written down once.

    <model_dir>/
        flags.json      the run's settings, flat flag names -> values (a rerun reports changes)
        checkpoints/    tf.train.CheckpointManager files (model, optimizer, data position)
          checkpoint    TensorFlow's state file: the newest checkpoint and those kept
          bn_statistics.json  per checkpoint: the step and batches its batch-norm statistics were
                          recomputed at, for its weights (a checkpoint missing here has the
                          training's moving averages: runs from before, or a save cut short)
        serving/        a weights-only copy of the newest checkpoint with recomputed statistics
                        (model weights and batch-norm statistics, no optimizer state)
          serving.json  which copy: its prefix, step, training checkpoint and statistics batches
          weights-<step>-<id>.*  the copy itself (tf.train.Checkpoint(model=...).write)
        train/          TensorBoard summaries

Everything that reads or writes a run (the trainer, restore, export, predict, evaluate, the
demo) goes through `RunDir`, so the names live here alone. The folder may be a bucket URL
(gs://..., or ram:// in the tests): its files are then read and written through `tf.io.gfile`
(`rmd_tf.paths`).
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path
from typing import Any

from rmd_tf.errors import FormatError
from rmd_tf.fileio import write_text_atomic
from rmd_tf.paths import as_path, remove_tree

FLAGS_FILE = "flags.json"
CHECKPOINTS = "checkpoints"
CHECKPOINT_STATE = "checkpoint"
SUMMARIES = "train"
BN_STATISTICS_FILE = "bn_statistics.json"
SERVING = "serving"
SERVING_FILE = "serving.json"
SERVING_PREFIX = "weights-"


def checkpoint_step(prefix: str) -> int:
    """The step of a training checkpoint prefix (the trainer numbers ckpt-N by its step)."""
    return int(str(prefix).rsplit("-", 1)[-1])


class RunDir:
    """A training run folder (it need not exist yet): a local path or a URL."""

    def __init__(self, path: str | os.PathLike):
        self.path = as_path(path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    @property
    def flags_file(self) -> Path:
        return self.path / FLAGS_FILE

    @property
    def checkpoints(self) -> Path:
        return self.path / CHECKPOINTS

    @property
    def serving(self) -> Path:
        return self.path / SERVING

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
        """The newest checkpoint's prefix, or None when the run has none yet.

        Raises:
            FormatError: naming the state file when it does not read or names a checkpoint whose
                index file is missing (TensorFlow would pass over it, and a resumed run start again).
        """
        state = self._checkpoint_state()
        if state is None:
            return None
        prefix = state.model_checkpoint_path
        if not as_path(f"{prefix}.index").is_file():
            raise FormatError(f"{self.checkpoints / CHECKPOINT_STATE}: names the checkpoint {Path(prefix).name}, "
                              f"but {prefix}.index is missing; put the checkpoint back, or name the newest "
                              "ckpt-N still there in model_checkpoint_path")
        return prefix

    def checkpoint_list(self) -> list[tuple[int, str]]:
        """(step, prefix) of every checkpoint still kept, oldest first (the trainer numbers a
        checkpoint by its step).

        Raises:
            FormatError: naming the state file when it does not read.
        """
        state = self._checkpoint_state()
        if state is None:
            return []
        kept = [path for path in state.all_model_checkpoint_paths if as_path(f"{path}.index").is_file()]
        return sorted((checkpoint_step(path), path) for path in kept)

    def _checkpoint_state(self):
        """TensorFlow's CheckpointState from checkpoints/checkpoint, None when there is no such file.

        Raises:
            FormatError: naming the file when it is not a state file TensorFlow reads.
        """
        import tensorflow as tf  # noqa: PLC0415  (readers of flags.json need no TensorFlow)

        path = self.checkpoints / CHECKPOINT_STATE
        if not path.is_file():
            return None
        try:
            state = tf.train.get_checkpoint_state(str(self.checkpoints))
        except ValueError as error:  # also UnicodeDecodeError: bytes that are not text
            raise FormatError(f"{path}: not a TensorFlow checkpoint state file ({error})") from error
        if state is None:  # TensorFlow logs why and ignores the file
            raise FormatError(f"{path}: not a TensorFlow checkpoint state file (it does not parse as one)")
        return state

    def serving_weights(self) -> dict[str, Any] | None:
        """The weights-only copy: {"prefix" (its path prefix), "step", "checkpoint" (the training
        checkpoint ckpt-N it was written with), "batches" (of its batch-norm statistics)}, or None
        when the run has none (a run from before, or none saved with recomputed statistics yet).

        Raises:
            FormatError: naming serving.json when it is unreadable or its weights are missing.
        """
        pointer = self.serving / SERVING_FILE
        try:
            entry = json.loads(pointer.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise FormatError(f"{pointer}: not readable JSON ({error})") from error
        if not (isinstance(entry, dict) and all(isinstance(entry.get(key), str) for key in ("weights", "checkpoint"))
                and all(isinstance(entry.get(key), int) for key in ("step", "batches"))):
            raise FormatError(f"{pointer}: expected a JSON object with weights, step, checkpoint and batches")
        prefix = self.serving / entry["weights"]
        if not as_path(f"{prefix}.index").is_file():
            raise FormatError(f"{pointer}: its weights {prefix}.index are missing")
        return {"prefix": str(prefix), "step": entry["step"], "checkpoint": entry["checkpoint"],
                "batches": entry["batches"]}

    def write_serving_weights(self, model, checkpoint: str, step: int, batches: int) -> str:
        """Replaces the weights-only copy by `model`'s weights, those of training checkpoint
        `checkpoint` (its prefix) at `step` with statistics recomputed over `batches` batches;
        returns the new copy's prefix.

        The copy is written under a new prefix, then serving.json is switched to it atomically,
        then the files of any other copy are deleted: an interrupted save leaves the previous copy
        whole and listed (and its own files are deleted on the way out).
        """
        import tensorflow as tf  # noqa: PLC0415

        self.serving.mkdir(parents=True, exist_ok=True)
        name = f"{SERVING_PREFIX}{int(step)}-{uuid.uuid4().hex[:8]}"
        try:
            tf.train.Checkpoint(model=model).write(str(self.serving / name))
            entry = {"weights": name, "step": int(step), "checkpoint": Path(checkpoint).name,
                     "batches": int(batches)}
            write_text_atomic(self.serving / SERVING_FILE, json.dumps(entry, indent=1, sort_keys=True))
        finally:
            self._delete_unlisted_serving_weights()
        return str(self.serving / name)

    def _delete_unlisted_serving_weights(self) -> None:
        """Deletes the files of every copy serving.json does not name (the previous one, or one
        whose save was cut short)."""
        try:
            listed = json.loads((self.serving / SERVING_FILE).read_text(encoding="utf-8")).get("weights")
        except (OSError, ValueError, AttributeError):
            listed = None
        for path in self.serving.glob(f"{SERVING_PREFIX}*"):
            if path.name.split(".", 1)[0] == listed:
                continue
            if path.is_dir():  # the temporary folder of a write cut short
                remove_tree(path)
            else:
                path.unlink(missing_ok=True)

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
