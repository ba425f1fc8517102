"""Procedural street scenes: camera intrinsics and trajectory, box geometry, and world-space textures.

This module owns WHAT is in a synthetic sequence (no rendering): a KITTI-like camera, a trajectory that moves
like KITTI's (about 1 m per frame at KITTI's 10 fps, small yaw and pitch oscillations; a higher `frame_rate`
samples the same kind of drive more densely), a street made of a ground
plane, axis-aligned building boxes at varying lateral distances with gaps between them, axis-aligned car
boxes (parked, and optionally moving along the lanes), a far background plane, and periodic texture maps
that the renderer samples at world coordinates, so that texture moves rigidly with the geometry.

Street frame: KITTI camera axes (x right, y down, z forward), metres, with z along the street and the ground
the plane y = `CAMERA_HEIGHT`; the written poses are re-expressed relative to the first camera, as KITTI's.
Every random choice comes from one `numpy.random.Generator`, so a scene is a pure function of its seed.
"""
import dataclasses

import cv2
import numpy as np

# KITTI raw 2011_09_26 calib_cam_to_cam.txt, rectified camera 2 (left colour) at its native 1242x375.
KITTI_P_RECT_02 = np.array([[7.215377e+02, 0.0, 6.095593e+02, 4.485728e+01],
                            [0.0, 7.215377e+02, 1.728540e+02, 2.163791e-01],
                            [0.0, 0.0, 1.0, 2.745884e-03]])
KITTI_SIZE_WH = (1242, 375)
# KITTI raw records at 10 Hz; the default frame rate of the synthetic drives.
KITTI_FRAME_RATE = 10.0
# The KITTI camera is mounted 1.65 m above the road.
CAMERA_HEIGHT = 1.65

# Street layout across x (metres): own lane centred on the camera's path, an oncoming lane on its left,
# parking strips along both curbs, sidewalks up to the building fronts.
CURB_LEFT, CURB_RIGHT = -9.0, 4.5
LANE_DIVIDER_X = -1.75
PARKED_RIGHT_X = (2.6, 4.4)
PARKED_LEFT_X = (-8.9, -7.1)
OWN_LANE_X = (-0.9, 0.9)
ONCOMING_LANE_X = (-4.4, -2.6)
CAR_SIZE_HL = (1.5, 4.2)  # height, length

KIND_BUILDING, KIND_CAR = 0, 1

# Texture maps are periodic squares of TEXTURE_SIZE texels; with TEXEL_M metres per texel one period
# covers 20.48 m, and road markings are laid out on that period (dash period 5.12 m divides it).
TEXTURE_SIZE = 512
TEXEL_M = 0.04
# The far background is this many metres beyond the last camera position: always farther than the 256 m that
# a KITTI depth PNG can encode, so it carries no depth ground truth, like the sky in KITTI.
BACKGROUND_MARGIN_M = 400.0
# Buildings and parked cars continue this far past the last camera position (the visible range).
STREET_AHEAD_M = 180.0


def scale_projection(P, height, width):
    """A KITTI (1242x375) projection matrix rescaled to an image of `height` x `width`.

    Uses the half-pixel-centre mapping `x' = (x + 0.5) * s - 0.5` (as `geometry.resize_intrinsics`), applied
    to the whole 3x4 matrix so that its translation column stays consistent.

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


def kitti_intrinsics(height, width):
    """KITTI's rectified camera-2 projection matrix `P_rect_02` scaled to `height` x `width`. float64 [3, 4].

    Its left 3x3 is the intrinsics K of the rendered images.
    """
    return scale_projection(KITTI_P_RECT_02, height, width)


def _rotation_yaw_pitch_roll(yaw, pitch, roll):
    """Camera-to-world rotation: yaw about -y (up), then pitch about x, then roll about z. [3, 3]."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    r_yaw = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    r_pitch = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    r_roll = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return r_yaw @ r_pitch @ r_roll


