"""Who this process is in a multi-worker run, read from TF_CONFIG before TensorFlow connects.

`--strategy=multi_worker` trains with `tf.distribute.MultiWorkerMirroredStrategy` over the
workers TF_CONFIG lists, one `rmd-train` process per worker, each given the same flags:

    TF_CONFIG='{"cluster": {"worker": ["host0:12345", "host1:12345"]},
                "task": {"type": "worker", "index": 0}}'  rmd-train --strategy=multi_worker ...

The chief (the "chief" task when the cluster has one, else worker 0) alone writes the run
folder: flags.json, checkpoints, summaries, serving/ and the progress line. Every other worker
does the same work (saving involves every worker) into a temporary folder of its own, which it
deletes when it exits (TensorFlow's documented pattern for this strategy). A worker reads its
share of every batch (`rmd_tf.data.pipeline.shard_positions`).

The role is read here, with no TensorFlow, so that every check that can refuse the run is made
before the workers connect: a refused run is refused on every worker alike.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile

from rmd_tf.errors import InputError

TF_CONFIG = "TF_CONFIG"
#: task types this trainer runs as (parameter servers and evaluators are another strategy)
TRAINING_TASKS = ("chief", "worker")


@dataclasses.dataclass(frozen=True)
class WorkerRole:
    """This process's place among the training tasks.

    Attributes:
        index: position among the training tasks (the chief first, then the workers in order).
        count: how many training tasks take part.
        is_chief: whether this task writes the run folder.
        name: "worker 1 of 2" style, for messages.
    """

    index: int = 0
    count: int = 1
    is_chief: bool = True
    task: str = "worker:0"

    @property
    def name(self) -> str:
        return f"{self.task.replace(':', ' ')} ({self.index + 1} of {self.count})"


#: a run on one machine (any strategy but multi_worker)
SINGLE = WorkerRole()


def role_from_environment(environ: dict | None = None) -> WorkerRole:
    """The role TF_CONFIG gives this process.

    Raises:
        InputError: when TF_CONFIG is missing, not JSON, or does not name this task among a
            cluster of chief/worker tasks (one line, naming what is wrong).
    """
    environ = os.environ if environ is None else environ
    text = environ.get(TF_CONFIG, "").strip()
    if not text:
        raise InputError(
            "--strategy=multi_worker needs TF_CONFIG: set it on each worker to "
            '{"cluster": {"worker": ["host0:port", "host1:port"]}, "task": {"type": "worker", "index": I}} '
            "(docs/training.md#training-on-several-machines)")
    try:
        config = json.loads(text)
    except json.JSONDecodeError as error:
        raise InputError(f"TF_CONFIG is not JSON ({error.msg} at character {error.pos})") from error
    cluster = config.get("cluster") if isinstance(config, dict) else None
    task = config.get("task") if isinstance(config, dict) else None
    if not isinstance(cluster, dict) or not isinstance(task, dict):
        raise InputError('TF_CONFIG must be a JSON object with "cluster" and "task"')
    for job, addresses in cluster.items():
        if not (isinstance(addresses, list) and addresses and all(isinstance(a, str) and a for a in addresses)):
            raise InputError(f'TF_CONFIG cluster "{job}" must be a non-empty list of "host:port" strings')
    unsupported = sorted(set(cluster) - set(TRAINING_TASKS) - {"evaluator"})
    if unsupported:
        raise InputError(f"TF_CONFIG has {', '.join(unsupported)} tasks; --strategy=multi_worker trains with "
                         "chief and worker tasks only (no parameter servers)")
    if len(cluster.get("chief", [])) > 1:
        raise InputError("TF_CONFIG lists more than one chief")
    kind, index = task.get("type"), task.get("index", 0)
    if kind not in TRAINING_TASKS:
        raise InputError(f'TF_CONFIG task type must be "chief" or "worker" for rmd-train, got {kind!r}')
    if not (isinstance(index, int) and not isinstance(index, bool) and 0 <= index < len(cluster.get(kind, []))):
        raise InputError(f"TF_CONFIG task {kind} index {index!r} is not in its cluster's {kind} list "
                         f"({len(cluster.get(kind, []))} entries)")
    chiefs = len(cluster.get("chief", []))
    workers = len(cluster.get("worker", []))
    position = index if kind == "chief" else chiefs + index
    return WorkerRole(index=position, count=chiefs + workers, is_chief=position == 0, task=f"{kind}:{index}")


def role_for(strategy_name: str, environ: dict | None = None) -> WorkerRole:
    """The role of this process for --strategy=`strategy_name` (one worker unless multi_worker)."""
    return role_from_environment(environ) if strategy_name == "multi_worker" else SINGLE


class WorkerFolder:
    """Where a worker that is not the chief writes what the chief writes to the run folder: a
    local temporary folder, deleted on `close` (and so on every way out of the trainer). A worker
    that was killed (SIGKILL, a lost machine) cannot delete its own: the next one of the same task
    deletes the folders whose process is gone (each holds its process id in `owner`)."""

    OWNER = "owner"

    def __init__(self, role: WorkerRole):
        prefix = f"rmd-train-{role.task.replace(':', '')}-"
        _delete_abandoned(prefix)
        self.path = tempfile.mkdtemp(prefix=prefix)
        with open(os.path.join(self.path, self.OWNER), "w", encoding="utf-8") as handle:
            handle.write(str(os.getpid()))

    def close(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


def _delete_abandoned(prefix: str) -> None:
    """Deletes the temporary folders named `prefix`* whose owning process no longer runs."""
    root = tempfile.gettempdir()
    for name in os.listdir(root):
        path = os.path.join(root, name)
        if not (name.startswith(prefix) and os.path.isdir(path)):
            continue
        try:
            with open(os.path.join(path, WorkerFolder.OWNER), encoding="utf-8") as handle:
                owner = int(handle.read().strip())
        except (OSError, ValueError):
            continue  # not one of ours, or being created: left alone
        try:
            os.kill(owner, 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
        except PermissionError:
            pass  # another user's live process
