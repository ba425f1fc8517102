"""Readers for the KITTI raw and KITTI odometry layouts (docs/CONVENTIONS.md, 'Dataset files'), and
the synthetic set.

KITTI raw:      <root>/<date>/<date>_drive_<id>_sync/image_02/data/%010d.png, calibration
                <root>/<date>/calib_cam_to_cam.txt (P_rect_02 / P_rect_03: 3x4, intrinsics = left 3x3).
KITTI odometry: <root>/sequences/NN/image_2/%06d.png, calibration <root>/sequences/NN/calib.txt
(P2).
Synthetic:      the KITTI raw layout written by `dfpnet-synth` (docs/INTERFACES.md), with ground truth
                proj_depth/groundtruth/image_02/, flow_occ/ and poses.txt inside each drive.

Ground truth inside a raw drive is picked up wherever it exists, so the same reader serves real
KITTI raw (with the depth-completion `proj_depth/` copied into the drives) and the synthetic set.
The drives of a test split (`DataConfig.test_split_file`: a split file, or the name of one shipped
in `data_pipeline/splits/`, such as "eigen") are left out.
"""

import os
import re
from typing import Dict, List, Optional, Set, Tuple

import numpy as np

from data_pipeline import records, splits
from data_pipeline.config import DataConfig
from dfpnet_tf import formats

_RAW_LAYOUT = (
    "the KITTI raw layout <root>/<date>/<date>_drive_<id>_sync/image_02/data/%010d.png with "
    "<root>/<date>/calib_cam_to_cam.txt"
)
_ODOMETRY_LAYOUT = (
    "the KITTI odometry layout <root>/sequences/NN/image_2/%06d.png with sequences/NN/calib.txt"
)
_DRIVE_RE = re.compile(r"^(?P<date>\d{4}_\d{2}_\d{2})_drive_(?P<id>\d+)_sync$")
_RAW_FRAME_RE = re.compile(r"^(\d{10})\.png$")
_ODOMETRY_FRAME_RE = re.compile(r"^(\d{6})\.png$")
# KITTI raw OXTS records: fields 8 and 9 are the forward and leftward velocities (m/s); frames are
# 10 Hz.
_OXTS_VF, _OXTS_VL = 8, 9
_KITTI_FRAME_PERIOD_S = 0.1


def _frame_number(pattern):
    def parse(name: str) -> Optional[int]:
        match = pattern.match(name)
        return int(match.group(1)) if match else None

    return parse


def _intrinsics_from_projection(calib: Dict[str, np.ndarray], key: str, path: str) -> np.ndarray:
    """Returns the left 3x3 of the 3x4 projection `key` in a KITTI calibration dict."""
    if key not in calib:
        raise ValueError(
            f"{path}: no '{key}:' line (expected 12 numbers, a 3x4 projection matrix); "
            f"found keys {sorted(calib)}"
        )
    values = calib[key]
    if values.size != 12:
        raise ValueError(
            f"{path}: '{key}:' holds {values.size} numbers, expected 12 (a 3x4 matrix)"
        )
    return values.reshape(3, 4)[:, :3]


def read_test_split_drives(path: str) -> Set[str]:
    """Reads the drive names (`2011_09_26_drive_0002`) of a KITTI test split file.

    Accepts Eigen-style file lists (`2011_09_26/2011_09_26_drive_0002_sync 0000000069 l`) and scene
    lists (`2011_09_26_drive_0002`, one per line).

    Args:
      path: the split file, or the name of a split shipped in `data_pipeline/splits/`
        (e.g. "eigen").

    Raises:
      FileNotFoundError: `path` is neither a shipped split's name nor an existing file.
      ValueError: a line names no drive.
    """
    path = splits.split_path(path)
    drives = set()
    with open(path, "r", encoding="utf-8") as f:
        for line_number, line in enumerate(f, start=1):
            if not line.strip():
                continue
            name = os.path.basename(line.split()[0].rstrip("/"))
            name = name[: -len("_sync")] if name.endswith("_sync") else name
            if not re.match(r"^\d{4}_\d{2}_\d{2}_drive_\d+$", name):
                raise ValueError(
                    f"{path} line {line_number}: {line.strip()!r} names no KITTI drive "
                    "(expected '<date>_drive_<id>' first)"
                )
            drives.add(name)
    return drives


