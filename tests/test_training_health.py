"""Training health: the four measures with exact answers, the pose-collapse detector, the held-out
learning curves (eval_curve.jsonl, learning_curves.png), their configuration, and a short run that
reports them all.
"""

import io
import json
import logging
import math
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import cv2
import numpy as np
import pytest
import tensorflow as tf
from support import training

from data_pipeline.synth import dataset as synth
from dfpnet_tf.training import config as config_lib
from dfpnet_tf.training import curves, health, loop, reporting

H, W = 16, 24


def _intrinsics():
    return np.array(
        [[[20.0, 0.0, (W - 1) / 2], [0.0, 20.0, (H - 1) / 2], [0.0, 0.0, 1.0]]], np.float32
    )


def _texture(seed=0):
    return np.random.default_rng(seed).uniform(0.0, 1.0, (1, H, W, 1)).astype(np.float32)


# ------------------------------------------------------------------------------------------- measures


def test_translation_magnitude_is_the_norm_of_t():
    pose = np.array([[3.0, 4.0, 0.0, 9.0, 9.0, 9.0], [0.0, 0.0, -2.0, 0.0, 0.0, 0.0]], np.float32)
    np.testing.assert_allclose(health.translation_magnitude(pose).numpy(), [5.0, 2.0])


def test_order_asymmetry_exact_cases():
    a = np.array([[0.01, -0.02, 0.03, 0.001, 0.002, -0.003]], np.float32)
    # The flip negates the pose: perfectly order-aware.
    assert health.order_asymmetry(a, -a).numpy()[0] == 0.0
    # The same pose for both orders: |2a| / epsilon, large.
    expected = 2.0 * np.linalg.norm(a) / health.ASYMMETRY_EPSILON
    np.testing.assert_allclose(health.order_asymmetry(a, a).numpy(), [expected], rtol=1e-5)
    assert expected > 1e4
    # Orthogonal poses of equal length: |a + b| = |a - b|, so about 1.
    e1, e2 = np.eye(6, dtype=np.float32)[None, 0], np.eye(6, dtype=np.float32)[None, 1]
    np.testing.assert_allclose(health.order_asymmetry(e1, e2).numpy(), [1.0], rtol=1e-5)
    # Two zero poses carry no order information and do not count as order-blind.
    assert health.order_asymmetry(np.zeros((1, 6)), np.zeros((1, 6))).numpy()[0] == 0.0
    with pytest.raises(ValueError, match=r"pose_backward must have shape \[B, 6\]"):
        health.order_asymmetry(a, np.zeros((1, 3)))


def test_static_share_counts_valid_pixels_where_the_unwarped_source_is_closer():
    target = np.zeros((1, 2, 2, 1), np.float32)
    source = np.full((1, 2, 2, 1), 0.5, np.float32)
    warped = np.array([0.0, 1.0, 0.2, 0.7], np.float32).reshape(1, 2, 2, 1)
    # |I_t - I_s| = 0.5 beats |I_t - warped| at the pixels 1.0 and 0.7: two of four.
    np.testing.assert_allclose(
        health.static_share(target, source, warped, np.ones((1, 2, 2, 1))).numpy(), [0.5]
    )
    valid = np.array([1.0, 1.0, 1.0, 0.0], np.float32).reshape(1, 2, 2, 1)
    np.testing.assert_allclose(
        health.static_share(target, source, warped, valid).numpy(), [1.0 / 3.0], rtol=1e-6
    )
    assert health.static_share(target, source, warped, np.zeros((1, 2, 2, 1))).numpy()[0] == 0.0
    # A perfect warp beats staying still wherever the unwarped source differs: 0.
    assert health.static_share(target, source, target, np.ones((1, 2, 2, 1))).numpy()[0] == 0.0


def test_disparity_spread_exact_cases():
    assert health.disparity_spread(np.full((2, 4, 4, 1), 3.0, np.float32)).numpy().tolist() == [
        0.0,
        0.0,
    ]
    two_valued = np.ones((1, 4, 4, 1), np.float32)
    two_valued[:, :2] = 3.0  # mean 2, std 1
    np.testing.assert_allclose(health.disparity_spread(two_valued).numpy(), [0.5], rtol=1e-6)


