"""`train()`: the custom training loop of DFPNet under a `tf.distribute` strategy (paper section
4.1).

`_build_run` makes everything before the first step: the strategy checks, the seeding, the dataset,
the model and Adam, the checkpoints with automatic resume, the step function and the reporters. Each
step then takes its weights from `schedule.step_weights` (the epoch counter
`step // steps_per_epoch`, the smoothness switch with lambda_sd = 0 for the first half of the
epochs, Adam's learning rate decayed by 0.9 at every epoch boundary after an optional warm-up),
passes the non-finite guard (`_NonFiniteGuard`: a skipped update is logged; `max_nonfinite_steps` in
a row stop the run with `NonFiniteLossError`), is reported (`_Reporter`: metrics.jsonl, TensorBoard,
progress bar, the health measures of `health` and their collapse warnings, and the optional held-out
evaluation of `curves` every `eval_every` steps, a failed evaluation being a warning, never the end
of the run), and is checkpointed every `checkpoint_every` steps and at every epoch end (and when the
time budget runs out or a signal stops the run).

The data arrive as GLOBAL batches from a local `tf.data` iterator (checkpointed with the rest); the
train step gives each replica its slice. Every worker of a multi-worker run reads the same global
batch, which keeps a multi-worker run numerically the same as a single-machine run of the same
global batch.
"""

import dataclasses
import json
import os
import time
from typing import Any, Callable, Dict, Optional, Tuple

import tensorflow as tf
from absl import logging

from dfpnet_tf.model import build_dfpnet
from dfpnet_tf.training import averaging, curves, health, interrupt, reporting, schedule
from dfpnet_tf.training import checkpoint as checkpoint_lib
from dfpnet_tf.training import config as config_lib
from dfpnet_tf.training import step as step_lib
from dfpnet_tf.training import strategy as strategy_lib


class NonFiniteLossError(RuntimeError):
    """Raised when `max_nonfinite_steps` consecutive steps had a non-finite loss or gradient."""


@dataclasses.dataclass
class TrainResult:
    """What `train()` returns.

    Attributes:
      step: the last step done (equal to the planned total unless stopped).
      resumed_from: step restored from a checkpoint at start (0 for a fresh run).
      logs: the scalars of the last step.
      nonfinite_skipped: updates skipped by this process because of a non-finite loss or gradient.
      model: the trained Keras model.
      out_of_time: True when `TrainConfig.max_minutes` ran out before the planned total.
      interrupted_by: "SIGINT" or "SIGTERM" when a signal stopped the run before the planned total
        (after a checkpoint at the step it stopped at), else None.
    """

    step: int
    resumed_from: int
    logs: Dict[str, float]
    nonfinite_skipped: int
    model: tf.keras.Model
    out_of_time: bool = False
    interrupted_by: Optional[str] = None


def _board_name(key: str) -> str:
    """TensorBoard groups the loss terms under `loss/` and the health measures under `health/`."""
    if key in step_lib.TERMS:
        return "loss/" + key
    return "health/" + key if key in health.KEYS else key


def _progress_values(logs: Dict[str, float]) -> Dict[str, float]:
    """The loss and the health measures under their short names, for the progress line."""
    return dict(
        {"loss": logs["loss"]}, **{health.SHORT_NAMES[key]: logs[key] for key in health.KEYS}
    )


def _check_existing_config(run_dir, model_config):
    path = os.path.join(run_dir, config_lib.CONFIG_FILE)
    if not os.path.exists(path):
        return
    saved = config_lib.read_run_config(run_dir).get("model")
    if saved is not None and saved != json.loads(json.dumps(model_config.to_dict())):
        raise ValueError(
            f"{run_dir} holds a run of a different model ({path} model section {saved}); requested "
            f"{model_config.to_dict()}. Use a new run directory."
        )


def _check_weights_finite(model: tf.keras.Model, step: int) -> None:
    """Raises NonFiniteLossError instead of checkpointing weights that hold inf or nan.

    The train step applies only finite gradients, but a finite gradient can still overflow a weight;
    a checkpoint of such weights would poison every resume, so the run stops with the previous one
    kept.
    """
    bad = [v.name for v in model.weights if not bool(tf.reduce_all(tf.math.is_finite(v)))]
    if bad:
        raise NonFiniteLossError(
            f"not checkpointing step {step}: {len(bad)} weights hold inf or nan (e.g. {bad[0]}); the previous "
            "checkpoints are kept. Consider a lower learning rate."
        )