class _CameraMotion:
    """How far the camera of one drive travels between frames, from poses.txt or from OXTS speeds.

    Args:
      positions: {frame number: camera centre [3] in metres} (poses.txt), or None.
      speeds: {frame number: ground speed in m/s} (oxts/data/%010d.txt), or None.
    """

    def __init__(self, positions=None, speeds=None):
        self._positions = positions
        self._speeds = speeds

    def distance(self, n_t: int, n_t1: int) -> Optional[float]:
        """Metres travelled from frame n_t to n_t1, or None when the drive does not record it."""
        if self._positions is not None:
            if n_t not in self._positions or n_t1 not in self._positions:
                return None
            return float(np.linalg.norm(self._positions[n_t1] - self._positions[n_t]))
        if n_t not in self._speeds:
            return None
        return self._speeds[n_t] * _KITTI_FRAME_PERIOD_S * (n_t1 - n_t)


def _camera_motion(drive_dir: str, numbers: List[int]) -> Optional[_CameraMotion]:
    """Reads the camera motion of a drive from poses.txt, else oxts/data/; None when it has
    neither."""
    poses_path = os.path.join(drive_dir, "poses.txt")
    if os.path.isfile(poses_path):
        poses = formats.read_poses_file(poses_path)
        return _CameraMotion(positions={n: poses[n, :3, 3] for n in numbers if n < len(poses)})
    oxts_dir = os.path.join(drive_dir, "oxts", "data")
    if os.path.isdir(oxts_dir):
        speeds = {}
        for n in numbers:
            path = os.path.join(oxts_dir, f"{n:010d}.txt")
            if os.path.isfile(path):
                values = np.loadtxt(path, dtype=np.float64).ravel()
                speeds[n] = float(np.hypot(values[_OXTS_VF], values[_OXTS_VL]))
        return _CameraMotion(speeds=speeds)
    return None


def scan_kitti_raw(root: str, config: DataConfig, name: str = "kitti_raw") -> records.ScanResult:
    """Lists the consecutive pairs of every KITTI raw drive under `root`.

    Args:
      root: directory holding `<date>/` folders.
      config: uses `kitti_cameras`, `skip_static`, `static_min_motion_m`, `test_split_file`,
        `validate`, `strict`.
      name: registry name recorded in the result.

    Returns:
      ScanResult; pairs (frame n, frame n+1) per drive and camera, drives in name order.

    Raises:
      FileNotFoundError: `root` is missing or holds no drive, a date has no calib_cam_to_cam.txt, or
        `skip_static` is set and a drive has neither poses.txt nor oxts/data/.
      ValueError: a calibration lacks P_rect_0X, or the frames of a pair differ in size.
    """
    records.require_dir(root, _RAW_LAYOUT)
    result = records.ScanResult(name=name, root=root)
    checker = records.FileChecker(result, config.validate, config.strict)
    excluded = read_test_split_drives(config.test_split_file) if config.test_split_file else set()
    drives = _raw_drives(root)
    calibs = {}
    cameras = config.camera_list()
    for date_dir, drive in drives:
        if drive[: -len("_sync")] in excluded:
            result.exclude("drives of the test split")
            continue
        calib_path, calib = _date_calibration(calibs, date_dir)
        _scan_raw_drive(result, checker, config, date_dir, drive, cameras, calib_path, calib)
    if any(r.depth_gt for r in result.records):
        result.depth_format = records.DEPTH_KITTI_PNG
    if any(r.flow_gt for r in result.records):
        result.flow_format = records.FLOW_KITTI_PNG
    return result


