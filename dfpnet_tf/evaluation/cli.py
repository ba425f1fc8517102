"""`dfpnet-eval`: the paper's result tables (section 5) from a model or from prediction files.

    dfpnet-eval --task=depth|flow|pose (--pred=FILES --gt=GROUND_TRUTH | --model=RUN_OR_SAVEDMODEL
        --dataset=NAME --data_dir=DIR) [--json_out=metrics.json]
    dfpnet-eval --task=depth,flow,pose --model=RUN_OR_SAVEDMODEL --dataset=synthetic --data_dir=DIR
        [--json_out=eval/{task}.json]

Two modes, one per source of predictions:

- prediction files: `--task=depth --pred=preds.npy --gt=DIR_OF_UINT16_PNGS [--pred_is_disparity]`,
  `--task=flow --pred=DIR_OF_FLO_OR_KITTI_PNG --gt=DIR_OF_KITTI_FLOW_PNG_OR_FLO`,
  `--task=pose --pred=poses.txt --gt=poses.txt`; `--pred` may also be a `dfpnet-infer --out` folder
  (or its `depth/`, `flow/`, `trajectory.txt`) as it is (`prediction_files.py`);
- a model: `--model=RUN_DIR_OR_SAVEDMODEL --dataset=NAME --data_dir=DIR` (see `datasets.py` for the
  sets). Several tasks may be given at once (`--task=depth,flow,pose`, on a dataset that has all
  three ground truths): the model is loaded and traced once for all of them, and `--json_out` names
  one file per task through `{task}`. `--untrained` scores a run's initial weights, and `--trivial`
  (instead of `--model`) the trivial predictions: a constant depth map, zero flow, zero motion.

On a synthetic root of several drives, depth is pooled over every image and flow over every pair of
all the drives; the pose takes one drive (`--sequence=0001`) or all of them (`--sequence=all`: the
ATE over the five-frame windows of every drive, with one table column per drive).

Both print a Markdown table shaped like the paper's (`tables.py`) and, with `--json_out`, write the
metrics: `abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3` (depth), `epe, fl` and `epe_noc, fl_noc`
where noc ground truth exists (flow, fl in percent), `ate_mean, ate_std` (pose). Where object maps
exist (KITTI flow 2015 `obj_map/`, the synthetic drives' cars) also `fl_bg, fl_fg, epe_fg` (and
their `_noc`) with KITTI 2015's Fl-bg / Fl-fg / Fl-all table, and `abs_rel_fg` (depth); without
object maps these keys are absent. `epe_out` (and `epe_fg_out` on objects) is the flow's EPE over the
pixels whose ground truth leaves the image, which no photometric loss can see, and `out_pct`
(`fg_out_pct`) their percentage of the valid pixels. Eigen-split frames come by name (`--split=eigen`, from
`data_pipeline/splits/`) or from a file.

Depth scaling (`--scaling`): `median` (the protocol's per-image ratio to the ground truth, the
default), `none` (the prediction as it is; `--median_scaling=false` still means this), or
`camera_height` with `--camera_height_m=H`: each prediction is brought to metres by the ground plane
fitted to its own lower rows (`metric_scale.py`), never by the ground truth. That fit needs the
intrinsics of the prediction's pixels: they are the camera's K (`--intrinsics=FILE`, in pixels of
the ground truth / input frames; by default the dataset's own calibration: KITTI raw's or a
synthetic drive's `calib_cam_to_cam.txt` `P_rect_02` (`P_rect_03` for image_03 / right-side frames),
Cityscapes' camera JSON) resized to the prediction's size. An image whose fit fails is left out of
the means and named; the JSON then also holds `camera_height_m`, `scale_fit_failures`,
`scale_median`, `scale_p90_over_p10`, `scale_std_over_mean`, `scale_per_image` and
`scale_fit_failed`.
"""

import dataclasses
import json
import os
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
from absl import app, flags, logging

from dfpnet_tf import cli_help, formats
from dfpnet_tf.evaluation import (
    common,
    datasets,
    depth,
    flow,
    ground_truth,
    metric_scale,
    pose,
    prediction_files,
    tables,
)

FLAGS = flags.FLAGS

