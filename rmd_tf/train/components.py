"""What a training run is built from: precision, strategy, model, optimizer, data."""

from __future__ import annotations

import functools
import hashlib
import math
import os
import platform
from collections.abc import Sequence
from pathlib import Path

import keras
import tensorflow as tf
from absl import logging

from rmd_tf.cli import one_line
from rmd_tf.data.manifest import Manifest, read_manifest
from rmd_tf.data.pipeline import load_tables, make_dataset
from rmd_tf.data.view_tables import ViewTable
from rmd_tf.errors import InputError
from rmd_tf.model import build_relative_depthnet, synchronize_batch_norm
from rmd_tf.train.config import DataConfig, OptimizerConfig, RuntimeConfig, TrainConfig, check_manifests_exist
from rmd_tf.paths import RemotePath, as_path
from rmd_tf.train.schedule import paper_learning_rate
from rmd_tf.train.workers import WorkerRole

BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_has_bfloat16() -> bool:
    """Whether the CPU computes bfloat16 natively (AMX or AVX512-BF16), from /proc/cpuinfo."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as info:
            words = set(info.read().split())
    except OSError:
        return False
    return any(flag in words for flag in BF16_CPU_FLAGS)


def choose_precision(requested: str) -> str:
    """The Keras dtype policy for `requested`; 'auto': fp16 on GPUs, bf16 on capable CPUs, else fp32."""
    if requested != "auto":
        return requested
    if tf.config.list_physical_devices("GPU"):
        return "mixed_float16"
    return "mixed_bfloat16" if cpu_has_bfloat16() else "float32"


def split_cpu(count: int) -> None:
    """Splits the CPU into `count` logical devices; must run before TensorFlow uses a device."""
    if count > 1:
        cpu = tf.config.list_physical_devices("CPU")[0]
        tf.config.set_logical_device_configuration(cpu, [tf.config.LogicalDeviceConfiguration()] * count)


XLA_CACHE_VARIABLE = "RMD_TF_XLA_CACHE_DIR"
_PERSISTENT_CACHE_FLAG = "--tf_xla_persistent_cache_directory"


def xla_cache_directory(setting_value: str) -> Path | None:
    """The folder of --xla_cache_dir, one subfolder per CPU feature set; None when off.

    auto is $RMD_TF_XLA_CACHE_DIR when set, else off; none (or empty) is off. XLA's cache key
    does not hold the CPU's instruction set, and code compiled for AMX or AVX-512 stops another
    CPU with SIGILL, so a home folder shared by unlike machines gets one subfolder per feature
    set (a hash of /proc/cpuinfo's model and flags).
    """
    value = setting_value.strip()
    if value.lower() == "auto":
        value = os.environ.get(XLA_CACHE_VARIABLE, "")
    if value.lower() in ("", "none"):
        return None
    return Path(os.path.expanduser(value)) / f"cpu-{_cpu_fingerprint()}"


def _cpu_fingerprint() -> str:
    """A short hash of the CPU's model and feature flags (the platform's name where there is no
    /proc/cpuinfo)."""
    try:
        lines = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        lines = []
    wanted = sorted({line.strip() for line in lines if line.split(":")[0].strip() in ("model name", "flags")})
    text = "\n".join(wanted) or f"{platform.machine()} {platform.processor()}"
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def use_xla_cache(setting_value: str) -> Path | None:
    """Points XLA's persistent compilation cache at --xla_cache_dir; returns the folder, or None.

    XLA reads TF_XLA_FLAGS once, at its first compilation in the process: set before that it
    applies to the whole process; after it, it has no effect (a process that compiled already).
    A cache folder named in TF_XLA_FLAGS already (by the user, or an earlier run in the process)
    wins, and is returned. A folder that cannot be made leaves
    the cache off, with a warning: it costs time, never correctness.
    """
    existing = os.environ.get("TF_XLA_FLAGS", "")
    for flag in existing.split():
        if flag.startswith(_PERSISTENT_CACHE_FLAG + "="):
            return Path(flag.partition("=")[2]) if flag.partition("=")[2] else None
    directory = xla_cache_directory(setting_value)
    if directory is None:
        return None
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        logging.warning("--xla_cache_dir=%s: cannot create %s (%s); compiling without a cache", setting_value,
                        directory, error)
        return None
    os.environ["TF_XLA_FLAGS"] = f"{existing} {_PERSISTENT_CACHE_FLAG}={directory}".strip()
    return directory


def make_strategy(config: RuntimeConfig) -> tf.distribute.Strategy:
    """The tf.distribute strategy named by --strategy."""
    if config.strategy == "default":
        return tf.distribute.get_strategy()
    if config.strategy == "mirrored":
        devices = list(config.devices) or None
        if devices is None and not tf.config.list_physical_devices("GPU"):
            devices = [d.name for d in tf.config.list_logical_devices("CPU")]
        return tf.distribute.MirroredStrategy(devices)
    if config.strategy == "multi_worker":
        # TF_CONFIG was read and checked before (`rmd_tf.train.workers`); this connects the
        # workers, waiting for every one of them. TensorFlow logs a line per all-reduce it traces.
        tf.get_logger().setLevel("WARNING")
        return tf.distribute.MultiWorkerMirroredStrategy()
    if config.strategy == "tpu":
        # No TPU is bad input, not a bug: ValueError without --tpu, OSError for a name that does not
        # resolve, OpError for an address that answers but is no TPU.
        try:
            resolver = tf.distribute.cluster_resolver.TPUClusterResolver(tpu=config.tpu)
            tf.config.experimental_connect_to_cluster(resolver)
            tf.tpu.experimental.initialize_tpu_system(resolver)
        except (ValueError, OSError, tf.errors.OpError) as error:
            reason = one_line(error, 300) or type(error).__name__
            raise InputError(f"--strategy=tpu: no TPU to connect to with --tpu={config.tpu!r} ({reason}); "
                             "name a TPU or its grpc:// address with --tpu, or use --strategy=default "
                             "or mirrored") from error
        return tf.distribute.TPUStrategy(resolver)
    raise InputError(f"unknown strategy {config.strategy!r}")


def encoder_weights(value: str) -> str | None:
    return None if value.lower() in ("", "none") else value


def build_model(config: TrainConfig, strategy: tf.distribute.Strategy) -> keras.Model:
    """Relative DepthNet in the strategy's scope (batch norm synchronised across replicas)."""
    weights = encoder_weights(config.runtime.encoder_weights)
    size = (config.data.pipeline.height, config.data.pipeline.width)
    with strategy.scope():
        model = build_relative_depthnet(size, weights)  # InputError when 'imagenet' cannot be had
        if strategy.num_replicas_in_sync > 1:
            synchronize_batch_norm(model)
    return model


