"""The execution engine of the preprocessing jobs: one unit of work per element of an Apache Beam pipeline.

A unit is a scene (a frame folder, a video, a Mannequin Challenge clip) or a KITTI drive. Each
unit runs in a child process of its own (`preprocess.unit_process.run_isolated`), so a unit that
raises, hangs past --unit_timeout_s or crashes its process (a segfault in a native library) is
recorded as failed with its reason while the others finish. The child writes the unit's
result.json atomically, exactly as the sequential runner did, so a rerun skips the finished units
and redoes the others, and a job killed mid-run loses at most the units in flight. The driver then
merges every result into manifest.json and report.json (`preprocess.runner.write_outputs`).

By default the pipeline runs on Beam's DirectRunner with --num_workers worker processes on this
machine; any Beam pipeline option (`--runner=DataflowRunner --project=...`, `--runner=FlinkRunner`)
given on the command line goes to Beam unchanged (`preprocess.beam_options.split_beam_args`).
--num_workers=0 runs the units in this process, one after the other, without Beam (for a debugger).

Each result.json records the settings that shape it; a rerun with another value of one of them
redoes those units (`preprocess.scene_settings`).
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from absl import flags, logging

from preprocess import storage
from preprocess.beam_options import beam_plugins, check_runner, import_quietly, is_plugin_option, split_beam_args
from preprocess.runner import (
    MANIFEST_FILE,
    REPORT_FILE,
    RESULT_FILE,
    SceneResult,
    load_finished,
    read_result,
    write_outputs,
)
from preprocess.scene_settings import redo_changed, result_settings
from preprocess.unit_process import JobSpec, result_path, run_inline, run_isolated
from rmd_tf import cli
from rmd_tf.config_flags import setting

FLAGS = flags.FLAGS
PROGRESS_EVERY_S = 10.0
# --num_workers and --threads_per_unit above this many times the machine's cores are capped (`shared_flags`).
MAX_THREADS_PER_CORE = 4
# Beam pipeline options given on the command line (`split_beam_args`), for `run_units`.
BEAM_ARGS: list[str] = []
# The modules of Beam's --beam_plugins option in BEAM_ARGS (file systems of one's own), imported
# in the driver when the options are split and in every worker and unit process.
PLUGINS: list[str] = []


@dataclasses.dataclass(frozen=True)
class EngineSettings:
    """How the units run: one flag per field (`rmd_tf.config_flags`)."""

    num_workers: int = setting(
        os.cpu_count() or 1,
        "Worker processes of Beam's local DirectRunner (default: this machine's cores; at most "
        f"{MAX_THREADS_PER_CORE} x the cores, a larger value is capped with a warning); 0 runs the units "
        "in this process without Beam. With --runner=... the runner's own options size the job.",
        lower_bound=0)
    unit_timeout_s: float = setting(
        0.0, "A unit (scene, clip, drive) still running after this many seconds is stopped and recorded as "
        "failed (0: no limit).", lower_bound=0.0)
    threads_per_unit: int = setting(
        0, "Threads one unit may use (OpenCV's SIFT and matching, COLMAP's extraction, matching and mapping); "
        "0: the machine's cores divided by --num_workers, so the workers do not oversubscribe the cores. At "
        f"most {MAX_THREADS_PER_CORE} x the cores: a larger value is capped with a warning.",
        lower_bound=0)

    def unit_threads(self) -> int:
        """--threads_per_unit, or the cores divided among the workers."""
        return self.threads_per_unit or max(1, (os.cpu_count() or 1) // max(1, self.num_workers))


def job_spec(app_module: str, process: str, output_dir: str | Path, settings: EngineSettings,
             unit_settings: dict | None = None) -> JobSpec:
    """The JobSpec of the running app, its flags (`rmd_tf.cli.defined_flags`) as parsed here.

    Args:
        unit_settings: what each result.json records (default: `result_settings()`).

    Raises:
        InputError: for a --runner Beam does not have (`beam_options.check_runner`).
    """
    check_runner(BEAM_ARGS)
    flag_args = [line for name in cli.defined_flags if FLAGS[name].value is not None
                 for line in FLAGS[name].serialize().splitlines() if line]
    return JobSpec(app_module, tuple(flag_args), process, os.fspath(output_dir), settings.unit_timeout_s,
                   settings.unit_threads(), tuple(PLUGINS),
                   result_settings() if unit_settings is None else unit_settings)


def keep_beam_args(argv: list[str]) -> list[str]:
    """`rmd_tf.cli.run_app`'s passthrough: Beam's options go to `BEAM_ARGS`, the rest back to absl.

    The modules of --beam_plugins are imported here, so that the app can read remote inputs.
    """
    kept, BEAM_ARGS[:] = split_beam_args(argv)
    PLUGINS[:] = beam_plugins(BEAM_ARGS)
    storage.import_plugins(PLUGINS)
    return kept


# ------------------------------------------------------------------ Beam
def pipeline_options(settings: EngineSettings, beam_args: Sequence[str]):
    """Beam's options: the given ones, else the DirectRunner with --num_workers processes."""
    PipelineOptions = import_quietly("apache_beam.options.pipeline_options").PipelineOptions  # noqa: N806

    args = list(beam_args)
    if not any(a.startswith("--runner") for a in args):
        args += ["--runner=DirectRunner", "--direct_running_mode=multi_threading",
                 f"--direct_num_workers={settings.num_workers}"]
    if not any(a.startswith("--default_sdk_harness_log_level") for a in args):
        args.append("--default_sdk_harness_log_level=ERROR")  # the workers' own chatter
    return PipelineOptions(args)