TASKS = ("depth", "flow", "pose")
# `--sequence` value for every drive of a synthetic root.
ALL_SEQUENCES = "all"
# `--weights`: the `averaged` argument of `checkpoint.restore_model_weights`.
WEIGHTS = {"auto": None, "last": False, "averaged": True}
flags.DEFINE_list(
    "task",
    None,
    "Which table to compute: depth, flow or pose; in model mode also several, comma "
    "separated (one model load for all; --json_out then needs {task}).",
)
# Prediction-file mode.
flags.DEFINE_string(
    "pred",
    None,
    "Prediction file mode: depth .npy [N, H, W] (or [N, H, W, 1]), row i for the i-th "
    "ground-truth image in sorted order (split order for velodyne), or a directory of one .npy per "
    "frame; a directory of .flo or KITTI flow PNGs (sorted names pair with --gt's); or a KITTI "
    "odometry poses file. A dfpnet-infer --out directory (or its depth/, flow/, trajectory.txt) "
    "works as it is: its pairs.txt pairs each prediction with the ground truth named after its frame.",
)
flags.DEFINE_string(
    "gt",
    None,
    "Prediction file mode: ground truth. Depth: a directory of uint16 depth PNGs "
    "(--gt_type=depth_png), the KITTI raw root (velodyne), or a Cityscapes disparity tree. Flow: a "
    "directory of KITTI flow PNGs (flow_occ) or .flo files. Pose: a KITTI odometry poses file.",
)
flags.DEFINE_bool(
    "pred_is_disparity",
    False,
    "Depth: --pred holds disparity (any scale); it is resized, then "
    "inverted, as monodepth2 does.",
)
flags.DEFINE_enum(
    "gt_type",
    "depth_png",
    ["depth_png", "velodyne", "cityscapes"],
    "Depth ground truth in file mode: uint16 PNGs (KITTI depth, synthetic), KITTI raw velodyne scans "
    "listed by --split (Eigen split), or Cityscapes disparity with --camera_dir.",
)
flags.DEFINE_string(
    "gt_noc",
    None,
    "Flow file mode: directory of flow_noc PNGs; default: the flow_noc sibling of a "
    "--gt directory named flow_occ, if it exists.",
)
flags.DEFINE_string(
    "obj_map",
    None,
    "File mode: directory of object maps (uint8 PNG, 0 = background, k > 0 = object "
    "k), one per ground-truth file, of the same name; default: the obj_map/ beside --gt if it exists "
    "(KITTI flow 2015 training/obj_map beside flow_occ; a synthetic drive's obj_map beside flow_occ or "
    "proj_depth/groundtruth/image_02). Adds fl_bg, fl_fg, epe_fg (flow) or abs_rel_fg (depth).",
)
flags.DEFINE_string(
    "camera_dir", None, "Cityscapes camera JSON tree matching the disparity tree (file mode)."
)
flags.DEFINE_string(
    "split",
    "eigen",
    "The frames of velodyne ground truth (file mode with --gt_type=velodyne, or "
    "--dataset=kitti_eigen): the name of a split shipped in data_pipeline/splits/ (eigen: the 697 "
    "Eigen test frames; eigen_benchmark: its 652 with KITTI's improved ground truth) or a split file "
    "('<date>/<drive>_sync <frame> l' per line).",
)
flags.DEFINE_alias("split_file", "split")
# Model mode.
flags.DEFINE_string(
    "model",
    None,
    "Model mode: a training run directory (config.json, checkpoints/) or an exported "
    "SavedModel directory (saved_model.pb); detected automatically.",
)
flags.DEFINE_enum(
    "dataset",
    None,
    sorted(set(datasets.DEPTH_DATASETS + datasets.FLOW_DATASETS + datasets.POSE_DATASETS)),
    "Model mode: the test set. depth: kitti_eigen, kitti_raw, synthetic, cityscapes; flow: kitti_flow, "
    "sintel, synthetic; pose: kitti_odometry, synthetic.",
)
flags.DEFINE_string("data_dir", None, "Model mode: the dataset root.")
flags.DEFINE_bool(
    "untrained",
    False,
    "Model mode, run directory: score the run's model with its initial weights "
    "(from the run's seed) instead of its checkpoint: the untrained-model baseline.",
)
flags.DEFINE_integer(
    "step",
    None,
    "Model mode, run directory: score the checkpoint written at this training step "
    "(RUN/checkpoints/ckpt-STEP) instead of the newest; a run keeps the last "
    "TrainConfig.keep_checkpoints of them.",
)
flags.DEFINE_enum(
    "weights",
    "auto",
    list(WEIGHTS),
    "Model mode, run directory: which weights of the checkpoint to score: the run's moving average "
    "(TrainConfig.weight_average) when it kept one, else the last step's (auto); the last step's "
    "(last); or the average, an error for a run that kept none (averaged).",
)
flags.DEFINE_bool(
    "trivial",
    False,
    "Model mode without --model: score the trivial predictions (constant depth, zero flow, zero "
    "motion) on --dataset/--data_dir, pooled exactly as a model's scores are.",
)
flags.DEFINE_integer(
    "input_height", None, "Model mode, run directory: network input height (default: the run's)."
)
flags.DEFINE_integer(
    "input_width", None, "Model mode, run directory: network input width (default: the run's)."
)
flags.DEFINE_string(
    "sequence",
    None,
    "Model mode, pose: the sequence to evaluate; kitti_odometry: NN (default 09; the "
    "paper reports 09 and 10, one run each); synthetic: the drive id, e.g. 0000 (default: the only drive), "
    "or all: every drive of --data_dir, the ATE over the windows of all of them.",
)
flags.DEFINE_enum(
    "sintel_pass", "clean", ["clean", "final"], "Model mode, sintel: which rendering pass."
)
flags.DEFINE_integer(
    "max_items",
    None,
    "Model mode: evaluate only the first N images (pose: frames); for smoke runs.",
)
# Protocol.
flags.DEFINE_enum(
    "crop", "garg", list(depth.CROPS), "Depth evaluation crop on the ground-truth size."
)
flags.DEFINE_float(
    "min_depth",
    depth.MIN_DEPTH,
    "Depth: valid ground truth is above this; predictions clamp to it.",
)
flags.DEFINE_float(
    "max_depth",
    depth.MAX_DEPTH,
    "Depth: valid ground truth is below this; predictions clamp to it.",
)
flags.DEFINE_bool(
    "median_scaling",
    True,
    "Depth: per-image median scaling of the prediction; false = --scaling=none "
    "(kept for old command lines; give --scaling instead).",
)
SCALINGS = ("median", "camera_height", "none")
flags.DEFINE_enum(
    "scaling",
    "median",
    list(SCALINGS),
    "Depth: how the prediction is scaled before the metrics: "
    "median (ratio of medians to the ground truth, per image), camera_height (to metres by the ground "
    "plane fitted to the prediction and --camera_height_m; no ground truth used), none.",
)
flags.DEFINE_float(
    "camera_height_m",
    None,
    "Depth, --scaling=camera_height: the camera's height above the ground in "
    "metres (KITTI and the synthetic drives: 1.65).",
)
flags.DEFINE_string(
    "intrinsics",
    None,
    "Depth, --scaling=camera_height: the camera's K in pixels of the ground truth "
    "(file mode) or of the input frames (model mode): a KITTI calibration text (P_rect_02 / P2), 9 "
    "numbers (row-major 3x3) or 4 (fx fy cx cy). Default: the dataset's calibration "
    "(calib_cam_to_cam.txt of a KITTI raw / synthetic day, Cityscapes camera JSON).",
)
flags.DEFINE_bool(
    "matlab_offset",
    True,
    "Velodyne ground truth: pixel = round(x) - 1 as in the Eigen split ground "
    "truth of monodepth2 (the published numbers); false = round(x).",
)
flags.DEFINE_float(
    "cityscapes_keep_rows",
    0.75,
    "Cityscapes: fraction of rows kept from the top of the ground truth "
    "(and, in model mode, of the input) to drop the ego car; predictions cover the kept rows.",
)
flags.DEFINE_bool(
    "skip_empty",
    False,
    "Leave out (and report) images without any valid ground-truth pixel instead " "of failing.",
)
# Report.
flags.DEFINE_string("name", "DFPNet (Ours)", "Row label in the printed table.")
flags.DEFINE_string("train_data", "-", "Training data for the tables' Dataset column, e.g. CS+K.")
flags.DEFINE_string(
    "json_out",
    None,
    "Write the metrics as JSON to this path; with several tasks, a path with "
    "{task} in it, e.g. eval/{task}.json.",
)


