"""The latency parts of `rmd-bench`: how long until the first training step, and `rmd-predict`'s wall time.

startup      the training step's first two calls in a fresh process (--isolate): the first
             traces the step into a graph, compiles it (XLA for the loss, or for the whole
             step) and runs it; the second is a steady step. The trace is timed apart by
             tracing the step's tf.function before its first call.
predict_cli  the wall time of the real `rmd-predict` on one 741x500 image with a SavedModel, an
             ONNX and a TFLite file exported from the same random weights, against
             `python -c "import tensorflow"` (the floor any TensorFlow command pays) and
             `rmd-predict --help`, the five alternated. The ONNX and TFLite commands never
             import TensorFlow (`rmd_tf.export.runtime`).
"""

from __future__ import annotations

import importlib.util
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import keras
import numpy as np

from rmd_tf.bench.child_process import child_environment
from rmd_tf.bench.measure import TrainSetup
from rmd_tf.data.middlebury import load_motorcycle
from rmd_tf.export.saved_model import export_saved_model
from rmd_tf.model import build_relative_depthnet

# The image `rmd-predict` is timed on: the Middlebury Motorcycle left view at its own size, (height, width).
PREDICT_IMAGE_SIZE = (500, 741)
PREDICT_IMAGE_NAME = "motorcycle.png"
# The commands of the predict_cli part, timed in this order in every round, in words.
PREDICT_VARIANTS = {"import_tensorflow": 'python -c "import tensorflow"', "predict": "rmd-predict (SavedModel)",
                    "predict_onnx": "rmd-predict (.onnx)", "predict_tflite": "rmd-predict (.tflite)",
                    "help": "rmd-predict --help"}
# The exports timed besides the SavedModel: variant -> (format, the package its conversion needs).
EXPORT_VARIANTS = {"predict_onnx": ("onnx", "tf2onnx"), "predict_tflite": ("tflite", None)}


# -------------------------------------------------------------------- startup
def step_function(setup: TrainSetup):
    """The tf.function that `TrainStep.__call__` runs (its `_step`), or None when it has none.

    Only to time the trace apart from the first call: a TrainStep without it still gets its
    first and second steps timed, with trace_seconds None.
    """
    function = getattr(setup.step, "_step", None)
    return function if hasattr(function, "get_concrete_function") else None


def first_steps(setup: TrainSetup) -> dict:
    """Seconds of the first two calls of the training step of `setup`, each until its loss is on the host.

    Returns:
        model_build_seconds, step_build_seconds: from `setup`.
        trace_seconds: tracing the step into a graph (its inner, compiled functions included),
            the first part of first_step_seconds; None when the step's tf.function is not at hand.
        first_step_seconds: the first call, trace included: also graph optimisation, XLA
            compilation, first allocations and autotuning, and the step itself.
        second_step_seconds: the second call: a steady step, unless the step compiles again.
        first_step_overhead_seconds: first - second, what the first step costs over a steady one.
        retraced: whether the first call traced again after the timed trace (then trace_seconds
            is not part of first_step_seconds; the first call's time is still right).
    """
    function = step_function(setup)
    start = time.perf_counter()
    trace_seconds, traces = None, None
    if function is not None:
        function.get_concrete_function(setup.batch)
        trace_seconds = time.perf_counter() - start
        traces = function.experimental_get_tracing_count()
    setup.run()
    first = time.perf_counter() - start
    retraced = function is not None and function.experimental_get_tracing_count() != traces
    start = time.perf_counter()
    setup.run()
    second = time.perf_counter() - start
    return {
        **setup.build_seconds,
        "trace_seconds": trace_seconds,
        "first_step_seconds": first,
        "second_step_seconds": second,
        "first_step_overhead_seconds": first - second,
        "retraced": retraced,
        "pairs": setup.pairs,
    }


# ---------------------------------------------------------------- predict_cli
def run_command(command: list[str], what: str) -> float:
    """Wall seconds of `command` from its start to its exit.

    Raises:
        RuntimeError: naming `what` and the command's last error lines, when it fails.
    """
    start = time.perf_counter()
    finished = subprocess.run(command, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                              env=child_environment())
    seconds = time.perf_counter() - start
    if finished.returncode != 0:
        lines = [line.strip() for line in finished.stderr.splitlines() if line.strip()]
        raise RuntimeError(f"{what} ended with exit status {finished.returncode}: " + " | ".join(lines[-3:]))
    return seconds


def write_predict_image(folder: Path) -> Path:
    """The Middlebury Motorcycle left view (741x500), as a PNG in `folder`."""
    height, width = PREDICT_IMAGE_SIZE
    left = load_motorcycle().left
    if left.shape[:2] != (height, width):
        left = cv2.resize(left, (width, height), interpolation=cv2.INTER_AREA)
    path = folder / PREDICT_IMAGE_NAME
    folder.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.round(left * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)):
        raise RuntimeError(f"cannot write {path}")
    return path


