"""`rmd-predict`'s wall time with the SavedModel layout of this version and of the one before it.

    python experiments/predict_load.py --height=256 --width=512 --repeats=3

Both exports hold the same random network (float32, --height x --width):

    shared   this version's `DepthExport`: the four signatures call one network function, and
             only the network's variables are tracked;
    inlined  the layout before: each signature traces the network into its own graph (four
             copies), and the Keras model with all its layers is part of the object graph.

Each round runs `python -c "import tensorflow"` (the floor), `rmd-predict` on one 640x480
image with each export, and an in-process `tf.saved_model.load` of each, in that order, so
that the machine's drifts touch every variant alike. Prints the medians and every run as JSON:
wall seconds, and for the commands also their CPU seconds (`*_cpu`, user + system), which
another tenant of a shared machine disturbs less.
"""

import json
import resource
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import keras
import tensorflow as tf
from absl import app, flags

from rmd_tf.bench.measure import cpu_model
from rmd_tf.train.components import cpu_has_bfloat16
from rmd_tf.bench.latency import check_predicted, predict_commands, run_command, write_predict_image
from rmd_tf.export.saved_model import DepthExport, export_saved_model
from rmd_tf.model import build_relative_depthnet

flags.DEFINE_integer("height", 256, "The network's input height (a multiple of 32).")
flags.DEFINE_integer("width", 512, "The network's input width (a multiple of 32).")
flags.DEFINE_integer("repeats", 3, "Timed rounds (one untimed round warms the page cache first).")
FLAGS = flags.FLAGS

LOAD_CODE = ("import time, tensorflow as tf; t = time.perf_counter(); tf.saved_model.load({!r}); "
             "print(time.perf_counter() - t)")


class InlinedExport(DepthExport):
    """The layout before: the network traced into every signature, the Keras model tracked."""

    def __init__(self, model: keras.Model, height: int, width: int):  # pylint: disable=super-init-not-called
        # Not DepthExport.__init__: its network function would be saved too, which the old layout had not.
        tf.Module.__init__(self, name="rmd_tf_depth")
        self.height, self.width, self.model = height, width, model

    def _log_relative(self, images: tf.Tensor) -> tf.Tensor:
        size = tf.shape(images)[1:3]
        resized = tf.image.resize(images, [self.height, self.width], antialias=True)
        return tf.image.resize(tf.cast(self.model(resized, training=False)[0], tf.float32), size)


def save_inlined(model: keras.Model, path: Path, height: int, width: int) -> Path:
    module = InlinedExport(model, height, width)
    signatures = {"serving_default": module.serve_float, "serve_uint8": module.serve_uint8,
                  "with_median_depth": module.with_median_depth, "with_sparse_depth": module.with_sparse_depth}
    tf.saved_model.save(module, str(path), signatures=signatures)
    return path


def child_cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def timed_run(command: list[str], what: str) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of `command`; CPU time is the steadier on a shared machine."""
    cpu = child_cpu_seconds()
    wall = run_command(command, what)
    return wall, child_cpu_seconds() - cpu


def load_seconds(path: Path) -> float:
    finished = subprocess.run([sys.executable, "-c", LOAD_CODE.format(str(path))], check=True,
                              capture_output=True, text=True)
    return float(finished.stdout.split()[-1])


def main(argv):
    del argv
    keras.utils.set_random_seed(0)
    model = build_relative_depthnet((FLAGS.height, FLAGS.width))
    timed = {}
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        exports = {"shared": export_saved_model(model, folder / "shared", FLAGS.height, FLAGS.width),
                   "inlined": save_inlined(model, folder / "inlined", FLAGS.height, FLAGS.width)}
        sizes = {name: (path / "saved_model.pb").stat().st_size for name, path in exports.items()}
        image = write_predict_image(folder / "input")
        for round_index in range(1 + FLAGS.repeats):
            runs = {}
            floor = predict_commands(exports["shared"], image, folder / "unused")["import_tensorflow"]
            runs["import_tensorflow"], runs["import_tensorflow_cpu"] = timed_run(floor, "import tensorflow")
            for name, path in exports.items():
                output_dir = folder / f"depth_{name}_{round_index}"
                command = predict_commands(path, image, output_dir)["predict"]
                runs[f"predict_{name}"], runs[f"predict_{name}_cpu"] = timed_run(command, name)
                check_predicted(output_dir)
            for name, path in exports.items():
                runs[f"load_{name}"] = load_seconds(path)
            if round_index:  # the first round warms the page cache
                for key, seconds in runs.items():
                    timed.setdefault(key, []).append(round(seconds, 2))
            print(f"round {round_index}: " + "  ".join(f"{k} {v:.1f}" for k, v in runs.items()), flush=True)
    print(json.dumps({"cpu": cpu_model(), "cpu_bfloat16": cpu_has_bfloat16(), "size": f"{FLAGS.height}x{FLAGS.width}",
                      "saved_model_pb_bytes": sizes,
                      "median_seconds": {key: statistics.median(v) for key, v in timed.items()},
                      "seconds_all": timed}, indent=1))


if __name__ == "__main__":
    app.run(main)
