"""Metrics of dfpnet_tf.evaluation against hand-computed answers on tiny inputs (issue 7, point
5)."""

import math

import numpy as np
import pytest

from dfpnet_tf.evaluation import common, depth, flow, pose, tables

# ------------------------------------------------------------------------------------------------ depth


def test_depth_metrics_hand_computed():
    # Ratios gt/pred = 1, 1.3, 1.7, 2.5 straddle 1.25, 1.25^2 = 1.5625 and 1.25^3 = 1.953125.
    gt = np.array([1.0, 1.3, 1.7, 2.5])
    pred = np.ones(4)
    m = depth.depth_metrics(gt, pred)
    assert m["abs_rel"] == pytest.approx((0 + 0.3 / 1.3 + 0.7 / 1.7 + 1.5 / 2.5) / 4)
    assert m["sq_rel"] == pytest.approx((0 + 0.09 / 1.3 + 0.49 / 1.7 + 2.25 / 2.5) / 4)
    assert m["rmse"] == pytest.approx(math.sqrt((0 + 0.09 + 0.49 + 2.25) / 4))
    logs = [0, math.log(1.3), math.log(1.7), math.log(2.5)]
    assert m["rmse_log"] == pytest.approx(math.sqrt(sum(v * v for v in logs) / 4))
    assert (m["a1"], m["a2"], m["a3"]) == (0.25, 0.5, 0.75)


def test_delta_is_symmetric_in_over_and_under_estimation():
    under = depth.depth_metrics(np.array([2.0]), np.array([1.0]))
    over = depth.depth_metrics(np.array([1.0]), np.array([2.0]))
    assert under["a3"] == over["a3"] == 0.0
    assert under["rmse_log"] == pytest.approx(over["rmse_log"]) == pytest.approx(math.log(2))


def test_garg_crop_bounds():
    mask = depth.crop_mask(10, 100, "garg")
    # int(0.40810811 * 10) = 4, int(0.99189189 * 10) = 9, int(0.03594771 * 100) = 3,
    # int(0.96405229 * 100) = 96.
    expected = np.zeros((10, 100), bool)
    for row in range(4, 9):
        for col in range(3, 96):
            expected[row, col] = True
    np.testing.assert_array_equal(mask, expected)
    assert depth.crop_mask(3, 4, "none").all()
    with pytest.raises(ValueError, match="unknown crop 'eigen'"):
        depth.crop_mask(3, 4, "eigen")


def test_median_scaling_uses_valid_pixels_only():
    # The last two gt values are invalid (0 and above 80 m); their predictions must not move the
    # median.
    gt = np.array([[1.0, 2.0, 3.0, 0.0, 90.0]])
    pred = np.array([[10.0, 20.0, 30.0, 1000.0, 1000.0]])
    metrics, ratio = depth.evaluate_depth_image(pred, gt, crop="none")
    assert ratio == pytest.approx(0.1)
    assert metrics["abs_rel"] == pytest.approx(0.0, abs=1e-7)
    assert metrics["a1"] == 1.0


def test_clamp_after_scaling_and_no_scaling():
    gt = np.array([[10.0, 10.0, 10.0]])
    pred = np.array([[1.0, 1.0, 100.0]])  # 100 clamps to 80
    metrics, ratio = depth.evaluate_depth_image(pred, gt, crop="none", median_scaling=False)
    assert ratio == 1.0
    assert metrics["abs_rel"] == pytest.approx((0.9 + 0.9 + 7.0) / 3)


def test_prediction_resized_and_disparity_inverted():
    gt = np.full((8, 16), 4.0)
    disparity = np.full((4, 8), 0.25)  # depth 4 everywhere once inverted
    metrics, _ = depth.evaluate_depth_image(
        disparity, gt, crop="none", median_scaling=False, is_disparity=True
    )
    assert metrics["rmse"] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(
        depth.prediction_to_depth(np.full((4, 8, 1), 2.0), 8, 16), np.full((8, 16), 2.0)
    )


def test_mean_over_images_not_pooled_over_pixels():
    # Image 0: one valid pixel, abs_rel 0.5. Image 1: three valid pixels, abs_rel 0.
    gts = [np.array([[2.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 1.0]])]
    preds = [np.array([[1.0, 1.0, 1.0]]), np.array([[1.0, 1.0, 1.0]])]
    summary = depth.evaluate_depth(preds, gts, crop="none", median_scaling=False)
    assert summary.metrics["abs_rel"] == pytest.approx(0.25)  # pooled would be 0.5 / 4 = 0.125
    assert summary.num_images == 2
    assert list(summary.metrics) == list(depth.DEPTH_KEYS)