def _raw_drives(root: str) -> List[Tuple[str, str]]:
    """(date folder, drive folder name) of every `<date>/<date>_drive_<id>_sync` under `root`, in
    name order; FileNotFoundError when there is none."""
    drives = []
    for date in sorted(os.listdir(root)):
        date_dir = os.path.join(root, date)
        if not os.path.isdir(date_dir):
            continue
        for drive in sorted(os.listdir(date_dir)):
            match = _DRIVE_RE.match(drive)
            if match and os.path.isdir(os.path.join(date_dir, drive)):
                drives.append((date_dir, drive))
    if not drives:
        raise FileNotFoundError(
            f"no <date>/<date>_drive_<id>_sync directory under {root}; expected {_RAW_LAYOUT}"
        )
    return drives


def _date_calibration(calibs: dict, date_dir: str) -> Tuple[str, Dict[str, np.ndarray]]:
    """(path, contents) of the calib_cam_to_cam.txt of `date_dir`, read once per date into
    `calibs`."""
    if date_dir not in calibs:
        calib_path = os.path.join(date_dir, "calib_cam_to_cam.txt")
        records.require_file(
            calib_path, "the KITTI raw camera calibration with 'P_rect_02:' (12 numbers)"
        )
        calibs[date_dir] = (calib_path, formats.read_calib_file(calib_path))
    return calibs[date_dir]


def _scan_raw_drive(
    result: records.ScanResult,
    checker: records.FileChecker,
    config: DataConfig,
    date_dir: str,
    drive: str,
    cameras: List[str],
    calib_path: str,
    calib: Dict[str, np.ndarray],
) -> None:
    """Appends the pair records of every camera of one drive to `result`.

    The camera motion (for `skip_static`) is read once per drive, for the frames of every camera:
    the cameras of a drive need not hold the same frames.
    """
    drive_dir = os.path.join(date_dir, drive)
    listed = []
    for camera in cameras:
        result.num_sequences += 1
        image_dir = os.path.join(drive_dir, f"image_{camera}", "data")
        records.require_dir(
            image_dir, f"the frames of camera {camera} as %010d.png ({_RAW_LAYOUT})"
        )
        K = _intrinsics_from_projection(calib, f"P_rect_{camera}", calib_path)
        frames = records.list_numbered_files(image_dir, _frame_number(_RAW_FRAME_RE))
        listed.append((camera, K, frames, records.frame_pairs(frames, 1, checker, image_dir)))
    motion = None
    if config.skip_static and any(pairs for _, _, _, pairs in listed):
        numbers = sorted({n for _, _, frames, _ in listed for n, _ in frames})
        motion = _camera_motion(drive_dir, numbers)
        if motion is None:
            raise FileNotFoundError(
                f"skip_static needs the camera motion of {drive_dir}: neither poses.txt nor oxts/data/ "
                "found (set skip_static=False to keep every pair)"
            )
    for camera, K, frames, pairs in listed:
        for i, j, hw in pairs:
            record = _raw_pair_record(
                result,
                checker,
                config,
                drive,
                drive_dir,
                camera,
                K,
                frames[i],
                frames[j],
                hw,
                motion,
            )
            if record is not None:
                result.records.append(record)


def _raw_pair_record(
    result: records.ScanResult,
    checker: records.FileChecker,
    config: DataConfig,
    drive: str,
    drive_dir: str,
    camera: str,
    K: np.ndarray,
    frame_t: Tuple[int, str],
    frame_t1: Tuple[int, str],
    hw: Tuple[int, int],
    motion: Optional[_CameraMotion],
) -> Optional[records.PairRecord]:
    """The record of the pair (frame_t, frame_t1) of one drive's camera, with the ground truth it
    has; None when the pair is left out (static, without recorded motion, or with corrupt ground
    truth)."""
    n_t, path_t = frame_t
    n_t1, path_t1 = frame_t1
    if config.skip_static and not _moves(result, checker, config, motion, n_t, n_t1, path_t):
        return None
    depth_dir = os.path.join(drive_dir, "proj_depth", "groundtruth", f"image_{camera}")
    # The flow ground truth (flow_occ/) belongs to the left colour camera only.
    flow_dir = os.path.join(drive_dir, "flow_occ") if camera == "02" else ""
    depth = _optional_png(checker, os.path.join(depth_dir, f"{n_t:010d}.png"), hw)
    flow = _optional_png(checker, os.path.join(flow_dir, f"{n_t:010d}.png"), hw) if flow_dir else ""
    if depth is None or flow is None:
        return None
    return records.PairRecord(
        image_t=path_t,
        image_t1=path_t1,
        K=tuple(K.ravel()),
        image_hw=hw,
        sequence=f"{drive}/image_{camera}",
        depth_gt=depth,
        flow_gt=flow,
    )


