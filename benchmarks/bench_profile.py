"""Where the time goes: the forward pass or the training step, profiled op by op and summed per op
family.

Runs the inference forward pass (`model(frames, training=False)` in one tf.function) or the real
distributed training step (`training.step.make_distributed_step`: two passes, eq. 7, Adam) under the
TF profiler, then reads the trace (the host plane of the `.xplane.pb`) and sums the SELF time of
every TensorFlow op, that is its time minus the ops nested inside it on the same thread. Each op is
put in one family by its op type and the Keras layer scope it runs in (`FAMILIES`, first match
wins): convolutions (forward and both gradients), GroupNorm (every op under a `*_gn` layer),
activations, warps (the bilinear gathers of `sampling.py`), cost volumes, resizes and pooling,
concatenations and slices, the losses, the optimizer, and the rest.

Two runtime events are kernel work without an op name, and get rows of their own
(`RUNTIME_WORK`): the XLA-compiled cost volumes, which run as asynchronous kernels, and the shards
of kernels split over the intra-op pool. What is left is the executor's scheduling.

The op times of the intra-op threads run in parallel, so their sum exceeds the wall time; the table
gives each family's share of the summed op time, and the wall time per call beside it. A second
table sums the same self times per part of the network (encoder, depth, flow and pose heads) and per
block of it (`block_of`: a block's convolution, GroupNorm and activation together), heaviest first,
to say which layers a family's time sits in.

    python benchmarks/bench_profile.py --mode=forward --model_preset=paper --height=192 --width=608
    python benchmarks/bench_profile.py --mode=train --model_preset=tiny --batch=4 --height=96 --width=320 \
        --model=encoder_widths=16,32,32,48,64 --loss=loss_levels=0,1,2,3

Prints a Markdown table and one JSON line (also to --json_out).
"""

import collections
import glob
import json
import os
import re
import statistics
import tempfile
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import common
import numpy as np
import tensorflow as tf
from absl import app, flags

from dfpnet_tf import losses
from dfpnet_tf.model import DFPNetConfig, build_dfpnet
from dfpnet_tf.model.dfpnet import PART_NAMES
from dfpnet_tf.training import config as config_lib
from dfpnet_tf.training import step as step_lib

FLAGS = flags.FLAGS


def define_flags():
    """Registers the flags; only when run as a script, so that importing the module (its tests)
    defines none that another tool imported in the same process already has (`--model`)."""
    flags.DEFINE_enum("mode", "forward", ["forward", "train"], "What to profile.")
    flags.DEFINE_enum(
        "model_preset",
        "paper",
        ["paper", "tiny"],
        "Model configuration before the --model overrides.",
    )
    flags.DEFINE_multi_string(
        "model", [], "DFPNetConfig field=value overrides, as in dfpnet-train."
    )
    flags.DEFINE_multi_string(
        "loss", [], "LossConfig field=value overrides (train mode), as --train=loss.FIELD=VALUE."
    )
    flags.DEFINE_integer("batch", 1, "Pairs per call.")
    flags.DEFINE_integer("height", 192, "Image height (multiple of 32).")
    flags.DEFINE_integer("width", 608, "Image width (multiple of 32).")
    flags.DEFINE_integer("calls", 3, "Profiled calls (after 2 warm-up calls).")
    flags.DEFINE_integer(
        "blocks", 20, "Rows of the second table: the heaviest blocks of the network (0: none)."
    )
    flags.DEFINE_string(
        "json_out", None, "Also write the results as JSON to this path (see benchmarks/common.py)."
    )


