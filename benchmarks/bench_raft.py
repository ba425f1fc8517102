"""DFPNet's forward pass against torchvision's RAFT, timed side by side on the same cores.

The paper's case for DFPNet is a small model that runs fast; the natural yardstick is RAFT, the
usual supervised flow network. RAFT needs PyTorch, which is not a dependency of this project, so it
runs in a child process of ANOTHER Python (`--raft_python`, or the virtualenv `--raft_venv` that
`--install` creates with `pip install torch torchvision`). The child builds the RAFT models with
random weights (latency does not depend on them) and waits on stdin; each round then times, one
after another, the reference convolution (benchmarks/common.py), DFPNet's full forward pass and its
flow-only sub-model here, and each RAFT model in the child. While one process computes the other
waits, so both see the same cores, and the per-round ratios compare figures measured seconds apart.
Every ratio printed is the median over rounds of the per-round ratio.

    python benchmarks/bench_raft.py --install [--raft_venv=bench_out/raft_venv]
        [--pip_args="--index-url https://download.pytorch.org/whl/cpu"]
    python benchmarks/bench_raft.py [--raft_python=PATH] --height=192 --width=608 --rounds=3
        --calls=5 [--raft_models=small,large] [--json_out=PATH]
"""

import json
import os
import shlex
import subprocess
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import common
import numpy as np
import tensorflow as tf
from absl import app, flags

from dfpnet_tf.model import DFPNetConfig, build_dfpnet, select_heads

FLAGS = flags.FLAGS


def define_flags():
    """Registers the flags; only when run as a script, so that importing the module (its tests)
    defines none that another benchmark imported in the same process already has (`--height`)."""
    flags.DEFINE_integer("height", 192, "Input height (RAFT needs a multiple of 8, DFPNet of 32).")
    flags.DEFINE_integer("width", 608, "Input width (RAFT needs a multiple of 8, DFPNet of 32).")
    flags.DEFINE_integer("rounds", 3, "Interleaved rounds; each times every model once per call.")
    flags.DEFINE_integer(
        "calls", 5, "Timed calls of each model per round (their median is the round's)."
    )
    flags.DEFINE_integer("warmup", 2, "Untimed calls of each model before the first round.")
    flags.DEFINE_integer(
        "threads", 2, "PyTorch's intra-op threads in the child (TensorFlow: its default)."
    )
    flags.DEFINE_integer(
        "raft_iters", 12, "RAFT's refinement iterations (torchvision's default: 12)."
    )
    flags.DEFINE_list("raft_models", ["small"], "torchvision RAFT models to time: small, large.")
    flags.DEFINE_enum(
        "model_preset",
        "paper",
        ["paper", "tiny"],
        "DFPNet configuration (DFPNetConfig() or .tiny()).",
    )
    flags.DEFINE_string(
        "raft_python", None, "A Python with torch and torchvision (default: the venv's)."
    )
    flags.DEFINE_string(
        "raft_venv", "bench_out/raft_venv", "Virtualenv of --install and of the default."
    )
    flags.DEFINE_bool("install", False, "Create --raft_venv with torch and torchvision, then stop.")
    flags.DEFINE_string(
        "pip_args", "", "Extra arguments of that pip install, e.g. a CPU-only index."
    )
    flags.DEFINE_string("json_out", None, "Also write the figures as JSON (benchmarks/common.py).")


# The child: builds the RAFT models, then answers each "time NAME" line on stdin with one JSON line
# of the seconds of --calls calls. Errors go to stderr and end the child, which the parent reports.
_CHILD = r"""
import json, sys, time
import torch
from torchvision.models.optical_flow import raft_large, raft_small
height, width, iters, threads, calls, warmup, names = json.loads(sys.argv[1])
torch.set_num_threads(threads)
torch.manual_seed(0)
builders = {"small": raft_small, "large": raft_large}
models = {name: builders[name](weights=None).eval() for name in names}
frames = [torch.rand(1, 3, height, width) * 2 - 1 for _ in range(2)]
def call(model):
    with torch.inference_mode():
        return model(frames[0], frames[1], num_flow_updates=iters)[-1]
for model in models.values():
    for _ in range(warmup):
        call(model)
params = {name: sum(p.numel() for p in m.parameters()) for name, m in models.items()}
print(json.dumps({"ready": True, "torch": torch.__version__, "params": params}), flush=True)
for line in sys.stdin:
    name = line.split()[1]
    seconds = []
    for _ in range(calls):
        start = time.perf_counter()
        call(models[name])
        seconds.append(time.perf_counter() - start)
    print(json.dumps({"seconds": seconds}), flush=True)
"""


def _venv_python(venv):
    return os.path.join(venv, "bin", "python")


def _install(venv, pip_args):
    """Creates `venv` with torch and torchvision; raises CalledProcessError with pip's own output."""
    if not os.path.exists(_venv_python(venv)):
        subprocess.run([sys.executable, "-m", "venv", venv], check=True)
    command = [_venv_python(venv), "-m", "pip", "install", "torch", "torchvision"]
    subprocess.run(command + shlex.split(pip_args), check=True)


