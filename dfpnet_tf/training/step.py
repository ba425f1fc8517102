"""The train step: two passes, eq. 7, gradients all-reduced across replicas, non-finite updates
skipped.

`train_step(batch, model, optimizer, loss_config, weights, global_batch_size)` is the per-replica
function (STYLE.md example 6): the model on the pairs (I_t, I_t+1) and on the flipped pairs
(I_t+1, I_t) (paper section 3.3.4), the per-example objective scaled by the GLOBAL
batch (`tf.nn.compute_average_loss`), and gradients summed over replicas by an explicit all-reduce.
The health measures of `health.health_terms` come from the same two passes and are reduced like the
loss terms. Because every replica then holds the same gradients, they all agree on whether the
update is finite; the update is applied, or skipped, in one cross-replica `tf.cond` (the pattern of
Keras' LossScaleOptimizer, since a conditional `merge_call` is not allowed inside a replica). A
skipped update still advances `optimizer.iterations`, so the learning-rate clock stays equal to the
step count.

`forward_two_passes` runs the two passes with each frame encoded once (`model.call_both_orders`).

`make_distributed_step` wraps `train_step` for a strategy: each call pulls one GLOBAL batch from a
local, checkpointable `tf.data` iterator and hands replica r its slice r; it is a `tf.function`
unless `run_eagerly`.
"""

from typing import Callable, Dict, Mapping, Optional, Tuple

import tensorflow as tf

from dfpnet_tf import geometry, losses
from dfpnet_tf.model import call_both_orders
from dfpnet_tf.training import averaging, health

# The keys of a batch that the objective reads; the others (rgb, ground truth) stay on the host.
BATCH_KEYS = ("image", "K")
TERMS = ("vs", "ir", "sd", "p", "occ", "rc", "fs", "ss")
# Per-example values summed over the batch and reported as global means: the loss terms and health
# measures.
SUMMED = TERMS + health.KEYS


def forward_two_passes(
    model: tf.keras.Model, frames: tf.Tensor, training: bool
) -> Tuple[Dict, Dict]:
    """The two passes: the model on the pairs (I_t, I_t+1) and on the flipped pairs (I_t+1, I_t),
    each frame encoded once (`model.call_both_orders`).

    Args:
      model: the DFPNet Keras model.
      frames: [B, H, W, 2] (gray I_t, gray I_t+1).
      training: Keras training flag (dropout).

    Returns:
      (outputs on (I_t, I_t+1), outputs on (I_t+1, I_t)), dicts of tensors with leading axis B.
    """
    return call_both_orders(model, frames, training=training)


def window_left(width, loss_config, step, seed, replica=0):
    """The first column of the window the network sees this step (`LossConfig.crop_width`), or None
    without a window.

    Drawn uniformly among the multiples of 2^l (l the coarsest loss level) that keep the window in
    the frame, from the step and the seed alone (stateless), so that a resumed run sees the same
    windows and the replicas see different ones.

    Args:
      width: the frames' width (a Python int or a scalar tensor).
      loss_config: `losses.LossConfig`.
      step: the optimizer's step counter.
      seed: the run's seed.
      replica: this replica's index.

    Returns:
      int32 scalar tensor, or None when `crop_width` is 0.

    Raises:
      ValueError: when the frames' (static) width is below `crop_width`.
    """
    crop = loss_config.crop_width
    if not crop:
        return None
    if isinstance(width, int) and width < crop:
        raise ValueError(
            f"loss.crop_width={crop} does not fit in frames {width} pixels wide; expected a window no "
            f"wider than the frames (the data config's width)"
        )
    stride = 2 ** max(loss_config.loss_levels)
    positions = (tf.cast(width, tf.int32) - crop) // stride + 1
    tf.debugging.assert_positive(
        positions, message=f"loss.crop_width={crop} is wider than the frames"
    )
    key = tf.random.experimental.stateless_fold_in(
        tf.stack([tf.constant(seed, tf.int64), tf.cast(step, tf.int64)]), replica
    )
    index = tf.random.stateless_uniform([], seed=key, maxval=positions, dtype=tf.int32)
    return index * stride


def _window(frames, K, left, loss_config):
    """The network's input and its K: the window of `left` (`window_left`) or the whole frames."""
    if left is None:
        return frames, K
    return (
        frames[:, :, left : left + loss_config.crop_width],
        geometry.crop_intrinsics(K, 0, left),
    )


