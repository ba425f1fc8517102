"""Vectorised numpy ray casting of a `scene.Scene`, and exact ground truth between consecutive
frames.

This module owns HOW a synthetic frame is drawn and how its ground truth follows from the geometry:

* `cast_rays`: for a batch of pixel rays, the nearest hit among the far background plane, the ground
  plane and the boxes (slab test in each box's own frame; a box may be turned about the vertical
  axis). Boxes are culled per ray by projecting their corners into the camera and keeping only the
  rays in the screen tiles of that bounding rectangle, so the cost grows with the image area the
  boxes cover, not with the number of boxes times pixels.
* `shade`: colour from textures in each surface's own coordinates (a box's frame, the street's
  arclength and lateral offset; mip-mapped, trilinear, so far surfaces do not alias), a fixed sun
  and static ground shadows, so a surface point keeps its colour from frame to frame (brightness
  constancy holds exactly up to texture filtering).
* `render_frame`: image, depth and world hit points of one frame; `object_map`: its car instances.
* `flow_and_occlusion`: forward flow frame i -> i+1 from the exact hit points, the poses and the
  boxes' rigid motion; occlusion by z-buffer consistency, exact: each point of frame i is moved to
  frame i+1 and a ray is cast through its projection there; it is occluded when that ray hits
  something nearer than the point.

Ray parameterisation: the ray of pixel (x, y) is `o + s * R K^-1 (x, y, 1)`, so `s` is the depth
(camera z) of the hit. Pixel centres are at integer coordinates, (0, 0) the top-left one.
"""

import dataclasses

import cv2
import numpy as np

from data_pipeline.synth import scene as scene_lib

PRIM_BACKGROUND = 0
PRIM_GROUND = 1
PRIM_FIRST_BOX = 2  # box b has primitive id PRIM_FIRST_BOX + b
_TILE = 16  # screen tile side (pixels) for culling boxes
_NEAR = 0.05  # metres: box corners nearer than this make the box's screen rectangle unbounded
# A ray through the projection of a frame-i point is blocked when it hits something nearer by more
# than this relative margin (float32 ray casting is exact to ~1e-6 relative; 1e-4 is 5 mm at 50 m).
_OCCLUSION_RTOL = 1e-4
# cv2.remap wants maps below 32767 on each side: lookups are laid out in rows of this width
_REMAP_COLS = 1024

_GROUND_TINT = {"road": np.array([0.95, 0.95, 1.0]), "sidewalk": np.array([1.0, 0.92, 0.82])}
_SUN32 = scene_lib.SUN.astype(np.float32)
_SKY_TINT = np.array([0.72, 0.82, 1.0])
# Band of car windows below the roof (metres), darkened on the side faces.
_CAR_WINDOW_BAND = (0.1, 0.6)


@dataclasses.dataclass(frozen=True)
class _Look:
    """Shading constants of a scene style.

    Attributes:
        ambient, diffuse: light = ambient + diffuse * max(cos(normal, sun), 0) (the sky is not lit).
        window: light factor of car windows.
        tyre: light factor of the wheels on cars' sides (None: no wheels).
        sill: light factor of the lowest `_SILL_M` of cars' sides and ends (None: not darkened).
        taps: texture samples along a footprint's major axis where it is over `_ANISOTROPY` times
            its minor axis (1: one isotropic sample, blurred to the major axis).
        pillars: car windows are panes between pillars (False: a band all round).
    """

    ambient: float
    diffuse: float
    window: float
    tyre: float = None
    sill: float = None
    taps: int = 1
    pillars: bool = False


# With kitti textures in (0.12, 0.9) and tints of at least 0.4, the kitti look keeps every pixel off
# 0 and 1: the darkest product (a tyre's lowest part on a dark car, facing away from the sun) is
# about 0.01, the brightest 0.9.
_LOOKS = {
    "classic": _Look(ambient=0.5, diffuse=0.5, window=0.25),
    "kitti": _Look(ambient=0.6, diffuse=0.4, window=0.5, tyre=0.45, sill=0.7, taps=3, pillars=True),
}
# Footprints less elongated than this are sampled once: extra taps would barely sharpen them.
_ANISOTROPY = 1.5
# Wheels of a car centred on its frame's origin: centres this far ahead and behind, radius (metres).
_WHEEL_Z, _WHEEL_RADIUS = 1.35, 0.33
_SILL_M = 0.25
# Car glass (kitti look): panes along the sides between |z| of these (metres, a B pillar in the
# middle) and a windscreen and rear window narrower than the car by a pillar on each side.
_SIDE_GLASS_Z = (0.07, 1.55)
_END_GLASS_X = 0.75


