"""Installs rmd_tf (RealMonoDepth in TensorFlow 2) and its preprocessing tools.

TensorFlow itself comes from an extra so that CPU and GPU users never get two
TensorFlow distributions shadowing each other:

    pip install ".[cpu]"        # tensorflow-cpu 2.21
    pip install ".[gpu]"        # tensorflow[and-cuda] 2.21 (Linux, NVIDIA)
    pip install ".[cpu,test]"   # plus the test tools
"""

from setuptools import find_packages, setup

TENSORFLOW = ">=2.21,<2.22"

setup(
    name="rmd_tf",
    version="0.1.0",
    description=(
        "RealMonoDepth: self-supervised monocular depth across scenes with "
        "different depth ranges, in TensorFlow 2"
    ),
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    python_requires=">=3.10",
    packages=find_packages(include=["rmd_tf", "rmd_tf.*", "preprocess", "preprocess.*"]),
    install_requires=[
        "numpy>=2,<3",
        "absl-py>=2",
        "opencv-python-headless>=4.8",
        "pycolmap>=4.2,<4.3",
        "scikit-image>=0.22",
        "pillow>=10",  # image sizes from the header (rmd_tf.image_io.header_size)
        "scipy>=1.11",  # MATLAB v5 files (Make3D, NYU splits)
        "h5py>=3.9",  # MATLAB v7.3 files (the NYUv2 labeled set)
        "tensorboard>=2.21",  # tf.summary needs it; tensorflow-cpu does not bring it
        "apache-beam>=2.78,<3",  # the preprocessing jobs run on Beam (preprocess.engine)
    ],
    extras_require={
        "cpu": ["tensorflow-cpu" + TENSORFLOW],
        "gpu": ["tensorflow[and-cuda]" + TENSORFLOW],
        # rmd-export --format=onnx; tf2onnx 1.16 pins protobuf 3.20, older than TensorFlow 2.21 needs.
        # rmd-export --format=onnx, and rmd-predict on .onnx models (onnxruntime).
        "onnx": ["tf2onnx>=1.17", "onnxruntime>=1.23"],
        # rmd-predict on .tflite models: LiteRT, TensorFlow Lite's runtime apart from TensorFlow.
        "litert": ["ai-edge-litert>=2.1"],
        # The export and predictor tests run by default, so the test extra brings both runtimes.
        "test": ["pytest>=8", "pytest-xdist>=3", "hypothesis>=6", "tf2onnx>=1.17", "onnxruntime>=1.23",
                 "ai-edge-litert>=2.1"],
    },
    entry_points={
        "console_scripts": [
            "rmd-demo=rmd_tf.demo.main:run",
            "rmd-train=rmd_tf.train.main:run",
            "rmd-export=rmd_tf.export.main:run",
            "rmd-predict=rmd_tf.predict:run",
            "rmd-evaluate=rmd_tf.evaluation.main:run",
            "rmd-bench=rmd_tf.bench.main:run",
            "rmd-validate-manifest=rmd_tf.data.validate_manifest:run",
            "rmd-sfm=preprocess.sfm:run",
            "rmd-kitti=preprocess.kitti:run",
            "rmd-mannequin=preprocess.mannequin:run",
        ],
    },
)
