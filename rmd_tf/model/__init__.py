"""Relative DepthNet (ResNet50 U-Net) and the scale transform."""

from rmd_tf.model.depth_net import build_relative_depthnet, check_input_size, synchronize_batch_norm
from rmd_tf.model.scale import scale_transform

__all__ = ["build_relative_depthnet", "check_input_size", "scale_transform", "synchronize_batch_norm"]
