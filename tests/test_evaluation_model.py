"""`dfpnet-eval` model mode: model detection, the SavedModel and Keras adapters, and the synthetic
test sets.

The SavedModel is a stand-in written by the test with exactly the signatures of docs/INTERFACES.md
(`depth`, `flow`, `pose`; inputs `image_t`, `image_t1` uint8 RGB), whose outputs are known functions
of the input, so the evaluation's answers are known too.
"""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import tensorflow as tf
from support.processes import eval_cli

from dfpnet_tf import formats
from dfpnet_tf.evaluation import datasets, depth, flow, ground_truth, predict

_ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2")
_H, _W, _FRAMES = 32, 64, 6
_DRIVE = "2000_01_01/2000_01_01_drive_0000_sync"
_FLOW = (1.5, -0.5)


def _gt_depth(rgb):
    """The fixture's ground truth: depth in metres as a function of the red channel."""
    return 2.0 + rgb[..., 0].astype(np.float64) / 255.0 * 40.0


def _write_synthetic(root, drive_name=_DRIVE, axis=2, seed=3):
    """The synthetic layout of docs/INTERFACES.md: camera moving 1 m per frame along `axis` (2:
    forward), flow constant."""
    drive = os.path.join(root, drive_name)
    for sub in ("image_02/data", "proj_depth/groundtruth/image_02", "flow_occ", "flow_noc"):
        os.makedirs(os.path.join(drive, sub))
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (_FRAMES, 1, 1))
    for i in range(_FRAMES):
        rgb = rng.integers(0, 256, size=(_H, _W, 3), dtype=np.uint8)
        assert cv2.imwrite(
            os.path.join(drive, "image_02/data", f"{i:010d}.png"),
            cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
        )
        formats.write_depth_png(
            os.path.join(drive, "proj_depth/groundtruth/image_02", f"{i:010d}.png"), _gt_depth(rgb)
        )
        poses[i, axis, 3] = float(i)
        if i < _FRAMES - 1:
            flow = np.broadcast_to(np.array(_FLOW), (_H, _W, 2))
            noc = np.ones((_H, _W), bool)
            noc[:, -2:] = False
            formats.write_kitti_flow_png(os.path.join(drive, "flow_occ", f"{i:010d}.png"), flow)
            formats.write_kitti_flow_png(
                os.path.join(drive, "flow_noc", f"{i:010d}.png"), flow, noc
            )
    formats.write_poses_file(os.path.join(drive, "poses.txt"), poses)
    return drive


class _StandIn(tf.Module):
    """Depth = half the fixture's ground truth, constant flow, 1 m forward motion per pair."""

    def __init__(self):
        super().__init__()
        self.scale = tf.Variable(0.5)

    def _outputs(self, image_t):
        red = tf.cast(image_t[..., :1], tf.float32)
        shape = tf.shape(image_t)
        return {
            "depth": self.scale * (2.0 + red / 255.0 * 40.0),
            "flow": tf.ones(tf.concat([shape[:3], [2]], 0)) * tf.constant(_FLOW, tf.float32),
            "occlusion": tf.zeros(tf.concat([shape[:3], [1]], 0)),
            "pose": tf.tile(tf.constant([[0.0, 0.0, -1.0, 0.0, 0.0, 0.0]]), [shape[0], 1]),
        }

    @tf.function(
        input_signature=[
            tf.TensorSpec([None, None, None, 3], tf.uint8, name="image_t"),
            tf.TensorSpec([None, None, None, 3], tf.uint8, name="image_t1"),
        ]
    )
    def depth(self, image_t, image_t1):
        del image_t1
        return {"depth": self._outputs(image_t)["depth"]}

    @tf.function(
        input_signature=[
            tf.TensorSpec([None, None, None, 3], tf.uint8, name="image_t"),
            tf.TensorSpec([None, None, None, 3], tf.uint8, name="image_t1"),
        ]
    )
    def flow(self, image_t, image_t1):
        del image_t1
        out = self._outputs(image_t)
        return {"flow": out["flow"], "occlusion": out["occlusion"]}

    @tf.function(
        input_signature=[
            tf.TensorSpec([None, None, None, 3], tf.uint8, name="image_t"),
            tf.TensorSpec([None, None, None, 3], tf.uint8, name="image_t1"),
        ]
    )
    def pose(self, image_t, image_t1):
        del image_t1
        return {"pose": self._outputs(image_t)["pose"]}


