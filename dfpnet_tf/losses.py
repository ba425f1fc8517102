"""The unsupervised objective of DFPNet (paper section 3.3, eq. 1-7), as pure tensor functions.

This module owns every loss term and the way they are assembled from the two passes of the network
(section 3.3.4: (I_t, I_t+1) and the flipped (I_t+1, I_t)):

- `view_synthesis_loss` (eq. 1, 2, 4): Charbonnier penalty between the target frame and the source
  frame warped by depth and pose, masked where the projection leaves the source image or falls
  behind its camera;
- `flow_reconstruction_loss` (eq. 3, 4): Charbonnier penalty between the target frame and the next
  frame warped back by the flow, weighted by the (stop-gradient) visibility `1 - occlusion`;
- `smoothness_loss` (eq. 5): edge-aware second-order smoothness, applied to mean-normalised
  disparity;
- `pose_consistency_loss` (eq. 6): Charbonnier penalty of `P_{t->t+1} P_{t+1->t} - I_4`;
- `forward_backward_occlusion` and `occlusion_loss`: the training signal of the occlusion head,
  which the paper outputs but does not say how to train (forward-backward flow consistency,
  stop-gradient target);
- `dfpnet_objective`: eq. 7 over both passes.

Three options of `LossConfig`, all off by default (the paper's objective), are departures that peers
use against the failure modes of monocular training: `ssim_weight` (a structural term in the
photometric error, `photometric_error`), `auto_mask` (view synthesis ignores pixels that the
unwarped source already explains, `auto_mask`), and `normalize_depth` (view synthesis on depth
divided by its mean).

Every function returns one value per example (`[B]`), reduced as a mean over the valid pixels of
that example, so that the training step can scale by the global batch
(`tf.nn.compute_average_loss`). No weight, range or size is read from anywhere but the arguments.

Charbonnier terms are reported minus their floor `epsilon^alpha` (the value at a zero difference): a
perfect reconstruction then costs exactly 0, and the gradient is that of eq. 4 unchanged.
"""

import dataclasses
from typing import Dict, Mapping, Optional, Tuple

import tensorflow as tf

from dfpnet_tf import geometry, sampling
from dfpnet_tf.configs import JsonConfig, check_finite_numbers

# Numerical floor of the masked means: an example whose mask is empty contributes 0, not NaN.
_MIN_MASS = 1e-6
# Probabilities are clipped this far from 0 and 1 in the cross-entropy (as Keras does).
_PROB_EPS = 1e-6
# Where levels l >= 1 of `LossConfig.loss_levels` are scored (see `LossConfig`).
LOSS_RESOLUTIONS = ("level", "input")
# The weights that the training schedule sets per step (`dfpnet_objective`'s `weights`).
LOSS_WEIGHTS = ("lambda_sd", "occlusion_weight")
# Per-pixel errors of L_ir (see `LossConfig.ir_penalty`).
IR_PENALTIES = ("charbonnier", "census")
# The term weights of `LossConfig`, each >= 0.
LAMBDAS = (
    "lambda_vs",
    "lambda_ir",
    "lambda_p",
    "lambda_sd",
    "lambda_occ",
    "lambda_rc",
    "lambda_fs",
    "lambda_ss",
)
# What the rigid consistency term is a mean over (see `LossConfig.rc_mean_over`).
RC_MEANS = ("outside", "image")