def _local_gradients(frames, K, model, loss_config, weights, global_batch_size, left=None):
    """Loss, per-term sums, gradients and a non-finite flag of one (micro-)batch on this replica.

    The loss is this batch's share of the global mean (`sum / global_batch_size`), so shares add up;
    so are the sums of the loss terms and of the health measures (`SUMMED`). With `left`, the model
    sees the window of `window_left` and the objective warps into the whole frames.
    """
    variables = model.trainable_variables
    inputs, inputs_K = _window(frames, K, left, loss_config)
    teacher_flows = None
    if left is not None and loss_config.lambda_ss > 0:
        # The self-supervision targets: the model's flow with the whole frames in view, outside
        # the tape (no gradient through the teacher).
        teacher = forward_two_passes(model, frames, training=False)
        teacher_flows = tuple(tf.stop_gradient(out["flow"]) for out in teacher)
    with tf.GradientTape() as tape:
        forward, backward = forward_two_passes(model, inputs, training=True)
        per_example, terms, _ = losses.dfpnet_objective(
            frames, K, forward, backward, loss_config, weights, left, teacher_flows
        )
        loss = tf.nn.compute_average_loss(per_example, global_batch_size=global_batch_size)
    grads = tape.gradient(loss, variables)
    grads = [tf.zeros_like(v) if g is None else g for g, v in zip(grads, variables)]
    # Outside the tape: the health measures reuse the passes' outputs and add nothing to the
    # gradient.
    values = dict(terms, **health.health_terms(inputs, inputs_K, forward, backward))
    sums = {
        key: tf.reduce_sum(values[key]) / tf.cast(global_batch_size, tf.float32) for key in SUMMED
    }
    # A non-finite prediction counts even where a mask hides it from the loss.
    predictions_finite = tf.reduce_all(
        [tf.reduce_all(tf.math.is_finite(v)) for out in (forward, backward) for v in out.values()]
    )
    return loss, sums, grads, 1.0 - tf.cast(predictions_finite, tf.float32)


def _accumulated_gradients(
    frames, K, model, loss_config, weights, global_batch_size, micro_batches, left=None
):
    """`_local_gradients` summed over `micro_batches` equal slices, one after the other.

    A `tf.while_loop` with `parallel_iterations=1` runs the slices sequentially, so only one slice's
    activations are alive at a time: the memory of a step divides by about `micro_batches` for the
    same update (the loss is a sum over examples; only the float summation order changes).
    """
    if micro_batches == 1:
        return _local_gradients(frames, K, model, loss_config, weights, global_batch_size, left)
    share = tf.shape(frames)[0] // micro_batches
    variables = model.trainable_variables
    initial = (
        tf.constant(0),
        tf.constant(0.0),
        {key: tf.constant(0.0) for key in SUMMED},
        [tf.zeros_like(v) for v in variables],
        tf.constant(0.0),
    )

    def body(i, loss, sums, grads, nonfinite):
        start = i * share
        part = _local_gradients(
            frames[start : start + share],
            K[start : start + share],
            model,
            loss_config,
            weights,
            global_batch_size,
            left,
        )
        return (
            i + 1,
            loss + part[0],
            {key: sums[key] + part[1][key] for key in SUMMED},
            [a + g for a, g in zip(grads, part[2])],
            tf.maximum(nonfinite, part[3]),
        )

    _, loss, sums, grads, nonfinite = tf.while_loop(
        lambda i, *_: i < micro_batches, body, initial, parallel_iterations=1
    )
    return loss, sums, grads, nonfinite


def _finite_inputs(batch):
    """The batch's frames and K with their non-finite entries replaced, and whether there were none.

    A corrupt input (NaN/Inf pixel or intrinsics) skips the step. It is zeroed before the model sees
    it, because the flow head's TF Addons warp turns a NaN coordinate into an out-of-range gather
    error.
    """
    image, K = batch["image"], batch["K"]
    inputs_finite = tf.reduce_all(tf.math.is_finite(image)) & tf.reduce_all(tf.math.is_finite(K))
    frames = tf.where(tf.math.is_finite(image), image, 0.0)
    K = tf.where(tf.math.is_finite(K), K, tf.eye(3, batch_shape=tf.shape(K)[:1]))
    return frames, K, inputs_finite


