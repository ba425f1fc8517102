"""Preprocessing and augmentation of pairs, each a pure function of (element, stateless seed).

Every function takes and returns the same dict (STYLE.md example 8) and updates the geometry with
the pixels: resizing scales K (and flow vectors), a flip mirrors cx and negates u, a quarter turn
swaps the axes of K and rotates flow vectors. Keys: `rgb` [..., H, W, 6] float32 in [0, 1] (RGB I_t,
RGB I_t+1), `K` [..., 3, 3], and optionally `depth_gt` [..., H, W, 1], `flow_gt` [..., H, W, 2],
`flow_valid` [..., H, W, 1]. `to_network_input` adds `image` [..., H, W, 2] (gray I_t, gray I_t+1).

Randomness comes only from `tf.random.stateless_*` ops of an explicit seed [2], so that a pair's
augmentation depends on (seed, epoch, element index) alone and a checkpointed iterator resumes
exactly (docs/CONVENTIONS.md, 'The stack').
"""

import tensorflow as tf

from dfpnet_tf import geometry

_GT_KEYS = ("depth_gt", "flow_gt", "flow_valid")
_IMAGE_KEYS = ("rgb", "image", "depth_gt", "flow_gt", "flow_valid")


def crop_bottom(element: dict, fraction: float) -> dict:
    """Cuts the bottom `fraction` of the rows off every image (Cityscapes: the ego car's bonnet).

    Args:
      element: unbatched dict, images [H, W, C].
      fraction: in [0, 1).

    Returns:
      the dict with images [round(H (1 - fraction)), W, C]; K is unchanged since row 0 stays row 0.
    """
    if fraction <= 0.0:
        return element
    out = dict(element)
    height = tf.shape(element["rgb"])[0]
    keep = tf.cast(tf.round(tf.cast(height, tf.float32) * (1.0 - fraction)), tf.int32)
    for key in _IMAGE_KEYS:
        if key in out:
            out[key] = out[key][:keep]
    out["K"] = geometry.crop_intrinsics(element["K"], 0, 0)
    return out


def resize(element: dict, height: int, width: int) -> dict:
    """Resizes a pair and its ground truth to the training size, with K scaled.

    Images use antialiased bilinear resizing (half-pixel centres, which `geometry.resize_intrinsics`
    assumes); depth and flow use nearest neighbour so that no invalid (0) sample is blended into a
    valid one, and flow vectors are scaled to pixels of the new size.

    Args:
      element: unbatched dict, images [h, w, C].
      height: output height.
      width: output width.

    Returns:
      the dict with images [height, width, C] and K of the resized image.
    """
    out = dict(element)
    in_hw = tf.shape(element["rgb"])[:2]
    out["rgb"] = tf.clip_by_value(
        tf.image.resize(element["rgb"], (height, width), method="bilinear", antialias=True),
        0.0,
        1.0,
    )
    for key in _GT_KEYS:
        if key in element:
            out[key] = tf.image.resize(element[key], (height, width), method="nearest")
    if "flow_gt" in element:
        in_hw_f = tf.cast(in_hw, tf.float32)
        scale = tf.stack([width / in_hw_f[1], height / in_hw_f[0]])
        out["flow_gt"] = out["flow_gt"] * scale
    out["K"] = geometry.resize_intrinsics(element["K"], in_hw, (height, width))
    return out


def photometric(
    element: dict,
    seed: tf.Tensor,
    prob: float,
    brightness: float,
    contrast: float,
    saturation: float,
    hue: float,
) -> dict:
    """Random brightness, contrast, saturation and hue, with ONE draw of parameters for both frames.

    Sharing the draw keeps the brightness constancy the photometric losses rely on. Runs on RGB,
    before grayscale conversion (docs/CONVENTIONS.md, 'Geometry').

    Args:
      element: dict with `rgb` [H, W, 6] in [0, 1].
      seed: [2] int stateless seed.
      prob: probability of jittering this pair at all.
      brightness: multiplicative factor in [1 - brightness, 1 + brightness].
      contrast: factor in [1 - contrast, 1 + contrast].
      saturation: factor in [1 - saturation, 1 + saturation].
      hue: additive hue delta in [-hue, hue].

    Returns:
      the dict with jittered `rgb`, clipped to [0, 1].
    """
    u = tf.random.stateless_uniform([5], seed=seed)
    rgb = element["rgb"]
    frames = tf.stack(
        [rgb[..., :3], rgb[..., 3:]]
    )  # [2, H, W, 3]: adjust_* then treat each frame alike

    def jitter():
        x = tf.clip_by_value(frames * (1.0 + brightness * (2.0 * u[1] - 1.0)), 0.0, 1.0)
        mean = tf.reduce_mean(
            x, axis=[1, 2], keepdims=True
        )  # per frame and channel, as adjust_contrast
        x = tf.clip_by_value((x - mean) * (1.0 + contrast * (2.0 * u[2] - 1.0)) + mean, 0.0, 1.0)
        # Saturation and hue in one HSV round trip (tf.image.adjust_* would convert twice).
        hsv = tf.image.rgb_to_hsv(x)
        h = tf.math.floormod(hsv[..., 0] + hue * (2.0 * u[4] - 1.0), 1.0)
        sat = tf.clip_by_value(hsv[..., 1] * (1.0 + saturation * (2.0 * u[3] - 1.0)), 0.0, 1.0)
        return tf.clip_by_value(tf.image.hsv_to_rgb(tf.stack([h, sat, hsv[..., 2]], -1)), 0.0, 1.0)

    jittered = tf.cond(u[0] < prob, jitter, lambda: frames)
    out = dict(element)
    out["rgb"] = tf.concat([jittered[0], jittered[1]], axis=-1)
    return out