@dataclasses.dataclass(frozen=True)
class LossConfig(JsonConfig):
    """Weights and constants of the objective (paper section 3.3 and 4.1).

    Attributes:
      lambda_vs: weight of view synthesis, eq. 7 (paper: 1).
      lambda_ir: weight of flow image reconstruction (paper: 1).
      lambda_p: weight of forward-backward pose consistency (paper: 1).
      lambda_sd: weight of smoothness once it is switched on (paper: 0 for the first half of the
        epochs, then 1); the training schedule switches it on (`training.schedule.step_weights`) and
        passes the value of each step in `dfpnet_objective`'s `weights`. At 0 the term is not
        computed (its weight is 0 at every step) and is reported as 0.
      lambda_occ: weight of the occlusion head's cross-entropy (not in the paper, which leaves the
        occlusion training open; see docs/DESIGN.md).
      alpha, beta, epsilon: generalised Charbonnier constants, eq. 4 (paper: 0.45, 1, 1e-7).
      occlusion_alpha1, occlusion_alpha2: forward-backward consistency thresholds of the occlusion
        target, `|F_f + F_b(p + F_f)|^2 > alpha1 (|F_f|^2 + |F_b(p + F_f)|^2) + alpha2` (UnFlow's
        0.01, 0.5).
      loss_levels: pyramid levels whose predictions enter the loss; 0 is the full-resolution output,
        l >= 1 the level-l outputs (H / 2^l). The terms are averaged over the levels.
      loss_resolution: where a level l >= 1 is scored. "level": at its own resolution, against the
        frames area-downsampled to H / 2^l with the intrinsics rescaled (SfMLearner, GeoNet,
        UnFlow); one pixel of bilinear reach there is 2^l input pixels, which is what lets the
        photometric gradient see motions of tens of pixels. "input": its predictions upsampled to
        the input resolution and scored against the full-resolution frames (monodepth2).
      ssim_weight: share w of a structural term in the photometric error of L_vs and L_ir,
        `(1 - w) Charbonnier + w (1 - SSIM) / 2` per pixel (3x3 SSIM, monodepth2 uses 0.85); 0 is
        the paper's pure Charbonnier.
      auto_mask: L_vs ignores the pixels where the unwarped source already matches the target better
        than the view synthesised with depth and pose (monodepth2's auto-masking): a static camera,
        or a car moving with the camera, then gives no pull toward infinite depth or zero motion.
        Not in the paper.
      normalize_depth: view synthesis uses each example's depth divided by its mean, so the
        translation is learned in units of the mean depth and the depth's overall scale
        (unobservable from monocular video) cannot squeeze the near road against the bounded
        disparity's floor. Not in the paper.
      ir_penalty: per-pixel error of L_ir. "charbonnier": eq. 4 on the intensity difference
        (the paper). "census": the census distance of 7x7 windows (`census_error`, UFlow's
        photometric term), which compares the order of intensities around a pixel instead of the
        intensities. Not in the paper.
      lambda_rc: weight of the rigid consistency term (`rigid_consistency_loss`): at the pixels
        that the predicted depth and pose carry out of the source frame, where L_ir has nothing to
        compare, the flow is pulled toward their rigid flow (gradient stopped, so the flow does
        not move depth or pose). 0 is the paper's objective. Not in the paper; DF-Net and GeoNet
        tie flow to depth and pose in the same spirit.
      rc_mean_over: what the rigid consistency term is averaged over. "outside": the pixels it
        acts on, so each of them weighs more the fewer they are (a slow frame's few border pixels
        weigh as much together as a fast frame's wide border). "image": every pixel of the image,
        so each outside pixel weighs `lambda_rc / (H W)`, as much as any other, and the term
        grows with the share of the frame that leaves the view.
      lambda_fs: weight of the flow's edge-aware second-order smoothness (`flow_smoothness_loss`),
        on the flow of both passes at every loss level. 0 is the paper's objective, which smooths
        the disparity only. Not in the paper; UFlow smooths its flow so.
      fs_edge_constant: c of that term's edge weights `exp(-c |dI|)`.
      crop_width: 0 (the paper), or the width in pixels (a multiple of 32) of a window of each
        training pair that the network sees, drawn at random per step, while the warps of L_vs and
        L_ir sample the whole frames (SMURF's full-image warping). A pixel of the window whose
        flow or rigid projection leaves the window but not the frame is then compared with
        something instead of being masked, so the flow of the image border, where a forward
        drive's fastest motion leaves the view, is learned from the photometric error. The
        training step applies it (`training.step`); evaluation and export see whole frames.
      lambda_ss: weight of the self-supervision term (`self_supervision_loss`, SMURF's): with a
        window (`crop_width`), the model's own flow on the whole frames, gradient stopped, is the
        target of the window's flow at the pixels whose target leaves the window but not the
        frame. Those pixels' destination is outside what the network sees, so a photometric error
        cannot lead their flow there by gradient descent from far off; a distance to a flow
        computed with the destination in view can. 0 (the paper) adds no model call.
    """

    lambda_vs: float = 1.0
    lambda_ir: float = 1.0
    lambda_p: float = 1.0
    lambda_sd: float = 1.0
    lambda_occ: float = 0.1
    alpha: float = 0.45
    beta: float = 1.0
    epsilon: float = 1e-7
    occlusion_alpha1: float = 0.01
    occlusion_alpha2: float = 0.5
    loss_levels: Tuple[int, ...] = (0,)
    loss_resolution: str = "level"
    ssim_weight: float = 0.0
    auto_mask: bool = False
    normalize_depth: bool = False
    ir_penalty: str = "charbonnier"
    lambda_rc: float = 0.0
    rc_mean_over: str = "outside"
    lambda_fs: float = 0.0
    fs_edge_constant: float = 10.0
    crop_width: int = 0
    lambda_ss: float = 0.0

    def __post_init__(self):
        check_finite_numbers(self)
        object.__setattr__(self, "loss_levels", tuple(int(level) for level in self.loss_levels))
        if not self.loss_levels:
            raise ValueError("loss_levels must name at least one level; received an empty sequence")
        for level in self.loss_levels:
            if not 0 <= level <= 5:
                raise ValueError(
                    f"loss_levels entries must be in 0..5; received {self.loss_levels}"
                )
        if self.loss_resolution not in LOSS_RESOLUTIONS:
            raise ValueError(
                f"loss_resolution must be one of {LOSS_RESOLUTIONS}; received {self.loss_resolution!r}"
            )
        if self.ir_penalty not in IR_PENALTIES:
            raise ValueError(
                f"ir_penalty must be one of {IR_PENALTIES}; received {self.ir_penalty!r}"
            )
        if not 0.0 <= self.ssim_weight <= 1.0:
            raise ValueError(f"ssim_weight must be in [0, 1]; received {self.ssim_weight}")
        if self.rc_mean_over not in RC_MEANS:
            raise ValueError(
                f"rc_mean_over must be one of {RC_MEANS}; received {self.rc_mean_over!r}"
            )
        if self.crop_width < 0 or self.crop_width % 32:
            raise ValueError(
                f"crop_width must be 0 (no window) or a positive multiple of 32 (the network's input "
                f"size); received {self.crop_width}"
            )
        if self.lambda_ss > 0 and not self.crop_width:
            raise ValueError(
                f"lambda_ss={self.lambda_ss} needs a window (crop_width > 0): its target is the flow "
                f"of the whole frames at the pixels that leave the window; received crop_width=0"
            )
        for name in LAMBDAS + ("fs_edge_constant",):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0; received {getattr(self, name)}")
        if not (self.alpha > 0 and self.beta > 0 and self.epsilon > 0):
            raise ValueError(
                f"Charbonnier constants must be positive; received alpha={self.alpha}, beta={self.beta}, "
                f"epsilon={self.epsilon}"
            )


def _as_rank4(tensor, name, last=None):
    """Converts to float32 and checks for [B, H, W, C] (C == `last` if given), naming what was
    received."""
    tensor = tf.convert_to_tensor(tensor, tf.float32)
    shape = tensor.shape
    if shape.rank is not None and (
        shape.rank != 4 or (last is not None and shape[-1] not in (None, last))
    ):
        layout = f"[B, H, W, {last}]" if last is not None else "[B, H, W, C]"
        raise ValueError(f"{name} must have shape {layout}; received shape {shape.as_list()}")
    return tensor


def charbonnier(x, alpha=0.45, beta=1.0, epsilon=1e-7):
    """Generalised Charbonnier penalty of paper eq. 4, elementwise: `(beta * x^2 + epsilon)^alpha`.

    Args:
      x: tensor of any shape (a difference of images, say).
      alpha: exponent (paper: 0.45).
      beta: scale of the squared difference (paper: 1).
      epsilon: fuzz factor that keeps the penalty and its gradient finite at 0 (paper: 1e-7).

    Returns:
      tensor of x's shape.
    """
    x = tf.convert_to_tensor(x, tf.float32)
    return tf.pow(beta * tf.square(x) + epsilon, alpha)


