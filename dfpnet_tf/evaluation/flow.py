"""Optical-flow metrics: end-point error and the KITTI outlier rate, paper section 5.2, Tables 3
and 4.

Owns docs/CONVENTIONS.md, 'Evaluation protocols', for flow: EPE is the mean over valid pixels of
`||f - f_gt||_2`; a pixel is a KITTI outlier (Fl, the paper's "ER") when its EPE is above 3 px AND
above 5% of `|f_gt|`. Both are computed per image and then averaged over images. Fl is reported in
percent, the unit of the paper's Table 3.
Ground truth that Middlebury marks unknown (NaN, or `|value| > 1e9`) is not a valid pixel.

With an object map (KITTI flow 2015 `obj_map/`, the synthetic drives' car instances) the KITTI 2015
table's split is added: Fl-bg over the background (map 0), Fl-fg over the objects (map > 0), and the
EPE on object pixels; Fl-all is `fl`. Each is per image over that image's valid pixels of the
region, averaged over the images that have such pixels. `epe_out` (and `epe_fg_out` on objects) is
the EPE over the valid pixels whose ground-truth flow leaves the image: no photometric loss sees
them, so an unsupervised model can only guess their motion, and they show how much of `epe` that
guess is. Pure numpy; the file readers are `dfpnet_tf.formats`.
"""

from typing import Dict, Iterable, Optional, Sequence

import cv2
import numpy as np

from dfpnet_tf import formats
from dfpnet_tf.evaluation import common

FLOW_KEYS = ("epe", "fl")
# Only where an object map exists; absent (never 0) without one.
FLOW_OBJECT_KEYS = ("fl_bg", "fl_fg", "epe_fg")
# Only where some valid pixel's ground truth leaves the image (`epe_fg_out`: and an object map).
# `out_pct` and `fg_out_pct` are those pixels' percentage of the image's valid pixels, so that in one
# image `out_pct / 100 * epe_out` is their part of its `epe` (the means over images are not products).
FLOW_OUT_KEYS = ("epe_out", "out_pct", "epe_fg_out", "fg_out_pct")
OUTLIER_PIXELS = 3.0
OUTLIER_RELATIVE = 0.05


def flow_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: Optional[np.ndarray] = None,
    objects: Optional[np.ndarray] = None,
) -> Optional[Dict[str, float]]:
    """EPE and Fl of one image over its valid pixels.

    Args:
        pred: [H, W, 2] predicted flow (u, v) in pixels, finite.
        gt: [H, W, 2] ground-truth flow (u, v); NaN or `|value| > 1e9` = unknown (Middlebury).
        valid: [H, W] bool (or 0/1) mask of pixels with ground truth; None = every known pixel
            (Sintel `.flo`).
        objects: [H, W] object map (0 = background, > 0 = object), or None.

    Returns:
        `{"epe": pixels, "fl": percent of valid pixels that are outliers}`, plus with `objects`
        `fl_bg` where the image has valid background pixels and `fl_fg`, `epe_fg` where it has valid
        object pixels; `epe_out` (`epe_fg_out`) and their percentage of the valid pixels `out_pct`
        (`fg_out_pct`) where valid (object) pixels' ground truth lands outside the image; None if
        no pixel is valid.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[-1] != 2:
        raise ValueError(f"ground-truth flow has shape {gt.shape}; expected [H, W, 2]")
    if pred.shape != gt.shape:
        raise ValueError(
            f"predicted flow has shape {pred.shape} but ground truth has shape {gt.shape}; "
            "expected the same [H, W, 2]"
        )
    common.check_finite("predicted flow", pred)
    mask = np.ones(gt.shape[:2], dtype=bool) if valid is None else np.asarray(valid).astype(bool)
    if mask.shape != gt.shape[:2]:
        raise ValueError(
            f"valid mask has shape {mask.shape}; expected {gt.shape[:2]} (the flow's H, W)"
        )
    mask &= formats.known_flow_mask(gt)
    if not mask.any():
        return None
    epe = np.linalg.norm(pred[mask] - gt[mask], axis=-1)
    magnitude = np.linalg.norm(gt[mask], axis=-1)
    outliers = (epe > OUTLIER_PIXELS) & (epe > OUTLIER_RELATIVE * magnitude)
    metrics = {"epe": float(np.mean(epe)), "fl": float(100.0 * np.mean(outliers))}
    leaves = leaves_image(gt)[mask]
    if leaves.any():
        metrics["epe_out"] = float(np.mean(epe[leaves]))
        metrics["out_pct"] = float(100.0 * np.mean(leaves))
    if objects is not None:
        foreground = common.object_mask(objects, gt.shape[:2])[mask]
        if (foreground & leaves).any():
            metrics["epe_fg_out"] = float(np.mean(epe[foreground & leaves]))
            metrics["fg_out_pct"] = float(100.0 * np.mean(foreground & leaves))
        if (~foreground).any():
            metrics["fl_bg"] = float(100.0 * np.mean(outliers[~foreground]))
        if foreground.any():
            metrics["fl_fg"] = float(100.0 * np.mean(outliers[foreground]))
            metrics["epe_fg"] = float(np.mean(epe[foreground]))
    return metrics


def leaves_image(gt: np.ndarray) -> np.ndarray:
    """[H, W] bool: the pixels that `gt` ([H, W, 2] flow in pixels) carries outside the image,
    `x + u` outside [0, W - 1] or `y + v` outside [0, H - 1] (unknown values count as staying)."""
    gt = np.asarray(gt, dtype=np.float64)
    height, width = gt.shape[:2]
    rows, cols = np.mgrid[0:height, 0:width]
    with np.errstate(invalid="ignore"):
        x, y = cols + gt[..., 0], rows + gt[..., 1]
        return (x < 0) | (x > width - 1) | (y < 0) | (y > height - 1)


def resize_flow(flow: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resize of a flow field to [height, width], with u scaled by the width ratio, v by
    the height's.

    Args:
        flow: [h, w, 2] flow in pixels of the h x w image.
        height: target height H.
        width: target width W.

    Returns:
        [H, W, 2] float32 flow in pixels of the H x W image.
    """
    flow = np.asarray(flow, dtype=np.float32)
    if flow.ndim != 3 or flow.shape[-1] != 2:
        raise ValueError(f"flow has shape {flow.shape}; expected [H, W, 2]")
    h, w = flow.shape[:2]
    if (h, w) == (height, width):
        return flow
    resized = cv2.resize(flow, (width, height), interpolation=cv2.INTER_LINEAR)
    return resized * np.array([width / w, height / h], dtype=np.float32)


