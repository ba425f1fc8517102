"""Metric scale of a monocular depth map from the known height of its camera above a flat ground.

A depth map learned from video is known up to one factor. If the camera sits `H_m` metres above a
flat road, that factor follows from the prediction alone: back-project the lower part of the image
(where the road is), fit the ground plane robustly, and measure the distance `d` from the camera
centre to it in the prediction's units; `s = H_m / d` brings the depth (and the translation of the
pose that shares its scale through view synthesis) to metres. No ground truth is used.

Camera frame of docs/CONVENTIONS.md, 'Conventions': x right, y down, z forward, so the ground lies
below the camera, on the side of positive y. Pure numpy: the fit runs on one [H, W] map and its 3x3
K.

The fit (`GroundPlaneConfig` holds every number):

- points: the bottom `rows` of the image (default 40 %), within a central band of `columns` of its
  width (default the whole width), with a finite positive depth; at most `max_points` of them, drawn
  with the fixed `seed`;
- RANSAC over `iterations` planes through 3 points, counted on at most `score_points` of them, with
  only ground-like planes as hypotheses: the normal within `max_tilt_deg` of the camera's down axis,
  and the plane below the camera (so a building face or a car side, however large, is never the
  winner); a point is an inlier when its distance to the plane is below `threshold` times the
  plane's distance to the camera. For a point on the ground that is a bound on its relative depth
  error (a depth error `e * Z` along a ray that meets the plane moves the point off it by `e * H`,
  at every distance), so one threshold serves every scale and every range;
- a total-least-squares refit on the inliers of the best hypothesis, repeated `refits` times with
  the inliers of the refitted plane.

A fit that cannot find the ground raises `GroundPlaneError` (a `ValueError`) saying what it found:
too few valid points, no ground-like plane among the hypotheses, too small an inlier share, a plane
through the camera, or a refit that leaves the ground-like range.
"""

import dataclasses
from typing import Sequence, Tuple

import numpy as np


class GroundPlaneError(ValueError):
    """No ground plane could be fitted to a depth map (the message says what was found instead)."""


@dataclasses.dataclass(frozen=True)
class GroundPlaneConfig:
    """How the ground plane is fitted (module docstring).

    Attributes:
        rows: fraction of the image height, from the bottom, whose pixels may be ground.
        columns: fraction of the image width, centred, whose pixels may be ground (1.0 = every
            column).
        iterations: RANSAC hypotheses (planes through 3 sampled points).
        threshold: inlier distance to the plane, as a fraction of the plane's distance to the
            camera.
        min_points: fewest valid points to attempt a fit.
        min_inlier_share: fewest inliers of the final plane, as a share of the valid points.
        max_tilt_deg: largest angle between the plane's normal and the camera's down axis (+y).
        refits: least-squares refits on the inliers after RANSAC.
        max_points: the most points used (a random subset with `seed` beyond it), bounding the cost.
        score_points: the most points the hypotheses are counted on (a random subset of those used;
            the refits use them all): counting every hypothesis on every point is most of the cost
            of a fit.
        seed: the random generator's seed: one depth map always gives the same fit.
    """

    rows: float = 0.4
    columns: float = 1.0
    iterations: int = 200
    threshold: float = 0.05
    min_points: int = 50
    min_inlier_share: float = 0.2
    max_tilt_deg: float = 15.0
    refits: int = 2
    max_points: int = 20000
    score_points: int = 2000
    seed: int = 0

    def __post_init__(self):
        for name in ("rows", "columns", "threshold", "min_inlier_share"):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0 < value <= 1):
                raise ValueError(
                    f"GroundPlaneConfig.{name} is {value}; expected a fraction in (0, 1]"
                )
        if not 0 < self.max_tilt_deg < 90:
            raise ValueError(
                f"GroundPlaneConfig.max_tilt_deg is {self.max_tilt_deg}; expected an angle in (0, 90)"
            )
        lowest_values = (
            ("iterations", 1),
            ("min_points", 3),
            ("refits", 0),
            ("max_points", 3),
            ("score_points", 3),
        )
        for name, lowest in lowest_values:
            if int(getattr(self, name)) < lowest:
                raise ValueError(
                    f"GroundPlaneConfig.{name} is {getattr(self, name)}; expected >= {lowest}"
                )