def _keep_top(array: np.ndarray, fraction: Optional[float]) -> np.ndarray:
    if fraction is None:
        return array
    if not 0 < fraction <= 1:
        raise ValueError(f"kept row fraction {fraction} is outside (0, 1]")
    return array[: max(1, int(round(fraction * array.shape[0])))]


def depth_scaling() -> str:
    """The depth scaling the flags ask for: `--scaling`, or `none` for an old
    `--median_scaling=false` alone.

    Raises:
        app.UsageError: `--scaling` and `--median_scaling` disagree, or `--camera_height_m` is
            missing or unused.
    """
    scaling = FLAGS.scaling
    if FLAGS["median_scaling"].present:
        implied = "median" if FLAGS.median_scaling else "none"
        if FLAGS["scaling"].present and scaling != implied:
            raise app.UsageError(
                f"--median_scaling={str(FLAGS.median_scaling).lower()} means --scaling={implied}, "
                f"but --scaling={scaling} was given; give --scaling alone"
            )
        scaling = implied
    if scaling == "camera_height" and FLAGS.camera_height_m is None:
        raise app.UsageError(
            "--scaling=camera_height needs --camera_height_m (the camera's height above the ground "
            "in metres, e.g. 1.65 for KITTI)"
        )
    if scaling != "camera_height" and (FLAGS.camera_height_m is not None or FLAGS.intrinsics):
        raise app.UsageError(
            f"--camera_height_m and --intrinsics are for --scaling=camera_height, not "
            f"--scaling={scaling}"
        )
    if FLAGS.camera_height_m is not None and not FLAGS.camera_height_m > 0:
        raise app.UsageError(
            f"--camera_height_m={FLAGS.camera_height_m} is not a positive height in metres"
        )
    return scaling


