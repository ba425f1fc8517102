"""Ground truth for the evaluation, from the files the datasets ship.

Owns: KITTI raw velodyne scans projected into camera 2 (the Eigen split ground truth, as
monodepth2's `export_gt_depth.py` builds it), the Eigen split file (a path, or the name of a split
shipped in `data_pipeline/splits/`), KITTI-depth / synthetic uint16 depth PNG folders, Cityscapes
disparity turned into metres, folders of flow ground truth (KITTI flow PNG or Sintel `.flo`) and the
object maps beside them (KITTI flow 2015 `obj_map/`, the synthetic drives' `obj_map/`), and the
intrinsics of the camera each ground truth belongs to (KITTI raw's `calib_cam_to_cam.txt`,
Cityscapes' camera JSON), for metric scaling by the camera height. File formats the project shares
(PNG depth, flow PNG, `.flo`, calib text) are read by `dfpnet_tf.formats`; only the formats no other
part reads (velodyne `.bin`, Cityscapes disparity and camera JSON) are read here.
"""

import json
import os
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np

from data_pipeline import splits
from dfpnet_tf import formats

FLOW_EXTENSIONS = (".png", ".flo")
OBJECT_MAP_DIRECTORY = "obj_map"


def list_files(directory: str, extensions: Sequence[str], what: str) -> List[str]:
    """Sorted files of `directory` (not recursive) whose names end with one of `extensions`.

    Raises:
        FileNotFoundError: if the directory does not exist or holds no such file.
    """
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"{what} directory {directory!r} does not exist")
    names = sorted(n for n in os.listdir(directory) if n.lower().endswith(tuple(extensions)))
    if not names:
        raise FileNotFoundError(
            f"{what} directory {directory!r} holds no {'/'.join(extensions)} file"
        )
    return [os.path.join(directory, n) for n in names]


# ---------------------------------------------------------------------------------------------- depth


def read_velodyne_points(path: str) -> np.ndarray:
    """A KITTI velodyne scan.

    Args:
        path: `velodyne_points/data/%010d.bin`, float32 records (x, y, z, reflectance).

    Returns:
        [N, 4] float32.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"velodyne scan {path!r} does not exist")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise ValueError(
            f"velodyne scan {path!r} holds {raw.size} float32 values; expected a multiple of 4 "
            "(x, y, z, reflectance per point)"
        )
    return raw.reshape(-1, 4)


def _calib_matrix(calib: dict, key: str, size: int, path: str) -> np.ndarray:
    if key not in calib:
        raise ValueError(
            f"calibration {path!r} has no {key!r} entry; keys present: {sorted(calib)}"
        )
    value = np.asarray(calib[key], dtype=np.float64).ravel()
    if value.size != size:
        raise ValueError(
            f"calibration {path!r} entry {key!r} has {value.size} values; expected {size}"
        )
    return value


def velodyne_projection(
    velo_to_cam: dict, cam_to_cam: dict, cam: int = 2, source: str = "calibration"
) -> Tuple[np.ndarray, Tuple[int, int]]:
    """The 3x4 matrix from velodyne points to rectified camera-`cam` pixels, and that image's size.

    `P_rect_0cam @ R_rect_00 @ [R | T]_velo->cam`, the chain of the KITTI raw devkit.

    Args:
        velo_to_cam: entries of `calib_velo_to_cam.txt` (`R` 9 values, `T` 3 values).
        cam_to_cam: entries of `calib_cam_to_cam.txt` (`R_rect_00`, `P_rect_0<cam>`,
            `S_rect_0<cam>`).
        cam: camera index (2 = left colour).
        source: how errors refer to the calibration.

    Returns:
        ([3, 4] float64 projection, (height, width) of the rectified image from `S_rect_0<cam>` =
        (W, H)).
    """
    velo = np.eye(4)
    velo[:3, :3] = _calib_matrix(velo_to_cam, "R", 9, source).reshape(3, 3)
    velo[:3, 3] = _calib_matrix(velo_to_cam, "T", 3, source)
    rect = np.eye(4)
    rect[:3, :3] = _calib_matrix(cam_to_cam, "R_rect_00", 9, source).reshape(3, 3)
    proj = _calib_matrix(cam_to_cam, f"P_rect_0{cam}", 12, source).reshape(3, 4)
    width, height = _calib_matrix(cam_to_cam, f"S_rect_0{cam}", 2, source)
    return proj @ rect @ velo, (int(round(height)), int(round(width)))


def velodyne_depth_map(
    points: np.ndarray,
    projection: np.ndarray,
    image_hw: Tuple[int, int],
    matlab_offset: bool = True,
) -> np.ndarray:
    """Sparse depth map of a velodyne scan, keeping the nearest point per pixel.

    Args:
        points: [N, 4] or [N, 3] velodyne points (x forward, y left, z up), metres.
        projection: [3, 4] velodyne -> pixel matrix (`velodyne_projection`).
        image_hw: (H, W) of the camera image.
        matlab_offset: subtract 1 from the rounded pixel coordinates, as the KITTI devkit's 1-based
            code and monodepth2's Eigen ground truth (`round(x) - 1`) do; the published Table 1
            numbers use it.
            False puts a point at `round(x)`, the project's 0-based pixel-centre convention.

    Returns:
        [H, W] float32 depth (camera z in metres), 0 where no point lands.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"velodyne points have shape {points.shape}; expected [N, 4] or [N, 3]")
    height, width = image_hw
    # Points behind the scanner (x < 0) would project through the camera centre onto the image.
    points = points[points[:, 0] >= 0]
    homogeneous = np.concatenate([points[:, :3], np.ones((points.shape[0], 1))], axis=1)
    image = homogeneous @ np.asarray(projection, dtype=np.float64).T
    depth = image[:, 2]
    in_front = depth > 0
    image, depth = image[in_front], depth[in_front]
    offset = 1 if matlab_offset else 0
    cols = np.round(image[:, 0] / depth).astype(np.int64) - offset
    rows = np.round(image[:, 1] / depth).astype(np.int64) - offset
    inside = (cols >= 0) & (rows >= 0) & (cols < width) & (rows < height)
    nearest = np.full((height, width), np.inf)
    # Several points can fall into one pixel; the nearest one is the visible surface.
    np.minimum.at(nearest, (rows[inside], cols[inside]), depth[inside])
    nearest[~np.isfinite(nearest)] = 0.0
    return nearest.astype(np.float32)


