"""The evaluation sets of model mode, enumerated from the datasets' own on-disk layouts.

Owns which frames pair with which ground truth for each table: the Eigen split of KITTI raw
(velodyne ground truth), the KITTI raw layout with `proj_depth/groundtruth` (KITTI depth and the
synthetic set), Cityscapes (disparity), KITTI flow 2015 (`flow_occ` / `flow_noc`), Sintel (`.flo`),
the synthetic flow, KITTI odometry and the synthetic trajectories, with the object maps (`obj_map/`)
of KITTI flow 2015 and the synthetic drives where they exist. The training pipeline
(`data_pipeline.build_dataset`) is not used here on purpose: it is infinite, batched and resized,
while the protocols need one finite pass over full-resolution ground truth. Items are listed eagerly
(so an empty set fails at once with `FileNotFoundError`) and loaded lazily.
"""

import dataclasses
import glob
import os
import re
from typing import Callable, List, Optional

import cv2
import numpy as np

from dfpnet_tf import formats
from dfpnet_tf.evaluation import ground_truth

DEPTH_DATASETS = ("kitti_eigen", "kitti_raw", "synthetic", "cityscapes")
FLOW_DATASETS = ("kitti_flow", "sintel", "synthetic")
POSE_DATASETS = ("kitti_odometry", "synthetic")
IMAGE_EXTENSIONS = (".png", ".jpg")