def pixel_grid(height, width):
    """All pixel centres, row-major. float64 [H * W, 2] (x, y)."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([x.ravel(), y.ravel()], axis=1)


# The 12 edges of a box, as pairs of corner indices (corner i has bit 0, 1, 2 = max along x, y, z).
_BOX_EDGES = np.array([(i, i | bit) for i in range(8) for bit in (1, 2, 4) if not i & bit])


class RayBundle:
    """Pixel rays of one camera, sorted into screen tiles: built once, cast in any pose and frame.

    Tiles make box culling cheap: a box is tested only on the points of the tiles that overlap its
    screen rectangle and whose farthest hit so far is farther than the box's nearest point (a coarse
    z-buffer); with boxes drawn front to back, most hidden boxes cost nothing.

    Attributes:
        K: [3, 3] intrinsics; height, width: image size (the tiles cover it; points outside it are
            binned into the border tiles, which only loosens culling).
        points: [N, 2] the pixel coordinates (x, y), in the caller's order.
        count: number of rays N.
        order: [N] the points' indices in tile order; inverse: [N] the tile-order position of each
            point.
        starts: [T + 1] first tile-order index of each tile.
        cam_dirs: float32 [N, 3] camera-frame ray directions `K^-1 (x, y, 1)` in tile order.
    """

    def __init__(self, points, K, height, width):
        """Args: points [N, 2] pixel coordinates (x, y); K [3, 3]; height, width of the image."""
        self.K, self.height, self.width = np.asarray(K, np.float64), height, width
        self.cols = -(-width // _TILE)
        self.rows = -(-height // _TILE)
        tx = np.clip(np.floor((points[:, 0] + 0.5) / _TILE), 0, self.cols - 1)
        ty = np.clip(np.floor((points[:, 1] + 0.5) / _TILE), 0, self.rows - 1)
        # int32 keys: numpy's stable sort is a radix sort for small integer types, far faster than a
        # merge sort.
        key = (ty * self.cols + tx).astype(np.int32 if self.rows * self.cols >= 2**15 else np.int16)
        self.points = points
        self.count = len(points)
        self.order = np.argsort(key, kind="stable")
        self.inverse = np.empty(self.count, np.int64)
        self.inverse[self.order] = np.arange(self.count)
        self.starts = np.searchsorted(key[self.order], np.arange(self.rows * self.cols + 1))
        sorted_points = points[self.order]
        self.cam_dirs = np.stack(
            [
                (sorted_points[:, 0] - K[0, 2]) / K[0, 0],
                (sorted_points[:, 1] - K[1, 2]) / K[1, 1],
                np.ones(self.count),
            ],
            axis=1,
        ).astype(np.float32)

    def tile_far(self, depth_sorted):
        """Farthest depth in each tile ([T]; -inf for empty tiles) from tile-order depths [N]."""
        far = np.full(self.rows * self.cols, -np.inf, np.float32)
        filled = np.flatnonzero(self.starts[1:] > self.starts[:-1])
        far[filled] = np.maximum.reduceat(depth_sorted, self.starts[filled])
        return far

    def candidates(self, rect, nearest, far):
        """Tile-order indices of the points that a box with screen rectangle `rect` could still hit.

        Args:
            rect: (x0, x1, y0, y1) pixel rectangle.
            nearest: the box's nearest camera depth.
            far: [T] farthest current hit per tile.

        Returns:
            (indices [n] grouped by tile, tile ids [k], offsets [k] of each tile's first index in
            `indices`).
        """
        x0, x1, y0, y1 = rect
        tx0, tx1 = (min(max(int(np.floor((v + 0.5) / _TILE)), 0), self.cols - 1) for v in (x0, x1))
        ty0, ty1 = (min(max(int(np.floor((v + 0.5) / _TILE)), 0), self.rows - 1) for v in (y0, y1))
        ids = (
            np.arange(ty0, ty1 + 1)[:, None] * self.cols + np.arange(tx0, tx1 + 1)[None, :]
        ).ravel()
        ids = ids[far[ids] > nearest]
        lengths = self.starts[ids + 1] - self.starts[ids]
        offsets = np.cumsum(lengths) - lengths
        indices = np.repeat(self.starts[ids] - offsets, lengths) + np.arange(lengths.sum())
        return indices, ids, offsets


def _screen_rects(corners, K, pose, height, width):
    """Where each box can appear: pixel rectangles, nearest camera depths and whether it can be seen
    at all.

    Each box is clipped to the half-space z >= _NEAR in front of the camera (its corners there and
    the points where its edges cross z = _NEAR), and the clipped part is projected. A box that
    straddles the camera plane (a building beside the camera) thus covers only the part of the image
    it can reach. Hits nearer than _NEAR are not searched for: inside the field of view they would
    need a box within 5 cm of the camera.

    Args:
        corners: [B, 8, 3] world corners (`scene.box_corners`).
        K: [3, 3]; pose: [4, 4] camera-to-world; height, width: image size.

    Returns:
        rects [B, 4] (x0, x1, y0, y1), nearest [B], seen [B] bool.
    """
    cam = (corners - pose[:3, 3]) @ pose[:3, :3]  # [B, 8, 3]
    front = cam[..., 2] >= _NEAR
    a, b = cam[:, _BOX_EDGES[:, 0]], cam[:, _BOX_EDGES[:, 1]]  # [B, 12, 3]
    crossing = front[:, _BOX_EDGES[:, 0]] != front[:, _BOX_EDGES[:, 1]]
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(crossing, (_NEAR - a[..., 2]) / (b[..., 2] - a[..., 2]), 0.0)[..., None]
        points = np.concatenate([cam, a + w * (b - a)], axis=1)  # [B, 20, 3]
        valid = np.concatenate([front, crossing], axis=1)
        z = np.where(valid, points[..., 2], np.nan)
        x = K[0, 0] * points[..., 0] / z + K[0, 2]
        y = K[1, 1] * points[..., 1] / z + K[1, 2]
    seen = valid.any(axis=1)
    big = np.inf
    x0 = np.where(valid, x, big).min(axis=1) - 1.0
    x1 = np.where(valid, x, -big).max(axis=1) + 1.0
    y0 = np.where(valid, y, big).min(axis=1) - 1.0
    y1 = np.where(valid, y, -big).max(axis=1) + 1.0
    seen &= (x1 >= -0.5) & (y1 >= -0.5) & (x0 <= width - 0.5) & (y0 <= height - 0.5)
    nearest = np.where(valid, z, big).min(axis=1)
    return np.stack([x0, x1, y0, y1], axis=1), nearest, seen


def _safe_inverse(values):
    """1 / values, with |values| < 1e-12 replaced by 1e-12 (a ray parallel to a slab never enters
    it)."""
    return np.float32(1.0) / np.where(np.abs(values) < 1e-12, np.float32(1e-12), values)


def _cast_ground_and_background(scene, origin, dirs):
    """Nearest hit of each ray on the background or ground plane: depth, prim and axis, as
    `cast_rays`."""
    # Background plane z = background_z: every ray inside a KITTI-like field of view points
    # forwards.
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(
            dirs[:, 2] > 1e-9,
            np.float32(scene.background_z - origin[2]) / dirs[:, 2],
            np.float32(1e9),
        )
        ground = np.where(
            dirs[:, 1] > 1e-12,
            np.float32(scene.ground_y - origin[1]) / dirs[:, 1],
            np.float32(np.inf),
        )
    on_ground = ground < depth
    depth = np.where(on_ground, ground, depth)
    # intp indices: numpy gathers with any other integer type first convert them, at a cost.
    prim = np.where(on_ground, PRIM_GROUND, PRIM_BACKGROUND).astype(np.intp)
    axis = np.where(on_ground, 1, 2).astype(np.intp)
    return depth, prim, axis


def _box_slabs(box_min, box_max, box_origin, turn, origin, axes, inv, idx):
    """One box's slabs relative to the camera, in the box's frame, and the inverse ray directions
    there.

    Corners relative to the camera are taken in float64 first, so that float32 only ever holds small
    numbers.

    Args:
        box_min, box_max: [3] the box's corners in its frame; box_origin: [3] its frame's origin.
        turn: (cos, sin) of the box's yaw, or None for a box with yaw 0.
        origin: [3] camera centre; axes, inv: per axis, [N] ray directions and their inverses
            (tile order).
        idx: [n] tile-order indices of the rays to test.

    Returns:
        (lo [3], hi [3], [inverse directions [n] per axis]), float32.
    """
    if turn is None:
        lo = (box_min + box_origin - origin).astype(np.float32)
        hi = (box_max + box_origin - origin).astype(np.float32)
        return lo, hi, [inv[k][idx] for k in range(3)]
    # In the box's frame: the camera relative to its origin and the rays, turned by -yaw.
    c, s = turn
    rx, ry, rz = origin - box_origin
    camera = np.array([c * rx - s * rz, ry, s * rx + c * rz])
    lo = (box_min - camera).astype(np.float32)
    hi = (box_max - camera).astype(np.float32)
    c, s = np.float32(c), np.float32(s)
    dx, dz = axes[0][idx], axes[2][idx]
    turned = _safe_inverse(np.concatenate([c * dx - s * dz, s * dx + c * dz]))
    return lo, hi, [turned[: idx.size], inv[1][idx], turned[idx.size :]]


def _slab_test(lo, hi, inv_b):
    """Slab test of one box: the rays' entry parameters per axis, and where they enter and leave the
    box."""
    entries, t_far = [], None
    for k in range(3):
        inv_k = inv_b[k]
        a, c = lo[k] * inv_k, hi[k] * inv_k
        entries.append(np.minimum(a, c))
        exit_k = np.maximum(a, c)
        t_far = exit_k if t_far is None else np.minimum(t_far, exit_k)
    t_near = np.maximum(np.maximum(entries[0], entries[1]), entries[2])
    return entries, t_near, t_far


def _cast_boxes(scene, frame, pose, bundle, dirs, depth, prim, axis):
    """Replaces the hits in `depth`, `prim`, `axis` (tile order, in place) by nearer hits on the
    boxes.

    Boxes are tested front to back, each on the rays of its unoccluded screen tiles only.
    """
    origin = pose[:3, 3]
    far = bundle.tile_far(depth)
    # One contiguous array per axis: reductions over a length-3 axis are slow in numpy.
    axes = [np.ascontiguousarray(d) for d in dirs.T]
    inv = [_safe_inverse(d) for d in axes]
    yaw, box_origin = scene.box_poses(frame)
    corners = scene_lib.box_corners(scene.box_min, scene.box_max, yaw, box_origin)
    rects, nearest, seen = _screen_rects(corners, bundle.K, pose, bundle.height, bundle.width)
    cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
    for b in sorted(np.flatnonzero(seen), key=lambda k: nearest[k]):
        idx, ids, offsets = bundle.candidates(rects[b], nearest[b], far)
        if idx.size == 0:
            continue
        turn = None if yaw[b] == 0.0 else (cos_yaw[b], sin_yaw[b])
        lo, hi, inv_b = _box_slabs(
            scene.box_min[b], scene.box_max[b], box_origin[b], turn, origin, axes, inv, idx
        )
        entries, t_near, t_far = _slab_test(lo, hi, inv_b)
        hit = np.flatnonzero((t_near <= t_far) & (t_near > 0.0) & (t_near < depth[idx]))
        if hit.size == 0:
            continue
        sel = idx[hit]
        t_hit = t_near[hit]
        depth[sel] = t_hit
        prim[sel] = PRIM_FIRST_BOX + b
        # The entry face is the slab entered last.
        axis[sel] = np.where(entries[0][hit] == t_hit, 0, np.where(entries[1][hit] == t_hit, 1, 2))
        far[ids] = np.maximum.reduceat(depth[idx], offsets)


def cast_rays(scene, frame, pose, bundle):
    """Nearest hit of each ray of `bundle` in the scene at time `frame`.

    Args:
        scene: scene.Scene.
        frame: frame index (boxes move with `scene.box_velocity` per frame).
        pose: [4, 4] camera-to-world.
        bundle: RayBundle.

    Returns:
        depth: float32 [N] camera z of the hit (the ray parameter).
        prim: intp [N] primitive id (PRIM_BACKGROUND, PRIM_GROUND, PRIM_FIRST_BOX + box index).
        axis: intp [N] axis (0, 1, 2) of the hit surface's normal in its box's frame; 1 for the
            ground, 2 for the background.
        dirs: float32 [N, 3] world ray directions (camera z = 1).
    """
    dirs = bundle.cam_dirs @ pose[:3, :3].T.astype(np.float32)  # tile order until the end
    depth, prim, axis = _cast_ground_and_background(scene, pose[:3, 3], dirs)
    _cast_boxes(scene, frame, pose, bundle, dirs, depth, prim, axis)
    # Back to the caller's order.
    back = bundle.inverse
    return depth[back], prim[back], axis[back], np.take(dirs, back, axis=0)


def _wrap(values, period):
    """values mod period, in [0, period) (np.mod is several times slower on float arrays)."""
    return values - np.floor(values / period) * period


def _remap_layout(values, rows):
    """[n] -> float32 [rows, _REMAP_COLS], zero padded (cv2.remap wants maps below 32767 per
    side)."""
    padded = np.zeros(rows * _REMAP_COLS, np.float32)
    padded[: len(values)] = values
    return padded.reshape(rows, _REMAP_COLS)


def _sample_mipmapped(texture, u_m, v_m, footprint_m, texel_m):
    """Trilinear lookup of a MipTexture at metres (u, v), blurred to the pixel's footprint
    (no aliasing).

    Args:
        texture: scene.MipTexture whose level 0 has `texel_m` metres per texel.
        u_m: [n] metres along the texture's columns.
        v_m: [n] metres along its rows.
        footprint_m: [n] size in metres of one pixel on the surface.
        texel_m: metres per texel at level 0.

    Returns:
        [n] float32 intensities.
    """
    if len(u_m) == 0:
        return np.zeros(0, np.float32)
    return _sample_levels(texture, u_m, v_m, *_mip_levels(texture, footprint_m, texel_m), texel_m)


def _mip_levels(texture, footprint_m, texel_m):
    """The two mip levels to blend for a footprint, and the weight of the coarser: (int32 [n],
    float32 [n])."""
    lod = np.clip(
        np.log2(np.maximum(footprint_m, np.float32(1e-9)) / np.float32(texel_m)),
        np.float32(0.0),
        np.float32(texture.levels - 1),
    )
    base = np.minimum(lod.astype(np.int32), texture.levels - 2)
    return base, lod - base.astype(np.float32)


def _sample_levels(texture, u_m, v_m, base, frac, texel_m):
    """Blend of bilinear lookups at levels `base` and `base + 1` with weights 1 - frac and frac.
    float32 [n]."""
    n = len(u_m)
    rows = -(-n // _REMAP_COLS)
    out = np.zeros(n, np.float32)
    # Per-level tables, float32 so that no per-pixel operation is promoted to float64.
    inv_scale = (1.0 / (texel_m * 2.0 ** np.arange(texture.levels))).astype(np.float32)
    size = texture.size.astype(np.float32)
    left = texture.left.astype(np.float32)
    for level, weight in ((base, 1.0 - frac), (base + 1, frac)):
        level_size, scale = size[level], inv_scale[level]
        # Texel centres are at k + 0.5; wrapping first keeps coordinates small (cv2.remap is fixed
        # point).
        col = _wrap(u_m * scale - np.float32(0.5), level_size) + left[level]
        row = _wrap(v_m * scale - np.float32(0.5), level_size) + np.float32(1.0)
        values = cv2.remap(
            texture.atlas, _remap_layout(col, rows), _remap_layout(row, rows), cv2.INTER_LINEAR
        )
        out += weight * values.ravel()[:n]
    return out


def _sample_anisotropic(texture, u_m, v_m, minor_m, major_m, du, dv, texel_m, taps):
    """Anisotropic lookup: `taps` trilinear samples spread along the footprint's major axis,
    averaged.

    A pixel seen at a grazing angle covers an ellipse `major_m` long (along the ray's projection on
    the surface) and `minor_m` wide; one isotropic sample blurred to `major_m` would also blur
    across it.

    Args:
        texture: scene.MipTexture; u_m, v_m: [n] metres (as `_sample_mipmapped`).
        minor_m, major_m: [n] axes of the pixel's footprint, metres.
        du, dv: [n] unit direction of the major axis in (u, v).
        texel_m: metres per texel at level 0.
        taps: samples per pixel.

    Returns:
        [n] float32 intensities.
    """
    if len(u_m) == 0:
        return np.zeros(0, np.float32)
    spread = (np.arange(taps, dtype=np.float32) + np.float32(0.5)) / np.float32(taps) - np.float32(
        0.5
    )
    along = spread[:, None] * major_m[None, :]  # [taps, n]
    base, frac = _mip_levels(texture, np.maximum(minor_m, major_m / np.float32(taps)), texel_m)
    values = _sample_levels(
        texture,
        (u_m + along * du).ravel(),
        (v_m + along * dv).ravel(),
        np.tile(base, taps),
        np.tile(frac, taps),
        texel_m,
    )
    return values.reshape(taps, -1).mean(axis=0)


# Materials, in the order of the per-pixel material index used by `shade`.
_MATERIALS = ("background", "road", "sidewalk", "facade", "car")
_BACKGROUND, _ROAD, _SIDEWALK, _FACADE, _CAR = range(len(_MATERIALS))
# The background texture is 64 times coarser than the near ones: far hills and clouds.
_TEXEL_M = {name: scene_lib.TEXEL_M * (64 if name == "background" else 1) for name in _MATERIALS}


def _sample_shadow(shadow, d, s):
    """Bilinear lookup of a scene.ShadowMap at street coordinates (d, s) [n]: sunlit fraction,
    float32 [n]."""
    rows, cols = shadow.coverage.shape
    col = (d - np.float32(shadow.d0)) / np.float32(shadow.texel)
    row = (s - np.float32(shadow.s0)) / np.float32(shadow.texel)
    c0, r0 = np.floor(col), np.floor(row)
    fc, fr = col - c0, row - r0
    c0, r0 = c0.astype(np.int64), r0.astype(np.int64)
    covered = np.zeros(len(d), np.float32)
    for dr, dc, weight in (
        (0, 0, (1 - fr) * (1 - fc)),
        (0, 1, (1 - fr) * fc),
        (1, 0, fr * (1 - fc)),
        (1, 1, fr * fc),
    ):
        r, c = r0 + dr, c0 + dc
        inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
        texel = shadow.coverage[np.where(inside, r, 0), np.where(inside, c, 0)]
        covered += np.where(inside, weight * texel.astype(np.float32), np.float32(0.0))
    return np.float32(1.0) - covered / np.float32(255.0)


def _primitive_tables(scene, box_origin):
    """Per-primitive tables (background, ground, boxes...), gathered per pixel with `prim`.

    Args:
        scene: scene.Scene; box_origin: [B, 3] the boxes' origins at the frame.

    Returns:
        centre float32 [P, 3] origin of each primitive's frame, tex_offset float32 [P, 2] metres
        added to its texture coordinates, material_of int8 [P] its material, roof_y float32 [P] its
        top (boxes), and tint float32 [P + 1, 3] with one extra row for the sidewalk (a ground pixel
        outside the curbs).
    """
    boxes = len(scene.box_kind)
    centre = np.zeros((boxes + PRIM_FIRST_BOX, 3), np.float32)
    centre[PRIM_FIRST_BOX:] = box_origin
    tex_offset = np.zeros((boxes + PRIM_FIRST_BOX, 2), np.float32)
    tex_offset[PRIM_FIRST_BOX:] = scene.box_tex_offset
    tex_offset[PRIM_GROUND, 0] = 1.0 - scene_lib.CURB_LEFT  # the street fits one texture period
    material_of = np.array(
        [_BACKGROUND, _ROAD]
        + [_CAR if k == scene_lib.KIND_CAR else _FACADE for k in scene.box_kind],
        np.int8,
    )
    roof_y = np.zeros(boxes + PRIM_FIRST_BOX, np.float32)
    roof_y[PRIM_FIRST_BOX:] = scene.box_min[:, 1]
    tint = np.concatenate(
        [[_SKY_TINT, _GROUND_TINT["road"]], scene.box_tint, [_GROUND_TINT["sidewalk"]]]
    )
    return centre, tex_offset, material_of, roof_y, tint.astype(np.float32)


def _into_box_frames(yaw, prim, local, d):
    """Hit points and ray directions turned into their box's frame, and the sun in every primitive's
    frame.

    Args:
        yaw: [B] the boxes' yaw; prim: [N] primitive ids.
        local: per axis, [N] hit points relative to their primitive's origin, in world axes.
        d: per axis, [N] world ray directions.

    Returns:
        (local, d, sun): `local` and `d` as given and sun None when no box is turned (the world sun
        holds for every primitive); else turned by -yaw, and sun float32 [P * 3], each primitive's
        sun flattened for one gather per pixel with (prim, axis).
    """
    if not np.any(yaw != 0.0):
        return local, d, None
    cos_yaw = np.ones(len(yaw) + PRIM_FIRST_BOX, np.float32)
    sin_yaw = np.zeros(len(yaw) + PRIM_FIRST_BOX, np.float32)
    cos_yaw[PRIM_FIRST_BOX:], sin_yaw[PRIM_FIRST_BOX:] = np.cos(yaw), np.sin(yaw)
    c, s = np.take(cos_yaw, prim), np.take(sin_yaw, prim)
    local = [c * local[0] - s * local[2], local[1], s * local[0] + c * local[2]]
    d = [c * d[0] - s * d[2], d[1], s * d[0] + c * d[2]]
    sun = np.stack(
        [
            cos_yaw * _SUN32[0] - sin_yaw * _SUN32[2],
            np.full_like(cos_yaw, _SUN32[1]),
            sin_yaw * _SUN32[0] + cos_yaw * _SUN32[2],
        ],
        axis=1,
    ).ravel()
    return local, d, sun


def _texture_coordinates(prim, local, is_x, is_y, tex_offset, material_of):
    """Texture coordinates (u, v) in metres, material index int8 and sidewalk mask of each hit. [N]
    each."""
    # Along-face coordinates: z on x-facing walls, x elsewhere; y on walls, z on the ground and
    # roofs.
    u = np.where(is_x, local[2], local[0]) + np.take(tex_offset[:, 0], prim)
    v = np.where(is_y, local[2], local[1]) + np.take(tex_offset[:, 1], prim)
    sidewalk = (prim == PRIM_GROUND) & (
        (local[0] < scene_lib.CURB_LEFT) | (local[0] > scene_lib.CURB_RIGHT)
    )
    material = np.where(sidewalk, np.int8(_SIDEWALK), np.take(material_of, prim))
    u = np.where(sidewalk, local[0], u)
    return u, v, material, sidewalk


def _major_axis(d, is_x, is_y, ground, heading):
    """Unit direction (du, dv) [N] of each footprint's major axis: the ray projected on the face."""
    du = np.where(is_x, d[2], d[0])
    dv = np.where(is_y, d[2], d[1])
    if heading is not None:
        # On the ground (u, v) = (lateral, arclength): world axes turned by the street's heading.
        c, s = np.cos(heading), np.sin(heading)
        gx, gz = du[ground], dv[ground]
        du[ground], dv[ground] = c * gx - s * gz, s * gx + c * gz
    length = np.maximum(np.sqrt(du * du + dv * dv), np.float32(1e-12))
    return du / length, dv / length


