"""What a reader produces (`PairRecord`, `ScanResult`) and the file checks every reader shares.

Readers list pairs in Python (directory scans and small text files only); the images themselves are
decoded later by tf.data in parallel. During the scan every image is checked cheaply so that a
corrupt file is found before training rather than halfway through an epoch:

- `validate="header"` (default): the PNG signature, the IHDR chunk (which also gives the size used
  to check that both frames of a pair agree) and the trailing IEND chunk, which a truncated download
  lacks. Two small reads per file, so 100k files scan in seconds.
- `validate="decode"`: additionally decodes every image with OpenCV (slow; for a one-off `inspect`).

A bad file is skipped and recorded in `ScanResult.skipped` with its reason, and a warning is logged;
with `strict=True` it raises `ValueError` instead. Pairs that would use a skipped frame are not
formed. A frame whose size differs from the other frames of its sequence is such a bad file: its
pairs are left out and the rest of the sequence is kept.

The header check cannot see corrupt pixel data behind a sound header; `data_pipeline.pipeline`
decodes a sample of the files up front and names any file that fails to decode later (docs/DESIGN.md
"Errors and faults").
"""

import collections
import dataclasses
import os
import struct
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from absl import logging

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_FLO_MAGIC = 202021.25

# Ground-truth encodings the tf.data decoders know (data_pipeline.decode).
DEPTH_KITTI_PNG = "kitti_depth_png"  # uint16, depth * 256, 0 = invalid
DEPTH_CITYSCAPES_DISPARITY = (
    "cityscapes_disparity"  # uint16, d = (p - 1) / 256, depth = baseline fx / d
)
FLOW_KITTI_PNG = "kitti_flow_png"  # uint16 RGB, (value - 2^15) / 64, B = valid
FLOW_FLO = "flo"  # Middlebury .flo, float32


@dataclasses.dataclass(frozen=True)
class PairRecord:
    """One training pair (I_t, I_t+1) as found on disk.

    Attributes:
      image_t: path of I_t.
      image_t1: path of I_t+1.
      K: 3x3 intrinsics of the image as stored, pixels, row-major tuple of 9 floats.
      image_hw: (height, width) of both images as stored.
      sequence: name of the sequence (drive, snippet, scene) the pair belongs to.
      depth_gt: path of frame t's ground-truth depth (or disparity) file, "" when there is none.
      depth_scale: Cityscapes `baseline * fx` that turns disparity into depth; 0 otherwise.
      flow_gt: path of the ground-truth forward flow t -> t+1, "" when there is none.
      flow_invalid: Sintel mask of pixels without valid flow, "" when there is none.
    """

    image_t: str
    image_t1: str
    K: Tuple[float, ...]
    image_hw: Tuple[int, int]
    sequence: str
    depth_gt: str = ""
    depth_scale: float = 0.0
    flow_gt: str = ""
    flow_invalid: str = ""

    def K_matrix(self) -> np.ndarray:
        """Returns K as a [3, 3] float64 array."""
        return np.asarray(self.K, np.float64).reshape(3, 3)

    def files(self) -> List[str]:
        """Every file the pipeline reads for this pair: both frames, then the ground truth it
        has."""
        return [
            p
            for p in (self.image_t, self.image_t1, self.depth_gt, self.flow_gt, self.flow_invalid)
            if p
        ]


@dataclasses.dataclass(frozen=True)
class Skipped:
    """A file or sequence left out of the dataset, and why."""

    path: str
    reason: str


