"""Checkpoints of a run: `tf.train.CheckpointManager` over model, optimizer, step, epoch and data
iterator.

- Writing: `tf.train.Checkpoint.write` puts the shards under temporary names and renames them, and
  the manager rewrites the `checkpoint` index file atomically after the shards are complete, so a
  `kill -9` during a save leaves the previous checkpoint as the latest. Weights are checked first: a
  checkpoint with a non-finite model or optimizer variable is never written. A save that fails
  (a full disk) removes what it wrote, `ckpt-N_temp/` included, and raises `OSError`: the previous
  checkpoints and the index stay as they were.
- Resuming: `restore_latest` restores the newest checkpoint that can be read, newest first, logging
  each one it skips and why (any exception while reading it: a truncated shard, a checksum error, a
  missing file); a run directory that has one therefore resumes by itself. `restore_model_weights`
  falls back the same way. A checkpoint whose variables have other shapes than the model is no
  reason to fall back (every checkpoint of the run has those shapes): it raises
  `CheckpointMismatchError`.
- Non-chief workers of a MultiWorkerMirroredStrategy must take part in saving; they write to a
  scratch directory that is removed at the end.
- `load_model_from_run(run_dir)` rebuilds the model from `RUN/config.json` and restores its weights
  only, for evaluation and export.
"""

import collections
import glob
import os
import re
import shutil
from typing import Any, Callable, Dict, List, Optional

import numpy as np
import tensorflow as tf
from absl import logging

from data_pipeline.decode import error_text
from dfpnet_tf.model import DFPNetConfig, build_dfpnet, select_heads
from dfpnet_tf.training import averaging
from dfpnet_tf.training import config as config_lib

CHECKPOINT_DIR = "checkpoints"
_PREFIX_RE = re.compile(r"^ckpt-(\d+)\.index$")


class CheckpointMismatchError(ValueError):
    """The variables of a checkpoint have other shapes than those of the model it is restored
    into."""


def _shape_mismatch(model: tf.keras.Model, prefix: str) -> str:
    """ "" when the checkpoint's model variables have the shapes of `model`'s, else what differs.

    Compared as multisets of shapes, read from the `.index` file alone: enough to tell an edited
    width or depth from a damaged file, which is all the caller needs to decide between falling back
    and stopping.
    """
    try:
        stored = tf.train.list_variables(prefix)
    except Exception:  # pylint: disable=broad-except  # an unreadable index is damage, not a mismatch
        return ""
    saved = collections.Counter(
        tuple(shape)
        for name, shape in stored
        if name.startswith("model/")
        and name.endswith("/.ATTRIBUTES/VARIABLE_VALUE")
        and ".OPTIMIZER_SLOT" not in name
    )
    built = collections.Counter(tuple(v.shape.as_list()) for v in model.variables)
    if saved == built:
        return ""
    return (
        f"the checkpoint holds {sum(saved.values())} model variables and the model {sum(built.values())}; "
        f"shapes only in the checkpoint: {sorted((saved - built).elements())[:3]}, only in the model: "
        f"{sorted((built - saved).elements())[:3]}"
    )


def checkpoint_prefixes(directory: str) -> List[str]:
    """The checkpoints of a directory, newest first: those of its index, else the `ckpt-N` files on
    disk.

    A missing or unreadable index (which TF reports as no checkpoint at all) does not hide
    checkpoint files that are still there.
    """
    state = tf.train.get_checkpoint_state(directory)
    if state is not None and state.all_model_checkpoint_paths:
        # TF has already joined relative entries to `directory`: joining again would double a
        # relative run directory (`make demo`'s demo_out/run/checkpoints).
        return list(reversed(state.all_model_checkpoint_paths))
    numbers = []
    for path in glob.glob(os.path.join(directory, "ckpt-*.index")):
        match = _PREFIX_RE.match(os.path.basename(path))
        if match:
            numbers.append(int(match.group(1)))
    numbers.sort(reverse=True)
    if numbers:
        logging.warning(
            "the index %s lists no checkpoint; trying the checkpoint files found beside it",
            os.path.join(directory, "checkpoint"),
        )
    return [os.path.join(directory, f"ckpt-{n}") for n in numbers]