def test_flow_inside_share_exact_cases():
    flow = np.zeros((2, 4, 5, 2), np.float32)
    flow[1, ..., 0] = 2.0  # 2 px to the right: the last two of five columns land outside
    np.testing.assert_allclose(health.flow_inside_share(flow).numpy(), [1.0, 3.0 / 5.0])
    flow[1, ..., 0] = 0.0
    flow[1, :1, :, 1] = -0.5  # the top row points half a pixel above the first pixel centre
    np.testing.assert_allclose(health.flow_inside_share(flow).numpy(), [1.0, 3.0 / 4.0])
    # Out of the frame everywhere, or not finite: nothing left for L_ir.
    np.testing.assert_array_equal(
        health.flow_inside_share(np.full((1, 4, 5, 2), 100.0, np.float32)).numpy(), [0.0]
    )
    np.testing.assert_array_equal(
        health.flow_inside_share(np.full((1, 4, 5, 2), np.nan, np.float32)).numpy(), [0.0]
    )
    with pytest.raises(
        ValueError, match=r"flow must have shape \[B, H, W, 2\]; received shape \[1, 4, 5, 3\]"
    ):
        health.flow_inside_share(np.zeros((1, 4, 5, 3), np.float32))


def _passes(pose, depth=10.0, disparity=None):
    pose = tf.constant([pose], tf.float32)
    forward = {
        "pose": pose,
        "depth": tf.fill([1, H, W, 1], depth),
        "disparity": tf.fill([1, H, W, 1], 1.0 / depth) if disparity is None else disparity,
        "flow": tf.zeros([1, H, W, 2]),
    }
    return forward, {"pose": -pose}