def _sample_materials(textures, taps, material, u, v, footprint, anisotropy):
    """Texture intensity of each hit, float32 [N], each material's texture sampled on its own
    contiguous run.

    Args:
        textures: dict material name -> MipTexture; taps: samples per oblique footprint
            (`_Look.taps`).
        material: int8 [N]; u, v: [N] texture coordinates (metres); footprint: [N] metres per pixel.
        anisotropy: None to sample every pixel once; else (minor [N], du [N], dv [N]): each
            footprint's minor axis and the unit direction of its major axis, and footprints over
            `_ANISOTROPY` times longer than wide take `taps` samples along it.
    """
    order = np.argsort(material, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(material, minlength=len(_MATERIALS)))])
    value = np.empty(len(material), np.float32)
    if anisotropy is not None:
        minor, du, dv = anisotropy
        oblique = footprint > np.float32(_ANISOTROPY) * minor
    for m, name in enumerate(_MATERIALS):
        run = order[bounds[m] : bounds[m + 1]]
        if not run.size:
            continue
        texture = textures[name]
        if anisotropy is None:
            value[run] = _sample_mipmapped(texture, u[run], v[run], footprint[run], _TEXEL_M[name])
            continue
        wide, narrow = run[oblique[run]], run[~oblique[run]]
        value[narrow] = _sample_mipmapped(
            texture, u[narrow], v[narrow], footprint[narrow], _TEXEL_M[name]
        )
        value[wide] = _sample_anisotropic(
            texture,
            u[wide],
            v[wide],
            minor[wide],
            footprint[wide],
            du[wide],
            dv[wide],
            _TEXEL_M[name],
            taps,
        )
    return value


