"""`train()`: the custom training loop of DFPNet under a `tf.distribute` strategy (paper section 4.1).

The loop owns the schedule around the train step: the epoch counter (`step // steps_per_epoch`), the
smoothness switch (lambda_sd = 0 for the first half of the epochs), Adam's learning rate decayed by 0.9 at
every epoch boundary, checkpoints every `checkpoint_every` steps and at every epoch end, automatic resume,
the non-finite guard (a skipped update is logged; `max_nonfinite_steps` in a row stop the run with
`NonFiniteLossError`), the reports (metrics.jsonl, TensorBoard, progress bar) with the health measures of
`health` and their pose-collapse warning, and the optional held-out evaluation of `curves` (every
`eval_every` steps; a failed evaluation is a warning, never the end of the run).

The data arrive as GLOBAL batches from a local `tf.data` iterator (checkpointed with the rest); the
train step gives each replica its slice. Every worker of a multi-worker run reads the same global batch,
which keeps a multi-worker run numerically the same as a single-machine run of the same global batch.
"""
import dataclasses
import json
import os
import time
from typing import Dict, Optional, Tuple

import tensorflow as tf
from absl import logging

from dfpnet_tf import losses
from dfpnet_tf.model import build_dfpnet
from dfpnet_tf.training import checkpoint as checkpoint_lib
from dfpnet_tf.training import config as config_lib
from dfpnet_tf.training import curves, health, interrupt, reporting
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
      interrupted_by: "SIGINT" or "SIGTERM" when a signal stopped the run before the planned total (after a
        checkpoint at the step it stopped at), else None.
    """

    step: int
    resumed_from: int
    logs: Dict[str, float]
    nonfinite_skipped: int
    model: tf.keras.Model
    out_of_time: bool = False
    interrupted_by: Optional[str] = None


def learning_rate_schedule(config: config_lib.TrainConfig, steps_per_epoch: int):
    """Adam's learning rate: `learning_rate * lr_decay_rate ** floor(step / steps_per_epoch)`."""
    return tf.keras.optimizers.schedules.ExponentialDecay(
        config.learning_rate, decay_steps=steps_per_epoch, decay_rate=config.lr_decay_rate, staircase=True
    )


def _board_name(key: str) -> str:
    """TensorBoard groups the loss terms under `loss/` and the health measures under `health/`."""
    if key in step_lib.TERMS:
        return "loss/" + key
    return "health/" + key if key in health.KEYS else key


def _progress_values(logs: Dict[str, float]) -> Dict[str, float]:
    """The loss and the health measures under their short names, for the progress line."""
    return dict({"loss": logs["loss"]}, **{health.SHORT_NAMES[key]: logs[key] for key in health.KEYS})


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

    The train step applies only finite gradients, but a finite gradient can still overflow a weight; a
    checkpoint of such weights would poison every resume, so the run stops with the previous one kept.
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
    """(height, width) of the training frames: from the batches' shape, else from the data config."""
    height, width = dataset.element_spec["image"].shape[1:3]
    if height is None or width is None:
        if data_config is None:
            raise ValueError("the held-out evaluation needs the training frame size: the dataset's image shape is "
                             f"{dataset.element_spec['image'].shape} and there is no data_config")
        height, width = data_config.height, data_config.width
    return int(height), int(width)


