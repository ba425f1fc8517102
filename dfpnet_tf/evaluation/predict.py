"""Predictions from a model for evaluation: a Keras DFPNet (training run directory) or an exported
SavedModel.

Owns the detection of what a model path is and the adaptation of both kinds to one interface: RGB
uint8 frames of any size in, depth / flow / pose out. A run directory (`config.json`,
`checkpoints/`) is restored by `dfpnet_tf.training.checkpoint.load_model_from_run`; its frames are
resized to the run's training size (a multiple of 32) and turned into the stacked grayscale input of
docs/INTERFACES.md. A SavedModel (`saved_model.pb`) is called through its `depth`, `flow` and `pose`
signatures, which resize internally.
"""

import abc
import json
import os
from typing import Optional, Tuple

import numpy as np
import tensorflow as tf

from dfpnet_tf import geometry
from dfpnet_tf.evaluation import flow as flow_lib

DEFAULT_INPUT_HW = (192, 608)


class Predictor(abc.ABC):
    """The evaluation's view of a model.

    Attributes:
        num_parameters: trainable parameter count for the tables' size column, None when unknown.
    """

    num_parameters: Optional[int] = None

    @abc.abstractmethod
    def depth(self, image_t: np.ndarray, image_t1: np.ndarray) -> np.ndarray:
        """Depth of `image_t` ([H, W, 3] uint8 RGB) from the pair; [h, w] float32 at any
        resolution."""

    @abc.abstractmethod
    def flow(self, image_t: np.ndarray, image_t1: np.ndarray) -> np.ndarray:
        """Forward flow `F_{t->t+1}` as [H, W, 2] float32 in pixels of the input frames' size."""

    @abc.abstractmethod
    def pose(self, image_t: np.ndarray, image_t1: np.ndarray) -> np.ndarray:
        """`T_{t->t+1}` as a [4, 4] float64 matrix (`X_{t+1} = R X_t + t`)."""


def _check_frames(image_t: np.ndarray, image_t1: np.ndarray) -> None:
    for name, image in (("image_t", image_t), ("image_t1", image_t1)):
        if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise ValueError(f"{name} is {image.dtype} {image.shape}; expected uint8 RGB [H, W, 3]")
    if image_t.shape != image_t1.shape:
        raise ValueError(
            f"frames differ in size: image_t {image_t.shape}, image_t1 {image_t1.shape}"
        )


def _pose_matrix(pose_vector) -> np.ndarray:
    return (
        geometry.pose_vec_to_mat(tf.reshape(tf.cast(pose_vector, tf.float32), [1, 6]))[0]
        .numpy()
        .astype(np.float64)
    )


class TrivialPredictor(Predictor):
    """The yardsticks of every learning figure as a predictor: a constant depth map (median scaling
    makes it each image's ground-truth median), zero flow and zero motion. Scored in model mode, it
    goes through exactly the pooling over images, drives and pose windows that a model's scores go
    through."""

    num_parameters = 0

    def depth(self, image_t, image_t1):
        _check_frames(image_t, image_t1)
        return np.ones(image_t.shape[:2], np.float32)

    def flow(self, image_t, image_t1):
        _check_frames(image_t, image_t1)
        return np.zeros(image_t.shape[:2] + (2,), np.float32)

    def pose(self, image_t, image_t1):
        _check_frames(image_t, image_t1)
        return np.eye(4)


class KerasPredictor(Predictor):
    """A DFPNet `tf.keras.Model` (docs/INTERFACES.md outputs) run at a fixed input size.

    Args:
        model: the model, input `[B, H, W, 2]` stacked grayscale in [0, 1].
        input_hw: (height, width) the frames are resized to; both multiples of 32.
    """

    def __init__(self, model: tf.keras.Model, input_hw: Tuple[int, int] = DEFAULT_INPUT_HW):
        if input_hw[0] % 32 or input_hw[1] % 32:
            raise ValueError(f"input size {input_hw} is not a multiple of 32 in both dimensions")
        self._model = model
        self._input_hw = tuple(int(v) for v in input_hw)
        self.num_parameters = int(sum(np.prod(v.shape) for v in model.trainable_variables))
        # One trace for the fixed input size; eager Keras calls cost ~50x more per image.
        self._forward = tf.function(lambda stacked: model(stacked, training=False), autograph=False)

    def _run(self, image_t: np.ndarray, image_t1: np.ndarray) -> dict:
        _check_frames(image_t, image_t1)
        pair = tf.stack([tf.convert_to_tensor(image_t), tf.convert_to_tensor(image_t1)])
        pair = tf.image.resize(
            tf.image.convert_image_dtype(pair, tf.float32), self._input_hw, method="bilinear"
        )
        gray = tf.image.rgb_to_grayscale(pair)  # [2, h, w, 1], ITU-R 601 weights
        stacked = tf.concat([gray[0], gray[1]], axis=-1)[None]
        return self._forward(stacked)

    def depth(self, image_t, image_t1):
        return self._run(image_t, image_t1)["depth"][0, ..., 0].numpy()

    def flow(self, image_t, image_t1):
        flow = self._run(image_t, image_t1)["flow"][0].numpy()
        return flow_lib.resize_flow(flow, image_t.shape[0], image_t.shape[1])

    def pose(self, image_t, image_t1):
        return _pose_matrix(self._run(image_t, image_t1)["pose"][0])