# (family, op-type pattern, scope pattern): the first row that matches both names an op's family.
# Scopes come before types where a layer is built from generic ops (GroupNorm is means, subtractions
# and products; the warp is gathers and arithmetic).
FAMILIES = (
    ("optimizer", r"", r"(^|/)(Adam|adam|update|ResourceApply)"),
    ("optimizer", r"^ResourceApply", r""),
    ("convolution", r"Conv2D|Conv2DBackprop|BiasAdd|MatMul", r""),
    ("GroupNorm", r"", r"_gn(/|$)"),
    ("warp (bilinear gather)", r"", r"warp|bilinear_sample|sampling"),
    ("cost volume", r"", r"cost_volume|correlation"),
    ("activation", r"LeakyRelu|Sigmoid|Relu|Tanh", r""),
    (
        "cost volume",
        r"XlaRun|XlaLaunch|XlaCompile",
        r"",
    ),  # the XLA-compiled cost volume (xla_cost_volume)
    ("resize / pool", r"Resize|AvgPool|AreaResize", r""),
    ("resize / pool", r"Mean", r"_pool(/|$)"),
    (
        "losses",
        r"",
        r"(^|/)(loss|losses|objective|dfpnet_objective|view_synthesis|smoothness|charbonnier)",
    ),
    ("concat / slice / pad", r"Concat|Slice|Pack|Unpack|Split|Pad|Transpose|Reshape|Tile", r""),
    ("other", r"", r""),
)
_COMPILED = [(family, re.compile(op), re.compile(scope)) for family, op, scope in FAMILIES]
# Executor bookkeeping and function-call wrappers: their self time is scheduling overhead, reported
# apart.
_OVERHEAD = re.compile(
    r"^(ExecutorState|EagerExecute|EagerLocalExecute|TFE_|.*PartitionedCall$|.*While$|.*If$)"
)
# Two runtime events whose self time is kernel work, not scheduling. An asynchronous kernel records
# no op event of its own: its work shows as the self time of the executor's
# `ExecutorState::ProcessAsync::Start`. In these graphs the only asynchronous kernels are the
# XLA-compiled cost volumes (`DFPNetConfig.xla_cost_volume`): with them off, that self time is gone
# and the plain-TF cost volume's ops appear instead. And a kernel that splits its work over the
# intra-op pool records its op event on the thread that launched it; the shards run on the other
# threads as `ParallelFor` events with no op name.
RUNTIME_WORK = {
    "ExecutorState::ProcessAsync::Start": "cost volume (XLA-compiled, async kernel)",
    "ParallelFor": "intra-op shards (op not named)",
}


# TensorFlow's own threads (the op and intra-op pools, `tf_Compute/...`) carry the op events.
TF_THREAD_PREFIX = "tf_"

# The part models of `build_dfpnet`, whose names open the scope of every op of the network; a
# gradient's scope holds its forward op's scope further in.
PARTS = tuple(PART_NAMES.values())
# The suffixes of the layers that make one block (`layers.conv_gn_act` names them `{block}_conv`,
# `{block}_gn`, `{block}_act`), so that a block's convolution, normalisation and activation add up.
_BLOCK_SUFFIX = re.compile(r"_(conv|gn|act)$")
UNATTRIBUTED = "(no layer: async kernels, shards, steps outside the network)"


def classify(name):
    """(family, op type) of one trace event by its name, or None for scheduling overhead."""
    if name in RUNTIME_WORK:
        return RUNTIME_WORK[name], name
    scope, _, op_type = name.rpartition(":")
    # Runtime events are C++ methods (`KernelAndDeviceFunc::Run`); ops are `scope/name:Type`.
    if not scope or "::" in name or _OVERHEAD.match(op_type) or _OVERHEAD.match(name):
        return None
    return family_of(scope, op_type), op_type


def block_of(name):
    """`part/block` of the network that a trace event's op belongs to (for example
    `depth_head/l0_0`, the convolution, GroupNorm and activation of the depth head's full-resolution
    block together), or `UNATTRIBUTED`."""
    scope = name.rpartition(":")[0]
    parts = scope.split("/")
    for i, part in enumerate(parts[:-1]):
        if part in PARTS:
            return f"{part}/{_BLOCK_SUFFIX.sub('', parts[i + 1])}"
    return UNATTRIBUTED


def family_of(scope, op_type):
    """The family of an op from its layer scope and its type (first matching row of FAMILIES)."""
    for family, op_pattern, scope_pattern in _COMPILED:
        if op_pattern.search(op_type) and scope_pattern.search(scope):
            return family
    return "other"


