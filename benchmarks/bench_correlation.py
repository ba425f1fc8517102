"""The cost volume's forward kernel three ways, on the feature maps of the paper model's flow head.

- `plain`: `correlation._correlate` as TensorFlow ops (`DFPNetConfig.xla_cost_volume=False`);
- `compiled, one mean`: the same ops XLA-compiled, each cost channel one mean over all C channels,
  one tf.function for all five levels (its traces relax C, which differs between them);
- `compiled, one mean, one kernel per C`: the same with one tf.function per channel count;
- `compiled, chunks`: the compiled kernel the package runs (`correlation._correlate_in_chunks`, one
  tf.function per channel count), the mean taken over chunks of `COMPILED_CHANNEL_CHUNK` channels,
  then over the chunks.

The four agree to float rounding (checked here before timing, and in tests/test_correlation.py).
Each round times every kernel once per level, in the same process; the ratios are the medians of
the per-round ratios to `compiled, one mean`, so a load that slows a whole round cancels.

    python benchmarks/bench_correlation.py --rounds=9 [--batch=1] [--height=192 --width=608]
"""

import functools
import os
import statistics
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np
import tensorflow as tf
from absl import app, flags

from dfpnet_tf import correlation
from dfpnet_tf.model import DFPNetConfig
from dfpnet_tf.model.config import NUM_LEVELS

FLAGS = flags.FLAGS
BASELINE = "compiled, one mean"


def define_flags():
    """Registers the flags; only when run as a script (tests import benchmark modules)."""
    flags.DEFINE_integer("rounds", 9, "Timed rounds (each times every kernel once per level).")
    flags.DEFINE_integer("calls", 3, "Calls of a kernel per timing; the time is their mean.")
    flags.DEFINE_integer("batch", 1, "Feature maps per call.")
    flags.DEFINE_integer("height", 192, "Input height of the network (the maps are H/2^l).")
    flags.DEFINE_integer("width", 608, "Input width of the network.")


def kernels():
    """{name: forward kernel (f1, f2) -> cost volume}, the search radius of the paper model."""
    d = DFPNetConfig().max_displacement
    compile_ = functools.partial(
        tf.function, jit_compile=True, reduce_retracing=True, autograph=False
    )
    one_mean_per_channels = correlation.compile_per_channel_count(correlation._correlate)
    chunks = correlation._KERNELS[True][0]
    return {
        "plain": tf.function(lambda a, b: correlation._correlate(a, b, d), autograph=False),
        BASELINE: compile_(lambda a, b: correlation._correlate(a, b, d)),
        "compiled, one mean, one kernel per C": lambda a, b: one_mean_per_channels(a, b, d),
        "compiled, chunks": lambda a, b: chunks(a, b, d),
    }


def level_maps(batch, height, width, seed=0):
    """[(label, f1, f2)] random feature maps of the flow head's levels 1..5 (encoder widths)."""
    rng = np.random.default_rng(seed)
    maps = []
    for level, channels in zip(range(1, NUM_LEVELS + 1), DFPNetConfig().encoder_widths):
        shape = (batch, height >> level, width >> level, channels)
        f1, f2 = (tf.constant(rng.standard_normal(shape), tf.float32) for _ in range(2))
        maps.append((f"level {level}, {shape[1]}x{shape[2]}x{channels}", f1, f2))
    return maps


def _seconds(fn, f1, f2, calls):
    start = time.perf_counter()
    for _ in range(calls):
        fn(f1, f2).numpy()
    return (time.perf_counter() - start) / calls


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    functions = kernels()
    maps = level_maps(FLAGS.batch, FLAGS.height, FLAGS.width)
    for label, f1, f2 in maps:
        expected = functions["plain"](f1, f2).numpy()
        for name, fn in functions.items():
            gap = float(np.abs(fn(f1, f2).numpy() - expected).max())
            if gap > 1e-5:
                raise RuntimeError(f"{name} differs from plain by {gap} at {label}")
    times = {(name, label): [] for name in functions for label, _, _ in maps}
    for _ in range(FLAGS.rounds):
        for name, fn in functions.items():
            for label, f1, f2 in maps:
                times[name, label].append(_seconds(fn, f1, f2, FLAGS.calls))
    names = list(functions)
    print("| map | " + " | ".join(f"{n} (ms)" for n in names) + " | chunks / one mean |")
    print("| --- |" + " --- |" * (len(names) + 1), flush=True)
    totals = {name: [0.0] * FLAGS.rounds for name in names}
    for label, _, _ in maps:
        for name in names:
            totals[name] = [t + s for t, s in zip(totals[name], times[name, label])]
        row = [1e3 * statistics.median(times[name, label]) for name in names]
        ratio = statistics.median(
            a / b for a, b in zip(times["compiled, chunks", label], times[BASELINE, label])
        )
        print(f"| {label} | " + " | ".join(f"{t:.2f}" for t in row) + f" | {ratio:.2f} |")
    row = [1e3 * statistics.median(totals[name]) for name in names]
    ratio = statistics.median(a / b for a, b in zip(totals["compiled, chunks"], totals[BASELINE]))
    print("| all five levels | " + " | ".join(f"{t:.2f}" for t in row) + f" | {ratio:.2f} |")


if __name__ == "__main__":
    define_flags()
    app.run(main)
