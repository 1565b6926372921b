"""The TFLite and ONNX conversions of `export_fixed_size`: from a SavedModel of the network, each in
a process of its own.

Converting the 130 MB of weights in the exporting process, from a frozen tf.function, made
`rmd-export` peak at 5.1 GiB (TFLite) and 10.0 GiB (ONNX) at 256 x 512: freezing and grappler
each held some 8 copies of the weights, and tf2onnx's optimizers added one on each of their ~28
passes, which the C++ protobuf does not free while the graph lives (docs/export_predict.md,
"Export memory"). Here:

* the exporting process writes the network with its variables as a SavedModel (`save_network`),
  and keeps only the Keras model while a child converts it (`convert_in_child`);
* TFLite converts the SavedModel in C++ (`TFLiteConverter.from_saved_model`);
* ONNX: the SavedModel's graph has its function calls inlined by grappler while it holds
  variables, not weights, then the weights are frozen in, once, and tf2onnx converts it; that
  child uses protobuf's Python implementation, whose messages share the weights' bytes instead
  of copying them.

    python -m rmd_tf.export.conversion SAVED_MODEL FORMAT OUTPUT_FILE
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from rmd_tf.export.runtime import INPUT_NAME, OUTPUT_NAME

if TYPE_CHECKING:
    import keras

ONNX_OPSET = 17
SIGNATURE = "serving_default"
#: Set in the child before it imports protobuf. ONNX: with the C++ (upb) implementation, tf2onnx's
#: optimizers copy every weight on each of their passes (6.1 GB against 1.4 GB at 256 x 512);
#: TFLite converts in C++ and is faster with it (15 s against 26 s, 0.1 GB more).
CHILD_ENVIRONMENT = {"onnx": {"PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION": "python"}, "tflite": {}}


def save_network(model: keras.Model, path: str | os.PathLike, height: int, width: int) -> None:
    """Writes SavedModel `path`: signature `serving_default`, `image` [1, height, width, 3] ->
    {`log_relative_depth`: D_rel [1, height, width, 1]}, the weights as variables."""
    import tensorflow as tf  # noqa: PLC0415  (imported where used: the child needs no Keras)

    spec = tf.TensorSpec([1, height, width, 3], tf.float32, name=INPUT_NAME)
    network = tf.function(lambda image: {OUTPUT_NAME: tf.cast(model(image, training=False)[0], tf.float32)},
                          input_signature=[spec], autograph=False)
    module = tf.Module()
    # The tf.Variables inside Keras 3's: a SavedModel tracking the Keras variables converts to a
    # TFLite file without the weights.
    module.network_variables = [variable.value for variable in model.variables]
    module.network = network
    tf.saved_model.save(module, str(path), signatures={SIGNATURE: network})


def convert_in_child(saved_model: str | os.PathLike, model_format: str) -> bytes:
    """The `model_format` ("tflite" or "onnx") file of `save_network`'s SavedModel, converted by
    `python -m rmd_tf.export.conversion` in a fresh process.

    Raises:
        RuntimeError: with the end of the child's output, when the conversion fails.
    """
    output = Path(saved_model) / f"converted.{model_format}"
    done = subprocess.run([sys.executable, "-m", __name__, str(saved_model), model_format, str(output)],
                          env={**os.environ, **CHILD_ENVIRONMENT[model_format]}, capture_output=True, text=True,
                          check=False)
    if done.returncode:
        raise RuntimeError(f"the {model_format} conversion failed (exit status {done.returncode}):\n"
                           f"{done.stderr[-3000:]}")
    return output.read_bytes()


def tflite_from_saved_model(saved_model: str) -> bytes:
    """The float32 TFLite flatbuffer of `save_network`'s SavedModel, builtin operators only."""
    import tensorflow as tf  # noqa: PLC0415

    return tf.lite.TFLiteConverter.from_saved_model(saved_model, signature_keys=[SIGNATURE]).convert()


def onnx_from_saved_model(saved_model: str) -> bytes:
    """The ONNX model (opset `ONNX_OPSET`) of `save_network`'s SavedModel, through tf2onnx."""
    import tensorflow as tf  # noqa: PLC0415
    import tf2onnx  # noqa: PLC0415  (optional: the "onnx" extra)

    with tf.Graph().as_default() as graph, tf.compat.v1.Session(graph=graph) as session:
        signature = tf.compat.v1.saved_model.load(session, ["serve"], saved_model).signature_def[SIGNATURE]
        image, depth = signature.inputs[INPUT_NAME].name, signature.outputs[OUTPUT_NAME].name
        weightless = tf.compat.v1.graph_util.extract_sub_graph(graph.as_graph_def(), [depth.split(":")[0]])
        with tf.Graph().as_default():
            inlined = tf2onnx.tf_loader.tf_optimize([image], [depth], weightless)
        # The inlined graph keeps the variables' names, so the session that loaded them reads them.
        frozen = tf.compat.v1.graph_util.convert_variables_to_constants(session, inlined, [depth.split(":")[0]])
    with tf.Graph().as_default() as graph:
        tf.import_graph_def(frozen, name="")
        del frozen
        onnx_graph = tf2onnx.tfonnx.process_tf_graph(
            graph, opset=ONNX_OPSET, input_names=[image], output_names=[depth],
            tensors_to_rename={image: INPUT_NAME, depth: OUTPUT_NAME})
    # catch_errors=False: no deep copy of the graph, weights included, before each optimizer.
    onnx_graph = tf2onnx.optimizer.optimize_graph(onnx_graph, catch_errors=False)
    return onnx_graph.make_model("rmd_tf Relative DepthNet").SerializeToString()


def main(argv: list[str]) -> int:
    saved_model, model_format, output = argv[1:]
    if model_format not in CHILD_ENVIRONMENT:
        sys.exit(f"format must be one of {sorted(CHILD_ENVIRONMENT)}, got {model_format!r}")
    data = (tflite_from_saved_model if model_format == "tflite" else onnx_from_saved_model)(saved_model)
    Path(output).write_bytes(data)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
