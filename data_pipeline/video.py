"""Reader for one's own footage (`dataset=video`): video files and frame folders, decoded once into
a cache.

`data_dir` is
- a video file (anything OpenCV's `VideoCapture` opens): one sequence;
- a folder of frames (png, jpg, bmp, tif, webp, ppm), in file-name order with numbers compared as
  numbers (`frame_2` before `frame_10`): one sequence;
- a folder holding several of either (videos recognised by their extension, frame folders as
  subfolders): one sequence each, in name order. Other files there are counted in
  `ScanResult.excluded`.

Frame cache. tf.data decodes PNG files only (`decode.read_rgb`, behind the cheap header checks of
`records`), so every source is prepared once into an entry under `DataConfig.video_cache_dir`: the
used frames of a video decoded with OpenCV and written as lossless PNG at the source size, the used
frames of a folder that holds other formats (jpg, ...) converted the same way (a folder of PNG
frames is read in place), and for every source the small grey frames of the static-pair test
(`thumbs.npz`). Why it is built so:
- The default location is the user's cache directory (`$XDG_CACHE_HOME/dfpnet-tf/video`, else
  `~/.cache/dfpnet-tf/video`), never the source's folder, which may be read-only or shared, and
  which a user does not expect a training run to fill with thousands of files. The scan logs where
  it writes.
- An entry, `<source name>-<hash of its absolute path>-step<N>`, holds the frames of one frame step
  only: a 5-minute 1080p clip at 30 fps has 9000 frames, about 25 GB of PNG, and every third frame
  is a third.
- An entry is written into a temporary directory and renamed into place once its `manifest.json` is
  written, so an interrupted decode never leaves an entry that a later scan would take for a
  complete one. Temporary directories left by processes that no longer run are removed at the next
  decode.
- A later scan reuses an entry while the source's size and modification time (for a folder: the
  names, sizes and modification times of its frames) equal the manifest's, and decodes again
  otherwise (a clip recorded or copied again under the same name).

Bad input. A video that OpenCV cannot open, or with fewer than 2 decodable frames, is skipped with
its reason (`strict` raises), as the other readers treat an unusable sequence. When fewer frames
decode than the container's CAP_PROP_FRAME_COUNT, both counts go into `ScanResult.warnings` and the
decoded frames are used. A frame of a folder that OpenCV cannot decode is skipped, and its pairs are
left out.

Intrinsics, in this order: `DataConfig.intrinsics`, a file with a 3x3 K or one line `fx fy cx cy`
(`formats.read_intrinsics`); else `fov_deg`, the horizontal field of view
(`formats.intrinsics_from_fov`); else `ValueError`. Both are in pixels of the source frames, which
is what the cache stores, so a record's K is the source K; the pipeline updates it with every crop
and resize, as for every dataset.

Frame selection: every `frame_stride`-th frame, or a step of round(fps / `target_fps`) from the
video's own frame rate; a pair is two consecutive used frames. Static pairs: with `skip_static`, a
pair whose frames differ by less than `static_min_image_diff` (`mean_abs_diff`: grey levels in
[0, 1], both frames area-resized to 64x36) is left out and counted in `ScanResult.excluded`.
"""

import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
from typing import Callable, Dict, List, Optional, Tuple

import cv2
import numpy as np
from absl import logging

from data_pipeline import records
from data_pipeline.config import DataConfig
from dfpnet_tf import formats

VIDEO_EXTENSIONS = (
    ".mp4",
    ".avi",
    ".mov",
    ".mkv",
    ".webm",
    ".m4v",
    ".mpg",
    ".mpeg",
    ".wmv",
    ".flv",
    ".ts",
    ".mts",
    ".m2ts",
    ".3gp",
    ".ogv",
)
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
THUMB_HW = (36, 64)  # (height, width) of the grey frames the static test compares
_CACHE_VERSION = 1
_MANIFEST = "manifest.json"
_THUMBS = "thumbs.npz"
_LAYOUT = (
    "a video file (anything OpenCV reads), a folder of frames (png, jpg, ...) or a folder holding "
    "several of either"
)
_NO_INTRINSICS = (
    "dataset 'video' needs the camera intrinsics: set --data=intrinsics=FILE (a 3x3 K or one line "
    "'fx fy cx cy', pixels of the source frames) or --data=fov_deg=N (horizontal field of view)"
)


