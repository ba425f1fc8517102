"""Exact cases for the loss terms of dfpnet_tf.losses (paper eq. 1-7), with numpy oracles."""

import dataclasses
import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np
import pytest
import tensorflow as tf

from dfpnet_tf import geometry, losses, sampling
from dfpnet_tf.training import schedule

H, W = 16, 24


def _intrinsics(batch=1):
    K = np.array([[20.0, 0.0, (W - 1) / 2], [0.0, 20.0, (H - 1) / 2], [0.0, 0.0, 1.0]], np.float32)
    return np.repeat(K[None], batch, axis=0)


def _texture(batch=1, channels=1, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.0, 1.0, (batch, H, W, channels)).astype(np.float32)


def _weights(lambda_sd, occlusion_weight=1.0):
    """The scheduled weights of `losses.dfpnet_objective`."""
    return {"lambda_sd": lambda_sd, "occlusion_weight": occlusion_weight}


def _terms(frames, out, config, lambda_sd=0.0):
    """The unweighted terms of `losses.dfpnet_objective` with `out` as the outputs of both
    passes."""
    return losses.dfpnet_objective(frames, _intrinsics(), out, out, config, _weights(lambda_sd))[1]


def _np_charbonnier(d, alpha=0.45, beta=1.0, eps=1e-7):
    d = np.asarray(d, np.float64)
    return (beta * d * d + eps) ** alpha - eps**alpha


def test_charbonnier_of_known_difference():
    diff = np.array([0.0, 0.5, -0.25, 1.0], np.float32)
    got = losses.charbonnier_penalty(diff).numpy()
    np.testing.assert_allclose(got, _np_charbonnier(diff), rtol=1e-5, atol=1e-7)
    assert got[0] == 0.0
    # (0.25 + 1e-7)^0.45 - 1e-7^0.45, written out.
    np.testing.assert_allclose(got[1], 0.25000010**0.45 - 1e-7**0.45, rtol=1e-5)


def test_masked_mean_ignores_masked_pixels_and_empty_masks():
    values = np.zeros((2, 2, 2, 1), np.float32)
    values[0, 0, 0, 0] = 4.0
    values[0, 1, 1, 0] = 100.0
    weights = np.zeros((2, 2, 2, 1), np.float32)
    weights[0, 0, 0, 0] = 1.0
    weights[0, 0, 1, 0] = 1.0
    got = losses.masked_mean(values, weights).numpy()
    np.testing.assert_allclose(got, [2.0, 0.0])


def test_view_synthesis_zero_for_identical_frames_identity_pose():
    image = _texture(batch=2)
    depth = np.full((2, H, W, 1), 5.0, np.float32)
    T = geometry.pose_vec_to_mat(tf.zeros([2, 6]))
    synthesized, valid = losses.synthesize_view(image, depth, T, _intrinsics(2))
    assert float(tf.reduce_min(valid)) == 1.0
    loss = losses.view_synthesis_loss(image, synthesized, valid).numpy()
    assert loss.shape == (2,)
    np.testing.assert_allclose(loss, 0.0, atol=1e-5)


def test_view_synthesis_fronto_parallel_plane_under_translation():
    # A plane at depth Z moved by tx: every pixel moves by fx * tx / Z = 2 px; the source is the
    # target shifted by 2 columns, so the warp is exact on the valid part and the 2 rightmost
    # columns are masked.
    target = _texture(batch=1)
    source = np.zeros_like(target)
    source[:, :, 2:] = target[:, :, :-2]
    depth = np.full((1, H, W, 1), 10.0, np.float32)
    T = geometry.pose_vec_to_mat(tf.constant([[1.0, 0, 0, 0, 0, 0]]))
    synthesized, valid = losses.synthesize_view(source, depth, T, _intrinsics())
    # Column W - 3 lands exactly on the last pixel centre, where rounding decides: leave it out.
    valid_np = valid.numpy()
    assert valid_np[:, :, : W - 3].min() == 1.0 and valid_np[:, :, W - 2 :].max() == 0.0
    np.testing.assert_allclose(
        losses.view_synthesis_loss(target, synthesized, valid).numpy(), 0.0, atol=1e-4
    )
    # With the wrong pose the same pixels disagree, and the loss equals the numpy mean over the
    # mask.
    wrong, wrong_valid = losses.synthesize_view(
        source, depth, geometry.pose_vec_to_mat(tf.zeros([1, 6])), _intrinsics()
    )
    expected = _np_charbonnier(target - source).mean()
    np.testing.assert_allclose(
        losses.view_synthesis_loss(target, wrong, wrong_valid).numpy(), [expected], rtol=1e-4
    )


def test_view_synthesis_masks_points_behind_the_source_camera():
    depth = np.full((1, H, W, 1), 1.0, np.float32)
    T = geometry.pose_vec_to_mat(
        tf.constant([[0.0, 0, -2.0, 0, 0, 0]])
    )  # moves every point behind the camera
    _, valid = losses.synthesize_view(_texture(), depth, T, _intrinsics())
    assert float(tf.reduce_max(valid)) == 0.0