def _restore_newest(
    prefixes: List[str], restore: Callable[[str], Any], model: tf.keras.Model, directory: str
) -> str:
    """Runs `restore(prefix)` over `prefixes` until one succeeds; returns that prefix.

    Raises:
      CheckpointMismatchError: a checkpoint's model variables have other shapes than `model`'s.
      ValueError: no checkpoint could be read; the message lists each with its reason.
    """
    failures = []
    for prefix in prefixes:
        # Checked before restoring: a restore that fails half-way leaves TF warnings about
        # unrestored values, printed when Python exits, after the error message.
        mismatch = _shape_mismatch(model, prefix)
        if mismatch:
            raise CheckpointMismatchError(f"checkpoint {prefix} does not fit the model: {mismatch}")
        try:
            restore(prefix)
        except Exception as error:  # pylint: disable=broad-except  # any damage means: try an older one
            reason = f"{type(error).__name__}: {error_text(error)}"
            logging.warning(
                "skipping checkpoint %s: it cannot be read (%s); trying an older one",
                prefix,
                reason,
            )
            failures.append(f"{os.path.basename(prefix)} ({reason})")
            continue
        if failures:
            logging.warning("restored %s, the newest checkpoint that can be read", prefix)
        return prefix
    raise ValueError(f"no checkpoint of {directory} can be read: {'; '.join(failures)}")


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
      averaged: the model of averaged weights (`averaging`), saved beside the model; None without.
    """

    def __init__(
        self,
        run_dir,
        model,
        optimizer,
        step,
        epoch,
        iterator,
        keep=3,
        chief=True,
        task="local",
        averaged=None,
    ):
        self._model = model
        self._averaged = averaged
        self._optimizer = optimizer
        self._step = step
        self._chief = chief
        self._keep = keep
        self._last_saved_step = None
        tracked = dict(model=model, optimizer=optimizer, step=step, epoch=epoch, iterator=iterator)
        # Without the average, for a checkpoint written before the run kept one.
        self._without_average = tf.train.Checkpoint(**tracked)
        if averaged is not None:
            tracked[averaging.CHECKPOINT_KEY] = averaged
        self.checkpoint = tf.train.Checkpoint(**tracked)
        # Every task resumes from the chief's checkpoints (a shared file system is assumed across
        # workers).
        self._resume_directory = os.path.join(run_dir, CHECKPOINT_DIR)
        self.directory = (
            self._resume_directory
            if chief
            else os.path.join(run_dir, f".scratch_{task}", CHECKPOINT_DIR)
        )
        self.manager = tf.train.CheckpointManager(self.checkpoint, self.directory, max_to_keep=keep)

    def restore_latest(self) -> Optional[str]:
        """Restores the newest checkpoint of the run that can be read.

        Returns:
          its prefix, or None when the run has no checkpoint.

        Raises:
          CheckpointMismatchError: the checkpoints hold a model of other shapes.
          ValueError: the run has checkpoints and none can be read (each named with its reason).
        """
        prefixes = checkpoint_prefixes(self._resume_directory)
        if not prefixes:
            return None
        path = _restore_newest(prefixes, self._restore, self._model, self._resume_directory)
        logging.info("resumed from %s at step %d", path, int(self._step.numpy()))
        return path

    def _restore(self, prefix):
        if self._averaged is None or averaging.has_average(prefix):
            self.checkpoint.restore(prefix).assert_existing_objects_matched()
            return
        # A run that kept no average until now (weight_average was 0 when the checkpoint was
        # written): the average starts from the restored weights.
        self._without_average.restore(prefix).assert_existing_objects_matched()
        averaging.copy_weights(self._model, self._averaged)
        logging.info("%s holds no averaged weights: the average starts from its weights", prefix)

    def save(self) -> Optional[str]:
        """Writes a checkpoint at the current step unless a weight is non-finite; returns its path
        or None."""
        watched = [self._model, self._optimizer]
        if self._averaged is not None:
            watched.append(self._averaged)
        bad = None
        for tracked in watched:
            bad = bad or _all_finite(tracked.variables)
        if bad is not None:
            logging.error(
                "not writing a checkpoint at step %d: variable %s is not finite",
                int(self._step.numpy()),
                bad,
            )
            return None
        step = int(self._step.numpy())
        if step == self._last_saved_step:
            return self.manager.latest_checkpoint
        before = set(os.listdir(self.directory)) if os.path.isdir(self.directory) else set()
        try:
            path = self.manager.save(checkpoint_number=step)
        except Exception as error:  # pylint: disable=broad-except  # whatever failed, undo the partial save
            path = self._undo_failed_save(step, before, error)
        self._last_saved_step = step
        return path

    def _undo_failed_save(self, step: int, before, error: Exception) -> str:
        """Cleans up after `manager.save` raised; returns the prefix if the index records it after
        all.

        The manager updates its in-memory list before it writes the index, so it is rebuilt from the
        index on disk, which is what a resume will read.

        Raises:
          OSError: the checkpoint was not written (always, unless the index lists it).
        """
        prefix = os.path.join(self.directory, f"ckpt-{step}")
        self.manager = tf.train.CheckpointManager(
            self.checkpoint, self.directory, max_to_keep=self._keep
        )
        if prefix in self.manager.checkpoints:
            # Only the second rewrite of the index, after old checkpoints were swept, failed.
            logging.warning(
                "checkpoint %s was written and indexed, but saving it ended with %s: %s",
                prefix,
                type(error).__name__,
                error_text(error),
            )
            return prefix
        added = set(os.listdir(self.directory)) - before if os.path.isdir(self.directory) else set()
        for name in added:
            target = os.path.join(self.directory, name)
            if os.path.isdir(target):
                shutil.rmtree(target, ignore_errors=True)
            else:
                os.remove(target)
        shutil.rmtree(prefix + "_temp", ignore_errors=True)
        raise OSError(
            f"cannot write checkpoint {prefix} ({type(error).__name__}: {error_text(error)}); the previous "
            f"checkpoints and the index are as they were (latest: {self.manager.latest_checkpoint})"
        ) from error

    def cleanup(self):
        """Removes the scratch directory of a non-chief worker."""
        if not self._chief:
            shutil.rmtree(os.path.dirname(self.directory), ignore_errors=True)


def latest_checkpoint(run_dir: str) -> Optional[str]:
    """Prefix of the newest checkpoint of a run directory, or None."""
    return tf.train.latest_checkpoint(os.path.join(run_dir, CHECKPOINT_DIR))


def restore_model_weights(model: tf.keras.Model, path: str, averaged: Optional[bool] = None) -> str:
    """Restores only the model of a training checkpoint (no optimizer, step or iterator).

    Args:
      model: a model built with the same `DFPNetConfig` as the run.
      path: a checkpoint prefix, or a run directory: its newest checkpoint that can be read, falling
        back over damaged ones as `RunCheckpoints.restore_latest` does.
      averaged: None reads the averaged weights (`TrainConfig.weight_average`) when the checkpoint
        holds them, else the last step's; True requires the averaged ones (ValueError without them);
        False reads the last step's.

    Returns:
      the checkpoint prefix that was read.

    Raises:
      FileNotFoundError: no checkpoint at `path`.
      CheckpointMismatchError: the checkpoint's variables have other shapes than `model`'s.
      ValueError: no checkpoint can be read (each named with its reason).
    """
    if os.path.isdir(path):
        directory = os.path.join(path, CHECKPOINT_DIR)
        prefixes = checkpoint_prefixes(directory)
    else:
        directory = os.path.dirname(path)
        prefixes = [path] if tf.io.gfile.exists(path + ".index") else []
    if not prefixes:
        raise FileNotFoundError(
            f"no checkpoint at {path}: expected a run directory with {CHECKPOINT_DIR}/ or a checkpoint prefix"
        )

    return _restore_newest(
        prefixes, lambda prefix: averaging.restore_into(model, prefix, averaged), model, directory
    )


def read_run_config(run_dir: str) -> Dict[str, Any]:
    """`RUN/config.json` as a dict with a "model" section, every defect named with the file.

    Raises:
      FileNotFoundError: no config.json.
      ValueError: config.json is not JSON, or has no "model" section.
    """
    path = os.path.join(run_dir, config_lib.CONFIG_FILE)
    values = config_lib.read_run_config(run_dir)
    if not isinstance(values, dict) or not isinstance(values.get("model"), dict):
        found = sorted(values) if isinstance(values, dict) else type(values).__name__
        raise ValueError(
            f"{path} has no 'model' section (found {found}); expected the configuration "
            "dfpnet-train writes"
        )
    return values


def run_model_config(run_dir: str) -> DFPNetConfig:
    """The `DFPNetConfig` of a run directory.

    Raises:
      FileNotFoundError: no config.json.
      ValueError: config.json is not JSON, or its "model" section is not a valid `DFPNetConfig`
        (named).
    """
    return _model_config(read_run_config(run_dir), run_dir)


def _model_config(values: Dict[str, Any], run_dir: str) -> DFPNetConfig:
    try:
        return DFPNetConfig.from_dict(values["model"])
    except (TypeError, ValueError) as error:
        path = os.path.join(run_dir, config_lib.CONFIG_FILE)
        raise ValueError(
            f"{path}: its 'model' section is not a valid DFPNetConfig ({error})"
        ) from error


def checkpoint_at_step(run_dir: str, step: int) -> str:
    """Prefix of the checkpoint a run wrote at training step `step` (`RUN/checkpoints/ckpt-STEP`).

    Raises:
      FileNotFoundError: the run kept no checkpoint of that step (the steps it kept are named;
        `TrainConfig.keep_checkpoints` sets how many it keeps).
    """
    directory = os.path.join(run_dir, CHECKPOINT_DIR)
    prefix = os.path.join(directory, f"ckpt-{step}")
    if tf.io.gfile.exists(prefix + ".index"):
        return prefix
    # The checkpoint manager numbers each checkpoint by its step (`RunCheckpoints.save`).
    kept = sorted(int(prefix.rsplit("-", 1)[1]) for prefix in checkpoint_prefixes(directory))
    raise FileNotFoundError(
        f"{run_dir} has no checkpoint of step {step}: expected {prefix}.index; the run kept the "
        f"steps {kept or 'none'}"
    )


def load_model_from_run(
    run_dir: str,
    heads=None,
    untrained: bool = False,
    step: Optional[int] = None,
    averaged: Optional[bool] = None,
) -> tf.keras.Model:
    """Rebuilds the model of a run from `RUN/config.json` and restores its latest weights.

    Args:
      run_dir: a dfpnet-train run directory.
      heads: optional subset of heads for `build_dfpnet`; None builds all of them.
      untrained: skip the restore and keep the initial weights that the run's seed gives (the
        "untrained model" baseline of an evaluation); the run still needs its config.json.
      step: restore the checkpoint written at this training step instead of the newest one.
      averaged: which weights of the checkpoint, as in `restore_model_weights` (None: the averaged
        ones when the run kept them).

    Returns:
      the Keras model with trained (or, with `untrained`, initial) weights.

    Raises:
      FileNotFoundError: no config.json, or no checkpoint in `run_dir` (unless `untrained`), or
        none of `step`.
      ValueError: config.json is not valid, describes a model that does not fit the checkpoints
        (naming config.json and the shapes), or no checkpoint can be read.
    """
    if untrained and step is not None:
        raise ValueError(
            f"untrained=True keeps the initial weights; step={step} names a checkpoint to restore"
        )
    values = read_run_config(run_dir)
    model_config = _model_config(values, run_dir)
    # Looked up before the model is built, so that a missing step fails at once.
    source = run_dir if step is None else checkpoint_at_step(run_dir, step)
    if untrained:
        # The seed the training loop sets before it builds the model.
        tf.keras.utils.set_random_seed(int((values.get("train") or {}).get("seed", 0)))
    model = build_dfpnet(model_config)
    if not untrained:
        try:
            restore_model_weights(model, source, averaged)
        except CheckpointMismatchError as error:
            path = os.path.join(run_dir, config_lib.CONFIG_FILE)
            raise CheckpointMismatchError(
                f"{path} describes another model than the run's checkpoints hold (was its "
                f"'model' section edited after training?): {error}"
            ) from error
    if heads is not None:
        model = select_heads(model, heads)
    return model
