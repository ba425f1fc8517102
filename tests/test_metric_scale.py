"""Metric scale from the camera height (dfpnet_tf.evaluation.metric_scale) and its use by
dfpnet-eval and dfpnet-infer.

Depth maps are rendered analytically from a ground plane at a known height under a known K, so every
fit has an exact answer: the factor the map was multiplied by.
"""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from support.processes import eval_cli

from dfpnet_tf import formats
from dfpnet_tf.evaluation import depth, metric_scale
from dfpnet_tf.export import infer

ENV = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"}
HEIGHT, WIDTH = 96, 128
K = np.array([[110.0, 0.0, 63.5], [0.0, 105.0, 40.0], [0.0, 0.0, 1.0]])
CAMERA_HEIGHT = 1.65
# a wall this far ahead closes the view above the road (and gives the ground truth a valid top)
FAR = 30.0


def _rotation(pitch_deg=0.0, roll_deg=0.0):
    """Camera-to-road rotation: pitch about x, then roll about z."""
    p, r = np.deg2rad(pitch_deg), np.deg2rad(roll_deg)
    pitch = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    roll = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return pitch @ roll


def _rays(intrinsics=K, height=HEIGHT, width=WIDTH):
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return (
        np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(intrinsics).T
    )  # [H, W, 3], z = 1


def _road_depth(pitch_deg=0.0, roll_deg=0.0, intrinsics=K, height=HEIGHT, width=WIDTH):
    """z-depth of the road `n . X = CAMERA_HEIGHT` (n = the road's down axis in the camera), closed
    by a wall at FAR."""
    normal = _rotation(pitch_deg, roll_deg).T @ np.array([0.0, 1.0, 0.0])
    along = _rays(intrinsics, height, width) @ normal
    with np.errstate(divide="ignore"):
        road = np.where(along > 0, CAMERA_HEIGHT / along, np.inf)
    return np.minimum(road, FAR)


def _camera_band_mask(rows=0.4):
    mask = np.zeros((HEIGHT, WIDTH), bool)
    mask[HEIGHT - int(round(rows * HEIGHT)) :] = True
    return mask


# --- the fit ---------------------------------------------------------------------------------------------


def test_a_rendered_road_gives_back_its_factor_exactly():
    assert _road_depth()[HEIGHT - int(0.4 * HEIGHT) :].max() < FAR  # the band sees only road
    for factor in (0.037, 1.0, 12.5):
        fit = metric_scale.camera_height_scale(_road_depth() * factor, K, CAMERA_HEIGHT)
        assert fit.scale == pytest.approx(1.0 / factor, rel=1e-6)
        assert fit.distance == pytest.approx(CAMERA_HEIGHT * factor, rel=1e-6)
        np.testing.assert_allclose(fit.normal, [0, 1, 0], atol=1e-6)
        assert fit.inlier_share == 1.0 and fit.tilt_deg < 1e-3
        assert fit.num_points == int(round(0.4 * HEIGHT)) * WIDTH
    # [H, W, 1] works as [H, W]; float32 depth costs only its rounding.
    fit = metric_scale.camera_height_scale(
        (_road_depth() * 0.2).astype(np.float32)[..., None], K, CAMERA_HEIGHT
    )
    assert fit.scale == pytest.approx(5.0, rel=1e-6)


def test_a_tilted_camera_still_gives_its_height():
    for pitch, roll in ((4.0, 0.0), (-3.0, 2.0), (2.5, -1.5)):
        fit = metric_scale.camera_height_scale(_road_depth(pitch, roll) * 0.5, K, CAMERA_HEIGHT)
        assert fit.scale == pytest.approx(2.0, rel=1e-6)
        expected_tilt = np.degrees(np.arccos(np.cos(np.deg2rad(pitch)) * np.cos(np.deg2rad(roll))))
        assert fit.tilt_deg == pytest.approx(expected_tilt, abs=1e-4)