@dataclasses.dataclass
class ScanResult:
    """Everything a reader found under one dataset root.

    Attributes:
      name: registry name of the dataset.
      root: the directory scanned.
      records: the pairs, in sequence order then frame order.
      skipped: files and sequences left out, each with its reason.
      num_sequences: sequences found (including those skipped).
      depth_format: encoding of `PairRecord.depth_gt` files (`DEPTH_*`), "" when the dataset has
        none.
      flow_format: encoding of `PairRecord.flow_gt` files (`FLOW_*`), "" when the dataset has none.
      crop_bottom: fraction of rows cut off the bottom of every image before resizing.
      excluded: pairs or sequences left out on purpose (not defects), counted by reason, e.g.
        `{"static pairs": 12, "test split drives": 3}`.
      warnings: problems that leave the data usable, each one line (a truncated video whose decoded
        frames are kept).
    """

    name: str
    root: str
    records: List[PairRecord] = dataclasses.field(default_factory=list)
    skipped: List[Skipped] = dataclasses.field(default_factory=list)
    num_sequences: int = 0
    depth_format: str = ""
    flow_format: str = ""
    crop_bottom: float = 0.0
    excluded: Dict[str, int] = dataclasses.field(default_factory=dict)
    warnings: List[str] = dataclasses.field(default_factory=list)

    def exclude(self, reason: str, count: int = 1) -> None:
        """Counts `count` pairs or sequences left out on purpose for `reason`."""
        self.excluded[reason] = self.excluded.get(reason, 0) + count

    def warn(self, message: str) -> None:
        """Logs `message` as a warning and keeps it in `warnings`."""
        logging.warning("%s", message)
        self.warnings.append(message)


class FileChecker:
    """Checks files once each, remembers the outcome, and records skips into a `ScanResult`.

    Args:
      result: the scan being filled; skips are appended to `result.skipped`.
      validate: `"header"` or `"decode"` (see the module docstring).
      strict: raise `ValueError` on the first bad file instead of skipping it.
    """

    def __init__(self, result: ScanResult, validate: str = "header", strict: bool = False):
        self._result = result
        self._validate = validate
        self._strict = strict
        self._png: Dict[str, Optional[Tuple[int, int]]] = {}

    def skip(self, path: str, reason: str) -> None:
        """Records that `path` is left out; raises in strict mode."""
        if self._strict:
            raise ValueError(f"{path}: {reason} (strict mode; set strict=False to skip such files)")
        logging.warning("skipping %s: %s", path, reason)
        self._result.skipped.append(Skipped(path, reason))

    def png_size(self, path: str) -> Optional[Tuple[int, int]]:
        """Returns (height, width) of a valid PNG, or None after recording why it was skipped."""
        if path not in self._png:
            reason, size = _check_png(path, decode=self._validate == "decode")
            if reason:
                self.skip(path, reason)
            self._png[path] = size
        return self._png[path]

    def flo_ok(self, path: str, image_hw: Tuple[int, int]) -> bool:
        """Checks a .flo header and length against the image size; records a skip if it is bad."""
        reason = check_flo(path, image_hw)
        if reason:
            self.skip(path, reason)
        return not reason


def _check_png(path: str, decode: bool) -> Tuple[str, Optional[Tuple[int, int]]]:
    """Returns ("", (h, w)) for a sound PNG, else (reason, None)."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(24)
            if size >= 24 + len(_PNG_IEND):
                f.seek(size - len(_PNG_IEND))
                tail = f.read(len(_PNG_IEND))
            else:
                tail = b""
    except OSError as e:
        return f"cannot read file ({e.strerror})", None
    if size == 0:
        return "empty file", None
    if head[:8] != _PNG_SIGNATURE:
        return "not a PNG file (bad signature)", None
    if len(head) < 24 or head[12:16] != b"IHDR":
        return "corrupt PNG (no IHDR chunk)", None
    width, height = struct.unpack(">II", head[16:24])
    if tail != _PNG_IEND:
        return "truncated PNG (no IEND chunk at the end)", None
    if width == 0 or height == 0:
        return f"corrupt PNG (size {height}x{width})", None
    if decode and cv2.imread(path, cv2.IMREAD_UNCHANGED) is None:
        return "corrupt PNG (OpenCV cannot decode it)", None
    return "", (int(height), int(width))


def check_flo(path: str, image_hw: Tuple[int, int]) -> str:
    """Returns "" for a .flo file whose header and length match `image_hw`, else the reason."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(12)
    except OSError as e:
        return f"cannot read file ({e.strerror})"
    if len(head) < 12:
        return "truncated .flo (no header)"
    magic = struct.unpack("<f", head[:4])[0]
    width, height = struct.unpack("<ii", head[4:12])
    if magic != _FLO_MAGIC:
        return f"not a .flo file (magic {magic}, expected {_FLO_MAGIC})"
    if (height, width) != tuple(image_hw):
        return f".flo size {height}x{width} differs from the image size {image_hw[0]}x{image_hw[1]}"
    if size != 12 + 8 * width * height:
        return f"truncated .flo ({size} bytes, expected {12 + 8 * width * height})"
    return ""


