"""Pure TensorFlow geometry shared by the losses, the flow decoder, the data pipeline and the
evaluation.

This module owns the project's conventions (docs/CONVENTIONS.md, 'Geometry') and nothing else: pose
vectors and matrices, back-projection and projection (paper eq. 2), rigid flow, intrinsics under
image transforms. Every function is a pure function of tensors: batch-size agnostic, safe inside
`tf.function`, differentiable where it makes sense. Bilinear sampling lives in `dfpnet_tf.sampling`,
the one module that imports TensorFlow Addons; the cost volume in `dfpnet_tf.correlation`; the
Charbonnier penalty (paper eq. 4) in `dfpnet_tf.losses`.

Conventions:
  * Pixel coordinates are `(x, y)` = (column, row) with pixel centres at integers; `(0, 0)` is the
    centre of the top-left pixel.
  * A pose vector is `(tx, ty, tz, rx, ry, rz)`: a translation and an axis-angle (Rodrigues)
    rotation. `T_{t->s}` maps a point of the target camera to the source camera: `X_s = R X_t + t`.
  * Intrinsics are 3x3 in pixels of the image they belong to, with zero skew.
"""

import tensorflow as tf

# Below this angle (radians) the Rodrigues coefficients are replaced by their Taylor series, whose
# error there is far below float32 precision; it keeps gradients finite at the identity rotation.
_SMALL_ANGLE = 1e-4


def check_last_dims(tensor, name, rank, last_dims, layout):
    """Raises ValueError unless `tensor` has the given static rank and trailing dimensions."""
    shape = tensor.shape
    if shape.rank is not None and shape.rank != rank:
        raise ValueError(f"{name} must have shape {layout}; received shape {shape.as_list()}")
    if shape.rank is None:
        return
    trailing = shape.as_list()[rank - len(last_dims) :]
    for got, want in zip(trailing, last_dims):
        if got is not None and want is not None and got != want:
            raise ValueError(f"{name} must have shape {layout}; received shape {shape.as_list()}")


def _check_intrinsics(K):
    if K.shape.rank is not None and (K.shape.rank < 2 or K.shape.as_list()[-2:] != [3, 3]):
        raise ValueError(
            f"intrinsics K must have shape [..., 3, 3]; received shape {K.shape.as_list()}"
        )


def _skew(v):
    """[B, 3] -> [B, 3, 3] cross-product matrices."""
    x, y, z = tf.unstack(v, axis=-1)
    zero = tf.zeros_like(x)
    return tf.stack(
        [tf.stack([zero, -z, y], -1), tf.stack([z, zero, -x], -1), tf.stack([-y, x, zero], -1)],
        axis=-2,
    )


def pose_vec_to_mat(pose):
    """Converts 6-DoF pose vectors to 4x4 rigid transforms (Rodrigues' formula).

    Args:
      pose: [B, 6] float, `(tx, ty, tz, rx, ry, rz)` with the rotation as an axis-angle vector.

    Returns:
      [B, 4, 4] matrices `[[R, t], [0, 1]]`.
    """
    pose = tf.convert_to_tensor(pose, tf.float32)
    check_last_dims(pose, "pose", 2, [6], "[B, 6]")
    translation, rotvec = pose[:, :3], pose[:, 3:]
    theta_sq = tf.reduce_sum(tf.square(rotvec), axis=-1)
    small = theta_sq < _SMALL_ANGLE**2
    # The safe value keeps the unused branch of tf.where free of 0/0, so its gradient is finite too.
    safe_sq = tf.where(small, tf.ones_like(theta_sq), theta_sq)
    safe_theta = tf.sqrt(safe_sq)
    a = tf.where(small, 1.0 - theta_sq / 6.0, tf.sin(safe_theta) / safe_theta)
    b = tf.where(small, 0.5 - theta_sq / 24.0, (1.0 - tf.cos(safe_theta)) / safe_sq)
    k = _skew(rotvec)
    eye = tf.eye(3, batch_shape=tf.shape(pose)[:1])
    rotation = eye + a[:, None, None] * k + b[:, None, None] * tf.matmul(k, k)
    top = tf.concat([rotation, translation[:, :, None]], axis=-1)
    bottom = tf.tile(tf.constant([[[0.0, 0.0, 0.0, 1.0]]]), [tf.shape(pose)[0], 1, 1])
    return tf.concat([top, bottom], axis=-2)