def read_rgb(path: str) -> np.ndarray:
    """[H, W, 3] uint8 RGB image (cv2 decodes BGR: converted here)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"image {path!r} does not exist")
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path!r} could not be decoded as an image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@dataclasses.dataclass
class DepthItem:
    """One depth test image: the pair fed to the network (depth is that of `image_t`) and its ground
    truth.

    Attributes:
        name: for messages.
        image_t: path of the frame whose depth is evaluated.
        image_t1: path of its partner frame (the next one, or the previous one at the end of a
            drive).
        load_gt: returns the [H, W] ground-truth depth in metres, 0 = invalid.
        keep_rows: if set, only the top `keep_rows` rows of the image and ground truth are used
            (Cityscapes drops the ego car at the bottom).
        objects: path of the ground truth's object map (`obj_map/`, 0 = background), where the drive
            has one.
        load_intrinsics: returns the [3, 3] K of `image_t`'s pixels (keeping the top rows leaves it
            unchanged).
    """

    name: str
    image_t: str
    image_t1: str
    load_gt: Callable[[], np.ndarray]
    keep_rows: Optional[float] = None
    objects: Optional[str] = None
    load_intrinsics: Optional[Callable[[], np.ndarray]] = None


@dataclasses.dataclass
class FlowItem:
    """One flow test pair and its ground-truth files (`gt_noc` and the object map where the dataset
    has them)."""

    name: str
    image_t: str
    image_t1: str
    gt: str
    gt_noc: Optional[str] = None
    objects: Optional[str] = None


@dataclasses.dataclass
class PoseSequence:
    """A sequence of frames and its ground-truth camera-to-world poses file (one line per frame)."""

    name: str
    images: List[str]
    poses: str


def _frame_path(directory: str, frame: int, digits: int) -> Optional[str]:
    for extension in IMAGE_EXTENSIONS:
        path = os.path.join(directory, f"{frame:0{digits}d}{extension}")
        if os.path.isfile(path):
            return path
    return None


def _partner(directory: str, frame: int, digits: int, name: str) -> str:
    partner = _frame_path(directory, frame + 1, digits) or _frame_path(directory, frame - 1, digits)
    if partner is None:
        raise FileNotFoundError(
            f"{name}: neither frame {frame + 1} nor {frame - 1} exists in {directory!r}; "
            "the network needs a pair"
        )
    return partner


def _drive_dirs(data_dir: str) -> List[str]:
    drives = sorted(glob.glob(os.path.join(data_dir, "*", "*_drive_*_sync")))
    if not drives:
        raise FileNotFoundError(
            f"no KITTI raw drive ('<date>/<date>_drive_<id>_sync') under {data_dir!r}"
        )
    return drives


def _object_map(owner: str, gt_path: str) -> Optional[str]:
    """`owner/obj_map/<name of gt_path>` when `owner` has an obj_map/ folder (KITTI flow 2015
    `training/`, a synthetic drive), else None; `FileNotFoundError` when the folder lacks that
    file."""
    directory = os.path.join(owner, ground_truth.OBJECT_MAP_DIRECTORY)
    if not os.path.isdir(directory):
        return None
    return ground_truth.object_map_files(directory, [gt_path])[0]


def _nonempty(items: list, what: str, where: str) -> list:
    if not items:
        raise FileNotFoundError(f"no {what} found under {where!r}")
    return items


def _eigen_depth_items(data_dir: str, split_file: str, matlab_offset: bool) -> List[DepthItem]:
    """The frames of the Eigen split `split_file` in KITTI raw, with velodyne ground truth.

    Not checked for emptiness here: `read_eigen_split` refuses a split without frames, and a listed
    frame without its image raises.
    """
    items = []
    for folder, frame, side in ground_truth.read_eigen_split(split_file):
        cam = 2 if side == "l" else 3
        image_dir = os.path.join(data_dir, folder, f"image_0{cam}", "data")
        name = f"{folder} {frame} {side}"
        image = _frame_path(image_dir, frame, 10)
        if image is None:
            raise FileNotFoundError(f"{name}: no image {frame:010d}.png/.jpg in {image_dir!r}")
        # Default arguments bind this iteration's values (a closure would see the last ones).
        load = lambda f=folder, i=frame, c=cam: ground_truth.kitti_velodyne_depth(
            data_dir, f, i, c, matlab_offset
        )
        intrinsics = lambda d=os.path.join(
            data_dir, os.path.dirname(folder)
        ), c=cam: ground_truth.kitti_raw_intrinsics(d, c)
        items.append(
            DepthItem(
                name,
                image,
                _partner(image_dir, frame, 10, name),
                load,
                load_intrinsics=intrinsics,
            )
        )
    return items


def _projected_depth_items(data_dir: str) -> List[DepthItem]:
    """Every frame with `proj_depth/groundtruth/image_02/<frame>.png` in a KITTI raw layout drive
    folder (KITTI depth, the synthetic set), with the drive's object map where it has one."""
    items = []
    for drive in _drive_dirs(data_dir):
        gt_dir = os.path.join(drive, "proj_depth", "groundtruth", "image_02")
        if not os.path.isdir(gt_dir):
            continue
        image_dir = os.path.join(drive, "image_02", "data")
        for gt_path in ground_truth.depth_png_files(gt_dir):
            frame = int(os.path.splitext(os.path.basename(gt_path))[0])
            name = f"{os.path.basename(drive)} {frame}"
            image = _frame_path(image_dir, frame, 10)
            if image is None:
                raise FileNotFoundError(
                    f"{name}: depth ground truth {gt_path!r} has no image in {image_dir!r}"
                )
            items.append(
                DepthItem(
                    name,
                    image,
                    _partner(image_dir, frame, 10, name),
                    lambda p=gt_path: formats.read_depth_png(p),
                    objects=_object_map(drive, gt_path),
                    load_intrinsics=lambda d=os.path.dirname(
                        drive
                    ): ground_truth.kitti_raw_intrinsics(d, 2),
                )
            )
    return _nonempty(items, "proj_depth/groundtruth/image_02 depth PNG", data_dir)


def _cityscapes_depth_item(
    data_dir: str, split: str, keep_rows: float, disparity: str, camera: str
) -> DepthItem:
    """The Cityscapes test item of one disparity file and its camera file: the sequence frame the
    disparity belongs to, paired with the frame two ahead (or two behind where that one is
    missing)."""
    city = os.path.basename(os.path.dirname(disparity))
    stem = os.path.basename(disparity)[: -len("_disparity.png")]
    match = re.fullmatch(r"(.+)_(\d+)", stem)
    if match is None:
        raise ValueError(
            f"cannot read the frame number of {disparity!r}; expected <city>_<seq>_<frame>"
        )
    prefix, frame = match.group(1), int(match.group(2))
    image_dir = os.path.join(data_dir, "leftImg8bit_sequence", split, city)
    image = os.path.join(image_dir, f"{prefix}_{frame:06d}_leftImg8bit.png")
    # Every second frame: Cityscapes runs at 17 fps, KITTI at 10 (docs/CONVENTIONS.md, 'Dataset
    # files').
    partner = os.path.join(image_dir, f"{prefix}_{frame + 2:06d}_leftImg8bit.png")
    if not os.path.isfile(partner):
        partner = os.path.join(image_dir, f"{prefix}_{frame - 2:06d}_leftImg8bit.png")
    for path in (image, partner):
        if not os.path.isfile(path):
            raise FileNotFoundError(
                f"Cityscapes frame {path!r} (partner of {disparity!r}) does not exist"
            )
    return DepthItem(
        stem,
        image,
        partner,
        lambda d=disparity, c=camera: ground_truth.cityscapes_depth(d, c),
        keep_rows=keep_rows,
        load_intrinsics=lambda c=camera: ground_truth.cityscapes_intrinsics(c),
    )