def self_times(events):
    """Self time of each (name, start, duration) event on one thread: its duration minus its
    children's.

    Events on one thread nest properly (a child lies inside its parent), so one pass over the events
    in start order with a stack of open events finds each event's direct children.
    """
    result = []
    stack = []  # [name, end, self_time]
    for name, start, duration in sorted(events, key=lambda e: (e[1], -e[2])):
        while stack and stack[-1][1] <= start:
            result.append(tuple(stack.pop()[::2]))
        if stack:
            stack[-1][2] -= duration
        stack.append([name, start + duration, duration])
    result.extend(tuple(entry[::2]) for entry in stack)
    return result


def read_trace(log_dir):
    """Summed self time in seconds per (family, op type) and per block (`block_of`) from the
    profiler's host plane, and the overhead."""
    from tensorflow.tsl.profiler.protobuf import (
        xplane_pb2,  # pylint: disable=import-outside-toplevel
    )

    paths = glob.glob(os.path.join(log_dir, "**", "*.xplane.pb"), recursive=True)
    if len(paths) != 1:
        raise RuntimeError(f"expected one .xplane.pb under {log_dir}; found {paths}")
    space = xplane_pb2.XSpace()
    with open(paths[0], "rb") as f:
        space.ParseFromString(f.read())
    host = [plane for plane in space.planes if plane.name == "/host:CPU"]
    if not host:
        raise RuntimeError(
            f"no /host:CPU plane in {paths[0]}; planes: {[p.name for p in space.planes]}"
        )
    plane = host[0]
    per_op = collections.Counter()
    per_block = collections.Counter()
    overhead = 0.0
    for line in plane.lines:
        if not line.name.startswith(TF_THREAD_PREFIX):
            # The calling thread, named after the process ("python", or the script's name): its
            # events wrap whole calls, so their self time is the wait for the call, not work.
            continue
        events = [
            (plane.event_metadata[e.metadata_id].name, e.offset_ps, e.duration_ps)
            for e in line.events
        ]
        for name, seconds in self_times(events):
            seconds /= 1e12
            key = classify(name)
            if key is None:
                overhead += seconds
            else:
                per_op[key] += seconds
                per_block[block_of(name)] += seconds
    return per_op, per_block, overhead


def _model_config():
    base = DFPNetConfig.tiny() if FLAGS.model_preset == "tiny" else DFPNetConfig()
    return config_lib.apply_overrides(base, FLAGS.model, "model")


def _frames(batch, height, width):
    rng = np.random.default_rng(0)
    return rng.uniform(0, 1, (batch, height, width, 2)).astype(np.float32)


def _forward_call(model_config):
    model = build_dfpnet(model_config)
    frames = tf.constant(_frames(FLAGS.batch, FLAGS.height, FLAGS.width))
    forward = tf.function(lambda x: model(x, training=False))
    return lambda: tf.nest.map_structure(lambda t: t.numpy(), forward(frames))


def _train_call(model_config):
    loss_config = config_lib.apply_overrides(losses.LossConfig(), FLAGS.loss, "loss")
    strategy = tf.distribute.MirroredStrategy()
    with strategy.scope():
        model = build_dfpnet(model_config)
        optimizer = tf.keras.optimizers.Adam(5e-4)
        optimizer.build(model.trainable_variables)
    height, width = FLAGS.height, FLAGS.width
    K = np.array(
        [[0.58 * width, 0, (width - 1) / 2], [0, 1.92 * height, (height - 1) / 2], [0, 0, 1]],
        np.float32,
    )
    element = {
        "image": _frames(FLAGS.batch, height, width),
        "K": np.repeat(K[None], FLAGS.batch, axis=0),
    }
    iterator = iter(tf.data.Dataset.from_tensors(element).repeat())
    step_fn = step_lib.make_distributed_step(strategy, model, optimizer, loss_config, FLAGS.batch)
    weights = losses.default_weights(loss_config)
    return lambda: step_fn(iterator, weights)["loss"].numpy()


def profile(call, calls):
    """Wall time of each profiled call and the trace's per-op self times."""
    for _ in range(2):
        call()
    with tempfile.TemporaryDirectory() as log_dir:
        times = []
        tf.profiler.experimental.start(log_dir)
        try:
            for _ in range(calls):
                t0 = time.perf_counter()
                call()
                times.append(time.perf_counter() - t0)
        finally:
            tf.profiler.experimental.stop()
        per_op, per_block, overhead = read_trace(log_dir)
    return times, per_op, per_block, overhead