def _sunlight(scene, look, prim, axis, along_normal, sun, ground, local):
    """Light factor of each hit before the cars' details: Lambert with a fixed sun, ground shadows.
    [N]."""
    # The outward normal is -sign(d_n) along `axis`. The sky is not lit.
    facing = np.take(_SUN32, axis) if sun is None else np.take(sun, prim * 3 + axis)
    sunlit = np.maximum(-np.sign(along_normal) * facing, 0.0)
    if scene.shadow is not None:
        sunlit[ground] *= _sample_shadow(scene.shadow, local[0][ground], local[2][ground])
    light = np.float32(look.ambient) + np.float32(look.diffuse) * sunlit
    return np.where(prim == PRIM_BACKGROUND, np.float32(1.0), light)


def _car_glass(look, material, is_x, is_y, local, below_roof):
    """Where hits are on car windows: a band below the roof on the sides and ends, between pillars
    if any."""
    window = (
        (material == _CAR)
        & ~is_y
        & (below_roof > _CAR_WINDOW_BAND[0])
        & (below_roof < _CAR_WINDOW_BAND[1])
    )
    if look.pillars:
        along_side = np.abs(local[2])
        window &= np.where(
            is_x,
            (along_side > _SIDE_GLASS_Z[0]) & (along_side < _SIDE_GLASS_Z[1]),
            np.abs(local[0]) < _END_GLASS_X,
        )
    return window