def build_optimizer(
    config: OptimizerConfig, max_steps: int, precision: str, strategy: tf.distribute.Strategy
) -> keras.optimizers.Optimizer:
    """Adam with the paper's polynomial decay; wrapped for loss scaling under mixed_float16."""
    with strategy.scope():
        optimizer = keras.optimizers.Adam(
            learning_rate=paper_learning_rate(config.learning_rate, max_steps, config.lr_power),
            beta_1=config.adam_beta1,
            beta_2=config.adam_beta2,
            epsilon=config.adam_epsilon,
        )
        if precision == "mixed_float16":
            optimizer = keras.optimizers.LossScaleOptimizer(optimizer)
    return optimizer


def manifest(path: str) -> Manifest:
    """The manifest at `path`, read once per version of the file: start-up asks for each manifest
    several times (the epoch size, the steps, the data), and the paper's union is ~122k records."""
    file = as_path(path)
    try:
        version = (file.stat_size(),) if isinstance(file, RemotePath) else (file.stat().st_mtime_ns, file.stat().st_size)
    except OSError:
        return read_manifest(path)  # which names the file
    return _read_manifest(os.fspath(file), version)


@functools.lru_cache(maxsize=16)
def _read_manifest(path: str, version: tuple) -> Manifest:
    del version  # part of the cache key only
    return read_manifest(path)


