"""Writers of tiny datasets in the real on-disk layouts (docs/CONVENTIONS.md, 'Dataset files'), for
the data and evaluation tests (files on disk; the pytest fixtures are in tests/conftest.py).

Every frame is a flat colour whose grey level encodes its frame number (`frame_level`), so tests can
read back which frame landed where (`frame_levels`). Calibration files use the real line formats
(KITTI raw calib_cam_to_cam.txt with its calib_time line, odometry calib.txt, Cityscapes camera
json, Sintel .cam), with values scaled to the fixture size. The velodyne drive of the Eigen split
has a toy calibration of its own instead (`write_velodyne_drive`). tests/test_data_fixtures.py
checks the writers.
"""

import json
import os
import struct

import cv2
import numpy as np

from dfpnet_tf import formats

# KITTI 2011_09_26 P_rect_02 / P_rect_03 scaled from 1242x375 to the 96x64 fixture size.
KITTI_K = np.array([[55.8, 0.0, 47.1], [0.0, 58.2, 29.4], [0.0, 0.0, 1.0]])
CITYSCAPES_CAMERA = {"fx": 141.4, "fy": 141.6, "u0": 68.6, "v0": 32.1, "baseline": 0.209313}


def frame_level(number):
    """Grey level (uint8) of frame `number`: distinct for numbers 0..22."""
    return 10 + 10 * number


def frame_levels(batch):
    """Frame levels (0-255) of (I_t, I_t+1) of each element of a pipeline batch, read from the flat
    grey images."""
    return [
        tuple(int(round(v)) for v in row) for row in (batch["image"][:, 0, 0, :].numpy() * 255.0)
    ]


def write_png(path, image):
    """Writes an RGB (or single-channel) uint8/uint16 image with OpenCV, creating the directory."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    image = np.asarray(image)
    if image.ndim == 3:
        image = image[..., ::-1]
    assert cv2.imwrite(path, np.ascontiguousarray(image)), path


def flat_frame(number, hw=(64, 96)):
    """[H, W, 3] uint8 image of grey level `frame_level(number)`."""
    return np.full(hw + (3,), frame_level(number), np.uint8)


def _kitti_line(key, values):
    return f"{key}: " + " ".join(f"{v:.6e}" for v in np.ravel(values)) + "\n"


def write_kitti_raw_calib(path, K=KITTI_K, baseline_px=-18.7):
    """Writes a calib_cam_to_cam.txt in the KITTI raw format (all cameras, P_rect_02 and
    P_rect_03)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write("calib_time: 09-Jan-2012 13:57:47\n")
        f.write(_kitti_line("corner_dist", [9.95e-02]))
        for camera in ("00", "01", "02", "03"):
            f.write(_kitti_line(f"S_{camera}", [96, 64]))
            f.write(_kitti_line(f"K_{camera}", K))
            f.write(_kitti_line(f"D_{camera}", [-3.7e-01, 2.0e-01, 2.2e-03, 1.3e-03, -7.2e-02]))
            f.write(_kitti_line(f"R_{camera}", np.eye(3)))
            f.write(_kitti_line(f"T_{camera}", [0.0, 0.0, 0.0]))
            f.write(_kitti_line(f"S_rect_{camera}", [96, 64]))
            f.write(_kitti_line(f"R_rect_{camera}", np.eye(3)))
            P = np.concatenate([K, np.zeros((3, 1))], axis=1)
            if camera == "03":
                P[0, 3] = baseline_px
            f.write(_kitti_line(f"P_rect_{camera}", P))