def camera_trajectory(rng, frames, frame_rate=KITTI_FRAME_RATE):
    """A KITTI-like drive: about 10 m/s forward, yaw within a few degrees, pitch and roll under 1 degree.

    Speed, yaw, pitch, roll and camera bounce are sums of slow sinusoids with random phases, so the motion
    is smooth like a car's. The position integrates the heading, so the camera drives where it looks.
    At KITTI's 10 Hz a frame moves about 1 m; at `frame_rate` Hz it moves `10 / frame_rate` as far, and the
    oscillations take `frame_rate / 10` times as many frames (the same random draws, so 10 Hz is unchanged).

    Args:
        rng: numpy Generator.
        frames: number of frames M >= 1.
        frame_rate: frames per second (> 0).

    Returns:
        poses: float64 [M, 4, 4] camera-to-world matrices in the street frame (x across, z along the street).
    """
    # Periods below are in KITTI frames (0.1 s) and speeds in metres per KITTI frame; `t` counts KITTI frames.
    t = np.arange(frames, dtype=np.float64) * (KITTI_FRAME_RATE / frame_rate)

    def wave(amplitude, period_lo, period_hi):
        period = rng.uniform(period_lo, period_hi)
        phase = rng.uniform(0.0, 2.0 * np.pi)
        return amplitude * np.sin(2.0 * np.pi * t / period + phase)

    speed = rng.uniform(0.8, 1.2) + 0.15 * np.sin(2.0 * np.pi * t / rng.uniform(40, 80) + rng.uniform(0, 6.3))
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
    # Centre the path on the lane: the oscillating heading moves the camera sideways by up to a metre.
    poses[:, 0, 3] -= 0.5 * (poses[:, 0, 3].max() + poses[:, 0, 3].min())
    return poses


@dataclasses.dataclass
class Scene:
    """Everything the renderer needs for one sequence.

    Attributes:
        box_min: float64 [B, 3] lower corners of the boxes at frame 0 (world metres).
        box_max: float64 [B, 3] upper corners at frame 0.
        box_velocity: float64 [B, 3] metres per frame (0 for static boxes); box at frame i = box + i * v.
        box_kind: int32 [B], KIND_BUILDING or KIND_CAR.
        box_tint: float64 [B, 3] RGB albedo multiplier in [0, 1].
        box_tex_offset: float64 [B, 2] metres added to texture coordinates, so boxes do not look alike.
        ground_y: the ground plane is y = ground_y.
        background_z: the background is the plane z = background_z.
        textures: dict material name -> MipTexture, level 0 at TEXEL_M m per texel.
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

    def boxes_at(self, frame):
        """(box_min, box_max) [B, 3] each, at integer or fractional `frame`."""
        shift = frame * self.box_velocity
        return self.box_min + shift, self.box_max + shift


def _periodic_noise(rng, size, octaves):
    """Multi-scale value noise on a periodic [size, size] grid, zero mean, unit standard deviation.

    Each octave is a random lattice upsampled with wrap-around padding, so the result tiles seamlessly.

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
        total += amplitude * up[pad * step:pad * step + size, pad * step:pad * step + size]
    return (total - total.mean()) / (total.std() + 1e-6)


