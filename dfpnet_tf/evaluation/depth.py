"""Monocular depth metrics by the Godard et al. (monodepth2) protocol, paper section 5.1, Tables 1
and 2.

Owns the protocol of docs/CONVENTIONS.md, 'Evaluation protocols': validity
`min_depth < gt < max_depth`, the Garg crop on the ground-truth size, bilinear resize of the
prediction to the ground-truth size, per-image median scaling, the clamp to
`[min_depth, max_depth]`, the seven metrics per image and their mean over images. Where an object
map exists (the synthetic drives' cars), also the AbsRel on object pixels (`abs_rel_fg`), averaged
over the images that have such pixels. Pure numpy (cv2 for the resize); ground-truth readers live in
`ground_truth.py`.

Instead of the median ratio, which reads the ground truth, the prediction may be scaled to metres by
the camera's known height above the ground (`DepthEvaluator(camera_height_m=...)`,
`metric_scale.py`): the factor comes from the prediction and its intrinsics alone. An image whose
ground-plane fit fails is left out of the means and listed with its error
(`DepthEvaluator.fit_failures`), never scaled by its ground truth instead.
"""

import logging
from typing import Dict, Iterable, Optional, Sequence, Tuple

import cv2
import numpy as np

from dfpnet_tf.evaluation import common, metric_scale

DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
# Only where an object map exists (the synthetic drives' cars); absent (never 0) without one.
DEPTH_OBJECT_KEYS = ("abs_rel_fg",)
MIN_DEPTH = 1e-3
MAX_DEPTH = 80.0
CROPS = ("garg", "none")


def crop_mask(height: int, width: int, crop: str = "garg") -> np.ndarray:
    """The evaluation crop as a boolean mask of the ground-truth size.

    The Garg crop keeps rows `int(0.40810811 H) .. int(0.99189189 H)` and columns
    `int(0.03594771 W) .. int(0.96405229 W)` (end exclusive, truncated as monodepth2's
    `astype(np.int32)`).

    Args:
        height: ground-truth height H.
        width: ground-truth width W.
        crop: "garg" or "none".

    Returns:
        [H, W] bool mask, True inside the crop.
    """
    if crop not in CROPS:
        raise ValueError(f"unknown crop {crop!r}; expected one of {CROPS}")
    mask = np.zeros((height, width), dtype=bool)
    if crop == "none":
        mask[:] = True
        return mask
    top, bottom, left, right = np.array(
        [0.40810811 * height, 0.99189189 * height, 0.03594771 * width, 0.96405229 * width]
    ).astype(np.int32)
    mask[top:bottom, left:right] = True
    return mask


