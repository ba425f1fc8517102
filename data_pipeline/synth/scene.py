"""Procedural street scenes: camera intrinsics and trajectory, box geometry, and world-space
textures.

This module owns WHAT is in a synthetic sequence (no rendering): a KITTI-like camera, a trajectory,
a street made of a ground plane, building boxes at varying lateral distances with gaps between them,
car boxes (parked, and optionally moving along the lanes), a far background plane, and periodic
texture maps that the renderer samples at world coordinates, so that texture moves rigidly with the
geometry. Two styles (`STYLES`), built by `make_drive`:

* "classic": a straight street along z, axis-aligned boxes, a drive at about 1 m per frame at
  KITTI's 10 fps with small yaw and pitch oscillations, weak textures (`camera_trajectory`,
  `make_scene`, `make_textures`).
* "kitti": a street that follows a curving centreline (`StreetPath`: straights and circular arcs),
  boxes placed and turned along it, a drive whose speed wanders between near-stops and about 15 m/s
  with turns of tens of degrees (`kitti_trajectory`), moving cars that follow the lanes, textures
  with contrast at every scale from centimetres to metres (`make_kitti_textures`) and ground shadows
  of the static boxes (`ShadowMap`).

A higher `frame_rate` samples the same kind of drive more densely. Street frame: KITTI camera axes
(x right, y down, z forward), metres, with the ground the plane y = `CAMERA_HEIGHT`; the written
poses are re-expressed relative to the first camera, as KITTI's. Every random choice comes from one
`numpy.random.Generator`, so a scene is a pure function of its seed.
"""

import dataclasses

import cv2
import numpy as np

# KITTI raw 2011_09_26 calib_cam_to_cam.txt, rectified camera 2 (left colour) at its native
# 1242x375.
KITTI_P_RECT_02 = np.array(
    [
        [7.215377e02, 0.0, 6.095593e02, 4.485728e01],
        [0.0, 7.215377e02, 1.728540e02, 2.163791e-01],
        [0.0, 0.0, 1.0, 2.745884e-03],
    ]
)
KITTI_SIZE_WH = (1242, 375)
# KITTI raw records at 10 Hz; the default frame rate of the synthetic drives.
KITTI_FRAME_RATE = 10.0
# The KITTI camera is mounted 1.65 m above the road.
CAMERA_HEIGHT = 1.65

# Street layout across x (metres): own lane centred on the camera's path, an oncoming lane on its
# left, parking strips along both curbs, sidewalks up to the building fronts.
CURB_LEFT, CURB_RIGHT = -9.0, 4.5
LANE_DIVIDER_X = -1.75
PARKED_RIGHT_X = (2.6, 4.4)
PARKED_LEFT_X = (-8.9, -7.1)
OWN_LANE_X = (-0.9, 0.9)
ONCOMING_LANE_X = (-4.4, -2.6)
CAR_SIZE_HL = (1.5, 4.2)  # height, length

KIND_BUILDING, KIND_CAR = 0, 1

# Scene styles of `make_drive`; the first is dfpnet-synth's default.
STYLES = ("kitti", "classic")
# Direction towards the sun (y is down, so -y is up): light from above, a little from the right and
# behind.
SUN = np.array([0.35, -1.0, -0.25]) / np.linalg.norm([0.35, -1.0, -0.25])

# Texture maps are periodic squares of TEXTURE_SIZE texels; with TEXEL_M metres per texel one period
# covers 20.48 m, and road markings are laid out on that period (dash period 5.12 m divides it).
TEXTURE_SIZE = 512
TEXEL_M = 0.04
# The far background is this many metres beyond the last camera position: always farther than the
# 256 m that a KITTI depth PNG can encode, so it carries no depth ground truth, like the sky in
# KITTI.
BACKGROUND_MARGIN_M = 400.0
# Buildings and parked cars continue this far past the last camera position (the visible range).
STREET_AHEAD_M = 180.0


def scale_projection(P, height, width):
    """A KITTI (1242x375) projection matrix rescaled to an image of `height` x `width`.

    Uses the half-pixel-centre mapping `x' = (x + 0.5) * s - 0.5` (as `geometry.resize_intrinsics`),
    applied to the whole 3x4 matrix so that its translation column stays consistent.

    Args:
        P: [3, 4] projection matrix for KITTI's native size.
        height: image height in pixels.
        width: image width in pixels.

    Returns:
        float64 [3, 4].
    """
    sx = width / KITTI_SIZE_WH[0]
    sy = height / KITTI_SIZE_WH[1]
    to_size = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return to_size @ np.asarray(P, np.float64)


