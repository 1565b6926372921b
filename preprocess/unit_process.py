"""One unit of a preprocessing job, in a child process of its own or (--num_workers=0) in this one.

A unit is a scene (a frame folder, a video, a Mannequin Challenge clip) or a KITTI drive. In its own
process (`run_isolated`) a unit that raises, hangs past --unit_timeout_s or crashes its process (a
segfault in a native library) is recorded as failed with its reason, and the driver goes on. The
unit's result.json is written atomically in <output_dir>/scenes/<unit>/ (`unit_dir`), so a rerun
skips the finished units and a job killed mid-run loses at most the units in flight.

A child process rebuilds the job's flags from their serialized values (`JobSpec.flag_args`), so
the unit functions read FLAGS as they do in one process.
"""

from __future__ import annotations

import dataclasses
import importlib
import multiprocessing
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from absl import flags

from preprocess import storage
from preprocess.runner import ERROR_LOG, RESULT_FILE, SceneResult, load_finished, run_one, write_result

FLAGS = flags.FLAGS


@dataclasses.dataclass(frozen=True)
class JobSpec:
    """What a worker needs to run one unit of the job: picklable, no open resources.

    Attributes:
        app_module: the app's module; its `define_flags()` defines the flags `flag_args` sets.
        flag_args: the app's own flags as `--name=value`, as the driver parsed them.
        process: the name of the app module's function (unit name, unit folder, payload) -> SceneResult
            (a name, not the function: a worker imports the module, whatever `__main__` is there).
        output_dir: the job's output folder (units write <output_dir>/scenes/<unit>/), local or
            remote (`preprocess.storage`).
        timeout_s: --unit_timeout_s (0: none).
        threads: the threads a unit may use (`preprocess.engine.EngineSettings.unit_threads`).
        plugins: modules every process imports first (Beam's --beam_plugins).
        result_settings: the settings every unit's result.json records (`preprocess.scene_settings`).
    """

    app_module: str
    flag_args: tuple[str, ...]
    process: str
    output_dir: str
    timeout_s: float = 0.0
    threads: int = 0
    plugins: tuple[str, ...] = ()
    result_settings: dict = dataclasses.field(default_factory=dict)


def unit_dir(output_dir: str | os.PathLike, name: str) -> str:
    """<output_dir>/scenes/<name>: the folder of unit `name` of a job (local or remote)."""
    return storage.join(output_dir, "scenes", name)


def result_path(output_dir: str | os.PathLike, name: str) -> str:
    """The result.json of unit `name` of a job; a done one makes a rerun skip the unit."""
    return storage.join(unit_dir(output_dir, name), RESULT_FILE)


def limit_threads(threads: int) -> None:
    """At most `threads` threads in OpenCV and COLMAP for the units of this process (0: no limit)."""
    if threads > 0:
        import cv2  # noqa: PLC0415

        from preprocess import colmap  # noqa: PLC0415

        cv2.setNumThreads(threads)
        colmap.num_threads = threads


def _bound(module, process: str, payload: Any):
    """The app's unit function `process` as `runner.run_one` calls it: (unit name, unit folder)."""
    return lambda name, unit_dir: getattr(module, process)(name, unit_dir, payload)


def _child_main(job: JobSpec, name: str, payload: Any, work_dir: Path) -> None:
    """The unit's own process: the job's flags, the unit in `work_dir`, its result.json there."""
    storage.import_plugins(job.plugins)
    limit_threads(job.threads)
    module = importlib.import_module(job.app_module)
    if not FLAGS.is_parsed():
        module.define_flags()
        FLAGS(["unit", *job.flag_args])
    result = run_one(name, work_dir, _bound(module, job.process, payload))
    result.settings = dict(job.result_settings)
    write_result(work_dir / RESULT_FILE, result)


class _WorkDir:
    """The local folder a unit works in: its own folder for a local job; for a remote one a scratch
    folder whose files are copied up afterwards, result.json last (`storage.upload_tree`)."""

    def __init__(self, job: JobSpec, name: str):
        self.remote = storage.is_remote(job.output_dir)
        self.target = unit_dir(job.output_dir, name)
        for stale in (RESULT_FILE, ERROR_LOG):  # from an earlier attempt that did not finish
            storage.delete(storage.join(self.target, stale))
        if self.remote:
            self.path = Path(tempfile.mkdtemp(prefix=f"rmd_unit_{name[:40]}_"))
        else:
            self.path = storage.local(self.target)
            self.path.mkdir(parents=True, exist_ok=True)

    def finish(self) -> None:
        if self.remote:
            try:
                storage.upload_tree(self.path, self.target, last=[RESULT_FILE])
            finally:
                shutil.rmtree(self.path, ignore_errors=True)


def run_isolated(job: JobSpec, name: str, payload: Any) -> str:
    """Runs one unit in a child process; returns its status. Always leaves a result.json behind."""
    work = _WorkDir(job, name)
    try:
        child = multiprocessing.get_context("spawn").Process(
            target=_child_main, args=(job, name, payload, work.path), name=f"unit {name}")
        child.start()
        child.join(job.timeout_s or None)
        if child.is_alive():
            child.kill()
            child.join()
            write_result(work.path / RESULT_FILE, SceneResult(
                name, status="failed", reason=f"timed out after {job.timeout_s:g} s (--unit_timeout_s)"))
        elif not (work.path / RESULT_FILE).is_file():
            code = child.exitcode
            how = f"signal {-code}" if code is not None and code < 0 else f"exit status {code}"
            write_result(work.path / RESULT_FILE, SceneResult(
                name, status="failed", reason=f"the unit's process ended with {how} before writing its result"))
        result = load_finished(work.path / RESULT_FILE)
    finally:
        work.finish()
    return "done" if result is not None else "failed"


def run_inline(job: JobSpec, name: str, payload: Any) -> str:
    """--num_workers=0: the unit in this process (no isolation, no timeout; for a debugger)."""
    limit_threads(job.threads)
    work = _WorkDir(job, name)
    try:
        module = importlib.import_module(job.app_module)
        result = run_one(name, work.path, _bound(module, job.process, payload))
        result.settings = dict(job.result_settings)
        write_result(work.path / RESULT_FILE, result)
    finally:
        work.finish()
    return result.status