def charbonnier_penalty(diff, alpha=0.45, beta=1.0, epsilon=1e-7):
    """Eq. 4 minus its value at zero, elementwise: `(beta d^2 + eps)^alpha - eps^alpha`.

    Args:
      diff: tensor of any shape.
      alpha, beta, epsilon: Charbonnier constants.

    Returns:
      tensor of `diff`'s shape, >= 0, exactly 0 where `diff == 0`.
    """
    diff = tf.convert_to_tensor(diff, tf.float32)
    # The floor goes through the same op as the penalty so that a zero difference cancels bit for
    # bit.
    floor = charbonnier(tf.zeros([], tf.float32), alpha, beta, epsilon)
    return charbonnier(diff, alpha, beta, epsilon) - floor


def masked_mean(values, weights):
    """Per-example weighted mean over pixels and channels.

    Args:
      values: [B, H, W, C].
      weights: [B, H, W, 1] non-negative (a mask or a soft visibility).

    Returns:
      [B]: `sum(w * v) / (C * sum(w))`, 0 for an example whose weights are all 0.
    """
    values = tf.convert_to_tensor(values, tf.float32)
    weights = tf.convert_to_tensor(weights, tf.float32)
    channels = tf.cast(tf.shape(values)[-1], tf.float32)
    total = tf.reduce_sum(values * weights, axis=[1, 2, 3])
    mass = tf.reduce_sum(weights, axis=[1, 2, 3]) * channels
    return total / tf.maximum(mass, _MIN_MASS)


def dssim(x, y):
    """Structural dissimilarity `(1 - SSIM) / 2` over 3x3 windows (reflection-padded), elementwise.

    The constants are SSIM's usual `(0.01 L)^2`, `(0.03 L)^2` for images in [0, 1] (L = 1).

    Args:
      x, y: [B, H, W, C] images.

    Returns:
      [B, H, W, C] in [0, 1], exactly 0 where the two 3x3 neighbourhoods are equal.
    """
    x = _as_rank4(x, "x")
    y = _as_rank4(y, "y")
    c1, c2 = 0.01**2, 0.03**2
    pad = [[0, 0], [1, 1], [1, 1], [0, 0]]

    def mean3(t):
        return tf.nn.avg_pool2d(tf.pad(t, pad, mode="REFLECT"), 3, 1, "VALID")

    mu_x, mu_y = mean3(x), mean3(y)
    sigma_x = mean3(x * x) - mu_x * mu_x
    sigma_y = mean3(y * y) - mu_y * mu_y
    sigma_xy = mean3(x * y) - mu_x * mu_y
    numerator = (2.0 * mu_x * mu_y + c1) * (2.0 * sigma_xy + c2)
    denominator = (mu_x * mu_x + mu_y * mu_y + c1) * (sigma_x + sigma_y + c2)
    return tf.clip_by_value(0.5 * (1.0 - numerator / denominator), 0.0, 1.0)


def photometric_error(target, warped, alpha=0.45, beta=1.0, epsilon=1e-7, ssim_weight=0.0):
    """Per-pixel photometric error, mean over channels: Charbonnier (eq. 4), optionally blended with
    DSSIM.

    Args:
      target: [B, H, W, C] reference frame.
      warped: [B, H, W, C] frame warped into the reference view.
      alpha, beta, epsilon: Charbonnier constants.
      ssim_weight: w in `(1 - w) Charbonnier + w DSSIM` (Python float; 0 skips the SSIM
        computation).

    Returns:
      [B, H, W, 1], exactly 0 where the two frames agree.
    """
    target = _as_rank4(target, "target")
    warped = _as_rank4(warped, "warped")
    error = tf.reduce_mean(
        charbonnier_penalty(target - warped, alpha, beta, epsilon), axis=-1, keepdims=True
    )
    if ssim_weight > 0.0:
        structural = tf.reduce_mean(dssim(target, warped), axis=-1, keepdims=True)
        error = (1.0 - ssim_weight) * error + ssim_weight * structural
    return error


def census_transform(image, patch_size=7):
    """Soft census signature of every pixel: its neighbours' differences from it, squashed to
    (-1, 1).

    The image is averaged over channels and taken in 0..255 intensity units; for each of the
    `patch_size`^2 positions of the window around a pixel, `d / sqrt(0.81 + d^2)` with d the
    neighbour minus the centre (UFlow's soft census). Neighbours outside the image count as 0;
    `census_error` masks the pixels that reach them.

    Args:
      image: [B, H, W, C] in [0, 1].
      patch_size: odd window size.

    Returns:
      [B, H, W, patch_size^2].
    """
    image = _as_rank4(image, "image")
    if patch_size < 1 or patch_size % 2 == 0:
        raise ValueError(f"patch_size must be a positive odd number; received {patch_size}")
    intensity = tf.reduce_mean(image, axis=-1, keepdims=True) * 255.0
    positions = patch_size * patch_size
    # A one-hot kernel per window position: the convolution copies each neighbour into its own
    # channel.
    kernel = tf.reshape(tf.eye(positions), [patch_size, patch_size, 1, positions])
    neighbours = tf.nn.conv2d(intensity, kernel, strides=1, padding="SAME")
    difference = neighbours - intensity
    return difference * tf.math.rsqrt(0.81 + tf.square(difference))


def census_error(target, warped, patch_size=7):
    """Per-pixel census distance of two images, robustly penalised, and the pixels it is defined on.

    The soft Hamming distance `h = sum_k s_k^2 / (0.1 + s_k^2)` of the two signatures (s = their
    difference, k over the window) is penalised as `(h + 0.01)^0.4 - 0.01^0.4` (UFlow), then divided
    by the penalty of a full mismatch, `(K + 0.01)^0.4` with K = patch_size^2, so that it lies in
    [0, 1) like the Charbonnier penalty of intensities in [0, 1]. A census signature compares the
    ordering of intensities, not the intensities, so it is unmoved by a change of brightness and
    little moved by one of contrast, and its distance grows with every mismatched neighbour rather
    than with an intensity difference that is small on a low-contrast surface.

    Args:
      target, warped: [B, H, W, C] images in [0, 1].
      patch_size: odd census window size.

    Returns:
      error: [B, H, W, 1], exactly 0 where the two windows agree.
      interior: [1, H, W, 1] float32, 0 within patch_size // 2 of the border, where
        the window reaches outside the image.
    """
    target = _as_rank4(target, "target")
    warped = _as_rank4(warped, "warped")
    difference = census_transform(target, patch_size) - census_transform(warped, patch_size)
    squared = tf.square(difference)
    hamming = tf.reduce_sum(squared / (0.1 + squared), axis=-1, keepdims=True)
    full_mismatch = (patch_size * patch_size + 0.01) ** 0.4
    error = (tf.pow(hamming + 0.01, 0.4) - 0.01**0.4) / full_mismatch
    radius = patch_size // 2
    shape = tf.shape(target)
    inner = tf.ones([1, shape[1] - 2 * radius, shape[2] - 2 * radius, 1], tf.float32)
    interior = tf.pad(inner, [[0, 0], [radius, radius], [radius, radius], [0, 0]])
    return error, interior


