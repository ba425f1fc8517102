"""The registry of named datasets: name -> reader that scans a root directory into a `ScanResult`.

Every name the pipeline accepts is listed here; an unknown name raises `ValueError` listing the
known ones (never a silent skip, STYLE.md pattern to avoid 4). More datasets can be added with
`register_dataset`.
"""

import dataclasses
import functools
from typing import Callable, Dict, List

from data_pipeline import cityscapes, kitti, sintel, video
from data_pipeline.config import DataConfig
from data_pipeline.records import ScanResult

ScanFn = Callable[[str, DataConfig], ScanResult]


@dataclasses.dataclass(frozen=True)
class DatasetEntry:
    """A registered dataset: its reader and a one-line description of the layout it reads."""

    name: str
    scan: ScanFn
    description: str


_REGISTRY: Dict[str, DatasetEntry] = {}


def register_dataset(name: str, scan: ScanFn, description: str) -> None:
    """Adds a dataset under `name`.

    Raises:
      ValueError: `name` is already registered.
    """
    if name in _REGISTRY:
        raise ValueError(f"dataset {name!r} is already registered")
    _REGISTRY[name] = DatasetEntry(name, scan, description)


def known_datasets() -> List[str]:
    """Names of every registered dataset, sorted."""
    return sorted(_REGISTRY)


def get_dataset(name: str) -> DatasetEntry:
    """Returns the entry of `name`.

    Raises:
      ValueError: unknown name; the message lists the known names.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown dataset {name!r}; known datasets: {', '.join(known_datasets())}")
    return _REGISTRY[name]


def scan_dataset(name: str, data_dir: str, config: DataConfig) -> ScanResult:
    """Scans `data_dir` with the reader registered as `name`.

    Raises:
      ValueError: unknown name, or the scan found no pair at all (the dataset would be dropped).
      FileNotFoundError: from the reader, for a missing directory or calibration file.
    """
    result = get_dataset(name).scan(data_dir, config)
    if not result.records:
        raise ValueError(
            f"dataset {name!r} at {data_dir}: no usable pair among {result.num_sequences} "
            f"sequence(s); {len(result.skipped)} file(s)/sequence(s) skipped, excluded on purpose: "
            f"{result.excluded or 'none'}"
        )
    return result


register_dataset(
    "kitti_raw",
    functools.partial(kitti.scan_kitti_raw, name="kitti_raw"),
    "KITTI raw: <date>/<date>_drive_<id>_sync/image_0{2,3}/data/%010d.png, calib_cam_to_cam.txt",
)
register_dataset(
    "kitti_odometry",
    functools.partial(kitti.scan_kitti_odometry, name="kitti_odometry"),
    "KITTI odometry: sequences/NN/image_2/%06d.png, sequences/NN/calib.txt (P2)",
)
register_dataset(
    "cityscapes",
    functools.partial(cityscapes.scan_cityscapes, name="cityscapes"),
    "Cityscapes sequences: leftImg8bit_sequence/<split>/<city>/..., camera/<split>/<city>/*.json",
)
register_dataset(
    "sintel_clean",
    functools.partial(sintel.scan_sintel, render_pass="clean", name="sintel_clean"),
    "MPI Sintel clean pass: <split>/clean/<scene>/frame_%04d.png, flow/, camdata_left/",
)
register_dataset(
    "sintel_final",
    functools.partial(sintel.scan_sintel, render_pass="final", name="sintel_final"),
    "MPI Sintel final pass: <split>/final/<scene>/frame_%04d.png, flow/, camdata_left/",
)
register_dataset(
    "synthetic",
    functools.partial(kitti.scan_kitti_raw, name="synthetic"),
    "dfpnet-synth output (KITTI raw layout with proj_depth/, flow_occ/, poses.txt ground truth)",
)
register_dataset(
    "video",
    functools.partial(video.scan_video, name="video"),
    "one's own footage: a video file, a folder of frames, or a folder of several; needs intrinsics "
    "or fov_deg",
)
