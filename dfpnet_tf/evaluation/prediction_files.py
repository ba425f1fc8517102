"""The prediction files of `dfpnet-eval`'s file mode, `dfpnet-infer --out` folders included as they
are.

Owns what `--pred` may name and how its predictions pair with the ground truth:

- depth: one `.npy` `[N, H, W]` (or `[N, H, W, 1]`), or a folder of per-frame `.npy` (`[H, W]` or
  `[H, W, 1]`; dfpnet-infer's `depth/`, whose colour PNGs are left alone);
- flow: a folder of `.flo` or KITTI flow PNGs (dfpnet-infer's `flow/`: the PNG beside each `.flo` is
  its picture and is left out, see `ground_truth.flow_files`);
- pose: a KITTI odometry poses file (dfpnet-infer's `trajectory.txt`);
- dfpnet-infer's output folder itself (it holds `pairs.txt`), standing for its `depth/`, `flow/` or
  `trajectory.txt`.

Pairing. dfpnet-infer names its files by pair index; its `pairs.txt` says which frame t each index
is.
Where that file lies beside a prediction folder, prediction `NNNNNN` pairs with the ground-truth
file named after frame t (the synthetic drives, KITTI flow 2015 and KITTI depth all name ground
truth after the frame): ground truth without a prediction (the last frame of a drive ends no pair)
and predictions without ground truth (KITTI flow's `_11` frames) are left out, and reported.
Everywhere else the i-th prediction in sorted order pairs with the i-th ground-truth item and the
counts must agree.
"""

import dataclasses
import os
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from dfpnet_tf.evaluation import common, ground_truth

INFER_PAIRS = "pairs.txt"
# Where dfpnet-infer puts each task's predictions under its --out.
INFER_OUTPUTS = {"depth": "depth", "flow": "flow", "pose": "trajectory.txt"}


@dataclasses.dataclass
class Predictions:
    """What `--pred` holds for one task.

    Attributes:
        names: one per prediction, for messages (file paths, or `file[i]` for the rows of one
            array).
        load: returns prediction i.
        frames: for dfpnet-infer's folders, the name (without extension) of frame t of each
            prediction; None where predictions pair with the ground truth by order.
    """

    names: List[str]
    load: Callable[[int], np.ndarray]
    frames: Optional[List[str]] = None


@dataclasses.dataclass
class Pairing:
    """Which prediction goes with which ground-truth item.

    Attributes:
        pairs: (prediction index, ground-truth index), in ground-truth order.
        unpredicted: ground-truth items that no prediction is for (left out of the means).
        unmatched: predictions for frames without ground truth (ignored).
    """

    pairs: List[Tuple[int, int]]
    unpredicted: List[str] = dataclasses.field(default_factory=list)
    unmatched: List[str] = dataclasses.field(default_factory=list)

    def report(self) -> List[str]:
        """Lines for the printed report; none when every item was paired."""
        lines = []
        if self.unpredicted:
            lines.append(
                f"{len(self.unpredicted)} ground-truth item(s) without a prediction left out: "
                + _first(self.unpredicted)
            )
        if self.unmatched:
            lines.append(
                f"{len(self.unmatched)} prediction(s) for frames without ground truth ignored: "
                + _first(self.unmatched)
            )
        return lines


def _first(names: Sequence[str], count: int = 5) -> str:
    shown = ", ".join(os.path.basename(n) for n in names[:count])
    return shown + (f" and {len(names) - count} more" if len(names) > count else "")


def _stem(path: str) -> str:
    return os.path.splitext(os.path.basename(path))[0]


