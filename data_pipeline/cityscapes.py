"""Reader for the Cityscapes sequence layout (docs/CONVENTIONS.md, 'Dataset files').

Images:      <root>/leftImg8bit_sequence/<split>/<city>/<city>_<seq>_<frame>_leftImg8bit.png (30-frame snippets)
Intrinsics:  <root>/camera/<split>/<city>/<city>_<seq>_<frame>_camera.json, `intrinsic: {fx, fy, u0, v0}`.
             Cityscapes ships one camera file per snippet (for its annotated frame 19), so a frame without
             its own file uses the file of its snippet.
Depth:       <root>/disparity/<split>/<city>/<city>_<seq>_<frame>_disparity.png where present, uint16 with
             d = (p - 1) / 256 for p > 0 and depth = baseline * fx / d.

Pairs are (frame f, frame f + stride) for every f whose partner exists (stride 2 by default: 17 fps
-> 8.5 fps, close to KITTI's 10 fps). The bottom `cityscapes_crop_bottom` of each image
(the ego car) is cut off by the pipeline before resizing; a bottom crop keeps K unchanged.
"""

import json
import os
import re
from typing import Dict, List, Optional, Tuple

import numpy as np

from data_pipeline import records
from data_pipeline.config import DataConfig

_LAYOUT = (
    "the Cityscapes layout <root>/leftImg8bit_sequence/<split>/<city>/<city>_<seq>_<frame>_leftImg8bit.png "
    "with <root>/camera/<split>/<city>/<city>_<seq>_<frame>_camera.json"
)
_IMAGE_RE = re.compile(r"^(?P<city>.+)_(?P<seq>\d{6})_(?P<frame>\d{6})_leftImg8bit\.png$")
_CAMERA_RE = re.compile(r"^(?P<city>.+)_(?P<seq>\d{6})_(?P<frame>\d{6})_camera\.json$")


def read_camera_json(path: str) -> Tuple[np.ndarray, float]:
    """Reads a Cityscapes camera file.

    Returns:
      (K [3, 3] float64 in pixels of the full 2048x1024 image, stereo baseline in metres (0 if
      absent)).

    Raises:
      ValueError: the file is not JSON or lacks `intrinsic.fx/fy/u0/v0`.
    """
    try:
        with open(path, "r", encoding="utf-8") as f:
            camera = json.load(f)
        intrinsic = camera["intrinsic"]
        fx, fy, u0, v0 = (float(intrinsic[key]) for key in ("fx", "fy", "u0", "v0"))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"{path}: not a Cityscapes camera file with 'intrinsic': {{fx, fy, u0, v0}} ({e!r})"
        )
    baseline = float(camera.get("extrinsic", {}).get("baseline", 0.0))
    return np.array([[fx, 0.0, u0], [0.0, fy, v0], [0.0, 0.0, 1.0]]), baseline


def scan_cityscapes(root: str, config: DataConfig, name: str = "cityscapes") -> records.ScanResult:
    """Lists the frame pairs of every Cityscapes snippet of `config.cityscapes_split`.

    Args:
      root: directory holding `leftImg8bit_sequence/` and `camera/`.
      config: uses `cityscapes_split`, `cityscapes_stride`, `cityscapes_crop_bottom`, `validate`,
        `strict`.
      name: registry name recorded in the result.

    Raises:
      FileNotFoundError: the split's image or camera directory is missing, or a snippet has no
        camera file.
      ValueError: a camera file cannot be parsed, or the frames of a pair differ in size.
    """
    split = config.cityscapes_split
    image_root = os.path.join(root, "leftImg8bit_sequence", split)
    camera_root = os.path.join(root, "camera", split)
    disparity_root = os.path.join(root, "disparity", split)
    records.require_dir(image_root, _LAYOUT)
    records.require_dir(
        camera_root, f"one <city>/<city>_<seq>_<frame>_camera.json per snippet ({_LAYOUT})"
    )
    result = records.ScanResult(name=name, root=root, crop_bottom=config.cityscapes_crop_bottom)
    checker = records.FileChecker(result, config.validate, config.strict)
    cities = sorted(c for c in os.listdir(image_root) if os.path.isdir(os.path.join(image_root, c)))
    if not cities:
        raise FileNotFoundError(f"no city directory in {image_root}; expected {_LAYOUT}")
    for city in cities:
        snippets = _city_snippets(os.path.join(image_root, city))
        cameras = _camera_files(os.path.join(camera_root, city))
        for snippet in sorted(snippets):
            result.num_sequences += 1
            frames = sorted(snippets[snippet])
            pairs = records.frame_pairs(
                frames, config.cityscapes_stride, checker, os.path.join(image_root, city, snippet)
            )
            camera_cache: Dict[str, Tuple[np.ndarray, float]] = {}
            for i, j, hw in pairs:
                number, path_t = frames[i]
                K, baseline = _snippet_camera(
                    cameras, camera_cache, os.path.join(camera_root, city), snippet, number
                )
                depth_path = os.path.join(
                    disparity_root, city, f"{snippet}_{number:06d}_disparity.png"
                )
                depth = _disparity_ground_truth(checker, depth_path, hw, K, baseline)
                if depth is None:
                    continue
                result.records.append(
                    records.PairRecord(
                        image_t=path_t,
                        image_t1=frames[j][1],
                        K=tuple(K.ravel()),
                        image_hw=hw,
                        sequence=snippet,
                        depth_gt=depth[0],
                        depth_scale=depth[1],
                    )
                )
    if any(r.depth_gt for r in result.records):
        result.depth_format = records.DEPTH_CITYSCAPES_DISPARITY
    return result


