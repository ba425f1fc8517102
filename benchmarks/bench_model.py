"""Forward latency of DFPNet at batch 1, and its achieved GFLOP/s against one large 3x3 convolution.

The reference is the GFLOP/s of the large 3x3 convolution of benchmarks/common.py (float32, oneDNN)
measured in the same process, the machine's practical ceiling for convolution-dominated networks
(docs/CONVENTIONS.md, 'The stack': about 380 GFLOP/s on two cores). The model's FLOPs come from
`dfpnet_tf.model.stats.count_flops` (graph-based count that includes cost volumes, warps and
normalisation). Both are timed as compiled `tf.function`s, after warm-up, in interleaved rounds;
every ratio (latency in reference calls, fraction of the reference GFLOP/s) is the median over
rounds of the per-round ratio, which is robust to other processes slowing the machine down for a
while.

    python benchmarks/bench_model.py --height=192 --width=608 --rounds=15 [--model_preset=tiny]
        [--json_out=PATH]
"""

import dataclasses
import json
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import common
import numpy as np
import tensorflow as tf
from absl import app, flags

from dfpnet_tf.model import DFPNetConfig, build_dfpnet, select_heads
from dfpnet_tf.model.stats import count_flops

FLAGS = flags.FLAGS
flags.DEFINE_integer("height", 192, "Input height.")
flags.DEFINE_integer("width", 608, "Input width.")
flags.DEFINE_integer("batch", 1, "Batch size of the model forward pass.")
flags.DEFINE_integer(
    "rounds", 15, "Timed rounds; each round times every variant and the reference once."
)
flags.DEFINE_integer("warmup", 3, "Untimed calls of each function before timing.")
flags.DEFINE_bool(
    "heads_alone", True, "Also time the depth-only, flow-only and pose-only sub-models."
)
flags.DEFINE_enum(
    "model_preset", "paper", ["paper", "tiny"], "Model configuration (DFPNetConfig() or .tiny())."
)
flags.DEFINE_string(
    "json_out", None, "Also write the results as JSON to this path (see benchmarks/common.py)."
)


def _block(out):
    tf.nest.map_structure(lambda t: t.numpy(), out)


def _timed(fn):
    start = time.perf_counter()
    _block(fn())
    return time.perf_counter() - start


def main(argv):
    del argv
    settings = {
        "model": FLAGS.model_preset,
        "input_shape": [FLAGS.batch, FLAGS.height, FLAGS.width, 2],
        "rounds": FLAGS.rounds,
        "warmup": FLAGS.warmup,
        "training": False,
    }
    result = common.ResultFile(FLAGS.json_out, "model", settings)
    tf.keras.utils.set_random_seed(0)
    reference = common.ReferenceConv()
    functions = {"reference_conv": reference.time_call}
    flops = {"reference_conv": reference.flops}

    config = DFPNetConfig.tiny() if FLAGS.model_preset == "tiny" else DFPNetConfig()
    model = build_dfpnet(config)
    x = tf.random.uniform([FLAGS.batch, FLAGS.height, FLAGS.width, 2])
    variants = {"full": model}
    # The same weights with plain-TF cost volumes (what training calls run): the XLA speed-up in
    # context.
    plain = build_dfpnet(dataclasses.replace(config, xla_cost_volume=False))
    plain.set_weights(model.get_weights())
    variants["full_plain_cost_volume"] = plain
    if FLAGS.heads_alone:
        variants.update({head: select_heads(model, (head,)) for head in ("depth", "flow", "pose")})
    for name, variant in variants.items():
        fn = tf.function(lambda v=variant: v(x, training=False), autograph=False)
        functions[name] = lambda fn=fn: _timed(fn)
        flops[name] = count_flops(variant, FLAGS.height, FLAGS.width, FLAGS.batch)["total"]
    print(
        f"model={FLAGS.model_preset} params={model.count_params()} input={settings['input_shape']}: "
        f"{len(variants)} variants, {FLAGS.rounds} rounds",
        flush=True,
    )

    for fn in functions.values():
        for _ in range(FLAGS.warmup):
            fn()
    # Interleaved rounds: the machine is shared, so each round's ratio compares the model with the
    # reference measured moments apart, and the median over rounds discards the disturbed ones.
    seconds = {name: [] for name in functions}
    for round_index in range(FLAGS.rounds):
        for name, fn in functions.items():
            seconds[name].append(fn())
        print(
            f"round {round_index + 1}/{FLAGS.rounds}: full {1e3 * seconds['full'][-1]:.1f} ms, "
            f"reference {1e3 * seconds['reference_conv'][-1]:.1f} ms",
            flush=True,
        )
    ref = np.asarray(seconds["reference_conv"])
    ref_entry = result.add_reference(
        common.reference_from_times(list(ref), "interleaved with the model rounds")
    )
    results = {
        "input_shape": settings["input_shape"],
        "rounds": FLAGS.rounds,
        "model": FLAGS.model_preset,
    }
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
            entry["latency_in_reference_calls"] = float(np.median(times / ref))
            result.add(
                common.figure(
                    f"forward latency, {name}",
                    entry["median_ms"],
                    "ms",
                    "time",
                    settings,
                    ref_entry,
                    ratio=entry["latency_in_reference_calls"],
                    times_ms=[round(1e3 * t, 2) for t in times],
                )
            )
            result.add(
                common.figure(
                    f"achieved GFLOP/s, {name}",
                    entry["gflop_per_s"],
                    "GFLOP/s",
                    "gflops",
                    settings,
                    ref_entry,
                    ratio=entry["fraction_of_reference"],
                    gflop=entry["gflops"],
                )
            )
        results[name] = entry
    result.detail("variants", results)
    result.finish()
    # One line when the JSON also goes to a file (run_all echoes every line of it).
    print(json.dumps(results, indent=None if FLAGS.json_out else 2))


if __name__ == "__main__":
    app.run(main)
