"""Training package: configs and overrides, schedules, reporting, checkpoint guards, the loop and
the CLI.

The multi-replica, multi-worker and kill -9 tests live in test_training_distributed.py and
test_training_resume.py (subprocesses).
"""

import dataclasses
import io
import json
import os
import subprocess
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np
import pytest
import tensorflow as tf
from support import training

from dfpnet_tf.model import DFPNetConfig, build_dfpnet, model_heads
from dfpnet_tf.training import checkpoint as checkpoint_lib
from dfpnet_tf.training import config as config_lib
from dfpnet_tf.training import loop, reporting
from dfpnet_tf.training import schedule as schedule_lib
from dfpnet_tf.training import strategy as strategy_lib

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


# ---------------------------------------------------------------------------------------------- configs


def test_train_config_defaults_follow_the_paper():
    c = config_lib.TrainConfig()
    assert (c.batch_size, c.epochs, c.learning_rate, c.lr_decay_rate, c.beta1, c.beta2) == (
        16,
        50,
        5e-4,
        0.9,
        0.9,
        0.999,
    )
    assert c.smoothness_start_fraction == 0.5
    assert (c.loss.lambda_vs, c.loss.lambda_ir, c.loss.lambda_p, c.loss.lambda_sd) == (
        1.0,
        1.0,
        1.0,
        1.0,
    )
    assert (c.loss.alpha, c.loss.beta, c.loss.epsilon) == (0.45, 1.0, 1e-7)


def test_overrides_parse_types_and_nested_fields():
    c = config_lib.apply_overrides(
        config_lib.TrainConfig(),
        [
            "epochs=3",
            "learning_rate=1e-3",
            "deterministic=true",
            "devices=/cpu:0,/cpu:1",
            "loss.lambda_occ=0.25",
            "loss.loss_levels=0,2",
            "init_from=runs/a",
        ],
        "train",
    )
    assert c.epochs == 3 and c.learning_rate == 1e-3 and c.deterministic is True
    assert c.devices == ("/cpu:0", "/cpu:1")
    assert c.loss.lambda_occ == 0.25 and c.loss.loss_levels == (0, 2)
    assert c.init_from == "runs/a"
    m = config_lib.apply_overrides(
        DFPNetConfig.tiny(), ["dropout_rate=0", "encoder_widths=8,8,16,16,32"], "model"
    )
    assert m.dropout_rate == 0.0 and m.encoder_widths == (8, 8, 16, 16, 32)
    assert config_lib.TrainConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c


@pytest.mark.parametrize(
    "override, message",
    [
        ("epochs", "field=value"),
        ("epoch=3", "no field 'epoch'"),
        ("epochs=three", "expected an integer"),
        ("deterministic=maybe", "expected a boolean"),
        ("epochs=0", "epochs must be >= 1"),
        ("loss.lambda_vs=-1", "lambda_vs must be >= 0"),
        (
            "precision=mixed_float16",
            r"precision must be one of \('float32', 'mixed_bfloat16'\); received 'mixed_float16'",
        ),
    ],
)
def test_bad_overrides_name_the_problem(override, message):
    with pytest.raises(ValueError, match=message):
        config_lib.apply_overrides(config_lib.TrainConfig(), [override], "train")


def test_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown TrainConfig keys"):
        config_lib.TrainConfig.from_dict({"epochz": 1})


def test_learning_rate_decays_by_0_9_per_epoch():
    schedule = schedule_lib.learning_rate_schedule(config_lib.TrainConfig(), steps_per_epoch=10)
    got = [float(schedule(s)) for s in (0, 9, 10, 19, 20, 495)]
    np.testing.assert_allclose(
        got, [5e-4, 5e-4, 4.5e-4, 4.5e-4, 4.05e-4, 5e-4 * 0.9**49], rtol=1e-5
    )