def auto_mask(target, source, synthesized, alpha=0.45, beta=1.0, epsilon=1e-7, ssim_weight=0.0):
    """1 where the synthesised view explains the target better than the unwarped source, without
    gradient.

    Pixels where the source frame as it is already matches (a static camera, textureless regions,
    objects moving with the camera) would otherwise pull the depth toward infinity or the pose
    toward zero motion (monodepth2's auto-masking). Ties count as unexplained, so a model that
    predicts no motion at all gets no view-synthesis signal from this mask rather than a spurious
    one.

    Args:
      target: [B, H, W, C] target frame I_t.
      source: [B, H, W, C] source frame I_s, unwarped.
      synthesized: [B, H, W, C] source warped into the target view.
      alpha, beta, epsilon, ssim_weight: as in `photometric_error`.

    Returns:
      [B, H, W, 1] float32 in {0, 1}.
    """
    warped_error = photometric_error(target, synthesized, alpha, beta, epsilon, ssim_weight)
    identity_error = photometric_error(target, source, alpha, beta, epsilon, ssim_weight)
    return tf.stop_gradient(tf.cast(warped_error < identity_error, tf.float32))


def synthesize_view(source, depth, T, K):
    """Eq. 2 and bilinear sampling: the source frame seen from the target camera.

    Args:
      source: [B, H, W, C] source image I_s.
      depth: [B, H, W, 1] target depth D_t.
      T: [B, 4, 4] `T_{t->s}`.
      K: [B, 3, 3] or [3, 3] intrinsics of both frames.

    Returns:
      synthesized: [B, H, W, C] `I_s(p_s)`.
      valid: [B, H, W, 1] float32, 1 where `p_s` lies inside the source image and in front of its
        camera.
    """
    synthesized, valid, _ = _synthesize_view_and_coords(source, depth, T, K)
    return synthesized, valid


def _synthesize_view_and_coords(source, depth, T, K, left=None):
    """`synthesize_view`, and the source pixel `p_s` of every target pixel, [B, H, W, 2], from the
    same projection (the rigid flow is `p_s - p_t`).

    With `left` (`sampling.warp_with_flow`), the depth and K are those of the window of the frames
    that begins at column `left`, and the whole `source` frame is sampled; `p_s` stays in the
    window's pixels."""
    source = _as_rank4(source, "source")
    depth = _as_rank4(depth, "depth", 1)
    coords, z = geometry.source_coords(depth, T, K)
    at = coords if left is None else coords + tf.stack([tf.cast(left, tf.float32), 0.0])
    synthesized, inside = sampling.bilinear_sample(source, at)
    return synthesized, inside * tf.cast(z > 0.0, tf.float32), coords


def _photometric(
    target, warped, weight, names, alpha, beta, epsilon, ssim_weight=0.0, penalty="charbonnier"
):
    """Eq. 1 and eq. 3 are the same penalty on different warps, weighted mean -> [B]: Charbonnier
    (eq. 4), optionally blended with DSSIM, or the census distance (`census_error`, whose border
    gets no weight)."""
    target = _as_rank4(target, names[0])
    warped = _as_rank4(warped, names[1])
    weight = _as_rank4(weight, names[2], 1)
    if penalty == "census":
        error, interior = census_error(target, warped)
        return masked_mean(error, weight * interior)
    if penalty != "charbonnier":
        raise ValueError(f"penalty must be one of {IR_PENALTIES}; received {penalty!r}")
    if ssim_weight > 0.0:
        return masked_mean(
            photometric_error(target, warped, alpha, beta, epsilon, ssim_weight), weight
        )
    return masked_mean(charbonnier_penalty(target - warped, alpha, beta, epsilon), weight)


def view_synthesis_loss(
    target, synthesized, valid, alpha=0.45, beta=1.0, epsilon=1e-7, ssim_weight=0.0
):
    """L_vs, eq. 1 with the Charbonnier penalty of eq. 4, mean over the valid pixels of each
    example.

    Args:
      target: [B, H, W, C] target frame I_t.
      synthesized: [B, H, W, C] source frame warped into the target view (`synthesize_view`).
      valid: [B, H, W, 1] mask of pixels whose projection is usable.
      alpha, beta, epsilon: Charbonnier constants.
      ssim_weight: share of DSSIM in the per-pixel error (`photometric_error`; paper: 0).

    Returns:
      [B] per-example loss.
    """
    return _photometric(
        target,
        synthesized,
        valid,
        ("target", "synthesized", "valid"),
        alpha,
        beta,
        epsilon,
        ssim_weight,
    )


def flow_reconstruction_loss(
    target,
    reconstructed,
    weight,
    alpha=0.45,
    beta=1.0,
    epsilon=1e-7,
    ssim_weight=0.0,
    penalty="charbonnier",
):
    """L_ir, eq. 3 with the Charbonnier penalty of eq. 4, weighted mean over pixels.

    Args:
      target: [B, H, W, C] frame I_t.
      reconstructed: [B, H, W, C] `I_{t+1}(p + F_{t->t+1}(p))` (`sampling.warp_with_flow`).
      weight: [B, H, W, 1] visibility, `(1 - occlusion) * inside`; the caller stops its gradient so
        that occluding everything is no way out of the loss.
      alpha, beta, epsilon: Charbonnier constants.
      ssim_weight: share of DSSIM in the per-pixel error (`photometric_error`; paper: 0).
      penalty: "charbonnier" (eq. 4, the paper) or "census" (`census_error`; the Charbonnier
        constants and `ssim_weight` then play no part, and the pixels within 3 of the border get no
        weight).

    Returns:
      [B] per-example loss.
    """
    return _photometric(
        target,
        reconstructed,
        weight,
        ("target", "reconstructed", "weight"),
        alpha,
        beta,
        epsilon,
        ssim_weight,
        penalty,
    )