def _warn(progress: Optional[reporting.ProgressBar], text: str):
    """A warning on a line of its own on the progress stream, and in the log."""
    if progress:
        progress.message(text)  # first, so that a log on the same stream starts on a fresh line too
    logging.warning("%s", text)


def _input_size(dataset: tf.data.Dataset, data_config) -> Tuple[int, int]:
    """(height, width) of the training frames: from the batches' shape, else from the data
    config."""
    height, width = dataset.element_spec["image"].shape[1:3]
    if height is None or width is None:
        if data_config is None:
            raise ValueError(
                "the held-out evaluation needs the training frame size: the dataset's image shape is "
                f"{dataset.element_spec['image'].shape} and there is no data_config"
            )
        height, width = data_config.height, data_config.width
    return int(height), int(width)


def _held_out_evaluation(
    learning_curves: curves.LearningCurves, step: int, progress: Optional[reporting.ProgressBar]
) -> float:
    """Evaluates on the held-out set; reports the result or the failure. Returns the seconds it
    took."""
    start = time.monotonic()
    try:
        record = learning_curves.evaluate(step)
    except Exception as error:  # pylint: disable=broad-except  # an evaluation must never stop the training
        _warn(
            progress,
            f"step {step}: the held-out evaluation failed ({type(error).__name__}: {error}); "
            "training goes on",
        )
        return time.monotonic() - start
    baselines = learning_curves.baselines
    text = f"step {step} held-out: " + ", ".join(
        f"{curves.TITLES[m]} {record[m]:.4g} ({curves.BASELINE_NAMES[m]} {baselines[m]:.4g})"
        for m in curves.METRICS
    )
    logging.info("%s", text)
    if progress:
        progress.message(text)
    return time.monotonic() - start


class _NonFiniteGuard:
    """Counts the updates skipped for a non-finite step and stops the run when there are too many.

    Args:
      limit: `TrainConfig.max_nonfinite_steps`, the non-finite steps in a row that stop the run.
      checkpoints: the run's `RunCheckpoints` (the error names its latest checkpoint).
      progress: the progress bar, closed before the error, or None.
    """

    def __init__(
        self,
        limit: int,
        checkpoints: checkpoint_lib.RunCheckpoints,
        progress: Optional[reporting.ProgressBar],
    ):
        self._limit = limit
        self._checkpoints = checkpoints
        self._progress = progress
        self._consecutive = 0
        self.skipped = 0

    def update(self, current: int, logs: Dict[str, float]) -> None:
        """Counts step `current`; raises NonFiniteLossError on the `limit`-th non-finite step in a
        row."""
        if logs["finite"] < 0.5:
            self._consecutive += 1
            self.skipped += 1
            logging.warning(
                "step %d: non-finite input, prediction, loss or gradient (loss=%s, grad_norm=%s); update skipped "
                "(%d in a row)",
                current,
                logs["loss"],
                logs["grad_norm"],
                self._consecutive,
            )
            if self._consecutive >= self._limit:
                if self._progress:
                    self._progress.close()
                raise NonFiniteLossError(
                    f"stopping at step {current}: {self._consecutive} consecutive steps had a non-finite "
                    f"input, prediction, loss or gradient (last loss={logs['loss']}, "
                    f"grad_norm={logs['grad_norm']}), the limit "
                    f"max_nonfinite_steps={self._limit}. Every one of these updates was "
                    f"skipped; the last checkpoint ({self._checkpoints.manager.latest_checkpoint}) has finite "
                    "weights. Check the data for NaN/Inf and consider a lower learning rate."
                )
        else:
            self._consecutive = 0

    def check_run(self, start_step: int, current: int, logs: Dict[str, float]) -> None:
        """Raises NonFiniteLossError when every step of this run (steps start_step+1..current) was
        skipped."""
        if current > start_step and self.skipped == current - start_step:
            raise NonFiniteLossError(
                f"every one of the {self.skipped} steps of this run (steps {start_step + 1}-{current}) had a "
                f"non-finite input, prediction, loss or gradient and was skipped, so the weights never changed; "
                f"last loss={logs['loss']}. Check the data for NaN/Inf and consider a lower learning rate."
            )


