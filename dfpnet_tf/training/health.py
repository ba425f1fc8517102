"""Training health: four cheap measures of what the unsupervised objective is converging to, and the
detector that turns a collapsing pose into one warning.

The photometric loss alone does not say whether the network has found the geometry: a pose that
shrinks to zero motion, or that ignores the order of its two frames, still lowers L_vs while depth
loses its parallax (docs/DESIGN.md, "Training health"). The measures, each a pure function returning
one value per example:

- `translation_magnitude`: |t| of the forward pose;
- `order_asymmetry`: |pose(a, b) + pose(b, a)| / |pose(a, b) - pose(b, a)|, 0 when a flipped pair
  gets the negated pose, large when it gets the same pose (order-blind);
- `static_share`: the share of valid pixels where the unwarped source frame is closer to the target
  than the source warped by depth and pose;
- `disparity_spread`: std / mean of the disparity map (0 = flat);
- `flow_inside_share`: the share of pixels whose forward flow lands inside the next frame. L_ir is a
  mean over those pixels only, so a flow that leaves the frame everywhere makes L_ir exactly 0, with
  no gradient to bring it back (docs/DESIGN.md, "Training health").

`health_terms` evaluates all five on the outputs of the two passes; `CollapseDetector` reads the
logged values and says, once per episode, when the pose collapses toward zero motion or is
order-blind, and when the flow has left the frame.
"""

import collections
import dataclasses
from typing import Deque, Dict, Mapping, Optional, Tuple

import tensorflow as tf

from dfpnet_tf import geometry, losses, sampling

# The losses' shape check, so that both name a wrong input the same way.
from dfpnet_tf.losses import _as_rank4  # pylint: disable=protected-access

# Keys of `health_terms`, in the order they are reported.
KEYS = ("trans_mag", "pose_asym", "static_share", "disp_spread", "flow_inside")
# Short names of the progress line.
SHORT_NAMES = {
    "trans_mag": "|t|",
    "pose_asym": "asym",
    "static_share": "static",
    "disp_spread": "spread",
    "flow_inside": "inside",
}
# A pose difference below this (1/2500 of the 2.5e-3 per frame the demo learns) carries no order
# information; it keeps the asymmetry of two zero poses at 0.
ASYMMETRY_EPSILON = 1e-6
# Denominators of the per-example means: an example without valid pixels or with a zero map gives 0.
_MIN_MASS = 1e-6
DESIGN_SECTION = "docs/DESIGN.md 'Training health'"


def _check_pose(pose, name):
    pose = tf.convert_to_tensor(pose, tf.float32)
    if pose.shape.rank is not None and (pose.shape.rank != 2 or pose.shape[-1] not in (None, 6)):
        raise ValueError(f"{name} must have shape [B, 6]; received shape {pose.shape.as_list()}")
    return pose


def translation_magnitude(pose):
    """Euclidean norm of the translation part of pose vectors.

    Args:
      pose: [B, 6] `(tx, ty, tz, rx, ry, rz)`.

    Returns:
      [B] `|(tx, ty, tz)|`, in the model's depth units per frame.
    """
    pose = _check_pose(pose, "pose")
    return tf.norm(pose[:, :3], axis=-1)


def order_asymmetry(pose_forward, pose_backward, epsilon=ASYMMETRY_EPSILON):
    """How much a pair's pose ignores the order of its frames: `|a + b| / (|a - b| + epsilon)`.

    A network aware of the order gives the flipped pair the inverse motion, to first order the
    negated vector (`b = -a`: 0). Independent poses give about 1; the same pose for both orders
    gives `2 |a| / epsilon`, which is large.

    Args:
      pose_forward: [B, 6] pose of (I_t, I_t+1).
      pose_backward: [B, 6] pose of (I_t+1, I_t).
      epsilon: added to the denominator, so that two zero poses give 0.

    Returns:
      [B] non-negative asymmetry per example.
    """
    pose_forward = _check_pose(pose_forward, "pose_forward")
    pose_backward = _check_pose(pose_backward, "pose_backward")
    total = tf.norm(pose_forward + pose_backward, axis=-1)
    difference = tf.norm(pose_forward - pose_backward, axis=-1)
    return total / (difference + epsilon)