def kitti_velodyne_depth(
    raw_dir: str, drive_folder: str, frame: int, cam: int = 2, matlab_offset: bool = True
) -> np.ndarray:
    """Eigen-split ground truth of one KITTI raw frame.

    Args:
        raw_dir: KITTI raw root holding `<date>/calib_*.txt` and `<date>/<date>_drive_<id>_sync/`.
        drive_folder: `<date>/<date>_drive_<id>_sync`.
        frame: frame index (`velodyne_points/data/%010d.bin`).
        cam: camera index (2 = left colour).
        matlab_offset: see `velodyne_depth_map`.

    Returns:
        [H, W] float32 depth in metres, 0 = no measurement.
    """
    date_dir = os.path.join(raw_dir, os.path.dirname(drive_folder.rstrip("/")))
    velo_calib = os.path.join(date_dir, "calib_velo_to_cam.txt")
    cam_calib = os.path.join(date_dir, "calib_cam_to_cam.txt")
    projection, image_hw = velodyne_projection(
        formats.read_calib_file(velo_calib),
        formats.read_calib_file(cam_calib),
        cam,
        source=f"{velo_calib} / {cam_calib}",
    )
    scan = os.path.join(raw_dir, drive_folder, "velodyne_points", "data", f"{frame:010d}.bin")
    return velodyne_depth_map(read_velodyne_points(scan), projection, image_hw, matlab_offset)


def read_eigen_split(path: str) -> List[Tuple[str, int, str]]:
    """Frames of an Eigen split file.

    Accepts monodepth2's lines `2011_09_26/2011_09_26_drive_0002_sync 69 l` and monodepth's
    `2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png ...` (first path used).

    Args:
        path: a split file, or the name of a shipped split (`data_pipeline.splits.SPLITS`, e.g.
            "eigen").

    Returns:
        list of (drive folder, frame index, side "l" or "r").
    """
    path = splits.split_path(path)
    frames = []
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, 1):
            fields = line.split()
            if not fields:
                continue
            try:
                if len(fields) >= 2 and fields[1].lstrip("-").isdigit():
                    side = fields[2] if len(fields) > 2 else "l"
                    if side not in ("l", "r"):
                        raise ValueError(f"side {side!r} is neither l nor r")
                    frames.append((fields[0].rstrip("/"), int(fields[1]), side))
                else:
                    parts = fields[0].split("/")
                    image_dir = parts[-3]
                    side = {"image_02": "l", "image_03": "r"}[image_dir]
                    frames.append(("/".join(parts[:-3]), int(os.path.splitext(parts[-1])[0]), side))
            except (KeyError, IndexError, ValueError) as error:
                raise ValueError(
                    f"{path}:{number}: cannot parse {line.strip()!r}; expected "
                    "'<date>/<drive>_sync <frame> l|r' or '<drive>/image_02/data/<frame>.png'"
                ) from error
    if not frames:
        raise ValueError(f"split file {path!r} lists no frame")
    return frames


def depth_png_files(directory: str) -> List[str]:
    """Sorted uint16 depth PNGs (KITTI depth `proj_depth/groundtruth/image_02`, or the synthetic
    set)."""
    return list_files(directory, (".png",), "depth ground-truth")


