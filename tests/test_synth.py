"""Tests for the synthetic street-scene generator (data_pipeline.synth, `dfpnet-synth`).

Oracles: a brute-force ray caster (every box against every ray, float64, no culling), `cv2.remap`
warping, `dfpnet_tf.geometry.rigid_flow`, the file formats' readers, exact cases (a pure rotation
occludes nothing), and for the classic style the digest of its output recorded before the kitti
style existed.
"""

import dataclasses
import filecmp
import glob
import hashlib
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from support import benchmarks

from data_pipeline.synth import SyntheticSequence, check_arguments, drive_name, generate, render
from data_pipeline.synth import scene as scene_lib
from dfpnet_tf import formats

H, W = 64, 192
STYLES = ("classic", "kitti")


@pytest.fixture(scope="module", params=STYLES)
def moving_sequence(request):
    return SyntheticSequence(0, 4, H, W, seed=3, moving_cars=True, style=request.param)


@pytest.fixture(scope="module", params=STYLES)
def static_sequence(request):
    return SyntheticSequence(1, 3, H, W, seed=5, moving_cars=False, style=request.param)


def _brute_force_depth(scene, frame, K, pose, points):
    """Nearest hit depth of each ray, testing every box against every ray in its frame, float64
    (no culling)."""
    origin = pose[:3, 3]
    cam = np.stack(
        [
            (points[:, 0] - K[0, 2]) / K[0, 0],
            (points[:, 1] - K[1, 2]) / K[1, 1],
            np.ones(len(points)),
        ],
        axis=1,
    )
    dirs = cam @ pose[:3, :3].T
    depth = (scene.background_z - origin[2]) / dirs[:, 2]
    with np.errstate(divide="ignore"):
        ground = np.where(dirs[:, 1] > 0, (scene.ground_y - origin[1]) / dirs[:, 1], np.inf)
    depth = np.minimum(depth, ground)
    prim = np.where(ground <= depth, render.PRIM_GROUND, render.PRIM_BACKGROUND)
    yaw, box_origin = scene.box_poses(frame)
    with np.errstate(divide="ignore", invalid="ignore"):
        for b in range(len(yaw)):
            # World = R(yaw) local + origin, so local = R^T (world - origin); row vectors: v @ R.
            turn = scene_lib.rotation_yaw(yaw[b])
            local_origin = (origin - box_origin[b]) @ turn
            local_dirs = dirs @ turn
            t0 = (scene.box_min[b] - local_origin) / local_dirs
            t1 = (scene.box_max[b] - local_origin) / local_dirs
            near = np.nanmax(np.minimum(t0, t1), axis=1)
            far = np.nanmin(np.maximum(t0, t1), axis=1)
            hit = (near <= far) & (near > 0) & (near < depth)
            depth = np.where(hit, near, depth)
            prim = np.where(hit, render.PRIM_FIRST_BOX + b, prim)
    return depth, prim


def test_culled_ray_casting_matches_brute_force(moving_sequence):
    seq = moving_sequence
    for i in (0, 3):
        out = seq.frame(i)
        depth, prim = _brute_force_depth(
            seq.scene, i, seq.K, seq.street_poses[i], render.pixel_grid(H, W)
        )
        # Primitive ids can differ only where two surfaces meet within float32 round-off.
        assert np.mean(out["prim"].ravel() == prim) > 0.999
        same = out["prim"].ravel() == prim
        np.testing.assert_allclose(out["depth"].ravel()[same], depth[same], rtol=1e-5)
        assert len(np.unique(prim)) > 10  # the view holds many boxes, so culling was exercised


def test_frame_outputs_shapes_and_ranges(moving_sequence):
    out = moving_sequence.frame(0)
    assert out["rgb"].shape == (H, W, 3) and out["rgb"].dtype == np.uint8
    assert out["depth"].shape == (H, W) and np.all(out["depth"] > 0)
    assert out["flow"].shape == (H, W, 2) and out["flow"].dtype == np.float32
    assert out["occluded"].dtype == bool and out["in_view"].dtype == bool
    assert out["rgb"].std() > 20  # textured, not flat
    assert "flow" not in moving_sequence.frame(3)  # the last frame has no successor


def test_classic_camera_moves_about_a_metre_per_frame():
    sequence = SyntheticSequence(1, 3, H, W, seed=5, moving_cars=False, style="classic")
    poses = sequence.poses
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert np.all((steps > 0.6) & (steps < 1.4))
    relative = np.linalg.inv(poses[1]) @ poses[0]
    angle = np.rad2deg(np.linalg.norm(cv2.Rodrigues(relative[:3, :3])[0]))
    assert angle < 2.0
    K = sequence.K
    # KITTI's P_rect_02 scaled from 1242x375: fx = 721.5377 * W / 1242.
    assert K[0, 0] == pytest.approx(721.5377 * W / 1242) and K[1, 1] == pytest.approx(
        721.5377 * H / 375
    )