def test_flow_reconstruction_exact_and_weighted():
    frame_t = _texture(batch=1, seed=1)
    frame_t1 = np.zeros_like(frame_t)
    frame_t1[:, 1:, :] = frame_t[:, :-1, :]  # I_t(x, y) = I_t1(x, y + 1): flow (0, 1)
    flow = np.zeros((1, H, W, 2), np.float32)
    flow[..., 1] = 1.0

    reconstructed, inside = sampling.warp_with_flow(frame_t1, flow)
    np.testing.assert_allclose(
        losses.flow_reconstruction_loss(frame_t, reconstructed, inside).numpy(), 0.0, atol=1e-5
    )
    # Zero flow: the loss is the Charbonnier mean of the difference over the visible pixels only.
    weight = np.ones((1, H, W, 1), np.float32)
    weight[:, :, : W // 2] = 0.0
    got = losses.flow_reconstruction_loss(frame_t, frame_t1, weight).numpy()
    expected = _np_charbonnier(frame_t - frame_t1)[:, :, W // 2 :].mean()
    np.testing.assert_allclose(got, [expected], rtol=1e-5)


def test_smoothness_zero_on_planar_ramps():
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    ramp = (2.0 + 0.3 * x - 0.2 * y)[None, ..., None]
    image = _texture()
    np.testing.assert_allclose(losses.smoothness_loss(ramp, image).numpy(), 0.0, atol=1e-6)
    # The disparity of a tilted plane (the road) is affine in the pixel coordinates: also exactly
    # smooth.
    n = np.array([0.0, 1.0, 0.5])  # n . X = d: a plane below (y down) and ahead of the camera
    d = 1.5
    rays = np.stack([(x - (W - 1) / 2) / 20.0, (y - (H - 1) / 2) / 20.0, np.ones_like(x)], axis=-1)
    disparity = (rays @ n) / d
    assert disparity.min() > 0
    got = losses.smoothness_loss(disparity[None, ..., None].astype(np.float32), image).numpy()
    np.testing.assert_allclose(got, 0.0, atol=1e-6)


def test_smoothness_matches_numpy_loop():
    rng = np.random.default_rng(3)
    disp = rng.uniform(0.5, 1.5, (1, 6, 7, 1)).astype(np.float32)
    image = rng.uniform(0, 1, (1, 6, 7, 3)).astype(np.float32)
    d = disp[0, ..., 0] / disp.mean()
    g = image[0]
    sx, sy = [], []
    for r in range(6):
        for c in range(1, 6):
            grad = max(np.abs(g[r, c + 1] - g[r, c]).mean(), np.abs(g[r, c] - g[r, c - 1]).mean())
            sx.append(abs(d[r, c + 1] - 2 * d[r, c] + d[r, c - 1]) * np.exp(-10 * grad))
    for r in range(1, 5):
        for c in range(7):
            grad = max(np.abs(g[r + 1, c] - g[r, c]).mean(), np.abs(g[r, c] - g[r - 1, c]).mean())
            sy.append(abs(d[r + 1, c] - 2 * d[r, c] + d[r - 1, c]) * np.exp(-10 * grad))
    expected = 0.5 * (np.mean(sx) + np.mean(sy))
    np.testing.assert_allclose(losses.smoothness_loss(disp, image).numpy(), [expected], rtol=1e-5)
    # Scale invariance of the mean normalisation.
    np.testing.assert_allclose(
        losses.smoothness_loss(3.0 * disp, image).numpy(), [expected], rtol=1e-5
    )


def test_pose_consistency_zero_for_exact_inverse():
    rng = np.random.default_rng(4)
    pose = rng.normal(0, 0.2, (3, 6)).astype(np.float32)
    inverse = geometry.mat_to_pose_vec(geometry.invert_pose_mat(geometry.pose_vec_to_mat(pose)))
    got = losses.pose_consistency_loss(pose, inverse).numpy()
    assert got.shape == (3,)
    np.testing.assert_allclose(got, 0.0, atol=1e-5)


def test_pose_consistency_known_value():
    forward = np.array([[0.5, 0.0, -0.2, 0.0, 0.0, 0.0]], np.float32)
    backward = np.zeros((1, 6), np.float32)
    residual = np.zeros((4, 4))
    residual[0, 3], residual[2, 3] = 0.5, -0.2
    expected = _np_charbonnier(residual).mean()
    np.testing.assert_allclose(
        losses.pose_consistency_loss(forward, backward).numpy(), [expected], rtol=1e-5
    )


def test_forward_backward_occlusion_exact_inverse_flows():
    flow = np.zeros((1, H, W, 2), np.float32)
    flow[..., 0] = 3.0
    occ = losses.forward_backward_occlusion(flow, -flow).numpy()
    expected = np.zeros((1, H, W, 1), np.float32)
    expected[:, :, W - 3 :] = 1.0  # p + 3 leaves the image: no correspondence
    np.testing.assert_array_equal(occ, expected)
    # Backward flow that does not come back: everything occluded.
    np.testing.assert_array_equal(
        losses.forward_backward_occlusion(flow, flow).numpy(), np.ones_like(expected)
    )


def test_occlusion_loss_is_cross_entropy():
    p = np.array([0.2, 0.9, 0.5, 0.01], np.float32).reshape(1, 2, 2, 1)
    t = np.array([0.0, 1.0, 1.0, 0.0], np.float32).reshape(1, 2, 2, 1)
    expected = -(t * np.log(p) + (1 - t) * np.log(1 - p)).mean()
    np.testing.assert_allclose(losses.occlusion_loss(p, t).numpy(), [expected], rtol=1e-5)


@pytest.mark.parametrize(
    "epoch, num_epochs, expected",
    [
        (0, 50, 0.0),
        (24, 50, 0.0),
        (25, 50, 1.0),
        (49, 50, 1.0),
        (0, 1, 0.0),
        (2, 5, 0.0),
        (3, 5, 1.0),
    ],
)
def test_lambda_sd_switches_at_half_the_epochs(epoch, num_epochs, expected):
    assert float(schedule.smoothness_weight(epoch, num_epochs)) == expected


def test_bad_shapes_raise_clear_errors():
    with pytest.raises(ValueError, match=r"depth must have shape \[B, H, W, 1\]"):
        losses.synthesize_view(
            _texture(), np.ones((1, H, W, 2), np.float32), tf.eye(4)[None], _intrinsics()
        )
    with pytest.raises(ValueError, match=r"pose_forward must have shape \[B, 6\]"):
        losses.pose_consistency_loss(np.zeros((1, 7), np.float32), np.zeros((1, 6), np.float32))
    with pytest.raises(ValueError, match="loss_levels"):
        losses.LossConfig(loss_levels=(7,))


def _fake_outputs(depth, flow, pose, occlusion=0.0):
    disparity = 1.0 / depth
    return {
        "depth": tf.constant(depth),
        "disparity": tf.constant(disparity),
        "flow": tf.constant(flow),
        "occlusion": tf.fill(depth.shape, occlusion),
        "pose": tf.constant(pose),
    }


def test_objective_of_a_perfect_prediction_is_zero_except_occluded_borders():
    # Static camera, identical frames, zero flow: every photometric term, smoothness and pose are 0;
    # the occlusion head predicting 0 against a target of 0 costs only the clip floor.
    frame = _texture(batch=2)
    frames = np.concatenate([frame, frame], axis=-1)
    depth = np.full((2, H, W, 1), 4.0, np.float32)
    flow = np.zeros((2, H, W, 2), np.float32)
    pose = np.zeros((2, 6), np.float32)
    out = _fake_outputs(depth, flow, pose)
    total, terms, pictures = losses.dfpnet_objective(
        frames, _intrinsics(2), out, out, losses.LossConfig(), _weights(1.0)
    )
    assert total.shape == (2,)
    for key in ("vs", "ir", "sd", "p"):
        np.testing.assert_allclose(terms[key].numpy(), 0.0, atol=1e-5, err_msg=key)
    assert float(tf.reduce_max(terms["occ"])) < 1e-5
    assert pictures["synthesized"].shape == (2, H, W, 1)


def _shifted_pair_outputs(flow_x_level1):
    """Frames I_t+1 = I_t shifted 2 px right (exact, one 2x2 block) and outputs whose level-1 flow
    is `flow_x_level1` level-1 pixels; the full-resolution outputs are exact."""
    rng = np.random.default_rng(11)
    wide = rng.uniform(0.0, 1.0, (1, H, W + 2, 1)).astype(np.float32)
    frame_t, frame_t1 = wide[:, :, 2:], wide[:, :, :-2]  # content moves 2 px to the right: u = +2
    frames = np.concatenate([frame_t, frame_t1], axis=-1)
    depth = np.full((1, H, W, 1), 4.0, np.float32)
    out = _fake_outputs(
        depth, np.tile(np.array([2.0, 0.0], np.float32), (1, H, W, 1)), np.zeros((1, 6), np.float32)
    )
    flow1 = np.tile(np.array([flow_x_level1, 0.0], np.float32), (1, H // 2, W // 2, 1))
    out.update(
        depth_level1=tf.constant(depth[:, ::2, ::2]),
        disparity_level1=tf.constant(1.0 / depth[:, ::2, ::2]),
        flow_level1=tf.constant(flow1),
        occlusion_level1=tf.zeros((1, H // 2, W // 2, 1)),
    )
    backward = dict(out, flow=-out["flow"], flow_level1=-out["flow_level1"])
    return frames, out, backward


@pytest.mark.parametrize("resolution", ["level", "input"])
def test_multiscale_flow_is_in_level_pixels_in_both_resolutions(resolution):
    # A 2-pixel shift is 1 pixel at level 1. Scored at level 1's own resolution (frames
    # area-downsampled) or upsampled to the input (flow x 2), the exact level-1 flow reconstructs
    # I_t; twice it does not.
    config = losses.LossConfig(loss_levels=(1,), loss_resolution=resolution)
    frames, forward, backward = _shifted_pair_outputs(1.0)
    _, exact, _ = losses.dfpnet_objective(
        frames, _intrinsics(), forward, backward, config, _weights(0.0)
    )
    frames, forward, backward = _shifted_pair_outputs(2.0)
    _, wrong, _ = losses.dfpnet_objective(
        frames, _intrinsics(), forward, backward, config, _weights(0.0)
    )
    assert float(exact["ir"][0]) < 1e-4 and float(wrong["ir"][0]) > 0.1, (exact["ir"], wrong["ir"])


def test_level_resolution_scores_the_level_on_downsampled_frames():
    # loss_resolution="level" is eq. 1/3 on the frames resized to the level, with K resized alike.
    frames, forward, backward = _shifted_pair_outputs(1.0)
    config = losses.LossConfig(loss_levels=(1,), loss_resolution="level")
    _, terms, _ = losses.dfpnet_objective(
        frames, _intrinsics(), forward, backward, config, _weights(0.0)
    )
    small = tf.image.resize(frames, (H // 2, W // 2), method="area")
    K1 = geometry.resize_intrinsics(_intrinsics(), (H, W), (H // 2, W // 2))
    expected = []
    for target, source, out in (
        (small[..., :1], small[..., 1:], forward),
        (small[..., 1:], small[..., :1], backward),
    ):
        synthesized, valid = losses.synthesize_view(
            source, out["depth_level1"], geometry.pose_vec_to_mat(out["pose"]), K1
        )
        expected.append(losses.view_synthesis_loss(target, synthesized, valid))
    np.testing.assert_allclose(
        terms["vs"].numpy(), 0.5 * (expected[0] + expected[1]).numpy(), rtol=1e-6
    )


def test_occlusion_mask_weight_switches_the_mask_of_l_ir():
    # Predicted occlusion 0.9 on the left half: with the mask on, L_ir is (almost) the right half's
    # error; with it off, the mean over both halves. The occlusion head's own term does not change.
    frame_t, frame_t1 = _texture(seed=8), _texture(seed=9)
    frames = np.concatenate([frame_t, frame_t1], axis=-1)
    occlusion = np.zeros((1, H, W, 1), np.float32)
    occlusion[:, :, : W // 2] = 0.9
    out = _fake_outputs(
        np.full((1, H, W, 1), 3.0, np.float32),
        np.zeros((1, H, W, 2), np.float32),
        np.zeros((1, 6), np.float32),
    )
    out["occlusion"] = tf.constant(occlusion)
    error = _np_charbonnier(frame_t - frame_t1)
    terms = {}
    for mask in (0.0, 1.0):
        _, terms[mask], _ = losses.dfpnet_objective(
            frames, _intrinsics(), out, out, losses.LossConfig(), _weights(0.0, mask)
        )
    # The backward pass of the same outputs has the same occlusion and the mirrored error.
    np.testing.assert_allclose(terms[0.0]["ir"].numpy(), error.mean(), rtol=1e-4)
    weights = 1.0 - occlusion
    np.testing.assert_allclose(
        terms[1.0]["ir"].numpy(), (error * weights).sum() / weights.sum(), rtol=1e-4
    )
    np.testing.assert_allclose(terms[0.0]["occ"].numpy(), terms[1.0]["occ"].numpy())


def test_occlusion_mask_schedule():
    assert [float(schedule.occlusion_weight(e, 4)) for e in range(4)] == [0.0, 0.0, 1.0, 1.0]
    assert float(schedule.occlusion_weight(0, 4, start_fraction=0.0)) == 1.0


def test_loss_resolution_is_checked():
    with pytest.raises(ValueError, match="loss_resolution must be one of"):
        losses.LossConfig(loss_resolution="half")


def test_objective_weights_and_schedule():
    frame_t = _texture(batch=1, seed=5)
    frame_t1 = _texture(batch=1, seed=6)
    frames = np.concatenate([frame_t, frame_t1], axis=-1)
    rng = np.random.default_rng(7)
    depth = rng.uniform(2, 4, (1, H, W, 1)).astype(np.float32)
    out_f = _fake_outputs(
        depth,
        np.zeros((1, H, W, 2), np.float32),
        np.array([[0.1, 0, 0, 0, 0.05, 0]], np.float32),
        0.3,
    )
    out_b = _fake_outputs(
        depth[:, ::-1].copy(), np.zeros((1, H, W, 2), np.float32), np.zeros((1, 6), np.float32), 0.3
    )
    config = losses.LossConfig(lambda_vs=2.0, lambda_ir=3.0, lambda_p=5.0, lambda_occ=0.5)
    K = _intrinsics()
    total0, terms, _ = losses.dfpnet_objective(frames, K, out_f, out_b, config, _weights(0.0))
    total1, _, _ = losses.dfpnet_objective(frames, K, out_f, out_b, config, _weights(7.0))
    expected0 = 2 * terms["vs"] + 3 * terms["ir"] + 5 * terms["p"] + 0.5 * terms["occ"]
    np.testing.assert_allclose(total0.numpy(), expected0.numpy(), rtol=1e-6)
    np.testing.assert_allclose((total1 - total0).numpy(), 7.0 * terms["sd"].numpy(), rtol=1e-5)
    # The two passes enter symmetrically: swapping frames and outputs leaves every pass-averaged
    # term unchanged.
    swapped = np.concatenate([frame_t1, frame_t], axis=-1)
    _, terms_swapped, _ = losses.dfpnet_objective(swapped, K, out_b, out_f, config, _weights(0.0))
    for key in ("vs", "ir", "sd", "occ"):
        np.testing.assert_allclose(
            terms_swapped[key].numpy(), terms[key].numpy(), rtol=1e-6, err_msg=key
        )


def test_objective_gradient_does_not_reach_occlusion_through_the_mask():
    frame = _texture(batch=1)
    frames = np.concatenate([frame, _texture(batch=1, seed=9)], axis=-1)
    depth = np.full((1, H, W, 1), 4.0, np.float32)
    occlusion = tf.Variable(tf.fill([1, H, W, 1], 0.5))
    out = _fake_outputs(depth, np.zeros((1, H, W, 2), np.float32), np.zeros((1, 6), np.float32))
    config = losses.LossConfig(lambda_occ=0.0)
    with tf.GradientTape() as tape:
        out = dict(out, occlusion=occlusion + 0.0)
        total, _, _ = losses.dfpnet_objective(
            frames, _intrinsics(), out, out, config, _weights(1.0)
        )
    grad = tape.gradient(total, occlusion)
    assert grad is None or float(tf.reduce_max(tf.abs(grad))) == 0.0


def test_non_finite_predictions_give_a_non_finite_loss_not_a_crash():
    # TF Addons would turn NaN coordinates into an out-of-range gather; the losses must instead
    # return NaN so that the training step's guard can skip the update.
    frame = _texture(batch=1)
    frames = np.concatenate([frame, frame], axis=-1)
    depth = np.full((1, H, W, 1), 4.0, np.float32)
    depth[0, 3, 3, 0] = np.nan
    flow = np.zeros((1, H, W, 2), np.float32)
    flow[0, 2, 2, 0] = np.inf
    out = _fake_outputs(depth, flow, np.zeros((1, 6), np.float32))
    total, terms, _ = losses.dfpnet_objective(
        frames, _intrinsics(), out, out, losses.LossConfig(), _weights(1.0)
    )
    assert not np.isfinite(total.numpy()).all()
    synthesized, valid = losses.synthesize_view(frame, depth, tf.eye(4)[None], _intrinsics())
    assert valid.numpy()[0, 3, 3, 0] == 0.0 and np.isfinite(synthesized.numpy()[0, 4:, 4:]).all()


def test_dssim_is_zero_on_equal_images_and_exact_on_constants():
    image = _texture(batch=2, channels=3, seed=4)
    np.testing.assert_allclose(losses.dssim(image, image).numpy(), 0.0, atol=1e-6)
    # Two constant images a, b: the variances vanish, SSIM = (2ab + c1) / (a^2 + b^2 + c1). In
    # float32 the variances come out as E[x^2] - E[x]^2 ~ 1e-8 instead of 0, against c2 = 9e-4:
    # hence rtol 5e-4.
    a, b, c1 = 0.2, 0.7, 0.01**2
    got = losses.dssim(
        np.full((1, 4, 5, 1), a, np.float32), np.full((1, 4, 5, 1), b, np.float32)
    ).numpy()
    np.testing.assert_allclose(
        got, 0.5 * (1.0 - (2 * a * b + c1) / (a * a + b * b + c1)), rtol=5e-4
    )


def test_photometric_error_blends_charbonnier_and_dssim():
    x, y = _texture(seed=1), _texture(seed=2)
    charb = _np_charbonnier(x - y).mean(axis=-1, keepdims=True)
    np.testing.assert_allclose(losses.photometric_error(x, y).numpy(), charb, rtol=1e-4, atol=1e-6)
    blended = losses.photometric_error(x, y, ssim_weight=0.85).numpy()
    np.testing.assert_allclose(
        blended, 0.15 * charb + 0.85 * losses.dssim(x, y).numpy(), rtol=1e-4, atol=1e-6
    )
    with pytest.raises(ValueError, match="ssim_weight must be in"):
        losses.LossConfig(ssim_weight=1.5)


def test_auto_mask_keeps_only_pixels_that_the_warp_explains():
    frame = _texture(seed=3)
    # A static pair: staying still explains everything, so nothing is kept (ties count as
    # unexplained).
    np.testing.assert_array_equal(losses.auto_mask(frame, frame, frame).numpy(), 0.0)
    # A perfect synthesis of a changed frame: kept wherever the source differs from the target.
    source = _texture(seed=8)
    mask = losses.auto_mask(frame, source, frame).numpy()
    np.testing.assert_array_equal(mask, (np.abs(frame - source) > 0).astype(np.float32))


def test_auto_mask_gives_a_static_pair_no_view_synthesis_loss():
    # A static camera with a wrong pose: the paper's L_vs pulls toward zero motion; masked, it is
    # silent.
    frame = _texture(batch=1)
    frames = np.concatenate([frame, frame], axis=-1)
    pose = np.array([[0.3, 0.0, 0.5, 0.0, 0.05, 0.0]], np.float32)
    out = _fake_outputs(
        np.full((1, H, W, 1), 4.0, np.float32), np.zeros((1, H, W, 2), np.float32), pose
    )
    plain = _terms(frames, out, losses.LossConfig())
    masked = _terms(frames, out, losses.LossConfig(auto_mask=True))
    assert float(plain["vs"][0]) > 0.05
    assert float(masked["vs"][0]) == 0.0


def test_normalized_depth_makes_view_synthesis_blind_to_the_depth_scale():
    # A source that is a ramp across x, so that where a pixel lands (which the depth scale changes)
    # shows.
    frame_t = np.full((1, H, W, 1), 0.5, np.float32)
    frame_t1 = np.tile(
        np.linspace(0.0, 1.0, W, dtype=np.float32)[None, None, :, None], (1, H, 1, 1)
    )
    frames = np.concatenate([frame_t, frame_t1], axis=-1)
    ramp = np.linspace(2.0, 8.0, H * W, dtype=np.float32).reshape(1, H, W, 1)
    pose = np.array([[0.5, 0.0, 0.1, 0.0, 0.01, 0.0]], np.float32)
    flow = np.zeros((1, H, W, 2), np.float32)
    values = {}
    for normalize in (False, True):
        config = losses.LossConfig(normalize_depth=normalize)
        for scale in (1.0, 3.0):
            out = _fake_outputs(scale * ramp, flow, pose)
            _, terms, _ = losses.dfpnet_objective(
                frames, _intrinsics(), out, out, config, _weights(0.0)
            )
            values[normalize, scale] = float(terms["vs"][0])
    np.testing.assert_allclose(values[True, 1.0], values[True, 3.0], rtol=1e-5)
    assert abs(values[False, 1.0] - values[False, 3.0]) > 1e-3


def _np_census_error(x, y, patch=7):
    """numpy oracle of `losses.census_error` for one-channel [1, H, W, 1] images, loop over the
    window."""
    radius = patch // 2

    def signature(image):
        intensity = np.pad(image[0, :, :, 0].astype(np.float64) * 255.0, radius)
        centre = intensity[radius:-radius, radius:-radius]
        out = []
        for dy in range(patch):
            for dx in range(patch):
                d = intensity[dy : dy + H, dx : dx + W] - centre
                out.append(d / np.sqrt(0.81 + d * d))
        return np.stack(out, axis=-1)

    s = signature(x) - signature(y)
    hamming = (s * s / (0.1 + s * s)).sum(axis=-1)
    error = ((hamming + 0.01) ** 0.4 - 0.01**0.4) / (patch * patch + 0.01) ** 0.4
    return error[None, :, :, None]


def test_census_error_against_numpy_and_its_border():
    x, y = _texture(seed=5), _texture(seed=6)
    error, interior = losses.census_error(x, y)
    np.testing.assert_allclose(error.numpy(), _np_census_error(x, y), rtol=1e-4, atol=1e-6)
    assert 0.0 < float(tf.reduce_min(error)) and float(tf.reduce_max(error)) < 1.0
    expected = np.zeros((1, H, W, 1), np.float32)
    expected[:, 3:-3, 3:-3] = 1.0
    np.testing.assert_array_equal(interior.numpy(), expected)
    with pytest.raises(ValueError, match="patch_size must be a positive odd number; received 4"):
        losses.census_transform(x, patch_size=4)


def test_census_error_is_blind_to_brightness_and_zero_on_equal_images():
    image = _texture(seed=7)
    np.testing.assert_array_equal(losses.census_error(image, image)[0].numpy(), 0.0)
    # An offset leaves every neighbour-minus-centre difference as it was (up to float32 rounding);
    # the Charbonnier penalty of the same pair is the penalty of 0.2 everywhere.
    # On the interior: at the border the zero padding counts as a neighbour, which the offset does
    # move.
    brighter = image + 0.2
    error, interior = losses.census_error(image, brighter)
    assert float(tf.reduce_max(error * interior)) < 1e-6
    assert float(tf.reduce_min(losses.charbonnier_penalty(image - brighter))) > 0.2


def test_census_flow_reconstruction_prefers_the_true_warp():
    # I_t+1 is I_t shifted 2 px right, so the true flow is +2 in x; on random texture any other flow
    # mismatches most of the window.
    # Scored left of column W - 8: the census window of a pixel there stays clear of the wrapped
    # columns and of the reconstruction's empty last two columns.
    frame_t = _texture(seed=9)
    frame_t1 = np.roll(frame_t, 2, axis=2)
    weight = np.zeros((1, H, W, 1), np.float32)
    weight[:, :, : W - 8] = 1.0
    costs = {}
    for u in (-2.0, 0.0, 2.0):
        flow = np.zeros((1, H, W, 2), np.float32)
        flow[..., 0] = u
        reconstructed, inside = sampling.warp_with_flow(frame_t1, flow)
        costs[u] = float(
            losses.flow_reconstruction_loss(
                frame_t, reconstructed, weight * inside, penalty="census"
            )[0]
        )
    assert costs[2.0] < 1e-6 and min(costs[0.0], costs[-2.0]) > 0.3
    with pytest.raises(ValueError, match="penalty must be one of"):
        losses.flow_reconstruction_loss(frame_t, frame_t, weight, penalty="l1")
    with pytest.raises(ValueError, match="ir_penalty must be one of .* received 'l1'"):
        losses.LossConfig(ir_penalty="l1")


def test_objective_uses_the_census_penalty_for_flow_only():
    frame_t = _texture(seed=10)
    frames = np.concatenate([frame_t, np.roll(frame_t, 1, axis=2)], axis=-1)
    pose = np.array([[0.1, 0.0, 0.2, 0.0, 0.01, 0.0]], np.float32)
    out = _fake_outputs(
        np.full((1, H, W, 1), 4.0, np.float32), np.zeros((1, H, W, 2), np.float32), pose
    )
    plain = _terms(frames, out, losses.LossConfig())
    census = _terms(frames, out, losses.LossConfig(ir_penalty="census"))
    assert float(census["vs"][0]) == float(plain["vs"][0])
    assert float(census["ir"][0]) != float(plain["ir"][0]) and float(census["ir"][0]) > 0.0


def test_objective_weights_default_to_the_switched_on_schedule_and_must_be_complete():
    frame_t = _texture(seed=11)
    frames = np.concatenate([frame_t, np.roll(frame_t, 1, axis=2)], axis=-1)
    out = _fake_outputs(
        np.full((1, H, W, 1), 4.0, np.float32),
        np.zeros((1, H, W, 2), np.float32),
        np.array([[0.1, 0.0, 0.2, 0.0, 0.01, 0.0]], np.float32),
    )
    config = losses.LossConfig(lambda_sd=0.3)
    implicit, _, _ = losses.dfpnet_objective(frames, _intrinsics(), out, out, config)
    explicit, _, _ = losses.dfpnet_objective(
        frames, _intrinsics(), out, out, config, _weights(0.3, 1.0)
    )
    np.testing.assert_array_equal(implicit.numpy(), explicit.numpy())
    with pytest.raises(ValueError, match=r"missing \['occlusion_weight'\]"):
        losses.dfpnet_objective(frames, _intrinsics(), out, out, config, {"lambda_sd": 0.3})


def test_charbonnier_value():
    x = np.array([0.0, 0.5, -2.0], np.float32)
    expected = (x.astype(np.float64) ** 2 + 1e-7) ** 0.45
    np.testing.assert_allclose(losses.charbonnier(x).numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(
        losses.charbonnier(x, alpha=0.5, beta=4.0, epsilon=0.0).numpy(), [0, 1, 4], rtol=1e-6
    )


def test_rigid_consistency_pulls_the_flow_only_where_the_rigid_flow_leaves_the_frame():
    # A fronto-parallel plane at depth 4 (f = 20) and a sideways translation of 0.5: the rigid flow is
    # +2.5 px in x everywhere, so the rightmost columns (x > W - 1 - 2.5) leave the source frame.
    frame = _texture(batch=1)
    frames = np.concatenate([frame, frame], axis=-1)
    depth = np.full((1, H, W, 1), 4.0, np.float32)
    pose = np.array([[0.5, 0, 0, 0, 0, 0]], np.float32)
    rigid = geometry.rigid_flow(depth, geometry.pose_vec_to_mat(pose), _intrinsics()).numpy()
    np.testing.assert_allclose(rigid[..., 0], 2.5, atol=1e-4)
    np.testing.assert_allclose(rigid[..., 1], 0.0, atol=1e-4)
    outside = (np.arange(W) + 2.5 > W - 1).astype(np.float32)
    assert outside.sum() == 3  # columns W - 3 to W - 1
    config = losses.LossConfig(lambda_rc=0.5, occlusion_alpha2=1e3)
    # Zero flow misses the rigid flow by (2.5, 0) px at the three outside columns; what it does inside
    # the frame is L_ir's business, not this term's.
    flow = np.zeros((1, H, W, 2), np.float32)
    flow[:, :, : W - 3] = 7.0
    out = _fake_outputs(depth, flow, pose)
    total, terms, _ = losses.dfpnet_objective(
        frames, _intrinsics(), out, out, config, _weights(0.0)
    )
    expected = 0.5 * (_np_charbonnier(2.5) + _np_charbonnier(0.0))
    np.testing.assert_allclose(terms["rc"].numpy(), [expected], rtol=1e-5)
    others = sum(
        config_weight * terms[key]
        for key, config_weight in (("vs", 1.0), ("ir", 1.0), ("p", 1.0), ("occ", config.lambda_occ))
    )
    np.testing.assert_allclose(total.numpy(), (others + 0.5 * terms["rc"]).numpy(), rtol=1e-6)
    # Averaged over the image instead, the same three columns weigh 3 / W of it.
    over_image = dataclasses.replace(config, rc_mean_over="image")
    _, image_terms, _ = losses.dfpnet_objective(
        frames, _intrinsics(), out, out, over_image, _weights(0.0)
    )
    np.testing.assert_allclose(image_terms["rc"].numpy(), [expected * 3 / W], rtol=1e-5)
    # The flow equal to the rigid flow there costs nothing, and with lambda_rc 0 the term is not
    # computed at all.
    flow[:, :, W - 3 :] = rigid[:, :, W - 3 :]
    out = _fake_outputs(depth, flow, pose)
    _, terms, _ = losses.dfpnet_objective(frames, _intrinsics(), out, out, config, _weights(0.0))
    np.testing.assert_allclose(terms["rc"].numpy(), [0.0], atol=1e-6)
    _, terms, _ = losses.dfpnet_objective(
        frames, _intrinsics(), out, out, losses.LossConfig(), _weights(0.0)
    )
    assert terms["rc"].numpy().tolist() == [0.0]


def test_rigid_consistency_moves_the_flow_and_not_the_geometry():
    depth = tf.Variable(np.full((1, H, W, 1), 4.0, np.float32))
    flow = tf.Variable(np.zeros((1, H, W, 2), np.float32))
    pose = np.array([[0.5, 0, 0, 0, 0, 0]], np.float32)
    with tf.GradientTape() as tape:
        rigid = geometry.rigid_flow(depth, geometry.pose_vec_to_mat(pose), _intrinsics())
        outside = tf.cast(rigid[..., :1] + np.arange(W)[None, None, :, None] > W - 1, tf.float32)
        loss = losses.rigid_consistency_loss(flow, rigid, outside)
    grad_flow, grad_depth = tape.gradient(loss, [flow, depth])
    assert grad_depth is None
    grad_u = grad_flow.numpy()[0, :, :, 0]
    assert np.all(grad_u[:, W - 3 :] < 0)  # pushed toward +2.5 px
    assert np.all(grad_u[:, : W - 3] == 0)


def test_rigid_consistency_weight_is_checked():
    with pytest.raises(ValueError, match="lambda_rc must be >= 0; received -1"):
        losses.LossConfig(lambda_rc=-1.0)


def test_rigid_consistency_over_the_image_weighs_each_outside_pixel_as_any_other():
    flow = np.zeros((2, H, W, 2), np.float32)
    rigid = np.full((2, H, W, 2), 2.5, np.float32)
    outside = np.zeros((2, H, W, 1), np.float32)
    outside[0, :, W - 3 :] = 1.0  # three columns leave the frame in the first example
    outside[1, :, W - 1 :] = 1.0  # one column in the second
    over_outside = losses.rigid_consistency_loss(flow, rigid, outside).numpy()
    over_image = losses.rigid_consistency_loss(flow, rigid, outside, mean_over="image").numpy()
    # Over the outside pixels both examples cost the same; over the image, in proportion to their
    # share of it.
    np.testing.assert_allclose(over_outside, [_np_charbonnier(2.5)] * 2, rtol=1e-5)
    np.testing.assert_allclose(over_image, over_outside * np.array([3, 1]) / W, rtol=1e-5)
    config = losses.LossConfig(lambda_rc=0.5, rc_mean_over="image")
    assert config.rc_mean_over == "image"


def test_rigid_consistency_mean_is_checked():
    with pytest.raises(ValueError, match=r"rc_mean_over must be one of .*received 'pixels'"):
        losses.LossConfig(rc_mean_over="pixels")
    with pytest.raises(ValueError, match=r"mean_over must be one of .*received 'all'"):
        losses.rigid_consistency_loss(
            np.zeros((1, H, W, 2)), np.zeros((1, H, W, 2)), np.ones((1, H, W, 1)), mean_over="all"
        )


def test_flow_smoothness_is_zero_for_affine_flow_and_matches_numpy_loop():
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    image = _texture()
    # An affine flow (the expansion of an approaching plane, a translation) costs exactly 0.
    affine = np.stack([0.2 * x - 3.0, 0.1 * y + 0.05 * x], axis=-1)[None]
    np.testing.assert_allclose(losses.flow_smoothness_loss(affine, image).numpy(), [0.0], atol=1e-6)
    rng = np.random.default_rng(5)
    flow = rng.normal(0, 2, (1, 6, 7, 2)).astype(np.float32)
    image = rng.uniform(0, 1, (1, 6, 7, 1)).astype(np.float32)
    g = image[0, ..., 0]
    for c in (10.0, 150.0):
        sx, sy = [], []
        for k in range(2):
            f = flow[0, ..., k]
            for r in range(6):
                for q in range(1, 6):
                    grad = max(abs(g[r, q + 1] - g[r, q]), abs(g[r, q] - g[r, q - 1]))
                    sx.append(abs(f[r, q + 1] - 2 * f[r, q] + f[r, q - 1]) * np.exp(-c * grad))
            for r in range(1, 5):
                for q in range(7):
                    grad = max(abs(g[r + 1, q] - g[r, q]), abs(g[r, q] - g[r - 1, q]))
                    sy.append(abs(f[r + 1, q] - 2 * f[r, q] + f[r - 1, q]) * np.exp(-c * grad))
        expected = 0.5 * (np.mean(sx) + np.mean(sy))
        got = losses.flow_smoothness_loss(flow, image, edge_constant=c).numpy()
        np.testing.assert_allclose(got, [expected], rtol=1e-5)
    # Not normalised: the penalty is in pixels, twice the flow costs twice as much.
    np.testing.assert_allclose(
        losses.flow_smoothness_loss(2 * flow, image).numpy(),
        2 * losses.flow_smoothness_loss(flow, image).numpy(),
        rtol=1e-5,
    )


def test_objective_adds_the_flow_smoothness_with_its_weight():
    frame = _texture(batch=1)
    frames = np.concatenate([frame, frame], axis=-1)
    depth = np.full((1, H, W, 1), 4.0, np.float32)
    flow = np.zeros((1, H, W, 2), np.float32)
    flow[:, :, W // 2 :, 0] = 1.5  # a step: second differences of 1.5 px on both sides of it
    pose = np.zeros((1, 6), np.float32)
    out = _fake_outputs(depth, flow, pose)
    off, off_terms, _ = losses.dfpnet_objective(
        frames, _intrinsics(), out, out, losses.LossConfig(), _weights(0.0)
    )
    assert off_terms["fs"].numpy().tolist() == [0.0]
    config = losses.LossConfig(lambda_fs=0.25, fs_edge_constant=0.0)
    total, terms, _ = losses.dfpnet_objective(
        frames, _intrinsics(), out, out, config, _weights(0.0)
    )
    # Without edge weights: two columns of |d2x| = 1.5 among the W - 2 interior ones, on one of the
    # two components; no vertical change.
    expected = 0.5 * (2 * 1.5 / (W - 2) / 2)
    np.testing.assert_allclose(terms["fs"].numpy(), [expected], rtol=1e-5)
    np.testing.assert_allclose(total.numpy(), (off + 0.25 * terms["fs"]).numpy(), rtol=1e-6)
    for field in ("lambda_fs", "fs_edge_constant"):
        with pytest.raises(ValueError, match=f"{field} must be >= 0; received -1"):
            losses.LossConfig(**{field: -1.0})


def _window_of(outputs, left, width):
    """The outputs of the columns `left..left + width` of full-frame `outputs` (level l: `left /
    2^l`), as the model gives them on that window."""
    window = {"pose": outputs["pose"]}
    for key, value in outputs.items():
        if key == "pose":
            continue
        scale = 2 ** int(key.split("_level")[1]) if "_level" in key else 1
        window[key] = value[:, :, left // scale : (left + width) // scale]
    return window


def _translating_pair_outputs():
    """`_shifted_pair_outputs`' exact 2-px shift, with depth 4 and a translation that carries every
    pixel 2 px right (fx 20: 20 * 0.4 / 4), so that the depth and pose explain it exactly too."""
    frames, forward, backward = _shifted_pair_outputs(1.0)
    forward["pose"] = tf.constant([[0.4, 0.0, 0.0, 0.0, 0.0, 0.0]])
    backward["pose"] = -forward["pose"]
    return frames, forward, backward


@pytest.mark.parametrize("resolution", ["level", "input"])
def test_a_window_of_the_whole_frame_is_the_plain_objective(resolution):
    # left 0 with the outputs of the whole frame is the same objective, term by term, at both
    # loss levels, with every option that reads the frames (rigid consistency, auto-masking).
    frames, forward, backward = _translating_pair_outputs()
    config = losses.LossConfig(
        loss_levels=(0, 1), loss_resolution=resolution, lambda_rc=0.1, auto_mask=True
    )
    plain = losses.dfpnet_objective(frames, _intrinsics(), forward, backward, config, _weights(1.0))
    window = losses.dfpnet_objective(
        frames, _intrinsics(), forward, backward, config, _weights(1.0), left=tf.constant(0)
    )
    for key in plain[1]:
        np.testing.assert_allclose(window[1][key], plain[1][key], atol=1e-6, err_msg=key)
    np.testing.assert_allclose(window[0], plain[0], atol=1e-6)


@pytest.mark.parametrize("resolution", ["level", "input"])
def test_a_window_warps_into_the_whole_frames(resolution):
    # The content moves 2 px right. A window of columns 8..15 sees it leave at its right border,
    # but those pixels land at columns 16..17 of the whole frame: with the window's outputs and
    # left=8, L_vs and L_ir compare them (0 for the exact flow, depth and pose), the occlusion
    # target marks nothing, and the rigid flow leaves nothing for the rigid consistency term (0
    # even for a wrong flow). The same window scored on its own frames occludes its last 2 columns
    # and pulls a wrong flow toward the rigid flow there.
    frames, forward, backward = _translating_pair_outputs()
    left, width = 8, 8
    forward_w, backward_w = _window_of(forward, left, width), _window_of(backward, left, width)
    config = losses.LossConfig(loss_levels=(0, 1), loss_resolution=resolution, lambda_rc=0.1)
    _, terms, pictures = losses.dfpnet_objective(
        frames, _intrinsics(), forward_w, backward_w, config, _weights(0.0), left=tf.constant(left)
    )
    for key in ("vs", "ir", "rc"):
        assert float(terms[key][0]) < 1e-4, (key, terms[key])
    assert pictures["occlusion_target"].shape == (1, H, width, 1)
    assert float(tf.reduce_max(pictures["occlusion_target"])) == 0.0

    alone = frames[:, :, left : left + width]
    K_alone = geometry.crop_intrinsics(_intrinsics(), 0, left)
    _, alone_terms, alone_pictures = losses.dfpnet_objective(
        alone, K_alone, forward_w, backward_w, config, _weights(0.0)
    )
    occluded = alone_pictures["occlusion_target"].numpy()[0, :, :, 0]
    np.testing.assert_array_equal(occluded[:, -2:], 1.0)
    np.testing.assert_array_equal(occluded[:, :-2], 0.0)

    still = {key: 0.0 * value if "flow" in key else value for key, value in forward_w.items()}
    still_back = dict(still, pose=backward_w["pose"])
    rc = {}
    for name, pair, K, at in (
        ("window", frames, _intrinsics(), tf.constant(left)),
        ("alone", alone, K_alone, None),
    ):
        rc[name] = float(
            losses.dfpnet_objective(pair, K, still, still_back, config, _weights(0.0), left=at)[1][
                "rc"
            ][0]
        )
    assert rc["window"] < 1e-6 and rc["alone"] > 0.01, rc


def test_crop_width_is_checked():
    for bad in (-32, 48):
        with pytest.raises(ValueError, match=rf"crop_width must be 0 .*multiple of 32.*{bad}"):
            losses.LossConfig(crop_width=bad)


def test_a_window_s_landings_beyond_it_are_visible_unless_they_leave_the_frame():
    # Flow +2 px on a window 8 wide; the backward flow is -2 except in the window's last column,
    # which is wrong (+5). Column 5 lands on that column and is inconsistent; columns 6 and 7 land
    # beyond the window, where the backward flow is unknown (a sampler clamps it to that wrong last
    # column): inside the frame they are visible, and leaving the frame occludes them. Without
    # `frame_inside` the window is the frame and its border occludes them.
    flow = np.tile(np.array([2.0, 0.0], np.float32), (1, 3, 8, 1))
    backward = -flow.copy()
    backward[:, :, -1, 0] = 5.0
    plain = losses.forward_backward_occlusion(flow, backward).numpy()[0, :, :, 0]
    inside = np.ones((1, 3, 8, 1), np.float32)
    windowed = losses.forward_backward_occlusion(flow, backward, frame_inside=inside)
    windowed = windowed.numpy()[0, :, :, 0]
    inside[:, :, -1] = 0.0
    leaving = losses.forward_backward_occlusion(flow, backward, frame_inside=inside)
    leaving = leaving.numpy()[0, :, :, 0]
    np.testing.assert_array_equal(plain[0], [0, 0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(windowed[0], [0, 0, 0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(leaving[0], [0, 0, 0, 0, 0, 1, 0, 1])


def test_self_supervision_acts_where_the_target_leaves_the_window_but_not_the_frame():
    # A window of columns 4..11 of a frame 16 wide. The teacher's flow is -6 px in row 0 (window
    # columns 0..1 land at frame columns -2..-1, beyond the frame; 2..5 at 0..3, beyond the window
    # and inside the frame; 6..7 inside the window), +9 px in row 1 (columns 0..2 land at frame
    # columns 13..15, beyond the window and inside the frame; 3..7 beyond the frame), and 0 in row 2.
    # The student predicts zero flow, so each counted pixel costs the Charbonnier penalty of its
    # teacher's flow, and the sum is divided by the window's 24 pixels.
    teacher = np.zeros((1, 3, 8, 2), np.float32)
    teacher[0, 0, :, 0] = -6.0
    teacher[0, 1, :, 0] = 9.0
    student = tf.zeros_like(teacher)
    loss = losses.self_supervision_loss(student, teacher, tf.constant(4), 16)
    penalty = losses.charbonnier_penalty(tf.constant([[6.0, 0.0], [9.0, 0.0]]))
    penalty = tf.reduce_mean(penalty, axis=-1).numpy()
    expected = (4 * penalty[0] + 3 * penalty[1]) / 24
    np.testing.assert_allclose(loss.numpy(), [expected], rtol=1e-5)
    # The student at the teacher's flow costs nothing, and the teacher gets no gradient.
    np.testing.assert_allclose(
        losses.self_supervision_loss(teacher, teacher, 4, 16), [0.0], atol=1e-3
    )
    teacher_t = tf.constant(teacher)
    with tf.GradientTape() as tape:
        tape.watch(teacher_t)
        value = losses.self_supervision_loss(student, teacher_t, 4, 16)
    assert tape.gradient(value, teacher_t) is None


def test_self_supervision_needs_a_window_and_the_teacher_s_flows():
    with pytest.raises(ValueError, match=r"lambda_ss=0.1 needs a window \(crop_width > 0\)"):
        losses.LossConfig(lambda_ss=0.1)
    frames, forward, backward = _translating_pair_outputs()
    config = losses.LossConfig(lambda_ss=0.1, crop_width=32)
    # Without a window nothing leaves what the model saw: the term is 0.
    _, terms, _ = losses.dfpnet_objective(
        frames, _intrinsics(), forward, backward, config, _weights(0.0)
    )
    assert terms["ss"].numpy().tolist() == [0.0]
    with pytest.raises(ValueError, match="needs the whole frames' flows"):
        losses.dfpnet_objective(
            frames, _intrinsics(), forward, backward, config, _weights(0.0), left=tf.constant(0)
        )
    # With the teacher's flows the term joins the total with its weight.
    # A window of columns 8..15 whose teacher moves everything 3 px left: the window's first 3
    # columns land beyond it and inside the frame.
    left, width = 8, 8
    forward_w, backward_w = _window_of(forward, left, width), _window_of(backward, left, width)
    plain = losses.dfpnet_objective(
        frames, _intrinsics(), forward_w, backward_w, losses.LossConfig(), _weights(0.0), left=left
    )[0]
    wrong = tf.ones_like(forward["flow"]) * tf.constant([-3.0, 0.0])
    total, terms, _ = losses.dfpnet_objective(
        frames,
        _intrinsics(),
        forward_w,
        backward_w,
        config,
        _weights(0.0),
        left=tf.constant(left),
        teacher_flows=(wrong, wrong),
    )
    assert float(terms["ss"][0]) > 0.0
    np.testing.assert_allclose(total, plain + 0.1 * terms["ss"], rtol=1e-5)


def test_without_lambda_sd_the_smoothness_is_not_computed_and_the_objective_is_unchanged():
    # The schedule's smoothness weight is lambda_sd or 0: with lambda_sd 0 the term is skipped, and
    # reported as 0 like the other switched-off terms, while the total is that of a config whose
    # smoothness is computed and weighted 0.
    frame_t = _texture(seed=12)
    frames = np.concatenate([frame_t, np.roll(frame_t, 1, axis=2)], axis=-1)
    rows = np.linspace(2.0, 8.0, H, dtype=np.float32)[None, :, None, None]
    depth = np.broadcast_to(rows * (1.0 + 0.5 * _texture(seed=13)), (1, H, W, 1))
    out = _fake_outputs(
        np.ascontiguousarray(depth, np.float32),
        np.zeros((1, H, W, 2), np.float32),
        np.array([[0.1, 0.0, 0.2, 0.0, 0.01, 0.0]], np.float32),
    )
    computed = losses.LossConfig(lambda_sd=1.0)
    skipped = losses.LossConfig(lambda_sd=0.0)
    total_computed, terms_computed, _ = losses.dfpnet_objective(
        frames, _intrinsics(), out, out, computed, _weights(0.0)
    )
    total_skipped, terms_skipped, _ = losses.dfpnet_objective(
        frames, _intrinsics(), out, out, skipped, _weights(0.0)
    )
    assert terms_computed["sd"].numpy()[0] > 1e-3
    assert terms_skipped["sd"].numpy()[0] == 0.0
    np.testing.assert_allclose(total_skipped.numpy(), total_computed.numpy(), rtol=1e-6)