def test_learning_rate_warmup_ramps_linearly_then_follows_the_decay():
    config = config_lib.TrainConfig(learning_rate=2e-3, lr_warmup_steps=4)
    schedule = schedule_lib.learning_rate_schedule(config, steps_per_epoch=10)
    got = [float(schedule(s)) for s in (0, 1, 2, 3, 9, 10, 25)]
    np.testing.assert_allclose(
        got, [5e-4, 1e-3, 1.5e-3, 2e-3, 2e-3, 1.8e-3, 2e-3 * 0.9**2], rtol=1e-5
    )
    # Adam's first two updates move a weight by about the rate whatever the gradient (m / sqrt(v) =
    # 1 for a constant gradient): by the warmed-up 5e-4 and 1e-3, not by 2e-3.
    optimizer = tf.keras.optimizers.Adam(schedule)
    variable = tf.Variable(1.0)
    optimizer.apply_gradients([(tf.constant(3.0), variable)])
    np.testing.assert_allclose(float(variable), 1.0 - 5e-4, rtol=1e-6)
    optimizer.apply_gradients([(tf.constant(3.0), variable)])
    np.testing.assert_allclose(float(variable), 1.0 - 1.5e-3, rtol=1e-6)
    assert config_lib.TrainConfig().lr_warmup_steps == 0  # the paper has none
    with pytest.raises(ValueError, match="lr_warmup_steps must be >= 0; received -1"):
        config_lib.TrainConfig(lr_warmup_steps=-1)
    with pytest.raises(ValueError, match=r"collapse_flow_inside must be in \[0, 1\]; received 2"):
        config_lib.TrainConfig(collapse_flow_inside=2.0)


def test_lambda_sd_schedule_of_a_50_epoch_run():
    weights = [float(schedule_lib.smoothness_weight(e, 50)) for e in range(50)]
    assert weights == [0.0] * 25 + [1.0] * 25


def test_no_tf_config_means_mirrored(monkeypatch):
    monkeypatch.delenv("TF_CONFIG", raising=False)
    assert strategy_lib.cluster_spec_from_env() is None
    monkeypatch.setenv("TF_CONFIG", "{not json")
    with pytest.raises(ValueError, match="TF_CONFIG is not valid JSON"):
        strategy_lib.cluster_spec_from_env()
    monkeypatch.setenv(
        "TF_CONFIG",
        json.dumps({"cluster": {"worker": ["a:1", "b:2"]}, "task": {"type": "worker", "index": 1}}),
    )
    assert strategy_lib.cluster_spec_from_env()["task"]["index"] == 1


# -------------------------------------------------------------------------------------------- reporting


def test_progress_bar_line_has_counts_and_eta():
    bar = reporting.ProgressBar(total=100, start=0, stream=io.StringIO(), width=10)
    line = bar.line(0, {"loss": 0.5})
    assert line.startswith("step 0/100 [>") and "ETA ?" in line and "loss 0.5" in line
    bar._t0 -= 10.0  # 10 s elapsed, 20 steps done: 2 step/s, 80 steps left = 40 s
    line = bar.line(20, {})
    assert (
        "[==>       ]" in line and " 20%" in line and "2.00 step/s" in line and "ETA 0:40" in line
    )


def test_metrics_log_drops_records_beyond_the_resume_step(tmp_path):
    log = reporting.MetricsLog(str(tmp_path))
    for step in range(1, 7):
        log.write({"step": step, "epoch": 0, "loss": 1.0 / step})
    with open(log.path, "a", encoding="utf-8") as f:
        f.write('{"step": 7, "lo')  # a line cut short by kill -9
    reporting.MetricsLog(str(tmp_path), resume_step=4).write({"step": 5, "epoch": 0, "loss": 0.0})
    assert [r["step"] for r in reporting.read_metrics(str(tmp_path))] == [1, 2, 3, 4, 5]


# ------------------------------------------------------------------------------------------ checkpoints