def predict_commands(models: dict[str, Path], image: Path, output_dir: Path) -> dict[str, list[str]]:
    """The commands of `PREDICT_VARIANTS` whose model is in `models` (variant -> model path), run by
    this Python; each rmd-predict writes to its own folder under `output_dir`."""
    predict = [sys.executable, "-m", "rmd_tf.predict"]
    commands = {"import_tensorflow": [sys.executable, "-c", "import tensorflow"]}
    for name, model in models.items():
        commands[name] = [*predict, f"--model={model}", f"--input={image}", f"--output_dir={output_dir / name}"]
    return {**commands, "help": [*predict, "--help"]}


def export_models(model, folder: Path, height: int, width: int) -> tuple[dict[str, Path], dict[str, str]]:
    """The SavedModel, and the ONNX and TFLite files whose converters and runtimes are installed, of `model`.

    Returns:
        variant -> model path (the .onnx / .tflite file itself, as a user passes it), and
        variant -> why it was left out.
    """
    from rmd_tf.export.deploy import MODEL_FILES, export_fixed_size  # noqa: PLC0415
    from rmd_tf.export.runtime import runtime_available  # noqa: PLC0415

    models, missing = {"predict": export_saved_model(model, folder / "model", height, width)}, {}
    for name, (model_format, package) in EXPORT_VARIANTS.items():
        if package and importlib.util.find_spec(package) is None:
            missing[name] = f"{package} is not installed (pip install \".[onnx]\")"
            continue
        if problem := runtime_available(model_format):  # the check after the conversion runs the file
            missing[name] = problem
            continue
        exported = export_fixed_size(model, folder / model_format, height, width, model_format)
        models[name] = exported / MODEL_FILES[model_format]
    return models, missing


def check_predicted(output_dir: Path) -> None:
    """Raises RuntimeError unless `rmd-predict` wrote the depth of the image, [500, 741]."""
    path = output_dir / f"{PREDICT_IMAGE_NAME}.npy"
    shape = np.load(path).shape if path.is_file() else None
    if shape != PREDICT_IMAGE_SIZE:
        raise RuntimeError(f"rmd-predict wrote no depth {PREDICT_IMAGE_SIZE} to {path} (found {shape})")


def predict_cli_latency(height: int, width: int, warmup: int, repeats: int) -> dict:
    """Wall seconds of `rmd-predict` on one image with each kind of model, of `import tensorflow` and
    of `rmd-predict --help`.

    The model (random weights, float32) is exported at height x width as a SavedModel
    (`export_saved_model`) and, where the converters are installed, as ONNX and TFLite
    (`export_fixed_size`); the image is resized to the model's size by the SavedModel or by
    `rmd_tf.export.runtime`, as a user's would be. Each round runs every command once, in the
    order of `PREDICT_VARIANTS`, so that a change in the machine's load touches all alike;
    `warmup` rounds (the page cache) are not timed.

    Sets the global Keras policy to float32; the caller restores it.

    Returns:
        import_tensorflow_seconds, predict_seconds (SavedModel), predict_onnx_seconds,
        predict_tflite_seconds, help_seconds: medians over `repeats` rounds (None for an
        export left out).
        predict_over_import_seconds: predict - import_tensorflow, the SavedModel command's own share.
        seconds_all: every timed run of each command, in order.
        left_out: variant -> why it was not timed.
        image, commands: what was run (the temporary folder written as <tmp>).
    """
    keras.mixed_precision.set_global_policy("float32")
    keras.utils.set_random_seed(0)
    model = build_relative_depthnet((height, width))
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        models, left_out = export_models(model, folder, height, width)
        image = write_predict_image(folder / "input")
        timed = {name: [] for name in PREDICT_VARIANTS if name not in left_out}
        for round_index in range(warmup + repeats):
            output_dir = folder / f"depth_{round_index}"
            commands = predict_commands(models, image, output_dir)
            for name in timed:
                seconds = run_command(commands[name], PREDICT_VARIANTS[name])
                if name in models:
                    check_predicted(output_dir / name)
                if round_index >= warmup:
                    timed[name].append(seconds)
        shown = {name: "python " + shlex.join(command[1:]).replace(str(folder), "<tmp>")
                 for name, command in commands.items()}
    medians = {f"{name}_seconds": statistics.median(timed[name]) if name in timed else None
               for name in PREDICT_VARIANTS}
    return {
        **medians,
        "predict_over_import_seconds": medians["predict_seconds"] - medians["import_tensorflow_seconds"],
        "seconds_all": timed,
        "left_out": left_out,
        "image": f"{PREDICT_IMAGE_SIZE[0]}x{PREDICT_IMAGE_SIZE[1]} Middlebury Motorcycle (left), PNG",
        "commands": shown,
        "repeats": repeats,
    }