def test_health_terms_of_an_exact_rigid_motion():
    # A plane at depth 10 moved by tx = 1 shifts every pixel by fx tx / Z = 2 px
    # (tests/test_losses.py): the source is the target shifted by 2 columns, so the depth + pose
    # warp is exact.
    target = _texture()
    source = np.zeros_like(target)
    source[:, :, 2:] = target[:, :, :-2]
    frames = np.concatenate([target, source], axis=-1)
    forward, backward = _passes([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    values = {
        k: v.numpy()
        for k, v in health.health_terms(frames, _intrinsics(), forward, backward).items()
    }
    assert set(values) == set(health.KEYS)
    np.testing.assert_allclose(values["trans_mag"], [1.0])
    assert values["pose_asym"][0] == 0.0
    np.testing.assert_allclose(
        values["disp_spread"], [0.0], atol=1e-6
    )  # a constant 0.1 map, up to round-off
    assert values["static_share"][0] == 0.0
    assert values["flow_inside"][0] == 1.0  # a zero flow stays in the frame
    # A static scene (the source is the target) with the same predicted motion: staying still wins
    # at every valid pixel.
    static = np.concatenate([target, target], axis=-1)
    share = health.health_terms(static, _intrinsics(), forward, backward)["static_share"].numpy()
    assert share[0] == 1.0
    # The measures carry no gradient into the network.
    pose = tf.Variable([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    with tf.GradientTape() as tape:
        forward = {
            "pose": pose,
            "depth": tf.fill([1, H, W, 1], 10.0),
            "disparity": tf.fill([1, H, W, 1], 0.1),
            "flow": tf.zeros([1, H, W, 2]),
        }
        total = tf.add_n(
            [
                tf.reduce_sum(v)
                for v in health.health_terms(
                    frames, _intrinsics(), forward, {"pose": -pose}
                ).values()
            ]
        )
    assert tape.gradient(total, pose) is None


# ------------------------------------------------------------------------------------ collapse warning


def _detector(**overrides):
    arguments = dict(warmup_steps=100, min_translation=5e-4, max_asymmetry=0.9, patience=3)
    arguments.update(overrides)
    return health.CollapseDetector(**arguments)


def _feed(detector, history):
    """(step, trans_mag, pose_asym) readings -> {step: warning} of the readings that warned."""
    warnings = {}
    for step, trans_mag, pose_asym in history:
        message = detector.update(step, {"trans_mag": trans_mag, "pose_asym": pose_asym})
        if message is not None:
            warnings[step] = message
    return warnings


def test_collapse_warning_fires_once_per_episode_of_zero_motion():
    zero_motion = [(step, 2e-4, 0.97) for step in range(50, 401, 50)]
    warnings = _feed(_detector(), zero_motion)
    # Readings at or before the warm-up (50, 100) do not count; 150, 200, 250 make the first
    # episode.
    assert list(warnings) == [250]
    message = warnings[250]
    assert (
        "pose collapsing toward zero motion: mean |t| 2.0e-04 per frame over steps 150-250"
        in message
    )
    assert "the order asymmetry is 0.97 (order-blind)" in message
    assert message.endswith("see docs/DESIGN.md 'Training health'") and "\n" not in message
    # A healthy reading ends the episode; the next collapse is a new one.
    detector = _detector()
    history = (
        zero_motion[:5] + [(300, 3e-3, 0.0)] + [(step, 1e-4, 0.0) for step in (350, 400, 450, 500)]
    )
    assert list(_feed(detector, history)) == [250, 450]


def test_collapse_warning_names_an_order_blind_pose():
    warnings = _feed(_detector(), [(step, 0.02, 5.0) for step in range(150, 301, 50)])
    assert list(warnings) == [250]
    assert (
        warnings[250].startswith("pose order-blind: the order asymmetry")
        and "is 5 over steps 150-250" in warnings[250]
    )
    assert "mean |t| 2.0e-02 per frame" in warnings[250]


def test_flow_warning_fires_once_per_episode_of_a_flow_outside_the_frame():
    detector = _detector()
    warnings = {}
    # A healthy pose throughout; the flow leaves the frame from step 150 on, comes back at 350,
    # leaves at 400.
    inside = {150: 0.1, 200: 0.0, 250: 0.0, 300: 0.0, 350: 0.9, 400: 0.2, 450: 0.2, 500: 0.2}
    for step in range(50, 501, 50):
        message = detector.update(
            step, {"trans_mag": 3e-3, "pose_asym": 0.0, "flow_inside": inside.get(step, 1.0)}
        )
        if message is not None:
            warnings[step] = message
    assert list(warnings) == [250, 500]
    assert warnings[250].startswith(
        "flow leaving the frame: only 3.3% of the pixels land inside the next frame "
        "over steps 150-250 (below collapse_flow_inside=0.5)"
    )
    assert "lr_warmup_steps" in warnings[250] and warnings[250].endswith(
        "see docs/DESIGN.md 'Training health'"
    )
    # Both at once: one line with both warnings.
    detector = _detector(warmup_steps=0, patience=1)
    both = detector.update(1, {"trans_mag": 1e-5, "pose_asym": 0.0, "flow_inside": 0.0})
    assert (
        both.startswith("pose collapsing toward zero motion") and "; flow leaving the frame" in both
    )
    with pytest.raises(
        ValueError, match="0 <= min_flow_inside <= 1; received 100, 0.0005, 0.9, 3, 1.5"
    ):
        _detector(min_flow_inside=1.5)


def test_no_collapse_warning_on_a_healthy_history():
    rng = np.random.default_rng(0)
    healthy = [
        (step, float(rng.uniform(1.5e-3, 4e-3)), float(rng.uniform(0.0, 0.3)))
        for step in range(50, 5001, 50)
    ]
    assert _feed(_detector(), healthy) == {}
    # Mixed evidence is not a collapse: a low translation at one reading, order-blind at another.
    assert (
        _feed(
            _detector(warmup_steps=0, patience=2), [(1, 1e-4, 0.0), (2, 3e-3, 5.0), (3, 1e-4, 0.0)]
        )
        == {}
    )
    with pytest.raises(ValueError, match="patience >= 1"):
        _detector(patience=0)


# --------------------------------------------------------------------------------------------- config


def test_eval_every_without_eval_data_dir_is_a_config_error():
    with pytest.raises(ValueError, match="eval_every=5 needs eval_data_dir") as error:
        config_lib.TrainConfig(eval_every=5)
    assert "\n" not in str(error.value)
    with pytest.raises(ValueError, match="eval_every=5 needs eval_data_dir"):
        config_lib.apply_overrides(config_lib.TrainConfig(), ["eval_every=5"], "train")
    # Fields checked together can be given in either order.
    for overrides in (
        ["eval_every=5", "eval_data_dir=held_out"],
        ["eval_data_dir=held_out", "eval_every=5"],
    ):
        c = config_lib.apply_overrides(config_lib.TrainConfig(), overrides, "train")
        assert (c.eval_every, c.eval_data_dir) == (5, "held_out")
    for override, message in (
        ("eval_max_pairs=0", "eval_max_pairs must be >= 1"),
        ("collapse_patience=0", "collapse_patience must be >= 1"),
        ("collapse_translation=-1", "collapse_translation must be >= 0"),
        ("collapse_asymmetry=0", "collapse_asymmetry must be > 0"),
    ):
        with pytest.raises(ValueError, match=message):
            config_lib.apply_overrides(config_lib.TrainConfig(), [override], "train")
    c = config_lib.TrainConfig()
    assert (c.eval_every, c.eval_max_pairs, c.collapse_warmup_steps, c.collapse_patience) == (
        0,
        8,
        100,
        3,
    )
    assert config_lib.TrainConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_missing_eval_data_dir_fails_before_anything_is_written(tmp_path):
    run_dir = tmp_path / "run"
    train_config = config_lib.TrainConfig(
        epochs=1,
        batch_size=2,
        steps_per_epoch=2,
        progress=False,
        eval_every=1,
        eval_data_dir=str(tmp_path / "nowhere"),
    )
    with pytest.raises(FileNotFoundError, match="eval_data_dir .*nowhere' does not exist"):
        loop.train(
            str(run_dir),
            training.tiny_model_config(),
            train_config,
            dataset=training.pair_dataset(training.smooth_pairs(2, seed=3), 2),
        )
    assert not run_dir.exists()


def test_progress_message_stands_on_its_own_line_over_the_bar():
    stream = io.StringIO()
    bar = reporting.ProgressBar(total=10, stream=stream, width=10)
    bar.update(3, {"loss": 0.5, "|t|": 2e-3})
    drawn = stream.getvalue()
    assert drawn.endswith("loss 0.5 |t| 0.002")
    bar.message("step 3: short")
    # The text covers the whole bar (no bar characters left behind it) and ends its line.
    assert stream.getvalue()[len(drawn) :] == "\r" + "step 3: short".ljust(len(drawn) - 1) + "\n"


# ----------------------------------------------------------------------------------- learning curves


@pytest.fixture(scope="module")
def held_out_dir(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("held_out"))
    synth.generate(root, 1, 6, 64, 64, seed=1)
    return root


def test_held_out_set_scores_ground_truth_as_perfect_and_baselines_as_not(held_out_dir):
    held_out = curves.HeldOutSet(held_out_dir, max_pairs=4)
    assert held_out.describe()["pairs"] == {"depth": 4, "flow": 4, "pose_frames": 5}
    # The ground truth as the prediction: each prediction must meet its own item.
    depths = [np.where(gt > 0, gt, 1.0) for _, _, gt, _ in held_out.depth]
    flows = [gt for _, _, gt, _, _ in held_out.flow]
    poses = held_out.pose_gt
    relative = np.stack([np.linalg.inv(poses[i + 1]) @ poses[i] for i in range(len(poses) - 1)])
    perfect = held_out.score(depths, flows, relative)
    assert (
        perfect["abs_rel"] < 1e-3 and perfect["epe"] < 1e-2 and perfect["ate_mean"] < 1e-9
    ), perfect
    baselines = held_out.baselines()
    assert set(baselines) == set(curves.METRICS)
    assert all(baselines[m] > 10 * perfect[m] + 1e-3 for m in curves.METRICS), (baselines, perfect)


def test_axis_ticks_are_round_and_cover_the_data():
    np.testing.assert_allclose(curves.axis_ticks(0.26, 0.37), [0.25, 0.30, 0.35, 0.40])
    assert curves.axis_ticks(0, 400, integer=True) == [0, 100, 200, 300, 400]
    assert curves.axis_ticks(0, 0, integer=True) == [0, 1]
    np.testing.assert_allclose(curves.axis_ticks(2.0, 2.0), [1.8, 1.9, 2.0, 2.1, 2.2], atol=1e-12)


def test_learning_curves_png_has_one_panel_per_metric(tmp_path):
    records = [
        {"step": 0, "abs_rel": 0.37, "epe": 7.4, "ate_mean": 0.38},
        {"step": 100, "abs_rel": 0.30, "epe": 3.0, "ate_mean": 0.10},
        {"step": 200, "abs_rel": 0.27, "epe": 2.4, "ate_mean": 0.07},
    ]
    baselines = {"abs_rel": 0.347, "epe": 3.23, "ate_mean": 0.348}
    path = str(tmp_path / curves.CURVES_FILE)
    curves.draw_learning_curves(records, baselines, path)
    image = cv2.imread(path)
    assert image is not None and image.shape == (curves.PANEL_HEIGHT, 3 * curves.PANEL_WIDTH, 3)
    for panel in range(3):
        part = image[:, panel * curves.PANEL_WIDTH : (panel + 1) * curves.PANEL_WIDTH].astype(int)
        for colour in (curves._CURVE, curves._BASELINE):
            assert np.any(np.abs(part - np.array(colour)).sum(axis=-1) < 30), (panel, colour)
    assert not os.path.exists(path + ".tmp.png")


# --------------------------------------------------------------------------------------- a short run


def _failing_third_call(score):
    """`HeldOutSet.score` whose third call (baselines, step 0, then the evaluation of step 3)
    fails."""
    calls = []

    def wrapper(held_out, *args):
        calls.append(None)
        if len(calls) == 3:
            raise RuntimeError("ground truth unreadable")
        return score(held_out, *args)

    return wrapper


@pytest.fixture(scope="module")
def short_run(tmp_path_factory, held_out_dir):
    """Six steps of the tiny model with logs every 2 steps, held-out evaluations every 3 and a
    collapse threshold every pose falls below, so that the warning must fire (once)."""
    run_dir = str(tmp_path_factory.mktemp("run"))
    train_config = config_lib.TrainConfig(
        epochs=1,
        batch_size=2,
        steps_per_epoch=6,
        log_every=2,
        image_every=0,
        checkpoint_every=1000,
        eval_every=3,
        eval_data_dir=held_out_dir,
        eval_max_pairs=4,
        collapse_warmup_steps=0,
        collapse_translation=1.0,
        collapse_patience=1,
    )
    stream = io.StringIO()
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sys, "stderr", stream)
        patch.setattr(curves.HeldOutSet, "score", _failing_third_call(curves.HeldOutSet.score))
        logging.getLogger().addHandler(handler)
        try:
            result = loop.train(
                run_dir,
                training.tiny_model_config(),
                train_config,
                dataset=training.pair_dataset(training.smooth_pairs(4, seed=1), 2),
            )
        finally:
            logging.getLogger().removeHandler(handler)
    warnings = [r.getMessage() for r in records if r.levelno == logging.WARNING]
    return run_dir, result, stream.getvalue(), warnings


@pytest.mark.slow
def test_short_run_logs_the_health_measures(short_run):
    run_dir, result, progress, _ = short_run
    assert result.step == 6
    records = reporting.read_metrics(run_dir)
    assert [r["step"] for r in records] == [2, 4, 6]
    for record in records:
        for key in health.KEYS:
            assert math.isfinite(record[key]), (key, record)
        assert (
            record["trans_mag"] > 0
            and record["pose_asym"] >= 0
            and 0 <= record["static_share"] <= 1
        )
        assert record["disp_spread"] > 0
    # The progress line carries them under short names.
    last_line = progress.split("\r")[-1]
    assert last_line.startswith("step 6/6 [") and "loss " in last_line
    for name in ("|t| ", "asym ", "static ", "spread "):
        assert name in last_line, last_line
    assert os.listdir(os.path.join(run_dir, "tensorboard"))


@pytest.mark.slow
def test_short_run_warns_once_of_the_collapse(short_run):
    _, _, progress, warnings = short_run
    collapse = [w for w in warnings if "pose collapsing toward zero motion" in w]
    assert len(collapse) == 1 and collapse[0].startswith("step 2: "), warnings
    assert "below collapse_translation=1" in collapse[0]
    assert progress.count("pose collapsing toward zero motion") == 1


@pytest.mark.slow
def test_short_run_writes_the_eval_curve_and_survives_a_failed_evaluation(short_run, held_out_dir):
    run_dir, _, progress, warnings = short_run
    header, *evaluations = reporting.read_metrics(run_dir, curves.EVAL_CURVE_FILE)
    assert header["eval_data_dir"] == held_out_dir and set(header["baselines"]) == set(
        curves.METRICS
    )
    assert header["pairs"] == {"depth": 4, "flow": 4, "pose_frames": 5}
    # Step 0 (the untrained model) and the last step; the evaluation at step 3 failed.
    assert [r["step"] for r in evaluations] == [0, 6]
    for record in evaluations:
        for key in curves.METRICS:
            assert math.isfinite(record[key]) and record[key] >= 0, (key, record)
    failed = [w for w in warnings if "held-out evaluation failed" in w]
    assert failed == [
        "step 3: the held-out evaluation failed (RuntimeError: ground truth unreadable); training goes on"
    ]
    assert "step 6 held-out: depth AbsRel" in progress and "(zero flow " in progress
    image = cv2.imread(os.path.join(run_dir, curves.CURVES_FILE))
    assert image is not None and image.shape == (curves.PANEL_HEIGHT, 3 * curves.PANEL_WIDTH, 3)