def test_checkpoint_with_non_finite_weights_is_never_written(tmp_path):
    model, optimizer = training.small_dense_model()
    step, epoch = tf.Variable(3, dtype=tf.int64), tf.Variable(0, dtype=tf.int64)
    iterator = iter(tf.data.Dataset.range(10))
    keeper = checkpoint_lib.RunCheckpoints(str(tmp_path), model, optimizer, step, epoch, iterator)
    assert keeper.save() is not None
    step.assign(4)
    model.weights[0].assign(tf.fill(model.weights[0].shape, np.nan))
    assert keeper.save() is None
    assert checkpoint_lib.latest_checkpoint(str(tmp_path)).endswith("ckpt-3")
    # The finite checkpoint restores everything, iterator position included.
    next(iterator), next(iterator)
    fresh_model, fresh_optimizer = training.small_dense_model()
    fresh_step, fresh_epoch = tf.Variable(0, dtype=tf.int64), tf.Variable(0, dtype=tf.int64)
    fresh_iterator = iter(tf.data.Dataset.range(10))
    restorer = checkpoint_lib.RunCheckpoints(
        str(tmp_path), fresh_model, fresh_optimizer, fresh_step, fresh_epoch, fresh_iterator
    )
    assert restorer.restore_latest().endswith("ckpt-3")
    assert int(fresh_step.numpy()) == 3 and int(next(fresh_iterator)) == 0
    assert np.all(np.isfinite(fresh_model.weights[0].numpy()))


def test_checkpoints_of_a_relative_run_directory_are_found(tmp_path, monkeypatch):
    """`make demo` trains into the relative demo_out/run: the prefixes must name files that
    exist."""
    monkeypatch.chdir(tmp_path)
    model, optimizer = training.small_dense_model()
    step, epoch = tf.Variable(7, dtype=tf.int64), tf.Variable(0, dtype=tf.int64)
    directory = os.path.join("demo_out", "run", "checkpoints")
    checkpoint_lib.RunCheckpoints(
        os.path.join("demo_out", "run"),
        model,
        optimizer,
        step,
        epoch,
        iter(tf.data.Dataset.range(3)),
    ).save()
    prefixes = checkpoint_lib.checkpoint_prefixes(directory)
    assert prefixes == [os.path.join(directory, "ckpt-7")]
    assert os.path.exists(prefixes[0] + ".index")


@pytest.mark.slow
def test_load_model_from_run_restores_the_weights(tmp_path):
    model_config = training.tiny_model_config()
    model = build_dfpnet(model_config)
    optimizer = tf.keras.optimizers.Adam(1e-3)
    optimizer.build(model.trainable_variables)
    config_lib.write_run_config(str(tmp_path), model_config, config_lib.TrainConfig(), None)
    step, epoch = tf.Variable(5, dtype=tf.int64), tf.Variable(1, dtype=tf.int64)
    checkpoint_lib.RunCheckpoints(
        str(tmp_path), model, optimizer, step, epoch, iter(tf.data.Dataset.range(3))
    ).save()
    loaded = checkpoint_lib.load_model_from_run(str(tmp_path))
    for a, b in zip(model.weights, loaded.weights):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    depth_only = checkpoint_lib.load_model_from_run(str(tmp_path), heads=("depth",))
    assert model_heads(depth_only) == ("depth",)


def test_load_model_from_run_without_checkpoint_fails_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        checkpoint_lib.load_model_from_run(str(tmp_path))
    config_lib.write_run_config(
        str(tmp_path), training.tiny_model_config(), config_lib.TrainConfig(), None
    )
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        checkpoint_lib.load_model_from_run(str(tmp_path))


# ------------------------------------------------------------------------------------------- the window