def _moves(
    result: records.ScanResult,
    checker: records.FileChecker,
    config: DataConfig,
    motion: _CameraMotion,
    n_t: int,
    n_t1: int,
    path_t: str,
) -> bool:
    """Whether the camera moves at least `static_min_motion_m` from frame n_t to n_t1
    (`skip_static`).

    A pair without recorded motion is skipped (logged); a static pair is only counted as excluded.
    """
    moved = motion.distance(n_t, n_t1)
    if moved is None:
        checker.skip(
            path_t,
            "no camera motion recorded for this pair (poses.txt/oxts too short)",
        )
        return False
    if moved < config.static_min_motion_m:
        # A property of the recording, not a defect: counted, not logged as a skip.
        result.exclude(f"static pairs (camera moved < {config.static_min_motion_m} m)")
        return False
    return True


def _optional_png(checker: records.FileChecker, path: str, image_hw) -> Optional[str]:
    """ "" when a ground-truth file does not exist, its path when it is sound, None when it is
    corrupt."""
    if not os.path.exists(path):
        return ""
    size = checker.png_size(path)
    if size is None:
        return None
    if size != tuple(image_hw):
        checker.skip(
            path,
            f"ground truth is {size[0]}x{size[1]} but the image is {image_hw[0]}x{image_hw[1]}",
        )
        return None
    return path


def scan_kitti_odometry(
    root: str, config: DataConfig, name: str = "kitti_odometry"
) -> records.ScanResult:
    """Lists the consecutive pairs of the KITTI odometry sequences under `root`.

    Args:
      root: directory holding `sequences/`.
      config: uses `odometry_sequences`, `validate`, `strict`.
      name: registry name recorded in the result.

    Raises:
      FileNotFoundError: `root/sequences`, a requested sequence, its image_2/ or its calib.txt is
        missing.
      ValueError: calib.txt lacks P2, or the frames of a pair differ in size.
    """
    sequences_dir = os.path.join(root, "sequences")
    records.require_dir(sequences_dir, _ODOMETRY_LAYOUT)
    wanted = [s.strip() for s in config.odometry_sequences.split(",") if s.strip()]
    names = wanted or sorted(
        d for d in os.listdir(sequences_dir) if os.path.isdir(os.path.join(sequences_dir, d))
    )
    if not names:
        raise FileNotFoundError(
            f"no sequence directory in {sequences_dir}; expected {_ODOMETRY_LAYOUT}"
        )
    result = records.ScanResult(name=name, root=root)
    checker = records.FileChecker(result, config.validate, config.strict)
    for sequence in names:
        result.num_sequences += 1
        sequence_dir = os.path.join(sequences_dir, sequence)
        image_dir = os.path.join(sequence_dir, "image_2")
        records.require_dir(image_dir, f"the left colour frames as %06d.png ({_ODOMETRY_LAYOUT})")
        calib_path = os.path.join(sequence_dir, "calib.txt")
        records.require_file(
            calib_path, "the KITTI odometry calibration with a 'P2:' line (12 numbers)"
        )
        K = _intrinsics_from_projection(formats.read_calib_file(calib_path), "P2", calib_path)
        frames = records.list_numbered_files(image_dir, _frame_number(_ODOMETRY_FRAME_RE))
        for i, j, hw in records.frame_pairs(frames, 1, checker, image_dir):
            result.records.append(
                records.PairRecord(
                    image_t=frames[i][1],
                    image_t1=frames[j][1],
                    K=tuple(K.ravel()),
                    image_hw=hw,
                    sequence=sequence,
                )
            )
    return result