def test_depth_empty_mask_raises_or_is_reported():
    gts = [np.zeros((2, 2)), np.ones((2, 2))]
    preds = [np.ones((2, 2)), np.ones((2, 2))]
    with pytest.raises(common.NoValidPixelsError, match="image 0: no valid ground-truth pixel"):
        depth.evaluate_depth(preds, gts, crop="none")
    summary = depth.evaluate_depth(preds, gts, crop="none", skip_empty=True)
    assert summary.skipped == ["image 0"] and summary.num_images == 1
    with pytest.raises(common.NoValidPixelsError, match="no image could be evaluated"):
        depth.evaluate_depth(preds[:1], gts[:1], crop="none", skip_empty=True)


def test_depth_bad_predictions():
    gt = np.ones((2, 2))
    with pytest.raises(ValueError, match="non-finite"):
        depth.evaluate_depth_image(np.array([[1.0, np.nan], [1.0, 1.0]]), gt)
    with pytest.raises(ValueError, match="non-positive depth"):
        depth.evaluate_depth_image(np.array([[1.0, 0.0], [1.0, 1.0]]), gt)
    with pytest.raises(ValueError, match="expected \\[H, W\\]"):
        depth.evaluate_depth_image(np.ones((2, 2, 3)), gt)
    with pytest.raises(ValueError, match="3 prediction\\(s\\) in predictions but 2 ground-truth"):
        depth.evaluate_depth([gt] * 3, [gt] * 2)


def test_depth_abs_rel_on_object_pixels_uses_the_image_median_ratio():
    gt = np.array([[10.0, 10.0, 20.0, 40.0, 0.0]])
    pred = np.array([[1.0, 1.0, 1.0, 1.0, 1.0]])
    objects = np.array([[0, 0, 1, 1, 1]], np.uint8)  # the last object pixel has no ground truth
    metrics, ratio = depth.evaluate_depth_image(pred, gt, crop="none", objects=objects)
    # Median ratio over all valid pixels: median(10, 10, 20, 40) = 15, so every prediction becomes
    # 15 m.
    assert ratio == pytest.approx(15.0)
    assert metrics["abs_rel_fg"] == pytest.approx((5 / 20 + 25 / 40) / 2)
    assert metrics["abs_rel"] == pytest.approx((0.5 + 0.5 + 5 / 20 + 25 / 40) / 4)
    metrics, _ = depth.evaluate_depth_image(
        pred, gt, crop="none", objects=np.zeros((1, 5), np.uint8)
    )
    assert "abs_rel_fg" not in metrics
    summary = depth.evaluate_depth(
        [pred, pred, pred],
        [gt, gt, gt],
        crop="none",
        objects=[objects, np.zeros((1, 5), np.uint8), objects],
    )
    assert summary.metrics["abs_rel_fg"] == pytest.approx((5 / 20 + 25 / 40) / 2)
    assert summary.optional_counts == {"abs_rel_fg": 2} and summary.num_images == 3
    assert "abs_rel_fg" not in depth.evaluate_depth([pred], [gt], crop="none").metrics
    with pytest.raises(ValueError, match="object map has shape"):
        depth.evaluate_depth_image(pred, gt, crop="none", objects=objects[:, :3])


def test_mean_over_images_optional_keys():
    mean = common.MeanOverImages(("a",), optional_keys=("b", "c"))
    mean.add({"a": 1.0, "b": 10.0}, "x")
    mean.add({"a": 3.0}, "y")
    summary = mean.summary()
    assert summary.metrics == {"a": 2.0, "b": 10.0}
    assert summary.optional_counts == {"b": 1, "c": 0}
    with pytest.raises(KeyError):
        mean.add({"b": 1.0}, "z")


# ------------------------------------------------------------------------------------------------- flow