def test_window_left_draws_aligned_windows_inside_the_frame():
    from dfpnet_tf import losses
    from dfpnet_tf.training import step as step_lib

    config = losses.LossConfig(crop_width=256, loss_levels=(0, 1, 2, 3))

    def lefts(seed, replica=0):
        return [int(step_lib.window_left(320, config, i, seed, replica)) for i in range(120)]

    # Multiples of 2^3 (the coarsest level) from 0 to 320 - 256, all of them drawn; the same for
    # the same step and seed, other windows for another seed or replica.
    assert set(lefts(0)) == set(range(0, 65, 8))
    assert lefts(0) == lefts(0)
    assert lefts(0) != lefts(1) and lefts(0) != lefts(0, replica=1)
    assert step_lib.window_left(320, losses.LossConfig(), 0, 0) is None
    with pytest.raises(ValueError, match="crop_width=352 does not fit in frames 320 pixels wide"):
        step_lib.window_left(320, losses.LossConfig(crop_width=352), 0, 0)


def _one_step_with_a_window(config):
    """One distributed step (learning rate 0) of a tiny model on two 32x96 pairs, seed 3: the model,
    the step's logs, the frames, K, the weights and the step's window column."""
    from dfpnet_tf import losses
    from dfpnet_tf.training import step as step_lib

    images = training.smooth_pairs(2, height=32, width=96, seed=4)
    K = training.intrinsics(2, 32, 96)
    weights = losses.default_weights(config)
    strategy = tf.distribute.MirroredStrategy(["/cpu:0"])
    with strategy.scope():
        model = build_dfpnet(training.tiny_model_config())
        optimizer = tf.keras.optimizers.SGD(learning_rate=0.0)
        optimizer.build(model.trainable_variables)
    step_fn = step_lib.make_distributed_step(
        strategy, model, optimizer, config, global_batch_size=2, seed=3
    )
    logs = step_fn(iter(training.pair_dataset(images, 2)), weights)
    left = step_lib.window_left(96, config, 0, seed=3)
    return model, logs, tf.constant(images), K, weights, left


@pytest.mark.slow
def test_a_step_with_a_window_feeds_it_to_the_model_and_warps_into_the_whole_frames():
    from dfpnet_tf import losses
    from dfpnet_tf.training import step as step_lib

    config = losses.LossConfig(crop_width=64, loss_levels=(0, 1))
    model, logs, frames, K, weights, left = _one_step_with_a_window(config)
    assert int(left) > 0

    def loss(inputs, at):
        forward, backward = step_lib.forward_two_passes(model, inputs, training=True)
        return float(
            tf.reduce_mean(
                losses.dfpnet_objective(frames, K, forward, backward, config, weights, at)[0]
            )
        )

    expected = loss(frames[:, :, left : left + 64], left)
    np.testing.assert_allclose(float(logs["loss"]), expected, rtol=1e-5)
    # The window at column 0 is another loss: the step used the drawn window.
    assert abs(loss(frames[:, :, :64], tf.constant(0)) - expected) > 1e-4


@pytest.mark.slow
def test_a_step_with_self_supervision_takes_its_targets_from_the_whole_frames():
    from dfpnet_tf import losses
    from dfpnet_tf.training import step as step_lib

    config = losses.LossConfig(crop_width=64, loss_levels=(0,), lambda_ss=0.5)
    model, logs, frames, K, weights, left = _one_step_with_a_window(config)
    forward, backward = step_lib.forward_two_passes(
        model, frames[:, :, left : left + 64], training=True
    )
    teacher = step_lib.forward_two_passes(model, frames, training=False)
    _, terms, _ = losses.dfpnet_objective(
        frames, K, forward, backward, config, weights, left, tuple(t["flow"] for t in teacher)
    )
    assert float(logs["ss"]) > 0.0
    np.testing.assert_allclose(float(logs["ss"]), float(tf.reduce_mean(terms["ss"])), rtol=1e-4)


# ------------------------------------------------------------------------------------------------ loop


