"""Reader for the MPI Sintel layout (docs/CONVENTIONS.md, 'Dataset files'), clean and final passes.

Images:      <root>/<split>/{clean,final}/<scene>/frame_%04d.png
Flow:        <root>/<split>/flow/<scene>/frame_%04d.flo (frame i -> i+1), where present
Invalid:     <root>/<split>/invalid/<scene>/frame_%04d.png (non-zero = no valid flow), where present
Intrinsics:  <root>/<split>/camdata_left/<scene>/frame_%04d.cam (from the Sintel depth package): float32
             tag 202021.25, then the 3x3 intrinsics and the 3x4 extrinsics as float64. Without them a
             nominal K (focal `sintel_nominal_focal`, principal point at the image centre) is used only if
             the config asks for it; otherwise the missing directory raises `FileNotFoundError`.
"""

import os
import re
import struct

import numpy as np

from data_pipeline import records
from data_pipeline.config import DataConfig

_LAYOUT = "the Sintel layout <root>/<split>/{clean,final}/<scene>/frame_%04d.png"
_FRAME_RE = re.compile(r"^frame_(\d{4})\.png$")
_CAM_MAGIC = 202021.25
PASSES = ("clean", "final")


def read_cam_file(path: str) -> np.ndarray:
    """Reads the 3x3 intrinsics of a Sintel `.cam` file.

    Raises:
      ValueError: wrong tag or a file too short to hold the matrices.
    """
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < 4 + 8 * (9 + 12):
        raise ValueError(f"{path}: truncated Sintel .cam file ({len(data)} bytes, expected 172)")
    magic = struct.unpack("<f", data[:4])[0]
    if magic != _CAM_MAGIC:
        raise ValueError(f"{path}: not a Sintel .cam file (tag {magic}, expected {_CAM_MAGIC})")
    return np.frombuffer(data, dtype="<f8", count=9, offset=4).reshape(3, 3).astype(np.float64)


def scan_sintel(
    root: str, config: DataConfig, render_pass: str, name: str = ""
) -> records.ScanResult:
    """Lists the consecutive pairs of every Sintel scene of one render pass.

    Args:
      root: directory holding `<split>/` (e.g. the unpacked MPI-Sintel-complete).
      config: uses `sintel_split`, `sintel_nominal_focal`, `validate`, `strict`.
      render_pass: "clean" or "final".
      name: registry name recorded in the result (default `sintel_<pass>`).

    Raises:
      FileNotFoundError: the pass directory is missing, or camdata_left/ is missing and no nominal
        focal length is configured.
      ValueError: an unknown pass, a bad .cam file, or the frames of a pair differ in size.
    """
    if render_pass not in PASSES:
        raise ValueError(f"Sintel render pass {render_pass!r}: expected one of {PASSES}")
    split_dir = os.path.join(root, config.sintel_split)
    pass_dir = os.path.join(split_dir, render_pass)
    records.require_dir(pass_dir, _LAYOUT)
    camera_dir = os.path.join(split_dir, "camdata_left")
    if not os.path.isdir(camera_dir) and config.sintel_nominal_focal <= 0:
        raise FileNotFoundError(
            f"directory {camera_dir} not found; expected the Sintel camera files <scene>/frame_%04d.cam (from "
            "MPI-Sintel-depth-training), or set sintel_nominal_focal to use a nominal K"
        )
    result = records.ScanResult(name=name or f"sintel_{render_pass}", root=root)
    checker = records.FileChecker(result, config.validate, config.strict)
    scenes = sorted(s for s in os.listdir(pass_dir) if os.path.isdir(os.path.join(pass_dir, s)))
    if not scenes:
        raise FileNotFoundError(f"no scene directory in {pass_dir}; expected {_LAYOUT}")
    for scene in scenes:
        result.num_sequences += 1
        frames = records.list_numbered_files(
            os.path.join(pass_dir, scene),
            lambda n: int(_FRAME_RE.match(n).group(1)) if _FRAME_RE.match(n) else None,
        )
        for i, j, hw in records.frame_pairs(frames, 1, checker, os.path.join(pass_dir, scene)):
            number, path_t = frames[i]
            K = _intrinsics(camera_dir, scene, number, hw, config)
            flow = os.path.join(split_dir, "flow", scene, f"frame_{number:04d}.flo")
            if os.path.exists(flow):
                if not checker.flo_ok(flow, hw):
                    continue
            else:
                flow = ""
            invalid = os.path.join(split_dir, "invalid", scene, f"frame_{number:04d}.png")
            if os.path.exists(invalid):
                size = checker.png_size(invalid)
                if size is None:
                    continue
                if size != hw:
                    checker.skip(
                        invalid, f"mask is {size[0]}x{size[1]} but the image is {hw[0]}x{hw[1]}"
                    )
                    continue
            else:
                invalid = ""
            result.records.append(
                records.PairRecord(
                    image_t=path_t,
                    image_t1=frames[j][1],
                    K=tuple(K.ravel()),
                    image_hw=hw,
                    sequence=f"{render_pass}/{scene}",
                    flow_gt=flow,
                    flow_invalid=invalid if flow else "",
                )
            )
    if any(r.flow_gt for r in result.records):
        result.flow_format = records.FLOW_FLO
    return result


def _intrinsics(camera_dir, scene, number, hw, config):
    """K of one frame from its .cam file, or the configured nominal K when camdata_left/ is
    absent."""
    if not os.path.isdir(camera_dir):
        f = config.sintel_nominal_focal
        return np.array([[f, 0.0, (hw[1] - 1) / 2.0], [0.0, f, (hw[0] - 1) / 2.0], [0.0, 0.0, 1.0]])
    path = os.path.join(camera_dir, scene, f"frame_{number:04d}.cam")
    records.require_file(
        path, "the Sintel camera file of this frame (float32 tag, 3x3 and 3x4 float64)"
    )
    return read_cam_file(path)
