"""File formats shared by the synthetic renderer, the data pipeline, evaluation and inference.

This module owns the on-disk encodings of ground truth, exactly as the public datasets ship them
(docs/CONVENTIONS.md, 'Dataset files'):

- Middlebury ``.flo`` optical flow (Sintel): read and written with OpenCV. A pixel with ``|u|`` or
  ``|v|`` above ``UNKNOWN_FLOW_THRESHOLD`` (1e9; the Middlebury tools write 1e10) has unknown flow:
  it reads as NaN in both channels, and NaN is written as 1e10.
- KITTI flow 2015 PNG: uint16, 3 channels, ``u = (R - 2^15) / 64``, ``v = (G - 2^15) / 64``, valid =
  ``B > 0``.
- KITTI depth PNG: uint16, ``depth = value / 256`` metres, 0 = invalid.
- KITTI odometry poses: one line per frame, 12 floats, row-major 3x4 camera-to-world matrix.
- KITTI calibration text (``calib_cam_to_cam.txt``, odometry ``calib.txt``): ``key: v1 v2 ...``
  lines; a camera's intrinsics are the left 3x3 of its 3x4 projection (``P_rect_02`` / ``P2``).
- Intrinsics file (``read_intrinsics``): a KITTI calibration text as above, or 9 numbers (a
  row-major 3x3 K) or 4 (``fx fy cx cy``), the layout of the video data set's ``intrinsics`` file.
- KITTI flow 2015 object map (``obj_map/%06d_10.png``; the synthetic drives' ``obj_map/%010d.png``):
  uint8, one channel, 0 = background, k > 0 = object (car) k.

Every reader raises ``FileNotFoundError`` naming the path when the file is missing and
``ValueError`` when the file exists but cannot be parsed. Arrays are numpy; nothing here imports
TensorFlow.
"""

import os

import cv2
import numpy as np

# KITTI flow PNG encoding (devkit io_flow.h): value * 64 + 2^15 stored in uint16.
_KITTI_FLOW_SCALE = 64.0
_KITTI_FLOW_OFFSET = 2.0**15
# KITTI depth PNG encoding (devkit io_depth.h): depth * 256 stored in uint16, 0 = no measurement.
_KITTI_DEPTH_SCALE = 256.0
_UINT16_MAX = 65535
# Middlebury flow-code convention (flowIO.h, UNKNOWN_FLOW_THRESH): larger magnitudes mean "unknown".
UNKNOWN_FLOW_THRESHOLD = 1e9
_UNKNOWN_FLOW_VALUE = 1e10


def _require_file(path):
    """Raises FileNotFoundError naming `path` and what was expected there."""
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"no file at {path!r} (expected {os.path.basename(path)!r} to exist)"
        )


def _read_png(path, dtype, channels, what):
    """Decodes the PNG at `path` as stored; raises naming `what` unless it is `channels` x
    `dtype`."""
    _require_file(path)
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path!r} could not be decoded as an image (expected a {what})")
    found = 1 if raw.ndim == 2 else raw.shape[2]
    if raw.dtype != dtype or raw.ndim not in (2, 3) or found != channels:
        layout = "single-channel" if channels == 1 else f"{channels}-channel"
        raise ValueError(
            f"{path!r} is not a {what}: expected {layout} {np.dtype(dtype)}, got {raw.dtype} with "
            f"shape {raw.shape}"
        )
    return raw


def _check_flow_array(flow, what):
    """Returns `flow` as a float32 [H, W, 2] array or raises ValueError naming its shape."""
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2 or flow.shape[0] == 0 or flow.shape[1] == 0:
        raise ValueError(f"{what}: flow must have shape [H, W, 2] with H, W > 0, got {flow.shape}")
    if not np.issubdtype(flow.dtype, np.number):
        raise ValueError(f"{what}: flow must be numeric, got dtype {flow.dtype}")
    return flow.astype(np.float32)


def _check_write(ok, path):
    """Raises OSError when OpenCV reports that it could not write `path`."""
    if not ok:
        raise OSError(
            f"OpenCV could not write {path!r} (does the directory exist and is it writable?)"
        )


def known_flow_mask(flow):
    """Pixels whose flow is known: both channels finite and within ``UNKNOWN_FLOW_THRESHOLD`` in
    magnitude.

    Args:
        flow: [H, W, 2] (u, v).

    Returns:
        bool [H, W].
    """
    flow = np.asarray(flow)
    with np.errstate(invalid="ignore"):
        return np.all(np.abs(flow) <= UNKNOWN_FLOW_THRESHOLD, axis=-1)