def read_depth_png(path: str) -> np.ndarray:
    """[H, W] float32 metres, 0 = invalid (uint16 PNG, depth * 256), via `dfpnet_tf.formats`."""
    return formats.read_depth_png(path)


def cityscapes_depth(disparity_path: str, camera_path: str) -> np.ndarray:
    """Cityscapes depth from its disparity PNG and camera JSON.

    `d = (p - 1) / 256` for `p > 0`, depth = `baseline * fx / d`; `p = 0` (no measurement) and
    `p = 1` (zero disparity, depth at infinity) are invalid.

    Args:
        disparity_path: `disparity/<split>/<city>/<name>_disparity.png`, uint16.
        camera_path: `camera/<split>/<city>/<name>_camera.json` with `extrinsic.baseline`,
            `intrinsic.fx`.

    Returns:
        [H, W] float32 depth in metres, 0 = invalid.
    """
    if not os.path.isfile(disparity_path):
        raise FileNotFoundError(f"Cityscapes disparity {disparity_path!r} does not exist")
    if not os.path.isfile(camera_path):
        raise FileNotFoundError(f"Cityscapes camera file {camera_path!r} does not exist")
    raw = cv2.imread(disparity_path, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(
            f"{disparity_path!r} is not a single-channel uint16 PNG "
            f"(read {None if raw is None else (raw.dtype, raw.shape)})"
        )
    with open(camera_path, encoding="utf-8") as handle:
        camera = json.load(handle)
    try:
        baseline = float(camera["extrinsic"]["baseline"])
        fx = float(camera["intrinsic"]["fx"])
    except (KeyError, TypeError) as error:
        raise ValueError(f"{camera_path!r} lacks extrinsic.baseline or intrinsic.fx") from error
    disparity = (raw.astype(np.float64) - 1.0) / 256.0
    depth = np.zeros(raw.shape, dtype=np.float64)
    valid = disparity > 0
    depth[valid] = baseline * fx / disparity[valid]
    return depth.astype(np.float32)


def cityscapes_pairs(disparity_dir: str, camera_dir: str) -> List[Tuple[str, str]]:
    """(disparity PNG, camera JSON) pairs found recursively, matched by the `<city>_<seq>_<frame>`
    prefix.

    Raises:
        FileNotFoundError: for an empty disparity tree or a disparity without its camera file.
    """
    if not os.path.isdir(disparity_dir):
        raise FileNotFoundError(f"Cityscapes disparity directory {disparity_dir!r} does not exist")
    pairs = []
    for root, _, names in sorted(os.walk(disparity_dir)):
        for name in sorted(names):
            if not name.endswith("_disparity.png"):
                continue
            stem = name[: -len("_disparity.png")]
            relative = os.path.relpath(root, disparity_dir)
            camera = os.path.join(camera_dir, relative, stem + "_camera.json")
            if not os.path.isfile(camera):
                raise FileNotFoundError(
                    f"no camera file {camera!r} for disparity {os.path.join(root, name)!r}"
                )
            pairs.append((os.path.join(root, name), camera))
    if not pairs:
        raise FileNotFoundError(
            f"Cityscapes disparity directory {disparity_dir!r} holds no *_disparity.png"
        )
    return pairs


# ---------------------------------------------------------------------------------------- intrinsics


def kitti_raw_intrinsics(date_dir: str, cam: int = 2) -> np.ndarray:
    """K of camera `cam` of a KITTI raw (or synthetic) day, in pixels of its rectified images.

    Args:
        date_dir: `<root>/<date>`, holding `calib_cam_to_cam.txt`.
        cam: camera index (2 = left colour, 3 = right colour).

    Returns:
        [3, 3] float64, the left 3x3 of `P_rect_0<cam>`.
    """
    path = os.path.join(date_dir, "calib_cam_to_cam.txt")
    return formats.projection_intrinsics(formats.read_calib_file(path), f"P_rect_0{cam}", path)


def depth_png_camera(gt_directory: str) -> Optional[Tuple[str, int]]:
    """(day folder, camera) of a KITTI-depth / synthetic ground-truth folder laid out as KITTI raw,
    else None.

    `<root>/<date>/<drive>_sync/proj_depth/groundtruth/image_0<cam>` -> (`<root>/<date>`, cam), when
    that day folder holds `calib_cam_to_cam.txt`.
    """
    parts = os.path.normpath(os.path.abspath(gt_directory)).split(os.sep)
    if parts[-3:-1] != ["proj_depth", "groundtruth"] or parts[-1] not in ("image_02", "image_03"):
        return None
    date_dir = os.sep.join(parts[:-4])
    if not os.path.isfile(os.path.join(date_dir, "calib_cam_to_cam.txt")):
        return None
    return date_dir, int(parts[-1][-1])


def cityscapes_intrinsics(camera_path: str) -> np.ndarray:
    """K of a Cityscapes frame from its camera JSON (`intrinsic: {fx, fy, u0, v0}`), in pixels of
    the frame."""
    with open(camera_path, encoding="utf-8") as handle:
        camera = json.load(handle)
    try:
        intrinsic = camera["intrinsic"]
        fx, fy, u0, v0 = (float(intrinsic[key]) for key in ("fx", "fy", "u0", "v0"))
    except (KeyError, TypeError) as error:
        raise ValueError(f"{camera_path!r} lacks intrinsic.fx, fy, u0 or v0") from error
    return np.array([[fx, 0.0, u0], [0.0, fy, v0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------- flow


def flow_files(directory: str, what: str = "flow ground-truth") -> List[str]:
    """Sorted KITTI flow PNGs or `.flo` files of a directory (one kind only).

    A `.png` beside a `.flo` of the same name is that flow's picture (dfpnet-infer writes both), not
    a KITTI flow PNG, and is left out.

    Raises:
        FileNotFoundError: the directory is missing or holds neither kind.
        ValueError: it holds `.flo` files and PNGs that are not their pictures.
    """
    files = list_files(directory, FLOW_EXTENSIONS, what)
    stems = {os.path.splitext(f)[0] for f in files if f.lower().endswith(".flo")}
    if stems:
        files = [
            f for f in files if f.lower().endswith(".flo") or os.path.splitext(f)[0] not in stems
        ]
    kinds = {os.path.splitext(f)[1].lower() for f in files}
    if len(kinds) > 1:
        raise ValueError(
            f"{what} directory {directory!r} mixes {sorted(kinds)} files (PNGs that are not pictures "
            "of a .flo of the same name); expected one kind"
        )
    return files


def read_flow(path: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """A flow field and its valid mask from a KITTI flow PNG or a `.flo`.

    Returns:
        ([H, W, 2] float32 (u, v) pixels, [H, W] bool valid or None). A `.flo` has no mask of its
        own: the valid pixels are those of known flow (Middlebury: not above 1e9 in magnitude; they
        read as NaN), and the mask is None when every pixel is known.
    """
    if path.lower().endswith(".flo"):
        flow = formats.read_flo(path)
        known = formats.known_flow_mask(flow)
        return flow, None if known.all() else known
    if path.lower().endswith(".png"):
        flow, valid = formats.read_kitti_flow_png(path)
        return flow, valid
    raise ValueError(f"flow file {path!r} is neither a KITTI flow .png nor a .flo")


def noc_directory(occ_directory: str) -> Optional[str]:
    """The `flow_noc` sibling of a `flow_occ` directory (KITTI 2015 and the synthetic set), if it
    exists."""
    occ_directory = os.path.normpath(occ_directory)
    if os.path.basename(occ_directory) != "flow_occ":
        return None
    noc = os.path.join(os.path.dirname(occ_directory), "flow_noc")
    return noc if os.path.isdir(noc) else None


# -------------------------------------------------------------------------------------------- objects


def object_map_directory(gt_directory: str) -> Optional[str]:
    """The `obj_map/` that belongs to a ground-truth directory, if it exists.

    KITTI flow 2015: `training/flow_occ` (or `flow_noc`) -> `training/obj_map`. Synthetic drives:
    `<drive>/flow_occ` -> `<drive>/obj_map`, and `<drive>/proj_depth/groundtruth/image_02` ->
    `<drive>/obj_map`. In both, an object map has the file name of the ground truth it belongs to.
    """
    gt_directory = os.path.normpath(gt_directory)
    parts = gt_directory.split(os.sep)
    if parts[-1] in ("flow_occ", "flow_noc"):
        owner = os.path.dirname(gt_directory)
    elif parts[-3:-1] == ["proj_depth", "groundtruth"]:
        owner = os.sep.join(parts[:-3])
    else:
        return None
    objects = os.path.join(owner, OBJECT_MAP_DIRECTORY)
    return objects if os.path.isdir(objects) else None


def object_map_files(objects_directory: str, gt_files: Sequence[str]) -> List[str]:
    """The object map of each ground-truth file: the file of the same name in `objects_directory`.

    Raises:
        FileNotFoundError: naming how many are missing and the first, when the directory lacks one.
    """
    paths = [os.path.join(objects_directory, os.path.basename(path)) for path in gt_files]
    missing = [path for path in paths if not os.path.isfile(path)]
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} object map(s) missing in {objects_directory!r} for the "
            f"{len(paths)} ground-truth file(s), first {missing[0]!r} (expected an obj_map PNG "
            "of the same name as each ground-truth file)"
        )
    return paths