def test_outliers_and_a_box_on_the_road_barely_move_the_scale():
    rng = np.random.default_rng(7)
    factor = 0.3
    noisy = _road_depth() * factor
    band = np.argwhere(_camera_band_mask())
    replaced = band[rng.choice(len(band), int(0.3 * len(band)), replace=False)]
    noisy[replaced[:, 0], replaced[:, 1]] = rng.uniform(0.5, 60.0, len(replaced)) * factor
    fit = metric_scale.camera_height_scale(noisy, K, CAMERA_HEIGHT)
    assert fit.scale == pytest.approx(1.0 / factor, rel=1e-3)
    assert 0.6 < fit.inlier_share < 0.8
    # A box 5 m ahead across the middle third of the image: its face hides the road behind it.
    boxed = _road_depth()
    boxed[:, 40:88] = np.minimum(boxed[:, 40:88], 5.0)
    assert np.mean(boxed[_camera_band_mask()] == 5.0) > 0.15
    fit = metric_scale.camera_height_scale(boxed * factor, K, CAMERA_HEIGHT)
    assert fit.scale == pytest.approx(1.0 / factor, rel=1e-3)
    # The same with the band cut to the bottom 30 % of rows and the central half of the columns.
    narrow = metric_scale.camera_height_scale(
        noisy, K, CAMERA_HEIGHT, metric_scale.GroundPlaneConfig(rows=0.3, columns=0.5)
    )
    assert narrow.scale == pytest.approx(1.0 / factor, rel=1e-3)


def test_one_seed_gives_one_fit():
    rng = np.random.default_rng(3)
    noisy = _road_depth() * (1 + 0.02 * rng.standard_normal((HEIGHT, WIDTH)))
    first = metric_scale.camera_height_scale(noisy, K, CAMERA_HEIGHT)
    again = metric_scale.camera_height_scale(noisy, K, CAMERA_HEIGHT)
    assert first.scale == again.scale and first.inlier_share == again.inlier_share
    assert first.scale == pytest.approx(1.0, rel=1e-2)


def test_failures_say_what_was_found():
    empty = np.full((HEIGHT, WIDTH), np.nan)
    empty[:10] = 5.0
    with pytest.raises(
        metric_scale.GroundPlaneError, match=r"0 valid point\(s\) in the bottom 40% .* at least 50"
    ):
        metric_scale.camera_height_scale(empty, K, CAMERA_HEIGHT)
    # A wall straight ahead (constant z-depth): every plane through its points faces the camera.
    with pytest.raises(metric_scale.GroundPlaneError, match="within 15 degrees of the down axis"):
        metric_scale.camera_height_scale(np.full((HEIGHT, WIDTH), 4.0), K, CAMERA_HEIGHT)
    # A ceiling: the plane lies above the camera (y = -1.65).
    x, z = np.meshgrid(np.linspace(-3, 3, 20), np.linspace(2, 20, 20))
    ceiling = np.stack([x.ravel(), np.full(x.size, -1.65), z.ravel()], axis=-1)
    with pytest.raises(metric_scale.GroundPlaneError, match="lies below the camera"):
        metric_scale.fit_ground_plane(ceiling, CAMERA_HEIGHT)
    # Random depths: no plane holds a fifth of them.
    rng = np.random.default_rng(0)
    with pytest.raises(
        metric_scale.GroundPlaneError, match=r"holds \d+\.\d% of the .* expected at least 20%"
    ):
        metric_scale.camera_height_scale(rng.uniform(1.0, 50.0, (HEIGHT, WIDTH)), K, CAMERA_HEIGHT)
    # One image row: its points lie in the plane of its viewing rays, through the camera centre.
    with pytest.raises(metric_scale.GroundPlaneError, match="camera centre|below the camera"):
        metric_scale.camera_height_scale(
            rng.uniform(1.0, 50.0, (HEIGHT, WIDTH)),
            K,
            CAMERA_HEIGHT,
            metric_scale.GroundPlaneConfig(rows=1 / HEIGHT, min_inlier_share=0.01),
        )
    with pytest.raises(ValueError, match="not a positive number of metres"):
        metric_scale.camera_height_scale(_road_depth(), K, -1.0)
    with pytest.raises(ValueError, match=r"expected a finite \[3, 3\]"):
        metric_scale.camera_height_scale(_road_depth(), np.eye(4), CAMERA_HEIGHT)
    with pytest.raises(ValueError, match=r"rows is 1.5; expected a fraction in \(0, 1\]"):
        metric_scale.GroundPlaneConfig(rows=1.5)


