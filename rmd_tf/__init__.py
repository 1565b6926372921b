"""rmd_tf: RealMonoDepth (Ocal & Mustafa) in TensorFlow 2.

Data flows through the subpackages in this order (the layers: README "Structure"):
`data` (manifests, tf.data pairs) -> `model` (Relative DepthNet, scale
transform) -> `geometry` (warp) -> `losses` -> `train`.
"""

from rmd_tf._tensorflow import import_tensorflow as _import_tensorflow

_import_tensorflow()

__version__ = "0.1.0"