@pytest.mark.slow
def test_short_run_learns(tmp_path, smooth_pairs):
    images = smooth_pairs
    train_config = config_lib.TrainConfig(
        epochs=1,
        batch_size=2,
        steps_per_epoch=40,
        log_every=4,
        image_every=20,
        checkpoint_every=1000,
        progress=False,
    )
    result = loop.train(
        str(tmp_path),
        training.tiny_model_config(),
        train_config,
        dataset=training.pair_dataset(images, 2),
    )
    records = reporting.read_metrics(str(tmp_path))
    assert [r["step"] for r in records] == list(range(4, 41, 4))
    first, last = records[0], records[-1]
    assert last["loss"] < 0.75 * first["loss"], (first, last)
    # Not only the occlusion head: the photometric terms fall too.
    assert last["vs"] + last["ir"] < 0.85 * (first["vs"] + first["ir"]), (first, last)
    assert result.step == 40 and checkpoint_lib.latest_checkpoint(str(tmp_path)).endswith("ckpt-40")
    assert os.listdir(tmp_path / "tensorboard")
    assert json.loads((tmp_path / "config.json").read_text())["train"]["steps_per_epoch"] == 40


@pytest.mark.slow
def test_mixed_bfloat16_run_learns_and_its_checkpoint_loads_in_float32(tmp_path, smooth_pairs):
    """TrainConfig.precision: the run trains with bfloat16 convolutions, its checkpoint holds
    float32 variables, and the model the evaluation tools load from it (float32 throughout) predicts
    what the training model predicts, up to bfloat16 rounding."""
    images = smooth_pairs
    train_config = config_lib.TrainConfig(
        epochs=1,
        batch_size=2,
        steps_per_epoch=40,
        log_every=4,
        image_every=0,
        checkpoint_every=1000,
        progress=False,
        precision="mixed_bfloat16",
    )
    result = loop.train(
        str(tmp_path),
        training.tiny_model_config(),
        train_config,
        dataset=training.pair_dataset(images, 2),
    )
    assert (
        tf.keras.mixed_precision.global_policy().name == "float32"
    )  # the run leaves the policy as it was
    records = reporting.read_metrics(str(tmp_path))
    first, last = records[0], records[-1]
    assert all(np.isfinite(r["loss"]) for r in records)
    assert last["loss"] < 0.75 * first["loss"], (first, last)
    assert result.step == 40
    loaded = checkpoint_lib.load_model_from_run(str(tmp_path))
    assert {v.dtype.name for v in loaded.variables} == {"float32"}
    assert all(
        layer.compute_dtype == "float32"
        for layer in loaded.submodules
        if hasattr(layer, "compute_dtype")
    )
    mixed = build_dfpnet(training.tiny_model_config(), precision="mixed_bfloat16")
    mixed.set_weights(loaded.get_weights())
    frames = images[:1]
    exact, rounded = loaded(frames, training=False), mixed(frames, training=False)
    for key in ("depth", "flow", "pose"):  # bounds as in test_model's mixed-precision test
        a, b = exact[key].numpy(), rounded[key].numpy()
        assert float(np.abs(a - b).mean() / np.abs(a).mean()) <= 0.1, key


def test_time_budget_stops_with_a_checkpoint_and_the_same_command_resumes(tmp_path):
    images = training.smooth_pairs(2, seed=3)
    budget = config_lib.TrainConfig(
        epochs=1,
        batch_size=2,
        steps_per_epoch=6,
        log_every=1,
        image_every=0,
        checkpoint_every=1000,
        progress=False,
        max_minutes=1e-6,  # runs out during the first step
    )
    result = loop.train(
        str(tmp_path),
        training.tiny_model_config(),
        budget,
        dataset=training.pair_dataset(images, 2),
    )
    assert result.out_of_time and result.step == 1
    assert checkpoint_lib.latest_checkpoint(str(tmp_path)).endswith("ckpt-1")
    unbounded = dataclasses.replace(budget, max_minutes=0.0)
    result = loop.train(
        str(tmp_path),
        training.tiny_model_config(),
        unbounded,
        dataset=training.pair_dataset(images, 2),
    )
    assert not result.out_of_time and (result.resumed_from, result.step) == (1, 6)