def _depth_evaluator(is_disparity: bool) -> depth.DepthEvaluator:
    scaling = depth_scaling()
    return depth.DepthEvaluator(
        crop=FLAGS.crop,
        min_depth=FLAGS.min_depth,
        max_depth=FLAGS.max_depth,
        median_scaling=scaling == "median",
        is_disparity=is_disparity,
        skip_empty=FLAGS.skip_empty,
        camera_height_m=FLAGS.camera_height_m if scaling == "camera_height" else None,
    )


def _prediction_intrinsics(
    load_intrinsics: Optional[Callable[[], np.ndarray]],
    image_hw: Tuple[int, int],
    prediction: np.ndarray,
    name: str,
) -> Optional[np.ndarray]:
    """K in pixels of `prediction` for the camera-height fit (None in the other scalings).

    Args:
        load_intrinsics: the dataset's K of an `image_hw` image, or None where the dataset has none.
        image_hw: (height, width) the dataset's K (or `--intrinsics`) is in pixels of.
        prediction: [h, w] (or [h, w, 1]) prediction.
        name: how errors refer to the image.
    """
    if depth_scaling() != "camera_height":
        return None
    if FLAGS.intrinsics:
        K = formats.read_intrinsics(FLAGS.intrinsics)
    elif load_intrinsics is not None:
        K = load_intrinsics()
    else:
        raise app.UsageError(
            f"{name}: --scaling=camera_height needs the camera intrinsics and this ground truth "
            "comes without a calibration; give --intrinsics=FILE (a KITTI calib text, or 9 or 4 "
            "numbers)"
        )
    return metric_scale.intrinsics_for_size(K, image_hw, np.shape(prediction)[:2])


@dataclasses.dataclass
class _DepthGroundTruth:
    """One ground-truth image of depth file mode: its name, how to load it, and its object map if
    any."""

    name: str
    load: Callable[[], np.ndarray]
    objects: Optional[str] = None
    load_intrinsics: Optional[Callable[[], np.ndarray]] = None


def _depth_gt_from_files() -> List[_DepthGroundTruth]:
    """The ground-truth images of file mode, in the order the predictions of an array must
    follow."""
    if FLAGS.gt_type == "depth_png":
        files = ground_truth.depth_png_files(FLAGS.gt)
        objects = _object_maps(FLAGS.gt, files)
        camera = ground_truth.depth_png_camera(FLAGS.gt)
        intrinsics = (
            None if camera is None else (lambda: ground_truth.kitti_raw_intrinsics(*camera))
        )
        return [
            _DepthGroundTruth(path, lambda p=path: formats.read_depth_png(p), o, intrinsics)
            for path, o in zip(files, objects)
        ]
    if FLAGS.obj_map:
        raise app.UsageError(
            f"--obj_map needs --gt_type=depth_png (uint16 PNGs named like the maps), not "
            f"--gt_type={FLAGS.gt_type}"
        )
    if FLAGS.gt_type == "velodyne":
        return [
            _DepthGroundTruth(
                f"{folder} {frame} {side}",
                lambda f=folder,
                i=frame,
                c=(2 if side == "l" else 3): ground_truth.kitti_velodyne_depth(
                    FLAGS.gt, f, i, c, FLAGS.matlab_offset
                ),
                load_intrinsics=lambda f=folder,
                c=(2 if side == "l" else 3): ground_truth.kitti_raw_intrinsics(
                    os.path.join(FLAGS.gt, os.path.dirname(f)), c
                ),
            )
            for folder, frame, side in ground_truth.read_eigen_split(FLAGS.split)
        ]
    if not FLAGS.camera_dir:
        raise app.UsageError("--gt_type=cityscapes needs --camera_dir")
    return [
        _DepthGroundTruth(
            disparity,
            lambda d=disparity, c=camera: _keep_top(
                ground_truth.cityscapes_depth(d, c), FLAGS.cityscapes_keep_rows
            ),
            load_intrinsics=lambda c=camera: ground_truth.cityscapes_intrinsics(c),
        )
        for disparity, camera in ground_truth.cityscapes_pairs(FLAGS.gt, FLAGS.camera_dir)
    ]


