"""Training throughput of DFPNet on this machine: step time, pairs/s, peak RSS, achieved GFLOP/s.

Runs the real distributed train step (`dfpnet_tf.training.step.make_distributed_step`: two passes,
eq. 7, all-reduce, Adam) under the default MirroredStrategy on random in-memory pairs, at the
paper's global batch 16 and 192x608 (flags change them). FLOPs are counted from the traced gradient
graph of one step with static shapes: every Conv2D / Conv2DBackpropInput / Conv2DBackpropFilter /
MatMul / BatchMatMul, at 2 * multiply-adds (elementwise work, sampling and the optimizer are left
out, so the figure is a lower bound). The reference is the large 3x3 convolution of
benchmarks/common.py, timed in the same process before and after the timed steps (its pooled median
gives the ratios).

    python benchmarks/bench_train.py --batch=16 --height=192 --width=608 --steps=5 [--micro_batches=2]
        [--precision=mixed_bfloat16] [--json_out=PATH]
    python benchmarks/bench_train.py --model_preset=tiny --batch=4 --height=64 --width=224 --steps=5 \
        --model=encoder_widths=16,32,32,48,64 --loss=loss_levels=0,1,2,3   # the demo's model, as in demo.cfg

Prints one JSON line with the medians and the ratios.
"""

import json
import os
import resource
import statistics
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import common
import numpy as np
import tensorflow as tf
from absl import app, flags

from dfpnet_tf import losses
from dfpnet_tf.model import DFPNetConfig, build_dfpnet
from dfpnet_tf.training import config as config_lib
from dfpnet_tf.training import step as step_lib

FLAGS = flags.FLAGS
flags.DEFINE_integer("batch", 16, "Global batch (pairs per step).")
flags.DEFINE_integer("height", 192, "Image height (multiple of 32).")
flags.DEFINE_integer("width", 608, "Image width (multiple of 32).")
flags.DEFINE_integer("steps", 5, "Timed steps (after 2 warm-up steps).")
flags.DEFINE_enum(
    "model_preset", "paper", ["paper", "tiny"], "Model configuration before the --model overrides."
)
flags.DEFINE_multi_string("model", [], "DFPNetConfig field=value overrides, as in dfpnet-train.")
flags.DEFINE_enum(
    "precision",
    "float32",
    list(config_lib.PRECISIONS),
    "Keras policy of the model (TrainConfig.precision); mixed_bfloat16 computes the convolutions in "
    "bfloat16, which CPUs without AVX-512 BF16 emulate.",
)
flags.DEFINE_multi_string(
    "loss", [], "LossConfig field=value overrides, as --train=loss.FIELD=VALUE."
)
flags.DEFINE_integer(
    "micro_batches", 1, "Gradient-accumulation slices per step (TrainConfig.micro_batches)."
)
flags.DEFINE_integer(
    "reference_repeats", 5, "Timed calls of the reference convolution, before and after the steps."
)
flags.DEFINE_string(
    "json_out", None, "Also write the results as JSON to this path (see benchmarks/common.py)."
)

_CONV_OPS = ("Conv2D", "Conv2DBackpropInput", "Conv2DBackpropFilter")


def _op_flops(op):
    """2 * multiply-adds of a dense op with static shapes, else 0."""
    try:
        if op.type == "Conv2D":
            out, kernel = op.outputs[0].shape, op.inputs[1].shape
            return 2 * out.num_elements() * kernel[0] * kernel[1] * kernel[2]
        if op.type == "Conv2DBackpropInput":
            grad_out, kernel = op.inputs[2].shape, op.inputs[1].shape
            return 2 * grad_out.num_elements() * kernel[0] * kernel[1] * kernel[2]
        if op.type == "Conv2DBackpropFilter":
            grad_out, kernel = op.inputs[2].shape, op.outputs[0].shape
            return 2 * grad_out.num_elements() * kernel[0] * kernel[1] * kernel[2]
        if op.type in ("MatMul", "BatchMatMulV2", "BatchMatMulV3"):
            a, out = op.inputs[0].shape, op.outputs[0].shape
            inner = (
                a[-2] if op.get_attr("transpose_a" if op.type == "MatMul" else "adj_x") else a[-1]
            )
            return 2 * out.num_elements() * inner
    except (TypeError, ValueError):
        return 0  # a dynamic shape somewhere: not counted
    return 0


def count_step_flops(model, loss_config, batch, height, width):
    """FLOPs of the forward and backward dense ops of one training step (both passes)."""
    frames_spec = tf.TensorSpec([batch, height, width, 2], tf.float32)
    K_spec = tf.TensorSpec([batch, 3, 3], tf.float32)

    @tf.function(input_signature=[frames_spec, K_spec])
    def gradients(frames, K):
        with tf.GradientTape() as tape:
            forward, backward = step_lib.forward_two_passes(model, frames, training=True)
            total, _, _ = losses.dfpnet_objective(frames, K, forward, backward, loss_config)
            loss = tf.reduce_mean(total)
        return tape.gradient(loss, model.trainable_variables)

    graph = gradients.get_concrete_function().graph
    counts = {}
    flops = 0
    for op in graph.get_operations():
        value = _op_flops(op)
        if value:
            counts[op.type] = counts.get(op.type, 0) + 1
            flops += value
    return flops, counts


