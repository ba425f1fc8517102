"""`dfpnet-train`: trains DFPNet into a run directory; experiments are flagfiles in `experiments/`.

Examples:
    dfpnet-train --flagfile=experiments/paper_cityscapes.cfg --run_dir=runs/cityscapes
    dfpnet-train --flagfile=experiments/smoke.cfg --run_dir=/tmp/smoke

Configuration fields are set with `--model=field=value`, `--train=field=value` (nested:
`loss.lambda_occ=0.2`) and `--data=field=value`, each repeatable, on top of `--model_preset`. The
resolved configuration goes to RUN/config.json. A run directory that already holds checkpoints
resumes from the latest one. Under a multi-task `TF_CONFIG` every worker runs this same command
(MultiWorkerMirroredStrategy).
"""

import dataclasses
import os
import sys

from absl import app, flags, logging

from data_pipeline import DataConfig
from data_pipeline.synth import dataset as synth
from dfpnet_tf import cli_help
from dfpnet_tf.model import DFPNetConfig
from dfpnet_tf.training import config as config_lib
from dfpnet_tf.training import interrupt, loop
from dfpnet_tf.training import strategy as strategy_lib

FLAGS = flags.FLAGS
flags.DEFINE_string(
    "run_dir", None, "Run directory: config.json, checkpoints/, metrics.jsonl, tensorboard/."
)
flags.DEFINE_enum(
    "model_preset",
    "paper",
    ["paper", "tiny"],
    "Base model configuration: 'paper' (~8.4 M parameters) or 'tiny' (fast tests and smoke runs).",
)
flags.DEFINE_multi_string(
    "model", [], "DFPNetConfig override field=value (repeatable), e.g. dropout_rate=0."
)
flags.DEFINE_multi_string(
    "train",
    [],
    "TrainConfig override field=value (repeatable), e.g. epochs=50 or " "loss.lambda_occ=0.1.",
)
flags.DEFINE_multi_string(
    "data", [], "DataConfig override field=value (repeatable), e.g. dataset=cityscapes."
)
flags.DEFINE_bool(
    "run_eagerly", False, "Run the train step eagerly instead of as a tf.function (debugging)."
)
flags.DEFINE_integer(
    "synth_sequences",
    0,
    "If > 0 and the synthetic dataset directory has no data, render this many drives into it "
    "first (data_dir defaults to RUN/synthetic_data).",
)
flags.DEFINE_integer("synth_frames", 12, "Frames per rendered drive for --synth_sequences.")
flags.mark_flag_as_required("run_dir")


def resolve_configs(
    model_preset, model_overrides, train_overrides, data_overrides, run_eagerly=False
):
    """Builds (DFPNetConfig, TrainConfig, DataConfig) from a preset and `field=value` overrides."""
    model_config = DFPNetConfig.tiny() if model_preset == "tiny" else DFPNetConfig()
    model_config = config_lib.apply_overrides(model_config, model_overrides, "model")
    train_config = config_lib.apply_overrides(config_lib.TrainConfig(), train_overrides, "train")
    if run_eagerly:
        train_config = config_lib.apply_overrides(train_config, ["run_eagerly=true"], "train")
    data_config = config_lib.apply_overrides(DataConfig(), data_overrides, "data")
    return model_config, train_config, data_config


def _ensure_synthetic_data(data_config, run_dir, sequences, frames, seed):
    """Renders the synthetic dataset when asked to and it is missing; returns the (updated)
    DataConfig."""
    data_dir = data_config.data_dir or os.path.join(run_dir, "synthetic_data")
    if not os.path.isdir(os.path.join(data_dir, synth.DATE)):
        logging.info(
            "rendering %d synthetic drives of %d frames (%dx%d) into %s",
            sequences,
            frames,
            data_config.height,
            data_config.width,
            data_dir,
        )
        synth.generate(data_dir, sequences, frames, data_config.height, data_config.width, seed)
    return dataclasses.replace(data_config, data_dir=data_dir)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected positional arguments: {argv[1:]}")
    try:
        model_config, train_config, data_config = resolve_configs(
            FLAGS.model_preset, FLAGS.model, FLAGS.train, FLAGS.data, FLAGS.run_eagerly
        )
    except ValueError as error:
        raise app.UsageError(str(error)) from None
    # The strategy first: MultiWorkerMirroredStrategy must be set up before any other TensorFlow op.
    strategy = strategy_lib.make_strategy(train_config.devices)
    if FLAGS.synth_sequences > 0 and data_config.dataset == "synthetic":
        data_config = _ensure_synthetic_data(
            data_config, FLAGS.run_dir, FLAGS.synth_sequences, FLAGS.synth_frames, train_config.seed
        )
    try:
        result = loop.train(
            FLAGS.run_dir, model_config, train_config, data_config, strategy=strategy
        )
    except loop.NonFiniteLossError as error:
        logging.error("%s", error)
        raise SystemExit(f"dfpnet-train: error: {error}") from None
    if result.interrupted_by:
        # The shell's status of a process stopped by that signal, so that scripts do not carry on.
        sys.stderr.write(
            f"dfpnet-train: stopped by {result.interrupted_by} at step {result.step}; the checkpoint of "
            f"that step is in {FLAGS.run_dir}, and the same command resumes from it\n"
        )
        sys.exit(interrupt.exit_code(result.interrupted_by))
    logging.info(
        "finished at step %d (resumed from %d); last loss %.5f",
        result.step,
        result.resumed_from,
        result.logs.get("loss", float("nan")),
    )


def run():
    """Console-script entry point (`dfpnet-train`); `--help` lists this module's flags."""
    cli_help.run_tool(main, __name__)


if __name__ == "__main__":
    run()
