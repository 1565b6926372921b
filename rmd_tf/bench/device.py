"""The device `rmd-bench` measures on: what it is, its memory, and its peak conv and matmul rates.

The peaks are the reference of every rate's fraction of peak (`rmd_tf.bench.report`); they are
timed as every other part is (`rmd_tf.bench.timing`).
"""

from __future__ import annotations

import os
import platform
import resource
import sys
from collections.abc import Callable

import keras
import tensorflow as tf

from rmd_tf.bench.timing import Rate, time_calls
from rmd_tf.errors import InputError
from rmd_tf.train.components import cpu_has_bfloat16

# The dtype of the conv peak that a Keras policy's matmuls and convolutions run in.
POLICY_COMPUTE_DTYPE = {"float32": "float32", "mixed_bfloat16": "bfloat16", "mixed_float16": "float16"}


# ---------------------------------------------------------------- the machine
def peak_rss_mib() -> float:
    """This process's peak resident memory so far (it never goes down), MiB."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024 if sys.platform == "darwin" else 1024)  # bytes on macOS, KiB on Linux


def gpus() -> list:
    """The machine's GPUs that TensorFlow sees, whether or not this process uses them."""
    return tf.config.list_physical_devices("GPU")


def visible_gpus() -> list:
    """The GPUs this process computes on: `gpus()` unless `hide_gpus` ran."""
    return tf.config.get_visible_devices("GPU")


def hide_gpus() -> bool:
    """Keeps this process off the GPUs, for a part that times other processes on them.

    TensorFlow takes nearly all of a GPU's memory in the first process that uses it.

    Returns:
        Whether this process is off the GPUs: False when its runtime has started already
        (earlier jobs in this process, without --isolate).
    """
    if not visible_gpus():
        return True
    try:
        tf.config.set_visible_devices([], "GPU")
    except RuntimeError:
        return False
    return True


def compute_device() -> str:
    """Where the measured tensors live: the first GPU when there is one."""
    return "/GPU:0" if visible_gpus() else "/CPU:0"


def reset_gpu_memory_peak() -> None:
    if visible_gpus():
        tf.config.experimental.reset_memory_stats("GPU:0")


def gpu_memory_peak_mib() -> float | None:
    """The first GPU's peak allocated memory since the last reset, MiB (None without a GPU in use)."""
    if not visible_gpus():
        return None
    return tf.config.experimental.get_memory_info("GPU:0")["peak"] / 2**20


def gpu_support() -> str:
    """What this TensorFlow was built for: 'TensorFlow 2.21.0, CUDA 12.5, cuDNN 9' or '..., built without CUDA'."""
    build = tf.sysconfig.get_build_info()
    if not build.get("is_cuda_build"):
        return f"TensorFlow {tf.__version__}, built without CUDA"
    return f"TensorFlow {tf.__version__}, CUDA {build.get('cuda_version')}, cuDNN {build.get('cudnn_version')}"


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


#: the instruction-set flags a speed figure names (AVX2, AVX-512, the bfloat16 ones)
SPEED_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def cpu_line() -> str:
    """'<model>, <n> cores, flags <the SPEED_FLAGS it has>': the CPU as a speed figure names it."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as info:
            words = set(next((line for line in info if line.startswith("flags")), "").split())
    except OSError:
        words = set()
    return f"{cpu_model()}, {os.cpu_count()} cores, flags {' '.join(f for f in SPEED_FLAGS if f in words) or 'unknown'}"


def describe_device() -> dict:
    """CPU model and cores, GPUs, library versions: what a rate is only comparable under."""
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    names = [tf.config.experimental.get_device_details(g).get("device_name", g.name) for g in gpus()]
    return {
        "cpu_model": cpu_model(),
        "cpu_cores": os.cpu_count(),
        "cpu_cores_usable": usable,
        "cpu_bfloat16": cpu_has_bfloat16(),
        "gpus": names,
        "gpu_support": gpu_support(),
        # On Ampere and later GPUs float32 matmuls and convolutions run as TF32 when this is on.
        "tensor_float_32": bool(tf.config.experimental.tensor_float_32_execution_enabled()),
        "tensorflow": tf.__version__,
        "keras": keras.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


# ---------------------------------------------------------------------- peaks
def _chained(operation: Callable, first: tf.Variable, chain: int) -> Callable[[], float]:
    """A compiled call applying `operation` `chain` times, each to the previous result."""

    @tf.function
    def run():
        value = first
        for _ in range(chain):
            value = operation(value)
        return value[(0,) * len(value.shape)]

    return lambda: run().numpy()


def conv_peak(shape: tuple[int, ...], dtype: str, chain: int, warmup: int, repeats: int) -> dict:
    """GFLOP/s of a 3x3 'SAME' convolution, input [N, H, W, C_in] -> C_out channels.

    Args:
        shape: (N, H, W, C_in, C_out).
        chain: convolutions per timed call, each of the previous output (needs C_in == C_out);
            more than one hides the per-call overhead on a fast GPU.
    """
    batch, height, width, channels_in, channels_out = shape
    if chain > 1 and channels_in != channels_out:
        raise InputError(f"chaining convolutions needs C_in == C_out, got conv shape {shape}")
    with tf.device(compute_device()):
        # Variables, not constants: the graph optimiser must not fold the op away. The
        # scale keeps a chain of convolutions near unit variance.
        images = tf.Variable(tf.cast(tf.random.normal([batch, height, width, channels_in]), dtype))
        scale = (9 * channels_in) ** -0.5
        kernel = tf.Variable(tf.cast(tf.random.normal([3, 3, channels_in, channels_out]) * scale, dtype))
        call = _chained(lambda x: tf.nn.conv2d(x, kernel, 1, "SAME"), images, chain)
        seconds = time_calls(call, warmup, repeats)
    flops = 2 * batch * height * width * channels_out * channels_in * 9 * chain
    return _peak_record("conv3x3", dtype, f"{batch}x{height}x{width}x{channels_in}->{channels_out}", flops, seconds)


def matmul_peak(size: int, dtype: str, chain: int, warmup: int, repeats: int) -> dict:
    """GFLOP/s of a size x size matrix product (2 · size³ FLOPs), `chain` of them per call."""
    with tf.device(compute_device()):
        left = tf.Variable(tf.cast(tf.random.normal([size, size]), dtype))
        right = tf.Variable(tf.cast(tf.random.normal([size, size]) * size**-0.5, dtype))
        call = _chained(lambda x: tf.linalg.matmul(x, right), left, chain)
        seconds = time_calls(call, warmup, repeats)
    return _peak_record("matmul", dtype, f"{size}x{size}", 2 * size**3 * chain, seconds)


def _peak_record(op: str, dtype: str, shape: str, flops: int, seconds: list[float]) -> dict:
    rate = Rate.from_times(flops / 1e9, seconds)
    return {
        "part": "peaks", "op": op, "dtype": dtype, "shape": shape, "flops_per_call": flops,
        "rate": rate.median, "rate_low": rate.low, "rate_high": rate.high, "unit": "GFLOP/s",
        "seconds_median": rate.seconds_median,
    }
