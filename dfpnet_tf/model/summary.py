"""`dfpnet-summary`: prints DFPNet's trainable parameters per part and in total, and its forward
FLOPs.

How the FLOPs are counted (graph-based, cost volumes and warps included) is described in
`dfpnet_tf.model.stats`.

    dfpnet-summary --height=192 --width=608 [--json] [--tiny]
"""

import json

from absl import app, flags

from dfpnet_tf import cli_help
from dfpnet_tf.model.config import DFPNetConfig
from dfpnet_tf.model.stats import summarize

FLAGS = flags.FLAGS
flags.DEFINE_integer("height", 192, "Input height in pixels (a multiple of 32).")
flags.DEFINE_integer("width", 608, "Input width in pixels (a multiple of 32).")
flags.DEFINE_integer("batch", 1, "Batch size of the counted forward pass.")
flags.DEFINE_bool("json", False, "Print the summary as one JSON object instead of a table.")
flags.DEFINE_bool(
    "tiny", False, "Summarise DFPNetConfig.tiny() instead of the default configuration."
)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    # Checked here: the model's own size check would surface wrapped in Keras' layer-call message.
    for name, multiple, expected in (
        ("height", 32, "a positive multiple of 32 (the encoder halves it 5 times)"),
        ("width", 32, "a positive multiple of 32 (the encoder halves it 5 times)"),
        ("batch", 1, "a positive integer"),
    ):
        value = getattr(FLAGS, name)
        if value < 1 or value % multiple:
            raise ValueError(f"--{name}={value}: expected {expected}")
    config = DFPNetConfig.tiny() if FLAGS.tiny else DFPNetConfig()
    summary = summarize(config, FLAGS.height, FLAGS.width, FLAGS.batch)
    if FLAGS.json:
        print(json.dumps(summary, sort_keys=True))
        return
    print(f"DFPNet at input {summary['input_shape']}")
    print(f"{'part':<12} {'params':>12} {'GFLOPs':>10}")
    for part, params in summary["params_by_part"].items():
        gflops = summary["flops_by_part"].get(part, 0) / 1e9
        print(f"{part:<12} {params:>12,d} {gflops:>10.3f}")
    print(f"{'total':<12} {summary['total_params']:>12,d} {summary['flops'] / 1e9:>10.3f}")
    print(
        "GFLOPs by kind: "
        + ", ".join(f"{k} {v / 1e9:.3f}" for k, v in sorted(summary["flops_by_kind"].items()))
    )


def run():
    """Console-script entry point (`dfpnet-summary`); `--help` lists this module's flags."""
    cli_help.run_tool(main, __name__)


if __name__ == "__main__":
    run()