def static_share(target, source, warped, valid):
    """Share of the valid pixels where staying still explains the target better than the predicted
    motion.

    A pixel counts when `|I_t - I_s| < |I_t - I_s_warped|` on the channel mean (the grayscale
    difference for the network's one-channel frames). A perfect warp counts nowhere; an exactly zero
    motion, whose warp is the unwarped source, counts nowhere either, so read it beside
    `translation_magnitude`.

    Args:
      target: [B, H, W, C] target frame I_t.
      source: [B, H, W, C] source frame I_s, unwarped.
      warped: [B, H, W, C] source warped into the target view by depth and pose.
      valid: [B, H, W, 1] 1 where the warp is usable (the L_vs mask of `losses.synthesize_view`).

    Returns:
      [B] share in [0, 1]; 0 for an example without valid pixels.
    """
    target = _as_rank4(target, "target")
    source = _as_rank4(source, "source")
    warped = _as_rank4(warped, "warped")
    valid = _as_rank4(valid, "valid", 1)
    still = tf.abs(tf.reduce_mean(target - source, axis=-1, keepdims=True))
    moved = tf.abs(tf.reduce_mean(target - warped, axis=-1, keepdims=True))
    wins = tf.cast(still < moved, tf.float32) * valid
    return tf.reduce_sum(wins, axis=[1, 2, 3]) / tf.maximum(
        tf.reduce_sum(valid, axis=[1, 2, 3]), _MIN_MASS
    )


def disparity_spread(disparity):
    """Coefficient of variation of each disparity map over its pixels: `std / mean`.

    Args:
      disparity: [B, H, W, 1] positive disparity.

    Returns:
      [B] spread, 0 for a flat map (no depth structure); scale-free, like the smoothness term.
    """
    disparity = _as_rank4(disparity, "disparity", 1)
    mean, variance = tf.nn.moments(disparity, axes=[1, 2, 3])
    return tf.sqrt(variance) / tf.maximum(mean, _MIN_MASS)


def flow_inside_share(flow):
    """Share of the pixels whose flow lands inside the frame it points into
    (`sampling.flow_inside`).

    Args:
      flow: [B, H, W, 2] forward flow `(u, v)` in pixels.

    Returns:
      [B] share in [0, 1]: 1 when every pixel stays in the frame, 0 when L_ir has no pixel left.
    """
    return tf.reduce_mean(sampling.flow_inside(flow), axis=[1, 2, 3])


def health_terms(frames, K, forward, backward) -> Dict[str, tf.Tensor]:
    """The five measures of one batch, from the outputs of the two passes (no model call).

    `static_share` warps I_t+1 into I_t with the full-resolution depth and the forward pose through
    `losses.synthesize_view`, the warp of L_vs, because it needs that warp's validity mask, which
    the objective does not return; it costs one one-channel bilinear sample.

    Args:
      frames: [B, H, W, 2c] (I_t, I_t+1) stacked on the last axis, the network input.
      K: [B, 3, 3] intrinsics.
      forward: model outputs on (I_t, I_t+1): `pose` [B, 6], `depth` and `disparity` [B, H, W, 1],
        `flow` [B, H, W, 2].
      backward: model outputs on (I_t+1, I_t): `pose` [B, 6].

    Returns:
      dict of [B] per-example values under `KEYS`, without gradient.
    """
    frames = tf.stop_gradient(tf.convert_to_tensor(frames, tf.float32))
    c = frames.shape[-1] // 2
    frame_t, frame_t1 = frames[..., :c], frames[..., c:]
    pose_forward = tf.stop_gradient(forward["pose"])
    depth = tf.stop_gradient(forward["depth"])
    warped, valid = losses.synthesize_view(
        frame_t1, depth, geometry.pose_vec_to_mat(pose_forward), K
    )
    return {
        "trans_mag": translation_magnitude(pose_forward),
        "pose_asym": order_asymmetry(pose_forward, tf.stop_gradient(backward["pose"])),
        "static_share": static_share(frame_t, frame_t1, warped, valid),
        "disp_spread": disparity_spread(tf.stop_gradient(forward["disparity"])),
        "flow_inside": flow_inside_share(tf.stop_gradient(forward["flow"])),
    }


@dataclasses.dataclass(frozen=True)
class _Reading:
    step: int
    trans_mag: float
    pose_asym: float


