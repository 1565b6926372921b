"""FLOPs of a Keras model's forward pass, counted from its layers at a given input size.

Conventions (per image, batch size 1):

    contraction FLOPs   the multiply-adds of Conv*/Conv*Transpose/DepthwiseConv*/SeparableConv*/
                        Dense layers, each multiply-add counted as 2 FLOPs. A convolution costs
                        2 · H_out · W_out · C_out · (k_h · k_w · C_in / groups); a transposed one
                        2 · H_in · W_in · C_in · k_h · k_w · C_out (every input pixel scatters a
                        kernel). Bias adds are NOT in this count. This is the figure the
                        benchmark turns into GFLOP/s, like the peak measurements (plain conv
                        and matmul) it is compared with.
    elementwise FLOPs   reported apart, not in the total: 1 per output element for a bias add,
                        an activation (ReLU, Activation, ...) and each extra operand of
                        Add/Multiply/...; 2 for BatchNormalization (scale and shift, as at
                        inference); the window size per output element for pooling.
    free layers         Input, padding, cropping, up-sampling, concatenation, reshapes and
                        dropout move data and count 0.
    uncounted layers    any other layer (e.g. a custom one): listed by name in the result, so
                        that nothing is left out silently.

Layers inside a nested Keras model (for Relative DepthNet: the ResNet50 encoder, the only one)
are counted with their nested model: `encoder` is the FLOPs inside nested models and
`decoder` those of the outer model's own layers (the decoder and the depth heads).

Shapes are found by running the model's graph on a symbolic input of the requested size
(nothing is computed), so a model built for any size (None, None) can be counted at every size.
"""

from __future__ import annotations

import dataclasses
import math

import keras

from rmd_tf.errors import InputError

CONVOLUTIONS = (keras.layers.Conv1D, keras.layers.Conv2D, keras.layers.Conv3D)
TRANSPOSED_CONVOLUTIONS = (
    keras.layers.Conv1DTranspose, keras.layers.Conv2DTranspose, keras.layers.Conv3DTranspose
)
DEPTHWISE_CONVOLUTIONS = (keras.layers.DepthwiseConv1D, keras.layers.DepthwiseConv2D)
SEPARABLE_CONVOLUTIONS = (keras.layers.SeparableConv1D, keras.layers.SeparableConv2D)
ACTIVATIONS = (
    keras.layers.ReLU, keras.layers.Activation, keras.layers.LeakyReLU, keras.layers.PReLU,
    keras.layers.ELU, keras.layers.Softmax,
)
MERGES = (
    keras.layers.Add, keras.layers.Subtract, keras.layers.Multiply, keras.layers.Average,
    keras.layers.Maximum, keras.layers.Minimum,
)
POOLINGS = (
    keras.layers.MaxPooling1D, keras.layers.MaxPooling2D, keras.layers.MaxPooling3D,
    keras.layers.AveragePooling1D, keras.layers.AveragePooling2D, keras.layers.AveragePooling3D,
)
GLOBAL_POOLINGS = (
    keras.layers.GlobalAveragePooling1D, keras.layers.GlobalAveragePooling2D,
    keras.layers.GlobalAveragePooling3D, keras.layers.GlobalMaxPooling1D,
    keras.layers.GlobalMaxPooling2D, keras.layers.GlobalMaxPooling3D,
)
FREE = (
    keras.layers.InputLayer, keras.layers.ZeroPadding1D, keras.layers.ZeroPadding2D,
    keras.layers.ZeroPadding3D, keras.layers.Cropping1D, keras.layers.Cropping2D,
    keras.layers.Cropping3D, keras.layers.UpSampling1D, keras.layers.UpSampling2D,
    keras.layers.UpSampling3D, keras.layers.Concatenate, keras.layers.Reshape,
    keras.layers.Flatten, keras.layers.Permute, keras.layers.Dropout, keras.layers.Identity,
)


