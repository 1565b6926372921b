"""The start-up check of a sample of the image files (`--startup_image_checks`): every record's values
are checked, a bounded, evenly spread sample of the files is read, and the pipeline catches the
rest when it reads them."""

import pytest
import tensorflow as tf

from rmd_tf.data import pipeline as pl
from rmd_tf.data.manifest_validation import image_files, sampled_images, validate_manifest
from rmd_tf.data.manifest import read_manifest
from manifest_helpers import good_manifest, written
from rmd_tf.synthetic.dataset import write_stereo_dataset


def test_the_sample_is_spread_evenly_and_bounded():
    files = [f"f{i}" for i in range(100)]
    assert sampled_images(files, 5) == ["f0", "f25", "f50", "f74", "f99"]
    assert sampled_images(files, 200) == files and sampled_images(files, 0) == []


def test_only_sampled_files_are_read_but_every_records_values_are_checked(tmp_path):
    manifest = good_manifest(tmp_path, count=10)
    manifest.pairs[3].median_depth1 = -1.0  # a value problem in a record whose files are not sampled
    path = written(tmp_path, manifest)
    files = image_files(read_manifest(path), tmp_path)
    assert len(files) == 20
    sample = sampled_images(files, 4)
    outside = next(f for f in files if f not in sample and "s3" not in str(f))
    outside.unlink()
    sample[1].unlink()
    problems = validate_manifest(read_manifest(path), image_sample=4)
    messages = [str(p) for p in problems]
    assert any("median_depth1" in m for m in messages)
    assert any(str(sample[1]) in m for m in messages) and not any(str(outside) in m for m in messages)
    assert any(str(outside) in str(p) for p in validate_manifest(read_manifest(path)))  # all: found


def test_an_unsampled_bad_image_is_dropped_when_read_with_skip_bad_records(tmp_path):
    path = write_stereo_dataset(tmp_path, "indoor", list(range(6)), 32, 64)
    files = image_files(read_manifest(path), tmp_path)
    kept = set(sampled_images(files, 2))
    broken = next(f for f in files if f not in kept)
    broken.write_bytes(broken.read_bytes()[:200])  # cut short: the in-graph check fails on it
    config = pl.PipelineConfig(height=32, width=64, batch_size=1, augment=False, shuffle=False, repeat=False)
    with pytest.raises(tf.errors.InvalidArgumentError, match="cut short"):
        list(pl.make_dataset([path], config=config, image_sample=2))
    served = list(pl.make_dataset([path], config=config, image_sample=2, skip_bad_records=True))
    records = sorted(int(batch["record"][0]) for batch in served)
    assert len(records) == 5 and len(set(records)) == 5  # the pair with the broken file is dropped