class CollapseDetector:
    """Watches the logged `trans_mag`, `pose_asym` and `flow_inside`, and warns once per episode of
    collapse.

    After `warmup_steps`, an episode starts when `patience` consecutive readings all have a
    translation below `min_translation`, or all have an order asymmetry above `max_asymmetry`.
    `update` then returns one message; it returns None for the rest of the episode, which ends at
    the first healthy reading. The flow has episodes of its own: `patience` consecutive readings
    with `flow_inside` below `min_flow_inside` (a reading without `flow_inside` counts as a flow
    inside the frame).

    Args:
      warmup_steps: readings at or before this step are ignored (an untrained free pose head is
        order-blind; its first steps say nothing about where it goes).
      min_translation: mean |t| per frame below which the pose counts as collapsing to zero motion.
      max_asymmetry: order asymmetry above which the pose counts as order-blind.
      patience: consecutive readings that must agree before warning.
      min_flow_inside: share of pixels whose flow stays in the frame below which the flow counts as
        gone.
    """

    def __init__(
        self,
        warmup_steps: int,
        min_translation: float,
        max_asymmetry: float,
        patience: int,
        min_flow_inside: float = 0.5,
    ):
        if (
            warmup_steps < 0
            or min_translation < 0
            or not max_asymmetry > 0
            or patience < 1
            or not 0 <= min_flow_inside <= 1
        ):
            raise ValueError(
                f"need warmup_steps >= 0, min_translation >= 0, max_asymmetry > 0, patience >= 1 and "
                f"0 <= min_flow_inside <= 1; received {warmup_steps}, {min_translation}, {max_asymmetry}, "
                f"{patience}, {min_flow_inside}"
            )
        self._warmup = warmup_steps
        self._min_translation = min_translation
        self._max_asymmetry = max_asymmetry
        self._window: Deque[_Reading] = collections.deque(maxlen=patience)
        self._in_episode = False
        self._min_flow_inside = min_flow_inside
        self._flow_window: Deque[Tuple[int, float]] = collections.deque(maxlen=patience)
        self._flow_in_episode = False

    def update(self, step: int, values: Mapping[str, float]) -> Optional[str]:
        """Records one logged step; returns the warning that opens an episode, else None.

        Args:
          step: the step of the reading.
          values: holds `trans_mag` and `pose_asym` of that step, and optionally `flow_inside`.
        """
        if step <= self._warmup:
            return None
        messages = [
            m for m in (self._pose_update(step, values), self._flow_update(step, values)) if m
        ]
        return "; ".join(messages) if messages else None

    def _pose_update(self, step: int, values: Mapping[str, float]) -> Optional[str]:
        reading = _Reading(step, float(values["trans_mag"]), float(values["pose_asym"]))
        self._window.append(reading)
        if not self._unhealthy(reading):
            self._in_episode = False
            self._window.clear()
            return None
        if len(self._window) < self._window.maxlen or self._in_episode:
            return None
        collapsed = all(r.trans_mag < self._min_translation for r in self._window)
        blind = all(r.pose_asym > self._max_asymmetry for r in self._window)
        if not (collapsed or blind):
            return None
        self._in_episode = True
        return self._message(collapsed)

    def _flow_update(self, step: int, values: Mapping[str, float]) -> Optional[str]:
        inside = float(values.get("flow_inside", 1.0))
        if inside >= self._min_flow_inside:
            self._flow_in_episode = False
            self._flow_window.clear()
            return None
        self._flow_window.append((step, inside))
        if len(self._flow_window) < self._flow_window.maxlen or self._flow_in_episode:
            return None
        self._flow_in_episode = True
        readings = list(self._flow_window)
        mean = sum(share for _, share in readings) / len(readings)
        return (
            f"flow leaving the frame: only {mean:.1%} of the pixels land inside the next frame over steps "
            f"{readings[0][0]}-{readings[-1][0]} (below collapse_flow_inside={self._min_flow_inside:g}); L_ir "
            f"is a mean over those pixels, so it has almost nothing left to learn from and the flow does not "
            f"come back; a learning-rate warm-up (lr_warmup_steps) prevents it; see {DESIGN_SECTION}"
        )

    def _unhealthy(self, reading: _Reading) -> bool:
        return reading.trans_mag < self._min_translation or reading.pose_asym > self._max_asymmetry

    def _message(self, collapsed: bool) -> str:
        readings = list(self._window)
        translation = sum(r.trans_mag for r in readings) / len(readings)
        asymmetry = sum(r.pose_asym for r in readings) / len(readings)
        span = f"steps {readings[0].step}-{readings[-1].step}"
        order = "order-blind" if asymmetry > self._max_asymmetry else "order-aware"
        if collapsed:
            return (
                f"pose collapsing toward zero motion: mean |t| {translation:.1e} per frame over {span} (below "
                f"collapse_translation={self._min_translation:g}), so view synthesis sees no parallax and depth "
                f"stops learning; the order asymmetry is {asymmetry:.2f} ({order}); see {DESIGN_SECTION}"
            )
        return (
            f"pose order-blind: the order asymmetry |pose(a,b) + pose(b,a)| / |pose(a,b) - pose(b,a)| is "
            f"{asymmetry:.3g} over {span} (above collapse_asymmetry={self._max_asymmetry:g}): a pair and its flip "
            f"get nearly the same pose, the two passes' view-synthesis gradients cancel and L_p pulls the pose "
            f"toward zero motion; mean |t| {translation:.1e} per frame; see {DESIGN_SECTION}"
        )
