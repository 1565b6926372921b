"""rmd-predict refuses what would destroy or mix up data, before the model loads (no model needed).

Each command passes a model folder that does not exist: had the check come after the model load,
the error would be "no such model folder" instead of the reason asserted. One command per kind of
refusal (each start costs seconds of TensorFlow import); the variants call the checks directly.
A folder's images cut short are skipped and counted, shown with a stand-in model.
"""

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from predict_helpers import cli, png_header_only

from rmd_tf.devkits.frames import image_files
from rmd_tf.errors import InputError
from rmd_tf.predict import check_median_depth, check_output_dir


@pytest.fixture
def photos(tmp_path, rng):
    folder = tmp_path / "photos"
    folder.mkdir()
    for name in ("a.png", "b.jpg"):
        cv2.imwrite(str(folder / name), (rng.random((24, 32, 3)) * 255).astype(np.uint8))
    return folder


def contents(folder):
    """{relative path: bytes} of every file under `folder`."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def refused(tmp_path, *flags):
    """Runs rmd-predict with a missing model; asserts exit 2, one error line, no traceback."""
    result = cli("rmd_tf.predict", f"--model={tmp_path / 'no_model'}", *flags)
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr and len(errors) == 1, result.stderr[-2000:]
    assert "no such model folder" not in errors[0]
    return errors[0]


def test_predicting_into_the_input_folder_is_refused_and_leaves_it_untouched(photos, tmp_path):
    before = contents(photos)
    error = refused(tmp_path, f"--input={photos}", f"--output_dir={photos}/.")
    assert "is the input folder" in error and "choose a folder apart from the inputs" in error
    assert contents(photos) == before


@pytest.mark.parametrize("case", ["the input folder", "inside it", "the parent of one image", "holds a linked input"])
def test_an_output_folder_that_holds_the_inputs_is_refused(case, photos, tmp_path):
    source, output, expected = photos, photos, "is the input folder"
    if case == "inside it":
        output, expected = photos / "depth", "is inside the input folder"
    elif case == "the parent of one image":
        source, expected = photos / "a.png", "holds the input"
    elif case == "holds a linked input":  # the input folder holds a link to a file in the output folder
        source, expected = tmp_path / "links", "holds the input"
        source.mkdir()
        os.symlink(photos / "a.png", source / "a.png")
    files = image_files(source) if source.is_dir() else [source]
    with pytest.raises(InputError, match=expected):
        check_output_dir(output, source, files)


def test_an_output_folder_beside_or_above_the_inputs_is_accepted(photos, tmp_path):
    check_output_dir(tmp_path / "depth", photos, image_files(photos))
    check_output_dir(tmp_path, photos, image_files(photos))  # the input folder is a sub-folder of it
    check_output_dir(photos / "depth", photos / "a.png", [photos / "a.png"])  # a single image's sub-folder
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="exists and is not a folder"):
        check_output_dir(tmp_path / "file", photos, image_files(photos))


def test_median_depth_is_refused_when_not_finite_and_positive_before_the_model_loads(photos, tmp_path):
    error = refused(tmp_path, f"--input={photos}", f"--output_dir={tmp_path / 'out'}", "--median_depth=nan")
    assert "--median_depth=nan: μ must be a finite number > 0" in error
    assert not (tmp_path / "out").exists()
    for value in (float("inf"), -float("inf"), 0.0, -2.0):
        with pytest.raises(InputError, match="finite number > 0"):
            check_median_depth(value)
    check_median_depth(None)
    check_median_depth(4.2)


def test_a_single_image_over_the_size_limit_is_refused_from_its_header(tmp_path):
    huge = tmp_path / "huge.png"
    huge.write_bytes(png_header_only(20000, 20000))  # 1.2 GB decoded; the file is 68 bytes
    error = refused(tmp_path, f"--input={huge}", f"--output_dir={tmp_path / 'out'}")
    assert "huge.png: 20000x20000 pixels (400 MP) is over --max_image_pixels=100000000" in error
    assert not (tmp_path / "out").exists()


def test_a_sparse_depth_folder_missing_an_input_is_refused(photos, tmp_path):
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    np.save(sparse / "a.npy", np.ones((24, 32), np.float32))
    before = contents(photos)
    error = refused(tmp_path, f"--input={photos}", f"--output_dir={tmp_path / 'out'}",
                    f"--sparse_depth_file={sparse}")
    assert "no sparse depth for 1 of 2 input(s): b.npy" in error
    assert not (tmp_path / "out").exists() and contents(photos) == before


def cut_copy(source, target):
    """`target` holds the first two thirds of `source`: the header intact, the image data cut."""
    content = source.read_bytes()
    target.write_bytes(content[: len(content) * 2 // 3])
    return target


@pytest.mark.parametrize("name, kind", [("a.png", "PNG"), ("b.jpg", "JPEG")])
def test_a_single_image_cut_short_is_refused_before_the_model_loads(photos, tmp_path, name, kind):
    image = cut_copy(photos / name, tmp_path / name)
    error = refused(tmp_path, f"--input={image}", f"--output_dir={tmp_path / 'out'}")
    assert error.startswith(f"error: {image}: truncated {kind}"), error
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("case", ["NaN in a folder's file", "a folder's file cut short", "one file of another size"])
def test_a_bad_sparse_depth_file_is_refused_before_the_model_loads(photos, tmp_path, case):
    samples = np.zeros((24, 32), np.float32)
    samples[3, 4] = 2.0
    folder = tmp_path / "sparse"
    folder.mkdir()
    for stem in ("a", "b"):
        np.save(folder / f"{stem}.npy", samples)
    given, bad = folder, folder / "b.npy"
    if case == "NaN in a folder's file":
        np.save(bad, np.where(samples > 0, np.nan, samples))
        words = "sparse depth has 1 non-finite or negative value(s)"
    elif case == "a folder's file cut short":
        bad.write_bytes(bad.read_bytes()[:-40])
        words = "cannot read sparse depth"
    else:
        given = bad = tmp_path / "samples.npy"
        np.save(bad, np.ones((32, 24), np.float32))
        words = "sparse depth is (32, 24), the image a.png is (24, 32)"
    error = refused(tmp_path, f"--input={photos}", f"--output_dir={tmp_path / 'out'}", f"--sparse_depth_file={given}")
    assert error.startswith(f"error: {bad}: ") and words in error, error
    assert not (tmp_path / "out").exists()


# rmd-predict with a model that answers depth 1 everywhere (no model to load, no TensorFlow).
STAND_IN_PREDICT = """
import sys
import numpy as np
import rmd_tf.predict.main as predict

