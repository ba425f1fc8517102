"""`dfpnet-eval` in prediction-file mode, run as a subprocess on files the tests write (issue 7,
point 4)."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from support import fixtures as fx
from support.processes import eval_cli

from dfpnet_tf import formats
from dfpnet_tf.evaluation import depth, flow

_ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2")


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
    result = eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'preds.npy'}",
        f"--gt={gt_dir}",
        f"--json_out={out}",
        "--train_data=K",
    )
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
    eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'preds.npy'}",
        f"--gt={gt_dir}",
        f"--json_out={out_depth}",
    )
    eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'disp.npy'}",
        f"--gt={gt_dir}",
        "--pred_is_disparity",
        f"--json_out={out_disp}",
    )
    with_depth, with_disp = json.loads(out_depth.read_text()), json.loads(out_disp.read_text())
    # Resizing a disparity then inverting is not resizing the depth: close, not equal.
    assert with_disp["abs_rel"] == pytest.approx(with_depth["abs_rel"], rel=0.2)
    assert with_disp["abs_rel"] != with_depth["abs_rel"]


def test_depth_files_bad_input(tmp_path):
    gt_dir, preds, _ = _depth_fixture(tmp_path, count=2)
    np.save(str(tmp_path / "three.npy"), np.ones((3, 20, 48), np.float32))
    result = eval_cli(
        "--task=depth", f"--pred={tmp_path / 'three.npy'}", f"--gt={gt_dir}", expect_ok=False
    )
    assert "3 prediction(s) in" in result.stderr and "2 ground-truth item(s) in" in result.stderr
    preds[1, 3, 4] = np.nan
    np.save(str(tmp_path / "nan.npy"), preds)
    result = eval_cli(
        "--task=depth", f"--pred={tmp_path / 'nan.npy'}", f"--gt={gt_dir}", expect_ok=False
    )
    assert "non-finite" in result.stderr
    (tmp_path / "empty").mkdir()
    result = eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'preds.npy'}",
        f"--gt={tmp_path / 'empty'}",
        expect_ok=False,
    )
    # A user error is one line, without a traceback (DFPNET_TRACEBACK=1 asks for one).
    assert result.stderr.strip().splitlines()[-1] == (
        f"dfpnet-eval: error: depth ground-truth directory '{tmp_path / 'empty'}' holds no .png file"
    )
    assert "Traceback" not in result.stderr
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfpnet_tf.evaluation.cli",
            "--task=depth",
            f"--pred={tmp_path / 'preds.npy'}",
            f"--gt={tmp_path / 'empty'}",
        ],
        capture_output=True,
        text=True,
        env=dict(_ENV, DFPNET_TRACEBACK="1"),
        timeout=120,
    )
    assert (
        result.returncode != 0
        and "Traceback" in result.stderr
        and "FileNotFoundError" in result.stderr
    )
    # H and W swapped: refused, not stretched to the ground truth's shape and scored.
    np.save(str(tmp_path / "swapped.npy"), np.ascontiguousarray(np.transpose(preds, (0, 2, 1))))
    result = eval_cli(
        "--task=depth", f"--pred={tmp_path / 'swapped.npy'}", f"--gt={gt_dir}", expect_ok=False
    )
    assert result.stderr.strip().splitlines()[-1] == (
        f"dfpnet-eval: error: {gt_dir / '0000000000.png'} (prediction {tmp_path / 'swapped.npy'}[0]): the prediction "
        "is 48x20 (H x W, aspect 0.417) but its ground truth is 40x96 (aspect 2.400); expected the same aspect ratio "
        "within a factor 1.1, since resizing would stretch it (are H and W swapped?)"
    )
    result = eval_cli("--task=depth", f"--gt={gt_dir}", expect_ok=False)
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
    result = eval_cli("--task=flow", f"--pred={pred_dir}", f"--gt={occ_dir}", f"--json_out={out}")
    metrics = json.loads(out.read_text())
    # Flows of up to 20 px on a 16x24 image carry many pixels out of it.
    assert list(metrics) == ["epe", "fl", "epe_out", "out_pct", "epe_noc", "fl_noc"]
    occ = flow.evaluate_flow(preds, gts, occ_valid).metrics
    assert metrics["epe_out"] == pytest.approx(occ["epe_out"])
    noc = flow.evaluate_flow(preds, gts, noc_valid).metrics
    assert metrics["epe"] == pytest.approx(occ["epe"]) and metrics["fl"] == pytest.approx(occ["fl"])
    assert metrics["epe_noc"] == pytest.approx(noc["epe"]) and metrics["fl_noc"] == pytest.approx(
        noc["fl"]
    )
    assert "| DFPNet (Ours) (noc) |" in result.stdout and "ER (%)" in result.stdout


def test_flow_files_sintel_and_size_mismatch(tmp_path):
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    gt = np.zeros((8, 8, 2), np.float32)
    assert cv2.writeOpticalFlow(str(gt_dir / "frame_0001.flo"), gt)
    formats.write_kitti_flow_png(str(pred_dir / "frame_0001.png"), np.full((8, 8, 2), [3.0, 4.0]))
    out = tmp_path / "sintel.json"
    result = eval_cli("--task=flow", f"--pred={pred_dir}", f"--gt={gt_dir}", f"--json_out={out}")
    assert json.loads(out.read_text()) == {"epe": pytest.approx(5.0), "fl": pytest.approx(100.0)}
    assert "|  | EPE ↓ |" in result.stdout
    formats.write_kitti_flow_png(str(pred_dir / "frame_0001.png"), np.zeros((8, 6, 2)))
    result = eval_cli("--task=flow", f"--pred={pred_dir}", f"--gt={gt_dir}", expect_ok=False)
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
    result = eval_cli(
        "--task=pose",
        f"--pred={tmp_path / 'pred.txt'}",
        f"--gt={tmp_path / '09.txt'}",
        f"--json_out={out}",
    )
    metrics = json.loads(out.read_text())
    assert list(metrics) == ["ate_mean", "ate_std"]
    assert metrics["ate_mean"] == pytest.approx(0.0, abs=1e-9)
    assert "|  | Seq 09 |" in result.stdout and "evaluated 3 5-frame window(s)" in result.stdout
    formats.write_poses_file(str(tmp_path / "short.txt"), scaled[:6])
    result = eval_cli(
        "--task=pose",
        f"--pred={tmp_path / 'short.txt'}",
        f"--gt={tmp_path / '09.txt'}",
        expect_ok=False,
    )
    assert "6 prediction(s)" in result.stderr and "7 ground-truth" in result.stderr


def test_depth_files_velodyne_ground_truth(tmp_path, velodyne_drive):
    split = tmp_path / "test_files.txt"
    split.write_text(f"{fx.VELODYNE_DRIVE} 0 l\n")
    np.save(str(tmp_path / "preds.npy"), np.full((1, 12, 20), 3.0, np.float32))
    out = tmp_path / "eigen.json"
    eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'preds.npy'}",
        f"--gt={tmp_path}",
        "--gt_type=velodyne",
        f"--split_file={split}",
        "--crop=none",
        f"--json_out={out}",
    )
    # Two lidar pixels, 10 m and 5 m; a constant prediction is scaled to their median 7.5 m.
    metrics = json.loads(out.read_text())
    assert metrics["abs_rel"] == pytest.approx((2.5 / 10 + 2.5 / 5) / 2)
    assert metrics["rmse"] == pytest.approx(2.5)
    assert (
        metrics["a1"] == 0.0 and metrics["a2"] == 1.0
    )  # ratios 1.33 and 1.5: above 1.25, below 1.5625


def test_depth_files_cityscapes_table(tmp_path):
    disparity_dir, camera_dir = tmp_path / "disparity" / "bonn", tmp_path / "camera" / "bonn"
    disparity_dir.mkdir(parents=True)
    camera_dir.mkdir(parents=True)
    raw = np.full((8, 16), 257, np.uint16)
    raw[6:] = 513  # the bottom quarter (ego car) is cut off and would not match the prediction
    assert cv2.imwrite(str(disparity_dir / "bonn_000001_000019_disparity.png"), raw)
    (camera_dir / "bonn_000001_000019_camera.json").write_text(
        json.dumps({"extrinsic": {"baseline": 0.25}, "intrinsic": {"fx": 100.0}})
    )
    np.save(str(tmp_path / "preds.npy"), np.full((1, 6, 16), 3.0, np.float32))
    out = tmp_path / "cs.json"
    result = eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'preds.npy'}",
        f"--gt={tmp_path / 'disparity'}",
        "--gt_type=cityscapes",
        f"--camera_dir={tmp_path / 'camera'}",
        "--crop=none",
        "--train_data=CS",
        f"--json_out={out}",
    )
    assert json.loads(out.read_text())["abs_rel"] == pytest.approx(0.0, abs=1e-7)
    assert "| DFPNet (Ours) | CS | 0.000 |" in result.stdout  # Table 2 has no model-size column


def test_flow_files_middlebury_unknown_ground_truth_is_left_out(tmp_path):
    # A Sintel-style .flo whose unknown pixels hold 1e10; scored as flow they would give an EPE of
    # ~1e10.
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    gt = np.zeros((4, 4, 2), np.float32)
    gt[:2] = 1e10
    assert cv2.writeOpticalFlow(str(gt_dir / "frame_0001.flo"), gt)
    assert cv2.writeOpticalFlow(
        str(pred_dir / "frame_0001.flo"), np.full((4, 4, 2), [3.0, 4.0], np.float32)
    )
    out = tmp_path / "sintel.json"
    eval_cli("--task=flow", f"--pred={pred_dir}", f"--gt={gt_dir}", f"--json_out={out}")
    assert json.loads(out.read_text()) == {"epe": pytest.approx(5.0), "fl": pytest.approx(100.0)}


def _kitti_2015_fixture(root, count=2):
    """training/flow_occ, flow_noc and obj_map as KITTI flow 2015 ships them, and .flo
    predictions."""
    rng = np.random.default_rng(5)
    training = root / "training"
    for name in ("flow_occ", "flow_noc", "obj_map"):
        (training / name).mkdir(parents=True)
    (root / "pred").mkdir()
    expected = {"occ": [], "noc": []}
    for i in range(count):
        gt = np.round(rng.uniform(-30, 30, size=(12, 20, 2)) * 64) / 64
        occ = rng.uniform(size=(12, 20)) < 0.9
        noc = occ & (rng.uniform(size=(12, 20)) < 0.8)
        objects = np.zeros((12, 20), np.uint8)
        objects[3:8, 4:12] = 1
        objects[8:, 14:] = 2
        pred = (gt + rng.normal(scale=3.0, size=gt.shape)).astype(np.float32)
        pred[objects > 0] += 6.0  # worse on the cars, so Fl-fg and Fl-bg differ
        name = f"{i:06d}_10"
        formats.write_kitti_flow_png(str(training / "flow_occ" / f"{name}.png"), gt, occ)
        formats.write_kitti_flow_png(str(training / "flow_noc" / f"{name}.png"), gt, noc)
        assert cv2.imwrite(str(training / "obj_map" / f"{name}.png"), objects)
        assert cv2.writeOpticalFlow(str(root / "pred" / f"{name}.flo"), pred)
        expected["occ"].append((pred, gt, occ, objects))
        expected["noc"].append((pred, gt, noc, objects))
    return training, expected


def test_flow_files_kitti_2015_background_and_foreground_columns(tmp_path):
    training, expected = _kitti_2015_fixture(tmp_path)
    out = tmp_path / "kitti2015.json"
    result = eval_cli(
        "--task=flow",
        f"--pred={tmp_path / 'pred'}",
        f"--gt={training / 'flow_occ'}",
        f"--json_out={out}",
    )
    metrics = json.loads(out.read_text())
    for suffix, items in (("", expected["occ"]), ("_noc", expected["noc"])):
        library = flow.evaluate_flow(
            *zip(*[item[:3] for item in items]), objects=[item[3] for item in items]
        ).metrics
        for key in ("epe", "fl", "fl_bg", "fl_fg", "epe_fg"):
            assert metrics[key + suffix] == pytest.approx(library[key], rel=1e-6), key + suffix
        if not suffix:
            for key in flow.FLOW_OUT_KEYS:
                assert metrics[key] == pytest.approx(library[key], rel=1e-6), key
    assert not any(key + "_noc" in metrics for key in flow.FLOW_OUT_KEYS)
    assert metrics["fl_fg"] > metrics["fl_bg"]
    assert "| All pixels |" in result.stdout and "| Non-occluded pixels |" in result.stdout
    assert (
        "Fl-bg (%)" in result.stdout
        and "fl_fg over the 2 of 2 image(s) with object pixels" in result.stdout
        and "epe_out over the 2 of 2 image(s) with pixels that leave the image" in result.stdout
    )
    # Without obj_map/ the object columns are absent, not zero.
    os.rename(training / "obj_map", tmp_path / "elsewhere")
    eval_cli(
        "--task=flow",
        f"--pred={tmp_path / 'pred'}",
        f"--gt={training / 'flow_occ'}",
        f"--json_out={out}",
    )
    # Without obj_map/ the object columns are absent, and epe_fg_out with them.
    assert list(json.loads(out.read_text())) == [
        "epe",
        "fl",
        "epe_out",
        "out_pct",
        "epe_noc",
        "fl_noc",
    ]
    # An explicit --obj_map that lacks a file names it.
    os.remove(tmp_path / "elsewhere" / "000001_10.png")
    result = eval_cli(
        "--task=flow",
        f"--pred={tmp_path / 'pred'}",
        f"--gt={training / 'flow_occ'}",
        f"--obj_map={tmp_path / 'elsewhere'}",
        expect_ok=False,
    )
    assert "1 object map(s) missing" in result.stderr and "000001_10.png" in result.stderr


def _synthetic_drive(root, frames=4, with_objects=True):
    """A drive in the dfpnet-synth layout (depth, flow_occ, obj_map per frame; no images needed in
    file mode)."""
    rng = np.random.default_rng(6)
    drive = root / "2000_01_01" / "2000_01_01_drive_0000_sync"
    depth_dir = drive / "proj_depth" / "groundtruth" / "image_02"
    for directory in (depth_dir, drive / "flow_occ", drive / "obj_map"):
        directory.mkdir(parents=True)
    truth = []
    for i in range(frames):
        depth_gt = np.round(rng.uniform(3.0, 50.0, size=(16, 24)) * 256) / 256
        objects = np.zeros((16, 24), np.uint8)
        if i != 1:  # frame 1 shows no car
            objects[8:13, 5:15] = 1 + i
        formats.write_depth_png(str(depth_dir / f"{i:010d}.png"), depth_gt)
        if with_objects:
            assert cv2.imwrite(str(drive / "obj_map" / f"{i:010d}.png"), objects)
        flow_gt = None
        if i < frames - 1:
            flow_gt = np.round(rng.uniform(-5, 5, size=(16, 24, 2)) * 64) / 64
            formats.write_kitti_flow_png(str(drive / "flow_occ" / f"{i:010d}.png"), flow_gt)
        truth.append((depth_gt, flow_gt, objects))
    return drive, truth


def test_depth_and_flow_files_on_synthetic_car_pixels(tmp_path):
    drive, truth = _synthetic_drive(tmp_path)
    rng = np.random.default_rng(7)
    depth_preds = rng.uniform(1.0, 9.0, size=(4, 16, 24)).astype(np.float32)
    np.save(str(tmp_path / "depth.npy"), depth_preds)
    out = tmp_path / "depth.json"
    result = eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'depth.npy'}",
        f"--gt={drive / 'proj_depth' / 'groundtruth' / 'image_02'}",
        f"--json_out={out}",
        "--crop=none",
    )
    metrics = json.loads(out.read_text())
    library = depth.evaluate_depth(
        list(depth_preds), [t[0] for t in truth], objects=[t[2] for t in truth], crop="none"
    )
    assert list(metrics) == list(depth.DEPTH_KEYS) + ["abs_rel_fg"]
    assert metrics["abs_rel_fg"] == pytest.approx(library.metrics["abs_rel_fg"], rel=1e-9)
    assert "abs_rel_fg over the 3 of 4 image(s) with object pixels" in result.stdout
    pred_dir = tmp_path / "flow_pred"
    pred_dir.mkdir()
    flow_preds = []
    for i in range(3):
        flow_preds.append(rng.normal(scale=2.0, size=(16, 24, 2)).astype(np.float32))
        formats.write_flo(str(pred_dir / f"{i:010d}.flo"), flow_preds[-1])
    eval_cli("--task=flow", f"--pred={pred_dir}", f"--gt={drive / 'flow_occ'}", f"--json_out={out}")
    metrics = json.loads(out.read_text())
    library = flow.evaluate_flow(
        flow_preds, [t[1] for t in truth[:3]], objects=[t[2] for t in truth[:3]]
    ).metrics
    assert metrics["epe_fg"] == pytest.approx(library["epe_fg"], rel=1e-6)
    # Without obj_map/ (a drive rendered before the maps existed) the keys are absent.
    no_objects, _ = _synthetic_drive(tmp_path / "old", with_objects=False)
    os.rmdir(no_objects / "obj_map")
    eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'depth.npy'}",
        f"--gt={no_objects / 'proj_depth' / 'groundtruth' / 'image_02'}",
        f"--json_out={out}",
    )
    assert list(json.loads(out.read_text())) == list(depth.DEPTH_KEYS)


def _infer_output(out, drive, truth):
    """The files dfpnet-infer writes for a frame folder of len(truth) frames (no model: known
    predictions)."""
    rng = np.random.default_rng(8)
    for name in ("depth", "flow", "occlusion"):
        (out / name).mkdir(parents=True)
    names = [f"{i:010d}.png" for i in range(len(truth))]
    lines, depths, flows = [], [], []
    for k in range(len(truth) - 1):
        depths.append(rng.uniform(1.0, 9.0, size=(16, 24)).astype(np.float32))
        flows.append(rng.normal(scale=2.0, size=(16, 24, 2)).astype(np.float32))
        np.save(str(out / "depth" / f"{k:06d}.npy"), depths[-1])
        assert cv2.imwrite(str(out / "depth" / f"{k:06d}.png"), np.zeros((16, 24, 3), np.uint8))
        formats.write_flo(str(out / "flow" / f"{k:06d}.flo"), flows[-1])
        assert cv2.imwrite(
            str(out / "flow" / f"{k:06d}.png"), np.zeros((16, 24, 3), np.uint8)
        )  # the picture
        lines.append(f"{k:06d} {names[k]} {names[k + 1]}")
    (out / "pairs.txt").write_text("\n".join(lines) + "\n")
    return depths, flows


def test_infer_output_folders_pair_with_the_ground_truth_by_frame_name(tmp_path):
    drive, truth = _synthetic_drive(tmp_path / "synth", frames=4)
    out = tmp_path / "infer"
    depths, flows = _infer_output(out, drive, truth)
    gt_depth = drive / "proj_depth" / "groundtruth" / "image_02"
    # Frames 0..2 have a prediction; frame 3, the last, ends no pair: it is left out and reported.
    expected = depth.evaluate_depth(
        depths, [t[0] for t in truth[:3]], objects=[t[2] for t in truth[:3]]
    ).metrics
    for pred in (out, out / "depth"):
        result = eval_cli(
            "--task=depth",
            f"--pred={pred}",
            f"--gt={gt_depth}",
            f"--json_out={tmp_path / 'd.json'}",
        )
        metrics = json.loads((tmp_path / "d.json").read_text())
        assert metrics == {key: pytest.approx(value, rel=1e-9) for key, value in expected.items()}
        assert (
            "1 ground-truth item(s) without a prediction left out: 0000000003.png" in result.stdout
        )
    expected = flow.evaluate_flow(
        flows, [t[1] for t in truth[:3]], objects=[t[2] for t in truth[:3]]
    ).metrics
    result = eval_cli(
        "--task=flow",
        f"--pred={out / 'flow'}",
        f"--gt={drive / 'flow_occ'}",
        f"--json_out={tmp_path / 'f.json'}",
    )
    metrics = json.loads((tmp_path / "f.json").read_text())
    assert metrics == {key: pytest.approx(value, rel=1e-6) for key, value in expected.items()}
    assert "without a prediction" not in result.stdout
    # Shifted names pair with other frames' ground truth: the pairing is by name, not by order.
    (out / "pairs.txt").write_text(
        "000000 0000000001.png x\n000001 0000000002.png x\n000002 missing.png x\n"
    )
    result = eval_cli(
        "--task=flow",
        f"--pred={out}",
        f"--gt={drive / 'flow_occ'}",
        f"--json_out={tmp_path / 'f.json'}",
    )
    shifted = flow.evaluate_flow(
        flows[:2], [t[1] for t in truth[1:3]], objects=[t[2] for t in truth[1:3]]
    ).metrics
    assert json.loads((tmp_path / "f.json").read_text())["epe"] == pytest.approx(
        shifted["epe"], rel=1e-6
    )
    assert "1 prediction(s) for frames without ground truth ignored: 000002.flo" in result.stdout
    (out / "pairs.txt").write_text("000000 a.png b.png\n")
    result = eval_cli("--task=flow", f"--pred={out}", f"--gt={drive / 'flow_occ'}", expect_ok=False)
    assert "have no line in" in result.stderr and "000001.flo" in result.stderr


def test_depth_velodyne_split_by_name_and_unknown_split(tmp_path):
    np.save(str(tmp_path / "preds.npy"), np.ones((697, 4, 4), np.float32))
    # The shipped Eigen split resolves by name: its first frame's drive is then looked for under
    # --gt.
    result = eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'preds.npy'}",
        f"--gt={tmp_path}",
        "--gt_type=velodyne",
        "--split=eigen",
        expect_ok=False,
    )
    assert "2011_09_26/calib_velo_to_cam.txt" in result.stderr
    result = eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'preds.npy'}",
        f"--gt={tmp_path}",
        "--gt_type=velodyne",
        "--split=eigen_typo",
        expect_ok=False,
    )
    assert "'eigen_typo' is neither a shipped split (eigen, eigen_benchmark" in result.stderr


@pytest.mark.parametrize(
    "args,message",
    [
        (
            ["--task=depth,depth"],
            "--task=depth,depth: expected depth, flow or pose, each at most once",
        ),
        (
            ["--task=depth,normals"],
            "--task=depth,normals: expected depth, flow or pose, each at most once",
        ),
        (
            ["--task=depth,flow", "--pred=p.npy", "--gt=g"],
            "prediction-file mode scores one task per call",
        ),
        (
            [
                "--task=depth,flow",
                "--model=m",
                "--dataset=synthetic",
                "--data_dir=d",
                "--json_out=out.json",
            ],
            "--json_out=out.json with 2 tasks: expected a path with {task} in it",
        ),
    ],
)
def test_a_bad_task_list_is_named(args, message):
    result = eval_cli(*args, expect_ok=False)
    assert message in result.stderr, result.stderr
