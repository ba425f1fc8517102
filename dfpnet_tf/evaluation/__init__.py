"""Evaluation of DFPNet (paper section 5) by the protocols of docs/CONVENTIONS.md, 'Evaluation
protocols'.

Modules: `depth` (Eigen / Godard protocol, Tables 1-2), `flow` (EPE and Fl, Tables 3 and Sintel,
KITTI 2015's Fl-bg / Fl-fg), `pose` (5-frame ATE), `ground_truth` (velodyne, Eigen splits, KITTI
depth PNG, Cityscapes disparity, flow files, object maps), `tables` (Markdown rows), `datasets`
(model-mode test sets), `prediction_files` (file-mode predictions, dfpnet-infer's output included,
and their pairing with the ground truth), `metric_scale` (depth to metres from the camera height
above a fitted ground plane), `predict` (run dirs and SavedModels; imports TensorFlow, so it is not
imported here) and `cli` (`dfpnet-eval`).
"""

from dfpnet_tf.evaluation.common import NoValidPixelsError, Summary
from dfpnet_tf.evaluation.depth import (
    DEPTH_KEYS,
    DEPTH_OBJECT_KEYS,
    DepthEvaluator,
    evaluate_depth,
    evaluate_depth_image,
)
from dfpnet_tf.evaluation.flow import (
    FLOW_KEYS,
    FLOW_OBJECT_KEYS,
    FLOW_OUT_KEYS,
    FlowEvaluator,
    evaluate_flow,
    flow_metrics,
)
from dfpnet_tf.evaluation.pose import (
    POSE_KEYS,
    ate_per_snippet,
    chain_relative_poses,
    evaluate_pose,
)

__all__ = [
    "DEPTH_KEYS",
    "DEPTH_OBJECT_KEYS",
    "FLOW_KEYS",
    "FLOW_OBJECT_KEYS",
    "FLOW_OUT_KEYS",
    "POSE_KEYS",
    "DepthEvaluator",
    "FlowEvaluator",
    "NoValidPixelsError",
    "Summary",
    "ate_per_snippet",
    "chain_relative_poses",
    "evaluate_depth",
    "evaluate_depth_image",
    "evaluate_flow",
    "evaluate_pose",
    "flow_metrics",
]