def test_intrinsics_for_another_size_and_from_a_field_of_view():
    # A pixel centre x of the original image is at (x + 0.5) s - 0.5 in the resized one.
    point = np.array([0.7, 0.4, 5.0])
    projected = K @ point / point[2]
    resized = metric_scale.intrinsics_for_size(K, (96, 128), (48, 320))
    projected_resized = resized @ point / point[2]
    np.testing.assert_allclose(
        projected_resized[:2], (projected[:2] + 0.5) * [320 / 128, 48 / 96] - 0.5, rtol=1e-12
    )
    # A road rendered at the resized K fits with that K to the same factor.
    small = _road_depth(intrinsics=resized, height=48, width=320) * 3.0
    assert metric_scale.camera_height_scale(small, resized, CAMERA_HEIGHT).scale == pytest.approx(
        1 / 3.0, rel=1e-6
    )
    fov = formats.intrinsics_from_fov(90.0, 60, 100)
    np.testing.assert_allclose(fov, [[50, 0, 49.5], [0, 50, 29.5], [0, 0, 1]])
    with pytest.raises(ValueError, match="outside"):
        formats.intrinsics_from_fov(180.0, 60, 100)


def test_scale_spread():
    spread = metric_scale.scale_spread([2.0] * 5)
    assert spread == {"scale_median": 2.0, "scale_p90_over_p10": 1.0, "scale_std_over_mean": 0.0}
    spread = metric_scale.scale_spread(np.arange(1.0, 12.0))
    assert spread["scale_median"] == 6.0 and spread["scale_p90_over_p10"] == pytest.approx(
        10.0 / 2.0
    )
    with pytest.raises(ValueError, match="non-empty"):
        metric_scale.scale_spread([])