def _object_maps(gt_directory: str, gt_files: List[str]) -> List[Optional[str]]:
    """The object map of each ground-truth file (`--obj_map`, or the obj_map/ beside
    `gt_directory`), or Nones."""
    directory = FLAGS.obj_map or ground_truth.object_map_directory(gt_directory)
    if not directory:
        return [None] * len(gt_files)
    return ground_truth.object_map_files(directory, gt_files)


def _read_objects(path: Optional[str]) -> Optional[np.ndarray]:
    return None if path is None else formats.read_obj_map(path)


def depth_from_files() -> Tuple[depth.DepthEvaluator, prediction_files.Pairing]:
    """The depth evaluation of `--pred` against `--gt`, and how the predictions were paired with the
    ground truth."""
    predictions = prediction_files.depth_predictions(prediction_files.resolve(FLAGS.pred, "depth"))
    gts = _depth_gt_from_files()
    if predictions.frames is not None and FLAGS.gt_type != "depth_png":
        raise app.UsageError(
            f"dfpnet-infer's depth pairs with ground-truth files named after its frames "
            f"(--gt_type=depth_png), not with --gt_type={FLAGS.gt_type}; give one .npy [N, H, W] "
            "in ground-truth order instead"
        )
    pairing = prediction_files.pair(predictions, [gt.name for gt in gts], FLAGS.pred, FLAGS.gt)
    evaluator = _depth_evaluator(FLAGS.pred_is_disparity)
    for index, gt_index in pairing.pairs:
        gt = gts[gt_index]
        name = f"{gt.name} (prediction {predictions.names[index]})"
        prediction, gt_depth = predictions.load(index), gt.load()
        common.check_same_aspect(name, np.shape(prediction)[:2], np.shape(gt_depth)[:2])
        evaluator.add(
            prediction,
            gt_depth,
            name=name,
            objects=_read_objects(gt.objects),
            intrinsics=_prediction_intrinsics(
                gt.load_intrinsics, np.shape(gt_depth)[:2], prediction, name
            ),
        )
    return evaluator, pairing


def depth_from_model(predictor) -> depth.DepthEvaluator:
    """The depth evaluation of a model on `--dataset`."""
    items = datasets.depth_items(
        FLAGS.dataset,
        FLAGS.data_dir,
        FLAGS.split,
        cityscapes_keep_rows=FLAGS.cityscapes_keep_rows,
        matlab_offset=FLAGS.matlab_offset,
    )
    # The model's `depth` output is resized (docs/CONVENTIONS.md, 'Evaluation protocols'), never its
    # disparity.
    evaluator = _depth_evaluator(is_disparity=False)
    for item in items[: FLAGS.max_items]:
        image_t = _keep_top(datasets.read_rgb(item.image_t), item.keep_rows)
        image_t1 = _keep_top(datasets.read_rgb(item.image_t1), item.keep_rows)
        gt = _keep_top(item.load_gt(), item.keep_rows)
        objects = _read_objects(item.objects)
        prediction = predictor.depth(image_t, image_t1)
        evaluator.add(
            prediction,
            gt,
            name=item.name,
            objects=None if objects is None else _keep_top(objects, item.keep_rows),
            intrinsics=_prediction_intrinsics(
                item.load_intrinsics, image_t.shape[:2], prediction, item.name
            ),
        )
    return evaluator


def _flow_report(
    occ: flow.FlowEvaluator, noc: Optional[flow.FlowEvaluator]
) -> Tuple[Dict[str, float], List[common.Summary]]:
    """JSON metrics (`epe, fl`, plus `epe_noc, fl_noc` with noc ground truth) and the summaries
    behind them."""
    summaries = [occ.summary()]
    metrics = dict(summaries[0].metrics)
    if noc is not None:
        summaries.append(noc.summary())
        # The noc region excludes the pixels that leave the image by definition (KITTI's flow_noc
        # and the synthetic drives'), so `epe_out` has no noc variant.
        metrics.update(
            {
                f"{key}_noc": value
                for key, value in summaries[1].metrics.items()
                if key not in flow.FLOW_OUT_KEYS
            }
        )
    return metrics, summaries


