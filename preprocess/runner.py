"""Runs a preprocessing job scene by scene: resumable, and every outcome reported.

Layout under the job's output folder (see WORKSPACE.md):

    scenes/<scene>/result.json   the scene's outcome, written last and atomically
    scenes/<scene>/...           whatever the job keeps of the scene (images, COLMAP model)
    manifest.json                the pairs and views of every finished scene (paths relative to it)
    report.json                  scenes and images processed, dropped and why, point counts
    links.json                   for a remote job: the links the manifest's paths go through

The output folder may be remote (gs://...; `preprocess.storage`).

A rerun skips scenes whose result says "done" and redoes failed or unfinished
ones. A run with scenes to do first removes the manifest and report of an
earlier run, and writes new ones only after all scenes ran, each atomically:
a manifest exists only when the run that wrote it finished, so an interrupted
run never leaves one that looks complete (nothing is lost: each finished
scene's records are in its result.json).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from absl import logging

from preprocess import storage
from rmd_tf.data.manifest import Manifest, PairRecord, ViewRecord, manifest_text
from rmd_tf.errors import FormatError, RmdError
from rmd_tf.fileio import write_text_atomic

RESULT_FILE = "result.json"
# A failed scene's traceback, when the failure was not a known problem (an RmdError names its cause).
ERROR_LOG = "error.log"
MANIFEST_FILE = "manifest.json"
REPORT_FILE = "report.json"
# The links a manifest's paths go through, when the output folder or the data are remote (`link_root`).
LINKS_FILE = "links.json"
# How the `dropped` reason of an image whose named input file is absent ends (`missing_reason`).
MISSING = ": missing"


@dataclasses.dataclass
class SceneResult:
    """The outcome of one scene.

    Attributes:
        scene: scene name (folder or video stem).
        status: "done" or "failed".
        reason: why it failed (empty when done).
        num_images: images given to the job.
        num_used: images that got a μ and a pose.
        dropped: image name -> why it was dropped.
        num_points: image name -> sparse points μ came from.
        pairs: the scene's manifest records (image paths relative to the output folder).
        views: the scene's manifest views with their candidate partners (version 2; empty for
            stereo data), partners as positions among this result's views of the scene.
        cameras: for a COLMAP scene, each camera's model, size and parameters (distortion terms
            included) and the PINHOLE camera its images were undistorted to
            (`preprocess.colmap.Undistorted.cameras`); empty otherwise.
        settings: the job's settings that shape the result (`preprocess.scene_settings.result_settings`);
            a rerun with other values redoes the scene. Empty in results written before.
    """

    scene: str
    status: str = "done"
    reason: str = ""
    num_images: int = 0
    num_used: int = 0
    dropped: dict = dataclasses.field(default_factory=dict)
    num_points: dict = dataclasses.field(default_factory=dict)
    pairs: list = dataclasses.field(default_factory=list)
    views: list = dataclasses.field(default_factory=list)
    cameras: list = dataclasses.field(default_factory=list)
    settings: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        """The result as the JSON object of result.json; `pairs` and `views` as in a manifest.

        Raises:
            InputError: when a record's matrix has the wrong shape.
        """
        data = dataclasses.asdict(dataclasses.replace(self, pairs=[], views=[]))
        for name in ("pairs", "views"):
            where = f"scene {self.scene!r}: {name}"
            data[name] = [record.to_json(f"{where}[{i}]") for i, record in enumerate(getattr(self, name))]
        return data

    @classmethod
    def from_json(cls, data: dict, where: str = RESULT_FILE) -> SceneResult:
        """Reads a result written by `to_json`; each record goes through the manifest's parser.
        A result written before views existed has no "views": it reads with none.

        Args:
            data: the decoded JSON object.
            where: how errors name the file.

        Raises:
            FormatError: naming `where`, the record and the field, for a bad record.
            TypeError, ValueError: when `data` is not a result object.
        """
        data = dict(data)
        pairs = data.get("pairs", [])
        if not isinstance(pairs, list):
            raise FormatError(f"{where}: field 'pairs' must be an array")
        data["pairs"] = [_record_from_json(item, f"{where}: pairs[{i}]") for i, item in enumerate(pairs)]
        views = data.get("views", [])
        if not isinstance(views, list):
            raise FormatError(f"{where}: field 'views' must be an array")
        data["views"] = [ViewRecord.from_json(item, f"{where}: views[{i}]") for i, item in enumerate(views)]
        return cls(**data)


# The optional fields of a record; results written before PairRecord.to_json hold null for them.
_OPTIONAL_RECORD_FIELDS = {field.name for field in dataclasses.fields(PairRecord) if field.default is None}


def _record_from_json(item: object, where: str) -> PairRecord:
    if isinstance(item, dict):
        item = {k: v for k, v in item.items() if v is not None or k not in _OPTIONAL_RECORD_FIELDS}
    return PairRecord.from_json(item, where)


def read_result(path: str | os.PathLike) -> SceneResult:
    """A scene's result.json, local or remote (`preprocess.storage`), done or failed.

    Raises:
        FileNotFoundError: when there is none.
        OSError, ValueError, TypeError: when it does not read as a result.
    """
    return SceneResult.from_json(json.loads(storage.read_text(path)), os.fspath(path))


def load_finished(path: str | os.PathLike) -> SceneResult | None:
    """The scene's earlier result when it is done; None (the scene is redone) otherwise."""
    try:
        result = read_result(path)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, TypeError) as error:
        logging.warning("%s does not read, the scene is redone: %s", path, error)
        return None
    return result if result.status == "done" else None


