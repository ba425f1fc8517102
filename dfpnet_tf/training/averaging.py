"""An exponential moving average of the weights (`TrainConfig.weight_average`), which the run's
checkpoints carry and which evaluation and export read in place of the last step's weights.

The paper evaluates the weights of the last step. At the end of a short CPU schedule Adam still moves
every weight by about its learning rate per step, so the last step's weights are one noisy sample
around where training has settled; the average over the last hundred or so steps is a steadier one.
The average is a second model of the same configuration (`averaged_model` in the checkpoint), so that
it restores by the checkpoint's object graph into any model built from the run's config, without a
mapping of variables by position or name.

The decay follows `tf.train.ExponentialMovingAverage`'s `num_updates` form,
`min(decay, (1 + t) / (10 + t))` after update t, so that the initial weights are forgotten within
the first steps instead of weighing `decay^t`.
"""

from typing import Optional

import tensorflow as tf

from dfpnet_tf.model import build_dfpnet

# The name of the averaged weights in a training checkpoint.
CHECKPOINT_KEY = "averaged_model"


def build_averaged_model(model: tf.keras.Model, model_config, precision: str) -> tf.keras.Model:
    """A model of the same configuration whose weights start as `model`'s (call under the strategy's
    scope, as `model` was built)."""
    averaged = build_dfpnet(model_config, precision=precision)
    copy_weights(model, averaged)
    return averaged


def copy_weights(source: tf.keras.Model, target: tf.keras.Model) -> None:
    """Assigns every weight of `source` to the same weight of `target` (models of one config)."""
    if len(source.weights) != len(target.weights):
        raise ValueError(
            f"cannot copy the weights of a model with {len(source.weights)} variables into one with "
            f"{len(target.weights)}; expected two models of the same configuration"
        )
    for from_variable, to_variable in zip(source.weights, target.weights):
        to_variable.assign(from_variable)


def decay_at(decay: float, updates: tf.Tensor) -> tf.Tensor:
    """The decay of update number `updates` (1 for the first): `min(decay, (1 + t) / (10 + t))`."""
    t = tf.cast(updates, tf.float32)
    return tf.minimum(tf.constant(decay, tf.float32), (1.0 + t) / (10.0 + t))


def update_average(
    distribution: tf.distribute.Strategy,
    averaged: tf.keras.Model,
    model: tf.keras.Model,
    decay: float,
    updates: tf.Tensor,
) -> None:
    """`average <- d average + (1 - d) weight` for every trainable weight, on every replica's copy
    (cross-replica context, after the optimizer's update); non-trainable weights are copied."""
    d = decay_at(decay, updates)

    def blend(average, weight):
        return average.assign(d * average + (1.0 - d) * weight, read_value=False)

    def assign(average, weight):
        return average.assign(weight, read_value=False)

    pairs = (
        (averaged.trainable_weights, model.trainable_weights, blend),
        (averaged.non_trainable_weights, model.non_trainable_weights, assign),
    )
    for averages, weights, fn in pairs:
        for average, weight in zip(averages, weights):
            distribution.extended.update(average, fn, args=(weight,), group=False)


def has_average(prefix: str) -> bool:
    """Whether the checkpoint at `prefix` holds averaged weights."""
    return any(name.startswith(CHECKPOINT_KEY + "/") for name, _ in tf.train.list_variables(prefix))


def restore_into(model: tf.keras.Model, prefix: str, averaged: Optional[bool] = None) -> bool:
    """Restores the checkpoint's averaged weights into `model` when it holds them (or when
    `averaged` is True), else its last step's weights; returns whether the averaged ones were read.

    Raises:
      ValueError: `averaged` is True and the checkpoint holds no averaged weights.
    """
    present = has_average(prefix)
    if averaged and not present:
        raise ValueError(
            f"checkpoint {prefix} holds no averaged weights (its run trained with "
            "weight_average=0); expected a run trained with TrainConfig.weight_average > 0"
        )
    use_average = present if averaged is None else averaged
    key = CHECKPOINT_KEY if use_average else "model"
    tf.train.Checkpoint(**{key: model}).restore(
        prefix
    ).expect_partial().assert_existing_objects_matched()
    return use_average