def test_flow_metrics_hand_computed():
    gt = np.array([[[0.0, 0.0], [10.0, 0.0], [100.0, 0.0]]])
    pred = np.array([[[3.5, 0.0], [10.0, 2.0], [104.0, 0.0]]])
    # EPE 3.5 (outlier: > 3 and > 0), 2 (not > 3), 4 (> 3 but not > 5% of 100).
    m = flow.flow_metrics(pred, gt)
    assert m["epe"] == pytest.approx(9.5 / 3)
    assert m["fl"] == pytest.approx(100.0 / 3)
    m = flow.flow_metrics(pred, gt, valid=np.array([[False, True, True]]))
    # Both valid pixels' ground truth (+10 and +100 px on a 3-pixel row) leaves the image.
    assert m == {
        "epe": pytest.approx(3.0),
        "fl": 0.0,
        "epe_out": pytest.approx(3.0),
        "out_pct": 100.0,
    }
    # EPE of exactly 3 px is not an outlier (strict inequality).
    assert flow.flow_metrics(np.array([[[3.0, 0.0]]]), np.zeros((1, 1, 2)))["fl"] == 0.0
    assert flow.flow_metrics(np.array([[[3.0, 4.0]]]), np.zeros((1, 1, 2)))["epe"] == pytest.approx(
        5.0
    )