@pytest.mark.parametrize("style", STYLES)
def test_frame_rate_scales_the_motion_per_frame(style):
    """The same seed at 30 Hz drives the same path, sampled three times as densely."""
    kitti = SyntheticSequence(1, 7, H, W, seed=5, frame_rate=10.0, style=style)
    dense = SyntheticSequence(1, 19, H, W, seed=5, frame_rate=30.0, style=style)
    default = SyntheticSequence(1, 7, H, W, seed=5, style=style)
    np.testing.assert_array_equal(default.poses, kitti.poses)  # 10 Hz is the default and unchanged
    steps_kitti = np.linalg.norm(np.diff(kitti.poses[:, :3, 3], axis=0), axis=1)
    steps_dense = np.linalg.norm(np.diff(dense.poses[:, :3, 3], axis=0), axis=1)
    if style == "classic":
        assert np.all((steps_dense > 0.6 / 3) & (steps_dense < 1.4 / 3))
    # Every third 30 Hz frame is (up to the integration of the heading) where the 10 Hz drive is.
    np.testing.assert_allclose(dense.poses[::3, :3, 3], kitti.poses[:, :3, 3], atol=0.02)
    assert steps_dense.sum() == pytest.approx(steps_kitti.sum(), rel=0.01)
    # ... and the ground-truth flow of a pair shrinks with it.
    flow_kitti = np.linalg.norm(kitti.frame(0)["flow"], axis=-1)
    flow_dense = np.linalg.norm(dense.frame(0)["flow"], axis=-1)
    assert np.median(flow_dense) < 0.5 * np.median(flow_kitti)


def test_static_flow_equals_geometry_rigid_flow(static_sequence):
    tf = pytest.importorskip("tensorflow")
    from dfpnet_tf import geometry

    seq = static_sequence
    for i in range(seq.frames - 1):
        out = seq.frame(i)
        T = np.linalg.inv(seq.poses[i + 1]) @ seq.poses[i]  # T_{i -> i+1}
        flow = geometry.rigid_flow(
            tf.constant(out["depth"][None, :, :, None], tf.float32),
            tf.constant(T[None], tf.float32),
            tf.constant(seq.K[None], tf.float32),
        )
        np.testing.assert_allclose(flow.numpy()[0], out["flow"], atol=2e-3)
        assert np.abs(out["flow"]).max() > 2.0  # the comparison is not between two zero fields


@pytest.mark.parametrize("style", STYLES)
@pytest.mark.parametrize("moving_cars", [False, True])
def test_warping_next_frame_by_gt_flow_reproduces_frame(moving_cars, style):
    seq = SyntheticSequence(2, 2, 96, 288, seed=11, moving_cars=moving_cars, style=style)
    first, second = seq.frame(0), seq.frame(1)
    grid = render.pixel_grid(96, 288).reshape(96, 288, 2).astype(np.float32)
    coords = grid + first["flow"]
    image_t = first["rgb"].astype(np.float32) / 255
    warped = cv2.remap(
        second["rgb"].astype(np.float32) / 255, coords[..., 0], coords[..., 1], cv2.INTER_LINEAR
    )
    error = np.abs(warped - image_t).mean(axis=2)
    visible = first["in_view"] & ~first["occluded"]
    # Away from the image border, where bilinear sampling reads outside the image.
    visible[:2], visible[-2:], visible[:, :2], visible[:, -2:] = False, False, False, False
    assert visible.mean() > 0.5
    assert error[visible].mean() < 0.02
    # Without the flow the same pixels differ a lot: the test is not trivially satisfied.
    assert (
        np.abs(second["rgb"].astype(np.float32) / 255 - image_t).mean(axis=2)[visible].mean()
        > 3 * error[visible].mean()
    )
    if moving_cars:
        car_pixels = np.isin(first["prim"], render.PRIM_FIRST_BOX + _moving_boxes(seq.scene))
        assert (car_pixels & visible).sum() > 50  # moving cars are in view and checked too
        assert error[car_pixels & visible].mean() < 0.03


def _moving_boxes(scene):
    """Indices of the boxes that move: with a velocity, or driving along the street."""
    moving = np.any(scene.box_velocity != 0, axis=1)
    if scene.tracks is not None:
        moving[scene.tracks.box] = True
    return np.flatnonzero(moving)


def test_occlusion_is_exact_for_pure_rotation(static_sequence):
    # A camera that only rotates sees the same rays in another order: nothing can become hidden.
    seq = static_sequence
    rotated = seq.street_poses[0].copy()
    rotated[:3, :3] = rotated[:3, :3] @ cv2.Rodrigues(np.array([0.01, 0.03, 0.005]))[0]
    out = render.render_frame(seq.scene, 0, seq.street_poses[0], seq._grid)
    flow, occluded, in_view = render.flow_and_occlusion(
        seq.scene, 0, seq.street_poses[0], rotated, out, seq._grid
    )
    assert in_view.mean() > 0.8
    assert not occluded.any()


