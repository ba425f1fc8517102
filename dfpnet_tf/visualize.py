"""Pictures of DFPNet outputs, drawn with OpenCV: depth colour maps, the flow colour wheel,
occlusion, trajectory.

All functions take numpy arrays and return uint8 BGR (or gray) images ready for `cv2.imwrite`;
nothing here imports TensorFlow.

- Depth is shown as inverse depth (near = bright), normalised per image between its minimum and 95th
  percentile (monodepth2's choice: a few very near pixels do not wash the picture out), through
  `cv2.applyColorMap` with `COLORMAP_MAGMA`.
- Flow uses the Middlebury colour coding of Baker et al. (ICCV 2007, Scharstein's `colorcode.cpp`),
  the coding of the KITTI and Sintel tools and most papers: a wheel of 55 hues in six ramps
  (red-yellow 15, yellow-green 6, green-cyan 4, cyan-blue 11, blue-magenta 13, magenta-red 6),
  indexed by `atan2(-v, -u)` and interpolated linearly between neighbours, so that with y pointing
  down flow to the right is red, down is yellow, left is cyan-blue and up is blue-violet. The
  magnitude, divided by `max_magnitude` (by default the field's largest known magnitude), fades the
  colour to white at zero; beyond 1 the colour is darkened to 75 %. Unknown flow (NaN, or above 1e9
  as Middlebury marks it) is black.
- Occlusion is the network's soft probability p as gray `round(255 p)` (white = occluded), not a
  binary mask.
- The trajectory is the camera centres seen from above: x (right) across, z (forward) up the
  picture.
"""

import cv2
import numpy as np

from dfpnet_tf import formats

DEPTH_COLORMAP = cv2.COLORMAP_MAGMA
DEPTH_UPPER_PERCENTILE = 95.0
# Hues per ramp of the Middlebury wheel, in wheel order; the ramps go red -> yellow -> green -> cyan
# -> blue -> magenta -> red, each changing one RGB channel (more hues where the eye tells more
# shades apart).
FLOW_WHEEL_RAMPS = (15, 6, 4, 11, 13, 6)
# Outside the magnitude range the Middlebury coding keeps the hue and dims it.
_OUT_OF_RANGE_DIMMING = 0.75


def _check_map(array, channels, what):
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[-1] == 1 and channels == 1:
        array = array[..., 0]
    expected = (2,) if channels == 1 else (3,)
    if (
        array.ndim not in expected
        or (channels > 1 and array.shape[-1] != channels)
        or 0 in array.shape
    ):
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


def flow_color_wheel():
    """The 55 RGB hues of the Middlebury flow colour wheel (module docstring), in wheel order.

    Returns:
      uint8 [55, 3] RGB; row 0 is red, and the ramps follow `FLOW_WHEEL_RAMPS`.
    """
    # (channel that changes, whether it rises from 0 or falls from 255) per ramp; the other channels
    # hold.
    changes = ((1, True), (0, False), (2, True), (1, False), (0, True), (2, False))
    colour = np.array([255, 0, 0])
    rows = []
    for length, (channel, rising) in zip(FLOW_WHEEL_RAMPS, changes):
        steps = np.floor(255.0 * np.arange(length) / length)
        ramp = np.tile(colour, (length, 1))
        ramp[:, channel] = steps if rising else 255 - steps
        rows.append(ramp)
        colour = ramp[-1].copy()
        colour[channel] = 255 if rising else 0
    return np.concatenate(rows).astype(np.uint8)


def flow_to_color(flow, max_magnitude=None):
    """Flow in the Middlebury colour coding (module docstring).

    Args:
      flow: [H, W, 2] (u, v) pixels; NaN or |value| > 1e9 marks unknown flow.
      max_magnitude: magnitude shown at full colour; defaults to the largest magnitude of the known
        flow (1 for a still field, which is then white).

    Returns:
      uint8 [H, W, 3] BGR.
    """
    flow = _check_map(flow, 2, "flow").astype(np.float64)
    known = formats.known_flow_mask(flow)
    u = np.where(known, flow[..., 0], 0.0)
    v = np.where(known, flow[..., 1], 0.0)
    radius = np.hypot(u, v)
    if max_magnitude is None:
        max_magnitude = float(radius.max()) or 1.0
    if not max_magnitude > 0:
        raise ValueError(f"max_magnitude must be positive; received {max_magnitude}")
    radius = radius / max_magnitude
    wheel = flow_color_wheel().astype(np.float64) / 255.0
    hues = wheel.shape[0]
    # atan2(-v, -u) / pi runs over [-1, 1]: -1 and 1 (flow to the right) both land on red.
    position = (np.arctan2(-v, -u) / np.pi + 1.0) / 2.0 * (hues - 1)
    lower = np.floor(position).astype(np.int64)
    upper = (lower + 1) % hues
    weight = (position - lower)[..., None]
    colour = (1.0 - weight) * wheel[lower] + weight * wheel[upper]
    inside = (radius <= 1.0)[..., None]
    colour = np.where(
        inside, 1.0 - radius[..., None] * (1.0 - colour), colour * _OUT_OF_RANGE_DIMMING
    )
    rgb = np.floor(255.0 * colour).astype(np.uint8)
    rgb[~known] = 0
    return np.ascontiguousarray(rgb[..., ::-1])


def occlusion_to_image(occlusion):
    """The soft occlusion map as a gray image: `round(255 p)` for the probability p in [0, 1].

    The network's occlusion is a probability, not a decision, so the picture is graded: 0 = surely
    visible in frame t + 1, 255 = surely occluded, 128 = p of 0.5. Values outside [0, 1] are
    clipped.

    Args:
      occlusion: [H, W] or [H, W, 1] occlusion probability.

    Returns:
      uint8 [H, W]; p = value / 255 (to 1/510).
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
      uint8 [size, size, 3] BGR: white background, gray axes through the origin, the path in blue,
      the start as a green dot and the end as a red dot, the extent written in the corner.
    """
    positions = np.asarray(positions, np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3 or positions.shape[0] == 0:
        raise ValueError(
            f"positions must have shape [N, 3] with N >= 1; received {positions.shape}"
        )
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
    cv2.putText(
        canvas, label, (8, size - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA
    )
    return canvas