@dataclasses.dataclass(frozen=True)
class LayerFlops:
    """One layer's count per image.

    Attributes:
        name: the layer's path, "outer/nested/layer" for a layer of a nested model.
        kind: "conv", "dense", "elementwise", "free" or "uncounted".
        contraction: multiply-adds × 2.
        elementwise: see the module docstring.
        output_shape: of the first output, batch 1.
    """

    name: str
    kind: str
    contraction: int
    elementwise: int
    output_shape: tuple


def _elements(shape) -> int:
    return math.prod(int(d) for d in shape)


def _uses_bias(layer) -> int:
    return 1 if getattr(layer, "use_bias", False) else 0


def _has_activation(layer) -> int:
    activation = getattr(layer, "activation", None)
    return 0 if activation is None or activation is keras.activations.linear else 1


def count_layer(layer: keras.layers.Layer, input_shapes: list[tuple], output_shape: tuple):
    """(kind, contraction FLOPs, elementwise FLOPs) of one layer at batch 1.

    Args:
        layer: a built Keras layer (not a nested model).
        input_shapes: the static shape of each tensor input, batch dimension included.
        output_shape: the static shape of its (first) output.
    """
    outputs = _elements(output_shape)
    # Bias and a fused activation each add one FLOP per output element.
    pointwise = outputs * (_uses_bias(layer) + _has_activation(layer))
    if isinstance(layer, SEPARABLE_CONVOLUTIONS):
        depthwise, pointwise_kernel = layer.depthwise_kernel.shape, layer.pointwise_kernel.shape
        # The depthwise result has C_in · multiplier channels at the output's spatial size.
        intermediate = outputs // int(pointwise_kernel[-1]) * int(pointwise_kernel[-2])
        contraction = 2 * intermediate * _elements(depthwise[:-2])
        contraction += 2 * outputs * int(pointwise_kernel[-2])
        return "conv", contraction, pointwise
    if isinstance(layer, DEPTHWISE_CONVOLUTIONS):
        return "conv", 2 * outputs * _elements(layer.kernel.shape[:-2]), pointwise
    if isinstance(layer, TRANSPOSED_CONVOLUTIONS):
        # Kernel (k..., C_out, C_in): each input element meets k... · C_out weights.
        return "conv", 2 * _elements(input_shapes[0]) * _elements(layer.kernel.shape[:-1]), pointwise
    if isinstance(layer, CONVOLUTIONS):
        # Kernel (k..., C_in / groups, C_out): each output element sums k... · C_in / groups products.
        return "conv", 2 * outputs * _elements(layer.kernel.shape[:-1]), pointwise
    if isinstance(layer, keras.layers.Dense):
        return "dense", 2 * outputs * int(layer.kernel.shape[0]), pointwise
    if isinstance(layer, keras.layers.BatchNormalization):
        return "elementwise", 0, 2 * outputs
    if isinstance(layer, ACTIVATIONS):
        return "elementwise", 0, outputs
    if isinstance(layer, MERGES):
        return "elementwise", 0, outputs * (len(input_shapes) - 1)
    if isinstance(layer, POOLINGS):
        return "elementwise", 0, outputs * _elements(layer.pool_size)
    if isinstance(layer, GLOBAL_POOLINGS):
        return "elementwise", 0, _elements(input_shapes[0])
    if isinstance(layer, FREE):
        return "free", 0, 0
    return "uncounted", 0, 0


def _graph_of(model: keras.Model):
    """The functional graph of `model` (a built Sequential model wraps one)."""
    graph = getattr(model, "_functional", None) if isinstance(model, keras.Sequential) else model
    if graph is None or not hasattr(graph, "_run_through_graph"):
        raise InputError(
            f"model {model.name!r} ({type(model).__name__}) has no functional graph to walk; "
            "FLOPs are counted for functional or built Sequential Keras models"
        )
    return graph


def _tensor_shapes(values) -> list[tuple]:
    return [tuple(v.shape) for v in keras.tree.flatten(values) if isinstance(v, keras.KerasTensor)]


