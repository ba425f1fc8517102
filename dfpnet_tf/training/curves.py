"""Learning curves: the held-out evaluation during training, `RUN/eval_curve.jsonl` and
`RUN/learning_curves.png`.

Every `TrainConfig.eval_every` steps the training model is scored in-process on a held-out set in
the synthetic layout (`dfpnet-synth`) with the project's own evaluation:
`evaluation.predict.KerasPredictor` for the predictions, `evaluation.depth.DepthEvaluator` (AbsRel
by the protocol of `dfpnet-eval`), `evaluation.flow.FlowEvaluator` (EPE) and `evaluation.pose` (ATE
of the chained poses over 5-frame snippets). The cost is bounded: `HeldOutSet` keeps the first
`max_pairs` pairs of the set and reads their frames and ground truth once. The trivial baselines (a
constant depth map, zero flow, zero motion) are scored once, by the same evaluators on the same
pairs.

`eval_curve.jsonl` starts with a header record
`{"baselines": {...}, "eval_data_dir": ..., "pairs": {...}}`, then holds one record per evaluation
`{"step", "abs_rel", "epe", "ate_mean", "seconds"}`. After every evaluation `learning_curves.png` is
redrawn with OpenCV: one panel per metric against the step, with the baseline as a dashed horizontal
line.
"""

import json
import math
import os
import time
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np
import tensorflow as tf

from dfpnet_tf import formats
from dfpnet_tf.evaluation import datasets, ground_truth, predict
from dfpnet_tf.evaluation import depth as depth_lib
from dfpnet_tf.evaluation import flow as flow_lib
from dfpnet_tf.evaluation import pose as pose_lib
from dfpnet_tf.training import reporting

EVAL_CURVE_FILE = "eval_curve.jsonl"
CURVES_FILE = "learning_curves.png"
# The headline metric of each task, its panel title, and the trivial prediction it has to beat.
METRICS = ("abs_rel", "epe", "ate_mean")
TITLES = {"abs_rel": "depth AbsRel", "epe": "flow EPE (px)", "ate_mean": "pose ATE"}
BASELINE_NAMES = {"abs_rel": "constant depth", "epe": "zero flow", "ate_mean": "zero motion"}
PANEL_HEIGHT, PANEL_WIDTH = 300, 400
# The plot area inside a panel leaves room for the y labels (left), the title (top) and the x labels
# (bottom).
_LEFT, _RIGHT, _TOP, _BOTTOM = 66, 14, 30, 42
_FONT, _FONT_SCALE = cv2.FONT_HERSHEY_SIMPLEX, 0.4
_BLACK, _GRID, _CURVE, _BASELINE = (0, 0, 0), (225, 225, 225), (190, 90, 0), (40, 40, 210)