@pytest.fixture(scope="module")
def saved_model(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("export") / "saved_model")
    module = _StandIn()
    tf.saved_model.save(
        module,
        path,
        signatures={
            "serving_default": module.depth,
            "depth": module.depth,
            "flow": module.flow,
            "pose": module.pose,
        },
    )
    return path


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("synthetic"))
    _write_synthetic(root)
    return root


def test_model_kind_detection(tmp_path, saved_model):
    assert predict.model_kind(saved_model) == "saved_model"
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"data": {"height": 64, "width": 96}}))
    assert predict.model_kind(str(run)) == "run"
    assert predict.run_input_size(str(run)) == (64, 96)
    with pytest.raises(FileNotFoundError, match="neither a SavedModel"):
        predict.model_kind(str(tmp_path))


def test_saved_model_predictor(saved_model):
    predictor = predict.SavedModelPredictor(saved_model)
    rgb = np.zeros((_H, _W, 3), np.uint8)
    rgb[..., 0] = 255
    np.testing.assert_allclose(predictor.depth(rgb, rgb), np.full((_H, _W), 21.0))
    np.testing.assert_allclose(predictor.flow(rgb, rgb)[3, 5], _FLOW)
    expected = np.eye(4)
    expected[2, 3] = -1.0
    np.testing.assert_allclose(predictor.pose(rgb, rgb), expected, atol=1e-7)
    assert predictor.num_parameters == 1
    with pytest.raises(ValueError, match="uint8 RGB"):
        predictor.depth(rgb.astype(np.float32), rgb)


def test_synthetic_test_sets(synthetic):
    items = datasets.depth_items("synthetic", synthetic)
    assert len(items) == _FRAMES
    assert items[-1].image_t1.endswith(
        f"{_FRAMES - 2:010d}.png"
    )  # the last frame pairs with the previous one
    flows = datasets.flow_items("synthetic", synthetic)
    assert len(flows) == _FRAMES - 1 and all(item.gt_noc for item in flows)
    sequence = datasets.pose_sequence("synthetic", synthetic)
    assert len(sequence.images) == _FRAMES
    with pytest.raises(FileNotFoundError, match="drives present: \\['0000'\\]"):
        datasets.pose_sequence("synthetic", synthetic, "0003")
    with pytest.raises(FileNotFoundError, match="no KITTI raw drive"):
        datasets.depth_items("synthetic", os.path.join(synthetic, "missing"))


@pytest.mark.slow
def test_cli_model_mode_with_saved_model(tmp_path, saved_model, synthetic):
    # All three tasks in one call (one model load): one table and one JSON per task.
    result = eval_cli(
        "--task=depth,flow,pose",
        f"--model={saved_model}",
        "--dataset=synthetic",
        f"--data_dir={synthetic}",
        f"--json_out={tmp_path / '{task}.json'}",
        timeout=300,
    )
    assert result.stdout.count("| DFPNet (Ours) |") >= 3
    outputs = {
        task: json.loads((tmp_path / f"{task}.json").read_text())
        for task in ("depth", "flow", "pose")
    }
    # Depth: the stand-in is half the ground truth before PNG quantisation; median scaling removes
    # the half.
    drive = os.path.join(synthetic, _DRIVE)
    preds, gts = [], []
    for i in range(_FRAMES):
        rgb = datasets.read_rgb(os.path.join(drive, "image_02/data", f"{i:010d}.png"))
        preds.append(0.5 * _gt_depth(rgb))
        gts.append(
            formats.read_depth_png(
                os.path.join(drive, "proj_depth/groundtruth/image_02", f"{i:010d}.png")
            )
        )
    expected = depth.evaluate_depth(preds, gts).metrics
    assert outputs["depth"] == pytest.approx(expected, rel=1e-3, abs=1e-7)  # float32 model outputs
    assert outputs["depth"]["abs_rel"] < 1e-3 and outputs["depth"]["a1"] == 1.0
    # The stand-in's flow is the ground truth, so it is exact on the pixels that leave the image too;
    # their share is the ground truth's.
    shares = []
    for name in sorted(os.listdir(os.path.join(drive, "flow_occ"))):
        gt, valid = ground_truth.read_flow(os.path.join(drive, "flow_occ", name))
        leaves = flow.leaves_image(gt)[valid.astype(bool)]
        if leaves.any():
            shares.append(100.0 * leaves.mean())
    assert shares, "the fixture's flow should carry some pixels out of the image"
    assert outputs["flow"] == pytest.approx(
        {
            "epe": 0.0,
            "fl": 0.0,
            "epe_out": 0.0,
            "out_pct": float(np.mean(shares)),
            "epe_noc": 0.0,
            "fl_noc": 0.0,
        },
        abs=1e-6,
    )
    assert list(outputs["pose"]) == ["ate_mean", "ate_std"]
    assert outputs["pose"]["ate_mean"] == pytest.approx(0.0, abs=1e-6)