@dataclasses.dataclass(frozen=True)
class _Source:
    """One sequence: a video file, or a frame folder with its frame files in order."""

    path: str
    kind: str  # "video" or "frames"
    frames: Tuple[str, ...] = ()


# ---------------------------------------------------------------------------------------------- intrinsics


def _intrinsics_source(config: DataConfig) -> Callable[[Tuple[int, int], str], np.ndarray]:
    """Returns `K_of(image_hw, source)` from the config, checked before any frame is decoded.

    Raises:
      ValueError: neither `intrinsics` nor `fov_deg` is set (the message names both), or a bad file.
      FileNotFoundError: the intrinsics file is missing.
    """
    if config.intrinsics:
        records.require_file(
            config.intrinsics, f"the camera intrinsics: {formats.INTRINSICS_LAYOUT}"
        )
        K = formats.read_intrinsics(config.intrinsics)
        if config.fov_deg:
            logging.warning(
                "video: K from %s; fov_deg=%g is not used", config.intrinsics, config.fov_deg
            )

        def from_file(image_hw, source):
            h, w = image_hw
            if not (-0.5 <= K[0, 2] <= w - 0.5 and -0.5 <= K[1, 2] <= h - 0.5):
                raise ValueError(
                    f"{config.intrinsics}: the principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside "
                    f"the {w}x{h} (width x height) frames of {source}; expected K in pixels of the "
                    "source frames"
                )
            return K

        return from_file
    if config.fov_deg:
        return lambda image_hw, source: formats.intrinsics_from_fov(config.fov_deg, *image_hw)
    raise ValueError(_NO_INTRINSICS)


# ---------------------------------------------------------------------------------------------- static pairs


def thumbnail(image: np.ndarray) -> np.ndarray:
    """The small grey frame of the static test: ITU-R 601 grey, area-resized to `THUMB_HW`.

    Args:
      image: [H, W, 3] BGR (as OpenCV reads) or [H, W] grey, uint8.

    Returns:
      [36, 64] uint8.
    """
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    return cv2.resize(grey, (THUMB_HW[1], THUMB_HW[0]), interpolation=cv2.INTER_AREA)


def mean_abs_diff(thumb_a: np.ndarray, thumb_b: np.ndarray) -> float:
    """Mean |a - b| of two uint8 thumbnails as grey levels in [0, 1]."""
    return float(np.mean(np.abs(thumb_a.astype(np.float64) - thumb_b.astype(np.float64))) / 255.0)


# ---------------------------------------------------------------------------------------------- sources


def _name_key(name: str):
    """Sort key: file name with its digit runs compared as numbers (frame_2 before frame_10)."""
    return [
        int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)
    ], name


def _has_extension(name: str, extensions) -> bool:
    return os.path.splitext(name)[1].lower() in extensions


def _frame_files(directory: str) -> List[str]:
    """Image files of `directory`, in name order."""
    names = [
        n
        for n in os.listdir(directory)
        if not n.startswith(".")
        and _has_extension(n, IMAGE_EXTENSIONS)
        and os.path.isfile(os.path.join(directory, n))
    ]
    return [os.path.join(directory, n) for n in sorted(names, key=_name_key)]


def _find_sources(
    root: str, cache_root: str, result: records.ScanResult, checker: records.FileChecker
) -> List[_Source]:
    """The sequences of `data_dir` (see the module docstring), in name order."""
    if os.path.isfile(root):
        return [_Source(os.path.abspath(root), "video")]
    frames = _frame_files(root)
    names = sorted((n for n in os.listdir(root) if not n.startswith(".")), key=_name_key)
    if frames:
        others = len(names) - len(frames)
        if others:
            result.exclude("entries beside the frames of the frame folder", others)
        return [_Source(os.path.abspath(root), "frames", tuple(frames))]
    sources, others = [], 0
    for name in names:
        path = os.path.abspath(os.path.join(root, name))
        if os.path.isdir(path):
            if path == cache_root:
                continue
            sub_frames = _frame_files(path)
            if sub_frames:
                sources.append(_Source(path, "frames", tuple(sub_frames)))
            else:
                checker.skip(path, f"folder holds no frame ({', '.join(IMAGE_EXTENSIONS)})")
        elif _has_extension(name, VIDEO_EXTENSIONS):
            sources.append(_Source(path, "video"))
        else:
            others += 1
    if others:
        result.exclude("files that are neither a video nor a frame (by extension)", others)
    if not sources and not result.skipped:
        raise FileNotFoundError(
            f"no video (by extension: {', '.join(VIDEO_EXTENSIONS)}) and no frame in {root}; "
            f"expected {_LAYOUT}"
        )
    return sources


