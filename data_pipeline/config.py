"""`DataConfig`: every knob of the input pipeline, and the parsing of its mix and stage specs.

One typed dataclass (STYLE.md example 5). The training CLI maps absl flags onto its fields; the
resolved config is written to the run directory through `to_dict()`. Multi-dataset setups are
spelled as short strings so that they fit a flagfile line:

- `dataset="cityscapes"`: one dataset;
- `dataset="cityscapes:0.6,kitti_raw:0.4"`: a weighted mix (weights are normalised);
- `stages="cityscapes@25;kitti_raw@25"`: train on each spec in turn for that many epochs (the
  paper's Cityscapes-then-KITTI schedule, section 4.2); each stage may itself be a mix; the last
  stage repeats;
- `data_dirs="cityscapes=/data/cs,kitti_raw=/data/kitti"`: where each named dataset lives (a single
  dataset may use `data_dir` instead).
"""

import dataclasses
from typing import Dict, List, Tuple

from dfpnet_tf.configs import JsonConfig, check_finite_numbers

_VALIDATE_MODES = ("header", "decode")


@dataclasses.dataclass(frozen=True)
class DataConfig(JsonConfig):
    """Configuration of the tf.data pipeline (readers, preprocessing, augmentation, mixing).

    Attributes:
      dataset: registry name, or a weighted mix `"name:weight,name:weight"`. Ignored when `stages`
        is set.
      data_dir: root directory of the dataset when only one dataset is named.
      data_dirs: `"name=dir,name=dir"`, root of each named dataset (overrides `data_dir`).
      stages: `"spec@epochs;spec@epochs"`, each spec a name or a mix; empty for a single stage.
      height: training image height (multiple of 32, the network's stride).
      width: training image width (multiple of 32).
      augment: master switch for photometric augmentation, flips and rotations.
      photometric_prob: probability that a pair gets photometric jitter.
      brightness: brightness factor drawn from `[1 - b, 1 + b]` (multiplicative, as monodepth2).
      contrast: contrast factor drawn from `[1 - c, 1 + c]`.
      saturation: saturation factor drawn from `[1 - s, 1 + s]`.
      hue: hue delta drawn from `[-h, h]` (fraction of the hue circle).
      flip_prob: probability of a horizontal flip of a pair.
      rotate_prob: probability that a batch is rotated; the quarter turn is then uniform in
        90/180/270.
        The default 0.75 makes 0/90/180/270 equally likely.
      shuffle: shuffle the pairs of each epoch (a stateless permutation of (seed, epoch)).
      cache: keep the decoded, resized pairs in memory (or in `cache_path`) after the first epoch.
      cache_path: file prefix for an on-disk cache; empty keeps the cache in memory.
      strict: raise on the first corrupt image instead of skipping it.
      validate: `"header"` checks each PNG's signature, IHDR and trailing IEND chunk (fast, catches
        truncation); `"decode"` also decodes every image with OpenCV during the scan (slow,
        thorough).
      decode_check_files: with `validate="header"`, files of each dataset (frames and ground truth,
        evenly spread over the scan) that are decoded up front, which finds pixel data corrupt
        behind sound headers before training; 0 turns the check off. Not used with `strict` or
        `validate="decode"`.
      max_bad_fraction: largest fraction of a dataset's files that may fail to decode (in the
        up-front sample, or later while training) before the pipeline stops with an error naming
        examples; below it, the pairs using such a file are skipped and the file is logged with its
        reason. A dataset none of whose pairs decodes always stops.
      kitti_cameras: comma-separated KITTI raw cameras, `"02"` (left colour) and optionally `"03"`.
      skip_static: drop KITTI raw pairs whose camera moved less than `static_min_motion_m`, and
        video pairs whose frames differ less than `static_min_image_diff`.
      static_min_motion_m: ego-motion threshold between the two frames of a pair, metres.
      test_split_file: KITTI raw: a split file whose drives are excluded from training (Eigen test
        files `"2011_09_26/2011_09_26_drive_0002_sync 0000000069 l"` or scene lists
        `"2011_09_26_drive_0002"`).
      odometry_sequences: KITTI odometry: comma-separated sequence ids to read; empty reads all.
      cityscapes_split: Cityscapes split directory (`train`, `val`, `test`, `train_extra`).
      cityscapes_stride: frame step between the two frames of a Cityscapes pair (2: 17 fps -> ~8.5
        fps, close to KITTI's 10 fps).
      cityscapes_crop_bottom: fraction of rows cut off the bottom (the ego car's bonnet).
      sintel_split: Sintel split directory (`training` or `test`).
      sintel_nominal_focal: Sintel focal length in pixels to use when `camdata_left/` is missing;
        0 requires the camera files.
      intrinsics: video: a text file holding the camera's K in pixels of the source frames, as a 3x3
        matrix or one line `fx fy cx cy`; it takes precedence over `fov_deg`.
      fov_deg: video: horizontal field of view in degrees, used (principal point at the image
        centre) when `intrinsics` is empty; 0 = not given. One of the two is required.
      frame_stride: video: use every N-th frame of each video or frame folder; pairs are consecutive
        used frames.
      target_fps: video: pick the frame step as round(video fps / target_fps) instead of
        `frame_stride` (videos only: a frame folder records no frame rate); 0 = off.
      static_min_image_diff: video: with `skip_static`, a pair is static, and left out, when the
        mean |I_t - I_t+1| of its frames as grey levels in [0, 1], resized to 64x36, is below this.
      video_crop_bottom: video: fraction of rows cut off the bottom (a bonnet or dashboard in view).
      video_cache_dir: video: where decoded frames are cached as PNG; empty =
        `$XDG_CACHE_HOME/dfpnet-tf/video` (`~/.cache/dfpnet-tf/video` without XDG_CACHE_HOME).
    """

    dataset: str = "synthetic"
    data_dir: str = ""
    data_dirs: str = ""
    stages: str = ""
    height: int = 192
    width: int = 608
    augment: bool = True
    photometric_prob: float = 0.5
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.1
    flip_prob: float = 0.5
    rotate_prob: float = 0.75
    shuffle: bool = True
    cache: bool = False
    cache_path: str = ""
    strict: bool = False
    validate: str = "header"
    decode_check_files: int = 64
    max_bad_fraction: float = 0.25
    kitti_cameras: str = "02"
    skip_static: bool = True
    static_min_motion_m: float = 0.1
    test_split_file: str = ""
    odometry_sequences: str = ""
    cityscapes_split: str = "train"
    cityscapes_stride: int = 2
    cityscapes_crop_bottom: float = 0.25
    sintel_split: str = "training"
    sintel_nominal_focal: float = 0.0
    intrinsics: str = ""
    fov_deg: float = 0.0
    frame_stride: int = 1
    target_fps: float = 0.0
    static_min_image_diff: float = 0.01
    video_crop_bottom: float = 0.0
    video_cache_dir: str = ""

    def __post_init__(self):
        # A fixed order, so that a config wrong in several places always reports the same field
        # first.
        self._check_image_size()
        self._check_augmentation()
        self._check_validation()
        self._check_cityscapes()
        self._check_video()
        self._check_kitti_cameras()

        # After the range checks, whose messages name the expected range (nan fails them too).
        check_finite_numbers(self)

    def _check_image_size(self):
        """Height and width: positive multiples of 32, the network's stride."""
        for name in ("height", "width"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0 or value % 32:
                raise ValueError(
                    f"DataConfig.{name}={value!r}: expected a positive multiple of 32 "
                    "(the network downsamples by 2^5)"
                )

    def _check_augmentation(self):
        """Probabilities in [0, 1], jitter amplitudes in [0, 1), the hue delta in [0, 0.5]."""
        for name in ("photometric_prob", "flip_prob", "rotate_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"DataConfig.{name}={value!r}: expected a probability in [0, 1]")
        for name in ("brightness", "contrast", "saturation"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(
                    f"DataConfig.{name}={value!r}: expected a jitter amplitude in [0, 1)"
                )
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"DataConfig.hue={self.hue!r}: expected a hue delta in [0, 0.5]")

    def _check_validation(self):
        """The scan's validation mode, the up-front decode sample and the tolerated share of bad
        files."""
        if self.validate not in _VALIDATE_MODES:
            raise ValueError(
                f"DataConfig.validate={self.validate!r}: expected one of {_VALIDATE_MODES}"
            )
        if (
            isinstance(self.decode_check_files, bool)
            or not isinstance(self.decode_check_files, int)
            or self.decode_check_files < 0
        ):
            raise ValueError(
                f"DataConfig.decode_check_files={self.decode_check_files!r}: expected an integer >= 0 "
                "(files decoded up front per dataset; 0 turns the check off)"
            )
        if not 0.0 <= self.max_bad_fraction <= 1.0:
            raise ValueError(
                f"DataConfig.max_bad_fraction={self.max_bad_fraction!r}: expected a fraction in [0, 1] "
                "of a dataset's files that may fail to decode"
            )

    def _check_cityscapes(self):
        """The Cityscapes frame stride (an integer >= 1) and bottom crop (a fraction in [0, 1))."""
        if (
            isinstance(self.cityscapes_stride, bool)
            or not isinstance(self.cityscapes_stride, int)
            or self.cityscapes_stride < 1
        ):
            raise ValueError(
                f"DataConfig.cityscapes_stride={self.cityscapes_stride!r}: expected an integer >= 1"
            )
        if not 0.0 <= self.cityscapes_crop_bottom < 1.0:
            raise ValueError(
                f"DataConfig.cityscapes_crop_bottom={self.cityscapes_crop_bottom!r}: "
                "expected a fraction in [0, 1)"
            )

    def _check_video(self):
        """The video options: field of view, frame stride or target frame rate (not both), static
        threshold and bottom crop."""
        if not 0.0 <= self.fov_deg < 180.0:
            raise ValueError(
                f"DataConfig.fov_deg={self.fov_deg!r}: expected a horizontal field of view in "
                "degrees in (0, 180), or 0 when `intrinsics` gives K"
            )
        if (
            isinstance(self.frame_stride, bool)
            or not isinstance(self.frame_stride, int)
            or self.frame_stride < 1
        ):
            raise ValueError(
                f"DataConfig.frame_stride={self.frame_stride!r}: expected an integer >= 1 "
                "(use every N-th frame)"
            )
        if not self.target_fps >= 0.0:
            raise ValueError(
                f"DataConfig.target_fps={self.target_fps!r}: expected a frame rate > 0, or 0 to use "
                "frame_stride"
            )
        if self.target_fps > 0.0 and self.frame_stride != 1:
            raise ValueError(
                f"DataConfig.target_fps={self.target_fps!r} and frame_stride={self.frame_stride!r}: "
                "expected one of the two (target_fps picks the frame step itself)"
            )
        if not 0.0 <= self.static_min_image_diff < 1.0:
            raise ValueError(
                f"DataConfig.static_min_image_diff={self.static_min_image_diff!r}: expected a mean "
                "grey-level difference in [0, 1) (images in [0, 1])"
            )
        if not 0.0 <= self.video_crop_bottom < 1.0:
            raise ValueError(
                f"DataConfig.video_crop_bottom={self.video_crop_bottom!r}: expected a fraction in [0, 1)"
            )

    def _check_kitti_cameras(self):
        """KITTI raw cameras: at least one, and only the colour cameras 02 and 03."""
        if not self.camera_list():
            raise ValueError(
                f"DataConfig.kitti_cameras={self.kitti_cameras!r} names no camera: expected '02', "
                "'03' or '02,03' (KITTI raw colour cameras)"
            )
        for camera in self.camera_list():
            if camera not in ("02", "03"):
                raise ValueError(
                    f"DataConfig.kitti_cameras={self.kitti_cameras!r}: expected cameras "
                    "'02' and/or '03' (KITTI raw colour cameras)"
                )

    def camera_list(self) -> List[str]:
        """KITTI raw cameras as a list, e.g. `["02", "03"]`."""
        return [c.strip() for c in self.kitti_cameras.split(",") if c.strip()]


def parse_mix(spec: str) -> List[Tuple[str, float]]:
    """Parses `"name"` or `"name:weight,name:weight"` into `[(name, weight)]` with weights summing
    to 1.

    Raises:
      ValueError: an empty spec, a repeated name, or a weight that is not a positive number.
    """
    entries = [part.strip() for part in spec.split(",") if part.strip()]
    if not entries:
        raise ValueError(
            f"dataset spec {spec!r} names no dataset; expected 'name' or 'name:w,name:w'"
        )
    parsed = []
    for entry in entries:
        name, _, weight_text = entry.partition(":")
        name = name.strip()
        try:
            weight = float(weight_text) if weight_text.strip() else 1.0
        except ValueError:
            raise ValueError(
                f"dataset spec {spec!r}: weight {weight_text!r} of {name!r} is not a number"
            )
        if not weight > 0.0:
            raise ValueError(
                f"dataset spec {spec!r}: weight of {name!r} is {weight}; expected > 0 "
                "(remove the dataset instead of giving it weight 0)"
            )
        parsed.append((name, weight))
    names = [name for name, _ in parsed]
    if len(set(names)) != len(names):
        raise ValueError(f"dataset spec {spec!r} names a dataset twice")
    total = sum(weight for _, weight in parsed)
    return [(name, weight / total) for name, weight in parsed]


def parse_stages(spec: str) -> List[Tuple[List[Tuple[str, float]], int]]:
    """Parses `"spec@epochs;spec@epochs"` into `[(mix, epochs)]`.

    Raises:
      ValueError: a stage without `@epochs` or with a non-positive epoch count.
    """
    stages = []
    for part in [p.strip() for p in spec.split(";") if p.strip()]:
        mix_spec, sep, epochs_text = part.rpartition("@")
        if not sep:
            raise ValueError(f"stage {part!r} of {spec!r}: expected 'dataset_spec@epochs'")
        try:
            epochs = int(epochs_text)
        except ValueError:
            raise ValueError(f"stage {part!r}: epochs {epochs_text!r} is not an integer")
        if epochs < 1:
            raise ValueError(f"stage {part!r}: epochs must be >= 1, got {epochs}")
        stages.append((parse_mix(mix_spec), epochs))
    if not stages:
        raise ValueError(f"stages spec {spec!r} holds no stage; expected 'spec@epochs;spec@epochs'")
    return stages


def parse_data_dirs(spec: str) -> Dict[str, str]:
    """Parses `"name=dir,name=dir"` into a dict.

    Raises:
      ValueError: an entry without `=`.
    """
    dirs = {}
    for part in [p.strip() for p in spec.split(",") if p.strip()]:
        name, sep, path = part.partition("=")
        if not sep or not name.strip() or not path.strip():
            raise ValueError(f"data_dirs entry {part!r}: expected 'name=directory'")
        dirs[name.strip()] = path.strip()
    return dirs