def views_per_scene(config: DataConfig) -> list[int | None]:
    """Per manifest: --views_per_scene for the moving-camera data sets, None (every pair) otherwise."""
    chosen = []
    for path in config.manifests:
        dataset = manifest(path).dataset
        chosen.append(config.views_per_scene if dataset in config.views_per_scene_datasets else None)
    return chosen


def pairs_per_epoch(config: DataConfig) -> int:
    """Pairs in one epoch: every pair of each manifest, or views_per_scene per scene (of the scenes
    with a view that has a partner, for a manifest with views)."""
    total = 0
    for path, views in zip(config.manifests, views_per_scene(config)):
        read = manifest(path)
        if views is None:
            total += len(read.pairs)
        elif read.views:
            total += views * len({view.scene for view in read.views if view.partners})
        else:
            total += views * len({pair.scene for pair in read.pairs})
    return total


def total_steps(config: TrainConfig) -> int:
    """--max_steps, or --epochs worth of batches."""
    schedule = config.schedule
    if schedule.max_steps > 0:
        return schedule.max_steps
    return schedule.epochs * max(1, math.ceil(pairs_per_epoch(config.data) / config.data.pipeline.batch_size))


def image_sample(config: DataConfig) -> int | None:
    """How many image files per manifest are checked before the first step (None: all)."""
    return None if config.startup_image_checks < 0 else config.startup_image_checks


def check_data(config: DataConfig) -> list[ViewTable]:
    """Every manifest read and validated (every record's values, a sample of its image files):
    the tables `build_dataset` serves. Numpy only: it runs before the workers connect."""
    check_manifests_exist(config)
    return load_tables([manifest(path) for path in config.manifests], config.pipeline, config.skip_bad_records,
                       views_per_scene=views_per_scene(config), image_sample=image_sample(config))


def build_dataset(config: DataConfig, skip_pairs: int, tables: Sequence[ViewTable] | None = None,
                  shard: tuple[int, int] = (0, 1), replicas_per_shard: int = 1) -> tf.data.Dataset:
    """The mixed, augmented pair batches, starting `skip_pairs` into the stream: all of each batch,
    or a worker's `shard` of it (`rmd_tf.data.pipeline.shard_positions`)."""
    if tables is None:
        tables = check_data(config)
    mixing = ("union at natural sizes" if config.manifest_mixing == "union"
              else f"weights {config.manifest_weights or 'equal'}")
    logging.info("data: %s, %s", config.manifests, mixing)
    return make_dataset(
        config.manifests,
        config.manifest_weights or None,
        config.pipeline,
        skip_bad_records=config.skip_bad_records,
        views_per_scene=views_per_scene(config),
        skip_pairs=skip_pairs,
        mixing=config.manifest_mixing,
        shard=shard,
        image_sample=image_sample(config),
        replicas_per_shard=replicas_per_shard,
        tables=tables,
    )


def distribute_dataset(strategy: tf.distribute.Strategy, role: WorkerRole, config: DataConfig, skip_pairs: int,
                       tables: Sequence[ViewTable]):
    """The batches as the strategy's replicas take them. Several workers: each builds and reads
    its own shard of every batch (nothing of the others' is decoded); one: the whole batch split
    over its replicas, as before."""
    if role.count == 1:
        return strategy.experimental_distribute_dataset(build_dataset(config, skip_pairs, tables))

    def per_worker(context: tf.distribute.InputContext) -> tf.data.Dataset:
        replicas = context.num_replicas_in_sync // context.num_input_pipelines
        return build_dataset(config, skip_pairs, tables, (context.input_pipeline_id, context.num_input_pipelines),
                             replicas)

    return strategy.distribute_datasets_from_function(per_worker)