def main(argv):
    del argv
    batch, height, width = FLAGS.batch, FLAGS.height, FLAGS.width
    settings = {
        "model": FLAGS.model_preset,
        "model_overrides": FLAGS.model,
        "loss_overrides": FLAGS.loss,
        "batch": batch,
        "micro_batches": FLAGS.micro_batches,
        "precision": FLAGS.precision,
        "height": height,
        "width": width,
        "warmup_steps": 2,
        "timed_steps": FLAGS.steps,
        "strategy": "MirroredStrategy (default devices)",
        "data": "random in-memory pairs",
    }
    result = common.ResultFile(FLAGS.json_out, "train", settings)
    base = DFPNetConfig.tiny() if FLAGS.model_preset == "tiny" else DFPNetConfig()
    model_config = config_lib.apply_overrides(base, FLAGS.model, "model")
    loss_config = config_lib.apply_overrides(losses.LossConfig(), FLAGS.loss, "loss")
    strategy = tf.distribute.MirroredStrategy()
    with strategy.scope():
        model = build_dfpnet(model_config, precision=FLAGS.precision)
        optimizer = tf.keras.optimizers.Adam(5e-4)
        optimizer.build(model.trainable_variables)
    rng = np.random.default_rng(0)
    K = np.array(
        [[0.58 * width, 0, (width - 1) / 2], [0, 1.92 * height, (height - 1) / 2], [0, 0, 1]],
        np.float32,
    )
    element = {
        "image": rng.uniform(0, 1, (batch, height, width, 2)).astype(np.float32),
        "K": np.repeat(K[None], batch, axis=0),
    }
    iterator = iter(tf.data.Dataset.from_tensors(element).repeat())
    step_fn = step_lib.make_distributed_step(
        strategy, model, optimizer, loss_config, batch, micro_batches=FLAGS.micro_batches
    )
    weights = losses.default_weights(loss_config)
    # Built before the steps so that its tensors (about 0.1 GiB) are part of the peak RSS either
    # way.
    conv = common.ReferenceConv()
    references = [
        result.add_reference(conv.measure(FLAGS.reference_repeats, label="before the steps"))
    ]

    t0 = time.perf_counter()
    step_fn(iterator, weights)["loss"].numpy()
    first_step = time.perf_counter() - t0
    print(f"warm-up step 1 (trace + run): {first_step:.1f} s", flush=True)
    t0 = time.perf_counter()
    step_fn(iterator, weights)["loss"].numpy()
    print(f"warm-up step 2: {time.perf_counter() - t0:.1f} s", flush=True)
    settings["params"] = int(sum(np.prod(v.shape) for v in model.trainable_variables))

    def add_step_figures(times, reference):
        # Rewritten after every timed step, so that a run stopped early keeps the steps it timed.
        step_time = statistics.median(times)
        peak_rss_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
        measured = {"timed_steps_measured": len(times)}
        result.add(
            common.figure(
                "training step time (median)",
                step_time,
                "s",
                "time",
                settings,
                reference,
                step_times_s=[round(t, 3) for t in times],
                first_step_s=round(first_step, 2),
                **measured,
            )
        )
        result.add(
            common.figure(
                "training pairs/s",
                batch / step_time,
                "pairs/s",
                "rate",
                settings,
                reference,
                **measured,
            )
        )
        result.add(
            common.figure(
                "training frames/s (network inputs: 2 passes per pair)",
                2 * batch / step_time,
                "frames/s",
                "rate",
                settings,
                reference,
                **measured,
            )
        )
        result.add(
            common.figure("training peak RSS", peak_rss_gib, "GiB", "memory", settings, **measured)
        )
        return step_time, peak_rss_gib

    times = []
    for index in range(FLAGS.steps):
        t0 = time.perf_counter()
        step_fn(iterator, weights)["loss"].numpy()
        times.append(time.perf_counter() - t0)
        print(f"timed step {index + 1}/{FLAGS.steps}: {times[-1]:.2f} s", flush=True)
        add_step_figures(times, references[0])
    references.append(
        result.add_reference(conv.measure(FLAGS.reference_repeats, label="after the steps"))
    )
    reference = common.pooled_reference(references, "pooled, before and after the steps")
    step_time, peak_rss_gib = add_step_figures(times, reference)

    flops, counts = count_step_flops(model, loss_config, batch, height, width)
    achieved = flops / step_time / 1e9
    params = settings["params"]
    result.add(
        common.figure(
            "training achieved GFLOP/s (dense ops, lower bound)",
            achieved,
            "GFLOP/s",
            "gflops",
            settings,
            reference,
            step_gflop=round(flops / 1e9, 2),
        )
    )
    result.detail("dense_op_counts", counts)
    result.finish()
    print(
        json.dumps(
            {
                "batch": batch,
                "micro_batches": FLAGS.micro_batches,
                "height": height,
                "width": width,
                "model": FLAGS.model_preset,
                "params": params,
                "first_step_s (trace + run)": round(first_step, 2),
                "step_times_s": [round(t, 3) for t in times],
                "median_step_s": round(step_time, 3),
                "pairs_per_s": round(batch / step_time, 3),
                "network_inputs_per_s (2 passes per pair)": round(2 * batch / step_time, 3),
                "peak_rss_gib": round(peak_rss_gib, 3),
                "step_gflop": round(flops / 1e9, 1),
                "dense_op_counts": counts,
                "achieved_gflops": round(achieved, 1),
                "reference_conv_gflops": round(reference["gflop_per_s"], 1),
                "ratio_to_reference": round(achieved / reference["gflop_per_s"], 3),
            }
        )
    )


if __name__ == "__main__":
    app.run(main)
