"""Checkpoints of a run: `tf.train.CheckpointManager` over model, optimizer, step, epoch and data iterator.

- Writing: `tf.train.Checkpoint.write` puts the shards under temporary names and renames them, and the
  manager rewrites the `checkpoint` index file atomically after the shards are complete, so a `kill -9`
  during a save leaves the previous checkpoint as the latest. Weights are checked first: a checkpoint
  with a non-finite model or optimizer variable is never written.
- Resuming: `restore_latest` restores the newest readable checkpoint (falling back to older ones if the
  newest is unreadable); a run directory that has one therefore resumes by itself.
- Non-chief workers of a MultiWorkerMirroredStrategy must take part in saving; they write to a scratch
  directory that is removed at the end.
- `load_model_from_run(run_dir)` rebuilds the model from `RUN/config.json` and restores its weights only,
  for evaluation and export.
"""
import os
import shutil
from typing import Optional

import numpy as np
import tensorflow as tf
from absl import logging

from dfpnet_tf.model import DFPNetConfig, build_dfpnet, select_heads
from dfpnet_tf.training import config as config_lib

CHECKPOINT_DIR = "checkpoints"


def _all_finite(variables) -> Optional[str]:
    """None if every variable is finite, else the name of the first one that is not."""
    for variable in variables:
        value = variable.numpy()
        if np.issubdtype(value.dtype, np.floating) and not np.all(np.isfinite(value)):
            return variable.name
    return None


class RunCheckpoints:
    """Saves and restores the training state of one run directory.

    Args:
      run_dir: the run directory; checkpoints go to `run_dir/checkpoints` (chief) or to a scratch
        directory (other workers).
      model, optimizer: the Keras model and (built) optimizer.
      step, epoch: int64 `tf.Variable` counters.
      iterator: the local `tf.data` iterator whose position is saved.
      keep: checkpoints to keep.
      chief: whether this task writes the real run directory.
      task: name of this task (scratch directory suffix for non-chief workers).
    """

    def __init__(self, run_dir, model, optimizer, step, epoch, iterator, keep=3, chief=True, task="local"):
        self._model = model
        self._optimizer = optimizer
        self._step = step
        self._chief = chief
        self._last_saved_step = None
        self.checkpoint = tf.train.Checkpoint(
            model=model, optimizer=optimizer, step=step, epoch=epoch, iterator=iterator
        )
        run_checkpoints = os.path.join(run_dir, CHECKPOINT_DIR)
        self.directory = run_checkpoints if chief else os.path.join(run_dir, f".scratch_{task}", CHECKPOINT_DIR)
        self.manager = tf.train.CheckpointManager(self.checkpoint, self.directory, max_to_keep=keep)
        # Every task resumes from the chief's checkpoints (a shared file system is assumed across workers).
        self._resume_manager = (
            self.manager if chief else tf.train.CheckpointManager(self.checkpoint, run_checkpoints, max_to_keep=keep)
        )

    def restore_latest(self) -> Optional[str]:
        """Restores the newest readable checkpoint of the run; returns its path, or None if there is none."""
        candidates = list(reversed(self._resume_manager.checkpoints))
        for path in candidates:
            try:
                self.checkpoint.restore(path).assert_existing_objects_matched()
            except (tf.errors.OpError, ValueError, AssertionError) as error:
                logging.warning("checkpoint %s is unreadable (%s); trying an older one", path, error)
                continue
            logging.info("resumed from %s at step %d", path, int(self._step.numpy()))
            return path
        if candidates:
            raise RuntimeError(f"no checkpoint of {self.directory} could be restored (tried {candidates})")
        return None

    def save(self) -> Optional[str]:
        """Writes a checkpoint at the current step unless a weight is non-finite; returns its path or None."""
        bad = _all_finite(self._model.variables) or _all_finite(self._optimizer.variables)
        if bad is not None:
            logging.error("not writing a checkpoint at step %d: variable %s is not finite", int(self._step.numpy()), bad)
            return None
        step = int(self._step.numpy())
        if step == self._last_saved_step:
            return self.manager.latest_checkpoint
        path = self.manager.save(checkpoint_number=step)
        self._last_saved_step = step
        return path

    def cleanup(self):
        """Removes the scratch directory of a non-chief worker."""
        if not self._chief:
            shutil.rmtree(os.path.dirname(self.directory), ignore_errors=True)


def latest_checkpoint(run_dir: str) -> Optional[str]:
    """Prefix of the newest checkpoint of a run directory, or None."""
    return tf.train.latest_checkpoint(os.path.join(run_dir, CHECKPOINT_DIR))


def restore_model_weights(model: tf.keras.Model, path: str) -> str:
    """Restores only the model of a training checkpoint (no optimizer, step or iterator).

    Args:
      model: a model built with the same `DFPNetConfig` as the run.
      path: a checkpoint prefix, or a run directory (its latest checkpoint).

    Returns:
      the checkpoint prefix that was read.

    Raises:
      FileNotFoundError: no checkpoint at `path`.
    """
    prefix = latest_checkpoint(path) if os.path.isdir(path) else path
    if prefix is None or not tf.io.gfile.exists(prefix + ".index"):
        raise FileNotFoundError(
            f"no checkpoint at {path}: expected a run directory with {CHECKPOINT_DIR}/ or a checkpoint prefix"
        )
    tf.train.Checkpoint(model=model).restore(prefix).expect_partial().assert_existing_objects_matched()
    return prefix


def load_model_from_run(run_dir: str, heads=None, untrained: bool = False) -> tf.keras.Model:
    """Rebuilds the model of a run from `RUN/config.json` and restores its latest weights.

    Args:
      run_dir: a dfpnet-train run directory.
      heads: optional subset of heads for `build_dfpnet`; None builds all of them.
      untrained: skip the restore and keep the initial weights that the run's seed gives (the "untrained
        model" baseline of an evaluation); the run still needs its config.json.

    Returns:
      the Keras model with trained (or, with `untrained`, initial) weights.

    Raises:
      FileNotFoundError: no config.json, or no checkpoint in `run_dir` (unless `untrained`).
    """
    values = config_lib.read_run_config(run_dir)
    if untrained:
        # The seed the training loop sets before it builds the model.
        tf.keras.utils.set_random_seed(int(values.get("train", {}).get("seed", 0)))
    model = build_dfpnet(DFPNetConfig.from_dict(values["model"]))
    if not untrained:
        restore_model_weights(model, run_dir)
    if heads is not None:
        model = select_heads(model, heads)
    return model
