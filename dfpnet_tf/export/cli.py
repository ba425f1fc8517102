"""`dfpnet-export`: a trained run directory to a SavedModel with per-task signatures, and optionally
TFLite.

    dfpnet-export --checkpoint=RUN_DIR --out=DIR [--tflite] [--quantize=none|dynamic|int8]

Writes `DIR/saved_model.pb`, `DIR/variables/` and `DIR/dfpnet_export.json` (signatures, model
config); with `--tflite`, `DIR/tflite/<signature>.tflite` (float32, 192x608, batch 1) for every
signature and, with `--quantize`, also `DIR/tflite/<signature>.<quantize>.tflite`. Each TFLite model
is then run beside the reloaded SavedModel on synthetic frames and must agree within
`tflite.TOLERANCES`; otherwise the command fails naming the signature and output.

Everything is written into a hidden sibling of DIR first, which then replaces DIR in one rename
(`savedmodel.atomic_directory`): an export that fails or is killed leaves the previous DIR as it
was, or no DIR. The run's newest checkpoint that can be read is exported; damaged newer ones are
skipped with a warning naming each.

`--untrained_config=tiny|default` exports a freshly initialised model instead of a checkpoint: for
latency and size measurements and for tests, never for predictions.
"""

import os
import sys

from absl import app, flags, logging

from dfpnet_tf import cli_help

FLAGS = flags.FLAGS
flags.DEFINE_string(
    "checkpoint",
    None,
    "Run directory written by dfpnet-train (config.json, checkpoints/); "
    "its newest checkpoint that can be read is exported.",
)
flags.DEFINE_string(
    "out",
    None,
    "Output directory of the SavedModel (created, or replaced once the new export " "is complete).",
)
flags.DEFINE_boolean(
    "tflite", False, "Also write one TFLite model per signature under OUT/tflite/."
)
flags.DEFINE_enum(
    "quantize",
    "none",
    ["none", "dynamic", "int8"],
    "With --tflite, also write quantised models: dynamic-range (int8 weights) or full int8 "
    "calibrated on synthetic frames.",
)
flags.DEFINE_integer(
    "tflite_height", 192, "Fixed input height of the TFLite models (a multiple of 32)."
)
flags.DEFINE_integer(
    "tflite_width", 608, "Fixed input width of the TFLite models (a multiple of 32)."
)
flags.DEFINE_boolean(
    "check", True, "With --tflite, check every TFLite model against the SavedModel."
)
flags.DEFINE_enum(
    "untrained_config",
    None,
    ["tiny", "default"],
    "Export a freshly initialised model of this DFPNetConfig preset instead of --checkpoint "
    "(benchmarks and tests only).",
)


def load_run(run_dir):
    """The model and its `DFPNetConfig` from a run directory (INTERFACES.md "Run directory").

    Raises:
      FileNotFoundError: no such directory, no config.json in it, or no checkpoint.
      ValueError: config.json is not valid or does not fit the checkpoints, or no checkpoint can be
        read.
    """
    # Imported here: the training package is only needed for --checkpoint.
    from dfpnet_tf.training import checkpoint  # pylint: disable=import-outside-toplevel

    if not os.path.isdir(run_dir):
        raise FileNotFoundError(
            f"run directory {run_dir!r} does not exist (expected the --out of dfpnet-train)"
        )
    config_path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(config_path):
        raise FileNotFoundError(
            f"no config.json in run directory {run_dir!r} (expected one written by dfpnet-train)"
        )
    config = checkpoint.run_model_config(run_dir)
    return checkpoint.load_model_from_run(run_dir), config


def untrained_model(preset):
    """A freshly initialised full DFPNet of the `tiny` or `default` config, and that config."""
    from dfpnet_tf.model import (  # pylint: disable=import-outside-toplevel
        DFPNetConfig,
        build_dfpnet,
    )

    config = DFPNetConfig.tiny() if preset == "tiny" else DFPNetConfig()
    return build_dfpnet(config), config