class _Reporter:
    """The per-step reports: metrics.jsonl, TensorBoard, log or progress bar, collapse warning,
    pictures.

    It also runs the held-out evaluation every `eval_every` steps. Only the chief writes (the others
    hold None).

    Building it opens the logs, takes the picture sample, and evaluates the untrained model on the
    held-out set when a fresh run has one (the start of the learning curves).

    Args:
      run_dir: the run directory.
      train_config: `TrainConfig` (the reporting intervals and the collapse thresholds).
      chief: whether this process writes.
      model: the model being trained.
      dataset: the training dataset (its first batch gives the picture sample).
      held_out: `curves.HeldOutSet`, or None without held-out evaluation.
      input_hw: (height, width) of the training frames, for the held-out evaluation.
      start_step, total_steps, steps_per_epoch: the run's first step, planned total and epoch
        length.
    """

    def __init__(
        self,
        run_dir,
        train_config,
        chief,
        model,
        dataset,
        held_out,
        input_hw,
        start_step,
        total_steps,
        steps_per_epoch,
    ):
        self._config = train_config
        self._total_steps = total_steps
        self._steps_per_epoch = steps_per_epoch
        self._metrics = reporting.MetricsLog(run_dir, resume_step=start_step) if chief else None
        self._board = reporting.TensorBoardLog(run_dir) if chief else None
        self._picture_fn = None
        if chief and train_config.image_every:
            self._picture_fn = step_lib.make_picture_fn(
                model, train_config.loss, run_eagerly=train_config.run_eagerly
            )
            sample = next(iter(dataset.take(1)))
            self._sample = {key: sample[key][:2] for key in step_lib.BATCH_KEYS}
        self.progress = (
            reporting.ProgressBar(total_steps, start_step)
            if (chief and train_config.progress)
            else None
        )
        self._collapse = health.CollapseDetector(
            train_config.collapse_warmup_steps,
            train_config.collapse_translation,
            train_config.collapse_asymmetry,
            train_config.collapse_patience,
            train_config.collapse_flow_inside,
        )
        self._curves = None
        if held_out is not None:
            self._curves = curves.LearningCurves(
                run_dir, held_out, model, input_hw, resume_step=start_step
            )
            if start_step == 0:
                _held_out_evaluation(
                    self._curves, 0, self.progress
                )  # the untrained model starts the curves
        self._interval_start, self._interval_steps = time.monotonic(), 0

    def report(self, current: int, logs: Dict[str, float], skipped: int) -> None:
        """Reports step `current` (its logs, and the updates skipped so far) where its intervals
        say."""
        config, last = self._config, current == self._total_steps
        self._interval_steps += 1
        if self._metrics is not None and (current % config.log_every == 0 or last):
            self._log(current, logs, skipped)
        if self._curves is not None and (current % config.eval_every == 0 or last):
            # The evaluation's time is not the training's: it stays out of the next steps_per_sec.
            self._interval_start += _held_out_evaluation(self._curves, current, self.progress)
        if self._picture_fn is not None and current % config.image_every == 0:
            self._board.images(current, self._picture_fn(self._sample))
        if self.progress:
            self.progress.update(current, _progress_values(logs))

    def _log(self, current: int, logs: Dict[str, float], skipped: int) -> None:
        """One line of metrics.jsonl and TensorBoard scalars, the log line, and the pose-collapse
        check."""
        now = time.monotonic()
        record = {
            key: logs[key]
            for key in ("loss",)
            + step_lib.SUMMED
            + ("grad_norm", "lr", "lambda_sd", "occlusion_weight")
        }
        record["steps_per_sec"] = self._interval_steps / max(now - self._interval_start, 1e-9)
        self._interval_start, self._interval_steps = now, 0
        self._board.scalars(current, {_board_name(k): v for k, v in record.items()})
        self._board.scalars(current, {"nonfinite_skipped": float(skipped)})
        record.update(
            step=current, epoch=current // self._steps_per_epoch, nonfinite_skipped=skipped
        )
        self._metrics.write(record)
        if not self.progress:
            logging.info(
                "step %d/%d %s",
                current,
                self._total_steps,
                reporting.format_values(_progress_values(logs)),
            )
        warning = self._collapse.update(current, logs)
        if warning:
            _warn(self.progress, f"step {current}: {warning}")

    def close(self) -> None:
        """Ends the progress line and flushes TensorBoard."""
        if self.progress:
            self.progress.close()
        if self._board:
            self._board.flush()