class StandIn:
    def predict(self, images, median_depth=None, sparse_depth=None):
        return np.ones(images.shape[:3], np.float32), median_depth

predict.open_depth_model = lambda path, checkpoint=None: StandIn()
sys.argv = ["rmd-predict", *sys.argv[1:]]
predict.run()
"""


def test_images_of_a_folder_cut_short_are_skipped_counted_and_the_others_written(photos, tmp_path):
    cut_copy(photos / "a.png", photos / "c.png")
    cut_copy(photos / "b.jpg", photos / "d.jpg")
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-c", STAND_IN_PREDICT, "--model=unused", f"--input={photos}",
                             f"--output_dir={out}"], capture_output=True, text=True, timeout=600)
    assert result.returncode == 1, result.stderr[-2000:]
    failed = [line for line in result.stderr.splitlines() if line.startswith("failed: ")]
    assert len(failed) == 2, result.stderr[-2000:]
    assert failed[0].startswith(f"failed: {photos / 'c.png'}: truncated PNG") and \
        failed[1].startswith(f"failed: {photos / 'd.jpg'}: truncated JPEG"), failed
    assert "2 image(s) written" in result.stdout and "2 failed" in result.stdout
    assert sorted(p.name for p in out.iterdir()) == ["a.png.npy", "a.png.png", "b.jpg.npy", "b.jpg.png"]