def export(
    model, config, out_dir, tflite=False, quantize="none", tflite_size=(192, 608), check=True
):
    """SavedModel, then optionally TFLite models and their check against the reloaded SavedModel.

    Everything goes to a staging directory beside `out_dir`, which replaces `out_dir` only once it
    is complete (`savedmodel.atomic_directory`).

    Returns:
      `(ok, report)`: `report` maps a TFLite file name to `{output: statistics}`; `ok` is False when
      a checked model is out of tolerance.
    """
    from dfpnet_tf.export import savedmodel  # pylint: disable=import-outside-toplevel

    report, ok = {}, True
    with savedmodel.atomic_directory(out_dir) as staging:
        serving = savedmodel.export_saved_model(model, config, staging, atomic=False)
        if tflite:
            ok = _export_tflite(serving, staging, quantize, tflite_size, check, report)
    logging.info("SavedModel with signatures %s written to %s", serving.signatures, out_dir)
    return ok, report


def _export_tflite(serving, export_dir, quantize, tflite_size, check, report):
    """Writes the TFLite models under `export_dir/tflite/`, checks them, fills `report`; returns
    whether all agree."""
    from dfpnet_tf.export import savedmodel  # pylint: disable=import-outside-toplevel
    from dfpnet_tf.export import tflite as tflite_lib  # pylint: disable=import-outside-toplevel

    ok = True
    tflite_dir = os.path.join(export_dir, "tflite")
    modes = ("none",) if quantize == "none" else ("none", quantize)
    loaded = (
        savedmodel.load_serving_model(export_dir, required=serving.signatures) if check else None
    )
    for mode in modes:
        paths = tflite_lib.export_tflite(
            serving, tflite_dir, quantize=mode, height=tflite_size[0], width=tflite_size[1]
        )
        for signature, path in paths.items():
            name = os.path.basename(path)
            size_mb = os.path.getsize(path) / 2**20
            if not check:
                logging.info("%s: %.2f MiB", name, size_mb)
                continue
            passed, entries = tflite_lib.check_against_saved_model(loaded, path, signature, mode)
            report[name] = entries
            ok = ok and passed
            for output, entry in entries.items():
                verdict = "ok" if entry["value"] <= entry["bound"] else "OUT OF TOLERANCE"
                logging.info(
                    "%s (%.2f MiB) %s: %s = %.3g (bound %.3g) %s",
                    name,
                    size_mb,
                    output,
                    entry["statistic"],
                    entry["value"],
                    entry["bound"],
                    verdict,
                )
    return ok


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if not FLAGS.out:
        raise app.UsageError("--out is required")
    if bool(FLAGS.checkpoint) == bool(FLAGS.untrained_config):
        raise app.UsageError("give exactly one of --checkpoint=RUN_DIR and --untrained_config")
    for name in ("tflite_height", "tflite_width"):
        if getattr(FLAGS, name) <= 0 or getattr(FLAGS, name) % 32:
            raise app.UsageError(
                f"--{name}={getattr(FLAGS, name)} must be a positive multiple of 32"
            )
    try:
        if FLAGS.checkpoint:
            model, config = load_run(FLAGS.checkpoint)
        else:
            model, config = untrained_model(FLAGS.untrained_config)
        ok, report = export(
            model,
            config,
            FLAGS.out,
            FLAGS.tflite,
            FLAGS.quantize,
            (FLAGS.tflite_height, FLAGS.tflite_width),
            FLAGS.check,
        )
    except (FileNotFoundError, ValueError, OSError) as error:
        sys.exit(f"dfpnet-export: error: {error}")
    if not ok:
        failed = [
            f"{name}:{output}"
            for name, entries in report.items()
            for output, entry in entries.items()
            if entry["value"] > entry["bound"]
        ]
        sys.exit(
            f"dfpnet-export: error: TFLite outputs differ from the SavedModel beyond tolerance: {failed}"
        )


def run():
    """Console-script entry point (`dfpnet-export`); `--help` lists this module's flags."""
    cli_help.run_tool(main, __name__)


if __name__ == "__main__":
    run()
