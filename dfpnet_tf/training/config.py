"""`TrainConfig`, the run configuration written to `RUN/config.json`, and `field=value` overrides.

`TrainConfig` holds the schedule of paper section 4.1 (Adam 5e-4, beta 0.9 / 0.999, decay 0.9 per
epoch, global batch 16, 50 epochs, lambda_sd switched on at half the epochs), the loss constants (a
nested `dfpnet_tf.losses.LossConfig`), and everything a long run needs (checkpoint cadence,
non-finite guard, logging cadence, determinism, the pose-collapse warning, the held-out evaluation).
Experiments set fields through `apply_overrides`, which the CLI feeds from absl multi-string flags
(`--train=epochs=50 --train=loss.lambda_occ=0.2`), so there is one configuration system and no
hand-copied flag per field.
"""

import copy
import dataclasses
import json
import os
import typing
from typing import Any, Dict, Iterable, Tuple

from dfpnet_tf import losses
from dfpnet_tf.configs import JsonConfig, check_finite_numbers

CONFIG_FILE = "config.json"
# TrainConfig.precision: the Keras mixed-precision policies a training run may build its model
# under.
PRECISIONS = ("float32", "mixed_bfloat16")


@dataclasses.dataclass(frozen=True)
class TrainConfig(JsonConfig):
    """Schedule, optimiser and run-keeping of a training run.

    Attributes:
      epochs: number of epochs (paper: about 50).
      batch_size: GLOBAL batch, split evenly across replicas (paper: 16).
      micro_batches: gradient-accumulation slices of each replica's share, run one after the other
        (same update, about 1/micro_batches of the activation memory); must divide batch_size /
        replicas.
      steps_per_epoch: steps of one epoch; 0 derives it from the dataset
        (`pairs_per_epoch // batch_size`).
      max_steps: stop after this many steps in total; 0 runs `epochs * steps_per_epoch`.
      max_minutes: wall-clock budget of this process's training (a checkpoint is written when it
        runs out; the schedule keeps its planned epochs, so a run cut short never reaches its later
        epochs); 0 = none. Single-worker only: workers that stopped at different steps would hang
        each other's all-reduce.
      learning_rate: Adam's initial learning rate (paper: 5e-4).
      lr_decay_rate: learning rate factor per epoch (paper: 0.9), applied at epoch boundaries.
      lr_warmup_steps: steps over which the learning rate ramps linearly up to its schedule (paper:
        none, 0). Adam's first updates are about the learning rate in every weight whatever the
        gradient; at 2e-3 they can throw the flow out of the frame for good (docs/DESIGN.md,
        "Training health").
      beta1, beta2: Adam moments (paper: 0.9, 0.999).
      adam_epsilon: Adam's epsilon (Keras default; the paper does not give one).
      weight_average: decay of an exponential moving average of the weights, kept in the checkpoints
        and read by evaluation and export in place of the last step's weights (`averaging`); 0 keeps
        none (the paper).
      smoothness_start_fraction: fraction of the epochs with lambda_sd = 0 (paper: 0.5).
      occlusion_start_fraction: fraction of the epochs before the predicted occlusion masks L_ir
        (the paper leaves it open; `schedule.occlusion_weight` says why it is not 0).
      loss: weights and constants of the objective.
      seed: seed of the model initialisation and of the data order.
      deterministic: enable `tf.config.experimental.enable_op_determinism` (bitwise reproducible
        runs).
      precision: Keras policy of the model during training (PRECISIONS). "float32" (the paper's), or
        "mixed_bfloat16": convolutions compute in bfloat16, variables and every prediction, warp,
        cost volume, normalisation and loss stay in float32 (`model.layers.FLOAT32`). bfloat16 has
        float32's exponent range, so no loss scaling is needed; checkpoints are the same float32
        variables either way, so evaluation and export (which build the model in float32) read them
        unchanged. Mixed float16 would need dynamic loss scaling in the train step and is not
        offered.
      run_eagerly: run the train step eagerly (debugging) instead of as a `tf.function`.
      devices: devices of the MirroredStrategy; empty = every visible GPU, else the CPU.
      checkpoint_every: steps between checkpoints (also written at every epoch end and at the end).
      keep_checkpoints: checkpoints kept by the CheckpointManager.
      init_from: a run directory or checkpoint prefix whose MODEL weights start a new run
        (fine-tuning); ignored when the run directory has a checkpoint of its own.
      max_nonfinite_steps: consecutive non-finite steps (loss or gradient) that stop the run.
      log_every: steps between metrics.jsonl records and TensorBoard scalars.
      image_every: steps between TensorBoard image summaries; 0 disables them.
      progress: draw the console progress bar.
      collapse_warmup_steps: steps before the pose-collapse warning looks at the logged health
        measures (an untrained free pose head is order-blind; docs/DESIGN.md "Training health").
      collapse_translation: mean |t| per frame (model units) below which the pose counts as
        collapsing to zero motion. An untrained net gives 1e-3 to 6e-3 (antisymmetric head) or 1e-2
        to 4e-2 (free head; the pose head scales by 0.01), the demo learns about 2.5e-3; the default
        is a fifth of that.
      collapse_asymmetry: order asymmetry `|pose(a,b) + pose(b,a)| / |pose(a,b) - pose(b,a)|` above
        which the pose counts as order-blind (0 = a flip negates the pose, about 1 = unrelated
        poses).
      collapse_patience: consecutive logged steps that must agree before the warning (once per
        episode).
      collapse_flow_inside: share of pixels whose flow lands in the next frame (`flow_inside`) below
        which the flow counts as having left the frame.
      eval_every: steps between held-out evaluations (depth AbsRel, flow EPE, pose ATE) written to
        `RUN/eval_curve.jsonl` and drawn into `RUN/learning_curves.png`; 0 = none.
      eval_data_dir: the held-out set of `eval_every`, in the synthetic layout
        (`dfpnet-synth --seed=1`).
      eval_max_pairs: frame pairs scored per task and evaluation (pose: at least one 5-frame
        snippet).
    """

    # `from_dict` builds the nested loss config from its dict (`JsonConfig`).
    NESTED = {"loss": losses.LossConfig}

    epochs: int = 50
    batch_size: int = 16
    micro_batches: int = 1
    steps_per_epoch: int = 0
    max_steps: int = 0
    max_minutes: float = 0.0
    learning_rate: float = 5e-4
    lr_decay_rate: float = 0.9
    lr_warmup_steps: int = 0
    beta1: float = 0.9
    beta2: float = 0.999
    adam_epsilon: float = 1e-7
    weight_average: float = 0.0
    smoothness_start_fraction: float = 0.5
    occlusion_start_fraction: float = 0.5
    loss: losses.LossConfig = dataclasses.field(default_factory=losses.LossConfig)
    seed: int = 0
    deterministic: bool = False
    precision: str = "float32"
    run_eagerly: bool = False
    devices: Tuple[str, ...] = ()
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    init_from: str = ""
    max_nonfinite_steps: int = 10
    log_every: int = 50
    image_every: int = 1000
    progress: bool = True
    collapse_warmup_steps: int = 100
    collapse_translation: float = 5e-4
    collapse_asymmetry: float = 0.9
    collapse_patience: int = 3
    collapse_flow_inside: float = 0.5
    eval_every: int = 0
    eval_data_dir: str = ""
    eval_max_pairs: int = 8

    def __post_init__(self):
        check_finite_numbers(self)
        object.__setattr__(self, "devices", tuple(self.devices))
        if isinstance(self.loss, dict):
            object.__setattr__(self, "loss", losses.LossConfig(**self.loss))
        for name in (
            "epochs",
            "batch_size",
            "micro_batches",
            "checkpoint_every",
            "keep_checkpoints",
            "max_nonfinite_steps",
            "log_every",
            "collapse_patience",
            "eval_max_pairs",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1; received {getattr(self, name)}")
        for name in (
            "steps_per_epoch",
            "max_steps",
            "image_every",
            "max_minutes",
            "collapse_warmup_steps",
            "collapse_translation",
            "eval_every",
            "lr_warmup_steps",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0; received {getattr(self, name)}")
        if not self.learning_rate > 0 or not 0 < self.lr_decay_rate <= 1:
            raise ValueError(
                f"need learning_rate > 0 and 0 < lr_decay_rate <= 1; received {self.learning_rate}, "
                f"{self.lr_decay_rate}"
            )
        if not 0.0 <= self.weight_average < 1.0:
            raise ValueError(
                f"TrainConfig.weight_average must be in [0, 1) (0: no average); received {self.weight_average}"
            )
        for name in (
            "smoothness_start_fraction",
            "occlusion_start_fraction",
            "collapse_flow_inside",
        ):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]; received {getattr(self, name)}")
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"TrainConfig.precision must be one of {PRECISIONS}; received {self.precision!r}"
            )
        if not self.collapse_asymmetry > 0:
            raise ValueError(
                f"TrainConfig.collapse_asymmetry must be > 0; received {self.collapse_asymmetry}"
            )
        if self.eval_every and not self.eval_data_dir:
            raise ValueError(
                f"TrainConfig.eval_every={self.eval_every} needs eval_data_dir (a synthetic-layout held-out set, e.g. "
                "rendered by dfpnet-synth --seed=1); received none"
            )