@dataclasses.dataclass
class GroundPlaneFit:
    """A fitted ground plane `normal . X = distance` and the metric scale it gives.

    Attributes:
        scale: `camera_height_m / distance`: multiply the depth (and the pose translations) by it
            for metres.
        distance: the camera centre's distance to the plane, in the depth map's units.
        normal: [3] unit normal, pointing from the camera towards the ground (positive y component).
        tilt_deg: angle between `normal` and the camera's down axis (+y): the camera's pitch and
            roll to the road.
        inlier_share: inliers of the final plane over the valid points.
        num_points: valid points the fit used.
    """

    scale: float
    distance: float
    normal: np.ndarray
    tilt_deg: float
    inlier_share: float
    num_points: int


def intrinsics_for_size(
    K: np.ndarray, from_hw: Tuple[int, int], to_hw: Tuple[int, int]
) -> np.ndarray:
    """K of an image resized from `from_hw` to `to_hw` (half-pixel centres, as `cv2.resize` and
    `tf.image.resize`).

    The numpy counterpart of `dfpnet_tf.geometry.resize_intrinsics`, for callers that do not
    load TensorFlow:
    `x' = (x + 0.5) * s - 0.5` per axis.

    Args:
        K: [3, 3] intrinsics in pixels of the `from_hw` image.
        from_hw: (height, width) K belongs to.
        to_hw: (height, width) of the resized image.

    Returns:
        [3, 3] float64.
    """
    K = _check_intrinsics(K)
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    resized = K.copy()
    resized[0, 0], resized[0, 1], resized[0, 2] = (
        K[0, 0] * sx,
        K[0, 1] * sx,
        (K[0, 2] + 0.5) * sx - 0.5,
    )
    resized[1, 1], resized[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return resized


def _check_intrinsics(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"intrinsics have shape {K.shape}; expected a finite [3, 3] matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(
            f"intrinsics {K.tolist()} are not a pinhole K (fx, fy > 0, last row 0 0 1)"
        )
    return K


def ground_points(
    depth: np.ndarray, K: np.ndarray, rows: float = 0.4, columns: float = 1.0
) -> np.ndarray:
    """Back-projects the lower band of a depth map to 3-D camera points (x right, y down, z
    forward).

    Args:
        depth: [H, W] depth (any scale); non-finite or non-positive pixels are left out.
        K: [3, 3] intrinsics in pixels of `depth`.
        rows: fraction of the height, from the bottom.
        columns: fraction of the width, centred.

    Returns:
        [P, 3] float64 points `depth * K^-1 [u, v, 1]` of the valid pixels of the band.
    """
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise ValueError(f"depth has shape {depth.shape}; expected [H, W] or [H, W, 1]")
    K = _check_intrinsics(K)
    height, width = depth.shape
    top = height - max(1, int(round(rows * height)))
    band = max(1, int(round(columns * width)))
    left = (width - band) // 2
    v, u = np.mgrid[top:height, left : left + band].astype(np.float64)
    z = depth[top:, left : left + band].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    pixels = np.stack([u[valid], v[valid], np.ones(int(valid.sum()))], axis=-1)
    return (pixels @ np.linalg.inv(K).T) * z[valid][:, None]


def _oriented(normal: np.ndarray, offset: float) -> Tuple[np.ndarray, float]:
    """The plane `normal . X = offset` with the normal pointing to positive y (towards the
    ground)."""
    return (-normal, -offset) if normal[1] < 0 else (normal, offset)


def _planes_through(
    a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The planes through triples of points, normals towards positive y.

    Args:
        a, b, c: [N, 3] the triples' points.

    Returns:
        normals [N, 3] (unit), offsets [N] (`normal . X = offset`), and [N] bool: False where a
        triple is (nearly) collinear or repeats a point, so that it spans no plane.
    """
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    scale = np.maximum(np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - a, axis=1), 1e-300)
    spans = norms > 1e-9 * scale
    normals = normals / np.where(spans, norms, 1.0)[:, None]
    normals *= np.where(normals[:, 1] < 0, -1.0, 1.0)[:, None]
    return normals, np.einsum("ij,ij->i", normals, a), spans


def _least_squares_plane(points: np.ndarray) -> Tuple[np.ndarray, float]:
    """Total least squares: the normal is the direction of least spread of the centred points."""
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[-1]
    return _oriented(normal, float(normal @ centroid))


def _is_ground_like(normals: np.ndarray, offsets, min_cos_tilt: float):
    """Whether planes ([..., 3] normals towards +y, [...] offsets) are ground below the camera;
    [...] bool."""
    # offset > 0: the camera centre (the origin) lies on the side the normal points away from, i.e.
    # above.
    return np.logical_and(normals[..., 1] >= min_cos_tilt, np.asarray(offsets) > 0)


def fit_ground_plane(
    points: np.ndarray,
    camera_height_m: float,
    config: GroundPlaneConfig = GroundPlaneConfig(),
    name: str = "depth map",
) -> GroundPlaneFit:
    """Fits the ground plane to camera points and returns the scale that puts the camera at
    `camera_height_m`.

    Args:
        points: [P, 3] camera points (x right, y down, z forward), e.g. from `ground_points`.
        camera_height_m: the camera's height above the ground in metres.
        config: the fit's numbers.
        name: how errors refer to the depth map.

    Returns:
        `GroundPlaneFit`.

    Raises:
        GroundPlaneError: too few points, or no ground-like plane (module docstring), named in the
            message.
    """
    points = _checked_points(points, camera_height_m, config, name)
    # One generator, drawn from in a fixed order (subset, triples, scored subset): one map, one fit.
    rng = np.random.default_rng(config.seed)
    if points.shape[0] > config.max_points:
        points = points[rng.choice(points.shape[0], config.max_points, replace=False)]
    min_cos_tilt = float(np.cos(np.deg2rad(config.max_tilt_deg)))
    normal, offset, hypotheses = _best_hypothesis(points, rng, config, min_cos_tilt, name)
    normal, offset = _refit(points, normal, offset, config)
    share = float(np.mean(np.abs(points @ normal - offset) < config.threshold * offset))
    tilt = float(np.degrees(np.arccos(np.clip(normal[1], -1.0, 1.0))))
    _check_ground(points, normal, offset, share, tilt, hypotheses, min_cos_tilt, config, name)
    return GroundPlaneFit(
        scale=float(camera_height_m / offset),
        distance=float(offset),
        normal=normal,
        tilt_deg=tilt,
        inlier_share=share,
        num_points=int(points.shape[0]),
    )


def _checked_points(
    points: np.ndarray, camera_height_m: float, config: GroundPlaneConfig, name: str
) -> np.ndarray:
    """`points` as float64 [P, 3] after checking the height (ValueError), the shape (ValueError) and
    that there are at least `config.min_points` of them (GroundPlaneError)."""
    if not (np.isfinite(camera_height_m) and camera_height_m > 0):
        raise ValueError(f"camera height {camera_height_m} m is not a positive number of metres")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name}: points have shape {points.shape}; expected [P, 3]")
    if points.shape[0] < config.min_points:
        raise GroundPlaneError(
            f"{name}: {points.shape[0]} valid point(s) in the bottom {config.rows:.0%} of the "
            f"image; expected at least {config.min_points} to fit the ground plane"
        )
    return points


def _best_hypothesis(
    points: np.ndarray,
    rng: np.random.Generator,
    config: GroundPlaneConfig,
    min_cos_tilt: float,
    name: str,
) -> Tuple[np.ndarray, float, int]:
    """RANSAC: the ground-like plane through 3 points with the most inliers among the scored points.

    Returns its normal and offset and the number of ground-like hypotheses; GroundPlaneError when
    there is none.
    """
    # All hypotheses at once: one [P, N] residual product instead of N passes over the points.
    triples = points[rng.integers(0, points.shape[0], size=(config.iterations, 3))]
    normals, offsets, spans = _planes_through(triples[:, 0], triples[:, 1], triples[:, 2])
    ground_like = spans & _is_ground_like(normals, offsets, min_cos_tilt)
    normals, offsets = normals[ground_like], offsets[ground_like]
    hypotheses = int(offsets.size)
    if hypotheses == 0:
        raise GroundPlaneError(
            f"{name}: none of {config.iterations} planes through 3 of its {points.shape[0]} lower points lies below "
            f"the camera with a normal within {config.max_tilt_deg:g} degrees of the down axis (+y); expected a "
            "ground plane in the bottom of the image"
        )

    scored = (
        points[: config.score_points]
        if points.shape[0] <= config.score_points
        else points[rng.choice(points.shape[0], config.score_points, replace=False)]
    )
    counts = np.count_nonzero(
        np.abs(scored @ normals.T - offsets) < config.threshold * offsets, axis=0
    )
    best = int(np.argmax(counts))
    return normals[best], float(offsets[best]), hypotheses


def _refit(
    points: np.ndarray, normal: np.ndarray, offset: float, config: GroundPlaneConfig
) -> Tuple[np.ndarray, float]:
    """Total-least-squares refits of the plane on its inliers among all the points,
    `config.refits + 1` times; stops early, keeping the last plane, when fewer than 3 inliers are
    left to fit."""
    for _ in range(config.refits + 1):
        inliers = np.abs(points @ normal - offset) < config.threshold * offset
        if np.count_nonzero(inliers) < 3:
            break
        normal, offset = _least_squares_plane(points[inliers])
    return normal, offset


def _check_ground(
    points: np.ndarray,
    normal: np.ndarray,
    offset: float,
    share: float,
    tilt: float,
    hypotheses: int,
    min_cos_tilt: float,
    config: GroundPlaneConfig,
    name: str,
) -> None:
    """Raises GroundPlaneError unless the refitted plane is ground: clear of the camera centre,
    ground-like (below the camera, normal within the tilt bound) and holding at least
    `min_inlier_share` of the points."""
    spread = float(np.median(np.linalg.norm(points, axis=1)))
    if offset <= 1e-3 * spread:
        raise GroundPlaneError(
            f"{name}: the fitted plane passes {offset:.3g} from the camera centre, against a median "
            f"point distance of {spread:.3g}: it holds the viewing rays, not the ground below them"
        )
    if not _is_ground_like(normal, offset, min_cos_tilt):
        raise GroundPlaneError(
            f"{name}: the refitted plane's normal is {tilt:.1f} degrees from the down axis; "
            f"expected at most {config.max_tilt_deg:g} for a ground below the camera"
        )
    if share < config.min_inlier_share:
        raise GroundPlaneError(
            f"{name}: the best ground plane holds {share:.1%} of the {points.shape[0]} lower points "
            f"(from {hypotheses} ground-like hypotheses); expected at least "
            f"{config.min_inlier_share:.0%}"
        )


def camera_height_scale(
    depth: np.ndarray,
    K: np.ndarray,
    camera_height_m: float,
    config: GroundPlaneConfig = GroundPlaneConfig(),
    name: str = "depth map",
) -> GroundPlaneFit:
    """The factor that brings `depth` to metres, from the camera's height above the ground (module
    docstring).

    Args:
        depth: [H, W] (or [H, W, 1]) predicted depth, any scale.
        K: [3, 3] intrinsics in pixels of `depth` (see `intrinsics_for_size` for another
            resolution).
        camera_height_m: the camera's height above the ground in metres.
        config: the fit's numbers.
        name: how errors refer to this depth map.

    Returns:
        `GroundPlaneFit`; `fit.scale * depth` is in metres.

    Raises:
        GroundPlaneError: no ground plane found (the message says what was found).
    """
    return fit_ground_plane(
        ground_points(depth, K, config.rows, config.columns), camera_height_m, config, name
    )


def scale_spread(scales: Sequence[float]) -> dict:
    """How much the per-image scale factors vary: `scale_median`, `scale_p90_over_p10`,
    `scale_std_over_mean`.

    Args:
        scales: one fitted factor per image (at least one).

    Returns:
        dict of floats; the two ratios are 1 and 0 when every image gives the same factor.
    """
    scales = np.asarray(scales, dtype=np.float64)
    if scales.ndim != 1 or scales.size == 0:
        raise ValueError(f"scale factors have shape {scales.shape}; expected a non-empty list")
    p10, p90 = np.percentile(scales, [10, 90])
    return {
        "scale_median": float(np.median(scales)),
        "scale_p90_over_p10": float(p90 / p10),
        "scale_std_over_mean": float(np.std(scales) / np.mean(scales)),
    }