def _car_details(look, light, material, is_x, is_y, local, below_roof):
    """`light` darkened on the cars' windows, sills and wheels, as far as the look has them. [N]."""
    window = _car_glass(look, material, is_x, is_y, local, below_roof)
    light = np.where(window, np.float32(look.window) * light, light)
    car_height = np.float32(scene_lib.CAR_SIZE_HL[0])
    if look.sill is not None:
        sill = (material == _CAR) & ~is_y & (below_roof > car_height - np.float32(_SILL_M))
        light = np.where(sill, np.float32(look.sill) * light, light)
    if look.tyre is not None:
        # Wheels on the cars' sides: discs at both axles (the car's frame is centred on it).
        wheel_y = below_roof - (car_height - np.float32(_WHEEL_RADIUS))
        wheel_z = np.abs(local[2]) - np.float32(_WHEEL_Z)
        tyre = (
            (material == _CAR)
            & is_x
            & (wheel_y * wheel_y + wheel_z * wheel_z < np.float32(_WHEEL_RADIUS**2))
        )
        light = np.where(tyre, np.float32(look.tyre) * light, light)
    return light


def shade(scene, frame, K, origin, depth, prim, axis, dirs):
    """Colours of ray hits: texture in each surface's own coordinates, per-object tint and a fixed
    sun.

    Works on one contiguous array per coordinate and sorts pixels by material once, so each texture
    is sampled on a contiguous run (fancy indexing of [N, 3] arrays is what makes numpy shading
    slow).

    Args:
        scene: scene.Scene.
        frame: frame index (moving boxes carry their texture with them).
        K: [3, 3] intrinsics (its focal length sets the texture filter width).
        origin: [3] camera centre.
        depth: [N], prim: [N], axis: [N], dirs: [N, 3]: as returned by `cast_rays`.

    Returns:
        [N, 3] float32 RGB in [0, 1].
    """
    look = _LOOKS[scene.style]
    yaw, box_origin = scene.box_poses(frame)
    centre, tex_offset, material_of, roof_y, tint = _primitive_tables(scene, box_origin)
    d = [np.ascontiguousarray(c) for c in dirs.T]
    # Hit points in their box's frame at frame 0, so that texture moves with the box.
    local = [np.float32(origin[k]) + depth * d[k] - np.take(centre[:, k], prim) for k in range(3)]
    local, d, sun = _into_box_frames(yaw, prim, local, d)
    ground = np.flatnonzero(prim == PRIM_GROUND)
    heading = None
    if scene.path is not None:
        # The ground's coordinates are the street's: lateral offset for x, arclength for z.
        local[0][ground], local[2][ground], heading = scene.street_coordinates(
            local[0][ground], local[2][ground]
        )
    is_x, is_y = axis == 0, axis == 1
    along_normal = np.where(is_x, d[0], np.where(is_y, d[1], d[2]))
    u, v, material, sidewalk = _texture_coordinates(
        prim, local, is_x, is_y, tex_offset, material_of
    )
    # Footprint of one pixel on the surface: the ray's spread over the cosine to the surface normal,
    # (depth |d| / f) / (|d_n| / |d|) with d the ray direction and d_n its component along the
    # normal.
    norm2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    focal = np.float32(np.sqrt(K[0, 0] * K[1, 1]))
    footprint = (
        depth
        * norm2
        / (focal * np.maximum(np.abs(along_normal), np.float32(0.05) * np.sqrt(norm2)))
    )
    anisotropy = None
    if look.taps > 1:
        minor = depth * np.sqrt(norm2) / focal
        anisotropy = (minor, *_major_axis(d, is_x, is_y, ground, heading))
    value = _sample_materials(scene.textures, look.taps, material, u, v, footprint, anisotropy)

    light = _sunlight(scene, look, prim, axis, along_normal, sun, ground, local)
    below_roof = local[1] - np.take(roof_y, prim)
    light = _car_details(look, light, material, is_x, is_y, local, below_roof)
    tint_index = np.where(sidewalk, len(tint) - 1, prim)
    return np.clip((value * light)[:, None] * np.take(tint, tint_index, axis=0), 0.0, 1.0)