def _cityscapes_depth_items(data_dir: str, split: str, keep_rows: float) -> List[DepthItem]:
    """The Cityscapes test set of `split`: one item per disparity file with a camera file."""
    pairs = ground_truth.cityscapes_pairs(
        os.path.join(data_dir, "disparity", split),
        os.path.join(data_dir, "camera", split),
    )
    return [
        _cityscapes_depth_item(data_dir, split, keep_rows, disparity, camera)
        for disparity, camera in pairs
    ]


def depth_items(
    dataset: str,
    data_dir: str,
    split_file: Optional[str] = None,
    cityscapes_split: str = "test",
    cityscapes_keep_rows: float = 0.75,
    matlab_offset: bool = True,
) -> List[DepthItem]:
    """The depth test set of `dataset`.

    Args:
        dataset: "kitti_eigen" (KITTI raw + `split_file`, velodyne ground truth), "kitti_raw" /
            "synthetic" (every frame with `proj_depth/groundtruth/image_02/<frame>.png` in its drive
            folder, and its `obj_map/<frame>.png` where the drive has that folder), or "cityscapes"
            (`leftImg8bit_sequence`, `disparity`, `camera` under `data_dir`).
        data_dir: dataset root.
        split_file: Eigen split file, or the name of a shipped split such as "eigen" (kitti_eigen
            only).
        cityscapes_split: Cityscapes split folder.
        cityscapes_keep_rows: fraction of rows kept from the top on Cityscapes.
        matlab_offset: velodyne projection offset (see `ground_truth.velodyne_depth_map`).
    """
    if dataset == "kitti_eigen":
        if not split_file:
            raise ValueError("dataset kitti_eigen needs a split (--split=eigen, or a split file)")
        return _eigen_depth_items(data_dir, split_file, matlab_offset)
    if dataset in ("kitti_raw", "synthetic"):
        return _projected_depth_items(data_dir)
    if dataset == "cityscapes":
        return _cityscapes_depth_items(data_dir, cityscapes_split, cityscapes_keep_rows)
    raise ValueError(f"unknown depth dataset {dataset!r}; expected one of {DEPTH_DATASETS}")