def _run_on_beam(job: JobSpec, pending: list[tuple[str, Any]], settings: EngineSettings,
                 beam_args: Sequence[str]) -> None:
    import logging as python_logging  # noqa: PLC0415

    beam = import_quietly("apache_beam")
    python_logging.getLogger("apache_beam").setLevel(python_logging.ERROR)  # progress is ours

    class ProcessUnit(beam.DoFn):
        def __init__(self, spec: JobSpec):
            self.spec = spec

        def setup(self):
            storage.import_plugins(self.spec.plugins)

        def process(self, element):
            name, payload = element
            yield name, run_isolated(self.spec, name, payload)

    workers = dataclasses.replace(settings, num_workers=min(settings.num_workers, len(pending)))  # none idle
    with beam.Pipeline(options=pipeline_options(workers, beam_args)) as pipeline:
        _ = (pipeline
             | "Units" >> beam.Create(pending)
             | "Spread" >> beam.Reshuffle()
             | "Process" >> beam.ParDo(ProcessUnit(job)))


class _Progress(threading.Thread):
    """Logs units done, failed, rate and ETA every PROGRESS_EVERY_S from the results written so far."""

    def __init__(self, job: JobSpec, names: list[str]):
        super().__init__(daemon=True, name="progress")
        self.job, self.names, self.finished = job, names, threading.Event()
        self.start_time = time.monotonic()
        self.seen: dict[str, bool] = {}  # unit -> done; a result once written is not read again

    def counts(self) -> tuple[int, int]:
        for name in self.names:
            if name not in self.seen:
                path = result_path(self.job.output_dir, name)
                if storage.exists(path):
                    self.seen[name] = load_finished(path) is not None
        done = sum(self.seen.values())
        return done, len(self.seen) - done

    def run(self) -> None:
        while not self.finished.wait(PROGRESS_EVERY_S):
            self.log()

    def log(self) -> None:
        done, failed = self.counts()
        elapsed = time.monotonic() - self.start_time
        rate = (done + failed) / elapsed if elapsed > 0 else 0.0
        left = len(self.names) - done - failed
        eta = f"{left / rate:.0f} s" if rate > 0 else "unknown"
        logging.info("units: %d done, %d failed, %d to go of %d; %.3f units/s, ETA %s",
                     done, failed, left, len(self.names), rate, eta)


def run_units(units: dict[str, Any], job: JobSpec, dataset: str, settings: EngineSettings,
              beam_args: Sequence[str] = ()) -> list[SceneResult]:
    """Runs every unit not finished before, then writes manifest.json and report.json.

    Args:
        units: unit name (its folder under scenes/) -> payload for `job.process`, in report order.
        job: what runs a unit (`job_spec`).
        dataset: the manifest's data-set name.
        settings: --num_workers and --unit_timeout_s.
        beam_args: Beam pipeline options from the command line (default: `BEAM_ARGS`).

    Returns:
        Every unit's result, in the order of `units`.
    """
    output_dir = job.output_dir
    earlier = {name: load_finished(result_path(output_dir, name)) for name in units}
    redo_changed(earlier, job.result_settings)
    pending = [(name, payload) for name, payload in units.items() if earlier[name] is None]
    for name in units:
        if earlier[name] is not None:
            logging.info("%s: finished before, skipped", name)
    logging.info("%d unit(s): %d finished before, %d to run", len(units), len(units) - len(pending), len(pending))
    if pending:
        for name in (MANIFEST_FILE, REPORT_FILE):
            storage.delete(storage.join(output_dir, name))
        progress = _Progress(job, [name for name, _ in pending])
        progress.start()
        try:
            beam_args = list(beam_args or BEAM_ARGS)
            if settings.num_workers == 0 and all(is_plugin_option(a) for a in beam_args):
                for name, payload in pending:
                    logging.info("%s: %s", name, run_inline(job, name, payload))
            else:
                _run_on_beam(job, pending, settings, beam_args)
        finally:
            progress.finished.set()
            progress.log()
    results = []
    for name in units:
        result = earlier[name] or _read_any(result_path(output_dir, name), name)
        if result.status != "done":
            logging.warning("%s: failed: %s", name, result.reason)
        results.append(result)
    write_outputs(output_dir, results, dataset)
    return results


def _read_any(path: str, name: str) -> SceneResult:
    """A unit's result, done or failed; a failed one when the file is missing or unreadable."""
    try:
        return read_result(path)
    except (OSError, ValueError, TypeError) as error:
        return SceneResult(name, status="failed", reason=f"no readable {RESULT_FILE}: {error}")