def resolve(path: str, task: str) -> str:
    """`path`, or the task's predictions inside it when `path` is a dfpnet-infer output folder.

    Raises:
        FileNotFoundError: `path` does not exist, or is a dfpnet-infer folder without this task's
            output.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"--pred {path!r} does not exist (expected a prediction file or folder, or a "
            "dfpnet-infer --out folder)"
        )
    if os.path.isdir(path) and os.path.isfile(os.path.join(path, INFER_PAIRS)):
        inner = os.path.join(path, INFER_OUTPUTS[task])
        if not os.path.exists(inner):
            raise FileNotFoundError(
                f"{path!r} is a dfpnet-infer output folder without {INFER_OUTPUTS[task]!r}; "
                f"run dfpnet-infer with --tasks including {task}"
            )
        return inner
    return path


def read_infer_pairs(path: str) -> Dict[str, str]:
    """dfpnet-infer's `pairs.txt`: pair index (`NNNNNN`) -> name of its frame t without the
    extension.

    Raises:
        ValueError: a line is not `index name_t name_t1`.
    """
    frames = {}
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, 1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != 3:
                raise ValueError(
                    f"{path}:{number}: {line.strip()!r} is not 'index frame_t frame_t1' "
                    "(dfpnet-infer's pairs.txt)"
                )
            frames[fields[0]] = os.path.splitext(fields[1])[0]
    return frames


def _frames_of(folder: str, files: Sequence[str]) -> Optional[List[str]]:
    """Frame t of each dfpnet-infer file in `folder`, from the `pairs.txt` one level up; None
    without it."""
    pairs_path = os.path.join(os.path.dirname(os.path.normpath(folder)), INFER_PAIRS)
    if not os.path.isfile(pairs_path):
        return None
    frames = read_infer_pairs(pairs_path)
    missing = [f for f in files if _stem(f) not in frames]
    if missing:
        raise ValueError(
            f"{len(missing)} prediction(s) in {folder!r} have no line in {pairs_path!r}, first "
            f"{os.path.basename(missing[0])!r}; expected dfpnet-infer's NNNNNN files and pairs.txt"
        )
    return [frames[_stem(f)] for f in files]


def depth_predictions(path: str) -> Predictions:
    """Depth predictions of `--pred`: one `.npy` array of N maps, or a folder of one `.npy` per
    frame.

    Raises:
        FileNotFoundError: a folder without `.npy` files.
        ValueError: an array that is not `[N, H, W]` / `[N, H, W, 1]`.
    """
    if os.path.isdir(path):
        files = ground_truth.list_files(path, (".npy",), "depth prediction")
        return Predictions(files, lambda i: np.load(files[i]), _frames_of(path, files))
    stack = np.load(path, mmap_mode="r")
    if stack.ndim == 4 and stack.shape[-1] == 1:
        stack = stack[..., 0]
    if stack.ndim != 3:
        raise ValueError(
            f"{path!r} holds an array of shape {stack.shape}; expected [N, H, W] or [N, H, W, 1] (or "
            "give a folder of one [H, W] .npy per frame)"
        )
    return Predictions(
        [f"{path}[{i}]" for i in range(stack.shape[0])], lambda i: np.asarray(stack[i])
    )


def flow_predictions(path: str) -> Predictions:
    """Flow predictions of `--pred`: a folder of `.flo` or KITTI flow PNGs (pictures beside `.flo`
    left out)."""
    files = ground_truth.flow_files(path, "flow prediction")

    def load(index: int) -> np.ndarray:
        flow, _ = ground_truth.read_flow(files[index])
        return flow

    return Predictions(files, load, _frames_of(path, files))


def pair(
    predictions: Predictions, gt_names: Sequence[str], pred_source: str, gt_source: str
) -> Pairing:
    """Pairs predictions with ground-truth items (module docstring).

    Args:
        predictions: what `--pred` holds.
        gt_names: the ground-truth files (or item names), in evaluation order.
        pred_source: how messages name the predictions.
        gt_source: how messages name the ground truth.

    Raises:
        ValueError: by order, the counts differ; by frame, no prediction has ground truth.
    """
    if predictions.frames is None:
        common.check_same_count(pred_source, len(predictions.names), gt_source, len(gt_names))
        return Pairing([(i, i) for i in range(len(gt_names))])
    by_frame = {_stem(name): j for j, name in enumerate(gt_names)}
    pairs, unmatched = [], []
    for i, frame in enumerate(predictions.frames):
        if frame in by_frame:
            pairs.append((i, by_frame[frame]))
        else:
            unmatched.append(predictions.names[i])
    if not pairs:
        raise ValueError(
            f"none of the {len(predictions.names)} prediction(s) in {pred_source} is for a frame with "
            f"ground truth in {gt_source}: frames {_first(predictions.frames)} (dfpnet-infer's pairs.txt) "
            f"against ground truth {_first(list(gt_names))}; expected ground-truth files named after "
            "the frames"
        )
    paired = {j for _, j in pairs}
    return Pairing(
        sorted(pairs, key=lambda p: p[1]),
        [n for j, n in enumerate(gt_names) if j not in paired],
        unmatched,
    )