@dataclasses.dataclass
class _Run:
    """What `_build_run` builds for the loop of `train()`."""

    strategy: tf.distribute.Strategy
    model: tf.keras.Model
    step: tf.Variable
    epoch: tf.Variable
    iterator: Any
    checkpoints: checkpoint_lib.RunCheckpoints
    step_fn: Callable[..., Dict[str, tf.Tensor]]
    learning_rate: tf.keras.optimizers.schedules.LearningRateSchedule
    steps_per_epoch: int
    total_steps: int
    start_step: int
    reporter: _Reporter
    guard: _NonFiniteGuard
    deadline: Optional[float]


def _check_strategy(strategy: tf.distribute.Strategy, train_config: config_lib.TrainConfig) -> None:
    """Raises ValueError for the options a strategy cannot run."""
    if train_config.max_minutes and isinstance(strategy, tf.distribute.MultiWorkerMirroredStrategy):
        raise ValueError(
            f"max_minutes={train_config.max_minutes} cannot be used with MultiWorkerMirroredStrategy (TF_CONFIG is "
            "set): workers would stop at different steps and hang each other's all-reduce; bound the run with "
            "max_steps instead"
        )


def _training_data(
    train_config, data_config, dataset, pairs_per_epoch
) -> Tuple[tf.data.Dataset, int]:
    """(dataset of GLOBAL batches, steps per epoch): the given dataset, else one built from
    `data_config`."""
    batch_size = train_config.batch_size
    if dataset is None:
        from data_pipeline import (
            build_dataset,
        )  # data_pipeline's tf.data input; in-memory tests skip it

        if data_config is None:
            raise ValueError("train() needs a data_config or a dataset; received neither")
        dataset, pairs_per_epoch = build_dataset(data_config, batch_size, seed=train_config.seed)
    steps_per_epoch = train_config.steps_per_epoch or (pairs_per_epoch or 0) // batch_size
    if steps_per_epoch < 1:
        raise ValueError(
            f"cannot derive the epoch length: steps_per_epoch={train_config.steps_per_epoch}, "
            f"pairs_per_epoch={pairs_per_epoch}, batch_size={batch_size}"
        )
    return dataset, steps_per_epoch


def _build_model(model_config, train_config, strategy, learning_rate):
    """The model, its built Adam optimizer and the model of averaged weights (None without
    `weight_average`), under the strategy's scope."""
    with strategy.scope():
        model = build_dfpnet(model_config, precision=train_config.precision)
        optimizer = tf.keras.optimizers.Adam(
            learning_rate,
            beta_1=train_config.beta1,
            beta_2=train_config.beta2,
            epsilon=train_config.adam_epsilon,
        )
        optimizer.build(model.trainable_variables)
        averaged = None
        if train_config.weight_average:
            averaged = averaging.build_averaged_model(model, model_config, train_config.precision)
    return model, optimizer, averaged


def _start(strategy, train_config) -> tf.distribute.Strategy:
    """The run's strategy, checked against the config, with determinism and seeds set before
    anything is built."""
    strategy = strategy or strategy_lib.make_strategy(train_config.devices)
    _check_strategy(strategy, train_config)
    if train_config.deterministic:
        tf.config.experimental.enable_op_determinism()
    tf.keras.utils.set_random_seed(train_config.seed)
    # Before anything is built or written (the step builder checks it too, for its other callers).
    step_lib.check_batch_split(
        train_config.batch_size, strategy.num_replicas_in_sync, train_config.micro_batches
    )
    return strategy


