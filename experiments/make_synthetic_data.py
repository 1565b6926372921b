"""Writes the synthetic stereo data sets the CPU-sized flag files train on.

    python experiments/make_synthetic_data.py --output_dir=workspace/manifests

Renders --pairs indoor (≈1-10 m, baseline 0.25 m) and --pairs outdoor (≈2-150 m,
baseline 0.54 m) stereo pairs at --height x --width into
<output_dir>/synthetic_indoor/ and <output_dir>/synthetic_outdoor/, each with its
manifest.json (μ: median of the rendered depth) and ground-truth depth.
"""

from pathlib import Path

from absl import app, flags

from rmd_tf.synthetic import write_stereo_dataset

flags.DEFINE_string("output_dir", "workspace/manifests", "Where the two data sets are written.")
flags.DEFINE_integer("pairs", 16, "Stereo pairs per data set.")
flags.DEFINE_integer("height", 128, "Rendered height.")
flags.DEFINE_integer("width", 256, "Rendered width.")
flags.DEFINE_integer("first_seed", 0, "Seed of the first pair (held-out sets use other seeds).")
FLAGS = flags.FLAGS


def main(argv):
    del argv
    seeds = list(range(FLAGS.first_seed, FLAGS.first_seed + FLAGS.pairs))
    for kind in ("indoor", "outdoor"):
        path = write_stereo_dataset(
            Path(FLAGS.output_dir) / f"synthetic_{kind}", kind, seeds, FLAGS.height, FLAGS.width
        )
        print(path)


if __name__ == "__main__":
    app.run(main)
