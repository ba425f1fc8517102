"""Synthetic sequences in memory (`SyntheticSequence`) and on disk in the KITTI raw layout
(`generate`).

This module owns the argument checks, the seeding (sequence k of seed S uses
`numpy.random.default_rng([S, k])`, so sequences are independent of how many others are generated)
and the layout of docs/INTERFACES.md "Synthetic dataset on disk":

    OUT/2000_01_01/calib_cam_to_cam.txt, calib_imu_to_velo.txt, calib_velo_to_cam.txt
    OUT/2000_01_01/2000_01_01_drive_%04d_sync/image_02/data/%010d.png               uint8 RGB
    OUT/2000_01_01/2000_01_01_drive_%04d_sync/poses.txt                              KITTI odometry poses
    OUT/2000_01_01/2000_01_01_drive_%04d_sync/oxts/data/%010d.txt     OXTS packets of the same poses
    OUT/2000_01_01/2000_01_01_drive_%04d_sync/{oxts,image_02}/timestamps.txt
    OUT/2000_01_01/2000_01_01_drive_%04d_sync/proj_depth/groundtruth/image_02/%010d.png   uint16 depth*256
    OUT/2000_01_01/2000_01_01_drive_%04d_sync/flow_occ/%010d.png    KITTI flow PNG, i -> i+1, all pixels valid
    OUT/2000_01_01/2000_01_01_drive_%04d_sync/flow_noc/%010d.png    valid where not occluded and in view
    OUT/2000_01_01/2000_01_01_drive_%04d_sync/flow/%010d.flo        .flo, i -> i+1
    OUT/2000_01_01/2000_01_01_drive_%04d_sync/occlusion/%010d.png   uint8, 255 = pixel of frame i hidden in i + 1
    OUT/2000_01_01/2000_01_01_drive_%04d_sync/obj_map/%010d.png     uint8, every frame: 0 = not a car,
                                                                     k = car instance (index among cars % 255) + 1

Nothing written depends on the time or the machine: the same arguments give the same bytes.
"""

import collections
import concurrent.futures
import os

import cv2
import numpy as np

from data_pipeline import oxts
from data_pipeline.synth import render
from data_pipeline.synth import scene as scene_lib
from dfpnet_tf import formats

DATE = "2000_01_01"
_MAX_QUEUED_FRAMES = 3


def drive_name(index):
    """KITTI raw drive directory name of sequence `index`, e.g. 2000_01_01_drive_0003_sync."""
    return f"{DATE}_drive_{index:04d}_sync"


def _check_positive_int(value, name, minimum=1):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_arguments(
    sequences,
    frames,
    height,
    width,
    seed,
    frame_rate=scene_lib.KITTI_FRAME_RATE,
    style=scene_lib.STYLES[0],
    margin=0,
):
    """Validates the generator's arguments; raises ValueError naming the bad one and what is
    expected."""
    if style not in scene_lib.STYLES:
        raise ValueError(f"style must be one of {', '.join(scene_lib.STYLES)}, got {style!r}")
    if (
        isinstance(frame_rate, bool)
        or not isinstance(frame_rate, (int, float, np.integer, np.floating))
        or not (np.isfinite(frame_rate) and frame_rate > 0)
    ):
        raise ValueError(
            f"frame_rate must be a finite number of frames per second > 0, got {frame_rate!r}"
        )
    _check_positive_int(sequences, "sequences")
    # One flow ground truth needs two frames.
    _check_positive_int(frames, "frames (a sequence needs at least 2 frames for one flow pair)", 2)
    _check_positive_int(height, "height")
    _check_positive_int(width, "width")
    _check_positive_int(seed, "seed", 0)
    _check_positive_int(margin, "margin (columns added at each side)", 0)