def test_time_budget_is_refused_under_multi_worker(monkeypatch, tmp_path):
    budget = config_lib.TrainConfig(
        epochs=1, batch_size=2, steps_per_epoch=2, max_minutes=5.0, progress=False
    )
    monkeypatch.setattr(
        tf.distribute, "MultiWorkerMirroredStrategy", type(tf.distribute.get_strategy())
    )
    with pytest.raises(
        ValueError, match="max_minutes=5.0 cannot be used with MultiWorkerMirroredStrategy"
    ):
        loop.train(
            str(tmp_path),
            training.tiny_model_config(),
            budget,
            dataset=training.pair_dataset(training.smooth_pairs(2, seed=3), 2),
            strategy=tf.distribute.get_strategy(),
        )


@pytest.mark.slow
def test_nan_batch_is_skipped_and_a_streak_stops_the_run(tmp_path):
    images = training.smooth_pairs(8, seed=2)
    images[0:2, 5, 5, 0] = np.nan  # batch 1: NaN
    images[4:8, 0, 0, 1] = np.nan  # batches 3 and 4: NaN
    train_config = config_lib.TrainConfig(
        epochs=1,
        batch_size=2,
        steps_per_epoch=8,
        log_every=1,
        image_every=0,
        max_nonfinite_steps=2,
        checkpoint_every=2,
        progress=False,
    )
    with pytest.raises(loop.NonFiniteLossError, match="stopping at step 4: 2 consecutive steps"):
        loop.train(
            str(tmp_path),
            training.tiny_model_config(),
            train_config,
            dataset=training.pair_dataset(images, 2),
        )
    records = reporting.read_metrics(str(tmp_path))
    assert [r["nonfinite_skipped"] for r in records] == [1, 1, 2]
    assert np.isfinite(records[1]["loss"])
    # The weights stayed finite throughout (skipped updates): the checkpoint of step 2 holds them.
    assert checkpoint_lib.latest_checkpoint(str(tmp_path)).endswith("ckpt-2")
    model = checkpoint_lib.load_model_from_run(str(tmp_path))
    assert all(np.all(np.isfinite(w.numpy())) for w in model.weights)


@pytest.mark.slow
def test_cli_smoke_flagfile_writes_a_run(tmp_path):
    run_dir = tmp_path / "smoke"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfpnet_tf.training.cli",
            "--flagfile=experiments/smoke.cfg",
            f"--run_dir={run_dir}",
        ],
        cwd=ROOT,
        env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    resolved = json.loads((run_dir / "config.json").read_text())
    assert resolved["data"]["height"] == 64 and resolved["train"]["epochs"] == 2
    assert resolved["model"] == DFPNetConfig.tiny().to_dict()
    records = reporting.read_metrics(str(run_dir))
    assert records[-1]["step"] == 12 and records[-1]["epoch"] == 2
    for key in (
        "loss",
        "vs",
        "ir",
        "sd",
        "p",
        "occ",
        "lr",
        "lambda_sd",
        "occlusion_weight",
        "grad_norm",
        "steps_per_sec",
    ):
        assert np.isfinite(records[-1][key]), key
    assert [r["lambda_sd"] for r in records if r["step"] <= 6] == [0.0] * 3
    assert records[-1]["lambda_sd"] == 1.0
    assert checkpoint_lib.latest_checkpoint(str(run_dir)).endswith("ckpt-12")
    assert "ETA" in proc.stderr


@pytest.mark.slow
def test_cli_rejects_a_bad_override(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfpnet_tf.training.cli",
            f"--run_dir={tmp_path}",
            "--train=epochz=3",
        ],
        cwd=ROOT,
        env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode != 0
    assert "no field 'epochz'" in proc.stderr
