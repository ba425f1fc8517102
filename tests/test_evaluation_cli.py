"""`dfpnet-eval` in prediction-file mode, run as a subprocess on files the tests write (issue 7, point 4)."""
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from dfpnet_tf import formats
from dfpnet_tf.evaluation import depth, flow

_ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2")


def _eval(*args, expect_ok=True):
    result = subprocess.run([sys.executable, "-m", "dfpnet_tf.evaluation.cli", *args], capture_output=True,
                            text=True, env=_ENV, timeout=120)
    assert (result.returncode == 0) == expect_ok, result.stdout + result.stderr
    return result


def _depth_fixture(tmp_path, count=3):
    gt_dir = tmp_path / "groundtruth"
    gt_dir.mkdir()
    rng = np.random.default_rng(1)
    gts = []
    for i in range(count):
        gt = rng.uniform(2.0, 60.0, size=(40, 96))
        gt[rng.uniform(size=gt.shape) < 0.5] = 0.0  # sparse, as KITTI depth
        raw = np.round(gt * 256).astype(np.uint16)
        assert cv2.imwrite(str(gt_dir / f"{i:010d}.png"), raw)
        gts.append(raw.astype(np.float32) / 256)
    preds = rng.uniform(0.5, 5.0, size=(count, 20, 48)).astype(np.float32)
    np.save(str(tmp_path / "preds.npy"), preds)
    return gt_dir, preds, gts


def test_depth_files_json_matches_library(tmp_path):
    gt_dir, preds, gts = _depth_fixture(tmp_path)
    out = tmp_path / "out" / "depth.json"
    result = _eval("--task=depth", f"--pred={tmp_path / 'preds.npy'}", f"--gt={gt_dir}", f"--json_out={out}",
                   "--train_data=K")
    metrics = json.loads(out.read_text())
    assert list(metrics) == ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"]
    expected = depth.evaluate_depth(list(preds), gts).metrics
    for key, value in expected.items():
        assert metrics[key] == pytest.approx(value, rel=1e-9)
    assert "| DFPNet (Ours) | K | - |" in result.stdout
    assert "evaluated 3 image(s)" in result.stdout


def test_depth_files_disparity_flag(tmp_path):
    gt_dir, preds, _ = _depth_fixture(tmp_path, count=2)
    np.save(str(tmp_path / "disp.npy"), 1.0 / preds)
    out_depth, out_disp = tmp_path / "a.json", tmp_path / "b.json"
    _eval("--task=depth", f"--pred={tmp_path / 'preds.npy'}", f"--gt={gt_dir}", f"--json_out={out_depth}")
    _eval("--task=depth", f"--pred={tmp_path / 'disp.npy'}", f"--gt={gt_dir}", "--pred_is_disparity",
          f"--json_out={out_disp}")
    with_depth, with_disp = json.loads(out_depth.read_text()), json.loads(out_disp.read_text())
    # Resizing a disparity then inverting is not resizing the depth: close, not equal.
    assert with_disp["abs_rel"] == pytest.approx(with_depth["abs_rel"], rel=0.2)
    assert with_disp["abs_rel"] != with_depth["abs_rel"]


def test_depth_files_bad_input(tmp_path):
    gt_dir, preds, _ = _depth_fixture(tmp_path, count=2)
    np.save(str(tmp_path / "three.npy"), np.ones((3, 20, 48), np.float32))
    result = _eval("--task=depth", f"--pred={tmp_path / 'three.npy'}", f"--gt={gt_dir}", expect_ok=False)
    assert "3 prediction(s) in" in result.stderr and "2 ground-truth item(s) in" in result.stderr
    preds[1, 3, 4] = np.nan
    np.save(str(tmp_path / "nan.npy"), preds)
    result = _eval("--task=depth", f"--pred={tmp_path / 'nan.npy'}", f"--gt={gt_dir}", expect_ok=False)
    assert "non-finite" in result.stderr
    (tmp_path / "empty").mkdir()
    result = _eval("--task=depth", f"--pred={tmp_path / 'preds.npy'}", f"--gt={tmp_path / 'empty'}", expect_ok=False)
    assert "FileNotFoundError" in result.stderr
    result = _eval("--task=depth", f"--gt={gt_dir}", expect_ok=False)
    assert "either --pred" in result.stderr


def test_flow_files_occ_and_noc(tmp_path):
    rng = np.random.default_rng(2)
    occ_dir, noc_dir, pred_dir = tmp_path / "flow_occ", tmp_path / "flow_noc", tmp_path / "pred"
    for d in (occ_dir, noc_dir, pred_dir):
        d.mkdir()
    preds, gts, occ_valid, noc_valid = [], [], [], []
    for i in range(2):
        gt = np.round(rng.uniform(-20, 20, size=(16, 24, 2)) * 64) / 64
        valid = rng.uniform(size=(16, 24)) < 0.8
        noc = valid & (rng.uniform(size=(16, 24)) < 0.7)
        pred = (gt + rng.normal(scale=4.0, size=gt.shape)).astype(np.float32)
        formats.write_kitti_flow_png(str(occ_dir / f"{i:06d}_10.png"), gt, valid)
        formats.write_kitti_flow_png(str(noc_dir / f"{i:06d}_10.png"), gt, noc)
        assert cv2.writeOpticalFlow(str(pred_dir / f"{i:06d}_10.flo"), pred)
        preds.append(pred)
        gts.append(gt)
        occ_valid.append(valid)
        noc_valid.append(noc)
    out = tmp_path / "flow.json"
    result = _eval("--task=flow", f"--pred={pred_dir}", f"--gt={occ_dir}", f"--json_out={out}")
    metrics = json.loads(out.read_text())
    assert list(metrics) == ["epe", "fl", "epe_noc", "fl_noc"]
    occ = flow.evaluate_flow(preds, gts, occ_valid).metrics
    noc = flow.evaluate_flow(preds, gts, noc_valid).metrics
    assert metrics["epe"] == pytest.approx(occ["epe"]) and metrics["fl"] == pytest.approx(occ["fl"])
    assert metrics["epe_noc"] == pytest.approx(noc["epe"]) and metrics["fl_noc"] == pytest.approx(noc["fl"])
    assert "| DFPNet (Ours) (noc) |" in result.stdout and "ER (%)" in result.stdout


