"""The conventions agree end to end: ground truth minimises the losses, through the real pipeline.

The synthetic drive is written to disk by `dfpnet-synth`'s generator, read back by the training
pipeline (KITTI raw reader, resize with K updated, grayscale), and its exact depth, pose and flow
are fed to the loss functions in place of network outputs. If any link disagreed on a convention
(pose direction, flow channel order, K under resize, pixel centres, pair order), the ground truth
would not beat the trivial predictions by a wide margin.
"""

import os

import numpy as np
import pytest
import tensorflow as tf

from data_pipeline import DataConfig, build_dataset
from data_pipeline.synth import generate
from dfpnet_tf import formats, geometry, losses, sampling

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("synth_oracle"))
    generate(root, sequences=1, frames=4, height=96, width=320, seed=3)
    return root


def _pipeline_batch(root, height, width):
    config = DataConfig(
        dataset="synthetic", data_dir=root, height=height, width=width, augment=False, shuffle=False
    )
    dataset, pairs = build_dataset(config, batch_size=3, seed=0)
    assert pairs == 3
    return next(iter(dataset))


def _gt_poses(root):
    drive = os.path.join(root, "2000_01_01", "2000_01_01_drive_0000_sync")
    poses = formats.read_poses_file(os.path.join(drive, "poses.txt"))
    # T_{t->t+1} maps camera t points into camera t+1: inv(cam_{t+1}_to_world) @ cam_t_to_world.
    return np.stack([np.linalg.inv(poses[i + 1]) @ poses[i] for i in range(3)]).astype(np.float32)


@pytest.mark.parametrize("height, width", [(96, 320), (64, 224)])
def test_ground_truth_beats_trivial_predictions_in_every_loss(synthetic_root, height, width):
    batch = _pipeline_batch(synthetic_root, height, width)
    frames, K = batch["image"], batch["K"]
    target, source = frames[..., :1], frames[..., 1:]
    T_gt = tf.constant(_gt_poses(synthetic_root))
    # The far background has no depth ground truth (0, like KITTI's sky): it is 400 m away, so a
    # large depth is exact enough for warping.
    depth = tf.where(batch["depth_gt"] > 0, batch["depth_gt"], 1000.0)

    def l_vs(depth_map, T):
        synthesized, valid = losses.synthesize_view(source, depth_map, T, K)
        return float(tf.reduce_mean(losses.view_synthesis_loss(target, synthesized, valid)))

    identity = tf.eye(4, batch_shape=[3])
    wrong_direction = geometry.invert_pose_mat(T_gt)
    vs_gt = l_vs(depth, T_gt)
    assert vs_gt < 0.35 * l_vs(depth, identity)
    assert vs_gt < 0.35 * l_vs(depth, wrong_direction)
    assert vs_gt < 0.5 * l_vs(tf.fill(tf.shape(depth), 10.0), T_gt)

    def l_ir(flow):
        warped, inside = sampling.warp_with_flow(source, flow)
        return float(tf.reduce_mean(losses.flow_reconstruction_loss(target, warped, inside)))

    flow_gt = batch["flow_gt"]
    assert l_ir(flow_gt) < 0.35 * l_ir(tf.zeros_like(flow_gt))
    assert l_ir(flow_gt) < 0.35 * l_ir(flow_gt[..., ::-1])  # (v, u) instead of (u, v)

    # Rigid flow from the pipeline's K (after resizing) and the true depth and pose is the true
    # flow.
    rigid = geometry.rigid_flow(depth, T_gt, K)
    valid = (batch["flow_valid"] > 0) & (batch["depth_gt"] > 0)
    error = tf.norm(rigid - flow_gt, axis=-1, keepdims=True)
    assert float(tf.reduce_mean(tf.boolean_mask(error, valid))) < 0.05 * (height / 96.0) + 0.05

    # Forward-backward pose consistency holds for the true pair of poses.
    p = losses.pose_consistency_loss(
        geometry.mat_to_pose_vec(T_gt), geometry.mat_to_pose_vec(wrong_direction)
    )
    assert float(tf.reduce_max(p)) < 1e-4
