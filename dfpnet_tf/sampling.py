"""Bilinear sampling and flow warping: the project's only import of TensorFlow Addons.

TF Addons is end of life and does not import with TF >= 2.16 (docs/CONVENTIONS.md, 'The stack'), so
it is confined to this adapter: moving to a newer TensorFlow means rewriting these two functions and
nothing else. The adapter also owns the conversion between the project's flow convention,
`(u, v) = (dx, dy)` added to the pixel position, and `tfa.image.dense_image_warp`'s, `(dy, dx)`
subtracted from it.
"""

import warnings

import tensorflow as tf

with warnings.catch_warnings():
    # TF Addons warns of its end of life on every import; docs/CONVENTIONS.md, 'The stack', says why
    # it stays.
    warnings.simplefilter("ignore", UserWarning)
    import tensorflow_addons as tfa

from dfpnet_tf import geometry


def _inside(coords, height, width):
    """[B, h, w, 2] (x, y) -> [B, h, w, 1] float32, 1 where the sample lies within the pixel
    centres."""
    x, y = coords[..., 0], coords[..., 1]
    w = tf.cast(width, tf.float32) - 1.0
    h = tf.cast(height, tf.float32) - 1.0
    inside = (x >= 0.0) & (x <= w) & (y >= 0.0) & (y <= h)
    return tf.cast(inside, tf.float32)[..., None]


def _finite_or(tensor, fallback):
    """Replaces non-finite entries: TF Addons casts coordinates to gather indices, and a NaN becomes
    an out-of-range index that crashes the op instead of giving a value the caller could mask."""
    return tf.where(tf.math.is_finite(tensor), tensor, tf.cast(fallback, tensor.dtype))


def _check(tensor, name, rank, last, layout):
    shape = tensor.shape
    if shape.rank is not None and (
        shape.rank != rank or (last is not None and shape[-1] not in (None, last))
    ):
        raise ValueError(f"{name} must have shape {layout}; received shape {shape.as_list()}")


def bilinear_sample(image, coords):
    """Samples an image bilinearly at continuous pixel coordinates.

    Samples outside the image take the value of the nearest border pixel and are flagged invalid.

    Args:
      image: [B, H, W, C] float.
      coords: [B, h, w, 2] `(x, y)` pixel coordinates into `image`.

    Returns:
      values: [B, h, w, C] sampled values.
      valid: [B, h, w, 1] float32, 1 where `0 <= x <= W - 1` and `0 <= y <= H - 1` (0 where a
        coordinate is not finite).
    """
    image = tf.convert_to_tensor(image, tf.float32)
    coords = tf.convert_to_tensor(coords, tf.float32)
    _check(image, "image", 4, None, "[B, H, W, C]")
    _check(coords, "coords", 4, 2, "[B, h, w, 2]")
    coords = _finite_or(coords, -1.0)  # outside the image, so flagged invalid
    image_shape = tf.shape(image)
    coords_shape = tf.shape(coords)
    queries = tf.reshape(coords, [coords_shape[0], -1, 2])
    values = tfa.image.interpolate_bilinear(image, queries, indexing="xy")
    values = tf.reshape(values, tf.concat([coords_shape[:3], image_shape[3:]], axis=0))
    return values, _inside(coords, image_shape[1], image_shape[2])


def warp_with_flow(image, flow, left=None):
    """Backward warping by a flow field: `out(p) = image(p + flow(p))`.

    With the forward flow F_{t->t+1}, `warp_with_flow(I_{t+1}, F)` reconstructs I_t.

    Args:
      image: [B, H, W, C] float.
      flow: [B, H, W, 2] `(u, v)` in pixels.
      left: None, or the column of `image` where the flow's pixel grid begins (a scalar, may be
        fractional): the flow is then that of a window `image[:, :, left:left + w]` of a wider
        frame, `out(p) = image(p + (left, 0) + flow(p))`, and a pixel whose flow leaves the window
        but not the frame is still sampled and valid.

    Returns:
      warped: [B, H, w, C].
      valid: [B, H, w, 1] float32, 1 where the sample lies inside `image` (0 where the flow is
        not finite).
    """
    image = tf.convert_to_tensor(image, tf.float32)
    flow = tf.convert_to_tensor(flow, tf.float32)
    _check(image, "image", 4, None, "[B, H, W, C]")
    _check(flow, "flow", 4, 2, "[B, H, W, 2]")
    finite = tf.cast(tf.reduce_all(tf.math.is_finite(flow), axis=-1, keepdims=True), tf.float32)
    flow = _finite_or(flow, 0.0)
    if left is not None:
        shape = tf.shape(flow)
        shift = tf.stack([tf.cast(left, tf.float32), 0.0])
        coords = geometry.pixel_grid(shape[0], shape[1], shape[2]) + shift + flow
        warped, valid = bilinear_sample(image, coords)
        return warped, valid * finite
    # dense_image_warp computes image(p - f) with f = (dy, dx).
    warped = tfa.image.dense_image_warp(image, -flow[..., ::-1])
    image_shape = tf.shape(image)
    return warped, _flow_inside(flow, image_shape[1], image_shape[2]) * finite


def _flow_inside(flow, height, width):
    shape = tf.shape(flow)
    return _inside(geometry.pixel_grid(shape[0], shape[1], shape[2]) + flow, height, width)


def flow_inside(flow, left=None, frame_width=None):
    """Where a flow lands inside the frame it points into: the border part of `warp_with_flow`'s
    `valid`.

    Args:
      flow: [B, H, W, 2] `(u, v)` in pixels, into a frame of the same size.
      left, frame_width: None, or (as `warp_with_flow`'s `left`) the flow is that of a window
        starting at column `left` of a frame `frame_width` columns wide, into which it points.

    Returns:
      [B, H, W, 1] float32, 1 where `p + flow(p)` (`p + (left, 0) + flow(p)`) lies within the
      frame's pixel centres (0 where it is not finite).
    """
    flow = tf.convert_to_tensor(flow, tf.float32)
    _check(flow, "flow", 4, 2, "[B, H, W, 2]")
    finite = tf.cast(tf.reduce_all(tf.math.is_finite(flow), axis=-1, keepdims=True), tf.float32)
    flow = _finite_or(flow, 0.0)
    shape = tf.shape(flow)
    if left is None:
        return _flow_inside(flow, shape[1], shape[2]) * finite
    shift = tf.stack([tf.cast(left, tf.float32), 0.0])
    return _flow_inside(flow + shift, shape[1], frame_width) * finite
