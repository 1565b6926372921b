"""The settings a unit's result was made with: recorded in its result.json, compared on a rerun.

Each result.json records the settings that shape it (`result_settings`: every flag of the app but
the input and output folders and how the work is run). A rerun with another value of one of them
redoes those units, with a warning naming the setting, instead of keeping results made otherwise;
a result written before settings were recorded is kept (one warning for them all) (`redo_changed`).
"""

from __future__ import annotations

import json

from absl import flags, logging

from preprocess.runner import SceneResult
from rmd_tf import cli

FLAGS = flags.FLAGS
# Flags that do not change a unit's result: where the inputs and outputs are, how the work is spread
# (KITTI's --frames_per_unit groups frames into units; each unit's result is the same).
NOT_RESULT_SETTINGS = frozenset({
    "input_dir", "clips_dir", "frames_dir", "kitti_root", "split_file", "output_dir", "frames_per_unit",
    "num_workers", "unit_timeout_s", "threads_per_unit", "colmap_threads",
})


def result_settings(replace: dict | None = None) -> dict:
    """The running app's flags that shape a unit's result, {name: value} as JSON stores them.

    Args:
        replace: names to set or (value None) leave out, e.g. a deprecated flag folded into its
            successor, so that two spellings of one setting compare equal.
    """
    settings = {name: FLAGS[name].value for name in cli.defined_flags if name not in NOT_RESULT_SETTINGS}
    for name, value in (replace or {}).items():
        settings.pop(name, None)
        if value is not None:
            settings[name] = value
    return json.loads(json.dumps(settings))


def changed_settings(recorded: dict, current: dict) -> dict:
    """name -> (recorded, current) for each setting both know whose value differs."""
    return {name: (recorded[name], value) for name, value in current.items()
            if name in recorded and recorded[name] != value}


def redo_changed(earlier: dict[str, SceneResult | None], current: dict) -> None:
    """Drops (so redoes) the finished units made with other settings, one warning line each.

    Args:
        earlier: unit name -> its finished result, or None; changed in place.
        current: the settings of this run (`result_settings`).
    """
    unknown = []
    for name, result in earlier.items():
        if result is None:
            continue
        if not result.settings:
            unknown.append(name)
            continue
        changed = changed_settings(result.settings, current)
        if changed:
            logging.warning("%s: redone, made with other settings: %s", name, ", ".join(
                f"--{key} was {was!r}, now {now!r}" for key, (was, now) in sorted(changed.items())))
            earlier[name] = None
    if unknown:
        logging.warning("%d unit(s) finished before result.json recorded its settings, kept as they are (remove "
                        "their folders under scenes/ to redo them with these settings): %s", len(unknown),
                        ", ".join(unknown[:10]) + (" ..." if len(unknown) > 10 else ""))