def resize_to(array: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resize of a [h, w] map to [height, width] (cv2, half-pixel centres); no-op at equal
    size."""
    if array.shape == (height, width):
        return array.astype(np.float32, copy=False)
    return cv2.resize(array.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)


def depth_metrics(gt: np.ndarray, pred: np.ndarray) -> Dict[str, float]:
    """The seven depth metrics over matching valid pixels of one image.

    Args:
        gt: [P] positive ground-truth depths.
        pred: [P] positive predicted depths (already scaled and clamped).

    Returns:
        dict with `abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3` (deltas as fractions in [0, 1]).
    """
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.shape != pred.shape or gt.ndim != 1 or gt.size == 0:
        raise ValueError(
            f"expected two equal non-empty 1-D arrays, got gt {gt.shape} and pred {pred.shape}"
        )
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }


def prediction_to_depth(
    pred: np.ndarray, height: int, width: int, is_disparity: bool = False, name: str = "prediction"
) -> np.ndarray:
    """Brings one prediction to a depth map of the ground-truth size.

    A disparity is resized first and inverted afterwards, as monodepth2 does (`1 / resize(disp)`),
    so that disparity files give the numbers the published protocol gives.

    Args:
        pred: [h, w] (or [h, w, 1]) depth, or disparity if `is_disparity`; finite and positive.
        height: ground-truth height H.
        width: ground-truth width W.
        is_disparity: whether `pred` is a disparity (any scale: median scaling removes it).
        name: how errors refer to this prediction.

    Returns:
        [H, W] float32 positive depth.
    """
    pred = np.asarray(pred)
    if pred.ndim == 3 and pred.shape[-1] == 1:
        pred = pred[..., 0]
    if pred.ndim != 2:
        raise ValueError(f"{name} has shape {pred.shape}; expected [H, W] or [H, W, 1]")
    common.check_finite(name, pred)
    if np.any(pred <= 0):
        kind = "disparity" if is_disparity else "depth"
        raise ValueError(
            f"{name} has {int(np.sum(pred <= 0))} non-positive {kind} value(s) "
            f"(min {float(pred.min())}); expected a strictly positive {kind}"
        )
    resized = resize_to(pred, height, width)
    return (1.0 / resized).astype(np.float32) if is_disparity else resized


def evaluate_depth_image(
    pred: np.ndarray,
    gt: np.ndarray,
    crop: str = "garg",
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    median_scaling: bool = True,
    is_disparity: bool = False,
    name: str = "image",
    objects: Optional[np.ndarray] = None,
    scale: Optional[float] = None,
) -> Tuple[Optional[Dict[str, float]], float]:
    """The protocol for one image.

    With an object map, `abs_rel_fg` is the AbsRel over the evaluated pixels (valid and inside the
    crop) that lie on an object, with the prediction scaled by the image's own median ratio, so that
    it measures the objects' depth as the whole-image protocol sees it.

    Args:
        pred: [h, w] predicted depth (or disparity with `is_disparity`), any size: resized to the gt
            size.
        gt: [H, W] ground-truth depth in metres, 0 (or anything outside the range) = invalid.
        crop: "garg" (KITTI Eigen protocol) or "none".
        min_depth: validity and clamp lower bound (exclusive for gt).
        max_depth: validity and clamp upper bound (exclusive for gt).
        median_scaling: multiply the prediction by `median(gt) / median(pred)` over valid pixels.
        is_disparity: whether `pred` is a disparity.
        name: how errors refer to this image.
        objects: [H, W] object map of the ground truth's size (0 = background, > 0 = object), or
            None.
        scale: a factor fixed without the ground truth (the camera-height fit), applied instead of
            the median ratio; needs `median_scaling=False`.

    Returns:
        (metrics dict, or None when no pixel is valid; the factor applied: the median ratio,
        `scale`, or 1.0). The dict has `abs_rel_fg` only when `objects` is given and covers at least
        one evaluated pixel.
    """
    if scale is not None and (median_scaling or not (np.isfinite(scale) and scale > 0)):
        raise ValueError(
            f"{name}: a fixed scale ({scale}) needs median_scaling=False and a positive finite factor"
        )
    gt = np.asarray(gt, dtype=np.float32)
    if gt.ndim == 3 and gt.shape[-1] == 1:
        gt = gt[..., 0]
    if gt.ndim != 2:
        raise ValueError(f"{name}: ground truth has shape {gt.shape}; expected [H, W]")
    height, width = gt.shape
    depth = prediction_to_depth(pred, height, width, is_disparity, name=f"{name}: prediction")
    # NaN in gt compares False and so is invalid by construction.
    mask = (gt > min_depth) & (gt < max_depth) & crop_mask(height, width, crop)
    if not mask.any():
        return None, 1.0
    gt_valid = gt[mask].astype(np.float64)
    pred_valid = depth[mask].astype(np.float64)
    if median_scaling:
        ratio = float(np.median(gt_valid) / np.median(pred_valid))
    else:
        ratio = 1.0 if scale is None else float(scale)
    pred_valid = np.clip(pred_valid * ratio, min_depth, max_depth)
    metrics = depth_metrics(gt_valid, pred_valid)
    if objects is not None:
        foreground = common.object_mask(objects, (height, width), f"{name}: object map")[mask]
        if foreground.any():
            metrics["abs_rel_fg"] = float(
                np.mean(
                    np.abs(gt_valid[foreground] - pred_valid[foreground]) / gt_valid[foreground]
                )
            )
    return metrics, ratio


class DepthEvaluator:
    """Streams (prediction, ground truth) pairs and averages the per-image metrics.

    Args:
        crop, min_depth, max_depth, median_scaling, is_disparity: as in `evaluate_depth_image`.
        skip_empty: leave out (and report) images with no valid pixel instead of raising.
        camera_height_m: scale each prediction to metres by this camera height above the ground
            (`metric_scale.camera_height_scale` on the prediction at its own resolution) instead of
            by the ground truth; needs `median_scaling=False` and the intrinsics of every image in
            `add`.
        ground_plane: the ground-plane fit's settings, with `camera_height_m`.

    Attributes:
        ratios: the factor applied to each evaluated image (median ratio, fitted scale or 1.0).
        fits: with `camera_height_m`, (image name, `GroundPlaneFit`) of each image whose fit
            succeeded.
        fit_failures: with `camera_height_m`, (image name, error message) of each image left out for
            it.
    """

    def __init__(
        self,
        crop: str = "garg",
        min_depth: float = MIN_DEPTH,
        max_depth: float = MAX_DEPTH,
        median_scaling: bool = True,
        is_disparity: bool = False,
        skip_empty: bool = False,
        camera_height_m: Optional[float] = None,
        ground_plane: metric_scale.GroundPlaneConfig = metric_scale.GroundPlaneConfig(),
    ):
        if crop not in CROPS:
            raise ValueError(f"unknown crop {crop!r}; expected one of {CROPS}")
        if not 0 <= min_depth < max_depth:
            raise ValueError(
                f"depth range ({min_depth}, {max_depth}) is empty; expected 0 <= min < max"
            )
        if camera_height_m is not None:
            if median_scaling:
                raise ValueError(
                    "camera_height_m scales by the camera height: it needs median_scaling=False, "
                    "not both scalings"
                )
            if not (np.isfinite(camera_height_m) and camera_height_m > 0):
                raise ValueError(
                    f"camera_height_m is {camera_height_m}; expected a positive height in metres"
                )
        self._kwargs = dict(
            crop=crop,
            min_depth=min_depth,
            max_depth=max_depth,
            median_scaling=median_scaling,
            is_disparity=is_disparity,
        )
        self._camera_height_m = camera_height_m
        self._ground_plane = ground_plane
        self._mean = common.MeanOverImages(
            DEPTH_KEYS, skip_empty=skip_empty, optional_keys=DEPTH_OBJECT_KEYS
        )
        self.ratios = []
        self.fits = []
        self.fit_failures = []

    def add(
        self,
        pred: np.ndarray,
        gt: np.ndarray,
        name: str = "image",
        objects: Optional[np.ndarray] = None,
        intrinsics: Optional[np.ndarray] = None,
    ) -> None:
        """Evaluates one image (see `evaluate_depth_image`) and records its metrics.

        Args:
            pred, gt, name, objects: as in `evaluate_depth_image`.
            intrinsics: [3, 3] K in pixels of `pred` (its own resolution); needed with
                `camera_height_m`.
        """
        scale = None
        if self._camera_height_m is not None:
            if intrinsics is None:
                raise ValueError(
                    f"{name}: scaling by the camera height needs the intrinsics of the prediction"
                )
            # The fit runs on the prediction as it is, before the resize to the ground truth's size.
            pred_hw = np.shape(pred)[:2]
            as_depth = prediction_to_depth(
                pred,
                *pred_hw,
                is_disparity=self._kwargs["is_disparity"],
                name=f"{name}: prediction",
            )
            try:
                fit = metric_scale.camera_height_scale(
                    as_depth, intrinsics, self._camera_height_m, self._ground_plane, name=name
                )
            except metric_scale.GroundPlaneError as error:
                logging.warning("%s; left out of the means", error)
                self.fit_failures.append((name, str(error)))
                return
            self.fits.append((name, fit))
            scale = fit.scale
        metrics, ratio = evaluate_depth_image(
            pred, gt, name=name, objects=objects, scale=scale, **self._kwargs
        )
        if metrics is not None:
            self.ratios.append(ratio)
        self._mean.add(metrics, name)

    def summary(self) -> common.Summary:
        """Means over the images added so far.

        Raises:
            GroundPlaneError: with `camera_height_m`, the fit failed on every image.
            NoValidPixelsError: no image could be evaluated.
        """
        if self._camera_height_m is not None and self.fit_failures and not self.fits:
            first = self.fit_failures[0][1]
            raise metric_scale.GroundPlaneError(
                f"the ground-plane fit failed on all {len(self.fit_failures)} image(s); first, {first}"
            )
        return self._mean.summary()

    def scale_report(self) -> Dict[str, object]:
        """With `camera_height_m`: the per-image factors, their spread and the failed fits, for the
        JSON."""
        report: Dict[str, object] = {
            "camera_height_m": self._camera_height_m,
            "scale_fit_failures": len(self.fit_failures),
        }
        if self.fits:
            report.update(metric_scale.scale_spread([fit.scale for _, fit in self.fits]))
        report["scale_per_image"] = [
            {
                "image": name,
                "scale": fit.scale,
                "inlier_share": fit.inlier_share,
                "tilt_deg": fit.tilt_deg,
            }
            for name, fit in self.fits
        ]
        report["scale_fit_failed"] = [
            {"image": name, "error": error} for name, error in self.fit_failures
        ]
        return report


def evaluate_depth(
    preds: Sequence[np.ndarray],
    gts: Sequence[np.ndarray],
    names: Optional[Iterable[str]] = None,
    objects: Optional[Sequence[np.ndarray]] = None,
    **kwargs,
) -> common.Summary:
    """Evaluates equal-length sequences of predictions and ground truths.

    Args:
        preds: N predictions, each [h, w] (an [N, h, w] array works too).
        gts: N ground-truth depth maps, each [H, W].
        names: optional N image names for messages; default `image <i>`.
        objects: optional N object maps [H, W] (0 = background), for `abs_rel_fg`.
        **kwargs: `DepthEvaluator` arguments.

    Returns:
        `Summary` with the means of `DEPTH_KEYS` (and `abs_rel_fg` over the images with object
        pixels).
    """
    common.check_same_count("predictions", len(preds), "ground truth", len(gts))
    names = list(names) if names is not None else [f"image {i}" for i in range(len(gts))]
    objects = list(objects) if objects is not None else [None] * len(gts)
    common.check_same_count("object maps", len(objects), "ground truth", len(gts))
    evaluator = DepthEvaluator(**kwargs)
    for pred, gt, name, object_map in zip(preds, gts, names, objects):
        evaluator.add(pred, gt, name=name, objects=object_map)
    return evaluator.summary()