def test_flow_files_sintel_and_size_mismatch(tmp_path):
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    gt = np.zeros((8, 8, 2), np.float32)
    assert cv2.writeOpticalFlow(str(gt_dir / "frame_0001.flo"), gt)
    formats.write_kitti_flow_png(str(pred_dir / "frame_0001.png"), np.full((8, 8, 2), [3.0, 4.0]))
    out = tmp_path / "sintel.json"
    result = _eval("--task=flow", f"--pred={pred_dir}", f"--gt={gt_dir}", f"--json_out={out}")
    assert json.loads(out.read_text()) == {"epe": pytest.approx(5.0), "fl": pytest.approx(100.0)}
    assert "|  | EPE ↓ |" in result.stdout
    formats.write_kitti_flow_png(str(pred_dir / "frame_0001.png"), np.zeros((8, 6, 2)))
    result = _eval("--task=flow", f"--pred={pred_dir}", f"--gt={gt_dir}", expect_ok=False)
    assert "(8, 6, 2) but ground truth has shape (8, 8, 2)" in result.stderr


def test_pose_files_scaled_copy_has_zero_ate(tmp_path):
    poses = np.tile(np.eye(4), (7, 1, 1))
    for i in range(7):
        c, s = np.cos(0.05 * i), np.sin(0.05 * i)
        poses[i, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        poses[i, :3, 3] = [0.1 * i, 0.0, 0.9 * i]
    scaled = poses.copy()
    scaled[:, :3, 3] *= 0.02
    formats.write_poses_file(str(tmp_path / "09.txt"), poses)
    formats.write_poses_file(str(tmp_path / "pred.txt"), scaled)
    out = tmp_path / "pose.json"
    result = _eval("--task=pose", f"--pred={tmp_path / 'pred.txt'}", f"--gt={tmp_path / '09.txt'}",
                   f"--json_out={out}")
    metrics = json.loads(out.read_text())
    assert list(metrics) == ["ate_mean", "ate_std"]
    assert metrics["ate_mean"] == pytest.approx(0.0, abs=1e-9)
    assert "|  | Seq 09 |" in result.stdout and "evaluated 3 5-frame window(s)" in result.stdout
    formats.write_poses_file(str(tmp_path / "short.txt"), scaled[:6])
    result = _eval("--task=pose", f"--pred={tmp_path / 'short.txt'}", f"--gt={tmp_path / '09.txt'}",
                   expect_ok=False)
    assert "6 prediction(s)" in result.stderr and "7 ground-truth" in result.stderr


def test_depth_files_velodyne_ground_truth(tmp_path):
    import test_evaluation_ground_truth as velodyne_fixture  # pylint: disable=import-outside-toplevel
    velodyne_fixture._write_kitti_raw(str(tmp_path), velodyne_fixture._POINTS)
    split = tmp_path / "test_files.txt"
    split.write_text(f"{velodyne_fixture._DRIVE} 0 l\n")
    np.save(str(tmp_path / "preds.npy"), np.full((1, 12, 20), 3.0, np.float32))
    out = tmp_path / "eigen.json"
    _eval("--task=depth", f"--pred={tmp_path / 'preds.npy'}", f"--gt={tmp_path}", "--gt_type=velodyne",
          f"--split_file={split}", "--crop=none", f"--json_out={out}")
    # Two lidar pixels, 10 m and 5 m; a constant prediction is scaled to their median 7.5 m.
    metrics = json.loads(out.read_text())
    assert metrics["abs_rel"] == pytest.approx((2.5 / 10 + 2.5 / 5) / 2)
    assert metrics["rmse"] == pytest.approx(2.5)
    assert metrics["a1"] == 0.0 and metrics["a2"] == 1.0  # ratios 1.33 and 1.5: above 1.25, below 1.5625


def test_depth_files_cityscapes_table(tmp_path):
    disparity_dir, camera_dir = tmp_path / "disparity" / "bonn", tmp_path / "camera" / "bonn"
    disparity_dir.mkdir(parents=True)
    camera_dir.mkdir(parents=True)
    raw = np.full((8, 16), 257, np.uint16)
    raw[6:] = 513  # the bottom quarter (ego car) is cut off and would not match the prediction
    assert cv2.imwrite(str(disparity_dir / "bonn_000001_000019_disparity.png"), raw)
    (camera_dir / "bonn_000001_000019_camera.json").write_text(
        json.dumps({"extrinsic": {"baseline": 0.25}, "intrinsic": {"fx": 100.0}}))
    np.save(str(tmp_path / "preds.npy"), np.full((1, 6, 16), 3.0, np.float32))
    out = tmp_path / "cs.json"
    result = _eval("--task=depth", f"--pred={tmp_path / 'preds.npy'}", f"--gt={tmp_path / 'disparity'}",
                   "--gt_type=cityscapes", f"--camera_dir={tmp_path / 'camera'}", "--crop=none", "--train_data=CS",
                   f"--json_out={out}")
    assert json.loads(out.read_text())["abs_rel"] == pytest.approx(0.0, abs=1e-7)
    assert "| DFPNet (Ours) | CS | 0.000 |" in result.stdout  # Table 2 has no model-size column