def flow_from_files() -> (
    Tuple[Dict[str, float], bool, List[common.Summary], prediction_files.Pairing]
):
    """Flow metrics of `--pred` against `--gt` (and its noc variant); also whether the gt is Sintel
    `.flo`, and how the predictions were paired with the ground truth."""
    gt_files = ground_truth.flow_files(FLAGS.gt)
    predictions = prediction_files.flow_predictions(prediction_files.resolve(FLAGS.pred, "flow"))
    pairing = prediction_files.pair(predictions, gt_files, FLAGS.pred, FLAGS.gt)
    noc_dir = FLAGS.gt_noc or ground_truth.noc_directory(FLAGS.gt)
    noc_files = None
    if noc_dir:
        noc_files = [os.path.join(noc_dir, os.path.basename(path)) for path in gt_files]
        missing = [path for path in noc_files if not os.path.isfile(path)]
        if missing:
            raise FileNotFoundError(
                f"{len(missing)} flow_noc file(s) missing for the flow_occ files, "
                f"first {missing[0]!r}"
            )
    objects = _object_maps(FLAGS.gt, gt_files)
    occ = flow.FlowEvaluator(FLAGS.skip_empty)
    noc = flow.FlowEvaluator(FLAGS.skip_empty) if noc_files else None
    for index, gt_index in pairing.pairs:
        prediction = predictions.load(index)
        pred_path, gt_path = predictions.names[index], gt_files[gt_index]
        object_map = _read_objects(objects[gt_index])
        occ.add(
            prediction,
            *ground_truth.read_flow(gt_path),
            name=f"{pred_path} vs {gt_path}",
            objects=object_map,
        )
        if noc is not None:
            noc_path = noc_files[gt_index]
            noc.add(
                prediction,
                *ground_truth.read_flow(noc_path),
                name=f"{pred_path} vs {noc_path}",
                objects=object_map,
            )
    metrics, summaries = _flow_report(occ, noc)
    return metrics, gt_files[0].lower().endswith(".flo"), summaries, pairing


def flow_from_model(predictor) -> Tuple[Dict[str, float], bool, List[common.Summary]]:
    """Flow metrics of a model on `--dataset`."""
    items = datasets.flow_items(FLAGS.dataset, FLAGS.data_dir, FLAGS.sintel_pass)[: FLAGS.max_items]
    occ = flow.FlowEvaluator(FLAGS.skip_empty)
    has_noc = all(item.gt_noc for item in items)
    noc = flow.FlowEvaluator(FLAGS.skip_empty) if has_noc else None
    for item in items:
        prediction = predictor.flow(
            datasets.read_rgb(item.image_t), datasets.read_rgb(item.image_t1)
        )
        object_map = _read_objects(item.objects)
        occ.add(prediction, *ground_truth.read_flow(item.gt), name=item.name, objects=object_map)
        if noc is not None:
            noc.add(
                prediction,
                *ground_truth.read_flow(item.gt_noc),
                name=f"{item.name} (noc)",
                objects=object_map,
            )
    metrics, summaries = _flow_report(occ, noc)
    return metrics, FLAGS.dataset == "sintel", summaries


def _sequence_column(path: str) -> str:
    stem = os.path.splitext(os.path.basename(path))[0]
    return f"Seq {stem}" if stem.isdigit() else stem


def pose_from_model(predictor) -> Tuple[List[common.Summary], List[str]]:
    """ATE of a model's chained relative poses on one sequence of `--dataset`, or on each drive of a
    synthetic root with `--sequence=all`: (one summary per sequence, their names)."""
    if FLAGS.sequence == ALL_SEQUENCES:
        if FLAGS.dataset != "synthetic":
            raise app.UsageError(
                f"--sequence={ALL_SEQUENCES} is for --dataset=synthetic; received "
                f"--dataset={FLAGS.dataset} (name one sequence)"
            )
        sequences = datasets.pose_sequences(FLAGS.data_dir)
    else:
        sequences = [datasets.pose_sequence(FLAGS.dataset, FLAGS.data_dir, FLAGS.sequence)]
    summaries = [_sequence_pose(predictor, sequence) for sequence in sequences]
    return summaries, [sequence.name for sequence in sequences]


def _sequence_pose(predictor, sequence: datasets.PoseSequence) -> common.Summary:
    gt_poses = formats.read_poses_file(sequence.poses)
    common.check_same_count(
        f"{sequence.name} images", len(sequence.images), sequence.poses, gt_poses.shape[0]
    )
    images = sequence.images[: FLAGS.max_items]
    relative = []
    current = datasets.read_rgb(images[0])
    for path in images[1:]:
        following = datasets.read_rgb(path)
        relative.append(predictor.pose(current, following))
        current = following
    trajectory = pose.chain_relative_poses(np.stack(relative))
    return pose.evaluate_pose(gt_poses[: len(images)], trajectory)