def test_occlusion_marks_points_hidden_behind_a_near_box():
    # One box 5 m ahead, camera sliding 0.5 m to the right: background just left of the box gets
    # hidden.
    seq = SyntheticSequence(0, 2, H, W, seed=0, style="classic")
    box = np.array([[-1.0, -1.0, 5.0], [0.0, 1.65, 6.0]])
    scene = dataclasses.replace(
        seq.scene,
        box_min=box[:1],
        box_max=box[1:],
        box_velocity=np.zeros((1, 3)),
        box_kind=np.zeros(1, np.int32),
        box_tint=np.ones((1, 3)),
        box_tex_offset=np.zeros((1, 2)),
    )
    pose0 = np.eye(4)
    pose1 = np.eye(4)
    pose1[0, 3] = 0.5
    out = render.render_frame(scene, 0, pose0, seq._grid)
    _, occluded, in_view = render.flow_and_occlusion(scene, 0, pose0, pose1, out, seq._grid)
    # Oracle: a pixel is hidden iff the open segment from camera 1 to its point passes through the
    # box's interior (a segment-box slab test in world space, float64: no image, no ray casting).
    points = out["offset"].astype(np.float64)  # camera 0 is at the origin
    delta = points - pose1[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (box[0] - pose1[:3, 3]) / delta
        t1 = (box[1] - pose1[:3, 3]) / delta
    enter = np.nanmax(np.minimum(t0, t1), axis=1)
    leave = np.nanmin(np.maximum(t0, t1), axis=1)
    # Entered before reaching the point (1e-3 of the way short of it, far above float32 noise) and
    # inside.
    crosses = ((enter < leave - 1e-9) & (enter < 1.0 - 1e-3) & (leave > 0.0)).reshape(H, W)
    assert crosses[in_view].sum() > 20
    np.testing.assert_array_equal(occluded[in_view], crosses[in_view])


def _all_files(root):
    return sorted(
        os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs
    )


def test_generate_layout_and_ground_truth_files(tmp_path):
    drives = generate(
        str(tmp_path), sequences=2, frames=3, height=32, width=96, seed=7, moving_cars=True
    )
    date = tmp_path / "2000_01_01"
    assert drives == [str(date / drive_name(0)), str(date / drive_name(1))]
    calib = formats.read_calib_file(str(date / "calib_cam_to_cam.txt"))
    seq = SyntheticSequence(1, 3, 32, 96, seed=7, moving_cars=True)
    np.testing.assert_allclose(calib["P_rect_02"].reshape(3, 4)[:, :3], seq.K, rtol=1e-11)
    np.testing.assert_array_equal(calib["S_rect_02"], [96, 32])
    drive = date / drive_name(1)
    expected = {f"image_02/data/{i:010d}.png" for i in range(3)}
    expected |= {f"proj_depth/groundtruth/image_02/{i:010d}.png" for i in range(3)}
    expected |= {f"obj_map/{i:010d}.png" for i in range(3)}
    for i in range(2):
        expected |= {
            f"flow_occ/{i:010d}.png",
            f"flow_noc/{i:010d}.png",
            f"flow/{i:010d}.flo",
            f"occlusion/{i:010d}.png",
        }
    expected |= {f"oxts/data/{i:010d}.txt" for i in range(3)} | {
        "oxts/timestamps.txt",
        "image_02/timestamps.txt",
    }
    assert set(_all_files(drive)) == expected | {"poses.txt"}
    assert sorted(os.listdir(date)) == sorted(
        [
            drive_name(0),
            drive_name(1),
            "calib_cam_to_cam.txt",
            "calib_imu_to_velo.txt",
            "calib_velo_to_cam.txt",
        ]
    )
    for i in range(3):
        obj_map = cv2.imread(str(drive / "obj_map" / f"{i:010d}.png"), cv2.IMREAD_UNCHANGED)
        assert obj_map.dtype == np.uint8 and obj_map.shape == (32, 96)
        np.testing.assert_array_equal(obj_map, seq.frame(i)["obj_map"])

    np.testing.assert_array_equal(formats.read_poses_file(str(drive / "poses.txt")), seq.poses)
    for i in range(2):
        out = seq.frame(i)
        name = f"{i:010d}"
        rgb = cv2.imread(str(drive / "image_02" / "data" / f"{name}.png"))[..., ::-1]
        np.testing.assert_array_equal(rgb, out["rgb"])
        depth = formats.read_depth_png(
            str(drive / "proj_depth" / "groundtruth" / "image_02" / f"{name}.png")
        )
        encodable = out["depth"] < 255
        assert np.all(depth[~encodable] == 0) and np.all(depth[encodable] > 0)
        np.testing.assert_allclose(depth[encodable], out["depth"][encodable], atol=1 / 512 + 1e-6)
        np.testing.assert_array_equal(
            formats.read_flo(str(drive / "flow" / f"{name}.flo")), out["flow"]
        )
        flow_occ, valid_occ = formats.read_kitti_flow_png(str(drive / "flow_occ" / f"{name}.png"))
        assert valid_occ.all()
        np.testing.assert_allclose(flow_occ, out["flow"], atol=1 / 128 + 1e-6)
        _, valid_noc = formats.read_kitti_flow_png(str(drive / "flow_noc" / f"{name}.png"))
        np.testing.assert_array_equal(valid_noc, out["in_view"] & ~out["occluded"])
        occlusion = cv2.imread(str(drive / "occlusion" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert occlusion.dtype == np.uint8
        np.testing.assert_array_equal(occlusion, out["occluded"].astype(np.uint8) * 255)


def test_same_seed_gives_same_bytes(tmp_path):
    args = dict(sequences=1, frames=3, height=32, width=96, moving_cars=True)
    generate(str(tmp_path / "a"), seed=4, **args)
    generate(str(tmp_path / "b"), seed=4, **args)
    generate(str(tmp_path / "c"), seed=5, **args)
    files = _all_files(tmp_path / "a")
    assert (
        files == _all_files(tmp_path / "b") and len(files) == 26
    )  # 19 images and ground truth, 7 OXTS and calib
    _, mismatch, errors = filecmp.cmpfiles(tmp_path / "a", tmp_path / "b", files, shallow=False)
    assert not mismatch and not errors
    _, mismatch, _ = filecmp.cmpfiles(tmp_path / "a", tmp_path / "c", files, shallow=False)
    assert mismatch  # another seed is another scene


def test_worker_processes_write_the_same_bytes(tmp_path):
    args = dict(sequences=2, frames=2, height=32, width=64, seed=3, moving_cars=True)
    generate(str(tmp_path / "serial"), workers=1, **args)
    drives = generate(str(tmp_path / "parallel"), workers=2, **args)
    assert [os.path.basename(d) for d in drives] == [
        "2000_01_01_drive_0000_sync",
        "2000_01_01_drive_0001_sync",
    ]
    files = _all_files(tmp_path / "serial")
    assert files == _all_files(tmp_path / "parallel")
    _, mismatch, errors = filecmp.cmpfiles(
        tmp_path / "serial", tmp_path / "parallel", files, shallow=False
    )
    assert not mismatch and not errors


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(height=0), "height must be an integer >= 1, got 0"),
        (dict(width=-4), "width must be an integer >= 1, got -4"),
        (dict(frames=0), "frames .* >= 2, got 0"),
        (dict(frames=1), "frames .* >= 2, got 1"),
        (dict(sequences=0), "sequences must be an integer >= 1, got 0"),
        (dict(seed=-1), "seed must be an integer >= 0, got -1"),
        (dict(height=2.5), "height must be an integer"),
        (dict(workers=0), "workers must be an integer >= 1, got 0"),
        (
            dict(frame_rate=0.0),
            "frame_rate must be a finite number of frames per second > 0, got 0.0",
        ),
        (dict(frame_rate=float("nan")), "frame_rate must be .* got nan"),
        (dict(style="Kitti"), "style must be one of kitti, classic, got 'Kitti'"),
        (dict(margin=-8), r"margin \(columns added at each side\) must be an integer >= 0, got -8"),
    ],
)
def test_bad_arguments_raise_clear_errors(tmp_path, kwargs, message):
    args = dict(sequences=1, frames=2, height=16, width=32, seed=0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        generate(str(tmp_path), **args)
    assert not os.listdir(tmp_path)  # nothing written before the check


def test_margin_widens_the_view_at_the_same_focal_length(tmp_path):
    """The central columns of a render with a margin are the render without it: the same pixels,
    depth and cars, and the same flow wherever the narrower frame's flow stays in its view. The
    calibration file describes the wider images."""
    narrow = SyntheticSequence(0, 3, 32, 96, seed=3, moving_cars=True)
    wide = SyntheticSequence(0, 3, 32, 96, seed=3, moving_cars=True, margin=16)
    assert wide.width == 128
    np.testing.assert_allclose(wide.K[:, :2], narrow.K[:, :2])
    np.testing.assert_allclose(wide.K[:, 2], narrow.K[:, 2] + [16, 0, 0])
    for i in range(2):
        a, b = narrow.frame(i), wide.frame(i)
        for key in ("rgb", "depth", "obj_map", "occluded"):
            np.testing.assert_array_equal(b[key][:, 16:112], a[key], err_msg=key)
        np.testing.assert_allclose(b["flow"][:, 16:112], a["flow"], atol=1e-4)
        # The wider frame keeps in view every pixel the narrower one keeps, and more of them.
        assert np.all(b["in_view"][:, 16:112] >= a["in_view"])
        assert b["in_view"][:, 16:112].sum() > a["in_view"].sum()
    calibs = {}
    for name, margin in (("narrow", 0), ("wide", 16)):
        generate(str(tmp_path / name), 1, 2, 32, 96, seed=3, margin=margin)
        calibs[name] = formats.read_calib_file(
            str(tmp_path / name / "2000_01_01" / "calib_cam_to_cam.txt")
        )
    np.testing.assert_array_equal(calibs["wide"]["S_rect_02"], [128, 32])
    np.testing.assert_allclose(calibs["wide"]["P_rect_02"].reshape(3, 4)[:, :3], wide.K, rtol=1e-11)
    # Every camera of the rig moves its principal point by the margin, and only that.
    for cam in range(4):
        native = calibs["narrow"][f"P_rect_0{cam}"].reshape(3, 4)
        shifted = native.copy()
        shifted[0] += 16 * native[2]
        np.testing.assert_allclose(
            calibs["wide"][f"P_rect_0{cam}"].reshape(3, 4), shifted, rtol=1e-11
        )


@pytest.mark.slow
def test_cli_writes_dataset_and_rejects_bad_sizes(tmp_path):
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2")
    command = [
        sys.executable,
        "-m",
        "data_pipeline.synth.cli",
        f"--out={tmp_path}",
        "--sequences=1",
        "--frames=2",
        "--height=32",
        "--width=64",
        "--seed=1",
        "--moving_cars",
    ]
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert os.path.isfile(tmp_path / "2000_01_01" / drive_name(0) / "flow_occ" / "0000000000.png")
    bad = subprocess.run(
        command[:-3] + ["--height=0"], capture_output=True, text=True, env=env, timeout=120
    )
    assert (
        bad.returncode != 0 and "height must be an integer >= 1, got 0" in bad.stdout + bad.stderr
    )
    bad = subprocess.run(
        command + ["--style=sketch"], capture_output=True, text=True, env=env, timeout=120
    )
    assert (
        bad.returncode != 0
        and "style must be one of kitti, classic, got 'sketch'" in bad.stdout + bad.stderr
    )
    classic = tmp_path / "classic"
    command[3] = f"--out={classic}"
    done = subprocess.run(
        command + ["--style=classic"], capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 0, done.stderr
    image = cv2.imread(
        str(classic / "2000_01_01" / drive_name(0) / "image_02" / "data" / "0000000000.png")
    )
    np.testing.assert_array_equal(
        image[..., ::-1],
        SyntheticSequence(0, 2, 32, 64, seed=1, moving_cars=True, style="classic").frame(0)["rgb"],
    )


def _digest(sequence):
    """sha256 of a sequence's poses and every frame's image, depth, primitives, flow and masks."""
    h = hashlib.sha256(sequence.poses.tobytes())
    for i in range(sequence.frames):
        out = sequence.frame(i)
        for key in ("rgb", "depth", "prim", "flow", "occluded", "in_view"):
            if key in out:
                h.update(np.ascontiguousarray(out[key]).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize(
    "kwargs, digests",
    [
        (
            dict(index=0, frames=3, height=32, width=96, seed=4),
            {"ac8f0aa0e9524d56e1217056c930e352eaea960e00e89f3418ae7b7ca5ceb48a"},
        ),
        (
            dict(index=1, frames=3, height=48, width=160, seed=9, frame_rate=30.0),
            {
                "b854f18c441e3c1e601980155dc540c85e1718411122ddc8df32c6368e98fc04",
                "afb902a76fea28760d28a3ba8a0fac563fedaa7c3a7421a0adf07380f35a87c8",
            },
        ),
    ],
)
def test_classic_style_reproduces_its_recorded_output(kwargs, digests):
    # Digests recorded with the renderer as it was before the kitti style existed: the classic
    # scenes, and the demo's learning test measured on them, stay valid bit for bit. The second
    # scene has two: the first digest was recorded on the machines the suite ran on before, the
    # second on an AMD EPYC without AVX-512, with the same code and packages. numpy dispatches its
    # float64 transcendental functions by CPU feature (SVML with AVX-512, the C library without),
    # and those differ in the last bits. Any change to the renderer changes both.
    assert _digest(SyntheticSequence(moving_cars=True, style="classic", **kwargs)) in digests


def test_kitti_style_is_a_pure_function_of_the_seed():
    args = dict(index=0, frames=3, height=32, width=96, moving_cars=True, style="kitti")
    first, again = SyntheticSequence(seed=4, **args), SyntheticSequence(seed=4, **args)
    assert _digest(first) == _digest(again)
    assert _digest(SyntheticSequence(seed=5, **args)) != _digest(first)
    assert (
        SyntheticSequence(seed=4, **dict(args, style="classic")).poses.tolist()
        != first.poses.tolist()
    )


def test_kitti_is_the_default_style():
    args = dict(index=0, frames=3, height=32, width=96, seed=4, moving_cars=True)
    assert _digest(SyntheticSequence(**args)) == _digest(SyntheticSequence(style="kitti", **args))


def test_obj_map_marks_car_instances(moving_sequence):
    scene = moving_sequence.scene
    cars = np.flatnonzero(scene.box_kind == scene_lib.KIND_CAR)
    for i in range(moving_sequence.frames):
        out = moving_sequence.frame(i)
        obj_map, box = out["obj_map"], out["prim"] - render.PRIM_FIRST_BOX
        assert obj_map.dtype == np.uint8 and obj_map.shape == (H, W)
        on_car = np.isin(box, cars)
        np.testing.assert_array_equal(obj_map > 0, on_car)
        # Instance k is the car's rank among the cars, plus one (mod 255).
        rank = np.searchsorted(cars, box[on_car])
        np.testing.assert_array_equal(obj_map[on_car], rank % 255 + 1)
        assert len(np.unique(obj_map[on_car])) >= 2  # several cars in view, told apart


def test_obj_map_wraps_after_255_cars():
    scene = SyntheticSequence(0, 2, 16, 32, seed=0, style="classic").scene
    many = dataclasses.replace(scene, box_kind=np.full(300, scene_lib.KIND_CAR, np.int32))
    prim = render.PRIM_FIRST_BOX + np.array([0, 254, 255, 299])
    np.testing.assert_array_equal(render.object_map(many, prim), [1, 255, 1, 45])
    assert render.object_map(
        many, np.array([render.PRIM_GROUND, render.PRIM_BACKGROUND])
    ).tolist() == [0, 0]


def _road_local_contrast(rgb, prim):
    """Std of a 9x9 high-pass of the grayscale image over ground pixels at least 4 pixels inside the
    ground."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    high_pass = gray - cv2.blur(gray, (9, 9))
    ground = cv2.erode(
        (prim == render.PRIM_GROUND).astype(np.uint8), np.ones((9, 9), np.uint8)
    ).astype(bool)
    return high_pass[ground].std()


def test_kitti_road_has_several_times_the_local_contrast_of_classic():
    contrast = {}
    for style in STYLES:
        values = []
        for seed in range(3):
            out = SyntheticSequence(0, 2, 96, 320, seed=seed, moving_cars=True, style=style).frame(
                0
            )
            values.append(_road_local_contrast(out["rgb"], out["prim"]))
        contrast[style] = np.median(values)
    # Measured: classic 0.031, kitti 0.098 (3.2 times).
    assert contrast["kitti"] > 2.8 * contrast["classic"]


def test_kitti_intensities_stay_inside_the_range():
    # No clipping plateaus: texture, tint and shading keep every pixel off 0 and 255.
    for seed in range(3):
        sequence = SyntheticSequence(0, 12, 96, 320, seed=seed, moving_cars=True, style="kitti")
        for i in (0, 11):
            rgb = sequence.frame(i)["rgb"]
            assert rgb.min() > 0 and rgb.max() < 255


def _steps_and_yaw(poses):
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    forward = poses[:, :3, 2]  # the camera's z axis in the world
    yaw = np.unwrap(np.arctan2(forward[:, 0], forward[:, 2]))
    return steps, yaw


def test_kitti_speeds_range_from_near_stops_to_fast():
    steps = []
    for seed in range(6):
        poses = scene_lib.kitti_trajectory(np.random.default_rng([seed, 0]), 60).poses
        seed_steps, _ = _steps_and_yaw(poses)
        steps.append(seed_steps)
        # Speed changes slowly: at most 0.6 m/s per 0.1 s frame (6 m/s^2).
        assert np.abs(np.diff(seed_steps)).max() < 0.06
    steps = np.concatenate(steps)
    assert steps.min() < 0.3 and steps.max() > 1.2
    assert steps.max() <= scene_lib.MAX_SPEED_MPS / 10.0 + 0.01


def test_kitti_drives_turn_at_realistic_yaw_rates():
    turns = []
    for seed in range(6):
        poses = scene_lib.kitti_trajectory(np.random.default_rng([seed, 0]), 100).poses
        _, yaw = _steps_and_yaw(poses)
        turns.append(np.rad2deg(yaw.max() - yaw.min()))
        # A car at up to 15 m/s on a 50 m radius: under 20 degrees per second, 2 per 0.1 s frame.
        assert np.rad2deg(np.abs(np.diff(yaw))).max() < 2.0
    assert max(turns) > 20.0 and min(turns) < max(turns)


@pytest.mark.parametrize("seed", range(4))
def test_kitti_camera_stays_in_its_lane_and_outside_every_box(seed):
    sequence = SyntheticSequence(0, 80, 16, 48, seed=seed, moving_cars=True, style="kitti")
    scene = sequence.scene
    for i, pose in enumerate(sequence.street_poses):
        yaw, origin = scene.box_poses(i)
        local = np.einsum(
            "bji,bj->bi", scene_lib.rotation_yaw(yaw), pose[:3, 3] - origin
        )  # R^T (c - o)
        margin = 0.5  # metres of clearance around the camera
        inside = np.all((local > scene.box_min - margin) & (local < scene.box_max + margin), axis=1)
        assert (
            not inside.any()
        ), f"frame {i}: camera within {margin} m of boxes {np.flatnonzero(inside)}"
        d, _, _ = scene.street_coordinates(pose[None, 0, 3], pose[None, 2, 3])
        assert scene_lib.OWN_LANE_X[0] < d[0] < scene_lib.OWN_LANE_X[1]


def test_street_path_projection_inverts_its_points():
    path = scene_lib.street_path(np.random.default_rng(3), -40.0, 600.0)
    assert np.any(path.curvature != 0) and np.any(path.curvature == 0)
    s = np.linspace(-40.0, 600.0, 2001)
    d = np.linspace(-30.0, 30.0, 2001)[np.random.default_rng(0).permutation(2001)]
    x, z, heading = path.point(s, d)
    d_back, s_back, heading_back = path.project(x, z)
    np.testing.assert_allclose(d_back, d, atol=1e-3)
    np.testing.assert_allclose(s_back, s, atol=1e-3)
    np.testing.assert_allclose(heading_back, heading, atol=1e-5)
    # The heading is continuous and stays within MAX_HEADING.
    assert (
        np.abs(np.diff(heading)).max() < 0.01
        and np.abs(heading).max() <= scene_lib.MAX_HEADING + 1e-9
    )


def test_kitti_shadows_only_darken_the_ground():
    sequence = SyntheticSequence(0, 2, 96, 320, seed=2, style="kitti")
    lit = dataclasses.replace(sequence.scene, shadow=None)
    pose = sequence.street_poses[0]
    shaded = render.render_frame(sequence.scene, 0, pose, sequence._grid)
    unshaded = render.render_frame(lit, 0, pose, sequence._grid)
    darker = shaded["rgb"].astype(int).sum(axis=-1) < unshaded["rgb"].astype(int).sum(axis=-1) - 6
    assert darker.mean() > 0.02  # shadows are in view
    assert np.all(shaded["prim"][darker] == render.PRIM_GROUND)
    assert np.all(shaded["rgb"] <= unshaded["rgb"])


@pytest.mark.parametrize(
    "make",
    [
        lambda: check_arguments(1, 2, 16, 32, 0, style="photoreal"),
        lambda: SyntheticSequence(0, 2, 16, 32, 0, style="photoreal"),
        lambda: scene_lib.make_drive(np.random.default_rng(0), 2, False, style="photoreal"),
    ],
)
def test_unknown_style_is_rejected(make):
    with pytest.raises(ValueError, match="style must be one of kitti, classic, got 'photoreal'"):
        make()


@pytest.mark.slow
def test_informative_probe_recovers_a_known_shift():
    """benchmarks/bench_informative.py's optimisation finds a uniform shift of a kitti frame; its
    scores are exact on their own ground truth."""
    # In a subprocess: the benchmark defines absl flags that other tools imported by the tests
    # define too. benchmarks/ is on its PYTHONPATH.
    code = """if True:
        import json
        import cv2, numpy as np
        import bench_informative as bench
        from data_pipeline.synth import SyntheticSequence
        rgb = SyntheticSequence(0, 2, 96, 320, seed=2, style="kitti").frame(0)["rgb"]
        # Frame t + 1 is frame t moved by (-3, +2) pixels, so the flow t -> t + 1 is (-3, +2) everywhere.
        moved = cv2.warpAffine(rgb, np.float32([[1, 0, -3], [0, 1, 2]]), (320, 96), borderMode=cv2.BORDER_REFLECT)
        flow, loss = bench.optimise_flow(rgb, moved, 150, 0.25, 8, 4)
        truth = np.broadcast_to(np.float32([-3.0, 2.0]), flow.shape)
        inside = np.zeros(flow.shape[:2], bool)
        inside[8:-8, 8:-8] = True
        varied = np.stack(np.meshgrid(np.arange(320.0), np.arange(96.0)), -1).astype(np.float32)
        print(json.dumps(dict(shift=bench.flow_scores(flow, truth, inside), loss=loss,
                              exact=bench.flow_scores(varied, varied, inside),
                              opposite=bench.flow_scores(-varied, varied, inside))))
    """
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2", PYTHONPATH=benchmarks.pythonpath())
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    scores = json.loads(done.stdout.strip().splitlines()[-1])
    assert scores["shift"]["zero_epe"] == pytest.approx(np.hypot(3.0, 2.0), rel=1e-6)
    assert scores["shift"]["epe"] < 0.3
    assert scores["exact"]["epe"] == 0.0 and scores["exact"]["correlation"] == pytest.approx(1.0)
    assert scores["opposite"]["correlation"] == pytest.approx(-1.0)


def _kitti_devkit_camera_poses(drive_dir, date_dir):
    """Camera-2 poses from OXTS packets and the three calibration files, derived the way pykitti and
    the KITTI devkit do it, written here from their description and independently of
    data_pipeline.oxts."""

    def calib(name):
        values = {}
        for line in open(os.path.join(date_dir, name)):
            key, _, rest = line.partition(":")
            try:
                values[key] = np.array([float(v) for v in rest.split()])
            except ValueError:
                pass
        return values

    def rt(R, t):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.reshape(R, (3, 3)), t
        return T

    imu_to_velo, velo_to_cam, cam_to_cam = (
        calib(n) for n in ("calib_imu_to_velo.txt", "calib_velo_to_cam.txt", "calib_cam_to_cam.txt")
    )
    P2 = cam_to_cam["P_rect_02"].reshape(3, 4)
    T2 = np.eye(4)
    T2[0, 3] = P2[0, 3] / P2[0, 0]
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam_to_cam["R_rect_00"].reshape(3, 3)
    T_cam2_imu = (
        T2
        @ R_rect
        @ rt(velo_to_cam["R"], velo_to_cam["T"])
        @ rt(imu_to_velo["R"], imu_to_velo["T"])
    )
    names = sorted(glob.glob(os.path.join(drive_dir, "oxts", "data", "*.txt")))
    packets = [np.array(open(n).read().split(), dtype=np.float64) for n in names]
    er = 6378137.0
    scale = np.cos(packets[0][0] * np.pi / 180.0)
    poses, origin = [], None
    for p in packets:
        lat, lon, alt, roll, pitch, yaw = p[:6]
        t = np.array(
            [
                scale * lon * np.pi * er / 180.0,
                scale * er * np.log(np.tan((90.0 + lat) * np.pi / 360.0)),
                alt,
            ]
        )
        origin = t if origin is None else origin
        rx = np.array(
            [[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]]
        )
        ry = np.array(
            [[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]]
        )
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        poses.append(rt(rz @ ry @ rx, t - origin) @ np.linalg.inv(T_cam2_imu))  # T_w_cam2
    return np.stack([np.linalg.inv(poses[0]) @ pose for pose in poses]), packets


@pytest.mark.parametrize("style, frame_rate", [("kitti", 10.0), ("classic", 30.0)])
def test_oxts_packets_give_back_the_drive_poses_by_the_kitti_derivation(
    tmp_path, style, frame_rate
):
    from data_pipeline import oxts

    drive = generate(
        str(tmp_path),
        sequences=1,
        frames=12,
        height=32,
        width=96,
        seed=4,
        frame_rate=frame_rate,
        style=style,
    )[0]
    date_dir = str(tmp_path / "2000_01_01")
    poses = formats.read_poses_file(os.path.join(drive, "poses.txt"))
    derived, packets = _kitti_devkit_camera_poses(drive, date_dir)
    assert len(packets) == 12 and all(len(p) == 30 for p in packets)
    # Positions to 1 micrometre (the packets print latitude and longitude to 1e-12 degrees),
    # rotations to 1e-9.
    np.testing.assert_allclose(derived[:, :3, 3], poses[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(derived[:, :3, :3], poses[:, :3, :3], atol=1e-9)
    # The project's own reader agrees with the independent derivation.
    ours = oxts.camera_poses(oxts.read_packets(drive), oxts.read_rig_transform(date_dir))
    np.testing.assert_allclose(
        ours, derived, atol=1e-7
    )  # Mercator coordinates of ~5e6 m: float64 round-off
    # The forward speed of each packet is the distance to the next frame's IMU position times the
    # frame rate.
    distance = np.linalg.norm(
        np.diff([oxts.imu_poses(np.array(packets))[i, :3, 3] for i in range(12)], axis=0), axis=1
    )
    np.testing.assert_allclose(
        np.linalg.norm([p[8:11] for p in packets[:-1]], axis=1),
        distance * frame_rate,
        rtol=1e-6,
        atol=1e-6,
    )
    stamps = open(os.path.join(drive, "oxts", "timestamps.txt")).read().splitlines()
    assert stamps == open(os.path.join(drive, "image_02", "timestamps.txt")).read().splitlines()
    assert stamps[0] == "2000-01-01 00:00:00.000000000" and len(stamps) == 12
    assert stamps[3] == f"2000-01-01 00:00:00.{round(3e9 / frame_rate):09d}"