def flip_horizontal(element: dict) -> dict:
    """Mirrors a pair left-right: images `[:, ::-1]`, `cx' = W - 1 - cx`, flow `u' = -u`.

    Args:
      element: unbatched dict, images [H, W, C].

    Returns:
      the flipped dict.
    """
    out = dict(element)
    width = tf.shape(element["rgb"])[1]
    for key in _IMAGE_KEYS:
        if key in out:
            out[key] = out[key][:, ::-1]
    if "flow_gt" in out:
        out["flow_gt"] = out["flow_gt"] * tf.constant([-1.0, 1.0])
    out["K"] = geometry.flip_intrinsics_horizontal(element["K"], width)
    return out


def random_flip(element: dict, seed: tf.Tensor, prob: float) -> dict:
    """`flip_horizontal` with probability `prob`, drawn from the stateless `seed` [2]."""
    flip = tf.random.stateless_uniform([], seed=seed) < prob
    return tf.cond(flip, lambda: flip_horizontal(element), lambda: dict(element))


def rotate_quarter_turns(batch: dict, k: tf.Tensor) -> dict:
    """Rotates a whole batch by k quarter turns counter-clockwise (`tf.image.rot90`), K and flow
    with it.

    A 192x608 batch turned by 90 or 270 degrees becomes 608x192: all elements still share one shape,
    and the fully convolutional network accepts it (docs/CONVENTIONS.md, 'Sizes').

    Args:
      batch: batched dict, images [B, H, W, C], K [B, 3, 3].
      k: scalar int tensor (taken modulo 4).

    Returns:
      the rotated dict; images [B, W, H, C] for odd k.
    """
    k = tf.math.floormod(tf.cast(k, tf.int32), 4)
    shape = tf.shape(batch["rgb"])
    out = dict(batch)
    for key in _IMAGE_KEYS:
        if key in out:
            out[key] = tf.image.rot90(batch[key], k)
    if "flow_gt" in out:
        # A pixel (x, y) moves to (y, W - 1 - x) per quarter turn, so a displacement (u, v) becomes
        # (v, -u).
        cos = tf.gather(tf.constant([1.0, 0.0, -1.0, 0.0]), k)
        sin = tf.gather(tf.constant([0.0, 1.0, 0.0, -1.0]), k)
        u, v = out["flow_gt"][..., 0:1], out["flow_gt"][..., 1:2]
        out["flow_gt"] = tf.concat([cos * u + sin * v, -sin * u + cos * v], axis=-1)
    out["K"] = geometry.rotate_intrinsics(batch["K"], k, shape[1], shape[2])
    return out


def random_rotation(batch: dict, seed: tf.Tensor, prob: float) -> dict:
    """Rotates the batch with probability `prob`, by 90, 180 or 270 degrees uniformly (stateless
    `seed`)."""
    u = tf.random.stateless_uniform([2], seed=seed)
    k = tf.where(u[0] < prob, 1 + tf.cast(tf.floor(u[1] * 3.0), tf.int32), 0)
    return rotate_quarter_turns(batch, tf.minimum(k, 3))


def to_network_input(element: dict) -> dict:
    """Adds `image` [..., H, W, 2] = (gray I_t, gray I_t+1), ITU-R 601 weights
    (`tf.image.rgb_to_grayscale`)."""
    out = dict(element)
    rgb = element["rgb"]
    out["image"] = tf.concat(
        [tf.image.rgb_to_grayscale(rgb[..., :3]), tf.image.rgb_to_grayscale(rgb[..., 3:])], axis=-1
    )
    return out