def table(per_op, overhead, calls):
    """Markdown rows: family, ms per call, share of the summed op time, its three heaviest op
    types."""
    by_family = collections.defaultdict(float)
    for (family, _), seconds in per_op.items():
        by_family[family] += seconds
    total = sum(by_family.values()) + overhead
    lines = [
        "| family | op time per call (ms) | share | heaviest op types (ms per call) |",
        "| --- | --- | --- | --- |",
    ]
    rows = {}
    for family, seconds in sorted(by_family.items(), key=lambda kv: -kv[1]):
        ops = sorted(
            ((op, s) for (f, op), s in per_op.items() if f == family), key=lambda kv: -kv[1]
        )[:3]
        heaviest = ", ".join(f"{op} {1e3 * s / calls:.1f}" for op, s in ops)
        lines.append(
            f"| {family} | {1e3 * seconds / calls:.1f} | {seconds / total:.3f} | {heaviest} |"
        )
        rows[family] = {
            "ms_per_call": round(1e3 * seconds / calls, 2),
            "share": round(seconds / total, 4),
        }
    lines.append(
        f"| executor overhead | {1e3 * overhead / calls:.1f} | {overhead / total:.3f} | - |"
    )
    rows["executor overhead"] = {
        "ms_per_call": round(1e3 * overhead / calls, 2),
        "share": round(overhead / total, 4),
    }
    return "\n".join(lines), rows, total


def block_table(per_block, total, calls, count):
    """Markdown rows of the `count` heaviest blocks, and every part's sum, with their shares of the
    summed op time."""
    parts = collections.Counter()
    for block, seconds in per_block.items():
        parts[block.partition("/")[0]] += seconds  # UNATTRIBUTED has no "/": a part of its own
    lines = ["| part or block | op time per call (ms) | share |", "| --- | --- | --- |"]
    rows = {}
    blocks = collections.Counter({k: v for k, v in per_block.items() if k != UNATTRIBUTED})
    for name, seconds in parts.most_common() + blocks.most_common(count):
        lines.append(f"| {name} | {1e3 * seconds / calls:.1f} | {seconds / total:.3f} |")
        rows[name] = {
            "ms_per_call": round(1e3 * seconds / calls, 2),
            "share": round(seconds / total, 4),
        }
    return "\n".join(lines), rows


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    model_config = _model_config()
    settings = {
        "mode": FLAGS.mode,
        "model": FLAGS.model_preset,
        "model_overrides": FLAGS.model,
        "loss_overrides": FLAGS.loss,
        "batch": FLAGS.batch,
        "height": FLAGS.height,
        "width": FLAGS.width,
        "profiled_calls": FLAGS.calls,
        "warmup_calls": 2,
    }
    result = common.ResultFile(FLAGS.json_out, "profile", settings)
    conv = common.ReferenceConv()
    reference = result.add_reference(conv.measure(3, label="before the profile"))
    call = _train_call(model_config) if FLAGS.mode == "train" else _forward_call(model_config)
    times, per_op, per_block, overhead = profile(call, FLAGS.calls)
    text, rows, total = table(per_op, overhead, FLAGS.calls)
    blocks_text, block_rows = block_table(per_block, total, FLAGS.calls, FLAGS.blocks)
    wall = statistics.median(times)
    result.add(
        common.figure(
            f"{FLAGS.mode} wall time per call under the profiler (median)",
            wall,
            "s",
            "time",
            settings,
            reference,
            call_times_s=[round(t, 3) for t in times],
        )
    )
    result.detail("families", rows)
    result.detail("blocks", block_rows)
    result.finish()
    print(text)
    if FLAGS.blocks:
        print()
        print(blocks_text)
    print(
        f"\nwall time per call {1e3 * wall:.0f} ms (median of {len(times)}); summed op time per call "
        f"{1e3 * total / FLAGS.calls:.0f} ms over the intra-op threads; reference convolution "
        f"{reference['gflop_per_s']:.1f} GFLOP/s"
    )
    print(
        json.dumps(
            {"settings": settings, "wall_s": round(wall, 4), "families": rows, "blocks": block_rows}
        )
    )


if __name__ == "__main__":
    define_flags()
    app.run(main)
