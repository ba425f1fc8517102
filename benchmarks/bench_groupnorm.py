"""GroupNormalization three ways, on the maps DFPNet normalises, forward and gradient.

- `keras`: `tf.keras.layers.GroupNormalization`, the library's layer (frequency-weighted moments
  over a tensor of ones when no mask is given);
- `grouped`: moments of the grouped `[N, H, W, G, C/G]` tensor over the axes 1, 2 and 4, the
  textbook formula;
- `project`: `dfpnet_tf.model.layers.GroupNorm`, per-channel moments over H and W combined per group
  (the law of total variance).

All three hold the same gamma and beta and agree to float rounding (tests/test_model.py). Each
round times every implementation once per shape, in the same process; the ratios are the medians
of the per-round ratios to `grouped`, so a load that slows the whole round cancels.

    python benchmarks/bench_groupnorm.py --rounds=15
"""

import os
import statistics
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np
import tensorflow as tf
from absl import app, flags

from dfpnet_tf.model.layers import GroupNorm

FLAGS = flags.FLAGS

# (what, shape): the paper model's full-resolution depth block and encoder levels 1-3 at 192x608,
# batch 1, and the demo's level 1 in a training step (4 pairs, both passes, both frames: 16 maps).
SHAPES = (
    ("depth block at full resolution, 192x608x16", (1, 192, 608, 16)),
    ("encoder level 1, 96x304x32", (1, 96, 304, 32)),
    ("encoder level 2, 48x152x64", (1, 48, 152, 64)),
    ("encoder level 3, 24x76x96", (1, 24, 76, 96)),
    ("demo training step, level 1, 16x48x160x16", (16, 48, 160, 16)),
)
GROUPS = 8


def define_flags():
    """Registers the flags; only when run as a script (tests import benchmark modules)."""
    flags.DEFINE_integer("rounds", 15, "Timed rounds (each times every implementation once).")


def grouped_moments(layer):
    """The textbook GroupNormalization with `layer`'s gamma, beta and epsilon."""

    def call(x):
        channels = x.shape[-1]
        grouped_shape = [GROUPS, channels // GROUPS]
        shape = tf.shape(x)
        grouped = tf.reshape(x, tf.concat([shape[:-1], grouped_shape], axis=0))
        mean, variance = tf.nn.moments(grouped, axes=[1, 2, 4], keepdims=True)
        normalised = (grouped - mean) * tf.math.rsqrt(variance + layer.epsilon)
        scaled = normalised * tf.reshape(layer.gamma, grouped_shape)
        return tf.reshape(scaled + tf.reshape(layer.beta, grouped_shape), shape)

    return call


def timed_functions(shape):
    """{name: (forward, gradient)} tf.functions on one random map of `shape`."""
    rng = np.random.default_rng(0)
    x = tf.constant(rng.normal(0.5, 1.0, shape).astype(np.float32))
    project, keras = GroupNorm(groups=GROUPS), tf.keras.layers.GroupNormalization(groups=GROUPS)
    weights = [
        rng.uniform(0.5, 2.0, shape[-1]).astype(np.float32),
        rng.normal(size=shape[-1]).astype(np.float32),
    ]
    for layer in (project, keras):
        layer.build(x.shape)
        layer.set_weights(weights)
    # Each call with the layer whose gamma and beta it reads (the gradient's other targets).
    calls = {
        "keras": (keras, keras),
        "grouped": (grouped_moments(project), project),
        "project": (project, project),
    }
    functions = {}
    for name, (call, owner) in calls.items():

        def gradient(call=call, owner=owner):
            with tf.GradientTape() as tape:
                tape.watch(x)
                loss = tf.reduce_sum(tf.square(call(x)))
            return tape.gradient(loss, [x, *owner.trainable_weights])

        functions[name] = (tf.function(lambda call=call: call(x)), tf.function(gradient))
    return functions


def _seconds(fn):
    start = time.perf_counter()
    tf.nest.map_structure(lambda t: t.numpy(), fn())
    return time.perf_counter() - start


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    print(
        "| map | pass | keras (ms) | grouped (ms) | project (ms) | keras / grouped | project / grouped |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for what, shape in SHAPES:
        functions = timed_functions(shape)
        for fns in functions.values():
            for fn in fns:
                _seconds(fn)  # trace and warm up
        for index, pass_name in enumerate(("forward", "gradient")):
            times = {name: [] for name in functions}
            for _ in range(FLAGS.rounds):
                for name, fns in functions.items():
                    times[name].append(_seconds(fns[index]))
            median = {name: 1e3 * statistics.median(t) for name, t in times.items()}
            ratio = {
                name: statistics.median(a / b for a, b in zip(times[name], times["grouped"]))
                for name in ("keras", "project")
            }
            print(
                f"| {what} | {pass_name} | {median['keras']:.1f} | {median['grouped']:.1f} | "
                f"{median['project']:.1f} | {ratio['keras']:.2f} | {ratio['project']:.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    define_flags()
    app.run(main)