def train_step(
    batch: Mapping[str, tf.Tensor],
    model: tf.keras.Model,
    optimizer: tf.keras.optimizers.Optimizer,
    loss_config: losses.LossConfig,
    weights: Mapping[str, tf.Tensor],
    global_batch_size: int,
    micro_batches: int = 1,
    seed: int = 0,
    averaged: Optional[tf.keras.Model] = None,
    average_decay: float = 0.0,
) -> Dict[str, tf.Tensor]:
    """One update in replica context.

    Args:
      batch: this replica's share: `image` [b, H, W, 2], `K` [b, 3, 3].
      model: DFPNet model (variables created under the strategy).
      optimizer: Keras optimizer, built on `model.trainable_variables`.
      loss_config: weights and constants of eq. 7.
      weights: the step's scheduled loss weights, scalars under the keys of `losses.LOSS_WEIGHTS`
        (`schedule.step_weights`).
      global_batch_size: examples per step summed over all replicas.
      micro_batches: slices of the replica's share whose gradients are accumulated one after the
        other (memory / micro_batches, same update); must divide b.
      seed: the run's seed, from which `window_left` draws the step's window (with
        `loss_config.crop_width`).
      averaged: the model of averaged weights (`averaging`), updated after each applied update with
        `average_decay`; None keeps no average.

    Returns:
      dict of scalars, identical on every replica: `loss`, the unweighted terms `vs`, `ir`, `sd`,
      `p`, `occ` and the health measures `trans_mag`, `pose_asym`, `static_share`, `disp_spread`,
      `flow_inside` (`health.health_terms`; global means over examples), `grad_norm` (of the summed
      gradient), `finite` (1.0 if the update was applied; 0.0 when an input, a prediction, the loss
      or the gradient of any replica was not finite).
    """
    ctx = tf.distribute.get_replica_context()
    variables = model.trainable_variables
    frames, K, inputs_finite = _finite_inputs(batch)
    width = frames.shape[2] if frames.shape[2] is not None else tf.shape(frames)[2]
    left = window_left(width, loss_config, optimizer.iterations, seed, ctx.replica_id_in_sync_group)
    loss, sums, grads, nonfinite = _accumulated_gradients(
        frames, K, model, loss_config, weights, global_batch_size, micro_batches, left
    )
    grads = ctx.all_reduce(tf.distribute.ReduceOp.SUM, grads)

    nonfinite = tf.maximum(nonfinite, 1.0 - tf.cast(inputs_finite, tf.float32))
    scalars = dict(sums, loss=loss, nonfinite_replicas=nonfinite)
    scalars = ctx.all_reduce(tf.distribute.ReduceOp.SUM, scalars)
    scalars["grad_norm"] = tf.linalg.global_norm(grads)
    finite = (
        tf.math.is_finite(scalars["loss"])
        & tf.math.is_finite(scalars["grad_norm"])
        & tf.equal(scalars.pop("nonfinite_replicas"), 0.0)
    )
    scalars["finite"] = tf.cast(finite, tf.float32)

    def apply_or_skip(distribution, grads, finite):
        # Every replica holds the same all-reduced values: the first one decides for all.
        decision = distribution.experimental_local_results(finite)[0]

        def apply():
            distribution.extended.call_for_each_replica(
                lambda g: optimizer.apply_gradients(
                    zip(g, variables), skip_gradients_aggregation=True
                ),
                args=(grads,),
            )
            if averaged is not None:
                averaging.update_average(
                    distribution, averaged, model, average_decay, optimizer.iterations
                )

        def skip():
            optimizer.iterations.assign_add(1, read_value=False)

        tf.cond(decision, apply, skip)

    ctx.merge_call(apply_or_skip, args=(grads, finite))
    return scalars


def _replica_slice(batch: Mapping[str, tf.Tensor], global_batch_size: int) -> Dict[str, tf.Tensor]:
    ctx = tf.distribute.get_replica_context()
    share = global_batch_size // ctx.num_replicas_in_sync
    start = ctx.replica_id_in_sync_group * share
    return {key: batch[key][start : start + share] for key in BATCH_KEYS}