def flow_items(dataset: str, data_dir: str, sintel_pass: str = "clean") -> List[FlowItem]:
    """The flow test set of `dataset`.

    Args:
        dataset: "kitti_flow" (`training/image_2/%06d_10.png`, `_11.png`, `training/flow_occ`,
            `flow_noc`, `obj_map` where present), "sintel"
            (`training/<pass>/<scene>/frame_%04d.png`, `training/flow/<scene>/frame_%04d.flo`) or
            "synthetic" (drive folders with `flow_occ/`, `flow_noc/`, `obj_map/` where present,
            frame i -> i + 1).
        data_dir: dataset root.
        sintel_pass: "clean" or "final".
    """
    if dataset == "kitti_flow":
        training = os.path.join(data_dir, "training")
        items = []
        for gt in ground_truth.list_files(
            os.path.join(training, "flow_occ"), (".png",), "KITTI flow_occ"
        ):
            base = os.path.basename(gt)
            prefix = base[: -len("_10.png")]
            noc = os.path.join(training, "flow_noc", base)
            items.append(
                FlowItem(
                    prefix,
                    os.path.join(training, "image_2", f"{prefix}_10.png"),
                    os.path.join(training, "image_2", f"{prefix}_11.png"),
                    gt,
                    noc if os.path.isfile(noc) else None,
                    _object_map(training, gt),
                )
            )
        return items
    if dataset == "sintel":
        items = []
        flow_root = os.path.join(data_dir, "training", "flow")
        for gt in sorted(glob.glob(os.path.join(flow_root, "*", "frame_*.flo"))):
            scene = os.path.basename(os.path.dirname(gt))
            frame = int(os.path.basename(gt)[len("frame_") : -len(".flo")])
            image_dir = os.path.join(data_dir, "training", sintel_pass, scene)
            items.append(
                FlowItem(
                    f"{scene} {frame}",
                    os.path.join(image_dir, f"frame_{frame:04d}.png"),
                    os.path.join(image_dir, f"frame_{frame + 1:04d}.png"),
                    gt,
                )
            )
        return _nonempty(items, "training/flow/<scene>/frame_*.flo", data_dir)
    if dataset == "synthetic":
        items = []
        for drive in _drive_dirs(data_dir):
            occ_dir = os.path.join(drive, "flow_occ")
            if not os.path.isdir(occ_dir):
                continue
            image_dir = os.path.join(drive, "image_02", "data")
            for gt in ground_truth.list_files(occ_dir, (".png",), "synthetic flow_occ"):
                frame = int(os.path.splitext(os.path.basename(gt))[0])
                noc = os.path.join(drive, "flow_noc", os.path.basename(gt))
                items.append(
                    FlowItem(
                        f"{os.path.basename(drive)} {frame}",
                        os.path.join(image_dir, f"{frame:010d}.png"),
                        os.path.join(image_dir, f"{frame + 1:010d}.png"),
                        gt,
                        noc if os.path.isfile(noc) else None,
                        _object_map(drive, gt),
                    )
                )
        return _nonempty(items, "flow_occ PNG", data_dir)
    raise ValueError(f"unknown flow dataset {dataset!r}; expected one of {FLOW_DATASETS}")


def pose_sequences(data_dir: str) -> List[PoseSequence]:
    """Every drive of a synthetic root as a pose test sequence, in drive order."""
    return [_synthetic_pose_sequence(drive) for drive in _drive_dirs(data_dir)]


def _synthetic_pose_sequence(drive: str) -> PoseSequence:
    images = ground_truth.list_files(
        os.path.join(drive, "image_02", "data"), IMAGE_EXTENSIONS, "synthetic image_02"
    )
    return PoseSequence(os.path.basename(drive), images, os.path.join(drive, "poses.txt"))


def pose_sequence(dataset: str, data_dir: str, sequence: Optional[str] = None) -> PoseSequence:
    """One pose test sequence of `dataset` (the JSON reports one sequence: run once per sequence).

    Args:
        dataset: "kitti_odometry" (`sequences/NN/image_2/%06d.png`, `poses/NN.txt`) or "synthetic"
            (a drive folder's `image_02/data/` and `poses.txt`).
        data_dir: dataset root.
        sequence: odometry sequence "NN" (default "09"), or the synthetic drive id such as "0000"
            (default: the only drive; an error if there are several).
    """
    if dataset == "kitti_odometry":
        sequence = sequence or "09"
        images = ground_truth.list_files(
            os.path.join(data_dir, "sequences", sequence, "image_2"),
            IMAGE_EXTENSIONS,
            f"KITTI odometry sequence {sequence}",
        )
        return PoseSequence(
            f"Seq {sequence}", images, os.path.join(data_dir, "poses", f"{sequence}.txt")
        )
    if dataset == "synthetic":
        drives = _drive_dirs(data_dir)
        ids = [os.path.basename(d)[: -len("_sync")].rsplit("_", 1)[-1] for d in drives]
        if sequence is None:
            if len(drives) > 1:
                raise ValueError(
                    f"{data_dir!r} holds {len(drives)} drives {ids}; choose one with --sequence"
                )
            drive = drives[0]
        elif sequence in ids:
            drive = drives[ids.index(sequence)]
        else:
            raise FileNotFoundError(
                f"no drive {sequence!r} under {data_dir!r}; drives present: {ids}"
            )
        return _synthetic_pose_sequence(drive)
    raise ValueError(f"unknown pose dataset {dataset!r}; expected one of {POSE_DATASETS}")