def _parse_value(text: str, current: Any, field_type: Any, where: str) -> Any:
    """Parses `text` into the type of the field (bool, int, float, str, tuple)."""
    if isinstance(current, bool) or field_type is bool:
        lowered = text.strip().lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{where}: expected a boolean (true/false); received {text!r}")
    if isinstance(current, int) or field_type is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"{where}: expected an integer; received {text!r}") from None
    if isinstance(current, float) or field_type is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"{where}: expected a number; received {text!r}") from None
    if isinstance(current, (tuple, list)):
        text = text.strip()
        if text.startswith("["):
            items = json.loads(text)
        else:
            items = [item.strip() for item in text.split(",") if item.strip()]
        element = type(current[0]) if current else (str if "str" in str(field_type) else int)
        return tuple(_parse_value(str(item), element(), element, where) for item in items)
    return text


def apply_overrides(config, overrides: Iterable[str], section: str = "config"):
    """Returns a copy of a (frozen or not) dataclass with `field=value` overrides applied.

    Nested dataclass fields are addressed with dots (`loss.lambda_sd=0.5`). Values are parsed into
    the type of the field's current value. The checks of each dataclass (`__post_init__`) run once,
    after the last override, so that fields checked together (`eval_every` needs `eval_data_dir`)
    can come in any order.

    Args:
      config: a dataclass instance (TrainConfig, DFPNetConfig, DataConfig, ...).
      overrides: strings `field=value`.
      section: name used in error messages (`train`, `model`, `data`).

    Returns:
      a new instance of `type(config)`.

    Raises:
      ValueError: an override without `=`, or naming a field that does not exist, or a value of the
        wrong type.
    """
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--{section} override {item!r} is not of the form field=value")
        key, text = item.split("=", 1)
        config = _override(config, key.strip().split("."), text, f"--{section}={item}")
    return _checked(config)


