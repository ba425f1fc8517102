"""Installs dfpnet_tf (model, losses, training, evaluation, export) and data_pipeline (readers,
synth)."""

import os

from setuptools import find_packages, setup

# Which build of the same TensorFlow release to install: DFPNET_TF_BUILD=cpu (default) or gpu
# (`make TF_BUILD=gpu`). The two wheels install the same `tensorflow` module, so exactly one is ever
# required; an extra could only add the GPU wheel next to the CPU one, never replace it.
TENSORFLOW_BUILDS = {
    "cpu": "tensorflow-cpu>=2.15,<2.16",
    # The CUDA and cuDNN libraries come as pip wheels with the `and-cuda` extra (Linux x86-64 only).
    "gpu": "tensorflow[and-cuda]>=2.15,<2.16",
}
TENSORFLOW_BUILD = os.environ.get("DFPNET_TF_BUILD", "cpu")
if TENSORFLOW_BUILD not in TENSORFLOW_BUILDS:
    raise SystemExit(
        f"DFPNET_TF_BUILD={TENSORFLOW_BUILD!r}: expected one of {', '.join(TENSORFLOW_BUILDS)}"
    )

setup(
    name="dfpnet-tf",
    version="0.1.0",
    description="DFPNet: unsupervised monocular depth, optical flow and camera pose, in TensorFlow 2 / Keras",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    packages=find_packages(
        include=["dfpnet_tf", "dfpnet_tf.*", "data_pipeline", "data_pipeline.*"]
    ),
    # The standard KITTI split lists (data_pipeline/splits/README.md), resolved by name
    # (--split=eigen).
    package_data={"data_pipeline": ["splits/README.md", "splits/*/*.txt"]},
    # TF 2.15 is the last release whose tf.keras is Keras 2 and that TF Addons supports
    # (docs/DESIGN.md).
    python_requires=">=3.9,<3.12",
    install_requires=[
        TENSORFLOW_BUILDS[TENSORFLOW_BUILD],
        "tensorflow-addons==0.23.0",
        "numpy<2",
        "opencv-python-headless>=4.8,<5",
        "absl-py>=2,<3",
    ],
    # pyflakes: tests/test_static.py, so that an undefined name fails in seconds, not at the end of
    # a run.
    # ruff: `make lint`, pinned exactly because a formatter's output changes between its releases.
    extras_require={"test": ["pytest", "pytest-xdist", "pyflakes>=3,<5", "ruff==0.8.6"]},
    entry_points={
        "console_scripts": [
            "dfpnet-summary=dfpnet_tf.model.summary:run",
            "dfpnet-train=dfpnet_tf.training.cli:run",
            "dfpnet-eval=dfpnet_tf.evaluation.cli:run",
            "dfpnet-export=dfpnet_tf.export.cli:run",
            "dfpnet-infer=dfpnet_tf.export.infer:run",
            "dfpnet-data=data_pipeline.inspect_cli:run",
            "dfpnet-synth=data_pipeline.synth.cli:run",
        ],
    },
)