class SavedModelPredictor(Predictor):
    """An exported DFPNet SavedModel with the `depth`, `flow`, `pose` signatures of
    docs/INTERFACES.md.

    Args:
        path: the SavedModel directory.
    """

    def __init__(self, path: str):
        self._loaded = tf.saved_model.load(path)
        self._path = path
        # A restored object is not a tf.Module; the signatures' captured variables are what the
        # model uses.
        variables = {
            id(v): v
            for signature in self._loaded.signatures.values()
            for v in signature.trainable_variables
        }
        self.num_parameters = int(sum(np.prod(v.shape) for v in variables.values())) or None

    def _call(self, task: str, image_t: np.ndarray, image_t1: np.ndarray) -> dict:
        _check_frames(image_t, image_t1)
        if task not in self._loaded.signatures:
            raise ValueError(
                f"SavedModel {self._path!r} has no {task!r} signature; it has "
                f"{sorted(self._loaded.signatures)}"
            )
        return self._loaded.signatures[task](
            image_t=tf.constant(image_t[None]), image_t1=tf.constant(image_t1[None])
        )

    def depth(self, image_t, image_t1):
        return self._call("depth", image_t, image_t1)["depth"][0, ..., 0].numpy()

    def flow(self, image_t, image_t1):
        flow = self._call("flow", image_t, image_t1)["flow"][0].numpy()
        return flow_lib.resize_flow(flow, image_t.shape[0], image_t.shape[1])

    def pose(self, image_t, image_t1):
        return _pose_matrix(self._call("pose", image_t, image_t1)["pose"][0])


def model_kind(path: str, need_checkpoint: bool = True) -> str:
    """`"saved_model"` or `"run"` for a model path; `FileNotFoundError` if it is neither.

    A run directory is `config.json` plus `checkpoints/`; with `need_checkpoint=False` (the
    untrained baseline) the config alone is enough.
    """
    if os.path.isfile(os.path.join(path, "saved_model.pb")):
        return "saved_model"
    has_checkpoints = os.path.isdir(os.path.join(path, "checkpoints")) or not need_checkpoint
    if os.path.isfile(os.path.join(path, "config.json")) and has_checkpoints:
        return "run"
    raise FileNotFoundError(
        f"{path!r} is neither a SavedModel directory (saved_model.pb) nor a training run "
        "directory (config.json and checkpoints/)"
    )


def run_input_size(run_dir: str) -> Tuple[int, int]:
    """(height, width) the run was trained at, from `config.json`'s `data` section; 192 x 608 if
    absent."""
    with open(os.path.join(run_dir, "config.json"), encoding="utf-8") as handle:
        config = json.load(handle)
    data = config.get("data") or {}
    return int(data.get("height", DEFAULT_INPUT_HW[0])), int(data.get("width", DEFAULT_INPUT_HW[1]))


def load_predictor(
    path: str,
    input_hw: Optional[Tuple[int, int]] = None,
    untrained: bool = False,
    step: Optional[int] = None,
    averaged: Optional[bool] = None,
) -> Predictor:
    """Loads a SavedModel or the latest checkpoint of a training run, whichever `path` is.

    Args:
        path: SavedModel directory or run directory.
        input_hw: network input size for a run (default: the run's training size); unused for a
            SavedModel.
        untrained: run directory only: the run's model with its initial weights (a baseline), no
            checkpoint.
        step: run directory only: the checkpoint of this training step instead of the newest.
        averaged: run directory only: which of the checkpoint's weights, as in
            `checkpoint.restore_model_weights` (None: the moving average when the run kept one).
    """
    if model_kind(path, need_checkpoint=not untrained) == "saved_model":
        if untrained or step is not None or averaged is not None:
            raise ValueError(
                f"untrained={untrained}, step={step} and averaged={averaged} need a training run "
                f"directory; {path!r} is a SavedModel"
            )
        return SavedModelPredictor(path)
    # Imported here: the training package is only needed (and only has to exist) for run
    # directories.
    from dfpnet_tf.training import checkpoint  # pylint: disable=import-outside-toplevel

    model = checkpoint.load_model_from_run(path, untrained=untrained, step=step, averaged=averaged)
    return KerasPredictor(model, input_hw or run_input_size(path))