def run_one(scene: str, scene_dir: Path, process: Callable[[str, Path], SceneResult]) -> SceneResult:
    """`process` on one scene; an exception becomes a failed result (one broken scene must not stop
    the others), with its traceback in <scene>/error.log unless it is a known problem."""
    try:
        return process(scene, scene_dir)
    except Exception as error:  # noqa: BLE001
        return SceneResult(scene, status="failed", reason=failure_reason(error, scene_dir))


def write_result(path: Path, result: SceneResult) -> None:
    """Writes a scene's result.json atomically."""
    write_text_atomic(path, json.dumps(result.to_json(), indent=1))


def failure_reason(error: Exception, scene_dir: Path) -> str:
    """The one-line reason a scene failed (its result's and report.json's). A known problem
    (RmdError) names its cause; anything else also leaves its traceback in <scene>/error.log."""
    if not isinstance(error, RmdError):
        try:
            (scene_dir / ERROR_LOG).write_text(
                "".join(traceback.format_exception(type(error), error, error.__traceback__)), encoding="utf-8")
        except OSError:
            logging.exception("%s failed", scene_dir.name)
    return f"{type(error).__name__}: {' '.join(str(error).split())}"


def run_scenes(
    output_dir: str | Path,
    scenes: list[str],
    process: Callable[[str, Path], SceneResult],
    dataset: str,
) -> list[SceneResult]:
    """Runs `process(scene, scene_dir)` for each unfinished scene, then writes manifest and report.

    A scene whose `process` raises is marked failed with the error as reason;
    the other scenes still run.
    """
    output_dir = Path(output_dir)
    earlier = {scene: load_finished(output_dir / "scenes" / scene / RESULT_FILE) for scene in scenes}
    if any(finished is None for finished in earlier.values()):
        for name in (MANIFEST_FILE, REPORT_FILE):
            (output_dir / name).unlink(missing_ok=True)
    results = []
    for number, scene in enumerate(scenes, 1):
        scene_dir = output_dir / "scenes" / scene
        result_path = scene_dir / RESULT_FILE
        finished = earlier[scene]
        if finished is not None:
            logging.info("[%d/%d] %s: finished before, skipped", number, len(scenes), scene)
            results.append(finished)
            continue
        scene_dir.mkdir(parents=True, exist_ok=True)
        (scene_dir / ERROR_LOG).unlink(missing_ok=True)  # from an earlier failed attempt
        start = time.monotonic()
        logging.info("[%d/%d] %s: processing", number, len(scenes), scene)
        result = run_one(scene, scene_dir, process)
        write_result(result_path, result)
        (logging.warning if result.status == "failed" else logging.info)(
            "[%d/%d] %s: %s in %.1f s (%d/%d images used, %d pairs, %d views)%s%s",
            number,
            len(scenes),
            scene,
            result.status,
            time.monotonic() - start,
            result.num_used,
            result.num_images,
            len(result.pairs),
            len(result.views),
            f": {result.reason}" if result.reason else "",
            f" (traceback in {scene_dir / ERROR_LOG})" if (scene_dir / ERROR_LOG).is_file() else "",
        )
        results.append(result)
    write_outputs(output_dir, results, dataset)
    return results


def missing_reason(path: str) -> str:
    """The `dropped` reason of an image whose input file `path`, named by the job's input, is absent."""
    return f"{path}{MISSING}"