def rigid_consistency_loss(
    flow, rigid, outside, alpha=0.45, beta=1.0, epsilon=1e-7, mean_over="outside"
):
    """L_rc: Charbonnier distance (eq. 4, in pixels) of the flow to the rigid flow at the pixels
    `outside`, averaged over them or over the whole image (`mean_over`).

    A pixel that leaves the frame between I_t and I_t+1 has nothing to be compared with in L_ir, so
    the photometric objective leaves its flow free; when driving forward that is the whole border of
    the image, where the motion is largest. The rigid flow of the predicted depth and pose is
    defined there, and its gradient is stopped here so that the flow learns from geometry and not
    the other way round.

    Args:
      flow: [B, H, W, 2] predicted flow F_{t->t+1} in pixels.
      rigid: [B, H, W, 2] rigid flow of the same pixels (`geometry.rigid_flow`).
      outside: [B, H, W, 1] weight, 1 where the rigid flow leaves the source image.
      alpha, beta, epsilon: Charbonnier constants.
      mean_over: "outside" (the mean over the `outside` pixels) or "image" (their sum divided by
        the image's pixel count); `LossConfig.rc_mean_over`.

    Returns:
      [B] per-example loss (0 for an example with no such pixel).
    """
    if mean_over not in RC_MEANS:
        raise ValueError(f"mean_over must be one of {RC_MEANS}; received {mean_over!r}")
    flow = _as_rank4(flow, "flow", 2)
    rigid = _as_rank4(rigid, "rigid", 2)
    outside = tf.stop_gradient(_as_rank4(outside, "outside", 1))
    penalty = charbonnier_penalty(flow - tf.stop_gradient(rigid), alpha, beta, epsilon)
    if mean_over == "image":
        return tf.reduce_mean(penalty * outside, axis=[1, 2, 3])
    return masked_mean(penalty, outside)


def self_supervision_loss(
    flow, teacher_flow, left, frame_width, alpha=0.45, beta=1.0, epsilon=1e-7
):
    """L_ss: Charbonnier distance (eq. 4, in pixels) of a window's flow to the whole frames' flow
    at the pixels whose target leaves the window but stays in the frame, summed over them and
    divided by the window's pixel count (SMURF's self-supervision, `LossConfig.lambda_ss`).

    Args:
      flow: [B, H, w, 2] flow predicted on the window `frames[:, :, left:left + w]`.
      teacher_flow: [B, H, w, 2] flow predicted on the whole frames, cut to the same columns; its
        gradient is stopped here.
      left: the window's first column (an int32 scalar).
      frame_width: W, the whole frames' width.
      alpha, beta, epsilon: Charbonnier constants.

    Returns:
      [B] per-example loss (0 for an example with no such pixel).
    """
    flow = _as_rank4(flow, "flow", 2)
    teacher_flow = tf.stop_gradient(_as_rank4(teacher_flow, "teacher_flow", 2))
    in_frame = sampling.flow_inside(teacher_flow, left, frame_width)
    weight = in_frame * (1.0 - sampling.flow_inside(teacher_flow))
    penalty = charbonnier_penalty(flow - teacher_flow, alpha, beta, epsilon)
    return tf.reduce_mean(penalty * weight, axis=[1, 2, 3])


def _edge_aware_second_order(values, image, edge_constant):
    """Mean over interior pixels and channels of `(|d2x V| exp(-c |dx I|) + |d2y V| exp(-c |dy I|))
    / 2`, with central second differences `V[x+1] - 2 V[x] + V[x-1]`; [B].

    The image gradient at a pixel is the larger of its two one-sided differences (mean over
    channels), because the second difference spans both neighbours and an edge on either side
    should free it. Any map affine in (x, y) costs exactly 0.
    """
    d2x = tf.abs(values[:, :, 2:] - 2.0 * values[:, :, 1:-1] + values[:, :, :-2])
    d2y = tf.abs(values[:, 2:] - 2.0 * values[:, 1:-1] + values[:, :-2])
    gx = tf.reduce_mean(tf.abs(image[:, :, 1:] - image[:, :, :-1]), axis=-1, keepdims=True)
    gy = tf.reduce_mean(tf.abs(image[:, 1:] - image[:, :-1]), axis=-1, keepdims=True)
    wx = tf.exp(-edge_constant * tf.maximum(gx[:, :, 1:], gx[:, :, :-1]))
    wy = tf.exp(-edge_constant * tf.maximum(gy[:, 1:], gy[:, :-1]))
    return 0.5 * (
        tf.reduce_mean(d2x * wx, axis=[1, 2, 3]) + tf.reduce_mean(d2y * wy, axis=[1, 2, 3])
    )


def smoothness_loss(disparity, image):
    """L_sd, eq. 5: edge-aware second-order smoothness, mean over pixels.

    `(|d2x D| exp(-10 |dx I|) + |d2y D| exp(-10 |dy I|)) / 2` with central second differences at
    interior pixels (`_edge_aware_second_order`). The map is normalised by its per-example mean, so
    the term does not shrink by shrinking the map (monodepth2); any map affine in (x, y), such as
    the disparity of a plane, costs exactly 0.

    Args:
      disparity: [B, H, W, 1] map to smooth (the training step passes disparity; see the module
        notes).
      image: [B, H, W, C] frame the map belongs to.

    Returns:
      [B] per-example loss.
    """
    disparity = _as_rank4(disparity, "disparity", 1)
    image = _as_rank4(image, "image")
    mean = tf.reduce_mean(disparity, axis=[1, 2, 3], keepdims=True)
    return _edge_aware_second_order(disparity / tf.maximum(mean, 1e-7), image, 10.0)


