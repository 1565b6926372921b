"""`rmd-predict`: depth maps, pictures and point clouds from a trained model.

main         the command: flags, the checks made before the model loads, the loop over images
inputs       images, folders, videos, a manifest's views, sparse depth: read and checked
models       the model behind --model: a SavedModel or run folder (TensorFlow), or an ONNX or
             TFLite export run without TensorFlow (`rmd_tf.export.runtime`)
outputs      the files written per image, and the progress line
visualize    the depth picture: colour map and colour bar
point_cloud  coloured 3-D points (PLY) from depth and intrinsics
"""

from rmd_tf.predict.main import check_median_depth, check_output_dir, check_predictor, load_predictor, run

__all__ = ["check_median_depth", "check_output_dir", "check_predictor", "load_predictor", "run"]