class SyntheticSequence:
    """One procedural drive, rendered frame by frame on demand.

    Attributes:
        K: float64 [3, 3] intrinsics of the images (left 3x3 of `P_rect_02`).
        P_rect_02: float64 [3, 4] KITTI projection matrix scaled to the image size.
        poses: float64 [M, 4, 4] camera-to-world poses relative to the first camera (pose 0 =
            identity), as written to poses.txt; `T_{i->i+1} = inv(poses[i+1]) @ poses[i]`.
        scene: the scene.Scene (in the street frame).
        street_poses: float64 [M, 4, 4] camera-to-world poses in the street frame.
    """

    def __init__(
        self,
        index,
        frames,
        height,
        width,
        seed,
        moving_cars=False,
        frame_rate=scene_lib.KITTI_FRAME_RATE,
        style=scene_lib.STYLES[0],
        margin=0,
    ):
        """Builds the trajectory and the scene of sequence `index` of `seed`.

        Args:
            index: sequence index (>= 0).
            frames: number of frames M >= 2.
            height: image height (pixels).
            width: the width (pixels) whose field of view sets the focal length.
            seed: non-negative integer.
            moving_cars: add independently moving cars.
            frame_rate: frames per second (KITTI: 10); the camera moves about 10 / frame_rate m per
                frame ("classic"), or up to 15 / frame_rate m ("kitti").
            style: scene style, one of `scene.STYLES` (see the scene module).
            margin: columns (>= 0) added at each side of the image at the same focal length: the
                images are `width + 2 margin` wide, and their central `width` columns show what a
                render without the margin shows. The scene does not depend on it.

        Raises:
            ValueError: an argument is out of range.
        """
        check_arguments(1, frames, height, width, seed, frame_rate, style, margin)
        _check_positive_int(index, "index", 0)
        self.index, self.frames, self.height, self.width, self.style = (
            index,
            frames,
            height,
            width + 2 * margin,
            style,
        )
        self.frame_rate = float(frame_rate)
        rng = np.random.default_rng([seed, index])
        self.P_rect_02 = scene_lib.kitti_intrinsics(height, width, margin)
        self.K = self.P_rect_02[:, :3].copy()
        self.street_poses, self.scene = scene_lib.make_drive(
            rng, frames, moving_cars, frame_rate, style
        )
        self.poses = np.linalg.inv(self.street_poses[0]) @ self.street_poses
        self._grid = render.RayBundle(
            render.pixel_grid(height, self.width), self.K, height, self.width
        )

    def frame(self, i):
        """Renders frame i and, unless it is the last frame, its ground truth towards frame i + 1.

        Args:
            i: frame index in [0, M).

        Returns:
            dict with `rgb` uint8 [H, W, 3], `depth` float32 [H, W] (metres, camera z), `prim` int32
            [H, W] (which surface each pixel sees), `obj_map` uint8 [H, W] (car instances,
            `render.object_map`), and for i < M - 1: `flow` float32 [H, W, 2], `occluded` bool
            [H, W] (hidden in frame i + 1), `in_view` bool [H, W] (lands inside frame i + 1).
        """
        if not 0 <= i < self.frames:
            raise ValueError(f"frame index must be in [0, {self.frames}), got {i}")
        out = render.render_frame(self.scene, i, self.street_poses[i], self._grid)
        out["obj_map"] = render.object_map(self.scene, out["prim"])
        if i + 1 < self.frames:
            out["flow"], out["occluded"], out["in_view"] = render.flow_and_occlusion(
                self.scene, i, self.street_poses[i], self.street_poses[i + 1], out, self._grid
            )
        del out["offset"]
        return out