def flow_smoothness_loss(flow, image, edge_constant=10.0):
    """L_fs: edge-aware second-order smoothness of the flow, in pixels, mean over pixels and the
    two components (not in the paper; UFlow's smoothness term).

    The photometric term constrains only the pixels that stay in view; at the pixels that leave the
    frame, which the objective otherwise leaves to the rigid consistency term (wrong for a moving
    car), a second-order penalty continues the flow of their visible neighbours linearly, as an
    approaching surface's flow grows. The flow is not normalised: its mean can be 0.

    Args:
      flow: [B, H, W, 2] flow in pixels of its own resolution.
      image: [B, H, W, C] frame the flow starts from.
      edge_constant: c of the edge weights `exp(-c |dI|)` (eq. 5's 10 by default).

    Returns:
      [B] per-example loss.
    """
    flow = _as_rank4(flow, "flow", 2)
    image = _as_rank4(image, "image")
    return _edge_aware_second_order(flow, image, edge_constant)


def pose_consistency_loss(pose_forward, pose_backward, alpha=0.45, beta=1.0, epsilon=1e-7):
    """L_p, eq. 6: Charbonnier penalty of `P_{t->t+1} P_{t+1->t} - I_4`, mean over the 16 entries.

    Args:
      pose_forward: [B, 6] pose vector of the pass (I_t, I_t+1), `T_{t->t+1}`.
      pose_backward: [B, 6] pose vector of the pass (I_t+1, I_t), `T_{t+1->t}`.
      alpha, beta, epsilon: Charbonnier constants (paper: 0.45, 1, 1e-7).

    Returns:
      [B] per-example loss, 0 for exactly inverse poses.
    """
    pose_forward = tf.convert_to_tensor(pose_forward, tf.float32)
    pose_backward = tf.convert_to_tensor(pose_backward, tf.float32)
    for name, pose in (("pose_forward", pose_forward), ("pose_backward", pose_backward)):
        if pose.shape.rank is not None and (
            pose.shape.rank != 2 or pose.shape[-1] not in (None, 6)
        ):
            raise ValueError(
                f"{name} must have shape [B, 6]; received shape {pose.shape.as_list()}"
            )
    product = tf.matmul(
        geometry.pose_vec_to_mat(pose_forward), geometry.pose_vec_to_mat(pose_backward)
    )
    residual = product - tf.eye(4, dtype=tf.float32)
    return tf.reduce_mean(charbonnier_penalty(residual, alpha, beta, epsilon), axis=[1, 2])


def forward_backward_occlusion(
    flow_forward, flow_backward, alpha1=0.01, alpha2=0.5, frame_inside=None
):
    """Occlusion target from forward-backward flow consistency (UnFlow), without gradient.

    A pixel p of frame t is occluded when `p + F_f(p)` leaves the image, or when the backward flow
    found there does not bring it back:
    `|F_f + F_b(p + F_f)|^2 > alpha1 (|F_f|^2 + |F_b(p + F_f)|^2) + alpha2`.

    Args:
      flow_forward: [B, H, W, 2] `F_{t->t+1}`.
      flow_backward: [B, H, W, 2] `F_{t+1->t}`.
      alpha1, alpha2: relative and absolute thresholds (squared pixels).
      frame_inside: None when the flows cover whole frames. Otherwise the flows are those of a
        window of wider frames (`LossConfig.crop_width`) and this [B, H, W, 1] mask says where
        `p + F_f(p)` lands inside the wider frame: a pixel that lands there but outside the window
        has no backward flow to be checked against and counts as visible; only leaving the frame
        occludes it.

    Returns:
      [B, H, W, 1] float32, 1 = occluded in frame t.
    """
    flow_forward = _as_rank4(flow_forward, "flow_forward", 2)
    flow_backward = _as_rank4(flow_backward, "flow_backward", 2)
    flow_forward = tf.stop_gradient(flow_forward)
    flow_backward = tf.stop_gradient(flow_backward)
    backward_at_target, inside = sampling.warp_with_flow(flow_backward, flow_forward)
    mismatch = tf.reduce_sum(tf.square(flow_forward + backward_at_target), axis=-1, keepdims=True)
    magnitude = tf.reduce_sum(
        tf.square(flow_forward) + tf.square(backward_at_target), axis=-1, keepdims=True
    )
    inconsistent = tf.cast(mismatch > alpha1 * magnitude + alpha2, tf.float32)
    if frame_inside is None:
        return tf.maximum(inconsistent, 1.0 - inside)
    frame_inside = tf.stop_gradient(_as_rank4(frame_inside, "frame_inside", 1))
    return tf.maximum(inconsistent * inside, 1.0 - frame_inside)


def occlusion_loss(occlusion, target):
    """Binary cross-entropy of the predicted occlusion against its target, mean over pixels.

    Args:
      occlusion: [B, H, W, 1] predicted probability of occlusion, in [0, 1].
      target: [B, H, W, 1] target in {0, 1} (`forward_backward_occlusion`).

    Returns:
      [B] per-example loss.
    """
    occlusion = _as_rank4(occlusion, "occlusion", 1)
    target = _as_rank4(target, "target", 1)
    p = tf.clip_by_value(occlusion, _PROB_EPS, 1.0 - _PROB_EPS)
    target = tf.stop_gradient(target)
    bce = -(target * tf.math.log(p) + (1.0 - target) * tf.math.log(1.0 - p))
    return tf.reduce_mean(bce, axis=[1, 2, 3])


def _level_output(outputs, name, level, size, upsample):
    """The output `name` at `level`; with `upsample`, resized to `size` (flow rescaled to those
    pixels)."""
    if level == 0:
        return outputs[name]
    value = outputs[f"{name}_level{level}"]
    if not upsample:
        return value
    value = tf.image.resize(value, size, method="bilinear")
    if name == "flow":
        value = value * float(2**level)
    return value


