"""The per-step schedules of training (paper section 4.1): learning rate, smoothness and occlusion
mask.

This module owns what changes with the step count: Adam's learning rate, decayed by `lr_decay_rate`
at every epoch boundary, after an optional linear warm-up (`learning_rate_schedule`); lambda_sd, 0
for the first half of the epochs (`smoothness_weight`); and the weight of the occlusion mask in
L_ir, off for the first epochs (`occlusion_weight`). `step_weights` gives all three for one step, as
the loop uses them.
"""

from typing import Dict

import tensorflow as tf

from dfpnet_tf.training import config as config_lib


def learning_rate_schedule(config: config_lib.TrainConfig, steps_per_epoch: int):
    """Adam's learning rate: `learning_rate * lr_decay_rate ** floor(step / steps_per_epoch)`, times
    `min(1, (step + 1) / lr_warmup_steps)` when a warm-up is set."""
    decay = tf.keras.optimizers.schedules.ExponentialDecay(
        config.learning_rate,
        decay_steps=steps_per_epoch,
        decay_rate=config.lr_decay_rate,
        staircase=True,
    )
    return LinearWarmup(decay, config.lr_warmup_steps) if config.lr_warmup_steps else decay


class LinearWarmup(tf.keras.optimizers.schedules.LearningRateSchedule):
    """`schedule(step)` scaled by `min(1, (step + 1) / steps)`: the first update already moves (step
    0 is the first step), and from step `steps - 1` on the schedule is unchanged."""

    def __init__(self, schedule: tf.keras.optimizers.schedules.LearningRateSchedule, steps: int):
        if steps < 1:
            raise ValueError(f"LinearWarmup needs steps >= 1; received {steps}")
        self.schedule = schedule
        self.steps = steps

    def __call__(self, step):
        ramp = tf.minimum((tf.cast(step, tf.float32) + 1.0) / float(self.steps), 1.0)
        return ramp * self.schedule(step)

    def get_config(self):
        return {
            "schedule": tf.keras.optimizers.schedules.serialize(self.schedule),
            "steps": self.steps,
        }


def _switched_on(epoch, num_epochs, value, start_fraction):
    epoch = tf.cast(epoch, tf.float32)
    switch = tf.cast(start_fraction * num_epochs, tf.float32)
    return tf.where(epoch < switch, 0.0, tf.cast(value, tf.float32))


def smoothness_weight(epoch, num_epochs, lambda_sd=1.0, start_fraction=0.5):
    """Paper section 4.1: lambda_sd is 0 for the first half of the epochs, then `lambda_sd`.

    Args:
      epoch: 0-based epoch index (Python number or scalar tensor).
      num_epochs: total number of epochs of the run.
      lambda_sd: weight once switched on.
      start_fraction: fraction of the epochs before the switch (paper: 0.5).

    Returns:
      scalar float32 tensor: 0 while `epoch < start_fraction * num_epochs`, else `lambda_sd`.
    """
    return _switched_on(epoch, num_epochs, lambda_sd, start_fraction)


def occlusion_weight(epoch, num_epochs, start_fraction=0.5):
    """How much the predicted occlusion masks L_ir: 0 for the first `start_fraction` of the epochs,
    then 1.

    An untrained flow is forward-backward inconsistent almost everywhere, so the occlusion target,
    and the head that learns it, first call nearly every pixel occluded; masking L_ir with that mask
    from the start leaves a few arbitrary pixels to drive the flow, which then drifts until its
    warps leave the image (measured: docs/DESIGN.md). The head trains from the first step; the mask
    applies once the flow is meaningful (UFlow delays its occlusion masking the same way).

    Returns:
      scalar float32 tensor, 0 or 1 (`occlusion_weight` of `losses.dfpnet_objective`'s weights).
    """
    return _switched_on(epoch, num_epochs, 1.0, start_fraction)


def step_weights(
    step: int, train_config: config_lib.TrainConfig, steps_per_epoch: int, learning_rate
) -> Dict[str, tf.Tensor]:
    """The scheduled weights of one step.

    Args:
      step: 0-based index of the step about to run (its epoch is `step // steps_per_epoch`).
      train_config: `TrainConfig`; its epochs, `loss.lambda_sd` and start fractions set the
        switches.
      steps_per_epoch: steps per epoch.
      learning_rate: the run's `learning_rate_schedule`, the one its optimizer follows.

    Returns:
      dict of scalar float32 tensors: the loss weights `lambda_sd` and `occlusion_weight` (the keys
      of `losses.LOSS_WEIGHTS`, which the train step takes) and `lr`, the learning rate of this
      step.
    """
    epoch = step // steps_per_epoch
    return {
        "lambda_sd": smoothness_weight(
            epoch,
            train_config.epochs,
            train_config.loss.lambda_sd,
            train_config.smoothness_start_fraction,
        ),
        "occlusion_weight": occlusion_weight(
            epoch, train_config.epochs, train_config.occlusion_start_fraction
        ),
        "lr": learning_rate(step),
    }