def mat_to_pose_vec(mat):
    """Converts 4x4 rigid transforms to 6-DoF pose vectors (the inverse of `pose_vec_to_mat`).

    The rotation angle is recovered with atan2, valid for angles in [0, pi); at exactly pi the axis
    is ambiguous and not recovered. Camera motion between video frames is far from that.

    Args:
      mat: [B, 4, 4] rigid transforms.

    Returns:
      [B, 6] pose vectors `(tx, ty, tz, rx, ry, rz)`.
    """
    mat = tf.convert_to_tensor(mat, tf.float32)
    check_last_dims(mat, "pose matrix", 3, [4, 4], "[B, 4, 4]")
    r = mat[:, :3, :3]
    v = tf.stack(
        [r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=-1
    )
    # The 1e-20 keeps the gradient of the square root finite at the identity; it moves sin by <
    # 1e-10.
    sin_theta = 0.5 * tf.sqrt(tf.reduce_sum(tf.square(v), axis=-1) + 1e-20)
    cos_theta = 0.5 * (tf.linalg.trace(r) - 1.0)
    theta = tf.atan2(sin_theta, cos_theta)
    small = theta < _SMALL_ANGLE
    safe_sin = tf.where(small, tf.ones_like(sin_theta), sin_theta)
    factor = tf.where(small, 0.5 + theta**2 / 12.0, 0.5 * theta / safe_sin)
    return tf.concat([mat[:, :3, 3], factor[:, None] * v], axis=-1)


def invert_pose_mat(mat):
    """Inverts rigid transforms: `[R, t]^-1 = [R^T, -R^T t]`.

    Args:
      mat: [B, 4, 4] rigid transforms.

    Returns:
      [B, 4, 4] inverses.
    """
    mat = tf.convert_to_tensor(mat, tf.float32)
    check_last_dims(mat, "pose matrix", 3, [4, 4], "[B, 4, 4]")
    r_t = tf.linalg.matrix_transpose(mat[:, :3, :3])
    t = -tf.matmul(r_t, mat[:, :3, 3:])
    top = tf.concat([r_t, t], axis=-1)
    return tf.concat([top, mat[:, 3:, :]], axis=-2)


def compose_pose_mats(a, b):
    """Composes rigid transforms: the result applies `b` first, then `a`.

    Args:
      a: [B, 4, 4].
      b: [B, 4, 4].

    Returns:
      [B, 4, 4] `a @ b`.
    """
    a = tf.convert_to_tensor(a, tf.float32)
    b = tf.convert_to_tensor(b, tf.float32)
    check_last_dims(a, "pose matrix a", 3, [4, 4], "[B, 4, 4]")
    check_last_dims(b, "pose matrix b", 3, [4, 4], "[B, 4, 4]")
    return tf.matmul(a, b)


def pixel_grid(batch, height, width):
    """Pixel-centre coordinates of an image.

    Args:
      batch: int or scalar tensor B.
      height: int or scalar tensor H.
      width: int or scalar tensor W.

    Returns:
      [B, H, W, 2] float32, `(x, y)` at every pixel.
    """
    xs = tf.range(width, dtype=tf.float32)
    ys = tf.range(height, dtype=tf.float32)
    gx, gy = tf.meshgrid(xs, ys)
    grid = tf.stack([gx, gy], axis=-1)
    return tf.tile(grid[None], [batch, 1, 1, 1])


def _as_batched_intrinsics(K, batch):
    K = tf.convert_to_tensor(K, tf.float32)
    _check_intrinsics(K)
    if K.shape.rank == 2:
        K = tf.tile(K[None], [batch, 1, 1])
    return K


def backproject(depth, K):
    """Lifts every pixel to a 3D point of its camera: `X = D(p) K^-1 p`.

    Args:
      depth: [B, H, W, 1] positive depth.
      K: [B, 3, 3] (or [3, 3], shared) intrinsics of the depth map's image.

    Returns:
      [B, H, W, 3] camera-frame points.
    """
    depth = tf.convert_to_tensor(depth, tf.float32)
    check_last_dims(depth, "depth", 4, [1], "[B, H, W, 1]")
    shape = tf.shape(depth)
    K = _as_batched_intrinsics(K, shape[0])
    grid = pixel_grid(shape[0], shape[1], shape[2])
    homogeneous = tf.concat([grid, tf.ones_like(grid[..., :1])], axis=-1)
    rays = tf.einsum("bij,bhwj->bhwi", tf.linalg.inv(K), homogeneous)
    return rays * depth


def transform_points(points, T):
    """Applies rigid transforms to point maps: `X' = R X + t`.

    Args:
      points: [B, H, W, 3].
      T: [B, 4, 4].

    Returns:
      [B, H, W, 3].
    """
    points = tf.convert_to_tensor(points, tf.float32)
    T = tf.convert_to_tensor(T, tf.float32)
    check_last_dims(points, "points", 4, [3], "[B, H, W, 3]")
    check_last_dims(T, "pose matrix", 3, [4, 4], "[B, 4, 4]")
    rotated = tf.einsum("bij,bhwj->bhwi", T[:, :3, :3], points)
    return rotated + T[:, None, None, :3, 3]


def project(points, K):
    """Projects camera-frame points with a pinhole camera.

    Points at or behind the camera (z <= 1e-6) get their z clamped for the division; callers mask
    them with the returned z.

    Args:
      points: [B, H, W, 3].
      K: [B, 3, 3] (or [3, 3]).

    Returns:
      pixels: [B, H, W, 2] `(x, y)`.
      z: [B, H, W, 1] depth of each point in this camera.
    """
    points = tf.convert_to_tensor(points, tf.float32)
    check_last_dims(points, "points", 4, [3], "[B, H, W, 3]")
    K = _as_batched_intrinsics(K, tf.shape(points)[0])
    image_plane = tf.einsum("bij,bhwj->bhwi", K, points)
    z = image_plane[..., 2:]
    pixels = image_plane[..., :2] / tf.maximum(z, 1e-6)
    return pixels, z


def source_coords(depth, T, K):
    """Paper eq. 2: where each target pixel lands in the source view, `p_s ~ K T D(p_t) K^-1 p_t`.

    Args:
      depth: [B, H, W, 1] target depth D_t.
      T: [B, 4, 4] `T_{t->s}`.
      K: [B, 3, 3] (or [3, 3]) intrinsics, shared by both views.

    Returns:
      pixels: [B, H, W, 2] `(x, y)` in the source image.
      z: [B, H, W, 1] depth of the point in the source camera (<= 0: behind it).
    """
    points = transform_points(backproject(depth, K), T)
    return project(points, K)


def rigid_flow(depth, T, K):
    """Optical flow induced by camera motion over a static scene.

    Args:
      depth: [B, H, W, 1] target depth.
      T: [B, 4, 4] `T_{t->s}`.
      K: [B, 3, 3] (or [3, 3]).

    Returns:
      [B, H, W, 2] flow `(u, v)` in pixels, from target to source.
    """
    pixels, _ = source_coords(depth, T, K)
    shape = tf.shape(depth)
    return pixels - pixel_grid(shape[0], shape[1], shape[2])


def _unpack(K):
    K = tf.convert_to_tensor(K, tf.float32)
    _check_intrinsics(K)
    return K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]