def widen_projection(P, margin):
    """A projection matrix `P` for an image with `margin` more columns at each side.

    The focal length stays; the principal point moves right by `margin`, so column `margin + x`
    of the wider image sees what column x of the narrower one sees. float64 [3, 4].
    """
    shift = np.array([[1.0, 0.0, float(margin)], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return shift @ np.asarray(P, np.float64)


def kitti_intrinsics(height, width, margin=0):
    """KITTI's rectified camera-2 projection matrix `P_rect_02` scaled to `height` x `width`, for
    an image of `width + 2 margin` columns (`widen_projection`). float64 [3, 4].

    Its left 3x3 is the intrinsics K of the rendered images.
    """
    return widen_projection(scale_projection(KITTI_P_RECT_02, height, width), margin)


def _rotation_yaw_pitch_roll(yaw, pitch, roll):
    """Camera-to-world rotation: yaw about -y (up), then pitch about x, then roll about z.
    [3, 3]."""
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    r_pitch = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    r_roll = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return rotation_yaw(yaw) @ r_pitch @ r_roll


def camera_trajectory(rng, frames, frame_rate=KITTI_FRAME_RATE):
    """A KITTI-like drive: about 10 m/s forward, yaw within a few degrees, pitch and roll under 1
    degree.

    Speed, yaw, pitch, roll and camera bounce are sums of slow sinusoids with random phases, so the
    motion is smooth like a car's. The position integrates the heading, so the camera drives where
    it looks.
    At KITTI's 10 Hz a frame moves about 1 m; at `frame_rate` Hz it moves `10 / frame_rate` as far,
    and the oscillations take `frame_rate / 10` times as many frames (the same random draws, so 10
    Hz is unchanged).

    Args:
        rng: numpy Generator.
        frames: number of frames M >= 1.
        frame_rate: frames per second (> 0).

    Returns:
        poses: float64 [M, 4, 4] camera-to-world matrices in the street frame (x across, z along the
            street).
    """
    # Periods below are in KITTI frames (0.1 s) and speeds in metres per KITTI frame; `t` counts
    # KITTI frames.
    t = np.arange(frames, dtype=np.float64) * (KITTI_FRAME_RATE / frame_rate)

    def wave(amplitude, period_lo, period_hi):
        period = rng.uniform(period_lo, period_hi)
        phase = rng.uniform(0.0, 2.0 * np.pi)
        return amplitude * np.sin(2.0 * np.pi * t / period + phase)

    speed = rng.uniform(0.8, 1.2) + 0.15 * np.sin(
        2.0 * np.pi * t / rng.uniform(40, 80) + rng.uniform(0, 6.3)
    )
    speed = speed * (KITTI_FRAME_RATE / frame_rate)
    # Zero-mean yaw keeps the camera in its lane (a yaw bias would drift it sideways without bound).
    yaw = wave(np.deg2rad(rng.uniform(0.5, 2.0)), 30.0, 80.0)
    pitch = wave(np.deg2rad(rng.uniform(0.2, 0.6)), 8.0, 20.0)
    roll = wave(np.deg2rad(rng.uniform(0.1, 0.3)), 10.0, 25.0)
    bounce = wave(0.02, 6.0, 12.0)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    position = np.zeros(3)
    for k in range(frames):
        if k > 0:
            heading = 0.5 * (yaw[k - 1] + yaw[k])
            position = position + speed[k - 1] * np.array([np.sin(heading), 0.0, np.cos(heading)])
        poses[k, :3, :3] = _rotation_yaw_pitch_roll(yaw[k], pitch[k], roll[k])
        poses[k, :3, 3] = position + np.array([0.0, bounce[k], 0.0])
    # Centre the path on the lane: the oscillating heading moves the camera sideways by up to a
    # metre.
    poses[:, 0, 3] -= 0.5 * (poses[:, 0, 3].max() + poses[:, 0, 3].min())
    return poses


@dataclasses.dataclass
class Scene:
    """Everything the renderer needs for one sequence.

    Box b at frame f is the set `R(yaw_b(f)) q + origin_b(f)` of local points q in [box_min_b,
    box_max_b], with R the yaw rotation of `rotation_yaw` (about the vertical axis); `box_poses`
    gives yaw and origin.

    Attributes:
        box_min: float64 [B, 3] lower corners of the boxes in their own frames (world metres when
            yaw is 0).
        box_max: float64 [B, 3] upper corners.
        box_velocity: float64 [B, 3] metres per frame, added to the origin (0 for static boxes).
        box_kind: int32 [B], KIND_BUILDING or KIND_CAR.
        box_tint: float64 [B, 3] RGB albedo multiplier in [0, 1].
        box_tex_offset: float64 [B, 2] metres added to texture coordinates, so boxes do not look
            alike.
        ground_y: the ground plane is y = ground_y.
        background_z: the background is the plane z = background_z.
        textures: dict material name -> MipTexture, level 0 at TEXEL_M m per texel.
        style: the scene style (`STYLES`), which also selects the renderer's shading constants.
        box_yaw: float64 [B] yaw of each box's frame, or None for all 0 (axis-aligned boxes).
        box_origin: float64 [B, 3] origin of each box's frame at frame 0, or None for all 0.
        path: the StreetPath whose arclength and lateral offset are the street coordinates, or None
            for a straight street along z (street coordinates (x, z)).
        tracks: Tracks of the boxes that drive along `path` (their yaw and origin follow it), or
            None.
        shadow: ShadowMap of the ground, or None for no shadows.
    """

    box_min: np.ndarray
    box_max: np.ndarray
    box_velocity: np.ndarray
    box_kind: np.ndarray
    box_tint: np.ndarray
    box_tex_offset: np.ndarray
    ground_y: float
    background_z: float
    textures: dict
    style: str = "classic"
    box_yaw: np.ndarray = None
    box_origin: np.ndarray = None
    path: "StreetPath" = None
    tracks: "Tracks" = None
    shadow: "ShadowMap" = None

    def box_poses(self, frame):
        """Yaw float64 [B] and origin float64 [B, 3] of every box at integer or fractional
        `frame`."""
        if self.box_yaw is None:
            return np.zeros(len(self.box_kind)), frame * self.box_velocity
        yaw = self.box_yaw.copy()
        origin = self.box_origin + frame * self.box_velocity
        if self.tracks is not None:
            yaw[self.tracks.box], origin[self.tracks.box] = self.tracks.poses(self.path, frame)
        return yaw, origin

    def street_coordinates(self, x, z):
        """Lateral offset d, arclength s and street heading (rad) at world points (x, z) on the
        ground. [n] each."""
        if self.path is None:
            return x, z, np.zeros_like(x)
        return self.path.project(x, z)


def box_corners(box_min, box_max, yaw, origin):
    """World corners of boxes. float64 [B, 8, 3]; corner i has bit 0, 1, 2 = max along the box's x,
    y, z.

    Args:
        box_min, box_max: [B, 3] corners in the boxes' frames; yaw [B]; origin [B, 3]: the boxes'
            poses (`Scene.box_poses`).
    """
    corners = np.stack(
        [
            np.stack(
                [
                    box_max[:, 0] if i & 1 else box_min[:, 0],
                    box_max[:, 1] if i & 2 else box_min[:, 1],
                    box_max[:, 2] if i & 4 else box_min[:, 2],
                ],
                axis=-1,
            )
            for i in range(8)
        ],
        axis=1,
    )
    turned = np.flatnonzero(yaw != 0.0)
    corners[turned] = np.einsum("tij,tkj->tki", rotation_yaw(yaw[turned]), corners[turned])
    return corners + origin[:, None, :]


def rotation_yaw(yaw):
    """[..., 3, 3] rotation about the vertical axis that turns +z towards +x by `yaw` (rad), as a
    camera yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    zero, one = np.zeros_like(c), np.ones_like(c)
    return np.stack(
        [np.stack([c, zero, s], -1), np.stack([zero, one, zero], -1), np.stack([-s, zero, c], -1)],
        -2,
    )


def _periodic_noise(rng, size, octaves):
    """Multi-scale value noise on a periodic [size, size] grid, zero mean, unit standard deviation.

    Each octave is a random lattice upsampled with wrap-around padding, so the result tiles
    seamlessly.

    Args:
        rng: numpy Generator.
        size: texture side, a multiple of the coarsest lattice.
        octaves: list of (lattice cells per side, amplitude).

    Returns:
        float32 [size, size].
    """
    total = np.zeros((size, size), np.float32)
    for cells, amplitude in octaves:
        lattice = rng.standard_normal((cells, cells)).astype(np.float32)
        pad = 2
        padded = np.pad(lattice, pad, mode="wrap")
        step = size // cells
        up = cv2.resize(padded, ((cells + 2 * pad) * step,) * 2, interpolation=cv2.INTER_CUBIC)
        total += amplitude * up[pad * step : pad * step + size, pad * step : pad * step + size]
    return (total - total.mean()) / (total.std() + 1e-6)


@dataclasses.dataclass(frozen=True)
class MipTexture:
    """A periodic texture and its box-filtered mip levels, packed side by side in one atlas.

    Level l (2^l x 2^l texels of level 0 averaged, side S / 2^l) sits at columns `left[l]` .. and
    rows 1 .., framed by a one-texel wrap-around border, so that one bilinear `cv2.remap` over the
    atlas samples any level at any wrapped coordinate.

    Attributes:
        atlas: float32 [S + 2, sum_l (S / 2^l + 2)].
        left: int64 [L] first interior column of each level.
        size: float64 [L] side of each level in texels.
    """

    atlas: np.ndarray
    left: np.ndarray
    size: np.ndarray

    @property
    def levels(self):
        return len(self.left)


def _mip_texture(texture, levels):
    """Builds a MipTexture with `levels` levels from a periodic float [S, S] texture (S divisible by
    2^L)."""
    pyramid = [texture.astype(np.float32)]
    for _ in range(levels - 1):
        t = pyramid[-1]
        pyramid.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    side = texture.shape[0]
    atlas = np.zeros((side + 2, sum(p.shape[1] + 2 for p in pyramid)), np.float32)
    left, column = [], 0
    for level in pyramid:
        n = level.shape[0]
        atlas[: n + 2, column : column + n + 2] = np.pad(level, 1, mode="wrap")
        left.append(column + 1)
        column += n + 2
    return MipTexture(
        atlas=atlas,
        left=np.array(left, np.int64),
        size=np.array([p.shape[0] for p in pyramid], np.float64),
    )


def make_textures(rng, levels=5):
    """Intensity textures for each material, periodic, as mip pyramids.

    Coordinates: texel (col, row) = (u, v) / TEXEL_M for material coordinates (u, v) in metres.
      * "road": u = x - CURB_LEFT + 1 (so the street fits one period), v = z. Asphalt noise, a
        dashed centre line, solid edge lines.
      * "sidewalk": u = x, v = z. Paving slabs of 0.64 m with joints and noise.
      * "facade": u = horizontal coordinate along the wall, v = y. Bricks and a grid of windows.
      * "car": u = horizontal along the face, v = y. Fine noise (paint, dirt).
      * "background": u = x, v = y, scaled 64x coarser: large blotches (far hills, clouds).

    Args:
        rng: numpy Generator.
        levels: mip levels per texture.

    Returns:
        dict name -> MipTexture, intensities in about [0, 1.3].
    """
    s = TEXTURE_SIZE
    coords = (np.arange(s, dtype=np.float32) + 0.5) * TEXEL_M
    u, v = np.meshgrid(coords, coords)  # u varies along columns, v along rows
    fine = _periodic_noise(rng, s, [(16, 1.0), (64, 0.6), (256, 0.4)])

    road = 0.32 + 0.05 * fine
    x = u + CURB_LEFT - 1.0
    centre = (np.abs(x - LANE_DIVIDER_X) < 0.06) & (np.mod(v, 5.12) < 2.56)
    edges = (np.abs(x - (CURB_LEFT + 0.25)) < 0.08) | (np.abs(x - (CURB_RIGHT - 0.25)) < 0.08)
    road = np.where(centre | edges, 0.85 + 0.04 * fine, road)

    slab = 0.64
    joints = (np.mod(u, slab) < 0.04) | (np.mod(v, slab) < 0.04)
    slab_tone = _periodic_noise(rng, s, [(32, 1.0)])
    sidewalk = np.where(joints, 0.35, 0.58 + 0.05 * slab_tone + 0.04 * fine)

    brick_w, brick_h = 0.32, 0.08
    course = np.floor(v / brick_h)
    shifted = u + 0.5 * brick_w * np.mod(course, 2)
    mortar = (np.mod(shifted, brick_w) < 0.02) | (np.mod(v, brick_h) < 0.016)
    brick_tone = _periodic_noise(rng, s, [(64, 1.0)])
    facade = np.where(mortar, 0.8, 0.55 + 0.06 * brick_tone + 0.04 * fine)
    # Windows: 1.28 m wide on a 2.56 m pitch, 1.6 m tall on 20.48 / 6 = 3.41 m floors.
    floor_h = s * TEXEL_M / 6.0
    window = (
        (np.mod(u, 2.56) > 0.64)
        & (np.mod(u, 2.56) < 1.92)
        & (np.mod(v, floor_h) > 0.9)
        & (np.mod(v, floor_h) < 2.5)
    )
    facade = np.where(window, 0.15 + 0.08 * fine, facade)

    car = 0.75 + 0.06 * _periodic_noise(rng, s, [(32, 1.0), (128, 0.5)])
    background = 0.7 + 0.12 * _periodic_noise(rng, s, [(4, 1.0), (16, 0.5), (64, 0.25)])
    textures = {
        "road": road,
        "sidewalk": sidewalk,
        "facade": facade,
        "car": car,
        "background": background,
    }
    return {name: _mip_texture(np.clip(t, 0.0, 1.3), levels) for name, t in textures.items()}


def _buildings_along(rng, z_from, z_to, side):
    """Building boxes along one side of the street. side = +1 (right) or -1 (left). [n, 2, 3]
    (min, max)."""
    boxes = []
    z = z_from - rng.uniform(0.0, 20.0)
    while z < z_to:
        length = rng.uniform(8.0, 40.0)
        setback = rng.uniform(2.5, 9.0)  # sidewalk width in front of this building
        depth = rng.uniform(8.0, 16.0)
        height = rng.uniform(6.0, 25.0)
        near = (CURB_RIGHT + setback) if side > 0 else (CURB_LEFT - setback)
        far = near + side * depth
        boxes.append(
            [
                [min(near, far), CAMERA_HEIGHT - height, z],
                [max(near, far), CAMERA_HEIGHT, z + length],
            ]
        )
        # Gaps between buildings (side streets, courtyards) half of the time.
        z += length + (rng.uniform(2.0, 15.0) if rng.random() < 0.5 else 0.0)
    return boxes


def _parked_cars(rng, z_from, z_to, x_range):
    """Parked cars along one curb, with random spacing. List of (min, max) corners."""
    boxes = []
    height, length = CAR_SIZE_HL
    z = z_from + rng.uniform(0.0, 10.0)
    while z < z_to:
        if rng.random() < 0.6:
            boxes.append(
                [[x_range[0], CAMERA_HEIGHT - height, z], [x_range[1], CAMERA_HEIGHT, z + length]]
            )
        z += length + rng.uniform(1.0, 12.0)
    return boxes


def make_scene(rng, poses, moving_cars, frame_rate=KITTI_FRAME_RATE):
    """Builds the street around a camera trajectory.

    Args:
        rng: numpy Generator.
        poses: float64 [M, 4, 4] camera-to-world poses from `camera_trajectory`.
        moving_cars: if True, add cars that move independently: one ahead in the camera's lane,
            slightly faster than the camera, and oncoming cars in the other lane.
        frame_rate: frames per second of `poses` (> 0); the moving cars' speeds per frame scale with
            `10 / frame_rate`, as the camera's do.

    Returns:
        Scene.
    """
    frames = poses.shape[0]
    z_end = float(poses[-1, 2, 3])
    boxes, velocities, kinds = [], [], []

    def add(new_boxes, kind, velocity=(0.0, 0.0, 0.0)):
        boxes.extend(new_boxes)
        kinds.extend([kind] * len(new_boxes))
        velocities.extend([velocity] * len(new_boxes))

    for side in (1, -1):
        add(_buildings_along(rng, -30.0, z_end + STREET_AHEAD_M, side), KIND_BUILDING)
    add(_parked_cars(rng, -20.0, z_end + STREET_AHEAD_M, PARKED_RIGHT_X), KIND_CAR)
    add(_parked_cars(rng, -20.0, z_end + STREET_AHEAD_M, PARKED_LEFT_X), KIND_CAR)
    if moving_cars:
        height, length = CAR_SIZE_HL
        speeds = (
            np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) if frames > 1 else np.ones(1)
        )
        # The car ahead is always faster than the camera, so it never comes closer than its start
        # distance.
        per_frame = KITTI_FRAME_RATE / frame_rate
        lead_speed = float(speeds.max()) + rng.uniform(0.1, 0.4) * per_frame
        z0 = rng.uniform(12.0, 30.0)
        add(
            [
                [
                    [OWN_LANE_X[0], CAMERA_HEIGHT - height, z0],
                    [OWN_LANE_X[1], CAMERA_HEIGHT, z0 + length],
                ]
            ],
            KIND_CAR,
            (0.0, 0.0, lead_speed),
        )
        # Oncoming cars share one speed so that they never run into each other.
        oncoming_speed = -rng.uniform(0.6, 1.5) * per_frame
        z_far = z_end + STREET_AHEAD_M - oncoming_speed * frames
        add(_parked_cars(rng, 5.0, z_far, ONCOMING_LANE_X), KIND_CAR, (0.0, 0.0, oncoming_speed))

    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 2, 3)
    kinds = np.asarray(kinds, dtype=np.int32)
    count = len(kinds)
    building_tints = rng.uniform(0.55, 1.0, (count, 3)) * rng.uniform(0.8, 1.0, (count, 1))
    car_colours = rng.uniform(0.1, 1.0, (count, 3))
    tints = np.where((kinds == KIND_CAR)[:, None], car_colours, building_tints)
    return Scene(
        box_min=boxes[:, 0],
        box_max=boxes[:, 1],
        box_velocity=np.asarray(velocities, np.float64),
        box_kind=kinds,
        box_tint=tints,
        box_tex_offset=rng.uniform(0.0, 20.48, (count, 2)),
        ground_y=CAMERA_HEIGHT,
        background_z=z_end + BACKGROUND_MARGIN_M,
        textures=make_textures(rng),
    )


# --- The "kitti" style: a curving street, a drive of varying speed, textures with contrast at every scale. ---

# Street heading stays within this of the world z axis, so that every ray of a KITTI-like field of
# view (half-angle 41 degrees) still points towards the background plane.
MAX_HEADING = np.deg2rad(40.0)
# The street starts this far behind the first camera (the classic street starts 20-30 m behind it).
STREET_BEHIND_M = 40.0
# A straight building beside a curve comes nearer to the street at its ends by length^2 /
# (8 radius); lengths are capped so that this stays below 0.8 m, less than the narrowest sidewalk
# (2.5 m).
MAX_BUILDING_SAGITTA_M = 0.8
# Fastest camera speed of the kitti style, m/s (KITTI's city and residential drives reach about 15).
MAX_SPEED_MPS = 15.0
SHADOW_TEXEL_M = 0.2
# Gaps between cars (metres): parked ones close up as in the classic style; oncoming traffic is a
# car every 40 m or so, as on KITTI's city streets, not a queue.
PARKED_GAP_M = (1.0, 12.0)
ONCOMING_GAP_M = (8.0, 60.0)
# `StreetPath.project` keeps its answer exact up to this lateral distance from the street (beyond
# the widest street, its buildings and their shadows); farther points get coordinates of a nearby
# piece.
_PROJECT_REACH_M = 80.0


@dataclasses.dataclass(frozen=True)
class StreetPath:
    """A street centreline of straight and circular pieces joined with a continuous heading.

    Street coordinates: arclength s (metres) and lateral offset d (metres, positive to the right,
    the camera's x). Heading psi is a yaw as `rotation_yaw`'s: the street runs along (sin psi, cos
    psi) in world (x, z) and its right is (cos psi, -sin psi). Beyond its ends the first and last
    pieces continue.

    Attributes:
        start: float64 [K] arclength at which each piece starts (increasing; piece k ends where k +
            1 starts).
        x0, z0, heading0: float64 [K] position and heading at the start of each piece.
        curvature: float64 [K] 1 / radius, positive turning right, 0 for a straight.
    """

    start: np.ndarray
    x0: np.ndarray
    z0: np.ndarray
    heading0: np.ndarray
    curvature: np.ndarray

    def _piece(self, s):
        return np.clip(np.searchsorted(self.start, s, side="right") - 1, 0, len(self.start) - 1)

    def point(self, s, d=0.0):
        """World (x, z) and heading of the street point at arclength s and lateral offset d. float64
        [n] each."""
        s = np.asarray(s, np.float64)
        k = self._piece(s)
        ds = s - self.start[k]
        turn = self.curvature[k] * ds
        # Chord of the arc: length ds * sinc(turn / 2) along the mean heading (exact for straights
        # too).
        chord = ds * np.sinc(turn / (2.0 * np.pi))
        middle = self.heading0[k] + 0.5 * turn
        heading = self.heading0[k] + turn
        x = self.x0[k] + chord * np.sin(middle) + d * np.cos(heading)
        z = self.z0[k] + chord * np.cos(middle) - d * np.sin(heading)
        return x, z, heading

    def project(self, x, z):
        """Street coordinates (d, s) of world points (x, z): the nearest piece point (its normal
        through them).

        Each point is projected onto the pieces that can hold it: a point d metres beside the street
        lies within |d| sin(MAX_HEADING) of its piece's span along world z (the street runs
        forwards), so pieces whose span is farther than that for |d| <= `_PROJECT_REACH_M` are
        skipped. It belongs to the piece whose arclength range holds its projection (the pieces' end
        normals coincide, so exactly one does within a radius of the centreline), else to the
        nearest range. Which pieces are tried depends on the point alone, so a surface point gets
        the same coordinates from every camera.

        Args:
            x, z: [n] world coordinates.

        Returns:
            d, s, and the street's heading there: float32 [n] each.
        """
        # float32 throughout: millimetres at a few kilometres, twice as fast as float64 per ground
        # pixel.
        f32 = np.float32
        x = np.asarray(x, f32)
        z = np.asarray(z, f32)
        best_outside = np.full(x.shape, np.inf, f32)
        d_out, s_out, heading_out = (np.zeros(x.shape, f32) for _ in range(3))
        ends = np.append(self.start[1:], np.inf)
        reach = _PROJECT_REACH_M * np.sin(MAX_HEADING)
        span_lo = np.append(-np.inf, self.z0[1:]) - reach
        span_hi = np.append(self.z0[1:], np.inf) + reach
        for k in range(len(self.start)):
            near = np.flatnonzero((z > span_lo[k]) & (z < span_hi[k]))
            if near.size == 0:
                continue
            kappa, psi0 = self.curvature[k], self.heading0[k]
            dx, dz = x[near] - f32(self.x0[k]), z[near] - f32(self.z0[k])
            if kappa == 0.0:
                along = dx * f32(np.sin(psi0)) + dz * f32(np.cos(psi0))
                d = dx * f32(np.cos(psi0)) - dz * f32(np.sin(psi0))
                heading = f32(psi0)
            else:
                # Centre of the circle: the start point plus the radius along the normal towards the
                # turn.
                sign = np.sign(kappa)
                wx, wz = dx - f32(np.cos(psi0) / kappa), dz + f32(np.sin(psi0) / kappa)
                d = f32(1.0 / kappa) - f32(sign) * np.hypot(wx, wz)
                turn = np.arctan2(f32(sign) * wz, f32(-sign) * wx) - f32(psi0)
                turn = np.remainder(turn + f32(np.pi), f32(2.0 * np.pi)) - f32(np.pi)
                along = turn / f32(kappa)
                heading = f32(psi0) + turn
            lo = -np.inf if k == 0 else 0.0
            outside = np.maximum(
                np.maximum(f32(lo) - along, along - f32(ends[k] - self.start[k])), f32(0.0)
            )
            better = outside < best_outside[near]
            chosen = near[better]
            best_outside[chosen] = outside[better]
            d_out[chosen] = d[better]
            s_out[chosen] = f32(self.start[k]) + along[better]
            heading_out[chosen] = heading if np.ndim(heading) == 0 else heading[better]
        return d_out, s_out, heading_out

    def max_curvature(self, s_from, s_to):
        """Largest |curvature| of the pieces that overlap [s_from, s_to]."""
        first, last = self._piece(np.array([s_from, s_to]))
        return float(np.abs(self.curvature[first : last + 1]).max())


def street_path(rng, s_from, s_to):
    """Alternating straights (10-70 m) and arcs (radius 50-250 m, turning 10-35 degrees), heading
    within +-MAX_HEADING, covering arclengths [s_from, s_to]; it starts at the world origin along
    +z. StreetPath.

    Boxes along a straight of heading exactly 0 are axis-aligned, which the renderer tests for
    fastest."""
    starts, xs, zs, headings, curvatures = [], [], [], [], []
    s, x, z, psi = s_from, 0.0, 0.0, 0.0
    straight = rng.random() < 0.5
    while not starts or s < s_to:
        if straight:
            kappa, length = 0.0, rng.uniform(10.0, 70.0)
        else:
            radius, turn = rng.uniform(50.0, 250.0), rng.uniform(np.deg2rad(10.0), np.deg2rad(35.0))
            sign = rng.choice([-1.0, 1.0])
            if abs(psi + sign * turn) > MAX_HEADING:
                sign = -sign
            kappa, length = sign / radius, turn * radius
        starts.append(s)
        xs.append(x)
        zs.append(z)
        headings.append(psi)
        curvatures.append(kappa)
        piece = StreetPath(*(np.array([v[-1]]) for v in (starts, xs, zs, headings, curvatures)))
        x, z, psi = (float(v[0]) for v in piece.point(np.array([s + length])))
        s += length
        straight = not straight
    return StreetPath(*(np.array(v, np.float64) for v in (starts, xs, zs, headings, curvatures)))


def _speed_profile(rng, t):
    """Camera speed in metres per KITTI frame at KITTI-frame times `t` [M]: it eases between targets
    3-7 s apart, drawn as a near-stop (15 %), slow traffic (25 %) or a cruise of 5-15 m/s, at most 8
    m/s from the last."""
    knots_t = [-rng.uniform(0.0, 50.0)]
    knots_v = []
    while True:
        draw = rng.random()
        if draw < 0.15:
            target = rng.uniform(0.0, 0.8)
        elif draw < 0.4:
            target = rng.uniform(1.0, 5.0)
        else:
            target = rng.uniform(5.0, MAX_SPEED_MPS)
        if knots_v:
            target = float(np.clip(target, knots_v[-1] - 8.0, knots_v[-1] + 8.0))
        knots_v.append(target)
        if knots_t[-1] > t[-1]:
            break
        knots_t.append(knots_t[-1] + rng.uniform(30.0, 70.0))
    knots_t, knots_v = np.array(knots_t), np.array(knots_v)
    j = np.clip(np.searchsorted(knots_t, t, side="right") - 1, 0, len(knots_t) - 2)
    w = (t - knots_t[j]) / (knots_t[j + 1] - knots_t[j])
    ease = 0.5 - 0.5 * np.cos(np.pi * np.clip(w, 0.0, 1.0))
    return (knots_v[j] + (knots_v[j + 1] - knots_v[j]) * ease) / KITTI_FRAME_RATE


@dataclasses.dataclass(frozen=True)
class KittiDrive:
    """The camera's drive along a street path.

    Attributes:
        path: StreetPath.
        arclength: float64 [M] the camera's street arclength per frame.
        poses: float64 [M, 4, 4] camera-to-world poses.
    """

    path: StreetPath
    arclength: np.ndarray
    poses: np.ndarray


def kitti_trajectory(rng, frames, frame_rate=KITTI_FRAME_RATE):
    """A drive along a curving street, at speeds between near-stops and 15 m/s (`_speed_profile`).

    The camera keeps to its lane (centred on the path, wandering by up to 0.3 m) and looks along it,
    so its yaw turns with the street (tens of degrees on an arc); pitch, roll and bounce oscillate
    as in `camera_trajectory`, weaker when slow. Everything is a function of time in KITTI frames,
    so a higher `frame_rate` samples the same drive more densely.

    Args:
        rng: numpy Generator.
        frames: number of frames M >= 1.
        frame_rate: frames per second (> 0).

    Returns:
        KittiDrive.
    """
    t = np.arange(frames, dtype=np.float64) * (KITTI_FRAME_RATE / frame_rate)
    speed = _speed_profile(rng, t)
    arclength = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])
    # Far enough ahead for the visible street and for oncoming cars that start beyond it.
    ahead = arclength[-1] + STREET_AHEAD_M + 1.5 * (t[-1] + 1.0) + 60.0
    path = street_path(rng, -STREET_BEHIND_M, ahead)

    def wave(amplitude, period_lo, period_hi, x):
        return amplitude * np.sin(
            2.0 * np.pi * x / rng.uniform(period_lo, period_hi) + rng.uniform(0.0, 2.0 * np.pi)
        )

    wander = rng.uniform(0.05, 0.3)
    wander_period = rng.uniform(40.0, 120.0)
    wander_phase = rng.uniform(0.0, 2.0 * np.pi)
    phase = 2.0 * np.pi * arclength / wander_period + wander_phase
    lateral = wander * np.sin(phase)
    lateral_slope = wander * 2.0 * np.pi / wander_period * np.cos(phase)
    # A car bounces and rolls less when slow.
    agitation = np.clip(speed * KITTI_FRAME_RATE / 8.0, 0.2, 1.0)
    pitch = agitation * wave(np.deg2rad(rng.uniform(0.2, 0.6)), 8.0, 20.0, t)
    roll = agitation * wave(np.deg2rad(rng.uniform(0.1, 0.3)), 10.0, 25.0, t)
    bounce = agitation * wave(0.02, 6.0, 12.0, t)
    x, z, heading = path.point(arclength, lateral)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for k in range(frames):
        poses[k, :3, :3] = _rotation_yaw_pitch_roll(
            heading[k] + np.arctan(lateral_slope[k]), pitch[k], roll[k]
        )
        poses[k, :3, 3] = [x[k], bounce[k], z[k]]
    return KittiDrive(path=path, arclength=arclength, poses=poses)


@dataclasses.dataclass(frozen=True)
class Tracks:
    """Boxes that drive along the street: box `box[i]` is at arclength `s0[i] + frame * speed[i]`,
    lateral offset `d[i]`, turned with the street.

    Attributes:
        box: int64 [T] box indices; s0, speed (metres per frame), d: float64 [T].
    """

    box: np.ndarray
    s0: np.ndarray
    speed: np.ndarray
    d: np.ndarray

    def poses(self, path, frame):
        """Yaw [T] and origin [T, 3] of the tracked boxes at `frame`."""
        x, z, heading = path.point(self.s0 + frame * self.speed, self.d)
        return heading, np.stack([x, np.zeros_like(x), z], axis=1)


@dataclasses.dataclass(frozen=True)
class ShadowMap:
    """How much of the sun the ground misses, on a raster in street coordinates.

    Street coordinates keep the raster small along any street (a world-aligned one would grow with
    the area a curving street sweeps), and the renderer computes them for every ground pixel anyway.

    Attributes:
        coverage: uint8 [rows, cols], 255 where a box hides the sun; row r, column c is the ground
            point at arclength s0 + r * texel and lateral offset d0 + c * texel. Outside the raster
            the ground is lit.
        s0, d0: street coordinates of texel (0, 0); texel: metres per texel.
    """

    coverage: np.ndarray
    s0: float
    d0: float
    texel: float


def make_shadow_map(path, box_min, box_max, yaw, origin, ground_y, texel=SHADOW_TEXEL_M):
    """Rasterises the ground shadows of static boxes under the fixed `SUN`.

    A ground point is in a box's shadow when the segment from it towards the sun, up to the box's
    top, passes through the box: the convex hull of the footprint and the footprint shifted away
    from the sun by the box's height times the sun's horizontal slope. Its corners are mapped to
    street coordinates (where the street curves, the hull's edges bend a little with it). Edges are
    softened by one texel (a penumbra).

    Args:
        path: StreetPath of the street coordinates.
        box_min, box_max: [B, 3] local corners; yaw [B]; origin [B, 3]: the static boxes' poses.
        ground_y: the ground plane y.
        texel: metres per texel.

    Returns:
        ShadowMap.
    """
    # Corners 0, 1, 5, 4 (one on each vertical edge) go round the footprint; their world (x, z).
    footprints = box_corners(box_min, box_max, yaw, origin)[:, [0, 1, 5, 4]][..., [0, 2]]
    height = ground_y - box_min[:, 1]
    slope = SUN[[0, 2]] / -SUN[1]
    shifted = footprints - height[:, None, None] * slope
    corners = np.concatenate([footprints, shifted], axis=1).reshape(
        -1, 2
    )  # [B * 8, 2] world (x, z)
    d, s, _ = path.project(corners[:, 0], corners[:, 1])
    street = np.stack([d, s], axis=1).astype(np.float64)
    lo = street.min(axis=0) - 1.0
    cols, rows = (int(np.ceil(n)) + 1 for n in (street.max(axis=0) + 1.0 - lo) / texel)
    mask = np.zeros((rows, cols), np.uint8)
    bits = 4  # sub-texel vertex precision of cv2.fillConvexPoly
    for box in ((street - lo) / texel * 2**bits).reshape(-1, 8, 2):
        cv2.fillConvexPoly(mask, cv2.convexHull(np.round(box).astype(np.int32)), 255, shift=bits)
    coverage = cv2.GaussianBlur(mask, (0, 0), 1.0)
    return ShadowMap(coverage=coverage, s0=float(lo[1]), d0=float(lo[0]), texel=texel)


def _smoothstep(lo, hi, x):
    w = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return w * w * (3.0 - 2.0 * w)


def _wrapped_offset(values, centre, period):
    """Signed distance from `centre` to `values` on a circle of circumference `period`, in
    [-period/2, period/2)."""
    return np.mod(values - centre + 0.5 * period, period) - 0.5 * period


def _cell_tones(rng, u, v, cell_u, cell_v, shift_u=None):
    """A random tone (standard normal) per cell of a periodic cell grid (slabs, bricks). [S, S]."""
    period = TEXTURE_SIZE * TEXEL_M
    if shift_u is not None:
        u = u + shift_u
    cols, rows = int(round(period / cell_u)), int(round(period / cell_v))
    table = rng.standard_normal((rows, cols)).astype(np.float32)
    return table[
        np.floor(v / cell_v).astype(np.int64) % rows, np.floor(u / cell_u).astype(np.int64) % cols
    ]


def _random_rectangles(rng, coords, count, half_u, half_v, tone):
    """A sum of `count` periodic rectangles of random centre, half sizes in `half_u`, `half_v`
    (ranges, metres) and tone +-`tone` (range): patches, repairs, decals. [S, S] over texel centres
    `coords` [S] (metres)."""
    period = TEXTURE_SIZE * TEXEL_M
    total = np.zeros((len(coords), len(coords)), np.float32)
    for _ in range(count):
        cu, cv = rng.uniform(0.0, period, 2)
        hu, hv = rng.uniform(*half_u), rng.uniform(*half_v)
        columns = np.abs(_wrapped_offset(coords, cu, period)) < hu
        rows = np.abs(_wrapped_offset(coords, cv, period)) < hv
        total[np.ix_(rows, columns)] += rng.choice([-1.0, 1.0]) * rng.uniform(*tone)
    return total


def _window_columns(rng, u, width, gap):
    """Irregular window columns along a period: (inside a window [S, S] bool, column number [S, S]
    int)."""
    period = TEXTURE_SIZE * TEXEL_M
    edges, x = [], rng.uniform(0.0, gap[1])
    while True:
        w = rng.uniform(*width)
        if x + w > period - gap[0]:
            break
        edges.append((x, x + w))
        x += w + rng.uniform(*gap)
    inside = np.zeros(u.shape, bool)
    column = np.zeros(u.shape, np.int64)
    for k, (lo, hi) in enumerate(edges):
        here = (u >= lo) & (u < hi)
        inside |= here
        column[here] = k
    return inside, column


def _kitti_road_texture(rng, coords, u, v, coarse, medium, fine):
    """The kitti road texture [S, S]: asphalt, stains, repairs, cracks and worn lane markings."""
    road = 0.42 + 0.1 * coarse + 0.18 * medium + 0.1 * fine
    stains = _periodic_noise(rng, TEXTURE_SIZE, [(8, 1.0), (32, 0.6)])  # oil stains, damp patches
    road -= 0.12 * _smoothstep(0.6, 1.4, stains)
    road += _random_rectangles(rng, coords, 40, (0.2, 1.5), (0.3, 2.5), (0.08, 0.18))  # repairs
    cracks = _periodic_noise(rng, TEXTURE_SIZE, [(16, 1.0), (64, 0.5)])
    road -= 0.15 * np.exp(-((cracks / 0.08) ** 2))  # cracks along the noise's zero crossings
    x = u + CURB_LEFT - 1.0
    centre = (np.abs(x - LANE_DIVIDER_X) < 0.06) & (np.mod(v, 5.12) < 2.56)
    edges = (np.abs(x - (CURB_LEFT + 0.25)) < 0.08) | (np.abs(x - (CURB_RIGHT - 0.25)) < 0.08)
    return np.where(centre | edges, 0.8 - 0.12 * _smoothstep(0.3, 1.2, coarse) + 0.03 * fine, road)


def _kitti_sidewalk_texture(rng, u, v, coarse, medium, fine):
    """The kitti sidewalk texture [S, S]: slabs of varied tone between dark joints."""
    slab = 0.64
    joints = (np.mod(u, slab) < 0.04) | (np.mod(v, slab) < 0.04)
    sidewalk = (
        0.58
        + 0.1 * _cell_tones(rng, u, v, slab, slab)
        + 0.07 * coarse
        + 0.06 * medium
        + 0.05 * fine
    )
    return np.where(joints, 0.3 + 0.03 * fine, sidewalk)


def _kitti_brick_wall(rng, u, v, coarse, fine):
    """The kitti facade's wall [S, S]: bricks of varied tone in light mortar, weathered and
    rain-streaked."""
    brick_w, brick_h = 0.32, 0.08
    course = np.floor(v / brick_h)
    shift = 0.5 * brick_w * np.mod(course, 2)
    mortar = (np.mod(u + shift, brick_w) < 0.02) | (np.mod(v, brick_h) < 0.016)
    # Rain streaks run down: one row of noise, the same all the way down the wall.
    streaks = _periodic_noise(rng, TEXTURE_SIZE, [(64, 1.0), (128, 0.5)])[:1]
    streaks = streaks * _smoothstep(-0.5, 1.0, coarse)
    facade = (
        0.52
        + 0.05 * _cell_tones(rng, u, v, brick_w, brick_h, shift)
        + 0.1 * coarse
        + 0.05 * streaks
        + 0.03 * fine
    )
    return np.where(mortar, facade + 0.12, facade)


def _kitti_facade_texture(rng, u, v, coarse, medium, fine):
    """The kitti facade texture [S, S]: brick wall, floor cornices, framed windows with glass and
    blinds."""
    facade = _kitti_brick_wall(rng, u, v, coarse, fine)
    floor_h = TEXTURE_SIZE * TEXEL_M / 6.0
    floor = np.floor(v / floor_h).astype(np.int64)
    in_floor = v - floor * floor_h
    facade = np.where(in_floor < 0.18, 0.72 + 0.04 * medium, facade)  # cornice at every floor
    window, column = _window_columns(rng, u, (0.7, 1.8), (0.6, 2.4))
    framed = window & (in_floor > 0.82) & (in_floor < 2.58)
    pane = window & (in_floor > 0.9) & (in_floor < 2.5)
    # Frames 8 cm wide: the column shrunk by a frame on both sides is the pane.
    pane &= np.roll(window, 2, axis=1) & np.roll(window, -2, axis=1)
    facade = np.where(framed, 0.78 + 0.03 * fine, facade)
    # Glass: dark, with reflections that vary from window to window and across each pane; some
    # blinds down.
    per_window = rng.standard_normal((6, 64)).astype(np.float32)
    blind = np.clip(rng.uniform(-1.2, 0.6, (6, 64)), 0.0, None).astype(np.float32)
    key = (floor % 6, column % 64)
    glass = 0.22 + 0.06 * per_window[key] + 0.05 * medium + 0.04 * coarse
    glass = np.where(in_floor > 2.5 - 1.6 * blind[key], 0.6 + 0.04 * medium, glass)
    return np.where(pane, glass, facade)


def _kitti_car_texture(rng, coords, u, v, medium, fine):
    """The kitti car paint texture [S, S]: dirt over 0.3-2.5 m, panels and decals, seams, fine
    noise."""
    dirt = _periodic_noise(rng, TEXTURE_SIZE, [(8, 1.0), (16, 0.8), (32, 0.6)])
    car = 0.6 + 0.1 * dirt + 0.04 * medium + 0.02 * fine
    # Panels and decals.
    car += _random_rectangles(rng, coords, 12, (0.15, 0.8), (0.05, 0.3), (0.06, 0.14))
    seams = (np.mod(u, 1.05) < 0.03) | (np.abs(np.mod(v, 0.7) - 0.35) < 0.015)
    return np.where(seams, car - 0.15, car)


def make_kitti_textures(rng, levels=5):
    """The kitti style's intensity textures: contrast at every scale, from 8 cm grain to 5 m
    blotches.

    Material coordinates as `make_textures` (road u = street lateral offset - CURB_LEFT + 1, v =
    arclength). Nothing repeats within a period but bricks and slabs, whose tones vary, so that a
    photometric match has one answer.
      * "road": asphalt whose tone wanders over metres, dark stains, repaired patches with sharp
        edges, cracks, grain, worn lane markings.
      * "sidewalk": 0.64 m slabs of varied tone, dark joints, dirt.
      * "facade": bricks of varied tone, weathering and rain streaks over metres, irregular window
        columns with light frames, each window's glass and blind its own, floor cornices.
      * "car": paint with dirt at 0.3-2.5 m, panels and decals, seams, fine noise (windows, wheels
        and the sill are shaded).
      * "background": large blotches, as classic.
    Every texture stays within (0.12, 0.9), so tint and shading cannot clip it.

    Args:
        rng: numpy Generator.
        levels: mip levels per texture.

    Returns:
        dict name -> MipTexture.
    """
    s = TEXTURE_SIZE
    coords = (np.arange(s, dtype=np.float32) + 0.5) * TEXEL_M
    u, v = np.meshgrid(coords, coords)
    coarse = _periodic_noise(rng, s, [(4, 1.0), (8, 0.8), (16, 0.6)])  # 5.1, 2.6 and 1.3 m
    medium = _periodic_noise(rng, s, [(32, 1.0), (64, 0.7)])  # 0.64 and 0.32 m
    fine = _periodic_noise(rng, s, [(128, 1.0), (256, 0.6)])  # grain of 16 and 8 cm
    # One statement per texture, in this order: each draws from `rng`, so the order fixes the
    # textures.
    road = _kitti_road_texture(rng, coords, u, v, coarse, medium, fine)
    sidewalk = _kitti_sidewalk_texture(rng, u, v, coarse, medium, fine)
    facade = _kitti_facade_texture(rng, u, v, coarse, medium, fine)
    car = _kitti_car_texture(rng, coords, u, v, medium, fine)
    background = 0.62 + 0.12 * _periodic_noise(rng, s, [(4, 1.0), (16, 0.5), (64, 0.25)])
    textures = {
        "road": road,
        "sidewalk": sidewalk,
        "facade": facade,
        "car": car,
        "background": background,
    }
    # A smooth squash into [0.12, 0.9] rather than a clip: no flat plateaus where the layers add up.
    low, high = 0.12, 0.9
    middle, half = 0.5 * (low + high), 0.5 * (high - low)
    return {
        name: _mip_texture(middle + half * np.tanh((t - middle) / half), levels)
        for name, t in textures.items()
    }


def _placed_box(path, s_mid, d, extent_min, extent_max):
    """A box turned with the street at (s_mid, d): (local min, local max, yaw, origin)."""
    x, z, heading = path.point(np.array([s_mid]), d)
    return extent_min, extent_max, float(heading[0]), [float(x[0]), 0.0, float(z[0])]


def _kitti_buildings(rng, path, s_from, s_to, side):
    """Buildings along one side of a curving street, as `_buildings_along`. List of `_placed_box`
    tuples."""
    boxes = []
    s = s_from - rng.uniform(0.0, 20.0)
    while s < s_to:
        length = rng.uniform(8.0, 40.0)
        kappa = path.max_curvature(s - 5.0, s + length + 5.0)
        if kappa > 0.0:
            length = min(length, max(6.0, np.sqrt(8.0 * MAX_BUILDING_SAGITTA_M / kappa)))
        setback = rng.uniform(2.5, 9.0)
        depth = rng.uniform(8.0, 16.0)
        height = rng.uniform(6.0, 25.0)
        near = (CURB_RIGHT + setback) if side > 0 else (CURB_LEFT - setback)
        lo, hi = sorted([0.0, side * depth])
        boxes.append(
            _placed_box(
                path,
                s + 0.5 * length,
                near,
                [lo, CAMERA_HEIGHT - height, -0.5 * length],
                [hi, CAMERA_HEIGHT, 0.5 * length],
            )
        )
        s += length + (rng.uniform(2.0, 15.0) if rng.random() < 0.5 else 0.0)
    return boxes


def _kitti_cars(rng, s_from, s_to, lane, gap):
    """Cars along a lane (d_lo, d_hi): each slot of a car and a gap drawn from `gap` (metres) holds
    one with probability 0.6. Returns (arclengths of their centres, the lane's centre d, its half
    width)."""
    _, length = CAR_SIZE_HL
    centres = []
    s = s_from + rng.uniform(0.0, 10.0)
    while s < s_to:
        if rng.random() < 0.6:
            centres.append(s + 0.5 * length)
        s += length + rng.uniform(*gap)
    return centres, 0.5 * (lane[0] + lane[1]), 0.5 * (lane[1] - lane[0])


def _car_extent(half_width):
    height, length = CAR_SIZE_HL
    return [-half_width, CAMERA_HEIGHT - height, -0.5 * length], [
        half_width,
        CAMERA_HEIGHT,
        0.5 * length,
    ]


def _kitti_static_boxes(rng, path, s_end):
    """Buildings and parked cars up to `s_end` + STREET_AHEAD_M: (placed boxes, kinds), lists."""
    placed, kinds = [], []
    for side in (1, -1):
        new = _kitti_buildings(rng, path, -30.0, s_end + STREET_AHEAD_M, side)
        placed += new
        kinds += [KIND_BUILDING] * len(new)
    for lane in (PARKED_RIGHT_X, PARKED_LEFT_X):
        centres, d, half_width = _kitti_cars(rng, -20.0, s_end + STREET_AHEAD_M, lane, PARKED_GAP_M)
        placed += [_placed_box(path, c, d, *_car_extent(half_width)) for c in centres]
        kinds += [KIND_CAR] * len(centres)
    return placed, kinds


def _kitti_traffic(rng, drive, frame_rate):
    """The moving cars: a lead car in the camera's lane and oncoming cars. Lists (s0, speed, d) per
    car."""
    frames = len(drive.arclength)
    s_end = float(drive.arclength[-1])
    per_frame = KITTI_FRAME_RATE / frame_rate
    steps = np.diff(drive.arclength) if frames > 1 else np.zeros(1)
    # The car ahead is always faster than the camera, so it never comes closer than its start
    # distance.
    lead_speed = float(steps.max()) + rng.uniform(0.1, 0.4) * per_frame
    track_s0 = [rng.uniform(12.0, 30.0) + 0.5 * CAR_SIZE_HL[1]]
    track_speed = [lead_speed]
    track_d = [0.5 * (OWN_LANE_X[0] + OWN_LANE_X[1])]
    oncoming_speed = -rng.uniform(0.6, 1.5) * per_frame
    s_far = s_end + STREET_AHEAD_M - oncoming_speed * frames
    centres, d, _ = _kitti_cars(rng, 5.0, s_far, ONCOMING_LANE_X, ONCOMING_GAP_M)
    track_s0 += centres
    track_speed += [oncoming_speed] * len(centres)
    track_d += [d] * len(centres)
    return track_s0, track_speed, track_d


def _stack_boxes(placed):
    """`_placed_box` tuples as arrays: box_min [B, 3], box_max [B, 3], yaw [B], origin [B, 3],
    float64."""
    count = len(placed)
    box_min = np.array([p[0] for p in placed], np.float64).reshape(count, 3)
    box_max = np.array([p[1] for p in placed], np.float64).reshape(count, 3)
    yaw = np.array([p[2] for p in placed], np.float64)
    origin = np.array([p[3] for p in placed], np.float64).reshape(count, 3)
    return box_min, box_max, yaw, origin


def make_kitti_scene(rng, drive, moving_cars, frame_rate=KITTI_FRAME_RATE):
    """Builds the kitti-style street along `drive.path`, as `make_scene` builds the classic one.

    Buildings and parked cars are static boxes turned with the street; the lead car and the oncoming
    cars are `Tracks` that follow their lanes. Static boxes cast shadows on the ground
    (`make_shadow_map`).

    Args:
        rng: numpy Generator.
        drive: KittiDrive from `kitti_trajectory`.
        moving_cars: add a lead car in the camera's lane, always faster than the camera, and
            oncoming cars.
        frame_rate: frames per second of the drive (> 0); the cars' speeds per frame scale with 10 /
            frame_rate.

    Returns:
        Scene.
    """
    path = drive.path
    placed, kinds = _kitti_static_boxes(rng, path, float(drive.arclength[-1]))
    static = len(placed)
    track_s0, track_speed, track_d = [], [], []
    if moving_cars:
        track_s0, track_speed, track_d = _kitti_traffic(rng, drive, frame_rate)
    tracks = Tracks(
        box=np.arange(static, static + len(track_s0)),
        s0=np.array(track_s0, np.float64),
        speed=np.array(track_speed, np.float64),
        d=np.array(track_d, np.float64),
    )
    lane_half = 0.5 * (OWN_LANE_X[1] - OWN_LANE_X[0])
    placed += [(*_car_extent(lane_half), 0.0, [0.0, 0.0, 0.0]) for _ in track_s0]
    kinds += [KIND_CAR] * len(track_s0)

    count = len(kinds)
    kinds = np.asarray(kinds, np.int32)
    box_min, box_max, yaw, origin = _stack_boxes(placed)
    if len(track_s0):
        yaw[tracks.box], origin[tracks.box] = tracks.poses(path, 0)
    building_tints = rng.uniform(0.6, 1.0, (count, 3)) * rng.uniform(0.85, 1.0, (count, 1))
    car_colours = rng.uniform(0.4, 1.0, (count, 3))
    tints = np.where((kinds == KIND_CAR)[:, None], car_colours, building_tints)
    # The far background lies beyond every camera and box, whichever way the street turns.
    far_z = max(float(drive.poses[:, 2, 3].max()), float(origin[:, 2].max()))
    return Scene(
        box_min=box_min,
        box_max=box_max,
        box_velocity=np.zeros((count, 3)),
        box_kind=kinds,
        box_tint=tints,
        box_tex_offset=rng.uniform(0.0, 20.48, (count, 2)),
        ground_y=CAMERA_HEIGHT,
        background_z=far_z + BACKGROUND_MARGIN_M,
        textures=make_kitti_textures(rng),
        style="kitti",
        box_yaw=yaw,
        box_origin=origin,
        path=path,
        tracks=tracks if len(track_s0) else None,
        shadow=make_shadow_map(
            path, box_min[:static], box_max[:static], yaw[:static], origin[:static], CAMERA_HEIGHT
        ),
    )


def make_drive(rng, frames, moving_cars, frame_rate=KITTI_FRAME_RATE, style=STYLES[0]):
    """A camera trajectory and the scene around it, in one of `STYLES`.

    Args:
        rng: numpy Generator.
        frames: number of frames M >= 1.
        moving_cars: add independently moving cars.
        frame_rate: frames per second (> 0).
        style: "kitti" or "classic" (module docstring).

    Returns:
        (poses float64 [M, 4, 4] camera-to-world in the street frame, Scene).

    Raises:
        ValueError: for an unknown style.
    """
    if style == "classic":
        poses = camera_trajectory(rng, frames, frame_rate)
        return poses, make_scene(rng, poses, moving_cars, frame_rate)
    if style == "kitti":
        drive = kitti_trajectory(rng, frames, frame_rate)
        return drive.poses, make_kitti_scene(rng, drive, moving_cars, frame_rate)
    raise ValueError(f"style must be one of {', '.join(STYLES)}, got {style!r}")