def _signature(source: _Source) -> Dict[str, object]:
    """What identifies the source's content for the cache: size and mtime of a video, else of every
    frame."""
    if source.kind == "video":
        stat = os.stat(source.path)
        return {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns}
    digest = hashlib.sha1()
    for path in source.frames:
        stat = os.stat(path)
        digest.update(
            f"{os.path.basename(path)}\t{stat.st_size}\t{stat.st_mtime_ns}\n".encode("utf-8")
        )
    return {"frames": len(source.frames), "listing_sha1": digest.hexdigest()}


def default_cache_dir() -> str:
    """`$XDG_CACHE_HOME/dfpnet-tf/video`, or `~/.cache/dfpnet-tf/video` without XDG_CACHE_HOME."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "dfpnet-tf", "video")


def cache_dir(config: DataConfig) -> str:
    """The absolute cache directory of the config (`video_cache_dir`, else
    `default_cache_dir()`)."""
    return os.path.abspath(
        os.path.expanduser(config.video_cache_dir)
        if config.video_cache_dir
        else default_cache_dir()
    )


def entry_dir(cache_root: str, source_path: str, step: int) -> str:
    """The cache entry of a source at a frame step: `<name>-<hash of the absolute path>-step<N>`."""
    path = os.path.abspath(source_path)
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", os.path.basename(path))[:48]
    digest = hashlib.sha1(path.encode("utf-8")).hexdigest()[:12]
    return os.path.join(cache_root, f"{stem}-{digest}-step{step}")


def _frame_step(source: _Source, config: DataConfig, fps: float) -> int:
    """Frame step from `frame_stride`, or from `target_fps` and the video's frame rate.

    Raises:
      ValueError: `target_fps` for a frame folder, or for a video whose container records no frame
        rate.
    """
    if not config.target_fps:
        return config.frame_stride
    if source.kind != "video":
        raise ValueError(
            f"target_fps={config.target_fps:g} needs the frame rate of the source, which the frame "
            f"folder {source.path} does not record; set frame_stride=N (every N-th frame) instead"
        )
    if not (math.isfinite(fps) and fps > 0.0):
        raise ValueError(
            f"target_fps={config.target_fps:g}: the container of {source.path} records no frame rate "
            f"(CAP_PROP_FPS = {fps}); set frame_stride=N (every N-th frame) instead"
        )
    step = max(1, int(round(fps / config.target_fps)))
    logging.info(
        "video %s: %.4g fps, every %d-th frame gives %.4g fps (target_fps=%g)",
        source.path,
        fps,
        step,
        fps / step,
        config.target_fps,
    )
    return step


# ---------------------------------------------------------------------------------------------- cache


def _write_png(path: str, image: np.ndarray) -> None:
    if not cv2.imwrite(path, image):
        raise OSError(
            f"cannot write the cached frame {path} (is the disk of video_cache_dir full?)"
        )


def _decode_video(capture, step: int, directory: str):
    """Decodes every `step`-th frame of an opened capture into `directory`.

    Returns:
      (frames [[number, file name]], thumbnails, frames decoded in all).
    """
    frames, thumbs = [], []
    index = 0
    while True:
        if index % step:
            if not capture.grab():
                break
        else:
            ok, image = capture.read()
            if not ok:
                break
            name = f"frame_{index:06d}.png"
            _write_png(os.path.join(directory, name), image)
            frames.append([index // step, name])
            thumbs.append(thumbnail(image))
        index += 1
    return frames, thumbs, index


def _read_folder(source: _Source, step: int, directory: str, in_place: bool):
    """Reads every `step`-th frame of a folder; converts it to PNG in `directory` unless `in_place`.

    Returns:
      (frames [[number, file name]], thumbnails, unreadable [[path, reason]]). File names are
      relative to the source folder when `in_place`, else to `directory`.
    """
    frames, thumbs, unreadable = [], [], []
    for index in range(0, len(source.frames), step):
        path = source.frames[index]
        image = cv2.imread(path, cv2.IMREAD_COLOR)
        if image is None:
            unreadable.append([path, "OpenCV cannot decode this frame; its pairs are left out"])
            continue
        if in_place:
            name = os.path.basename(path)
        else:
            name = f"frame_{index:06d}.png"
            _write_png(os.path.join(directory, name), image)
        frames.append([index // step, name])
        thumbs.append(thumbnail(image))
    return frames, thumbs, unreadable


def _read_manifest(entry: str) -> Optional[dict]:
    try:
        with open(os.path.join(entry, _MANIFEST), "r", encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _remove_stale_temporaries(cache_root: str, entry_name: str) -> None:
    """Removes temporary directories of `entry_name` whose process no longer runs (interrupted
    decodes)."""
    prefix = f".{entry_name}.tmp-"
    for name in os.listdir(cache_root):
        if not name.startswith(prefix):
            continue
        pid_text = name[len(prefix) :].split("-", 1)[0]
        try:
            os.kill(int(pid_text), 0)
            continue  # still running: a decode in progress
        except ProcessLookupError:
            pass
        except (ValueError, PermissionError):
            continue
        logging.info(
            "video: removing %s, left by an interrupted decode", os.path.join(cache_root, name)
        )
        shutil.rmtree(os.path.join(cache_root, name), ignore_errors=True)


def _build_entry(entry: str, build: Callable[[str], dict]) -> dict:
    """Runs `build(temporary_dir) -> manifest`, writes the manifest, and renames the directory to
    `entry`."""
    cache_root, entry_name = os.path.split(entry)
    os.makedirs(cache_root, exist_ok=True)
    _remove_stale_temporaries(cache_root, entry_name)
    temporary = tempfile.mkdtemp(prefix=f".{entry_name}.tmp-{os.getpid()}-", dir=cache_root)
    try:
        manifest = build(temporary)
        with open(os.path.join(temporary, _MANIFEST), "w", encoding="utf-8") as f:
            json.dump(manifest, f, indent=1)
        if os.path.isdir(entry):
            shutil.rmtree(entry)  # outdated: its source changed
        try:
            os.rename(temporary, entry)
        except OSError:
            # Another process renamed its own copy into place first: use it if it is of the same
            # source.
            if (_read_manifest(entry) or {}).get("signature") != manifest["signature"]:
                raise
            shutil.rmtree(temporary, ignore_errors=True)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise
    return manifest


def _prepare(source: _Source, config: DataConfig, cache_root: str, checker: records.FileChecker):
    """Finds or builds the cache entry of a source.

    Returns:
      (manifest, entry directory), or None after recording why the source is skipped.
    """
    capture = None
    try:
        fps, reported = 0.0, 0
        if source.kind == "video":
            capture = cv2.VideoCapture(source.path)
            if not capture.isOpened():
                checker.skip(
                    source.path,
                    "OpenCV cannot open it as a video (an unknown format, or a corrupt or "
                    "truncated file)",
                )
                return None
            fps = float(capture.get(cv2.CAP_PROP_FPS))
            reported = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        step = _frame_step(source, config, fps)
        entry = entry_dir(cache_root, source.path, step)
        signature = _signature(source)
        manifest = _read_manifest(entry)
        if (
            manifest
            and manifest.get("version") == _CACHE_VERSION
            and manifest.get("signature") == signature
        ):
            logging.info("video: %s: reusing the frames cached in %s", source.path, entry)
            return manifest, entry
        in_place = source.kind == "frames" and all(
            p.lower().endswith(".png") for p in source.frames
        )
        logging.info(
            "video: %s: %s into %s",
            source.path,
            "reading the frames for the static-pair test" if in_place else "decoding the frames",
            entry,
        )

        def build(directory):
            unreadable, decoded = [], len(source.frames)
            if source.kind == "video":
                frames, thumbs, decoded = _decode_video(capture, step, directory)
            else:
                frames, thumbs, unreadable = _read_folder(source, step, directory, in_place)
            np.savez(
                os.path.join(directory, _THUMBS),
                numbers=np.array([n for n, _ in frames], np.int64),
                thumbs=np.stack(thumbs) if thumbs else np.zeros((0,) + THUMB_HW, np.uint8),
            )
            return {
                "version": _CACHE_VERSION,
                "source": source.path,
                "kind": source.kind,
                "signature": signature,
                "step": step,
                "fps": fps,
                "frame_count_reported": reported,
                "frames_decoded": decoded,
                "in_place": in_place,
                "frames": frames,
                "unreadable": unreadable,
            }

        return _build_entry(entry, build), entry
    finally:
        if capture is not None:
            capture.release()


# ---------------------------------------------------------------------------------------------- the reader


def scan_video(root: str, config: DataConfig, name: str = "video") -> records.ScanResult:
    """Lists the pairs of consecutive used frames of every video and frame folder of `root`.

    Args:
      root: a video file, a folder of frames, or a folder of several of either.
      config: uses `intrinsics`, `fov_deg`, `frame_stride`, `target_fps`, `skip_static`,
        `static_min_image_diff`, `video_crop_bottom`, `video_cache_dir`, `validate`, `strict`.
      name: registry name recorded in the result.

    Returns:
      ScanResult; its PNG frames live in the cache (or in a PNG frame folder itself), its K in
      pixels of the source frames.

    Raises:
      ValueError: no intrinsics configured, a bad intrinsics file or one whose principal point lies
        outside the frames, or `target_fps` where the frame rate is unknown.
      FileNotFoundError: `root` or the intrinsics file is missing, or `root` holds no video and no
        frame.
    """
    K_of = _intrinsics_source(config)
    if not os.path.exists(root):
        raise FileNotFoundError(f"{root} not found; expected {_LAYOUT}")
    result = records.ScanResult(name=name, root=root, crop_bottom=config.video_crop_bottom)
    checker = records.FileChecker(result, config.validate, config.strict)
    cache_root = cache_dir(config)
    static_reason = f"static pairs (mean |I_t - I_t+1| < {config.static_min_image_diff:g}, grey in [0, 1] at 64x36)"
    for source in _find_sources(root, cache_root, result, checker):
        result.num_sequences += 1
        prepared = _prepare(source, config, cache_root, checker)
        if prepared is None:
            continue
        manifest, entry = prepared
        for path, reason in manifest["unreadable"]:
            checker.skip(path, reason)
        if source.kind == "video":
            decoded, reported = manifest["frames_decoded"], manifest["frame_count_reported"]
            if decoded < 2:
                checker.skip(
                    source.path,
                    f"{decoded} decodable frame(s) (the container reports {reported}); a pair "
                    "needs at least 2",
                )
                continue
            if decoded < reported:
                result.warn(
                    f"{source.path}: the container reports {reported} frames (CAP_PROP_FRAME_COUNT) but "
                    f"{decoded} decode: the file is truncated or corrupt; the {decoded} decoded frames "
                    "are used"
                )
        folder = source.path if manifest["in_place"] else entry
        frames = [
            (number, os.path.join(folder, file_name)) for number, file_name in manifest["frames"]
        ]
        with np.load(os.path.join(entry, _THUMBS)) as data:
            thumbs = dict(zip(data["numbers"].tolist(), data["thumbs"]))
        sequence = os.path.basename(source.path)
        Ks: Dict[Tuple[int, int], np.ndarray] = {}
        for i, j, hw in records.frame_pairs(frames, 1, checker, source.path):
            (n_t, path_t), (n_t1, path_t1) = frames[i], frames[j]
            if (
                config.skip_static
                and mean_abs_diff(thumbs[n_t], thumbs[n_t1]) < config.static_min_image_diff
            ):
                result.exclude(static_reason)
                continue
            if hw not in Ks:
                Ks[hw] = K_of(hw, source.path)
            result.records.append(
                records.PairRecord(
                    image_t=path_t,
                    image_t1=path_t1,
                    K=tuple(Ks[hw].ravel()),
                    image_hw=hw,
                    sequence=sequence,
                )
            )
    return result