def _tiny_run(tmp_path, keep=1):
    """A run directory as dfpnet-train writes it (docs/INTERFACES.md), config.json of the tiny
    preset at 32 x 64, and its model; returns (run, model, manager), the manager saving model= to
    run/checkpoints."""
    from dfpnet_tf.model import (  # pylint: disable=import-outside-toplevel
        DFPNetConfig,
        build_dfpnet,
    )

    config = DFPNetConfig.tiny()
    model = build_dfpnet(config)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(
        json.dumps({"model": config.to_dict(), "data": {"height": 32, "width": 64}})
    )
    manager = tf.train.CheckpointManager(
        tf.train.Checkpoint(model=model), str(run / "checkpoints"), keep
    )
    return run, model, manager


@pytest.mark.slow
def test_run_directory_predictor_on_tiny_dfpnet(tmp_path, synthetic):
    run, model, manager = _tiny_run(tmp_path)
    manager.save()
    predictor = predict.load_predictor(str(run))
    assert isinstance(predictor, predict.KerasPredictor)
    assert predictor.num_parameters == sum(int(np.prod(v.shape)) for v in model.trainable_variables)

    item = datasets.depth_items("synthetic", synthetic)[0]
    image_t, image_t1 = datasets.read_rgb(item.image_t), datasets.read_rgb(item.image_t1)
    # The restored weights are the saved ones: same outputs as the original model on the same input.
    reference = predict.KerasPredictor(model, (32, 64))
    np.testing.assert_allclose(
        predictor.depth(image_t, image_t1), reference.depth(image_t, image_t1), rtol=1e-5
    )
    assert predictor.depth(image_t, image_t1).shape == (32, 64)
    big = np.repeat(
        np.repeat(image_t, 2, axis=0), 2, axis=1
    )  # 64 x 128 frames: resized to 32 x 64 and back
    assert predictor.flow(big, big).shape == (64, 128, 2)
    transform = predictor.pose(image_t, image_t1)
    assert transform.shape == (4, 4) and np.allclose(transform[3], [0, 0, 0, 1])
    np.testing.assert_allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3), atol=1e-5)
    evaluator = depth.DepthEvaluator()
    evaluator.add(predictor.depth(image_t, image_t1), item.load_gt(), name=item.name)
    assert set(evaluator.summary().metrics) == set(depth.DEPTH_KEYS)