def make_kitti_raw(
    root,
    drives=(("2011_09_26", "0001", 4),),
    hw=(64, 96),
    cameras=("02",),
    speed=1.0,
    with_gt=False,
    motion="poses",
):
    """Writes KITTI raw drives: frames, calibration, camera motion (poses.txt or oxts) and optional
    GT.

    Args:
      root: output root.
      drives: (date, drive id, number of frames).
      hw: image size.
      cameras: "02" and/or "03".
      speed: metres per frame along z (0 makes every pair static).
      with_gt: write proj_depth/groundtruth/image_02 depth and flow_occ flow PNGs as the synthetic
        set does.
      motion: "poses" (poses.txt), "oxts" (oxts/data) or "none".

    Returns:
      [drive directory].
    """
    out = []
    for date, drive, frames in drives:
        date_dir = os.path.join(root, date)
        write_kitti_raw_calib(os.path.join(date_dir, "calib_cam_to_cam.txt"))
        drive_dir = os.path.join(date_dir, f"{date}_drive_{drive}_sync")
        out.append(drive_dir)
        for camera in cameras:
            for n in range(frames):
                write_png(
                    os.path.join(drive_dir, f"image_{camera}", "data", f"{n:010d}.png"),
                    flat_frame(n, hw),
                )
        if motion == "poses":
            poses = np.tile(np.eye(4), (frames, 1, 1))
            poses[:, 2, 3] = speed * np.arange(frames)
            formats.write_poses_file(os.path.join(drive_dir, "poses.txt"), poses)
        elif motion == "oxts":
            for n in range(frames):
                values = np.zeros(30)
                values[8] = speed / 0.1  # forward velocity, m/s at 10 Hz
                path = os.path.join(drive_dir, "oxts", "data", f"{n:010d}.txt")
                os.makedirs(os.path.dirname(path), exist_ok=True)
                np.savetxt(path, values[None], fmt="%.6f")
        if with_gt:
            for n in range(frames):
                depth = np.full(hw, 5.0 + n, np.float32)
                depth[0, :] = 0.0  # a row without measurement
                path = os.path.join(
                    drive_dir, "proj_depth", "groundtruth", "image_02", f"{n:010d}.png"
                )
                os.makedirs(os.path.dirname(path), exist_ok=True)
                formats.write_depth_png(path, depth)
                flow = np.zeros(hw + (2,), np.float32)
                flow[..., 0], flow[..., 1] = 1.5 + n, -0.25
                valid = np.ones(hw, bool)
                valid[:, 0] = False
                path = os.path.join(drive_dir, "flow_occ", f"{n:010d}.png")
                os.makedirs(os.path.dirname(path), exist_ok=True)
                formats.write_kitti_flow_png(path, flow, valid)
    return out


def make_kitti_odometry(root, sequences=(("00", 3),), hw=(64, 96)):
    """Writes KITTI odometry sequences with calib.txt (P0..P3, Tr) and times.txt."""
    for sequence, frames in sequences:
        sequence_dir = os.path.join(root, "sequences", sequence)
        for n in range(frames):
            write_png(os.path.join(sequence_dir, "image_2", f"{n:06d}.png"), flat_frame(n, hw))
        P = np.concatenate([KITTI_K, np.zeros((3, 1))], axis=1)
        with open(os.path.join(sequence_dir, "calib.txt"), "w") as f:
            for key in ("P0", "P1", "P2", "P3"):
                f.write(f"{key}: " + " ".join(f"{v:.12e}" for v in P.ravel()) + "\n")
            f.write("Tr: " + " ".join(f"{v:.12e}" for v in np.eye(4)[:3].ravel()) + "\n")
        with open(os.path.join(sequence_dir, "times.txt"), "w") as f:
            f.writelines(f"{0.1 * n:.6e}\n" for n in range(frames))


def write_cityscapes_camera(path, camera=CITYSCAPES_CAMERA):
    """Writes a Cityscapes camera json (intrinsic fx, fy, u0, v0; extrinsic with the baseline)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(
            {
                "extrinsic": {
                    "baseline": camera["baseline"],
                    "pitch": 0.038,
                    "roll": 0.0,
                    "x": 1.7,
                    "y": 0.1,
                    "yaw": -0.0195,
                    "z": 1.18,
                },
                "intrinsic": {k: camera[k] for k in ("fx", "fy", "u0", "v0")},
            },
            f,
            indent=2,
        )


def make_cityscapes(
    root,
    split="train",
    city="aachen",
    snippets=(("000000", 5),),
    hw=(64, 128),
    camera_frame=19,
    disparity=None,
):
    """Writes Cityscapes sequence snippets with one camera json per snippet (for frame
    `camera_frame`).

    Args:
      disparity: optional uint16 value p written as the disparity PNG of every frame.
    """
    for seq, frames in snippets:
        for n in range(frames):
            name = f"{city}_{seq}_{n:06d}"
            write_png(
                os.path.join(root, "leftImg8bit_sequence", split, city, f"{name}_leftImg8bit.png"),
                flat_frame(n, hw),
            )
            if disparity is not None:
                write_png(
                    os.path.join(root, "disparity", split, city, f"{name}_disparity.png"),
                    np.full(hw, disparity, np.uint16),
                )
        write_cityscapes_camera(
            os.path.join(
                root, "camera", split, city, f"{city}_{seq}_{camera_frame:06d}_camera.json"
            )
        )


def write_sintel_cam(path, K):
    """Writes a Sintel .cam file: float32 tag 202021.25, 3x3 intrinsics, 3x4 extrinsics
    (float64)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(struct.pack("<f", 202021.25))
        f.write(np.asarray(K, "<f8").tobytes())
        f.write(np.eye(4)[:3].astype("<f8").tobytes())