@dataclasses.dataclass(frozen=True)
class MipTexture:
    """A periodic texture and its box-filtered mip levels, packed side by side in one atlas.

    Level l (2^l x 2^l texels of level 0 averaged, side S / 2^l) sits at columns `left[l]` .. and rows 1 ..,
    framed by a one-texel wrap-around border, so that one bilinear `cv2.remap` over the atlas samples any
    level at any wrapped coordinate.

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
    """Builds a MipTexture with `levels` levels from a periodic float [S, S] texture (S divisible by 2^L)."""
    pyramid = [texture.astype(np.float32)]
    for _ in range(levels - 1):
        t = pyramid[-1]
        pyramid.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    side = texture.shape[0]
    atlas = np.zeros((side + 2, sum(p.shape[1] + 2 for p in pyramid)), np.float32)
    left, column = [], 0
    for level in pyramid:
        n = level.shape[0]
        atlas[:n + 2, column:column + n + 2] = np.pad(level, 1, mode="wrap")
        left.append(column + 1)
        column += n + 2
    return MipTexture(atlas=atlas, left=np.array(left, np.int64),
                      size=np.array([p.shape[0] for p in pyramid], np.float64))


def make_textures(rng, levels=5):
    """Intensity textures for each material, periodic, as mip pyramids.

    Coordinates: texel (col, row) = (u, v) / TEXEL_M for material coordinates (u, v) in metres.
      * "road": u = x - CURB_LEFT + 1 (so the street fits one period), v = z. Asphalt noise, a dashed centre
        line, solid edge lines.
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
    window = (np.mod(u, 2.56) > 0.64) & (np.mod(u, 2.56) < 1.92) & (np.mod(v, floor_h) > 0.9) & (
        np.mod(v, floor_h) < 2.5)
    facade = np.where(window, 0.15 + 0.08 * fine, facade)

    car = 0.75 + 0.06 * _periodic_noise(rng, s, [(32, 1.0), (128, 0.5)])
    background = 0.7 + 0.12 * _periodic_noise(rng, s, [(4, 1.0), (16, 0.5), (64, 0.25)])
    textures = {"road": road, "sidewalk": sidewalk, "facade": facade, "car": car, "background": background}
    return {name: _mip_texture(np.clip(t, 0.0, 1.3), levels) for name, t in textures.items()}


def _buildings_along(rng, z_from, z_to, side):
    """Building boxes along one side of the street. side = +1 (right) or -1 (left). [n, 2, 3] (min, max)."""
    boxes = []
    z = z_from - rng.uniform(0.0, 20.0)
    while z < z_to:
        length = rng.uniform(8.0, 40.0)
        setback = rng.uniform(2.5, 9.0)  # sidewalk width in front of this building
        depth = rng.uniform(8.0, 16.0)
        height = rng.uniform(6.0, 25.0)
        near = (CURB_RIGHT + setback) if side > 0 else (CURB_LEFT - setback)
        far = near + side * depth
        boxes.append([[min(near, far), CAMERA_HEIGHT - height, z], [max(near, far), CAMERA_HEIGHT, z + length]])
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
            boxes.append([[x_range[0], CAMERA_HEIGHT - height, z], [x_range[1], CAMERA_HEIGHT, z + length]])
        z += length + rng.uniform(1.0, 12.0)
    return boxes


def make_scene(rng, poses, moving_cars, frame_rate=KITTI_FRAME_RATE):
    """Builds the street around a camera trajectory.

    Args:
        rng: numpy Generator.
        poses: float64 [M, 4, 4] camera-to-world poses from `camera_trajectory`.
        moving_cars: if True, add cars that move independently: one ahead in the camera's lane, slightly
            faster than the camera, and oncoming cars in the other lane.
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
        speeds = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) if frames > 1 else np.ones(1)
        # The car ahead is always faster than the camera, so it never comes closer than its start distance.
        per_frame = KITTI_FRAME_RATE / frame_rate
        lead_speed = float(speeds.max()) + rng.uniform(0.1, 0.4) * per_frame
        z0 = rng.uniform(12.0, 30.0)
        add([[[OWN_LANE_X[0], CAMERA_HEIGHT - height, z0], [OWN_LANE_X[1], CAMERA_HEIGHT, z0 + length]]],
            KIND_CAR, (0.0, 0.0, lead_speed))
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
    return Scene(box_min=boxes[:, 0], box_max=boxes[:, 1], box_velocity=np.asarray(velocities, np.float64),
                 box_kind=kinds, box_tint=tints, box_tex_offset=rng.uniform(0.0, 20.48, (count, 2)),
                 ground_y=CAMERA_HEIGHT, background_z=z_end + BACKGROUND_MARGIN_M,
                 textures=make_textures(rng))