@pytest.mark.slow
def test_untrained_baseline_is_the_runs_initial_model(tmp_path, synthetic):
    from dfpnet_tf.model import (  # pylint: disable=import-outside-toplevel
        DFPNetConfig,
        build_dfpnet,
    )

    config = DFPNetConfig.tiny()
    run = tmp_path / "run"
    run.mkdir()
    # config.json only, as a run directory is before its first checkpoint; seed 3 as
    # TrainConfig.seed.
    (run / "config.json").write_text(
        json.dumps(
            {"model": config.to_dict(), "train": {"seed": 3}, "data": {"height": 32, "width": 64}}
        )
    )
    with pytest.raises(FileNotFoundError, match="neither a SavedModel directory"):
        predict.load_predictor(str(run))
    tf.keras.utils.set_random_seed(3)
    initial = predict.KerasPredictor(build_dfpnet(config), (32, 64))
    untrained = predict.load_predictor(str(run), untrained=True)
    item = datasets.depth_items("synthetic", synthetic)[0]
    image_t, image_t1 = datasets.read_rgb(item.image_t), datasets.read_rgb(item.image_t1)
    np.testing.assert_array_equal(
        untrained.depth(image_t, image_t1), initial.depth(image_t, image_t1)
    )
    out = tmp_path / "pose.json"
    eval_cli(
        "--task=pose",
        f"--model={run}",
        "--untrained",
        "--dataset=synthetic",
        f"--data_dir={synthetic}",
        f"--json_out={out}",
        timeout=300,
    )
    assert set(json.loads(out.read_text())) == {"ate_mean", "ate_std"}


def test_step_picks_that_checkpoint_of_the_run(tmp_path, synthetic):
    run, model, manager = _tiny_run(tmp_path, keep=5)
    item = datasets.depth_items("synthetic", synthetic)[0]
    image_t, image_t1 = datasets.read_rgb(item.image_t), datasets.read_rgb(item.image_t1)
    reference = predict.KerasPredictor(model, (32, 64))
    depths = {}
    for step in (150, 300):
        # Other weights at each step, so that restoring the wrong checkpoint shows.
        for variable in model.trainable_variables:
            variable.assign(variable * 0.9 + 0.01)
        manager.save(checkpoint_number=step)
        depths[step] = reference.depth(image_t, image_t1)
    assert not np.allclose(depths[150], depths[300])
    for step in (150, 300):
        chosen = predict.load_predictor(str(run), step=step)
        np.testing.assert_allclose(chosen.depth(image_t, image_t1), depths[step], rtol=1e-5)
    np.testing.assert_allclose(
        predict.load_predictor(str(run)).depth(image_t, image_t1), depths[300], rtol=1e-5
    )
    with pytest.raises(FileNotFoundError, match=r"no checkpoint of step 200.*\[150, 300\]"):
        predict.load_predictor(str(run), step=200)
    with pytest.raises(ValueError, match="untrained=True keeps the initial weights"):
        predict.load_predictor(str(run), untrained=True, step=150)
    result = eval_cli(
        "--task=depth",
        f"--model={run}",
        "--step=200",
        "--dataset=synthetic",
        f"--data_dir={synthetic}",
        expect_ok=False,
    )
    assert (
        result.stderr.strip()
        .splitlines()[-1]
        .startswith(f"dfpnet-eval: error: {run} has no checkpoint of step 200")
    )


def test_trivial_predictions_score_as_the_baseline_files_do(tmp_path, synthetic):
    # --trivial in model mode against write_baselines' files in prediction-file mode, on one drive:
    # the same numbers, so that the demo's pooled baselines mean what the per-drive ones meant.
    from dfpnet_tf.evaluation.baselines import (  # pylint: disable=import-outside-toplevel
        write_baselines,
    )

    eval_cli(
        "--task=depth,flow,pose",
        "--trivial",
        "--dataset=synthetic",
        f"--data_dir={synthetic}",
        f"--json_out={tmp_path / 'trivial_{task}.json'}",
        timeout=300,
    )
    drive = write_baselines(synthetic, str(tmp_path / "files"), _H, _W)
    for task, pred, gt in (
        ("depth", "constant_depth.npy", "proj_depth/groundtruth/image_02"),
        ("flow", "zero_flow", "flow_occ"),
        ("pose", "zero_motion.txt", "poses.txt"),
    ):
        eval_cli(
            f"--task={task}",
            f"--pred={tmp_path / 'files' / pred}",
            f"--gt={os.path.join(drive, gt)}",
            f"--json_out={tmp_path / f'files_{task}.json'}",
        )
        trivial = json.loads((tmp_path / f"trivial_{task}.json").read_text())
        files = json.loads((tmp_path / f"files_{task}.json").read_text())
        assert trivial == pytest.approx(files, rel=1e-12, abs=1e-12), task
    # The fixture's camera moves 1 m per frame: zero motion is off by a known, non-zero ATE.
    assert json.loads((tmp_path / "trivial_pose.json").read_text())["ate_mean"] > 0.1