def _pack(fx, fy, cx, cy):
    zero = tf.zeros_like(fx)
    one = tf.ones_like(fx)
    rows = [
        tf.stack([fx, zero, cx], -1),
        tf.stack([zero, fy, cy], -1),
        tf.stack([zero, zero, one], -1),
    ]
    return tf.stack(rows, axis=-2)


def resize_intrinsics(K, in_hw, out_hw):
    """Intrinsics of an image resized from `in_hw` to `out_hw`.

    The mapping matches `tf.image.resize` (half-pixel centres): `x' = (x + 0.5) * s - 0.5`.

    Args:
      K: [..., 3, 3].
      in_hw: (height, width) before resizing.
      out_hw: (height, width) after resizing.

    Returns:
      [..., 3, 3].
    """
    fx, fy, cx, cy = _unpack(K)
    sy = tf.cast(out_hw[0], tf.float32) / tf.cast(in_hw[0], tf.float32)
    sx = tf.cast(out_hw[1], tf.float32) / tf.cast(in_hw[1], tf.float32)
    return _pack(fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5)


def crop_intrinsics(K, top, left):
    """Intrinsics of `image[top:, left:]` (a crop keeps the focal lengths and moves the principal
    point).

    Args:
      K: [..., 3, 3].
      top: first row kept.
      left: first column kept.

    Returns:
      [..., 3, 3].
    """
    fx, fy, cx, cy = _unpack(K)
    return _pack(fx, fy, cx - tf.cast(left, tf.float32), cy - tf.cast(top, tf.float32))


def flip_intrinsics_horizontal(K, width):
    """Intrinsics of `image[:, ::-1]`.

    The flipped image is the view of the mirrored scene `(-X, Y, Z)`: `x' = W - 1 - x`, so
    `cx' = W - 1 - cx` with the focal lengths kept.

    Args:
      K: [..., 3, 3].
      width: image width W.

    Returns:
      [..., 3, 3].
    """
    fx, fy, cx, cy = _unpack(K)
    return _pack(fx, fy, tf.cast(width, tf.float32) - 1.0 - cx, cy)


def rotate_intrinsics(K, k, height, width):
    """Intrinsics of `tf.image.rot90(image, k)` (k quarter turns counter-clockwise).

    The rotated image is the view of a camera rolled about its optical axis, so the focal lengths
    swap for odd k. With W, H the size BEFORE rotation:
      k = 1: x' = y,         y' = W - 1 - x
      k = 2: x' = W - 1 - x, y' = H - 1 - y
      k = 3: x' = H - 1 - y, y' = x

    Args:
      K: [..., 3, 3].
      k: int or int tensor; taken modulo 4.
      height: image height H before rotation.
      width: image width W before rotation.

    Returns:
      [..., 3, 3].
    """
    fx, fy, cx, cy = _unpack(K)
    h = tf.cast(height, tf.float32)
    w = tf.cast(width, tf.float32)
    candidates = tf.stack(
        [
            _pack(fx, fy, cx, cy),
            _pack(fy, fx, cy, w - 1.0 - cx),
            _pack(fx, fy, w - 1.0 - cx, h - 1.0 - cy),
            _pack(fy, fx, h - 1.0 - cy, cx),
        ],
        axis=0,
    )
    return tf.gather(candidates, tf.math.floormod(tf.cast(k, tf.int32), 4), axis=0)