def _restored_checkpoints(run_dir, train_config, strategy, state) -> checkpoint_lib.RunCheckpoints:
    """The run's checkpoints, with the latest one restored into `state` (model, optimizer, step,
    epoch, iterator); a run with none starts from `init_from`'s weights when it names a
    checkpoint."""
    model, optimizer, step, epoch, iterator, averaged = state
    checkpoints = checkpoint_lib.RunCheckpoints(
        run_dir,
        model,
        optimizer,
        step,
        epoch,
        iterator,
        keep=train_config.keep_checkpoints,
        chief=strategy_lib.is_chief(strategy),
        task=strategy_lib.task_label(strategy),
        averaged=averaged,
    )
    restored = checkpoints.restore_latest()
    if restored is None and train_config.init_from:
        prefix = checkpoint_lib.restore_model_weights(model, train_config.init_from)
        logging.info("initialised the model from %s", prefix)
        if averaged is not None:
            averaging.copy_weights(model, averaged)
    return checkpoints


def _build_run(
    run_dir, model_config, train_config, data_config, dataset, pairs_per_epoch, strategy
) -> _Run:
    """Everything `train()` needs before its first step; arguments and errors as in `train()`.

    In this order: checks and seeding, the data, the held-out set and the run config, the model and
    optimizer, the checkpoints and their restore, the step function, and the reporters.
    """
    strategy = _start(strategy, train_config)
    chief = strategy_lib.is_chief(strategy)
    dataset, steps_per_epoch = _training_data(train_config, data_config, dataset, pairs_per_epoch)
    total_steps = train_config.max_steps or train_config.epochs * steps_per_epoch

    _check_existing_config(run_dir, model_config)
    held_out = input_hw = None
    if chief and train_config.eval_every:
        # Read before anything is written: a missing or malformed held-out set fails the run at
        # once.
        held_out = curves.HeldOutSet(train_config.eval_data_dir, train_config.eval_max_pairs)
        input_hw = _input_size(dataset, data_config)
    if chief:
        config_lib.write_run_config(run_dir, model_config, train_config, data_config)

    learning_rate = schedule.learning_rate_schedule(train_config, steps_per_epoch)
    model, optimizer, averaged = _build_model(model_config, train_config, strategy, learning_rate)
    step = tf.Variable(0, dtype=tf.int64, trainable=False, name="step")
    epoch = tf.Variable(0, dtype=tf.int64, trainable=False, name="epoch")
    iterator = iter(dataset)
    checkpoints = _restored_checkpoints(
        run_dir, train_config, strategy, (model, optimizer, step, epoch, iterator, averaged)
    )
    start_step = int(step.numpy())

    step_fn = step_lib.make_distributed_step(
        strategy,
        model,
        optimizer,
        train_config.loss,
        train_config.batch_size,
        run_eagerly=train_config.run_eagerly,
        micro_batches=train_config.micro_batches,
        seed=train_config.seed,
        averaged=averaged,
        average_decay=train_config.weight_average,
    )
    reporter = _Reporter(
        run_dir,
        train_config,
        chief,
        model,
        dataset,
        held_out,
        input_hw,
        start_step,
        total_steps,
        steps_per_epoch,
    )
    guard = _NonFiniteGuard(train_config.max_nonfinite_steps, checkpoints, reporter.progress)
    deadline = (
        time.monotonic() + 60.0 * train_config.max_minutes if train_config.max_minutes else None
    )
    return _Run(
        strategy,
        model,
        step,
        epoch,
        iterator,
        checkpoints,
        step_fn,
        learning_rate,
        steps_per_epoch,
        total_steps,
        start_step,
        reporter,
        guard,
        deadline,
    )