def _city_snippets(city_dir: str) -> Dict[str, List[Tuple[int, str]]]:
    """Groups the frames of one city folder by snippet: {"<city>_<seq>": [(frame number, path)]},
    unsorted."""
    snippets: Dict[str, List[Tuple[int, str]]] = {}
    with os.scandir(city_dir) as entries:
        for entry in entries:
            match = _IMAGE_RE.match(entry.name)
            if match:
                key = f"{match.group('city')}_{match.group('seq')}"
                snippets.setdefault(key, []).append((int(match.group("frame")), entry.path))
    return snippets


def _snippet_camera(
    cameras: Dict[Tuple[str, object], str],
    camera_cache: Dict[str, Tuple[np.ndarray, float]],
    camera_dir: str,
    snippet: str,
    number: int,
) -> Tuple[np.ndarray, float]:
    """(K, baseline) of frame `number` of `snippet`: from its own camera file, else its snippet's.

    Each file is read once into `camera_cache`; FileNotFoundError when the snippet has no camera
    file.
    """
    camera_path = cameras.get((snippet, number)) or cameras.get((snippet, None))
    if camera_path is None:
        expected = os.path.join(camera_dir, f"{snippet}_{number:06d}_camera.json")
        raise FileNotFoundError(
            f"file {expected} not found (nor any camera file of snippet "
            f"{snippet}); expected the Cityscapes camera intrinsics json"
        )
    if camera_path not in camera_cache:
        camera_cache[camera_path] = read_camera_json(camera_path)
    return camera_cache[camera_path]


def _disparity_ground_truth(
    checker: records.FileChecker,
    depth_path: str,
    hw: Tuple[int, int],
    K: np.ndarray,
    baseline: float,
) -> Optional[Tuple[str, float]]:
    """(disparity path, baseline * fx) of a pair's frame; ("", 0.0) when it has no disparity file or
    the camera no baseline to turn disparity into depth; None when the file is corrupt or of another
    size than the image (skipped, and so is the pair)."""
    if not (os.path.exists(depth_path) and baseline > 0):
        return "", 0.0
    size = checker.png_size(depth_path)
    if size is None:
        return None
    if size != hw:
        checker.skip(
            depth_path,
            f"disparity is {size[0]}x{size[1]} but the image is {hw[0]}x{hw[1]}",
        )
        return None
    return depth_path, float(baseline * K[0, 0])


def _camera_files(directory: str) -> Dict[Tuple[str, object], str]:
    """Maps (snippet, frame) and (snippet, None) (the snippet's first file) to camera json paths."""
    files: Dict[Tuple[str, object], str] = {}
    if not os.path.isdir(directory):
        return files
    for entry in sorted(os.listdir(directory)):
        match = _CAMERA_RE.match(entry)
        if match:
            snippet = f"{match.group('city')}_{match.group('seq')}"
            path = os.path.join(directory, entry)
            files[(snippet, int(match.group("frame")))] = path
            files.setdefault((snippet, None), path)
    return files