def _pass_terms(
    target,
    source,
    K,
    depth,
    pose_mat,
    flow,
    flow_other,
    occlusion,
    disparity,
    smooth_image,
    config,
    occlusion_weight,
    left=None,
):
    """All per-pass terms for one target/source assignment; returns (terms of [B], pictures).

    With `left`, `target`, K and the outputs are those of the window of the frames that begins at
    column `left`, and `source` is the whole frame that the warps sample."""
    if config.normalize_depth:
        depth = depth / tf.maximum(tf.reduce_mean(depth, axis=[1, 2, 3], keepdims=True), 1e-7)
    synthesized, vs_valid, source_pixels = _synthesize_view_and_coords(
        source, depth, pose_mat, K, left
    )
    vs_valid_geometric = vs_valid
    constants = (config.alpha, config.beta, config.epsilon, config.ssim_weight)
    if config.auto_mask:
        unwarped = source
        if left is not None:
            # The source's own window: `left` falls on a whole pixel of every loss level.
            column = tf.cast(left, tf.int32)
            unwarped = source[:, :, column : column + tf.shape(target)[2]]
        vs_valid = vs_valid * auto_mask(target, unwarped, synthesized, *constants)
    reconstructed, ir_inside = sampling.warp_with_flow(source, flow, left)
    occlusion_target = forward_backward_occlusion(
        flow,
        flow_other,
        config.occlusion_alpha1,
        config.occlusion_alpha2,
        None if left is None else ir_inside,
    )
    visibility = tf.stop_gradient((1.0 - occlusion_weight * occlusion) * ir_inside)
    terms = {
        "vs": view_synthesis_loss(target, synthesized, vs_valid, *constants),
        "ir": flow_reconstruction_loss(
            target, reconstructed, visibility, *constants, penalty=config.ir_penalty
        ),
        "sd": tf.zeros_like(target[:, 0, 0, 0]),
        "occ": occlusion_loss(occlusion, occlusion_target),
        "rc": tf.zeros_like(target[:, 0, 0, 0]),
        "fs": tf.zeros_like(target[:, 0, 0, 0]),
    }
    # The schedule's smoothness weight is lambda_sd or 0, so without lambda_sd the term and its
    # gradient (zero) need not be computed.
    if config.lambda_sd > 0.0:
        terms["sd"] = smoothness_loss(disparity, smooth_image)
    if config.lambda_fs > 0.0:
        terms["fs"] = flow_smoothness_loss(flow, target, config.fs_edge_constant)
    if config.lambda_rc > 0.0:
        shape = tf.shape(depth)
        rigid = source_pixels - geometry.pixel_grid(shape[0], shape[1], shape[2])
        terms["rc"] = rigid_consistency_loss(
            flow,
            rigid,
            1.0 - vs_valid_geometric,
            config.alpha,
            config.beta,
            config.epsilon,
            config.rc_mean_over,
        )
    pictures = {
        "synthesized": synthesized,
        "reconstructed": reconstructed,
        "occlusion_target": occlusion_target,
    }
    return terms, pictures


def _split_frames(frames):
    """The network input [B, H, W, 2c] cut into I_t and I_t+1, [B, H, W, c] each."""
    frames = _as_rank4(frames, "frames")
    channels = frames.shape[-1]
    if channels is None or channels % 2:
        raise ValueError(
            f"frames must stack two frames on the last axis (even C); received shape {frames.shape}"
        )
    c = channels // 2
    return frames[..., :c], frames[..., c:]