def read_flo(path):
    """Reads a Middlebury ``.flo`` file.

    Args:
        path: file path.

    Returns:
        flow: float32 [H, W, 2], channels (u, v) = (dx, dy) in pixels; NaN in both channels where
        the file marks the flow unknown (``|u|`` or ``|v|`` > 1e9, the Middlebury convention).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a valid ``.flo`` file (wrong magic number or truncated).
    """
    _require_file(path)
    flow = cv2.readOpticalFlow(path)
    if flow is None:
        raise ValueError(
            f"{path!r} is not a Middlebury .flo file (float32 magic 202021.25, int32 width, "
            "int32 height, then width*height*2 float32)"
        )
    flow = np.asarray(flow, dtype=np.float32)
    unknown = ~known_flow_mask(flow)
    if unknown.any():
        flow[unknown] = np.nan
    return flow


def write_flo(path, flow):
    """Writes a Middlebury ``.flo`` file.

    Args:
        path: file path (the directory must exist).
        flow: [H, W, 2] (u, v) in pixels; converted to float32. A pixel with a non-finite channel is
            written as unknown (1e10 in both channels), as the Middlebury tools expect.

    Raises:
        ValueError: `flow` is not [H, W, 2].
        OSError: the file could not be written.
    """
    flow = _check_flow_array(flow, f"write_flo({path!r})")
    unknown = ~np.isfinite(flow).all(axis=-1)
    if unknown.any():
        flow[unknown] = _UNKNOWN_FLOW_VALUE
    _check_write(cv2.writeOpticalFlow(path, np.ascontiguousarray(flow)), path)


def read_kitti_flow_png(path):
    """Reads a KITTI flow 2015 PNG (``flow_occ`` / ``flow_noc``).

    Args:
        path: file path.

    Returns:
        flow: float32 [H, W, 2], (u, v) in pixels; 0 where invalid (as the KITTI devkit does).
        valid: bool [H, W].

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a 3-channel uint16 PNG.
    """
    raw = _read_png(path, np.uint16, 3, "KITTI flow PNG")
    # OpenCV decodes to BGR: B = valid, G = v, R = u.
    valid = raw[..., 0] > 0
    uv = (raw[..., [2, 1]].astype(np.float32) - _KITTI_FLOW_OFFSET) / _KITTI_FLOW_SCALE
    flow = np.where(valid[..., None], uv, 0.0).astype(np.float32)
    return flow, valid


def write_kitti_flow_png(path, flow, valid=None):
    """Writes a KITTI flow 2015 PNG.

    Values are rounded to the nearest 1/64 px and clipped to the encodable range [-512, 512) px;
    invalid pixels are written as all zeros, as the KITTI devkit does.

    Args:
        path: file path ending in ``.png`` (the directory must exist).
        flow: [H, W, 2] (u, v) in pixels.
        valid: [H, W] bool (or 0/1) mask; None means every pixel is valid.

    Raises:
        ValueError: wrong shapes, or non-finite flow at a valid pixel.
        OSError: the file could not be written.
    """
    flow = _check_flow_array(flow, f"write_kitti_flow_png({path!r})")
    height, width = flow.shape[:2]
    if valid is None:
        valid = np.ones((height, width), dtype=bool)
    valid = np.asarray(valid)
    if valid.shape != (height, width):
        raise ValueError(
            f"write_kitti_flow_png({path!r}): valid must have shape {(height, width)} to match "
            f"flow {flow.shape}, got {valid.shape}"
        )
    valid = valid.astype(bool)
    all_valid = bool(valid.all())
    if not np.isfinite(flow if all_valid else flow[valid]).all():
        raise ValueError(
            f"write_kitti_flow_png({path!r}): flow has non-finite values at valid pixels"
        )
    # float64: in float32, value * 64 + 2^15 keeps only 8 fractional bits and would round a second
    # time.
    scaled = flow.astype(np.float64)
    if not all_valid:
        scaled[~valid] = 0.0  # invalid pixels may hold NaN or anything else
    scaled *= _KITTI_FLOW_SCALE
    scaled += _KITTI_FLOW_OFFSET
    np.clip(np.round(scaled, out=scaled), 0, _UINT16_MAX, out=scaled)
    bgr = np.empty((height, width, 3), dtype=np.uint16)
    bgr[..., 0] = valid
    bgr[..., 1] = scaled[..., 1]
    bgr[..., 2] = scaled[..., 0]
    if not all_valid:
        bgr[~valid] = 0
    _check_write(cv2.imwrite(path, bgr), path)