def test_flow_on_the_pixels_that_leave_the_image_hand_computed():
    # A 2x3 image and its ground truth (u, v): the first row's first pixel leaves on the left, the
    # second row's second at the bottom and its third on the right.
    gt = np.array(
        [
            [[-0.5, 0.0], [0.0, 0.0], [0.0, 0.0]],
            [[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]],
        ]
    )
    pred = gt.copy()
    pred[..., 0] += [[2.0, 1.0, 1.0], [1.0, 4.0, 6.0]]
    np.testing.assert_array_equal(
        flow.leaves_image(gt), [[True, False, False], [False, True, True]]
    )
    objects = np.array([[0, 0, 0], [0, 0, 3]], np.uint8)
    m = flow.flow_metrics(pred, gt, objects=objects)
    assert m["epe_out"] == pytest.approx(4.0) and m["epe_fg_out"] == pytest.approx(6.0)
    assert m["out_pct"] == pytest.approx(50.0) and m["fg_out_pct"] == pytest.approx(100.0 / 6)
    assert m["epe"] == pytest.approx(15.0 / 6)
    # Only the pixels that are valid count; no valid pixel leaving, no key.
    m = flow.flow_metrics(pred, gt, valid=np.array([[False, True, True], [True, True, False]]))
    assert m["epe_out"] == pytest.approx(4.0) and m["out_pct"] == pytest.approx(25.0)
    m = flow.flow_metrics(pred, gt, valid=np.array([[False, True, True], [True, False, False]]))
    assert "epe_out" not in m and "epe_fg_out" not in m
    # A pixel landing exactly on the last column stays in the image.
    assert not flow.leaves_image(np.array([[[2.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])).any()


def test_flow_per_image_mean_and_empty():
    gts = [np.zeros((1, 2, 2)), np.zeros((1, 2, 2))]
    preds = [np.full((1, 2, 2), 3.0), np.zeros((1, 2, 2))]
    valids = [np.array([[True, False]]), None]
    summary = flow.evaluate_flow(preds, gts, valids)
    assert summary.metrics["epe"] == pytest.approx(math.sqrt(18) / 2)
    assert summary.metrics["fl"] == pytest.approx(50.0)
    with pytest.raises(common.NoValidPixelsError, match="image 0"):
        flow.evaluate_flow(preds, gts, [np.zeros((1, 2), bool), None])


def test_flow_bad_input():
    gt = np.zeros((2, 3, 2))
    with pytest.raises(ValueError, match=r"\(2, 2, 2\) but ground truth has shape \(2, 3, 2\)"):
        flow.flow_metrics(np.zeros((2, 2, 2)), gt)
    with pytest.raises(ValueError, match="non-finite"):
        flow.flow_metrics(np.full((2, 3, 2), np.inf), gt)
    with pytest.raises(ValueError, match="1 prediction\\(s\\) in predictions but 2"):
        flow.evaluate_flow([gt], [gt, gt])


def test_flow_unknown_ground_truth_is_not_a_valid_pixel():
    # Middlebury's unknown flow (1e10, anything above 1e9) counts like NaN: not at all.
    gt = np.array([[[0.0, 0.0], [1e10, 1e10], [np.nan, 0.0], [2e9, 0.0]]])
    pred = np.array([[[3.0, 4.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    assert flow.flow_metrics(pred, gt) == {"epe": pytest.approx(5.0), "fl": 100.0}
    assert flow.flow_metrics(pred, gt, valid=np.array([[False, True, True, True]])) is None


def test_flow_background_and_object_metrics_hand_computed():
    gt = np.zeros((1, 5, 2))
    pred = np.zeros((1, 5, 2))
    pred[0, :, 0] = [
        4.0,
        0.0,
        5.0,
        1.0,
        9.0,
    ]  # EPE 4 (outlier), 0, 5 (outlier), 1, 9 (invalid pixel)
    objects = np.array([[0, 0, 2, 2, 2]], np.uint8)
    valid = np.array([[True, True, True, True, False]])
    m = flow.flow_metrics(pred, gt, valid, objects)
    assert m == {
        "epe": pytest.approx(2.5),
        "fl": 50.0,
        "fl_bg": 50.0,
        "fl_fg": 50.0,
        "epe_fg": pytest.approx(3.0),
    }
    # Regions without valid pixels leave their keys out rather than reporting 0.
    assert set(flow.flow_metrics(pred, gt, valid, np.zeros((1, 5), np.uint8))) == {
        "epe",
        "fl",
        "fl_bg",
    }
    assert set(flow.flow_metrics(pred, gt, valid, np.full((1, 5), 7, np.uint8))) == {
        "epe",
        "fl",
        "fl_fg",
        "epe_fg",
    }
    with pytest.raises(ValueError, match=r"object map has shape \(1, 4\); expected \(1, 5\)"):
        flow.flow_metrics(pred, gt, valid, objects[:, :4])
    # Object metrics average over the images that have object pixels only; without maps they are
    # absent.
    summary = flow.evaluate_flow(
        [pred, pred], [gt, gt], [valid, valid], objects=[objects, np.zeros((1, 5), np.uint8)]
    )
    assert summary.metrics["fl_bg"] == pytest.approx(50.0) and summary.metrics[
        "epe_fg"
    ] == pytest.approx(3.0)
    # Zero flow leaves no pixel out of the image, so the `_out` means are over no image.
    assert summary.optional_counts == {
        "fl_bg": 2,
        "fl_fg": 1,
        "epe_fg": 1,
        "epe_out": 0,
        "out_pct": 0,
        "epe_fg_out": 0,
        "fg_out_pct": 0,
    }
    assert set(flow.evaluate_flow([pred], [gt], [valid]).metrics) == {"epe", "fl"}


def test_resize_flow_scales_vectors():
    small = np.tile(np.array([1.0, 2.0], np.float32), (4, 8, 1))
    big = flow.resize_flow(small, 8, 32)
    assert big.shape == (8, 32, 2)
    np.testing.assert_allclose(big[..., 0], 4.0)
    np.testing.assert_allclose(big[..., 1], 4.0)


# ------------------------------------------------------------------------------------------------- pose


def _translations(xyz):
    poses = np.tile(np.eye(4), (len(xyz), 1, 1))
    poses[:, :3, 3] = xyz
    return poses


def _rotation_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_ate_zero_for_scaled_copy_with_rotations():
    gt = np.tile(np.eye(4), (9, 1, 1))
    for i in range(9):
        gt[i, :3, :3] = _rotation_z(0.1 * i)
        gt[i, :3, 3] = [0.3 * i, 0.05 * i * i, 1.0 * i]
    pred = gt.copy()
    pred[:, :3, 3] *= 3.7  # the monocular scale ambiguity
    summary = pose.evaluate_pose(gt, pred)
    assert summary.num_images == 5
    assert summary.metrics["ate_mean"] == pytest.approx(0.0, abs=1e-12)
    assert summary.metrics["ate_std"] == pytest.approx(0.0, abs=1e-12)


def test_ate_hand_computed():
    # Prediction without motion: no scale helps, ATE = sqrt(0 + 1 + 4 + 9 + 16) / 5.
    gt = _translations([[i, 0, 0] for i in range(5)])
    assert pose.ate_per_snippet(gt, _translations(np.zeros((5, 3))))[0] == pytest.approx(
        math.sqrt(30) / 5
    )
    # Prediction 0,1,2,3,5: s = 34/39, residual s*p - g.
    pred = _translations([[x, 0, 0] for x in (0, 1, 2, 3, 5)])
    s = 34 / 39
    expected = math.sqrt(sum((s * p - g) ** 2 for p, g in zip((0, 1, 2, 3, 5), range(5)))) / 5
    assert pose.ate_per_snippet(gt, pred)[0] == pytest.approx(expected)
    # Two windows: each relative to its own first frame.
    gt6 = _translations([[x, 0, 0] for x in (0, 1, 2, 3, 4, 6)])
    summary = pose.evaluate_pose(gt6, _translations(np.zeros((6, 3))))
    a, b = math.sqrt(30) / 5, math.sqrt(39) / 5
    assert summary.metrics["ate_mean"] == pytest.approx((a + b) / 2)
    assert summary.metrics["ate_std"] == pytest.approx(abs(a - b) / 2)


def test_pose_bad_input():
    gt = _translations(np.zeros((6, 3)))
    with pytest.raises(ValueError, match="5 prediction|predicted poses"):
        pose.evaluate_pose(gt, gt[:5])
    with pytest.raises(ValueError, match="fewer than one snippet"):
        pose.evaluate_pose(gt[:4], gt[:4])
    bad = gt.copy()
    bad[2, 0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        pose.evaluate_pose(gt, bad)
    with pytest.raises(ValueError, match=r"expected \[N, 4, 4\]"):
        pose.evaluate_pose(gt, np.zeros((6, 12)))


def test_chain_relative_poses_forward_motion():
    # Camera moving 1 m forward per frame: a world point's camera z drops by 1, so T_{t->t+1} =
    # translate(0,0,-1).
    step = _translations([[0, 0, -1.0]])[0]
    trajectory = pose.chain_relative_poses(np.stack([step] * 3))
    np.testing.assert_allclose(trajectory[:, :3, 3], [[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 0, 3]])
    # With a rotation: C_{t+1} = C_t inv(T) exactly.
    turn = np.eye(4)
    turn[:3, :3] = _rotation_z(0.3)
    turn[:3, 3] = [0.1, 0.2, -1.0]
    trajectory = pose.chain_relative_poses(np.stack([turn, turn]))
    np.testing.assert_allclose(trajectory[2], np.linalg.inv(turn) @ np.linalg.inv(turn), atol=1e-12)


# ----------------------------------------------------------------------------------------------- tables


def test_tables_shaped_like_the_paper():
    metrics = {
        "abs_rel": 0.257,
        "sq_rel": 3.107,
        "rmse": 7.845,
        "rmse_log": 0.326,
        "a1": 0.651,
        "a2": 0.9,
        "a3": 0.95,
    }
    kitti = tables.depth_table(metrics, "DFPNet (Ours)", "CS+K", 8_412_345).splitlines()
    assert kitti[0] == (
        "|  | Dataset | Model Size | Abs Rel ↓ | Sq Rel ↓ | RMSE ↓ | RMSE log ↓ | "
        "Acc (δ < 1.25) ↑ |"
    )
    assert kitti[2] == "| DFPNet (Ours) | CS+K | 8.4M | 0.257 | 3.107 | 7.845 | 0.326 | 0.651 |"
    cityscapes = tables.depth_table(metrics, "DFPNet (Ours)", "CS", cityscapes=True).splitlines()
    assert cityscapes[2] == "| DFPNet (Ours) | CS | 0.257 | 3.107 | 7.845 | 0.326 | 0.651 |"
    rows = tables.kitti_flow_table(
        {"epe": 3.861, "fl": 10.171, "epe_noc": 2.0, "fl_noc": 5.0}, "X"
    ).splitlines()
    assert rows[0] == "|  | Size | EPE ↓ | ER (%) ↓ |"
    assert rows[2:] == ["| X | - | 3.86 | 10.17 |", "| X (noc) | - | 2.00 | 5.00 |"]
    assert tables.sintel_flow_table({"epe": 4.48}, "X").splitlines()[2] == "| X | 4.48 |"
    kitti_2015 = tables.kitti_2015_flow_table(
        {
            "epe": 3.0,
            "fl": 10.0,
            "fl_bg": 8.0,
            "fl_fg": 20.0,
            "epe_fg": 6.0,
            "epe_noc": 2.0,
            "fl_noc": 5.0,
            "fl_bg_noc": 4.0,
        },
        "X",
    ).splitlines()
    assert kitti_2015[0] == "| X | Fl-bg (%) ↓ | Fl-fg (%) ↓ | Fl-all (%) ↓ | EPE ↓ | EPE fg ↓ |"
    assert kitti_2015[2:] == [
        "| All pixels | 8.00 | 20.00 | 10.00 | 3.00 | 6.00 |",
        "| Non-occluded pixels | 4.00 | - | 5.00 | 2.00 | - |",
    ]
    rows = tables.pose_table({"Seq 09": {"ate_mean": 0.0654, "ate_std": 0.0312}}, "X").splitlines()
    assert rows[0] == "|  | Seq 09 |" and rows[2] == "| X | 0.065 ± 0.031 |"
