"""Trivial predictions for a synthetic drive, the yardsticks of every learning figure.

A constant depth map (median scaling makes it the drive's median depth), zero flow and zero motion,
written in the files `dfpnet-eval` reads in prediction-file mode, so that the baselines are scored
by exactly the command that scores the model.
"""

import glob
import os

import numpy as np

from dfpnet_tf import formats

# The drives of a synthetic dataset root (dfpnet-synth --out).
DRIVE_GLOB = os.path.join("2000_01_01", "2000_01_01_drive_*_sync")


def write_baselines(test_dir, baseline_dir, height, width):
    """Writes the baselines of the first drive of `test_dir` into `baseline_dir`.

    Files: `constant_depth.npy` [N, height, width] of ones, `zero_flow/<frame>.flo` for every flow
    ground truth, and `zero_motion.txt`, a KITTI poses file of identities.

    Args:
      test_dir: synthetic dataset root.
      baseline_dir: output directory (created).
      height, width: size of the predictions.

    Returns:
      the drive directory the baselines belong to.

    Raises:
      FileNotFoundError: when `test_dir` holds no drive.
    """
    drives = sorted(glob.glob(os.path.join(test_dir, DRIVE_GLOB)))
    if not drives:
        raise FileNotFoundError(f"no synthetic drive ({DRIVE_GLOB}) under {test_dir}")
    drive = drives[0]
    os.makedirs(os.path.join(baseline_dir, "zero_flow"), exist_ok=True)
    frames = len(formats.read_poses_file(os.path.join(drive, "poses.txt")))
    formats.write_poses_file(
        os.path.join(baseline_dir, "zero_motion.txt"), np.tile(np.eye(4)[None, :3], (frames, 1, 1))
    )
    depth_files = sorted(
        glob.glob(os.path.join(drive, "proj_depth", "groundtruth", "image_02", "*.png"))
    )
    flow_files = sorted(glob.glob(os.path.join(drive, "flow_occ", "*.png")))
    np.save(
        os.path.join(baseline_dir, "constant_depth.npy"),
        np.ones((len(depth_files), height, width), np.float32),
    )
    for path in flow_files:
        name = os.path.splitext(os.path.basename(path))[0] + ".flo"
        formats.write_flo(
            os.path.join(baseline_dir, "zero_flow", name), np.zeros((height, width, 2), np.float32)
        )
    return drive