def frame_pairs(
    frames: Sequence[Tuple[int, str]], stride: int, checker: FileChecker, sequence: str
) -> List[Tuple[int, int, Tuple[int, int]]]:
    """Forms the pairs (frames[i], frames[j]) whose frame numbers differ by exactly `stride`.

    The frames of a sequence come from one camera, so they share one size: the size most of its
    sound frames have (the earliest frame's on a tie). A frame of another size is skipped with both
    sizes in its reason, and its pairs are left out; the other pairs of the sequence are kept.

    Args:
      frames: (frame number, path) of one sequence, any order.
      stride: frame-number step from I_t to I_t+1.
      checker: validates each image and records skips.
      sequence: sequence directory, named in the skip record of a too-short sequence.

    Returns:
      [(i, j, (height, width))] positions into `frames` sorted by frame number, in frame order.

    Raises:
      ValueError: in strict mode, on the first bad frame (a frame of another size included).
    """
    ordered = sorted(frames)
    if len(ordered) < 2:
        checker.skip(sequence, f"sequence has {len(ordered)} frame(s); a pair needs at least 2")
        return []
    position = {number: i for i, (number, _) in enumerate(ordered)}
    candidates = [
        (i, position[number + stride])
        for i, (number, _) in enumerate(ordered)
        if number + stride in position
    ]
    used = sorted({k for pair in candidates for k in pair})
    sizes = {k: checker.png_size(ordered[k][1]) for k in used}
    counts = collections.Counter(size for size in sizes.values() if size is not None)
    expected = counts.most_common(1)[0][0] if counts else None
    for k in used:
        size = sizes[k]
        if size is not None and size != expected:
            checker.skip(
                ordered[k][1],
                f"frames differ in size: the other frames of this sequence are "
                f"{expected[0]}x{expected[1]}, this one is {size[0]}x{size[1]} "
                "(height x width); its pairs are left out",
            )
    pairs = [
        (i, j, expected)
        for i, j in candidates
        if expected is not None and sizes[i] == expected and sizes[j] == expected
    ]
    if not pairs:
        checker.skip(sequence, f"no two readable frames {stride} apart among {len(ordered)} frames")
    return pairs


def list_numbered_files(
    directory: str, parse: Callable[[str], Optional[int]]
) -> List[Tuple[int, str]]:
    """Lists `(number, path)` of the files in `directory` whose name `parse` maps to a frame
    number."""
    found = []
    with os.scandir(directory) as entries:
        for entry in entries:
            number = parse(entry.name)
            if number is not None and entry.is_file():
                found.append((number, entry.path))
    return sorted(found)


def require_dir(path: str, layout: str) -> None:
    """Raises `FileNotFoundError` naming `path` and the layout expected there, if it is not a
    directory."""
    if not os.path.isdir(path):
        raise FileNotFoundError(f"directory {path} not found; expected {layout}")


def require_file(path: str, layout: str) -> None:
    """Raises `FileNotFoundError` naming `path` and what it should hold, if it is not a file."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"file {path} not found; expected {layout}")
