"""Camera-pose metric: absolute trajectory error over 5-frame snippets, paper section 5.3
(pose table).

Owns the Zhou et al. (SfMLearner) protocol of docs/CONVENTIONS.md, 'Evaluation protocols': for every
window of `snippet` consecutive frames, both trajectories are expressed relative to the window's
first frame, their first positions aligned, the prediction scaled by
`s = sum(gt . pred) / sum(pred . pred)`, and `ATE = sqrt(sum ||s pred - gt||^2) / snippet`; the
report is the mean and (population) std over windows.
Also turns the network's relative poses `T_{t->t+1}` into a camera-to-world trajectory. Pure numpy.
"""

from typing import Dict, List

import numpy as np

from dfpnet_tf.evaluation import common

POSE_KEYS = ("ate_mean", "ate_std")
SNIPPET = 5


def _check_poses(name: str, poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(
            f"{name} has shape {poses.shape}; expected [N, 4, 4] or [N, 3, 4] pose matrices"
        )
    common.check_finite(name, poses)
    if poses.shape[1] == 3:
        bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (poses.shape[0], 1, 4))
        poses = np.concatenate([poses, bottom], axis=1)
    return poses


def snippet_ate(gt_poses: np.ndarray, pred_poses: np.ndarray) -> float:
    """ATE of one snippet.

    Args:
        gt_poses: [n, 4, 4] ground-truth camera-to-world matrices of the snippet's frames.
        pred_poses: [n, 4, 4] predicted camera-to-world matrices of the same frames.

    Returns:
        `sqrt(sum_j ||s p_j - g_j||^2) / n` with positions relative to the first frame and the
        least-squares scale `s`. A prediction without any motion has no defined scale; `s = 0` then,
        which gives the same error every scale would.
    """
    gt_rel = np.linalg.inv(gt_poses[0]) @ gt_poses
    pred_rel = np.linalg.inv(pred_poses[0]) @ pred_poses
    gt_xyz = gt_rel[:, :3, 3]
    pred_xyz = pred_rel[:, :3, 3]
    # Relative to the first frame both start at the origin already; the explicit alignment keeps the
    # protocol's step visible and guards against round-off.
    pred_xyz = pred_xyz - pred_xyz[0] + gt_xyz[0]
    denominator = float(np.sum(pred_xyz * pred_xyz))
    scale = float(np.sum(gt_xyz * pred_xyz)) / denominator if denominator > 0 else 0.0
    error = scale * pred_xyz - gt_xyz
    return float(np.sqrt(np.sum(error**2)) / gt_xyz.shape[0])


def ate_per_snippet(
    gt_poses: np.ndarray, pred_poses: np.ndarray, snippet: int = SNIPPET
) -> np.ndarray:
    """ATE of every window of `snippet` consecutive frames (stride 1).

    Args:
        gt_poses: [N, 4, 4] (or [N, 3, 4]) ground-truth camera-to-world poses, KITTI odometry
            convention.
        pred_poses: [N, 4, 4] (or [N, 3, 4]) predicted camera-to-world poses of the same frames.
        snippet: window length (5 in the protocol).

    Returns:
        [N - snippet + 1] float64 ATE per window.
    """
    gt_poses = _check_poses("ground-truth poses", gt_poses)
    pred_poses = _check_poses("predicted poses", pred_poses)
    common.check_same_count(
        "predicted poses", pred_poses.shape[0], "ground-truth poses", gt_poses.shape[0]
    )
    if snippet < 2:
        raise ValueError(f"snippet length {snippet} is too short; expected at least 2 frames")
    if gt_poses.shape[0] < snippet:
        raise ValueError(
            f"{gt_poses.shape[0]} pose(s) is fewer than one snippet of {snippet} frames"
        )
    return np.array(
        [
            snippet_ate(gt_poses[i : i + snippet], pred_poses[i : i + snippet])
            for i in range(gt_poses.shape[0] - snippet + 1)
        ]
    )


def evaluate_pose(
    gt_poses: np.ndarray, pred_poses: np.ndarray, snippet: int = SNIPPET
) -> common.Summary:
    """Mean and std of the snippet ATE over all windows of a sequence.

    Args:
        gt_poses: [N, 4, 4] ground-truth camera-to-world poses.
        pred_poses: [N, 4, 4] predicted camera-to-world poses.
        snippet: window length.

    Returns:
        `Summary` with `ate_mean` and `ate_std` (np.std, ddof=0, as SfMLearner reports it);
        `per_image` holds one `{"ate": ...}` per window.
    """
    errors = ate_per_snippet(gt_poses, pred_poses, snippet)
    metrics: Dict[str, float] = {
        "ate_mean": float(np.mean(errors)),
        "ate_std": float(np.std(errors)),
    }
    return common.Summary(
        metrics=metrics, num_images=int(errors.size), per_image=[{"ate": float(e)} for e in errors]
    )


def pooled_summary(summaries: List[common.Summary]) -> common.Summary:
    """One summary over the windows of several sequences: the mean and std of all their snippet
    ATEs, so that every window weighs the same (drives of equal length weigh the same)."""
    if not summaries:
        raise ValueError("pooled_summary needs at least one sequence's summary; received none")
    if len(summaries) == 1:
        return summaries[0]
    per_image = [item for summary in summaries for item in summary.per_image]
    errors = np.array([item["ate"] for item in per_image])
    return common.Summary(
        metrics={"ate_mean": float(np.mean(errors)), "ate_std": float(np.std(errors))},
        num_images=int(errors.size),
        per_image=per_image,
    )


def chain_relative_poses(relative: np.ndarray) -> np.ndarray:
    """Camera-to-world trajectory from the network's consecutive relative poses.

    `T_{t->t+1}` maps camera-t points into camera t+1 (`X_{t+1} = T X_t`), so with camera-to-world
    `C_t` (`X_w = C_t X_t`) the next pose is `C_{t+1} = C_t T_{t->t+1}^-1`, starting from `C_0 = I`.

    Args:
        relative: [N - 1, 4, 4] matrices `T_{t->t+1}` for t = 0 .. N-2.

    Returns:
        [N, 4, 4] float64 camera-to-world poses.
    """
    relative = _check_poses("relative poses", relative)
    poses = [np.eye(4)]
    for transform in relative:
        poses.append(poses[-1] @ np.linalg.inv(transform))
    return np.stack(poses)