def _optional_region(key: str) -> str:
    """What an image needs to have the metric `key` of `Summary.optional_counts`."""
    if key in flow.FLOW_OUT_KEYS:
        return ("object pixels" if "fg" in key else "pixels") + " that leave the image"
    return "object pixels"


def _report(
    summaries: List[common.Summary],
    unit: str = "image(s)",
    pairing: Optional[prediction_files.Pairing] = None,
) -> str:
    """How many items the means are over, which were left out (and why), and the object-pixel
    counts."""
    lines = []
    for summary in summaries:
        line = f"evaluated {summary.num_images} {unit}"
        if summary.skipped:
            line += (
                f"; {len(summary.skipped)} left out for having no valid ground-truth pixel: "
                + ", ".join(summary.skipped)
            )
        lines.append(line)
        for key, count in summary.optional_counts.items():
            region = _optional_region(key)
            lines.append(
                f"{key} over the {count} of {summary.num_images} {unit} with {region}"
                + ("" if count else ": none, so it is not reported")
            )
    if pairing is not None:
        lines += pairing.report()
    return "\n".join(lines)


def requested_tasks() -> List[str]:
    """The tasks of `--task`, with every flag they depend on checked before anything is loaded: each
    task one of TASKS and none twice; prediction files (`--pred`, `--gt`, one task) or a model
    (`--model`, `--dataset` with the tasks' ground truth, `--data_dir`), not both; a `--json_out`
    with `{task}` when there are several tasks.

    Raises:
        app.UsageError: naming the value received and what is expected.
    """
    tasks = FLAGS.task or []
    if not tasks:
        raise app.UsageError("--task is required (depth, flow or pose)")
    unknown = [task for task in tasks if task not in TASKS]
    if unknown or len(set(tasks)) != len(tasks):
        raise app.UsageError(
            f"--task={','.join(tasks)}: expected depth, flow or pose, each at most once"
        )
    if len(tasks) > 1:
        if FLAGS.pred:
            raise app.UsageError(
                f"--task={','.join(tasks)}: prediction-file mode scores one task per call"
            )
        if FLAGS.json_out and "{task}" not in FLAGS.json_out:
            raise app.UsageError(
                f"--json_out={FLAGS.json_out} with {len(tasks)} tasks: expected a path with "
                "{task} in it, e.g. eval/{task}.json"
            )
    if FLAGS.trivial and (FLAGS.model or FLAGS.untrained or FLAGS.step is not None):
        raise app.UsageError(
            f"--trivial scores the trivial predictions instead of a model; received --model="
            f"{FLAGS.model} --untrained={FLAGS.untrained} --step={FLAGS.step} as well"
        )
    if bool(FLAGS.pred) == bool(FLAGS.model or FLAGS.trivial):
        raise app.UsageError(
            "give either --pred with --gt (prediction files) or --model (or --trivial) with "
            "--dataset and --data_dir (model mode), not both nor neither"
        )
    if FLAGS.pred:
        if not FLAGS.gt:
            raise app.UsageError("--pred needs --gt")
        return tasks
    if not FLAGS.dataset or not FLAGS.data_dir:
        raise app.UsageError("--model needs --dataset and --data_dir")
    if FLAGS.pred_is_disparity:
        raise app.UsageError(
            "--pred_is_disparity describes a --pred file; model mode evaluates the model's depth"
        )
    for task in tasks:
        allowed = {
            "depth": datasets.DEPTH_DATASETS,
            "flow": datasets.FLOW_DATASETS,
            "pose": datasets.POSE_DATASETS,
        }[task]
        if FLAGS.dataset not in allowed:
            raise app.UsageError(
                f"--dataset={FLAGS.dataset} has no {task} ground truth; expected one of "
                f"{allowed}"
            )
    return tasks


