"""KITTI raw's OXTS GPS/IMU packets and IMU-Velodyne-camera calibration: camera poses from them, and
back.

A KITTI raw drive records its motion as one OXTS packet per frame (`oxts/data/%010d.txt`, 30
numbers: latitude and longitude in degrees, altitude in metres, roll, pitch and yaw in radians, then
velocities, accelerations, angular rates and status) and its sensor rig in `calib_imu_to_velo.txt`
and `calib_velo_to_cam.txt` beside `calib_cam_to_cam.txt`. The field's tools (the KITTI devkit's
`convertOxtsToPose`, pykitti's `poses_from_oxts`) derive the pose of the IMU in a local metric
frame: a Mercator projection whose scale is fixed by the first packet's latitude, x east, y north, z
up, origin at the first packet, rotation `Rz(yaw) Ry(pitch) Rx(roll)`. The pose of camera 2 is that
IMU pose composed with the inverse of `T_cam2_imu`, the rig's transform from IMU to rectified camera
2 coordinates.

`camera_poses` runs that derivation; `packets_from_camera_poses` inverts it, so that `dfpnet-synth`
can write packets from which the same derivation gives back its drive's poses.
"""

import math
import os
from typing import Dict, Optional, Sequence, Tuple

import cv2
import numpy as np

from dfpnet_tf import formats

EARTH_RADIUS_M = 6378137.0  # the WGS84 equatorial radius both KITTI tools use
NUM_FIELDS = 30
FIELDS = (
    "lat",
    "lon",
    "alt",
    "roll",
    "pitch",
    "yaw",
    "vn",
    "ve",
    "vf",
    "vl",
    "vu",
    "ax",
    "ay",
    "az",
    "af",
    "al",
    "au",
    "wx",
    "wy",
    "wz",
    "wf",
    "wl",
    "wu",
    "pos_accuracy",
    "vel_accuracy",
    "navstat",
    "numsats",
    "posmode",
    "velmode",
    "orimode",
)
GRAVITY_M_S2 = 9.81
# KITTI's 2011_09_26 rig (its calib_imu_to_velo.txt and calib_velo_to_cam.txt) as plausible
# extrinsics for the synthetic drives, whose camera 2 has that day's rectified intrinsics and
# baseline. KITTI prints the rotations to 7 digits, orthonormal only to ~1e-6; made orthonormal and
# written with 13 digits, they let the derivation give the drive's poses back to ~1e-10 instead of
# ~1e-4 m over a 100 m drive.
_KITTI_R_VELO_IMU_PRINTED = [
    9.999976e-01,
    7.553071e-04,
    -2.035826e-03,
    -7.854027e-04,
    9.998898e-01,
    -1.482298e-02,
    2.024406e-03,
    1.482454e-02,
    9.998881e-01,
]
_KITTI_R_CAM0_VELO_PRINTED = [
    7.533745e-03,
    -9.999714e-01,
    -6.166020e-04,
    1.480249e-02,
    7.280733e-04,
    -9.998902e-01,
    9.998621e-01,
    7.523790e-03,
    1.480755e-02,
]
KITTI_T_VELO_IMU = np.array([-8.086759e-01, 3.195559e-01, -7.997231e-01])
KITTI_T_CAM0_VELO = np.array([-4.069766e-03, -7.631618e-02, -2.717806e-01])