def _calib_text(P_rect_02, height, width, margin=0):
    """calib_cam_to_cam.txt in KITTI's key order, for a camera rig whose camera 2 is the rendered
    one, with images `width + 2 margin` wide (`SyntheticSequence`).

    The synthetic images are rectified and undistorted, so K_xx equals the rectified intrinsics,
    D_xx is zero and R_rect_xx is the identity. Cameras 0, 1 and 3 use KITTI's 2011_09_26 offsets
    relative to camera 0.
    """
    fx = scene_lib.KITTI_P_RECT_02[0, 0]
    # Rectified baselines of KITTI's cameras 0..3 (P_rect_0k[0, 3] / fx), metres.
    tx = {0: 0.0, 1: -3.875744e02 / fx, 2: 4.485728e01 / fx, 3: -3.395242e02 / fx}

    def numbers(values):
        # KITTI prints 7 significant digits; 13 keep the file's K equal to the rendering K to 1e-12.
        return " ".join(f"{v:.12e}" for v in np.ravel(values))

    lines = ["calib_time: 01-Jan-2000 00:00:00", "corner_dist: 9.950000e-02"]
    for cam in range(4):
        if cam == 2:
            P = P_rect_02
        else:
            native = scene_lib.KITTI_P_RECT_02.copy()
            native[:, 3] = [fx * tx[cam], 0.0, 0.0]
            P = scene_lib.widen_projection(
                scene_lib.scale_projection(native, height, width), margin
            )
        lines += [
            f"S_{cam:02d}: {numbers([width + 2 * margin, height])}",
            f"K_{cam:02d}: {numbers(P[:, :3])}",
            f"D_{cam:02d}: {numbers(np.zeros(5))}",
            f"R_{cam:02d}: {numbers(np.eye(3))}",
            f"T_{cam:02d}: {numbers([tx[cam], 0.0, 0.0])}",
            f"S_rect_{cam:02d}: {numbers([width + 2 * margin, height])}",
            f"R_rect_{cam:02d}: {numbers(np.eye(3))}",
            f"P_rect_{cam:02d}: {numbers(P)}",
        ]
    return "\n".join(lines) + "\n"


def _write_frame(dirs, i, out):
    """Writes the image and ground truth of frame i (the `SyntheticSequence.frame` output `out`)."""
    name = f"{i:010d}"
    image_path = os.path.join(dirs["image_02/data"], name + ".png")
    if not cv2.imwrite(image_path, out["rgb"][..., ::-1]):  # OpenCV writes BGR
        raise OSError(f"could not write {image_path}")
    formats.write_depth_png(
        os.path.join(dirs["proj_depth/groundtruth/image_02"], name + ".png"), out["depth"]
    )
    obj_map_path = os.path.join(dirs["obj_map"], name + ".png")
    if not cv2.imwrite(obj_map_path, out["obj_map"]):
        raise OSError(f"could not write {obj_map_path}")
    if "flow" not in out:
        return
    flow = out["flow"]
    formats.write_kitti_flow_png(os.path.join(dirs["flow_occ"], name + ".png"), flow)
    formats.write_kitti_flow_png(
        os.path.join(dirs["flow_noc"], name + ".png"), flow, out["in_view"] & ~out["occluded"]
    )
    formats.write_flo(os.path.join(dirs["flow"], name + ".flo"), flow)
    occlusion_path = os.path.join(dirs["occlusion"], name + ".png")
    if not cv2.imwrite(occlusion_path, out["occluded"].astype(np.uint8) * 255):
        raise OSError(f"could not write {occlusion_path}")


def _write_oxts(drive_dir, sequence):
    """oxts/data/%010d.txt packets whose standard KITTI derivation gives back `sequence.poses`, and
    the timestamps of the packets and of the images (`data_pipeline.oxts`)."""
    os.makedirs(os.path.join(drive_dir, "oxts", "data"), exist_ok=True)
    packets = oxts.packets_from_camera_poses(
        sequence.poses, oxts.kitti_rig_transform(sequence.P_rect_02), sequence.frame_rate
    )
    for i, packet in enumerate(packets):
        with open(
            os.path.join(drive_dir, "oxts", "data", f"{i:010d}.txt"), "w", encoding="utf-8"
        ) as f:
            f.write(oxts.packet_text(packet))
    stamps = oxts.timestamps_text(sequence.frames, sequence.frame_rate)
    for folder in ("oxts", "image_02"):
        with open(os.path.join(drive_dir, folder, "timestamps.txt"), "w", encoding="utf-8") as f:
            f.write(stamps)


