"""The reference convolution alone (benchmarks/common.py): its median call time and GFLOP/s.

`run_all.py` runs it first and last, so the combined JSON shows how the machine's speed moved during
the run; every other benchmark also times the reference itself, next to its own figures.

    .venv/bin/python benchmarks/bench_reference.py [--repeats=10] [--json_out=PATH]
"""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import common
from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_integer("repeats", 10, "Timed calls; the median is reported.")
flags.DEFINE_integer("warmup", 2, "Untimed calls before timing.")
flags.DEFINE_string("label", "", "Label of this measurement in the JSON (e.g. 'start of run').")
flags.DEFINE_string(
    "json_out", None, "Also write the result as JSON to this path (see benchmarks/common.py)."
)


def main(argv):
    del argv
    settings = {
        "repeats": FLAGS.repeats,
        "warmup": FLAGS.warmup,
        "shape": list(common.REFERENCE_SHAPE),
    }
    result = common.ResultFile(FLAGS.json_out, "reference", settings)
    conv = common.ReferenceConv()
    reference = result.add_reference(
        conv.measure(FLAGS.repeats, FLAGS.warmup, FLAGS.label or "reference")
    )
    print(
        f"reference 3x3 convolution {reference['shape']} -> {reference['shape'][-1]} "
        f"({reference['gflop']:.1f} GFLOPs): median {1e3 * reference['median_s']:.1f} ms over "
        f"{FLAGS.repeats} calls, {reference['gflop_per_s']:.1f} GFLOP/s, load average {reference['load_average']}"
    )
    result.add(
        common.figure(
            "reference convolution throughput",
            reference["gflop_per_s"],
            "GFLOP/s",
            "gflops",
            settings,
            reference,
        )
    )
    result.finish()


if __name__ == "__main__":
    app.run(main)