class RaftChild:
    """The child process that holds the RAFT models; `time(name)` returns the seconds of its calls."""

    def __init__(self, python, settings, source=_CHILD):
        """`settings`: [height, width, iterations, threads, calls, warmup, model names]; `source`:
        the child's program (tests give a fake one)."""
        if not os.path.exists(python):
            raise FileNotFoundError(
                f"--raft_python={python} does not exist; expected a Python with torch and "
                f"torchvision (`python benchmarks/bench_raft.py --install` creates one)"
            )
        self._process = subprocess.Popen(
            [python, "-c", source, json.dumps(settings)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self.info = self._answer("building the RAFT models")

    def _answer(self, doing):
        line = self._process.stdout.readline()
        if not line:
            code = self._process.wait()
            raise RuntimeError(
                f"the RAFT child process ended while {doing} (exit status {code}; its error is above)"
            )
        return json.loads(line)

    def time(self, name):
        try:
            self._process.stdin.write(f"time {name}\n")
            self._process.stdin.flush()
        except BrokenPipeError:
            pass  # the child has ended: _answer reads its end of output and says so
        return self._answer(f"timing raft_{name}")["seconds"]

    def close(self):
        try:
            self._process.stdin.close()
        except BrokenPipeError:
            pass  # a request the ended child never read is still in the pipe's buffer
        self._process.wait()


def _dfpnet_functions():
    """DFPNet's full forward pass and its flow-only sub-model as traced calls, and their parameters."""
    config = DFPNetConfig.tiny() if FLAGS.model_preset == "tiny" else DFPNetConfig()
    tf.keras.utils.set_random_seed(0)
    model = build_dfpnet(config)
    x = tf.random.uniform([1, FLAGS.height, FLAGS.width, 2])
    functions, params = {}, {}
    for name, variant in (("dfpnet_full", model), ("dfpnet_flow", select_heads(model, ("flow",)))):
        fn = tf.function(lambda v=variant: v(x, training=False), autograph=False)
        functions[name] = lambda fn=fn: tf.nest.map_structure(lambda t: t.numpy(), fn())
        params[name] = variant.count_params()
    return functions, params


def _seconds_of_calls(fn):
    seconds = []
    for _ in range(FLAGS.calls):
        start = time.perf_counter()
        fn()
        seconds.append(time.perf_counter() - start)
    return seconds


def _rounds(functions, child):
    """Per round and name, the median of `--calls` calls; the round's reference call time as well."""
    for fn in functions.values():
        for _ in range(FLAGS.warmup):
            fn()
    reference = common.ReferenceConv()
    for _ in range(FLAGS.warmup):
        reference.time_call()
    medians = {name: [] for name in ["reference_conv", *functions]}
    medians.update({f"raft_{name}": [] for name in FLAGS.raft_models})
    for round_index in range(FLAGS.rounds):
        medians["reference_conv"].append(np.median([reference.time_call() for _ in range(3)]))
        for name, fn in functions.items():
            medians[name].append(np.median(_seconds_of_calls(fn)))
        for name in FLAGS.raft_models:
            medians[f"raft_{name}"].append(np.median(child.time(name)))
        line = ", ".join(f"{name} {1e3 * m[-1]:.1f} ms" for name, m in medians.items())
        print(f"round {round_index + 1}/{FLAGS.rounds}: {line}", flush=True)
    return {name: np.asarray(m) for name, m in medians.items()}


def _report(medians, settings, params):
    result = common.ResultFile(FLAGS.json_out, "raft", settings)
    ref = medians["reference_conv"]
    ref_entry = result.add_reference(
        common.reference_from_times(list(ref), "median of 3 calls per round, interleaved")
    )
    raft_small = medians.get("raft_small")
    print("\n| model | parameters | median ms | reference calls | x RAFT-small |")
    print("| --- | --- | --- | --- | --- |")
    for name, times in medians.items():
        if name == "reference_conv":
            continue
        in_reference = float(np.median(times / ref))
        versus = float(np.median(times / raft_small)) if raft_small is not None else None
        result.add(
            common.figure(
                f"forward latency, {name}",
                float(np.median(times) * 1e3),
                "ms",
                "time",
                settings,
                ref_entry,
                ratio=in_reference,
                times_ms=[round(1e3 * t, 2) for t in times],
                x_raft_small=versus,
            )
        )
        shown = "-" if versus is None else f"{versus:.2f}"
        print(
            f"| {name} | {params[name]:,} | {1e3 * np.median(times):.1f} | {in_reference:.2f} | "
            f"{shown} |"
        )
    result.finish()


def main(argv):
    del argv
    if FLAGS.install:
        _install(FLAGS.raft_venv, FLAGS.pip_args)
        print(f"installed torch and torchvision in {FLAGS.raft_venv}")
        return
    unknown = sorted(set(FLAGS.raft_models) - {"small", "large"})
    if unknown:
        raise app.UsageError(f"--raft_models: unknown {unknown}; expected small and/or large")
    functions, params = _dfpnet_functions()
    child_settings = [FLAGS.height, FLAGS.width, FLAGS.raft_iters, FLAGS.threads]
    child_settings += [FLAGS.calls, FLAGS.warmup, FLAGS.raft_models]
    child = RaftChild(FLAGS.raft_python or _venv_python(FLAGS.raft_venv), child_settings)
    try:
        medians = _rounds(functions, child)
    finally:
        child.close()
    params.update({f"raft_{name}": count for name, count in child.info["params"].items()})
    settings = {
        "input_shape": [1, FLAGS.height, FLAGS.width],
        "rounds": FLAGS.rounds,
        "calls": FLAGS.calls,
        "raft_iters": FLAGS.raft_iters,
        "torch_threads": FLAGS.threads,
        "torch": child.info["torch"],
        "dfpnet": FLAGS.model_preset,
    }
    _report(medians, settings, params)


if __name__ == "__main__":
    define_flags()
    app.run(main)
