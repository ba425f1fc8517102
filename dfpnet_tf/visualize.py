"""Pictures of DFPNet outputs, drawn with OpenCV: depth colour maps, the flow colour wheel, occlusion, trajectory.

All functions take numpy arrays and return uint8 BGR (or gray) images ready for `cv2.imwrite`; nothing
here imports TensorFlow.

- Depth is shown as inverse depth (near = bright), normalised per image between its minimum and 95th
  percentile (monodepth2's choice: a few very near pixels do not wash the picture out), through
  `cv2.applyColorMap` with `COLORMAP_MAGMA`.
- Flow uses the HSV colour wheel of `cv2.cartToPolar`: hue = direction of (u, v) with y pointing down
  (0 degrees = moving right = red, 90 = down, 180 = left, 270 = up), saturation = magnitude /
  `max_magnitude` (white = still, as in the Middlebury wheel), value = 255.
- The trajectory is the camera centres seen from above: x (right) across, z (forward) up the picture.
"""
import cv2
import numpy as np

DEPTH_COLORMAP = cv2.COLORMAP_MAGMA
DEPTH_UPPER_PERCENTILE = 95.0


def _check_map(array, channels, what):
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[-1] == 1 and channels == 1:
        array = array[..., 0]
    expected = (2,) if channels == 1 else (3,)
    if array.ndim not in expected or (channels > 1 and array.shape[-1] != channels) or 0 in array.shape:
        layout = "[H, W] or [H, W, 1]" if channels == 1 else f"[H, W, {channels}]"
        raise ValueError(f"{what} must have shape {layout} with H, W > 0; received {array.shape}")
    return array.astype(np.float32)


def colorize_depth(depth):
    """Colour-mapped inverse depth.

    Args:
      depth: [H, W] or [H, W, 1] positive depth.

    Returns:
      uint8 [H, W, 3] BGR.
    """
    depth = _check_map(depth, 1, "depth")
    if not np.all(np.isfinite(depth)) or np.any(depth <= 0):
        raise ValueError("depth must be finite and positive everywhere")
    inverse = 1.0 / depth
    low = float(inverse.min())
    high = float(np.percentile(inverse, DEPTH_UPPER_PERCENTILE))
    normalised = np.clip((inverse - low) / max(high - low, 1e-12), 0.0, 1.0)
    return cv2.applyColorMap(np.round(normalised * 255.0).astype(np.uint8), DEPTH_COLORMAP)


def flow_to_color(flow, max_magnitude=None):
    """Flow as the HSV colour wheel (module docstring).

    Args:
      flow: [H, W, 2] (u, v) pixels.
      max_magnitude: magnitude shown fully saturated; defaults to the field's maximum (a still field
        is white).

    Returns:
      uint8 [H, W, 3] BGR.
    """
    flow = _check_map(flow, 2, "flow")
    magnitude, angle = cv2.cartToPolar(flow[..., 0], flow[..., 1], angleInDegrees=True)
    if max_magnitude is None:
        max_magnitude = float(magnitude.max())
    saturation = np.clip(magnitude / max(float(max_magnitude), 1e-12), 0.0, 1.0)
    hsv = np.empty(flow.shape[:2] + (3,), np.uint8)
    # OpenCV's 8-bit hue runs over [0, 180): half a degree per step.
    hsv[..., 0] = np.round(angle / 2.0).astype(np.int32) % 180
    hsv[..., 1] = np.round(saturation * 255.0).astype(np.uint8)
    hsv[..., 2] = 255
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def occlusion_to_image(occlusion):
    """Occlusion probability as a gray image, 255 = occluded (the synthetic dataset's convention).

    Args:
      occlusion: [H, W] or [H, W, 1] in [0, 1].

    Returns:
      uint8 [H, W].
    """
    occlusion = _check_map(occlusion, 1, "occlusion")
    return np.round(np.clip(occlusion, 0.0, 1.0) * 255.0).astype(np.uint8)


def draw_trajectory(positions, size=512, margin=32):
    """Top-down plot of camera centres: x across (right = right), z up the picture (forward = up).

    Args:
      positions: [N, 3] camera centres in world coordinates (N >= 1).
      size: side of the square picture in pixels.
      margin: border left free around the path.

    Returns:
      uint8 [size, size, 3] BGR: white background, gray axes through the origin, the path in blue, the
      start as a green dot and the end as a red dot, the extent written in the corner.
    """
    positions = np.asarray(positions, np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3 or positions.shape[0] == 0:
        raise ValueError(f"positions must have shape [N, 3] with N >= 1; received {positions.shape}")
    if not np.all(np.isfinite(positions)):
        raise ValueError("positions hold non-finite values")
    if size <= 2 * margin:
        raise ValueError(f"size {size} must exceed twice the margin {margin}")
    plane = positions[:, [0, 2]]  # (x, z)
    low = np.minimum(plane.min(axis=0), 0.0)
    high = np.maximum(plane.max(axis=0), 0.0)
    # One scale for both axes keeps the path's shape; a still camera still gets a finite scale.
    extent = max(float((high - low).max()), 1e-9)
    scale = (size - 2 * margin) / extent
    centre = (low + high) / 2.0

    def to_pixels(points):
        columns = (points[:, 0] - centre[0]) * scale + size / 2.0
        rows = size / 2.0 - (points[:, 1] - centre[1]) * scale
        return np.round(np.stack([columns, rows], axis=-1)).astype(np.int32)

    canvas = np.full((size, size, 3), 255, np.uint8)
    origin = to_pixels(np.zeros((1, 2)))[0]
    cv2.line(canvas, (0, int(origin[1])), (size - 1, int(origin[1])), (200, 200, 200), 1)
    cv2.line(canvas, (int(origin[0]), 0), (int(origin[0]), size - 1), (200, 200, 200), 1)
    path = to_pixels(plane)
    cv2.polylines(canvas, [path.reshape(-1, 1, 2)], False, (255, 0, 0), 2, cv2.LINE_AA)
    cv2.circle(canvas, tuple(int(v) for v in path[0]), 5, (0, 160, 0), -1)
    cv2.circle(canvas, tuple(int(v) for v in path[-1]), 5, (0, 0, 255), -1)
    label = f"x right, z up; extent {extent:.3g} (model units), {len(plane)} frames"
    cv2.putText(canvas, label, (8, size - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    return canvas