class HeldOutSet:
    """The first `max_pairs` pairs of a synthetic-layout set with their ground truth, read once.

    Depth and flow take the first `max_pairs` items that `evaluation.datasets` lists; pose takes the
    first `max(max_pairs + 1, 5)` frames of the first drive (at least one 5-frame snippet).

    Args:
      data_dir: root of the set (`<date>/<date>_drive_<id>_sync/` with depth PNGs, flow_occ/ and
        poses.txt).
      max_pairs: pairs per task.

    Raises:
      FileNotFoundError: `data_dir`, or a part of its layout, is missing.
    """

    def __init__(self, data_dir: str, max_pairs: int):
        if not os.path.isdir(data_dir):
            raise FileNotFoundError(
                f"eval_data_dir {data_dir!r} does not exist; expected a synthetic-layout set (dfpnet-synth --out=DIR)"
            )
        self.data_dir = data_dir
        depth_items = datasets.depth_items("synthetic", data_dir)
        self.depth = [
            (
                datasets.read_rgb(item.image_t),
                datasets.read_rgb(item.image_t1),
                item.load_gt(),
                item.name,
            )
            for item in depth_items[:max_pairs]
        ]
        self.flow = [
            (
                datasets.read_rgb(item.image_t),
                datasets.read_rgb(item.image_t1),
                *ground_truth.read_flow(item.gt),
                item.name,
            )
            for item in datasets.flow_items("synthetic", data_dir)[:max_pairs]
        ]
        # The first depth item is <drive>/image_02/data/<frame>.png; the drive id is the name's last
        # field.
        drive = os.path.basename(
            os.path.dirname(os.path.dirname(os.path.dirname(depth_items[0].image_t)))
        )
        sequence = datasets.pose_sequence(
            "synthetic", data_dir, drive[: -len("_sync")].rsplit("_", 1)[-1]
        )
        frames = min(max(max_pairs + 1, pose_lib.SNIPPET), len(sequence.images))
        self.pose_frames = [datasets.read_rgb(path) for path in sequence.images[:frames]]
        self.pose_gt = formats.read_poses_file(sequence.poses)[:frames]

    def describe(self) -> Dict[str, object]:
        """What the evaluation covers (the header record of `eval_curve.jsonl`)."""
        return {
            "eval_data_dir": self.data_dir,
            "pairs": {
                "depth": len(self.depth),
                "flow": len(self.flow),
                "pose_frames": len(self.pose_frames),
            },
        }

    def predictions(
        self, predictor: predict.Predictor
    ) -> Tuple[List[np.ndarray], List[np.ndarray], np.ndarray]:
        """A model's predictions on the set: (depths, flows, [pose_frames - 1, 4, 4] relative
        poses)."""
        depths = [predictor.depth(image_t, image_t1) for image_t, image_t1, _, _ in self.depth]
        flows = [predictor.flow(image_t, image_t1) for image_t, image_t1, _, _, _ in self.flow]
        poses = [predictor.pose(a, b) for a, b in zip(self.pose_frames[:-1], self.pose_frames[1:])]
        return depths, flows, np.stack(poses)

    def score(
        self, depths: Sequence[np.ndarray], flows: Sequence[np.ndarray], relative: np.ndarray
    ) -> Dict[str, float]:
        """AbsRel, EPE and ATE of predictions in the order of `predictions`.

        Args:
          depths: one [h, w] depth per depth pair.
          flows: one [H, W, 2] flow per flow pair, at the frames' size.
          relative: [pose_frames - 1, 4, 4] `T_{t->t+1}` of consecutive frames.

        Returns:
          {"abs_rel", "epe", "ate_mean"}.
        """
        depth_eval = depth_lib.DepthEvaluator()
        for prediction, (_, _, gt, name) in zip(depths, self.depth):
            depth_eval.add(prediction, gt, name=name)
        flow_eval = flow_lib.FlowEvaluator()
        for prediction, (_, _, gt, valid, name) in zip(flows, self.flow):
            flow_eval.add(prediction, gt, valid, name=name)
        trajectory = pose_lib.chain_relative_poses(relative)
        return {
            "abs_rel": depth_eval.summary().metrics["abs_rel"],
            "epe": flow_eval.summary().metrics["epe"],
            "ate_mean": pose_lib.evaluate_pose(self.pose_gt, trajectory).metrics["ate_mean"],
        }

    def baselines(self) -> Dict[str, float]:
        """The trivial predictions scored like a model: constant depth, zero flow, zero motion
        (`METRICS` keys)."""
        return self.score(
            [np.ones_like(gt) for _, _, gt, _ in self.depth],
            [np.zeros_like(gt) for _, _, gt, _, _ in self.flow],
            np.tile(np.eye(4), (len(self.pose_frames) - 1, 1, 1)),
        )


class LearningCurves:
    """Scores a training model on a `HeldOutSet`, appends to `RUN/eval_curve.jsonl`, redraws the
    PNG.

    Args:
      run_dir: the run directory.
      held_out: the held-out set.
      model: the DFPNet Keras model being trained (read at every evaluation, never copied).
      input_hw: (height, width) of the training frames, which the evaluation frames are resized to.
      resume_step: the step the run resumes from; evaluations logged beyond it are dropped.
    """

    def __init__(
        self,
        run_dir: str,
        held_out: HeldOutSet,
        model: tf.keras.Model,
        input_hw: Tuple[int, int],
        resume_step: int = 0,
    ):
        self._held_out = held_out
        self._predictor = predict.KerasPredictor(model, input_hw)
        self._log = reporting.MetricsLog(run_dir, resume_step, filename=EVAL_CURVE_FILE)
        self._records = (
            reporting.read_metrics(run_dir, EVAL_CURVE_FILE)
            if os.path.exists(self._log.path)
            else []
        )
        header = json.loads(json.dumps(dict(held_out.describe(), baselines=held_out.baselines())))
        if header not in self._records:
            self._log.write(header)
            self._records.append(header)
        self.baselines: Dict[str, float] = header["baselines"]
        self.png_path = os.path.join(run_dir, CURVES_FILE)

    def evaluate(self, step: int) -> Dict[str, float]:
        """Scores the model now, records it as `step`, redraws the curves; returns the record."""
        start = time.monotonic()
        record = dict(
            step=step, **self._held_out.score(*self._held_out.predictions(self._predictor))
        )
        record["seconds"] = time.monotonic() - start
        self._log.write(record)
        self._records.append(record)
        draw_learning_curves(
            [r for r in self._records if "step" in r], self.baselines, self.png_path
        )
        return record


def axis_ticks(low: float, high: float, integer: bool = False, count: int = 5) -> List[float]:
    """Round tick values (1, 2 or 5 times a power of ten apart) from at or below `low` to at or
    above `high`.

    Args:
      low, high: the data range (equal values get a range around them).
      integer: ticks at whole numbers only (steps).
      count: about how many intervals.

    Returns:
      ascending ticks; the first and the last are the ends of the axis.
    """
    if not high > low:
        pad = 1.0 if integer else (abs(low) * 0.1 or 1.0)
        low, high = (low, low + pad) if integer else (low - pad, high + pad)
    raw = (high - low) / count
    magnitude = 10.0 ** math.floor(math.log10(raw))
    spacing = next(m * magnitude for m in (1, 2, 5, 10) if m * magnitude >= raw * (1 - 1e-9))
    if integer:
        spacing = max(spacing, 1.0)
    first = math.floor(low / spacing + 1e-9) * spacing
    intervals = int(math.ceil((high - first) / spacing - 1e-9))
    return [first + i * spacing for i in range(max(intervals, 1) + 1)]