def test_sequence_all_pools_the_pose_windows_of_every_drive(tmp_path, saved_model):
    # Two drives, the camera moving forward and sideways; the stand-in predicts 1 m forward per frame,
    # so the first drive scores 0 and the second does not (no scale aligns a wrong direction): the
    # pooled ATE is the mean over the windows of both.
    root = tmp_path / "two"
    _write_synthetic(str(root))
    _write_synthetic(str(root), "2000_01_01/2000_01_01_drive_0001_sync", axis=0, seed=4)
    scores = {}
    for sequence in ("0000", "0001", "all"):
        out = tmp_path / f"pose_{sequence}.json"
        result = eval_cli(
            "--task=pose",
            f"--model={saved_model}",
            "--dataset=synthetic",
            f"--data_dir={root}",
            f"--sequence={sequence}",
            f"--json_out={out}",
            timeout=300,
        )
        scores[sequence] = json.loads(out.read_text())
    assert scores["0000"]["ate_mean"] == pytest.approx(0.0, abs=1e-6)
    assert scores["0001"]["ate_mean"] > 0.1
    # Equal drives, equal window counts: the pooled mean is the mean of the two.
    assert scores["all"]["ate_mean"] == pytest.approx(
        0.5 * (scores["0000"]["ate_mean"] + scores["0001"]["ate_mean"]), rel=1e-9
    )
    assert scores["all"]["ate_std"] > scores["0001"]["ate_std"]
    # One column per drive and one for all of them, over both drives' windows.
    assert "| 2000_01_01_drive_0001_sync | all |" in result.stdout
    windows = 2 * (_FRAMES - 4)
    assert f"evaluated {windows} 5-frame window(s)" in result.stdout
    # Without --sequence a root of several drives is refused, naming them.
    result = eval_cli(
        "--task=pose",
        f"--model={saved_model}",
        "--dataset=synthetic",
        f"--data_dir={root}",
        expect_ok=False,
    )
    assert "holds 2 drives ['0000', '0001']; choose one with --sequence" in result.stderr


@pytest.mark.parametrize(
    "args,message",
    [
        (
            ["--task=pose", "--trivial", "--model=m", "--dataset=synthetic", "--data_dir=d"],
            "--trivial scores the trivial predictions instead of a model; received --model=m",
        ),
        (
            ["--task=pose", "--trivial", "--pred=p.txt", "--gt=g.txt"],
            "give either --pred with --gt (prediction files) or --model (or --trivial)",
        ),
    ],
)
def test_trivial_flag_conflicts_are_named(args, message):
    result = eval_cli(*args, expect_ok=False)
    assert message in result.stderr, result.stderr


def test_sequence_all_is_for_synthetic_roots(tmp_path):
    result = eval_cli(
        "--task=pose",
        "--trivial",
        "--dataset=kitti_odometry",
        f"--data_dir={tmp_path}",
        "--sequence=all",
        expect_ok=False,
    )
    assert "--sequence=all is for --dataset=synthetic; received --dataset=kitti_odometry" in (
        result.stderr
    )


_COUNT_LOADS = """
import sys
from absl import app
from dfpnet_tf.evaluation import cli, predict
loads = []
load = predict.load_predictor
predict.load_predictor = lambda *args, **kwargs: loads.append(args) or load(*args, **kwargs)
sys.argv = ["dfpnet-eval", *sys.argv[1:]]
try:
    app.run(cli.main)
finally:
    print("loads:", len(loads))
"""


@pytest.mark.slow
def test_several_tasks_load_the_model_once(tmp_path, saved_model, synthetic):
    result = subprocess.run(
        [
            sys.executable,
            "-c",
            _COUNT_LOADS,
            "--task=depth,flow,pose",
            f"--model={saved_model}",
            "--dataset=synthetic",
            f"--data_dir={synthetic}",
            f"--json_out={tmp_path / '{task}.json'}",
        ],
        capture_output=True,
        text=True,
        env=_ENV,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "loads: 1" in result.stdout, result.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["depth.json", "flow.json", "pose.json"]