def _level_terms(level, passes, K, config, occlusion_weight, left=None):
    """The per-pass terms of one loss level, averaged over the two passes, and the first pass's
    pictures.

    Args:
      level: 0 (the full-resolution outputs) or l >= 1 (the `_level{l}` outputs).
      passes: two (target frame, source frame, its outputs, the other pass's outputs, T_{t->s} [B,
        4, 4]), the frames at the input resolution.
      K: intrinsics of the frames at the input resolution.
      config: `LossConfig`; its `loss_resolution` says where a level l >= 1 is scored.
      occlusion_weight: scalar, how much the predicted occlusion masks L_ir.
      left: None, or the first column of the window of the frames that the outputs cover
        (`dfpnet_objective`).

    Returns:
      (dict of [B]: vs, ir, sd, occ; the pictures of `_pass_terms` for the first pass).
    """
    at_input = config.loss_resolution == "input"
    frame_size = tf.shape(passes[0][0])[1:3]
    size = frame_size
    if left is not None:
        # The targets, their K and every output are the window's; the sources stay whole.
        window = tf.shape(passes[0][2]["disparity"])[2]
        size = tf.stack([frame_size[0], window])
        K = geometry.crop_intrinsics(K, 0, left)
    per_pass, pictures = [], None
    for target, source, out, other, pose_mat in passes:
        level_left = left
        if left is not None:
            target = target[:, :, left : left + window]
        # Smoothness acts at the level's own resolution in both modes, on the image resized to it.
        disparity = out["disparity"] if level == 0 else out[f"disparity_level{level}"]
        level_size = tf.shape(disparity)[1:3]
        level_K = K
        if level > 0:
            if at_input:
                image = tf.image.resize(target, level_size, method="area")
            else:
                target = tf.image.resize(target, level_size, method="area")
                source = tf.image.resize(source, frame_size // 2**level, method="area")
                level_K = geometry.resize_intrinsics(K, size, level_size)
                if left is not None:
                    level_left = tf.cast(left, tf.float32) / float(2**level)
                image = target
        else:
            image = target
        terms, pass_pictures = _pass_terms(
            target,
            source,
            level_K,
            _level_output(out, "depth", level, size, at_input),
            pose_mat,
            _level_output(out, "flow", level, size, at_input),
            _level_output(other, "flow", level, size, at_input),
            _level_output(out, "occlusion", level, size, at_input),
            disparity,
            image,
            config,
            occlusion_weight,
            level_left,
        )
        per_pass.append(terms)
        pictures = pass_pictures if pictures is None else pictures
    return {key: 0.5 * (per_pass[0][key] + per_pass[1][key]) for key in per_pass[0]}, pictures


def default_weights(config: LossConfig) -> Dict[str, float]:
    """The scheduled weights once every switch of the schedule is on: `config.lambda_sd` and a full
    occlusion mask."""
    return {"lambda_sd": config.lambda_sd, "occlusion_weight": 1.0}


def _checked_weights(weights, config):
    """`weights`, or the schedule's final weights when None; raises ValueError naming a missing
    key."""
    weights = default_weights(config) if weights is None else weights
    missing = set(LOSS_WEIGHTS) - set(weights)
    if missing:
        raise ValueError(
            f"weights must hold {LOSS_WEIGHTS}; received {sorted(weights)}, missing {sorted(missing)}"
        )
    return weights


def dfpnet_objective(
    frames: tf.Tensor,
    K: tf.Tensor,
    outputs_forward: Mapping[str, tf.Tensor],
    outputs_backward: Mapping[str, tf.Tensor],
    config: LossConfig,
    weights: Optional[Mapping[str, tf.Tensor]] = None,
    left: Optional[tf.Tensor] = None,
    teacher_flows: Optional[Tuple[tf.Tensor, tf.Tensor]] = None,
) -> Tuple[tf.Tensor, Dict[str, tf.Tensor], Dict[str, tf.Tensor]]:
    """Eq. 7 over the two passes (I_t, I_t+1) and (I_t+1, I_t).

    The per-pass terms (vs, ir, sd, occ) are averaged over the two passes and over
    `config.loss_levels`; L_p couples the two passes once. Smoothness acts on the mean-normalised
    disparity.

    Args:
      frames: [B, H, W, C] the pair on the last axis, C = 2c: `frames[..., :c]` is I_t, the rest
        I_t+1 (the network input, grayscale, c = 1).
      K: [B, 3, 3] or [3, 3] intrinsics.
      outputs_forward: model outputs on (I_t, I_t+1): `depth`, `disparity`, `flow`, `occlusion`
        [B, H, W, .] (and their `_level{l}` versions for the levels in `config.loss_levels`), `pose`
        [B, 6].
      outputs_backward: model outputs on (I_t+1, I_t), same keys.
      config: weights and constants.
      weights: the weights the schedule sets per step (`training.schedule.step_weights`), scalars
        under the keys of `LOSS_WEIGHTS`: `lambda_sd`, the smoothness weight, and `occlusion_weight`
        in [0, 1], how much the predicted occlusion masks L_ir (0 weights L_ir by `inside` alone;
        the occlusion head's own term is unaffected). None: `default_weights(config)`, the weights
        after the schedule's switches.
      left: None when the model saw the whole `frames`. Otherwise the model saw the window
        `frames[:, :, left:left + w]` (`LossConfig.crop_width`; an int32 scalar), its outputs are
        the window's, and the warps sample the whole frames; K stays that of `frames`. The
        training step draws `left` as a multiple of 2^l for the loss levels l, so that each
        level's window falls on whole pixels of the downsampled frames.
      teacher_flows: with `left` and `lambda_ss > 0`, the model's full-resolution `flow` of the two
        passes on the whole `frames` ([B, H, W, 2] each, forward pass first), the targets of
        `self_supervision_loss`; None otherwise.

    Returns:
      total: [B] per-example loss of eq. 7 (plus the occlusion term).
      terms: dict of [B]: `vs`, `ir`, `sd` (0 when `lambda_sd` is 0), `p`, `occ`, `rc` (0 when
        `lambda_rc` is 0), `fs` (0 when `lambda_fs` is 0), `ss` (0 when `lambda_ss` is 0),
        unweighted.
      pictures: dict of [B, H, W, .] tensors of the forward pass at full resolution for summaries:
        `synthesized`, `reconstructed`, `occlusion_target`.
    """
    weights = _checked_weights(weights, config)
    frame_t, frame_t1 = _split_frames(frames)
    pose_forward = outputs_forward["pose"]
    pose_backward = outputs_backward["pose"]
    mat_forward, mat_backward = (geometry.pose_vec_to_mat(p) for p in (pose_forward, pose_backward))
    passes = (
        (frame_t, frame_t1, outputs_forward, outputs_backward, mat_forward),
        (frame_t1, frame_t, outputs_backward, outputs_forward, mat_backward),
    )
    occlusion_weight = tf.cast(weights["occlusion_weight"], tf.float32)
    sums = {"vs": 0.0, "ir": 0.0, "sd": 0.0, "occ": 0.0, "rc": 0.0, "fs": 0.0}
    pictures = None
    for level in config.loss_levels:
        level_terms, level_pictures = _level_terms(level, passes, K, config, occlusion_weight, left)
        sums = {key: sums[key] + level_terms[key] for key in sums}
        pictures = level_pictures if pictures is None else pictures

    num_levels = float(len(config.loss_levels))
    terms = {key: value / num_levels for key, value in sums.items()}
    terms["p"] = pose_consistency_loss(
        pose_forward, pose_backward, config.alpha, config.beta, config.epsilon
    )
    terms["ss"] = _self_supervision(
        frames, outputs_forward, outputs_backward, config, left, teacher_flows
    )
    # Eq. 7's weights in the order the terms are summed, the smoothness weight as the schedule sets it.
    order = ("vs", "ir", "sd", "p", "occ", "rc", "fs", "ss")
    lambdas = {key: getattr(config, f"lambda_{key}") for key in order}
    lambdas["sd"] = tf.cast(weights["lambda_sd"], tf.float32)
    total = sum(weight * terms[key] for key, weight in lambdas.items())
    return total, terms, pictures


def _self_supervision(frames, outputs_forward, outputs_backward, config, left, teacher_flows):
    """`self_supervision_loss` averaged over the two passes; [B]. Zeros without the term, and
    without a window (the model saw the whole frames, so no pixel leaves what it saw)."""
    if config.lambda_ss <= 0.0 or left is None:
        return tf.zeros_like(frames[:, 0, 0, 0])
    if teacher_flows is None:
        raise ValueError(
            f"lambda_ss={config.lambda_ss} with a window needs the whole frames' flows "
            f"(`teacher_flows`, forward pass first); received None"
        )
    frame_width = tf.shape(frames)[2]
    terms = [
        self_supervision_loss(
            outputs["flow"],
            teacher[:, :, left : left + tf.shape(outputs["flow"])[2]],
            left,
            frame_width,
            config.alpha,
            config.beta,
            config.epsilon,
        )
        for outputs, teacher in zip((outputs_forward, outputs_backward), teacher_flows)
    ]
    return 0.5 * (terms[0] + terms[1])


__all__ = (
    "LossConfig",
    "charbonnier_penalty",
    "masked_mean",
    "dssim",
    "photometric_error",
    "census_transform",
    "census_error",
    "auto_mask",
    "synthesize_view",
    "view_synthesis_loss",
    "flow_reconstruction_loss",
    "rigid_consistency_loss",
    "self_supervision_loss",
    "smoothness_loss",
    "flow_smoothness_loss",
    "pose_consistency_loss",
    "forward_backward_occlusion",
    "occlusion_loss",
    "LOSS_WEIGHTS",
    "default_weights",
    "dfpnet_objective",
)