def object_map(scene, prim):
    """Car instances as KITTI flow 2015's obj_map: 0 off cars, k = (index among the cars % 255) + 1
    on them.

    Args:
        scene: scene.Scene.
        prim: int [...] primitive ids (`render_frame`'s `prim`).

    Returns:
        uint8 [...] of `prim`'s shape.
    """
    is_car = scene.box_kind == scene_lib.KIND_CAR
    ids = np.zeros(len(is_car) + PRIM_FIRST_BOX, np.uint8)
    ids[PRIM_FIRST_BOX:][is_car] = np.arange(is_car.sum()) % 255 + 1
    return np.take(ids, prim)


def render_frame(scene, frame, pose, grid):
    """Renders one frame.

    Args:
        scene: scene.Scene.
        frame: frame index.
        pose: [4, 4] camera-to-world.
        grid: RayBundle of `pixel_grid(height, width)` (reused across frames).

    Returns:
        dict with `rgb` uint8 [H, W, 3], `depth` float32 [H, W] (camera z, metres), `prim` intp
        [H, W], `offset` float32 [H * W, 3] hit points relative to the camera centre, in world axes.
    """
    height, width = grid.height, grid.width
    if grid.count != height * width:
        raise ValueError(
            f"render_frame needs the full pixel grid ({height * width} rays), got {grid.count} rays"
        )
    depth, prim, axis, dirs = cast_rays(scene, frame, pose, grid)
    rgb = shade(scene, frame, grid.K, pose[:3, 3], depth, prim, axis, dirs)
    return {
        "rgb": np.round(rgb * 255.0).astype(np.uint8).reshape(height, width, 3),
        "depth": depth.reshape(height, width),
        "prim": prim.reshape(height, width),
        "offset": depth[:, None] * dirs,
    }