def _tick_label(value: float, spacing: float) -> str:
    decimals = max(0, -math.floor(math.log10(spacing) + 1e-9))
    return f"{value:.{decimals}f}"


def _text(image, text, x, y, color=_BLACK, align="left"):
    """Draws `text` with its baseline at y; `align` right or centre puts its end or middle at x."""
    width = cv2.getTextSize(text, _FONT, _FONT_SCALE, 1)[0][0]
    x = x - width if align == "right" else x - width // 2 if align == "center" else x
    cv2.putText(image, text, (int(x), int(y)), _FONT, _FONT_SCALE, color, 1, cv2.LINE_AA)


def draw_panel(
    title: str, points: Sequence[Tuple[float, float]], baseline: Optional[float], baseline_name: str
) -> np.ndarray:
    """One metric against the step, with its baseline as a dashed line.

    Args:
      title: panel title.
      points: (step, value) pairs; non-finite values are left out.
      baseline: the baseline's value, or None.
      baseline_name: its label.

    Returns:
      [PANEL_HEIGHT, PANEL_WIDTH, 3] uint8 BGR picture.
    """
    image = np.full((PANEL_HEIGHT, PANEL_WIDTH, 3), 255, np.uint8)
    points = [(float(s), float(v)) for s, v in points if math.isfinite(v)]
    has_baseline = baseline is not None and math.isfinite(baseline)
    values = [v for _, v in points] + ([baseline] if has_baseline else [])
    steps = [s for s, _ in points] or [0.0]
    x_ticks = axis_ticks(min(steps), max(steps), integer=True)
    y_ticks = axis_ticks(min(values), max(values)) if values else axis_ticks(0.0, 1.0)
    left, right, top, bottom = _LEFT, PANEL_WIDTH - _RIGHT, _TOP, PANEL_HEIGHT - _BOTTOM

    def pixel(step, value):
        x = left + (step - x_ticks[0]) / (x_ticks[-1] - x_ticks[0]) * (right - left)
        y = bottom - (value - y_ticks[0]) / (y_ticks[-1] - y_ticks[0]) * (bottom - top)
        return int(round(x)), int(round(y))

    for tick in y_ticks:
        _, y = pixel(x_ticks[0], tick)
        cv2.line(image, (left, y), (right, y), _GRID, 1)
        _text(image, _tick_label(tick, y_ticks[1] - y_ticks[0]), left - 5, y + 4, align="right")
    for tick in x_ticks:
        x, _ = pixel(tick, y_ticks[0])
        cv2.line(image, (x, bottom), (x, bottom + 4), _BLACK, 1)
        _text(image, _tick_label(tick, x_ticks[1] - x_ticks[0]), x, bottom + 17, align="center")
    cv2.rectangle(image, (left, top), (right, bottom), _BLACK, 1)
    _text(image, "step", (left + right) // 2, PANEL_HEIGHT - 8, align="center")
    last = f" (last {points[-1][1]:.4g})" if points else " (no evaluation yet)"
    _text(image, title + last, (left + right) // 2, top - 10, align="center")

    if has_baseline:
        _, y = pixel(x_ticks[0], baseline)
        for x in range(left, right, 12):
            cv2.line(image, (x, y), (min(x + 7, right), y), _BASELINE, 1, cv2.LINE_AA)
        label_y = y - 5 if y - 5 > top + 12 else y + 15
        _text(
            image, f"{baseline_name} {baseline:.4g}", right - 4, label_y, _BASELINE, align="right"
        )
    corners = [pixel(s, v) for s, v in points]
    if len(corners) > 1:
        cv2.polylines(image, [np.array(corners, np.int32)], False, _CURVE, 2, cv2.LINE_AA)
    for corner in corners:
        cv2.circle(image, corner, 3, _CURVE, -1, cv2.LINE_AA)
    return image


def draw_learning_curves(
    records: Sequence[Mapping[str, float]], baselines: Mapping[str, float], path: str
) -> np.ndarray:
    """Writes `path`, a PNG of one panel per metric of `METRICS` side by side.

    Args:
      records: evaluation records with `step` and the `METRICS` keys.
      baselines: the baseline value of each metric (missing ones are not drawn).
      path: the PNG to (over)write; replaced atomically, so a reader never sees half a picture.

    Returns:
      the [PANEL_HEIGHT, len(METRICS) * PANEL_WIDTH, 3] uint8 BGR picture.
    """
    panels = [
        draw_panel(
            TITLES[m],
            [(r["step"], r[m]) for r in records if m in r],
            baselines.get(m),
            BASELINE_NAMES[m],
        )
        for m in METRICS
    ]
    image = np.concatenate(panels, axis=1)
    tmp = path + ".tmp.png"  # the extension tells OpenCV the format
    if not cv2.imwrite(tmp, image):
        raise OSError(f"OpenCV could not write {tmp!r}")
    os.replace(tmp, path)
    return image
