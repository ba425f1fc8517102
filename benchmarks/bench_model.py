"""Forward latency of DFPNet at batch 1, and its achieved GFLOP/s against one large 3x3 convolution.

The reference is the GFLOP/s of a single large 3x3 convolution (float32, oneDNN) measured in the same
process, the machine's practical ceiling for convolution-dominated networks (REFERENCE.md section 1:
about 380 GFLOP/s on two cores). The model's FLOPs come from `dfpnet_tf.model.summary.count_flops`
(graph-based count that includes cost volumes, warps and normalisation). Both are timed as compiled
`tf.function`s, after warm-up, as the median of `--runs` calls.

    python benchmarks/bench_model.py --height=192 --width=608 --runs=30
"""
import json
import time

from absl import app, flags
import numpy as np
import tensorflow as tf

from dfpnet_tf.model import DFPNetConfig, build_dfpnet, select_heads
from dfpnet_tf.model.stats import count_flops

FLAGS = flags.FLAGS
flags.DEFINE_integer("height", 192, "Input height.")
flags.DEFINE_integer("width", 608, "Input width.")
flags.DEFINE_integer("batch", 1, "Batch size of the model forward pass.")
flags.DEFINE_integer("runs", 30, "Timed calls per measurement (the median is reported).")
flags.DEFINE_integer("warmup", 5, "Untimed calls before timing.")
flags.DEFINE_bool("heads_alone", True, "Also time the depth-only, flow-only and pose-only sub-models.")


def median_seconds(fn, runs, warmup):
    """Median wall time of `fn()` over `runs` calls after `warmup` calls; `fn` returns a tensor or a nest of tensors."""
    for _ in range(warmup):
        tf.nest.map_structure(lambda t: t.numpy(), fn())
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        out = fn()
        tf.nest.map_structure(lambda t: t.numpy(), out)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def reference_conv_gflops(runs, warmup):
    """GFLOP/s of one [4, 96, 304, 128] -> 128-channel 3x3 convolution (about 32 GFLOPs per call)."""
    x = tf.random.uniform([4, 96, 304, 128])
    kernel = tf.random.uniform([3, 3, 128, 128])
    conv = tf.function(lambda: tf.nn.conv2d(x, kernel, 1, "SAME"), autograph=False)
    flops = 2 * 4 * 96 * 304 * 128 * 3 * 3 * 128
    seconds = median_seconds(conv, runs, warmup)
    return flops / seconds / 1e9, seconds, flops


def main(argv):
    del argv
    tf.keras.utils.set_random_seed(0)
    ref_gflops, ref_seconds, ref_flops = reference_conv_gflops(FLAGS.runs, FLAGS.warmup)
    model = build_dfpnet(DFPNetConfig())
    x = tf.random.uniform([FLAGS.batch, FLAGS.height, FLAGS.width, 2])
    results = {
        "input_shape": [FLAGS.batch, FLAGS.height, FLAGS.width, 2],
        "reference_conv": {"gflops": ref_flops / 1e9, "median_s": ref_seconds, "gflop_per_s": ref_gflops},
    }
    variants = {"full": model}
    if FLAGS.heads_alone:
        variants.update({head: select_heads(model, (head,)) for head in ("depth", "flow", "pose")})
    for name, variant in variants.items():
        forward = tf.function(lambda v=variant: v(x, training=False), autograph=False)
        seconds = median_seconds(forward, FLAGS.runs, FLAGS.warmup)
        flops = count_flops(variant, FLAGS.height, FLAGS.width, FLAGS.batch)["total"]
        rate = flops / seconds / 1e9
        results[name] = {
            "gflops": flops / 1e9,
            "median_ms": seconds * 1e3,
            "gflop_per_s": rate,
            "fraction_of_reference": rate / ref_gflops,
        }
    # The reference once more, to see whether the machine's speed drifted during the run.
    results["reference_conv_after"] = {"gflop_per_s": reference_conv_gflops(FLAGS.runs, FLAGS.warmup)[0]}
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    app.run(main)