def _move_tracked(scene, frame, camera, camera_next, prim, offset, moved):
    """Points on boxes that drive along the street, relative to the next camera: their boxes turn
    and move.

    A point p of tracked box b goes to `R(yaw') R(yaw)^T (p - o) + o'` (pose (yaw, o) at `frame`,
    (yaw', o') at `frame + 1`); relative to the cameras,
    `offset' = A offset + (A (camera - o) + o' - camera')`, the bracket in float64.

    Args:
        scene: scene.Scene with `tracks`.
        frame: frame index i; camera, camera_next: [3] camera centres at i and i + 1.
        prim: [N] primitive ids; offset: float32 [N, 3] hit points relative to camera i
            (world axes).
        moved: float32 [N, 3] the points relative to camera i + 1 for static geometry (updated in
            place).

    Returns:
        `moved`, with the tracked boxes' points replaced.
    """
    tracks = scene.tracks
    yaw, origin = tracks.poses(scene.path, frame)
    yaw_next, origin_next = tracks.poses(scene.path, frame + 1)
    turn = scene_lib.rotation_yaw(yaw_next - yaw)  # [T, 3, 3]
    bias = np.einsum("tij,tj->ti", turn, camera - origin) + origin_next - camera_next
    slot = np.full(len(scene.box_kind) + PRIM_FIRST_BOX, -1)
    slot[PRIM_FIRST_BOX + tracks.box] = np.arange(len(tracks.box))
    on_track = np.flatnonzero(np.take(slot, prim) >= 0)
    which = slot[prim[on_track]]
    points = offset[on_track]
    moved[on_track] = np.einsum("nij,nj->ni", turn[which].astype(np.float32), points) + bias[
        which
    ].astype(np.float32)
    return moved