def read_depth_png(path):
    """Reads a KITTI depth PNG.

    Args:
        path: file path.

    Returns:
        depth: float32 [H, W] in metres; 0 = invalid.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a single-channel uint16 PNG.
    """
    return _read_png(path, np.uint16, 1, "KITTI depth PNG").astype(np.float32) / _KITTI_DEPTH_SCALE


def write_depth_png(path, depth):
    """Writes a KITTI depth PNG (uint16, depth * 256, 0 = invalid).

    Depths are rounded to the nearest 1/256 m. Pixels that are not finite, not positive, or too far
    to encode (> 65535 / 256 = 255.996 m) are written as 0 (invalid) rather than clipped, so that a
    reader never sees a wrong depth.

    Args:
        path: file path ending in ``.png`` (the directory must exist).
        depth: [H, W] or [H, W, 1] metres.

    Raises:
        ValueError: wrong shape.
        OSError: the file could not be written.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2 or depth.size == 0:
        raise ValueError(
            f"write_depth_png({path!r}): depth must have shape [H, W] or [H, W, 1], got {depth.shape}"
        )
    with np.errstate(invalid="ignore"):
        scaled = np.round(
            np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * _KITTI_DEPTH_SCALE
        )
    encodable = (scaled >= 1) & (scaled <= _UINT16_MAX)
    _check_write(cv2.imwrite(path, np.where(encodable, scaled, 0).astype(np.uint16)), path)


def read_poses_file(path):
    """Reads a KITTI odometry poses file.

    Args:
        path: file path; one line per frame with 12 floats, a row-major 3x4 camera-to-world matrix.

    Returns:
        poses: float64 [N, 4, 4], last row (0, 0, 0, 1).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a line does not hold exactly 12 numbers, or the file has no poses.
    """
    _require_file(path)
    rows = []
    with open(path, "r", encoding="utf-8") as f:
        for line_number, line in enumerate(f, start=1):
            if not line.strip():
                continue
            fields = line.split()
            if len(fields) != 12:
                raise ValueError(
                    f"{path!r} line {line_number}: expected 12 numbers (a 3x4 pose), got {len(fields)}"
                )
            try:
                rows.append([float(v) for v in fields])
            except ValueError as e:
                raise ValueError(f"{path!r} line {line_number}: not a number ({e})") from None
    if not rows:
        raise ValueError(f"{path!r} holds no poses (expected one line of 12 numbers per frame)")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    return poses


def write_poses_file(path, poses):
    """Writes a KITTI odometry poses file.

    Numbers are written with 17 significant digits (``%.17g``) so that float64 poses round-trip
    exactly.

    Args:
        path: file path (the directory must exist).
        poses: [N, 4, 4] or [N, 3, 4] camera-to-world matrices, N >= 1.

    Raises:
        ValueError: wrong shape or non-finite values.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[0] == 0 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(
            f"write_poses_file({path!r}): poses must have shape [N, 4, 4] or [N, 3, 4] with N >= 1, "
            f"got {poses.shape}"
        )
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"write_poses_file({path!r}): poses hold non-finite values")
    with open(path, "w", encoding="utf-8") as f:
        for pose in poses[:, :3, :].reshape(-1, 12):
            f.write(" ".join(f"{v:.17g}" for v in pose) + "\n")