def make_sintel(
    root, scenes=(("alley_1", 3),), hw=(64, 96), passes=("clean", "final"), with_cam=True
):
    """Writes Sintel training scenes: both passes, .flo flow, invalid masks and camdata_left .cam
    files."""
    for scene, frames in scenes:
        for render_pass in passes:
            for n in range(1, frames + 1):
                image = flat_frame(n, hw)
                if render_pass == "final":
                    image = image + 1  # the passes differ, so a test can tell which one it read
                write_png(
                    os.path.join(root, "training", render_pass, scene, f"frame_{n:04d}.png"), image
                )
        for n in range(1, frames + 1):
            if n < frames:
                flow = np.zeros(hw + (2,), np.float32)
                flow[..., 0], flow[..., 1] = 0.5 * n, 2.0
                path = os.path.join(root, "training", "flow", scene, f"frame_{n:04d}.flo")
                os.makedirs(os.path.dirname(path), exist_ok=True)
                formats.write_flo(path, flow)
                invalid = np.zeros(hw, np.uint8)
                invalid[-1, :] = 255
                write_png(
                    os.path.join(root, "training", "invalid", scene, f"frame_{n:04d}.png"), invalid
                )
            if with_cam:
                write_sintel_cam(
                    os.path.join(root, "training", "camdata_left", scene, f"frame_{n:04d}.cam"),
                    KITTI_K * [[1 + n / 100], [1], [1]],
                )


def truncate(path, keep_fraction=0.5):
    """Cuts a file to `keep_fraction` of its bytes, as an interrupted download would."""
    with open(path, "rb") as f:
        data = f.read()
    with open(path, "wb") as f:
        f.write(data[: int(len(data) * keep_fraction)])


def corrupt_body(path):
    """Zeroes a PNG's pixel data: header and IEND intact, so it passes the fast scan and fails to
    decode."""
    data = bytearray(open(path, "rb").read())
    data[40:-20] = bytes(len(data) - 60)
    open(path, "wb").write(bytes(data))


# ------------------------------------------------------------------------------ velodyne (Eigen split)

VELODYNE_DATE = "2011_09_26"
VELODYNE_DRIVE = f"{VELODYNE_DATE}/{VELODYNE_DATE}_drive_0002_sync"


def write_velodyne_drive(root, points):
    """KITTI raw layout with a toy calibration: camera looks along velodyne x, f = 100, c =
    (20, 10); the scan `points` ([N, 4] x, y, z, reflectance) is frame 0 of VELODYNE_DRIVE."""
    date_dir = os.path.join(root, VELODYNE_DATE)
    os.makedirs(os.path.join(root, VELODYNE_DRIVE, "velodyne_points", "data"))
    with open(os.path.join(date_dir, "calib_velo_to_cam.txt"), "w") as f:
        # Velodyne (x forward, y left, z up) -> camera (x right, y down, z forward).
        f.write("calib_time: 15-Mar-2012 11:37:16\n")
        f.write("R: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n")
        f.write("delta_f: 0 0\ndelta_c: 0 0\n")
    with open(os.path.join(date_dir, "calib_cam_to_cam.txt"), "w") as f:
        f.write("calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n")
        f.write(
            "S_rect_00: 40 24\nR_rect_00: 1 0 0 0 1 0 0 0 1\nP_rect_00: 100 0 20 0 0 100 10 0 0 0 1 0\n"
        )
        f.write("S_rect_02: 4.000000e+01 2.400000e+01\nR_rect_02: 1 0 0 0 1 0 0 0 1\n")
        f.write("P_rect_02: 1.0e+02 0 2.0e+01 0 0 1.0e+02 1.0e+01 0 0 0 1 0\n")
    scan = np.asarray(points, np.float32)
    scan.tofile(os.path.join(root, VELODYNE_DRIVE, "velodyne_points", "data", "0000000000.bin"))


VELODYNE_POINTS = [
    [10.0, 0.0, 0.0, 0.5],  # camera (0, 0, 10): pixel (20, 10), depth 10
    [20.0, 0.0, 0.0, 0.5],  # same pixel, farther: hidden
    [5.0, -0.5, 0.25, 0.5],  # camera (0.5, -0.25, 5): pixel (30, 5), depth 5
    [
        10.0,
        -0.04,
        0.0,
        0.5,
    ],  # pixel x = 20.4 rounds to 20, y 10, depth 10 -> same pixel as the first
    [-5.0, 0.0, 0.0, 0.5],  # behind the scanner
    [1.0, -10.0, 0.0, 0.5],  # pixel x = 1020: outside the 40 x 24 image
]