def check_batch_split(global_batch_size: int, replicas: int, micro_batches: int) -> None:
    """Raises ValueError unless the global batch splits evenly into `replicas` x `micro_batches`
    slices."""
    if micro_batches < 1 or global_batch_size % (replicas * micro_batches):
        raise ValueError(
            f"batch_size={global_batch_size} does not split evenly across {replicas} replicas x micro_batches="
            f"{micro_batches}; expected a multiple of {replicas * max(micro_batches, 1)}"
        )


def make_distributed_step(
    strategy: tf.distribute.Strategy,
    model: tf.keras.Model,
    optimizer: tf.keras.optimizers.Optimizer,
    loss_config: losses.LossConfig,
    global_batch_size: int,
    run_eagerly: bool = False,
    micro_batches: int = 1,
    seed: int = 0,
    averaged: Optional[tf.keras.Model] = None,
    average_decay: float = 0.0,
) -> Callable[..., Dict[str, tf.Tensor]]:
    """Builds `step(iterator, weights) -> logs` for the strategy.

    Args:
      strategy: the tf.distribute strategy the model and optimizer were built under.
      model, optimizer, loss_config: as in `train_step`.
      global_batch_size: examples per step, a multiple of `strategy.num_replicas_in_sync`.
      run_eagerly: skip `tf.function` (slow; for debugging).
      micro_batches: gradient-accumulation slices per replica (see `train_step`).
      seed: the run's seed (see `train_step`).
      averaged, average_decay: the model of averaged weights and its decay (see `train_step`).

    Returns:
      a function of a local `tf.data` iterator over GLOBAL batches and the step's loss weights (a
      mapping with the keys of `losses.LOSS_WEIGHTS`, numbers or scalar tensors; other keys are
      ignored), returning the dict of `train_step` (host tensors).

    Raises:
      ValueError: when the global batch does not split evenly across the replicas and micro-batches.
    """
    check_batch_split(global_batch_size, strategy.num_replicas_in_sync, micro_batches)

    def replica_fn(batch, weights):
        return train_step(
            _replica_slice(batch, global_batch_size),
            model,
            optimizer,
            loss_config,
            weights,
            global_batch_size,
            micro_batches,
            seed,
            averaged,
            average_decay,
        )

    def step(iterator, weights):
        batch = next(iterator)
        batch = {key: batch[key] for key in BATCH_KEYS}
        logs = strategy.run(replica_fn, args=(batch, weights))
        return {key: strategy.experimental_local_results(value)[0] for key, value in logs.items()}

    # The step has no Python control flow on tensors (its conditionals are tf.cond and
    # tf.while_loop), so AutoGraph would only re-parse every function it calls (about 10 % of the
    # tiny model's trace time).
    compiled = step if run_eagerly else tf.function(step, autograph=False)

    def scheduled_step(iterator, weights):
        # float32 tensors, so that a new value of a weight does not trace the step again.
        return compiled(
            iterator, {key: tf.cast(weights[key], tf.float32) for key in losses.LOSS_WEIGHTS}
        )

    return scheduled_step


def make_picture_fn(
    model: tf.keras.Model, loss_config: losses.LossConfig, run_eagerly: bool = False
):
    """Builds `pictures(batch) -> dict` of [N, H, W, C] images for TensorBoard (inference mode).

    The keys: `input_t`, `input_t1` (gray), `disparity` (divided by its per-image max), `flow` and
    `occlusion` of the forward pass, its target `occlusion_target`, and the two synthesised views
    `synthesized` (depth + pose, eq. 2) and `reconstructed` (flow, eq. 3).
    """

    def pictures(batch):
        frames = batch["image"]
        forward, backward = forward_two_passes(model, frames, training=False)
        # The pictures do not depend on the scheduled weights.
        _, _, views = losses.dfpnet_objective(
            frames, batch["K"], forward, backward, loss_config, losses.default_weights(loss_config)
        )
        disparity = forward["disparity"]
        return {
            "input_t": frames[..., :1],
            "input_t1": frames[..., 1:],
            "disparity": disparity / tf.reduce_max(disparity, axis=[1, 2, 3], keepdims=True),
            "flow": forward["flow"],
            "occlusion": forward["occlusion"],
            "occlusion_target": views["occlusion_target"],
            "synthesized": views["synthesized"],
            "reconstructed": views["reconstructed"],
        }

    return pictures if run_eagerly else tf.function(pictures, autograph=False)