def _walk(model: keras.Model, inputs, path: str, records: list[LayerFlops]):
    """Runs `model`'s graph on symbolic `inputs`, appending a record per layer; returns its outputs."""

    def operation_fn(operation):
        def compute(*args, **kwargs):
            name = f"{path}/{operation.name}"
            if isinstance(operation, keras.Model):
                return _walk(operation, args[0], name, records)
            outputs = operation.compute_output_spec(*args, **kwargs)
            output_shape = _tensor_shapes(outputs)[0]
            kind, contraction, elementwise = count_layer(
                operation, _tensor_shapes((args, kwargs)), output_shape
            )
            records.append(LayerFlops(name, kind, contraction, elementwise, output_shape))
            return outputs

        return compute

    # Keras' own graph executor (what Functional.compute_output_spec uses), so that
    # every nested model sees the shapes of this input size.
    return _graph_of(model)._run_through_graph(inputs, operation_fn=operation_fn)


def layer_flops(model: keras.Model, height: int, width: int) -> list[LayerFlops]:
    """Every layer's FLOPs per image for a [1, height, width, C] input, in graph order."""
    if len(model.inputs) != 1:
        raise InputError(f"model {model.name!r} has {len(model.inputs)} inputs; FLOPs need one image input")
    input_shape = tuple(model.inputs[0].shape)
    if len(input_shape) != 4:
        raise InputError(f"model {model.name!r} takes {input_shape}; FLOPs need images [B, H, W, C]")
    for name, given, built in (("height", height, input_shape[1]), ("width", width, input_shape[2])):
        if given <= 0 or built not in (None, given):
            raise InputError(f"{name} {given} does not fit model {model.name!r} built for {input_shape}")
    records: list[LayerFlops] = []
    _walk(model, keras.KerasTensor((1, height, width, input_shape[3])), model.name, records)
    return records


def model_forward_flops(model: keras.Model, height: int, width: int) -> dict:
    """The forward pass's FLOPs per image at height x width (conventions: module docstring).

    Returns:
        A dict: "forward" (contraction FLOPs, the total), "conv", "dense", "elementwise";
        "by_model" (contraction FLOPs of each nested model and of the outer model's own
        layers, keyed by model name); "encoder" and "decoder" when the model holds exactly
        one nested model; "conv_layers" (how many); "uncounted" (names of layers no rule
        covers); "layers" (the `LayerFlops` records).
    """
    records = layer_flops(model, height, width)
    by_model: dict[str, int] = {}
    for record in records:
        parts = record.name.split("/")
        owner = parts[1] if len(parts) > 2 else parts[0]
        by_model[owner] = by_model.get(owner, 0) + record.contraction
    result = {
        "height": height,
        "width": width,
        "forward": sum(r.contraction for r in records),
        "conv": sum(r.contraction for r in records if r.kind == "conv"),
        "dense": sum(r.contraction for r in records if r.kind == "dense"),
        "elementwise": sum(r.elementwise for r in records),
        "by_model": by_model,
        "conv_layers": sum(r.kind == "conv" for r in records),
        "uncounted": [r.name for r in records if r.kind == "uncounted"],
        "layers": records,
    }
    nested = [name for name in by_model if name != model.name]
    if len(nested) == 1:
        result["encoder"] = by_model[nested[0]]
        result["decoder"] = by_model.get(model.name, 0)
    return result


def train_step_flops(forward_per_image: int, pairs: int) -> int:
    """FLOPs of one training step of `pairs` view pairs.

    Both views of a pair go through the network (`rmd_tf.train.step` concatenates them
    into one batch of 2 · pairs images), and forward + backward is taken as 3 × forward
    (the backward pass computes a gradient for the activations and one for the weights,
    each about the forward's cost). The warp, SSIM and smoothness losses (hundreds of
    FLOPs per pixel against the network's ~10^5) and Adam (~10 FLOPs per weight) are left out.
    """
    return 3 * forward_per_image * 2 * pairs
