"""Shared pieces of the evaluation metrics: input checks, the empty-mask policy and the per-image
mean.

Every metric in this package is computed per image (or per pose window) and then averaged over
images, never pooled over pixels (docs/CONVENTIONS.md, 'Evaluation protocols'). An image whose
valid-pixel mask is empty cannot take part in that mean; the policy is explicit
(`NoValidPixelsError` by default, or skip-and-report) so that no number is ever averaged over zero
pixels in silence.
"""

import dataclasses
import logging
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np


class NoValidPixelsError(ValueError):
    """An image has no pixel that passes the ground-truth validity mask (and the crop)."""


@dataclasses.dataclass
class Summary:
    """The result of one evaluation: means over images plus what went into them.

    Attributes:
        metrics: metric name -> mean over the evaluated images (the `--json_out` payload).
        num_images: how many images (or pose windows) the means are taken over.
        skipped: names of images left out because they had no valid ground-truth pixel.
        per_image: one metric dict per evaluated image, in input order.
        optional_counts: for each optional metric (one that only some images can have, such as
            AbsRel on car pixels), how many images its mean in `metrics` is over; a metric no image
            had is absent from `metrics` and counted 0 here.
    """

    metrics: Dict[str, float]
    num_images: int
    skipped: List[str] = dataclasses.field(default_factory=list)
    per_image: List[Dict[str, float]] = dataclasses.field(default_factory=list)
    optional_counts: Dict[str, int] = dataclasses.field(default_factory=dict)


def check_finite(name: str, array: np.ndarray) -> None:
    """Raises `ValueError` if `array` holds a NaN or an infinity, saying how many and where the
    first is."""
    finite = np.isfinite(array)
    if not finite.all():
        bad = np.argwhere(~finite)
        raise ValueError(
            f"{name} has {bad.shape[0]} non-finite value(s) (first at index {tuple(bad[0].tolist())}, "
            f"value {array[tuple(bad[0])]}); expected only finite numbers"
        )


def object_mask(
    objects: np.ndarray, shape: Tuple[int, int], name: str = "object map"
) -> np.ndarray:
    """Object pixels (`objects > 0`) of an object map as bool [H, W]; `ValueError` unless its shape
    is `shape`.

    Object maps are KITTI flow 2015's `obj_map/` and the synthetic drives' car instances: 0 =
    background, k > 0 = object k.
    """
    objects = np.asarray(objects)
    if objects.shape != tuple(shape):
        raise ValueError(
            f"{name} has shape {objects.shape}; expected {tuple(shape)} (the ground truth's H, W)"
        )
    return objects > 0


# How far (as a factor) the aspect ratio of a prediction file may differ from its ground truth's and
# still be resized to it: KITTI's 1216x352 benchmark crops against 1242x375 frames differ by 4 %, a
# model's 320x96 output by 0.6 %; H and W swapped, or a crop of another shape, differ by far more
# and are refused.
ASPECT_TOLERANCE = 1.1


def check_same_aspect(
    name: str, pred_hw: Tuple[int, int], gt_hw: Tuple[int, int], tolerance: float = ASPECT_TOLERANCE
) -> None:
    """Raises ValueError when a prediction's aspect ratio is not the ground truth's (within
    `tolerance`).

    Resizing a prediction of another shape would stretch it silently and score the stretched map.
    """
    (h, w), (gt_h, gt_w) = pred_hw, gt_hw
    ratio = (w / h) / (gt_w / gt_h)
    if max(ratio, 1.0 / ratio) > tolerance:
        raise ValueError(
            f"{name}: the prediction is {h}x{w} (H x W, aspect {w / h:.3f}) but its ground truth is {gt_h}x{gt_w} "
            f"(aspect {gt_w / gt_h:.3f}); expected the same aspect ratio within a factor {tolerance:g}, since "
            "resizing would stretch it (are H and W swapped?)"
        )


def check_same_count(pred_name: str, num_pred: int, gt_name: str, num_gt: int) -> None:
    """Raises `ValueError` naming both sides when predictions and ground truth differ in number."""
    if num_pred != num_gt:
        raise ValueError(
            f"{num_pred} prediction(s) in {pred_name} but {num_gt} ground-truth item(s) in {gt_name}; "
            "expected one prediction per ground-truth item"
        )


class MeanOverImages:
    """Collects per-image metric dicts and turns them into a `Summary`.

    Args:
        keys: the metric names every per-image dict must carry, in report order.
        skip_empty: if False (the default) an image without valid pixels raises
            `NoValidPixelsError`; if True it is left out, logged as a warning and listed in
            `Summary.skipped`.
        optional_keys: metric names a per-image dict may carry or not; each is averaged over the
            images that carry it, after `keys`, and left out of the summary when none does.
    """

    def __init__(
        self, keys: Sequence[str], skip_empty: bool = False, optional_keys: Sequence[str] = ()
    ):
        self._keys = tuple(keys)
        self._optional_keys = tuple(optional_keys)
        self._skip_empty = skip_empty
        self._per_image: List[Dict[str, float]] = []
        self._skipped: List[str] = []

    def add(self, metrics: Optional[Dict[str, float]], name: str) -> None:
        """Records one image; `metrics=None` means the image had no valid pixel.

        Raises:
            NoValidPixelsError: if `metrics` is None and empty images are not to be skipped.
        """
        if metrics is None:
            if not self._skip_empty:
                raise NoValidPixelsError(
                    f"{name}: no valid ground-truth pixel inside the evaluation mask; refusing to average "
                    "over zero pixels (pass skip_empty=True / --skip_empty to leave such images out)"
                )
            logging.warning("%s: no valid ground-truth pixel, left out of the mean", name)
            self._skipped.append(name)
            return
        record = {k: float(metrics[k]) for k in self._keys}
        record.update({k: float(metrics[k]) for k in self._optional_keys if k in metrics})
        self._per_image.append(record)

    def summary(self) -> Summary:
        """Means over the recorded images.

        Raises:
            NoValidPixelsError: if not a single image could be evaluated.
        """
        if not self._per_image:
            raise NoValidPixelsError(
                f"no image could be evaluated ({len(self._skipped)} image(s) had no valid ground-truth pixel"
                f"{': ' + ', '.join(self._skipped[:5]) if self._skipped else ''}); nothing to average"
            )
        metrics = {k: float(np.mean([m[k] for m in self._per_image])) for k in self._keys}
        counts = {}
        for key in self._optional_keys:
            values = [m[key] for m in self._per_image if key in m]
            counts[key] = len(values)
            if values:
                metrics[key] = float(np.mean(values))
        return Summary(
            metrics=metrics,
            num_images=len(self._per_image),
            skipped=list(self._skipped),
            per_image=list(self._per_image),
            optional_counts=counts,
        )