def missing_inputs(results: list[SceneResult]) -> list[str]:
    """The absent input files for which images were dropped (`missing_reason`)."""
    return [why[: -len(MISSING)] for r in results for why in map(str, r.dropped.values()) if why.endswith(MISSING)]


def exit_status(results: list[SceneResult]) -> int:
    """A preprocessing app's exit status: 0 when every scene is done, 1 when one failed or an input
    file the job was told of (a split file's frame, a clip's frame) is absent."""
    return 0 if all(result.status == "done" for result in results) and not missing_inputs(results) else 1


def write_outputs(output_dir: str | os.PathLike, results: list[SceneResult], dataset: str) -> None:
    """Writes manifest.json (finished scenes' pairs and views) and report.json, each atomically (a
    remote object appears whole or not at all)."""
    done = [result for result in results if result.status == "done"]
    pairs = [record for result in done for record in result.pairs]
    views = manifest_views(done)
    manifest_path = storage.join(output_dir, MANIFEST_FILE)
    if pairs:
        storage.write_text(manifest_path, manifest_text(Manifest(dataset, pairs, views=views)))
    report = {
        "dataset": dataset,
        "scenes": len(results),
        "scenes_done": len(done),
        "scenes_failed": {r.scene: r.reason for r in results if r.status != "done"},
        "images": sum(r.num_images for r in results),
        "images_used": sum(r.num_used for r in results),
        "pairs": len(pairs),
        "views": len(views) if pairs else 0,
        "manifest": MANIFEST_FILE if pairs else None,
        "per_scene": [
            {key: value for key, value in r.to_json().items() if key not in ("pairs", "views", "settings")}
            | {"pairs": len(r.pairs), "views": len(r.views)}
            for r in results
        ],
    }
    storage.write_text(storage.join(output_dir, REPORT_FILE), json.dumps(report, indent=1))
    missing = missing_inputs(results)
    if missing:
        logging.warning("%d image(s) dropped, named by the job's input but absent (each is in report.json's "
                        "per_scene dropped): %s", len(missing),
                        ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else ""))
    logging.info(
        "%d/%d scenes done, %d/%d images used, %d pairs, %d views -> %s",
        report["scenes_done"],
        report["scenes"],
        report["images_used"],
        report["images"],
        len(pairs),
        report["views"],
        manifest_path if pairs else "no manifest (no pairs)",
    )


def manifest_views(results: list[SceneResult]) -> list[ViewRecord]:
    """The views of `results` in order, for one manifest.

    A manifest's partners are positions among all the views of the scene in the file; a result's
    are among its own. They are the same while no two results hold views of one scene (a job's
    units are its scenes); should two do, the later one's partners are shifted past the earlier
    one's views, so that they still name the same views.
    """
    views, count = [], {}
    for result in results:
        offsets = dict(count)
        for view in result.views:
            offset = offsets.get(view.scene, 0)
            if offset:
                view = dataclasses.replace(view, partners=[p + offset for p in view.partners])
            views.append(view)
            count[view.scene] = count.get(view.scene, 0) + 1
    return views


def link_root(output_dir: str | os.PathLike, target: str | os.PathLike, name: str) -> None:
    """Makes <output_dir>/<name> a symbolic link to `target` (replacing an older link).

    Manifests refer to images through such links, so that their paths stay
    relative to the manifest while large data sets stay where they are.

    A bucket has no links: when `output_dir` or `target` is remote, the link is recorded in
    <output_dir>/links.json instead ({name: target}); whoever copies the output folder to the
    machine that trains makes the link there, to its own copy of `target`.
    """
    if storage.is_remote(output_dir) or storage.is_remote(target):
        path = storage.join(output_dir, LINKS_FILE)
        try:
            links = json.loads(storage.read_text(path))
        except FileNotFoundError:
            links = {}
        links[name] = os.fspath(target)
        storage.write_text(path, json.dumps(links, indent=1))
        logging.info("%s: <output_dir>/%s stands for %s; make that link where the manifest is read "
                     "(ln -s <local copy> %s)", path, name, os.fspath(target), name)
        return
    output_dir = storage.local(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    link = output_dir / name
    if link.is_symlink():
        link.unlink()
    elif link.exists():
        raise FormatError(f"{link} exists and is not a link; move it away or choose another --output_dir")
    os.symlink(Path(target).resolve(), link, target_is_directory=True)