def _run_step(run: _Run, train_config: config_lib.TrainConfig, done: int) -> Dict[str, float]:
    """Runs step `done + 1` with its scheduled weights and advances the step and epoch counters.

    Returns:
      the step's logs as floats, with its `lambda_sd`, `occlusion_weight` and `lr`.
    """
    weights = schedule.step_weights(done, train_config, run.steps_per_epoch, run.learning_rate)
    raw = run.step_fn(run.iterator, weights)
    run.step.assign(done + 1)
    run.epoch.assign((done + 1) // run.steps_per_epoch)
    logs = {key: float(value) for key, value in raw.items()}
    logs.update({key: float(value) for key, value in weights.items()})
    return logs


def _checkpoint_if_due(
    run: _Run, train_config: config_lib.TrainConfig, current: int, signal: Optional[str]
) -> Tuple[bool, bool]:
    """Checkpoints after step `current` when one is due, and says whether the run stops there.

    A checkpoint is due every `checkpoint_every` steps, at every epoch end, at the last step, and
    before stopping early.

    Args:
      signal: the name of the signal received so far, or None.

    Returns:
      (out_of_time, interrupted): whether the run stops here because `max_minutes` ran out or on
        `signal`.
    """
    out_of_time = (
        run.deadline is not None and current < run.total_steps and time.monotonic() >= run.deadline
    )
    interrupted = signal is not None and current < run.total_steps
    if (
        current % train_config.checkpoint_every == 0
        or current % run.steps_per_epoch == 0
        or current == run.total_steps
        or out_of_time
        or interrupted
    ):
        _check_weights_finite(run.model, current)
        run.checkpoints.save()
    if out_of_time:
        logging.warning(
            "stopping at step %d of %d: the time budget max_minutes=%g ran out (checkpoint written; "
            "running the same command again resumes from it)",
            current,
            run.total_steps,
            train_config.max_minutes,
        )
    elif interrupted:
        logging.warning(
            "stopping at step %d of %d on %s (checkpoint %s written; running the same "
            "command again resumes from it)",
            current,
            run.total_steps,
            signal,
            run.checkpoints.manager.latest_checkpoint,
        )
    return out_of_time, interrupted


def _step_until_done(run, train_config):
    """Steps `run` to its planned total, or until the time budget runs out or a stop signal comes.

    Returns:
      (step reached, last step's logs, whether the time budget ran out, the stop signal received
      or None).
    """
    current, logs, out_of_time = run.start_step, {}, False
    # Not under MultiWorkerMirroredStrategy: a worker that stopped alone would hang the others
    # (interrupt.py).
    multi_worker = isinstance(run.strategy, tf.distribute.MultiWorkerMirroredStrategy)
    with interrupt.StopRequest(enabled=not multi_worker) as stop_request:
        while current < run.total_steps:
            logs = _run_step(run, train_config, current)
            current += 1
            run.guard.update(current, logs)
            run.reporter.report(current, logs, run.guard.skipped)
            out_of_time, interrupted = _checkpoint_if_due(
                run, train_config, current, stop_request.received
            )
            if out_of_time or interrupted:
                break
    return current, logs, out_of_time, stop_request.received


def train(
    run_dir: str,
    model_config,
    train_config: config_lib.TrainConfig,
    data_config=None,
    dataset: Optional[tf.data.Dataset] = None,
    pairs_per_epoch: Optional[int] = None,
    strategy: Optional[tf.distribute.Strategy] = None,
) -> TrainResult:
    """Trains (or resumes training of) DFPNet in `run_dir`.

    Args:
      run_dir: run directory (INTERFACES.md): config.json, checkpoints/, metrics.jsonl,
        tensorboard/.
      model_config: `DFPNetConfig`.
      train_config: `TrainConfig`.
      data_config: `data_pipeline.DataConfig`; used to build the dataset when `dataset` is None.
      dataset: optional infinite dataset of GLOBAL batches (dicts with `image` [N, H, W, 2] and `K`
        [N, 3, 3], N = `train_config.batch_size`), e.g. in-memory pairs in tests.
      pairs_per_epoch: pairs per epoch of `dataset` (needed with `dataset` unless `steps_per_epoch`
        is set).
      strategy: a strategy to use; None builds one with `strategy.make_strategy`.

    Returns:
      `TrainResult`.

    Raises:
      NonFiniteLossError: `max_nonfinite_steps` consecutive non-finite steps.
      ValueError: inconsistent configuration (batch not divisible by replicas, unknown epoch length,
        a run directory that holds a different model).
    """
    run = _build_run(
        run_dir, model_config, train_config, data_config, dataset, pairs_per_epoch, strategy
    )
    current, logs, out_of_time, received = _step_until_done(run, train_config)
    run.reporter.close()
    run.checkpoints.cleanup()
    run.guard.check_run(run.start_step, current, logs)
    return TrainResult(
        step=current,
        resumed_from=run.start_step,
        logs=logs,
        nonfinite_skipped=run.guard.skipped,
        model=run.model,
        out_of_time=out_of_time,
        interrupted_by=received if current < run.total_steps else None,
    )