def write_sequence(sequence, date_dir):
    """Writes one `SyntheticSequence` into `date_dir/<drive>/` (layout in the module docstring).

    PNG encoding (OpenCV, which releases the GIL) runs on a writer thread while the next frame
    renders: on two cores this nearly hides it. Every file is written by exactly one call, so the
    bytes do not depend on timing.

    Returns:
        the drive directory.
    """
    drive_dir = os.path.join(date_dir, drive_name(sequence.index))
    dirs = {
        name: os.path.join(drive_dir, *name.split("/"))
        for name in (
            "image_02/data",
            "proj_depth/groundtruth/image_02",
            "flow_occ",
            "flow_noc",
            "flow",
            "occlusion",
            "obj_map",
        )
    }
    for path in dirs.values():
        os.makedirs(path, exist_ok=True)
    formats.write_poses_file(os.path.join(drive_dir, "poses.txt"), sequence.poses)
    _write_oxts(drive_dir, sequence)
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as writer:
        pending = collections.deque()
        for i in range(sequence.frames):
            pending.append(writer.submit(_write_frame, dirs, i, sequence.frame(i)))
            # A short queue bounds memory; .result() re-raises a writer's error here.
            while len(pending) > _MAX_QUEUED_FRAMES:
                pending.popleft().result()
        while pending:
            pending.popleft().result()
    return drive_dir


def _render_drive(
    index, frames, height, width, seed, moving_cars, frame_rate, style, margin, date_dir
):
    """Renders and writes drive `index` (a top-level function, so worker processes can run it)."""
    sequence = SyntheticSequence(
        index, frames, height, width, seed, moving_cars, frame_rate, style, margin
    )
    if index == 0:
        texts = dict(
            oxts.calib_texts(),
            **{"calib_cam_to_cam.txt": _calib_text(sequence.P_rect_02, height, width, margin)},
        )
        for name, text in texts.items():
            with open(os.path.join(date_dir, name), "w", encoding="utf-8") as f:
                f.write(text)
    return write_sequence(sequence, date_dir)


def generate(
    out_dir,
    sequences,
    frames,
    height,
    width,
    seed,
    moving_cars=False,
    workers=1,
    frame_rate=scene_lib.KITTI_FRAME_RATE,
    style=scene_lib.STYLES[0],
    margin=0,
):
    """Renders `sequences` drives of `frames` frames into `out_dir` in the KITTI raw layout.

    Args:
        out_dir: output root (created if missing).
        sequences: number of drives N >= 1.
        frames: frames per drive M >= 2.
        height: image height H >= 1.
        width: W >= 1, the image width whose field of view sets the focal length.
        seed: non-negative integer; the same arguments give the same bytes.
        moving_cars: add independently moving cars.
        workers: processes rendering drives in parallel (drives are independent, so the bytes do not
            depend on it); 1 renders in this process.
        frame_rate: frames per second (KITTI: 10); the camera moves about 10 / frame_rate m per
            frame ("classic"), or up to 15 / frame_rate m ("kitti").
        style: scene style, one of `scene.STYLES`: "kitti" (curving streets, varied speeds, strong
            textures) or "classic" (a straight street at a steady speed, weak textures).
        margin: columns (>= 0) added at each side at the same focal length (`SyntheticSequence`):
            the images are W + 2 margin wide.

    Returns:
        list of the N drive directories.

    Raises:
        ValueError: an argument is out of range.
    """
    check_arguments(sequences, frames, height, width, seed, frame_rate, style, margin)
    _check_positive_int(workers, "workers")
    date_dir = os.path.join(out_dir, DATE)
    os.makedirs(date_dir, exist_ok=True)
    jobs = [
        (index, frames, height, width, seed, moving_cars, frame_rate, style, margin, date_dir)
        for index in range(sequences)
    ]
    workers = min(workers, sequences)
    if workers == 1:
        return [_render_drive(*job) for job in jobs]
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(_render_drive, *job) for job in jobs]
        return [future.result() for future in futures]