class FlowEvaluator:
    """Streams (prediction, ground truth, valid) triples and averages the per-image EPE and Fl.

    Args:
        skip_empty: leave out (and report) images with no valid pixel instead of raising.
    """

    def __init__(self, skip_empty: bool = False):
        self._mean = common.MeanOverImages(
            FLOW_KEYS, skip_empty=skip_empty, optional_keys=FLOW_OBJECT_KEYS + FLOW_OUT_KEYS
        )

    def add(
        self,
        pred: np.ndarray,
        gt: np.ndarray,
        valid: Optional[np.ndarray] = None,
        name: str = "image",
        objects: Optional[np.ndarray] = None,
    ) -> None:
        """Evaluates one image (see `flow_metrics`) and records its metrics."""
        try:
            metrics = flow_metrics(pred, gt, valid, objects)
        except ValueError as error:
            raise ValueError(f"{name}: {error}") from error
        self._mean.add(metrics, name)

    def summary(self) -> common.Summary:
        """Means over the images added so far (raises `NoValidPixelsError` if there are none)."""
        return self._mean.summary()


def evaluate_flow(
    preds: Sequence[np.ndarray],
    gts: Sequence[np.ndarray],
    valids: Optional[Sequence[Optional[np.ndarray]]] = None,
    names: Optional[Iterable[str]] = None,
    skip_empty: bool = False,
    objects: Optional[Sequence[np.ndarray]] = None,
) -> common.Summary:
    """Evaluates equal-length sequences of flow predictions and ground truths.

    Args:
        preds: N predicted flows, each [H, W, 2] at the size of its ground truth.
        gts: N ground-truth flows, each [H, W, 2].
        valids: N masks [H, W] (or None entries / None for all-valid ground truth).
        names: optional N names for messages.
        skip_empty: see `FlowEvaluator`.
        objects: optional N object maps [H, W] (0 = background), for `FLOW_OBJECT_KEYS`.

    Returns:
        `Summary` with the means of `epe` and `fl` (percent), of `FLOW_OBJECT_KEYS` with
        `objects`, and of `FLOW_OUT_KEYS` where pixels leave the image.
    """
    common.check_same_count("predictions", len(preds), "ground truth", len(gts))
    valids = list(valids) if valids is not None else [None] * len(gts)
    common.check_same_count("valid masks", len(valids), "ground truth", len(gts))
    objects = list(objects) if objects is not None else [None] * len(gts)
    common.check_same_count("object maps", len(objects), "ground truth", len(gts))
    names = list(names) if names is not None else [f"image {i}" for i in range(len(gts))]
    evaluator = FlowEvaluator(skip_empty=skip_empty)
    for pred, gt, valid, name, object_map in zip(preds, gts, valids, names, objects):
        evaluator.add(pred, gt, valid, name=name, objects=object_map)
    return evaluator.summary()