def _override(config, path, text, where):
    fields = {f.name: f for f in dataclasses.fields(config)}
    name = path[0]
    if name not in fields:
        raise ValueError(
            f"{where}: {type(config).__name__} has no field {name!r}; fields are {sorted(fields)}"
        )
    current = getattr(config, name)
    if len(path) > 1:
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"{where}: {type(config).__name__}.{name} is not a nested config")
        value = _override(current, path[1:], text, where)
    else:
        hints = typing.get_type_hints(type(config))
        value = _parse_value(text, current, hints.get(name), where)
    # No `dataclasses.replace` here: it would check each intermediate config; `_checked` checks the
    # last.
    replaced = copy.copy(config)
    object.__setattr__(replaced, name, value)
    return replaced


def _checked(config):
    """Rebuilds a dataclass through its constructor, nested ones first, so that every
    `__post_init__` runs."""
    nested = {
        f.name: _checked(getattr(config, f.name))
        for f in dataclasses.fields(config)
        if dataclasses.is_dataclass(getattr(config, f.name))
    }
    return dataclasses.replace(config, **nested)


def write_run_config(run_dir: str, model_config, train_config: TrainConfig, data_config) -> str:
    """Writes `RUN/config.json` = {"model": ..., "train": ..., "data": ...}; returns its path."""
    os.makedirs(run_dir, exist_ok=True)
    path = os.path.join(run_dir, CONFIG_FILE)
    payload = {
        "model": model_config.to_dict(),
        "train": train_config.to_dict(),
        "data": data_config.to_dict() if data_config is not None else None,
    }
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(payload, f, indent=2, sort_keys=True)
    os.replace(tmp, path)  # never leave a half-written config behind
    return path


def read_run_config(run_dir: str) -> Dict[str, Any]:
    """Reads `RUN/config.json` as a dict of dicts.

    Raises:
      FileNotFoundError: naming the missing file.
      ValueError: the file is not JSON (named, with the parser's reason).
    """
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"{path} not found: expected the resolved configuration of a dfpnet-train run"
        )
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(
            f"{path} is not valid JSON ({error}); expected the configuration dfpnet-train " "writes"
        ) from error