def _held_out_evaluation(learning_curves: curves.LearningCurves, step: int,
                         progress: Optional[reporting.ProgressBar]) -> float:
    """Evaluates on the held-out set; reports the result or the failure. Returns the seconds it took."""
    start = time.monotonic()
    try:
        record = learning_curves.evaluate(step)
    except Exception as error:  # pylint: disable=broad-except  # an evaluation must never stop the training
        _warn(progress, f"step {step}: the held-out evaluation failed ({type(error).__name__}: {error}); "
                        "training goes on")
        return time.monotonic() - start
    baselines = learning_curves.baselines
    text = f"step {step} held-out: " + ", ".join(
        f"{curves.TITLES[m]} {record[m]:.4g} ({curves.BASELINE_NAMES[m]} {baselines[m]:.4g})" for m in curves.METRICS
    )
    logging.info("%s", text)
    if progress:
        progress.message(text)
    return time.monotonic() - start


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
      run_dir: run directory (INTERFACES.md): config.json, checkpoints/, metrics.jsonl, tensorboard/.
      model_config: `DFPNetConfig`.
      train_config: `TrainConfig`.
      data_config: `data_pipeline.DataConfig`; used to build the dataset when `dataset` is None.
      dataset: optional infinite dataset of GLOBAL batches (dicts with `image` [N, H, W, 2] and `K`
        [N, 3, 3], N = `train_config.batch_size`), e.g. in-memory pairs in tests.
      pairs_per_epoch: pairs per epoch of `dataset` (needed with `dataset` unless `steps_per_epoch` is set).
      strategy: a strategy to use; None builds one with `strategy.make_strategy`.

    Returns:
      `TrainResult`.

    Raises:
      NonFiniteLossError: `max_nonfinite_steps` consecutive non-finite steps.
      ValueError: inconsistent configuration (batch not divisible by replicas, unknown epoch length, a run
        directory that holds a different model).
    """
    strategy = strategy or strategy_lib.make_strategy(train_config.devices)
    if train_config.max_minutes and isinstance(strategy, tf.distribute.MultiWorkerMirroredStrategy):
        raise ValueError(
            f"max_minutes={train_config.max_minutes} cannot be used with MultiWorkerMirroredStrategy (TF_CONFIG is "
            "set): workers would stop at different steps and hang each other's all-reduce; bound the run with "
            "max_steps instead"
        )
    if train_config.deterministic:
        tf.config.experimental.enable_op_determinism()
    tf.keras.utils.set_random_seed(train_config.seed)
    chief = strategy_lib.is_chief(strategy)
    batch_size = train_config.batch_size
    # Before anything is built or written (the step builder checks it too, for its other callers).
    step_lib.check_batch_split(batch_size, strategy.num_replicas_in_sync, train_config.micro_batches)

    if dataset is None:
        from data_pipeline import build_dataset  # data_pipeline's tf.data input; in-memory tests skip it

        if data_config is None:
            raise ValueError("train() needs a data_config or a dataset; received neither")
        dataset, pairs_per_epoch = build_dataset(data_config, batch_size, seed=train_config.seed)
    steps_per_epoch = train_config.steps_per_epoch or (pairs_per_epoch or 0) // batch_size
    if steps_per_epoch < 1:
        raise ValueError(
            f"cannot derive the epoch length: steps_per_epoch={train_config.steps_per_epoch}, "
            f"pairs_per_epoch={pairs_per_epoch}, batch_size={batch_size}"
        )
    total_steps = train_config.max_steps or train_config.epochs * steps_per_epoch

    _check_existing_config(run_dir, model_config)
    held_out = None
    if chief and train_config.eval_every:
        # Read before anything is written: a missing or malformed held-out set fails the run at once.
        held_out = curves.HeldOutSet(train_config.eval_data_dir, train_config.eval_max_pairs)
        input_hw = _input_size(dataset, data_config)
    if chief:
        config_lib.write_run_config(run_dir, model_config, train_config, data_config)

    with strategy.scope():
        model = build_dfpnet(model_config, precision=train_config.precision)
        optimizer = tf.keras.optimizers.Adam(
            learning_rate_schedule(train_config, steps_per_epoch),
            beta_1=train_config.beta1,
            beta_2=train_config.beta2,
            epsilon=train_config.adam_epsilon,
        )
        optimizer.build(model.trainable_variables)
    step = tf.Variable(0, dtype=tf.int64, trainable=False, name="step")
    epoch = tf.Variable(0, dtype=tf.int64, trainable=False, name="epoch")
    iterator = iter(dataset)

    checkpoints = checkpoint_lib.RunCheckpoints(
        run_dir, model, optimizer, step, epoch, iterator, keep=train_config.keep_checkpoints, chief=chief,
        task=strategy_lib.task_label(strategy),
    )
    restored = checkpoints.restore_latest()
    if restored is None and train_config.init_from:
        prefix = checkpoint_lib.restore_model_weights(model, train_config.init_from)
        logging.info("initialised the model from %s", prefix)
    start_step = int(step.numpy())

    metrics = reporting.MetricsLog(run_dir, resume_step=start_step) if chief else None
    board = reporting.TensorBoardLog(run_dir) if chief else None
    step_fn = step_lib.make_distributed_step(
        strategy, model, optimizer, train_config.loss, batch_size, run_eagerly=train_config.run_eagerly,
        micro_batches=train_config.micro_batches,
    )
    picture_fn = None
    if chief and train_config.image_every:
        picture_fn = step_lib.make_picture_fn(model, train_config.loss, run_eagerly=train_config.run_eagerly)
        sample = next(iter(dataset.take(1)))
        sample = {key: sample[key][:2] for key in step_lib.BATCH_KEYS}
    schedule = learning_rate_schedule(train_config, steps_per_epoch)
    progress = reporting.ProgressBar(total_steps, start_step) if (chief and train_config.progress) else None
    collapse = health.CollapseDetector(train_config.collapse_warmup_steps, train_config.collapse_translation,
                                       train_config.collapse_asymmetry, train_config.collapse_patience)
    learning_curves = None
    if held_out is not None:
        learning_curves = curves.LearningCurves(run_dir, held_out, model, input_hw, resume_step=start_step)
        if start_step == 0:
            _held_out_evaluation(learning_curves, 0, progress)  # the untrained model starts the curves

    deadline = time.monotonic() + 60.0 * train_config.max_minutes if train_config.max_minutes else None
    out_of_time = False

    logs: Dict[str, float] = {}
    consecutive_nonfinite = 0
    skipped = 0
    interval_start, interval_steps = time.monotonic(), 0
    current = start_step
    # Not under MultiWorkerMirroredStrategy: a worker that stopped alone would hang the others (interrupt.py).
    multi_worker = isinstance(strategy, tf.distribute.MultiWorkerMirroredStrategy)
    with interrupt.StopRequest(enabled=not multi_worker) as stop_request:
        while current < total_steps:
            epoch_index = current // steps_per_epoch
            lambda_sd = losses.smoothness_weight(
                epoch_index, train_config.epochs, train_config.loss.lambda_sd, train_config.smoothness_start_fraction
            )
            occlusion_mask = losses.occlusion_mask_weight(
                epoch_index, train_config.epochs, train_config.occlusion_start_fraction
            )
            raw = step_fn(iterator, lambda_sd, occlusion_mask)
            current += 1
            step.assign(current)
            epoch.assign(current // steps_per_epoch)
            interval_steps += 1
            logs = {key: float(value) for key, value in raw.items()}
            logs["lambda_sd"] = float(lambda_sd)
            logs["occlusion_mask"] = float(occlusion_mask)
            logs["lr"] = float(schedule(current - 1))

            if logs["finite"] < 0.5:
                consecutive_nonfinite += 1
                skipped += 1
                logging.warning(
                    "step %d: non-finite input, prediction, loss or gradient (loss=%s, grad_norm=%s); update skipped "
                    "(%d in a row)",
                    current, logs["loss"], logs["grad_norm"], consecutive_nonfinite,
                )
                if consecutive_nonfinite >= train_config.max_nonfinite_steps:
                    if progress:
                        progress.close()
                    raise NonFiniteLossError(
                        f"stopping at step {current}: {consecutive_nonfinite} consecutive steps had a non-finite "
                        f"input, prediction, loss or gradient (last loss={logs['loss']}, "
                        f"grad_norm={logs['grad_norm']}), the limit "
                        f"max_nonfinite_steps={train_config.max_nonfinite_steps}. Every one of these updates was "
                        f"skipped; the last checkpoint ({checkpoints.manager.latest_checkpoint}) has finite weights. "
                        "Check the data for NaN/Inf and consider a lower learning rate."
                    )
            else:
                consecutive_nonfinite = 0

            if chief and (current % train_config.log_every == 0 or current == total_steps):
                now = time.monotonic()
                record = {key: logs[key] for key in ("loss",) + step_lib.SUMMED
                          + ("grad_norm", "lr", "lambda_sd", "occlusion_mask")}
                record["steps_per_sec"] = interval_steps / max(now - interval_start, 1e-9)
                interval_start, interval_steps = now, 0
                board.scalars(current, {_board_name(k): v for k, v in record.items()})
                board.scalars(current, {"nonfinite_skipped": float(skipped)})
                record.update(step=current, epoch=current // steps_per_epoch, nonfinite_skipped=skipped)
                metrics.write(record)
                if not progress:
                    logging.info("step %d/%d %s", current, total_steps, reporting.format_values(_progress_values(logs)))
                warning = collapse.update(current, logs)
                if warning:
                    _warn(progress, f"step {current}: {warning}")
            if learning_curves is not None and (current % train_config.eval_every == 0 or current == total_steps):
                # The evaluation's time is not the training's: it stays out of the next steps_per_sec.
                interval_start += _held_out_evaluation(learning_curves, current, progress)
            if picture_fn is not None and current % train_config.image_every == 0:
                board.images(current, picture_fn(sample))
            if progress:
                progress.update(current, _progress_values(logs))

            out_of_time = deadline is not None and current < total_steps and time.monotonic() >= deadline
            interrupted = stop_request.received is not None and current < total_steps
            if (current % train_config.checkpoint_every == 0 or current % steps_per_epoch == 0 or current == total_steps
                    or out_of_time or interrupted):
                _check_weights_finite(model, current)
                checkpoints.save()
            if out_of_time:
                logging.warning(
                    "stopping at step %d of %d: the time budget max_minutes=%g ran out (checkpoint written; "
                    "running the same command again resumes from it)", current, total_steps, train_config.max_minutes,
                )
                break
            if interrupted:
                logging.warning("stopping at step %d of %d on %s (checkpoint %s written; running the same "
                                "command again resumes from it)", current, total_steps, stop_request.received,
                                checkpoints.manager.latest_checkpoint)
                break

    if progress:
        progress.close()
    if board:
        board.flush()
    checkpoints.cleanup()
    if current > start_step and skipped == current - start_step:
        raise NonFiniteLossError(
            f"every one of the {skipped} steps of this run (steps {start_step + 1}-{current}) had a non-finite input, "
            f"prediction, loss or gradient and was skipped, so the weights never changed; last loss={logs['loss']}. "
            "Check the data for NaN/Inf and consider a lower learning rate."
        )
    return TrainResult(step=current, resumed_from=start_step, logs=logs, nonfinite_skipped=skipped, model=model,
                       out_of_time=out_of_time, interrupted_by=stop_request.received if current < total_steps else None)