def _transform(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.asarray(R, np.float64).reshape(3, 3), np.asarray(t, np.float64).ravel()
    return T


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """The rotation nearest to R (the 7-digit printed KITTI rotations are orthonormal only to
    ~1e-6)."""
    u, _, vt = np.linalg.svd(R)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


KITTI_R_VELO_IMU = _orthonormal(np.reshape(_KITTI_R_VELO_IMU_PRINTED, (3, 3)))
KITTI_R_CAM0_VELO = _orthonormal(np.reshape(_KITTI_R_CAM0_VELO_PRINTED, (3, 3)))


def rig_transform(
    T_velo_imu: np.ndarray, T_cam0_velo: np.ndarray, R_rect_00: np.ndarray, P_rect_02: np.ndarray
) -> np.ndarray:
    """`T_cam2_imu`: IMU coordinates to rectified camera 2 coordinates.

    `T_cam2_imu = T2 @ R_rect_00 @ T_cam0_velo @ T_velo_imu`, where T2 is the translation of camera
    2 from the rectified camera 0, `P_rect_02[0, 3] / P_rect_02[0, 0]` along x (the convention of
    pykitti).

    Args:
      T_velo_imu, T_cam0_velo: [4, 4] rig transforms from the two calibration files.
      R_rect_00: [3, 3] rectifying rotation of camera 0.
      P_rect_02: [3, 4] rectified projection of camera 2.
    """
    T2 = np.eye(4)
    T2[0, 3] = P_rect_02[0, 3] / P_rect_02[0, 0]
    return T2 @ _transform(R_rect_00, np.zeros(3)) @ T_cam0_velo @ T_velo_imu


def kitti_rig_transform(P_rect_02: np.ndarray) -> np.ndarray:
    """`T_cam2_imu` of the rig `calib_texts` writes, with camera 2's projection `P_rect_02`
    (R_rect_00 = I)."""
    return rig_transform(
        _transform(KITTI_R_VELO_IMU, KITTI_T_VELO_IMU),
        _transform(KITTI_R_CAM0_VELO, KITTI_T_CAM0_VELO),
        np.eye(3),
        P_rect_02,
    )


def read_rig_transform(date_dir: str) -> np.ndarray:
    """`T_cam2_imu` of a KITTI raw date folder, from its three calibration files.

    Raises:
      FileNotFoundError: a calibration file is missing.
      ValueError: a file lacks a key it needs (R, T, R_rect_00, P_rect_02).
    """
    files = {
        name: formats.read_calib_file(os.path.join(date_dir, name))
        for name in ("calib_imu_to_velo.txt", "calib_velo_to_cam.txt", "calib_cam_to_cam.txt")
    }

    def entry(name, key, size):
        path, values = os.path.join(date_dir, name), files[name]
        if key not in values or values[key].size != size:
            raise ValueError(
                f"{path}: expected a line '{key}:' with {size} numbers; found keys {sorted(values)}"
            )
        return values[key]

    imu_to_velo = _transform(
        entry("calib_imu_to_velo.txt", "R", 9), entry("calib_imu_to_velo.txt", "T", 3)
    )
    velo_to_cam = _transform(
        entry("calib_velo_to_cam.txt", "R", 9), entry("calib_velo_to_cam.txt", "T", 3)
    )
    R_rect_00 = entry("calib_cam_to_cam.txt", "R_rect_00", 9).reshape(3, 3)
    P_rect_02 = entry("calib_cam_to_cam.txt", "P_rect_02", 12).reshape(3, 4)
    return rig_transform(imu_to_velo, velo_to_cam, R_rect_00, P_rect_02)


def _rotation_from_euler(roll, pitch, yaw) -> np.ndarray:
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _euler_from_rotation(R) -> Tuple[float, float, float]:
    """(roll, pitch, yaw) with `R = Rz(yaw) Ry(pitch) Rx(roll)`, pitch in [-pi/2, pi/2]."""
    return (
        math.atan2(R[2, 1], R[2, 2]),
        math.atan2(-R[2, 0], math.hypot(R[2, 1], R[2, 2])),
        math.atan2(R[1, 0], R[0, 0]),
    )


def imu_poses(packets: np.ndarray) -> np.ndarray:
    """[N, 4, 4] IMU-to-world poses of OXTS packets, in the metric frame of the first packet.

    Args:
      packets: [N, >= 6] OXTS packets (lat, lon, alt, roll, pitch, yaw first).
    """
    packets = np.asarray(packets, np.float64)
    scale = math.cos(math.radians(packets[0, 0]))
    poses, origin = [], None
    for lat, lon, alt, roll, pitch, yaw in packets[:, :6]:
        t = np.array(
            [
                scale * math.radians(lon) * EARTH_RADIUS_M,
                scale * EARTH_RADIUS_M * math.log(math.tan(math.radians(90.0 + lat) / 2.0)),
                alt,
            ]
        )
        origin = t if origin is None else origin
        poses.append(_transform(_rotation_from_euler(roll, pitch, yaw), t - origin))
    return np.stack(poses)


def camera_poses(packets: np.ndarray, T_cam2_imu: np.ndarray) -> np.ndarray:
    """[N, 4, 4] camera-2-to-world poses of the packets' frames, relative to the first camera.

    The KITTI odometry convention of `poses.txt`: pose 0 is the identity, `X_0 = poses[i] @ X_i`.
    """
    T_imu_cam2 = np.linalg.inv(T_cam2_imu)
    world = imu_poses(packets) @ T_imu_cam2
    return np.linalg.inv(world[0]) @ world


def read_packets(drive_dir: str, count: Optional[int] = None) -> np.ndarray:
    """[N, 30] packets of `drive_dir/oxts/data/` in frame order (the first `count` when given).

    Raises:
      FileNotFoundError: the folder, or a packet, is missing.
      ValueError: a packet that is not 30 numbers (its path named).
    """
    data_dir = os.path.join(drive_dir, "oxts", "data")
    if not os.path.isdir(data_dir):
        raise FileNotFoundError(
            f"{data_dir} does not exist (expected KITTI raw OXTS packets %010d.txt)"
        )
    names = sorted(n for n in os.listdir(data_dir) if n.endswith(".txt"))[:count]
    packets = []
    for name in names:
        path = os.path.join(data_dir, name)
        values = np.loadtxt(path, dtype=np.float64).ravel()
        if values.size != NUM_FIELDS:
            raise ValueError(
                f"{path}: {values.size} numbers; expected an OXTS packet of {NUM_FIELDS}"
            )
        packets.append(values)
    if not packets:
        raise FileNotFoundError(f"{data_dir} holds no packet (expected %010d.txt files)")
    return np.stack(packets)


def packets_from_camera_poses(
    poses: np.ndarray,
    T_cam2_imu: np.ndarray,
    frame_rate: float,
    origin: Sequence[float] = (49.011, 8.4235, 112.0),
    heading: float = 0.3,
) -> np.ndarray:
    """[N, 30] OXTS packets whose standard derivation (`camera_poses`) gives back `poses`.

    Args:
      poses: [N, 4, 4] camera-2-to-world poses relative to the first camera (`poses.txt`).
      T_cam2_imu: [4, 4] the rig transform the packets are written for.
      frame_rate: frames per second (the velocities, accelerations and rates are finite
        differences).
      origin: (latitude, longitude, altitude) of the first packet (default: a street in Karlsruhe).
      heading: direction of the first camera's optical axis, radians counter-clockwise from east.
        The first camera is taken as level (its y axis pointing down), so the IMU's roll and pitch
        are the rig's mounting angles, and a flat street stays at one altitude.

    Returns:
      the packets: position and attitude exact to float64; velocities, accelerations (including the
      reaction to gravity, as an accelerometer reads it) and angular rates from finite differences
      of the trajectory; accuracies and status fields of a good RTK fix.
    """
    poses = np.asarray(poses, np.float64)
    # world <- cam_0: camera z (forward) to the heading, camera x (right) to its right, camera y
    # (down) down.
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    world_cam0 = _transform(_rotation_from_euler(0.0, 0.0, heading) @ level, np.zeros(3))
    # world <- imu_i  =  (world <- cam_0) (cam_0 <- cam_i) (cam_i <- imu_i)
    imu = world_cam0 @ np.linalg.inv(poses[0]) @ poses @ T_cam2_imu
    imu[:, :3, 3] -= imu[0, :3, 3]  # the first packet is the origin of the metric frame
    lat0, lon0, alt0 = origin
    scale = math.cos(math.radians(lat0))
    x0 = scale * math.radians(lon0) * EARTH_RADIUS_M
    y0 = scale * EARTH_RADIUS_M * math.log(math.tan(math.radians(90.0 + lat0) / 2.0))
    n = len(poses)
    positions = imu[:, :3, 3]
    step = np.diff(positions, axis=0) * frame_rate if n > 1 else np.zeros((1, 3))
    velocity = np.concatenate([step, step[-1:]], axis=0)  # forward differences; the last repeats
    accel_step = np.diff(velocity, axis=0) * frame_rate if n > 1 else np.zeros((1, 3))
    acceleration = np.concatenate([accel_step, accel_step[-1:]], axis=0) + [0.0, 0.0, GRAVITY_M_S2]
    rotations = [_orthonormal(pose[:3, :3]) for pose in imu]
    # Body angular rates from each frame to the next (the last repeats the one before).
    rates = [
        cv2.Rodrigues(rotations[i].T @ rotations[i + 1])[0].ravel() * frame_rate
        for i in range(n - 1)
    ]
    rates = np.array(rates + rates[-1:]) if rates else np.zeros((1, 3))
    packets = np.zeros((n, NUM_FIELDS))
    for i, R in enumerate(rotations):
        x, y, z = positions[i]
        lon = math.degrees((x0 + x) / (scale * EARTH_RADIUS_M))
        lat = 2.0 * math.degrees(math.atan(math.exp((y0 + y) / (scale * EARTH_RADIUS_M)))) - 90.0
        packets[i, :6] = (lat, lon, alt0 + z) + _euler_from_rotation(R)
        packets[i, 6:8] = velocity[i, 1], velocity[i, 0]  # north, east
        packets[i, 8:11] = R.T @ velocity[i]  # forward, left, up
        packets[i, 11:14] = packets[i, 14:17] = R.T @ acceleration[i]
        packets[i, 17:20] = packets[i, 20:23] = rates[i]
        packets[i, 23:] = 0.02, 0.02, 4, 11, 5, 5, 6
    return packets


def packet_text(packet: np.ndarray) -> str:
    """One packet as KITTI writes it: a line of space-separated numbers, the last five as
    integers."""
    angles = " ".join(f"{v:.12f}" for v in packet[3:6])
    rest = " ".join(f"{v:.9f}" for v in packet[6:25])
    status = " ".join(str(int(round(v))) for v in packet[25:])
    return f"{packet[0]:.12f} {packet[1]:.12f} {packet[2]:.9f} {angles} {rest} {status}\n"


def timestamps_text(count: int, frame_rate: float, start: str = "2000-01-01 00:00:00") -> str:
    """KITTI's timestamps.txt: one `YYYY-MM-DD HH:MM:SS.nnnnnnnnn` line per frame, `1 / frame_rate`
    apart."""
    lines = []
    for i in range(count):
        nanoseconds = int(round(i * 1e9 / frame_rate))
        seconds, fraction = divmod(nanoseconds, 10**9)
        minutes, second = divmod(seconds, 60)
        hours, minute = divmod(minutes, 60)
        lines.append(f"{start[:11]}{hours:02d}:{minute:02d}:{second:02d}.{fraction:09d}\n")
    return "".join(lines)


def calib_texts() -> Dict[str, str]:
    """calib_imu_to_velo.txt and calib_velo_to_cam.txt of the KITTI 2011_09_26 rig, in KITTI's key
    order."""

    def numbers(values):
        return " ".join(f"{v:.12e}" for v in np.ravel(values))

    return {
        "calib_imu_to_velo.txt": (
            f"calib_time: 01-Jan-2000 00:00:00\nR: {numbers(KITTI_R_VELO_IMU)}\n"
            f"T: {numbers(KITTI_T_VELO_IMU)}\n"
        ),
        "calib_velo_to_cam.txt": (
            f"calib_time: 01-Jan-2000 00:00:00\nR: {numbers(KITTI_R_CAM0_VELO)}\n"
            f"T: {numbers(KITTI_T_CAM0_VELO)}\ndelta_f: {numbers([0.0, 0.0])}\n"
            f"delta_c: {numbers([0.0, 0.0])}\n"
        ),
    }