def evaluate(task: Optional[str] = None, predictor=None) -> Tuple[Dict[str, float], str]:
    """Runs the evaluation the flags ask for; returns (JSON metrics, printed Markdown).

    Args:
        task: one of `requested_tasks()`; default: the only one of `--task` (its flags checked
            here).
        predictor: model mode: the predictor of `--model` (`load_model_predictor`), shared by the
            tasks of one call; default: loaded here.
    """
    if task is None:
        task = requested_tasks()[0]
    num_parameters = None
    if FLAGS.model or FLAGS.trivial:
        predictor = predictor or load_model_predictor()
        num_parameters = predictor.num_parameters

    pairing = None
    if task == "depth":
        if predictor is None:
            evaluator, pairing = depth_from_files()
        else:
            evaluator = depth_from_model(predictor)
        summary = evaluator.summary()
        cityscapes = (
            (FLAGS.gt_type == "cityscapes") if predictor is None else FLAGS.dataset == "cityscapes"
        )
        table = tables.depth_table(
            summary.metrics, FLAGS.name, FLAGS.train_data, num_parameters, cityscapes
        )
        markdown = table + "\n\n" + _report([summary], pairing=pairing)
        if depth_scaling() != "camera_height":
            return summary.metrics, markdown
        report = evaluator.scale_report()
        return {**summary.metrics, **report}, markdown + "\n\n" + tables.scale_table(report)
    if task == "flow":
        if predictor is None:
            metrics, sintel, summaries, pairing = flow_from_files()
        else:
            metrics, sintel, summaries = flow_from_model(predictor)
        table = (
            tables.sintel_flow_table(metrics, FLAGS.name)
            if sintel
            else tables.kitti_flow_table(metrics, FLAGS.name, num_parameters)
        )
        if any(key in metrics for key in flow.FLOW_OBJECT_KEYS):
            table += "\n\n" + tables.kitti_2015_flow_table(metrics, FLAGS.name)
        return metrics, table + "\n\n" + _report(summaries, pairing=pairing)
    if predictor is None:
        summary = pose.evaluate_pose(
            formats.read_poses_file(FLAGS.gt),
            formats.read_poses_file(prediction_files.resolve(FLAGS.pred, "pose")),
        )
        per_sequence = {_sequence_column(FLAGS.gt): summary.metrics}
    else:
        summaries, names = pose_from_model(predictor)
        per_sequence = {name: s.metrics for name, s in zip(names, summaries)}
        summary = pose.pooled_summary(summaries)
        if len(summaries) > 1:
            per_sequence["all"] = summary.metrics
    table = tables.pose_table(per_sequence, FLAGS.name)
    return summary.metrics, table + "\n\n" + _report([summary], f"{pose.SNIPPET}-frame window(s)")


def load_model_predictor():
    """The predictor of `--model` (model mode), at `--input_height` x `--input_width` if given.

    Raises:
        app.UsageError: only one of the two sizes, or `--untrained` with a SavedModel.
    """
    # Imported here so that file mode never loads TensorFlow.
    from dfpnet_tf.evaluation import predict  # pylint: disable=import-outside-toplevel

    if FLAGS.trivial:
        return predict.TrivialPredictor()
    input_hw = None
    if FLAGS.input_height or FLAGS.input_width:
        if not (FLAGS.input_height and FLAGS.input_width):
            raise app.UsageError("give both --input_height and --input_width, or neither")
        input_hw = (FLAGS.input_height, FLAGS.input_width)
    if FLAGS.untrained and FLAGS.step is not None:
        raise app.UsageError(
            f"--untrained scores the initial weights; --step={FLAGS.step} names a checkpoint: "
            "give one of them"
        )
    from_run = FLAGS.untrained or FLAGS.step is not None or FLAGS.weights != "auto"
    if from_run and predict.model_kind(FLAGS.model, need_checkpoint=False) != "run":
        raise app.UsageError(
            f"--untrained, --step and --weights need a training run directory as --model; "
            f"{FLAGS.model} is a SavedModel"
        )
    if FLAGS.untrained and FLAGS.weights != "auto":
        raise app.UsageError(
            f"--untrained scores the initial weights; --weights={FLAGS.weights} names weights of a "
            "checkpoint: give one of them"
        )
    return predict.load_predictor(
        FLAGS.model,
        input_hw,
        untrained=FLAGS.untrained,
        step=FLAGS.step,
        averaged=WEIGHTS[FLAGS.weights],
    )


def _write_json(path: str, metrics: Dict[str, float]) -> None:
    directory = os.path.dirname(path)
    if directory:
        os.makedirs(directory, exist_ok=True)
    with open(path, "w", encoding="utf-8") as handle:
        json.dump(metrics, handle, indent=2)
    logging.info("wrote %s", path)


def main(argv):
    """Evaluates each task, prints its Markdown table and writes its `--json_out`."""
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    tasks = requested_tasks()
    # The tasks share one model: it is built, restored and traced once.
    predictor = load_model_predictor() if FLAGS.model or FLAGS.trivial else None
    for task in tasks:
        metrics, markdown = evaluate(task, predictor)
        print(markdown)
        if FLAGS.json_out:
            _write_json(FLAGS.json_out.replace("{task}", task), metrics)


def run():
    """Console-script entry point (`dfpnet-eval`); `--help` lists this module's flags."""
    cli_help.run_tool(main, __name__)


if __name__ == "__main__":
    run()