def test_read_intrinsics_from_nine_numbers_and_kitti_calibration(tmp_path):
    plain = tmp_path / "K.txt"
    plain.write_text(
        "# fx 0 cx / 0 fy cy / 0 0 1\n" + "\n".join(" ".join(f"{v:.17g}" for v in row) for row in K)
    )
    np.testing.assert_array_equal(formats.read_intrinsics(str(plain)), K)
    (tmp_path / "four.txt").write_text("110, 105, 63.5, 40  # fx fy cx cy\n")
    np.testing.assert_array_equal(formats.read_intrinsics(str(tmp_path / "four.txt")), K)
    calib = tmp_path / "calib_cam_to_cam.txt"
    calib.write_text(
        "calib_time: 01-Jan-2000 00:00:00\nP_rect_02: "
        + " ".join(f"{v:.17g}" for v in np.hstack([K, [[11.5], [0.05], [0.003]]]).ravel())
        + "\n"
    )
    np.testing.assert_array_equal(formats.read_intrinsics(str(calib)), K)
    (tmp_path / "short.txt").write_text("1 2 3")
    with pytest.raises(ValueError, match="holds 3 numbers; expected 9"):
        formats.read_intrinsics(str(tmp_path / "short.txt"))
    (tmp_path / "other.txt").write_text("P_rect_00: " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(ValueError, match="no 'P_rect_02' entry"):
        formats.read_intrinsics(str(tmp_path / "other.txt"))


# --- dfpnet-eval ------------------------------------------------------------------------------------------


def _kitti_layout(tmp_path, count=3):
    """A KITTI raw day with one drive: calib_cam_to_cam.txt (P_rect_02 = K) and road-and-wall depth
    PNGs.

    Returns the ground-truth folder, the depths as read back from the PNGs and the exact depths they
    round.
    """
    date = tmp_path / "2000_01_01"
    gt_dir = date / "2000_01_01_drive_0000_sync" / "proj_depth" / "groundtruth" / "image_02"
    gt_dir.mkdir(parents=True)
    (date / "calib_cam_to_cam.txt").write_text(
        "P_rect_02: "
        + " ".join(f"{v:.17g}" for v in np.hstack([K, np.zeros((3, 1))]).ravel())
        + "\n"
    )
    gts, exact = [], []
    for i in range(count):
        exact.append(_road_depth(pitch_deg=i - 1.0))
        formats.write_depth_png(str(gt_dir / f"{i:010d}.png"), exact[-1])
        gts.append(formats.read_depth_png(str(gt_dir / f"{i:010d}.png")))
    return gt_dir, gts, exact


@pytest.mark.slow
def test_eval_camera_height_scaling_in_file_mode(tmp_path):
    gt_dir, gts, exact = _kitti_layout(tmp_path)
    factors = np.array([0.2, 0.5, 3.0])
    # Exact in the road band; 10 % too far above it: the metric AbsRel is known without any fit.
    above = ~_camera_band_mask()
    metres = np.stack([d * np.where(above, 1.1, 1.0) for d in exact])
    preds = (metres * factors[:, None, None]).astype(np.float32)
    np.save(str(tmp_path / "preds.npy"), preds)
    expected = depth.evaluate_depth(list(metres), gts, median_scaling=False).metrics
    out = tmp_path / "metric.json"
    result = eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'preds.npy'}",
        f"--gt={gt_dir}",
        "--scaling=camera_height",
        f"--camera_height_m={CAMERA_HEIGHT}",
        f"--json_out={out}",
    )
    metrics = json.loads(out.read_text())
    assert metrics["abs_rel"] == pytest.approx(expected["abs_rel"], rel=1e-5)
    # 10 % too far above the band, exact in it; the PNGs' 1/256 m steps change that a little.
    crop = depth.crop_mask(HEIGHT, WIDTH)
    assert expected["abs_rel"] == pytest.approx(0.1 * np.mean(above[crop]), rel=1e-2)
    scales = [entry["scale"] for entry in metrics["scale_per_image"]]
    np.testing.assert_allclose(scales, 1.0 / factors, rtol=1e-6)
    assert metrics["scale_median"] == pytest.approx(2.0, rel=1e-6)
    assert metrics["scale_p90_over_p10"] == pytest.approx(
        np.percentile(scales, 90) / np.percentile(scales, 10)
    )
    assert metrics["scale_fit_failures"] == 0 and metrics["camera_height_m"] == CAMERA_HEIGHT
    # The metrics are those of the predictions times the per-image fitted factors, nothing else.
    exact = depth.evaluate_depth(
        list(preds * np.array(scales)[:, None, None]), gts, median_scaling=False
    ).metrics
    assert {k: metrics[k] for k in exact} == {
        k: pytest.approx(v, rel=1e-6) for k, v in exact.items()
    }
    assert (
        "scale median 2" in result.stdout
        and "| image | scale | inlier share | tilt (deg) |" in result.stdout
    )

    # The same K from a file of 9 numbers, and a prediction at half the size: K follows the
    # prediction.
    (tmp_path / "K.txt").write_text(" ".join(f"{v:.17g}" for v in K.ravel()))
    half = np.stack(
        [cv2.resize(p, (WIDTH // 2, HEIGHT // 2), interpolation=cv2.INTER_NEAREST) for p in preds]
    )
    np.save(str(tmp_path / "half.npy"), half)
    out_half = tmp_path / "half.json"
    eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'half.npy'}",
        f"--gt={gt_dir}",
        "--scaling=camera_height",
        f"--camera_height_m={CAMERA_HEIGHT}",
        f"--intrinsics={tmp_path / 'K.txt'}",
        f"--json_out={out_half}",
    )
    # Nearest-neighbour subsampling keeps pixels (2i, 2j) only: not at the half-pixel centres, so ~1
    # % off.
    np.testing.assert_allclose(
        [e["scale"] for e in json.loads(out_half.read_text())["scale_per_image"]],
        1.0 / factors,
        rtol=3e-2,
    )

    # A prediction with no ground (a wall) is left out and reported, not scaled by its ground truth.
    preds[1] = 4.0
    np.save(str(tmp_path / "wall.npy"), preds)
    out_wall = tmp_path / "wall.json"
    result = eval_cli(
        "--task=depth",
        f"--pred={tmp_path / 'wall.npy'}",
        f"--gt={gt_dir}",
        "--scaling=camera_height",
        f"--camera_height_m={CAMERA_HEIGHT}",
        f"--json_out={out_wall}",
    )
    metrics = json.loads(out_wall.read_text())
    assert metrics["scale_fit_failures"] == 1 and len(metrics["scale_per_image"]) == 2
    assert metrics["scale_fit_failed"][0]["image"].endswith(
        f"0000000001.png (prediction {tmp_path / 'wall.npy'}[1])"
    )
    assert "fit failed:" in result.stdout and "evaluated 2 image(s)" in result.stdout


@pytest.mark.slow
def test_eval_scaling_flags(tmp_path):
    gt_dir, gts, _ = _kitti_layout(tmp_path, count=2)
    preds = np.stack([gt * 0.5 for gt in gts]).astype(np.float32)
    np.save(str(tmp_path / "preds.npy"), preds)
    pred, gt = f"--pred={tmp_path / 'preds.npy'}", f"--gt={gt_dir}"
    # --median_scaling=false alone still means no scaling.
    eval_cli(
        "--task=depth", pred, gt, "--median_scaling=false", f"--json_out={tmp_path / 'old.json'}"
    )
    eval_cli("--task=depth", pred, gt, "--scaling=none", f"--json_out={tmp_path / 'none.json'}")
    old, none = (json.loads((tmp_path / name).read_text()) for name in ("old.json", "none.json"))
    assert old == none and old["abs_rel"] == pytest.approx(0.5, rel=1e-6)
    result = eval_cli(
        "--task=depth",
        pred,
        gt,
        "--median_scaling=false",
        "--scaling=camera_height",
        "--camera_height_m=1.65",
        expect_ok=False,
    )
    assert (
        "--median_scaling=false means --scaling=none, but --scaling=camera_height was given"
        in result.stderr
    )
    result = eval_cli("--task=depth", pred, gt, "--scaling=camera_height", expect_ok=False)
    assert "--scaling=camera_height needs --camera_height_m" in result.stderr
    result = eval_cli("--task=depth", pred, gt, "--camera_height_m=1.65", expect_ok=False)
    assert "are for --scaling=camera_height, not --scaling=median" in result.stderr
    # Ground truth without a calibration beside it needs --intrinsics.
    bare = tmp_path / "bare"
    bare.mkdir()
    for path in sorted(gt_dir.iterdir()):
        (bare / path.name).write_bytes(path.read_bytes())
    result = eval_cli(
        "--task=depth",
        pred,
        f"--gt={bare}",
        "--scaling=camera_height",
        "--camera_height_m=1.65",
        expect_ok=False,
    )
    assert "give --intrinsics=FILE" in result.stderr.strip().splitlines()[-1]


# --- dfpnet-infer -----------------------------------------------------------------------------------------


def _infer_folder(tmp_path, factors, with_poses=True):
    """A dfpnet-infer output folder written by hand: road depth times factors[k], and known pose
    vectors."""
    out = tmp_path / "infer"
    (out / "depth").mkdir(parents=True)
    for k, factor in enumerate(factors):
        np.save(
            str(out / "depth" / f"{k:06d}.npy"),
            (_road_depth(pitch_deg=0.5 * k) * factor).astype(np.float32),
        )
    (out / "pairs.txt").write_text(
        "".join(f"{k:06d} {k:04d}.png {k + 1:04d}.png\n" for k in range(len(factors)))
    )
    vectors = np.array(
        [[0.01 * k, 0.0, -0.8 * f, 0.0, 0.002 * k, 0.0] for k, f in enumerate(factors)]
    )
    if with_poses:
        np.savetxt(str(out / "pose_vectors.txt"), vectors, fmt="%.9g")
    return out, vectors


def test_infer_writes_metric_depth_scales_and_trajectory(tmp_path):
    factors = [0.25, 0.3, 0.4]
    out, vectors = _infer_folder(tmp_path, factors)
    scales = infer.write_metric_outputs(str(out), CAMERA_HEIGHT, intrinsics=K)
    np.testing.assert_allclose(scales, 1.0 / np.array(factors), rtol=1e-5)
    for k in range(3):
        metric = np.load(out / "depth_metric" / f"{k:06d}.npy")
        assert metric.dtype == np.float32
        np.testing.assert_allclose(metric, _road_depth(pitch_deg=0.5 * k), rtol=1e-5)
    lines = (out / "metric_scale.txt").read_text().split("\n")
    assert (
        lines[0].split()[0] == "000000"
        and lines[0].split()[2] == "fit"
        and float(lines[0].split()[3]) == 1.0
    )
    # Each pair's translation in metres: the network's -0.8 f forward step is 0.8 m whatever f.
    metric_vectors = vectors.copy()
    metric_vectors[:, :3] /= np.array(factors)[:, None]
    trajectory = formats.read_poses_file(str(out / "trajectory_metric.txt"))
    np.testing.assert_allclose(trajectory, infer.accumulate_poses(metric_vectors), atol=1e-5)
    assert np.linalg.norm(trajectory[1, :3, 3]) == pytest.approx(0.8, rel=1e-5)
    assert cv2.imread(str(out / "trajectory_metric.png")).shape == (512, 512, 3)


def test_infer_metric_fallback_and_errors(tmp_path):
    out, _ = _infer_folder(tmp_path, [0.5, 0.5, 0.25], with_poses=False)
    np.save(
        str(out / "depth" / "000001.npy"), np.full((HEIGHT, WIDTH), 3.0, np.float32)
    )  # a wall: no ground
    scales = infer.write_metric_outputs(
        str(out), CAMERA_HEIGHT, fov_deg=2 * np.degrees(np.arctan(64 / 110.0))
    )
    # --fov_deg's K (fx = fy = 110, centred) is not K: close, not exact; the wall takes the median
    # of the others.
    assert scales[1] == np.median(scales[[0, 2]])
    assert (out / "metric_scale.txt").read_text().split("\n")[1].split()[2:] == ["median", "nan"]
    assert not (out / "trajectory_metric.txt").exists()
    for k in range(3):
        np.save(str(out / "depth" / f"{k:06d}.npy"), np.full((HEIGHT, WIDTH), 3.0, np.float32))
    with pytest.raises(ValueError, match="failed on all 3 frame"):
        infer.write_metric_outputs(str(out), CAMERA_HEIGHT, intrinsics=K)
    (out / "pairs.txt").write_text("\n")
    with pytest.raises(ValueError, match="pairs.txt lists no frame pairs"):
        infer.write_metric_outputs(str(out), CAMERA_HEIGHT, intrinsics=K)
    with pytest.raises(ValueError, match="--intrinsics=FILE .* or --fov_deg=N"):
        infer.check_metric_options(CAMERA_HEIGHT)
    with pytest.raises(ValueError, match="are for --camera_height_m"):
        infer.check_metric_options(None, fov_deg=60.0)


@pytest.mark.slow
def test_infer_metric_options_fail_in_one_line_before_the_model_loads(tmp_path):
    out, _ = _infer_folder(tmp_path, [0.5, 0.5])
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfpnet_tf.export.infer",
            f"--model={tmp_path / 'no_model'}",
            f"--input={out / 'depth'}",
            f"--out={tmp_path / 'o'}",
            "--camera_height_m=1.65",
        ],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
        check=False,
    )
    assert done.returncode != 0
    assert (
        done.stderr.strip()
        .splitlines()[-1]
        .startswith(
            "dfpnet-infer: error: --camera_height_m needs the camera "
            "intrinsics: give --intrinsics=FILE"
        )
    )
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfpnet_tf.export.infer",
            f"--model={tmp_path / 'no_model'}",
            f"--input={out / 'depth'}",
            f"--out={tmp_path / 'o'}",
            "--camera_height_m=1.65",
            "--fov_deg=60",
            "--tasks=pose",
        ],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
        check=False,
    )
    assert done.returncode != 0 and "--tasks must include depth" in done.stderr