def flow_and_occlusion(scene, frame, pose, pose_next, rendered, grid):
    """Exact forward flow frame -> frame + 1 and its occlusion mask.

    Args:
        scene: scene.Scene.
        frame: index i of the first frame.
        pose: [4, 4] camera-to-world pose of frame i.
        pose_next: [4, 4] camera-to-world pose of frame i + 1.
        rendered: `render_frame` output for frame i.
        grid: the RayBundle it was rendered with.

    Returns:
        flow: float32 [H, W, 2] (u, v): the pixel of frame i + 1 where each pixel of frame i goes.
        occluded: bool [H, W], the point is hidden by something nearer in frame i + 1.
        in_view: bool [H, W], the point projects in front of camera i + 1 and inside its image.
    """
    K, height, width = grid.K, grid.height, grid.width
    prim = rendered["prim"].ravel()
    # Each point relative to camera i + 1, in world axes: its offset from camera i, plus its box's
    # motion, minus the camera's displacement (differences of large coordinates are taken in
    # float64).
    shift = np.zeros((len(scene.box_velocity) + PRIM_FIRST_BOX, 3))
    shift[PRIM_FIRST_BOX:] = scene.box_velocity
    shift -= pose_next[:3, 3] - pose[:3, 3]
    moved = rendered["offset"] + np.take(shift.astype(np.float32), prim, axis=0)
    if scene.tracks is not None:
        moved = _move_tracked(
            scene, frame, pose[:3, 3], pose_next[:3, 3], prim, rendered["offset"], moved
        )
    cam = moved @ pose_next[:3, :3].astype(np.float32)
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = np.stack(
            [K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]], axis=1
        )
    flow = pixels - grid.points
    in_view = (
        (z > 0.0)
        & (pixels[:, 0] >= 0.0)
        & (pixels[:, 0] <= width - 1)
        & (pixels[:, 1] >= 0.0)
        & (pixels[:, 1] <= height - 1)
    )
    occluded = np.zeros(len(prim), bool)
    if np.any(in_view):
        landed = RayBundle(pixels[in_view], K, height, width)
        seen_depth, _, _, _ = cast_rays(scene, frame + 1, pose_next, landed)
        occluded[in_view] = z[in_view] > seen_depth * np.float32(1.0 + _OCCLUSION_RTOL)
    return (
        flow.reshape(height, width, 2).astype(np.float32),
        occluded.reshape(height, width),
        in_view.reshape(height, width),
    )
