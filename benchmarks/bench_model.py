"""Forward latency of DFPNet at batch 1, and its achieved GFLOP/s against one large 3x3 convolution.

The reference is the GFLOP/s of a single large 3x3 convolution (float32, oneDNN) measured in the same
process, the machine's practical ceiling for convolution-dominated networks (REFERENCE.md section 1:
about 380 GFLOP/s on two cores). The model's FLOPs come from `dfpnet_tf.model.stats.count_flops`
(graph-based count that includes cost volumes, warps and normalisation). Both are timed as compiled
`tf.function`s, after warm-up, in interleaved rounds; the fraction is the median over rounds of the
per-round ratio, which is robust to other processes slowing the machine down for a while.

    python benchmarks/bench_model.py --height=192 --width=608 --rounds=15
"""
import dataclasses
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
flags.DEFINE_integer("rounds", 15, "Timed rounds; each round times every variant and the reference once.")
flags.DEFINE_integer("warmup", 3, "Untimed calls of each function before timing.")
flags.DEFINE_bool("heads_alone", True, "Also time the depth-only, flow-only and pose-only sub-models.")

# One large 3x3 convolution, [4, 96, 304, 128] -> 128 channels: about 34 GFLOPs per call.
_REF_SHAPE = (4, 96, 304, 128)


def _block(out):
    tf.nest.map_structure(lambda t: t.numpy(), out)


def _timed(fn):
    start = time.perf_counter()
    _block(fn())
    return time.perf_counter() - start


def main(argv):
    del argv
    tf.keras.utils.set_random_seed(0)
    n, h, w, c = _REF_SHAPE
    ref_x = tf.random.uniform(_REF_SHAPE)
    ref_kernel = tf.random.uniform([3, 3, c, c])
    functions = {"reference_conv": tf.function(lambda: tf.nn.conv2d(ref_x, ref_kernel, 1, "SAME"), autograph=False)}
    flops = {"reference_conv": 2 * n * h * w * c * 3 * 3 * c}

    model = build_dfpnet(DFPNetConfig())
    x = tf.random.uniform([FLAGS.batch, FLAGS.height, FLAGS.width, 2])
    variants = {"full": model}
    # The same weights with plain-TF cost volumes (what training calls run): the XLA speed-up in context.
    plain = build_dfpnet(dataclasses.replace(DFPNetConfig(), xla_cost_volume=False))
    plain.set_weights(model.get_weights())
    variants["full_plain_cost_volume"] = plain
    if FLAGS.heads_alone:
        variants.update({head: select_heads(model, (head,)) for head in ("depth", "flow", "pose")})
    for name, variant in variants.items():
        functions[name] = tf.function(lambda v=variant: v(x, training=False), autograph=False)
        flops[name] = count_flops(variant, FLAGS.height, FLAGS.width, FLAGS.batch)["total"]

    for fn in functions.values():
        for _ in range(FLAGS.warmup):
            _block(fn())
    # Interleaved rounds: the machine is shared, so each round's ratio compares the model with the
    # reference measured moments apart, and the median over rounds discards the disturbed ones.
    seconds = {name: [] for name in functions}
    for _ in range(FLAGS.rounds):
        for name, fn in functions.items():
            seconds[name].append(_timed(fn))
    ref = np.asarray(seconds["reference_conv"])
    results = {"input_shape": [FLAGS.batch, FLAGS.height, FLAGS.width, 2], "rounds": FLAGS.rounds}
    for name, times in seconds.items():
        times = np.asarray(times)
        entry = {
            "gflops": flops[name] / 1e9,
            "median_ms": float(np.median(times) * 1e3),
            "gflop_per_s": float(flops[name] / np.median(times) / 1e9),
        }
        if name != "reference_conv":
            # Per round: (model GFLOP/s) / (reference GFLOP/s) = (F_m / t_m) / (F_r / t_r).
            ratios = (flops[name] / times) / (flops["reference_conv"] / ref)
            entry["fraction_of_reference"] = float(np.median(ratios))
        results[name] = entry
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    app.run(main)