def read_calib_file(path):
    """Reads a KITTI calibration text file (``key: v1 v2 ...`` per line).

    Lines whose values are not all numbers (for example ``calib_time: 09-Jan-2012 13:57:47``) are
    skipped, because they carry no calibration.

    Args:
        path: file path.

    Returns:
        dict mapping each key to a float64 1-D array of its values (``P_rect_02`` has 12: reshape to
        3x4).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a non-empty line has no ``:`` separator, or the file holds no numeric entry.
    """
    _require_file(path)
    calib = {}
    with open(path, "r", encoding="utf-8") as f:
        for line_number, line in enumerate(f, start=1):
            if not line.strip():
                continue
            key, sep, values = line.partition(":")
            if not sep:
                raise ValueError(
                    f"{path!r} line {line_number}: expected 'key: v1 v2 ...', got {line.strip()!r}"
                )
            try:
                calib[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
            except ValueError:
                continue
    if not calib:
        raise ValueError(
            f"{path!r} holds no numeric 'key: values' lines (expected KITTI calibration text)"
        )
    return calib


# Projection keys of camera 2 (left colour), most specific first: KITTI raw, then KITTI odometry.
CAMERA_PROJECTION_KEYS = ("P_rect_02", "P2")


def projection_intrinsics(calib, key, path):
    """The left 3x3 of the 3x4 projection ``key`` of a calibration dict (``read_calib_file``).

    Raises:
        ValueError: ``key`` is absent (the keys present are named) or does not hold 12 numbers.
    """
    if key not in calib:
        raise ValueError(
            f"{path!r} has no {key!r} entry (a 3x4 projection, 12 numbers); keys present: {sorted(calib)}"
        )
    if calib[key].size != 12:
        raise ValueError(
            f"{path!r} entry {key!r} holds {calib[key].size} numbers; expected 12 (a 3x4 projection)"
        )
    return calib[key].reshape(3, 4)[:, :3].copy()


INTRINSICS_LAYOUT = (
    "9 numbers (a row-major 3x3 K), 4 (fx fy cx cy) or a KITTI calibration text "
    "(P_rect_02: / P2:), in pixels"
)


def read_intrinsics(path, key=None):
    """Reads a camera's 3x3 intrinsics K (pixels) from a file.

    Args:
        path: a KITTI calibration text (``calib_cam_to_cam.txt``: ``P_rect_02``; odometry
            ``calib.txt``: ``P2``), or a text file of 9 numbers, a row-major 3x3 K, or 4, ``fx fy cx
            cy`` (separated by spaces or commas, ``#`` starts a comment).
        key: the projection of a calibration text to use; default the first of
            ``CAMERA_PROJECTION_KEYS`` present.

    Returns:
        float64 [3, 3].

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a token that is not a number (with its line), another count of numbers, a 3x3
            whose rows are not ``[0, fy, cy]`` and ``[0, 0, 1]``, fx or fy not > 0, or a calibration
            text without the projection.
    """
    _require_file(path)
    with open(path, "r", encoding="utf-8") as f:
        text = f.read()
    if ":" in text:
        calib = read_calib_file(path)
        if key is None:
            key = next((k for k in CAMERA_PROJECTION_KEYS if k in calib), CAMERA_PROJECTION_KEYS[0])
        return projection_intrinsics(calib, key, path)
    numbers = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        for token in line.split("#")[0].replace(",", " ").split():
            try:
                numbers.append(float(token))
            except ValueError:
                raise ValueError(
                    f"{path} line {line_number}: {token!r} is not a number; expected "
                    f"{INTRINSICS_LAYOUT}"
                ) from None
    if len(numbers) == 4:
        fx, fy, cx, cy = numbers
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif len(numbers) == 9:
        K = np.asarray(numbers, dtype=np.float64).reshape(3, 3)
        if K[1, 0] != 0.0 or list(K[2]) != [0.0, 0.0, 1.0]:
            raise ValueError(
                f"{path}: K has the rows {K[1].tolist()} and {K[2].tolist()}; expected "
                "[0, fy, cy] and [0, 0, 1]"
            )
    else:
        raise ValueError(f"{path} holds {len(numbers)} numbers; expected {INTRINSICS_LAYOUT}")
    if not np.all(np.isfinite(K)) or not (K[0, 0] > 0.0 and K[1, 1] > 0.0):
        raise ValueError(
            f"{path}: fx={K[0, 0]}, fy={K[1, 1]}, cx={K[0, 2]}, cy={K[1, 2]}; expected finite "
            "numbers with fx > 0 and fy > 0"
        )
    return K


def intrinsics_from_fov(fov_deg, height, width):
    """A pinhole K with square pixels, the horizontal field of view `fov_deg` and the principal
    point centred.

    The image spans x in [-0.5, W - 0.5] (pixel centres at integers), so ``fx = fy = (W / 2) /
    tan(fov / 2)`` and ``(cx, cy) = ((W - 1) / 2, (H - 1) / 2)``.

    Args:
        fov_deg: horizontal field of view in degrees, in (0, 180).
        height, width: image size in pixels.

    Returns:
        float64 [3, 3].

    Raises:
        ValueError: `fov_deg` outside (0, 180).
    """
    if not 0 < fov_deg < 180:
        raise ValueError(f"horizontal field of view {fov_deg} degrees is outside (0, 180)")
    focal = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2)
    return np.array(
        [[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]]
    )


def read_obj_map(path):
    """Reads a KITTI flow 2015 object map (``obj_map/``), also written by the synthetic drives.

    Args:
        path: file path.

    Returns:
        uint8 [H, W]: 0 = background, k > 0 = object (car) instance k.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a single-channel uint8 PNG.
    """
    return _read_png(
        path, np.uint8, 1, "KITTI object map (obj_map: 0 = background, k > 0 = object k)"
    )
