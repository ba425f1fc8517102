"""`make demo`: the main job end to end on the embedded default, the synthetic street scenes.

It runs the project's own command-line tools, each printed before it runs, so that every step can be
repeated by hand:

1. `dfpnet-synth` renders a training set and a held-out test set (another seed, so other streets);
2. `dfpnet-train --flagfile=experiments/demo.cfg` trains DFPNet without labels on the training set;
3. `dfpnet-eval` scores depth, flow and pose on the test set against its exact ground truth, next to the
   trivial baselines (a constant depth map, zero flow) scored by the same command in prediction-file mode;
4. `dfpnet-export` writes the SavedModel, and `dfpnet-infer` runs it on the test frames.

A second `make demo` resumes the run directory (nothing is retrained) and repeats the evaluation.
"""
import glob
import json
import os
import shlex
import subprocess
import sys

import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_string("out", "demo_out", "Directory for everything the demo writes.")
flags.DEFINE_string("flagfile_path", os.path.join("experiments", "demo.cfg"), "Training experiment of the demo.")
flags.DEFINE_integer("height", 96, "Height of the rendered frames (a multiple of 32).")
flags.DEFINE_integer("width", 320, "Width of the rendered frames (a multiple of 32).")
flags.DEFINE_integer("train_sequences", 4, "Drives rendered for training.")
flags.DEFINE_integer("train_frames", 26, "Frames per training drive.")
flags.DEFINE_integer("test_frames", 12, "Frames of the held-out test drive.")

DRIVE_GLOB = os.path.join("2000_01_01", "2000_01_01_drive_*_sync")


def _tool(module, *args):
    """Runs `python -m module args` and fails the demo with its exit code if it fails."""
    command = [sys.executable, "-m", module, *args]
    print(f"\n$ {' '.join(shlex.quote(c) for c in command)}", flush=True)
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL=os.environ.get("TF_CPP_MIN_LOG_LEVEL", "2"))
    result = subprocess.run(command, env=env, check=False)
    if result.returncode:
        raise SystemExit(f"demo step failed with exit code {result.returncode}: {module}")


def _render(out_dir, sequences, frames, seed):
    if glob.glob(os.path.join(out_dir, DRIVE_GLOB)):
        print(f"\n(reusing the synthetic drives in {out_dir})")
        return
    _tool("data_pipeline.synth.cli", f"--out={out_dir}", f"--sequences={sequences}", f"--frames={frames}",
          f"--height={FLAGS.height}", f"--width={FLAGS.width}", f"--seed={seed}", "--moving_cars")


def _write_baselines(test_dir, baseline_dir):
    """Trivial predictions for the test drive: a constant depth map (.npy) and zero flow (.flo files)."""
    from dfpnet_tf import formats  # numpy + OpenCV only

    drive = sorted(glob.glob(os.path.join(test_dir, DRIVE_GLOB)))[0]
    depth_files = sorted(glob.glob(os.path.join(drive, "proj_depth", "groundtruth", "image_02", "*.png")))
    flow_files = sorted(glob.glob(os.path.join(drive, "flow_occ", "*.png")))
    os.makedirs(os.path.join(baseline_dir, "zero_flow"), exist_ok=True)
    np.save(os.path.join(baseline_dir, "constant_depth.npy"),
            np.ones((len(depth_files), FLAGS.height, FLAGS.width), np.float32))
    for path in flow_files:
        name = os.path.splitext(os.path.basename(path))[0] + ".flo"
        formats.write_flo(os.path.join(baseline_dir, "zero_flow", name),
                          np.zeros((FLAGS.height, FLAGS.width, 2), np.float32))
    return drive


def _summary(paths):
    rows = []
    for label, path in paths:
        with open(path, encoding="utf-8") as f:
            metrics = json.load(f)
        shown = {k: v for k, v in metrics.items() if isinstance(v, (int, float))}
        rows.append(f"  {label:28s} " + "  ".join(f"{k}={v:.4f}" for k, v in shown.items()))
    return "\n".join(rows)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    out = FLAGS.out
    train_dir = os.path.join(out, "synth_train")
    test_dir = os.path.join(out, "synth_test")
    run_dir = os.path.join(out, "run")
    eval_dir = os.path.join(out, "eval")
    os.makedirs(eval_dir, exist_ok=True)

    _render(train_dir, FLAGS.train_sequences, FLAGS.train_frames, seed=0)
    _render(test_dir, 1, FLAGS.test_frames, seed=1)

    _tool("dfpnet_tf.training.cli", f"--flagfile={FLAGS.flagfile_path}", f"--run_dir={run_dir}",
          f"--data=data_dir={train_dir}", f"--data=height={FLAGS.height}", f"--data=width={FLAGS.width}")

    results = []
    for task in ("depth", "flow", "pose"):
        path = os.path.join(eval_dir, f"{task}.json")
        _tool("dfpnet_tf.evaluation.cli", f"--task={task}", f"--model={run_dir}", "--dataset=synthetic",
              f"--data_dir={test_dir}", f"--json_out={path}", "--train_data=synthetic")
        results.append((f"DFPNet {task}", path))

    baseline_dir = os.path.join(out, "baselines")
    drive = _write_baselines(test_dir, baseline_dir)
    depth_gt = os.path.join(drive, "proj_depth", "groundtruth", "image_02")
    for label, task, pred, gt in (
        ("constant depth", "depth", os.path.join(baseline_dir, "constant_depth.npy"), depth_gt),
        ("zero flow", "flow", os.path.join(baseline_dir, "zero_flow"), os.path.join(drive, "flow_occ")),
    ):
        path = os.path.join(eval_dir, f"baseline_{task}.json")
        _tool("dfpnet_tf.evaluation.cli", f"--task={task}", f"--pred={pred}", f"--gt={gt}", f"--json_out={path}",
              f"--name={label}")
        results.append((f"baseline: {label}", path))

    savedmodel = os.path.join(out, "savedmodel")
    _tool("dfpnet_tf.export.cli", f"--checkpoint={run_dir}", f"--out={savedmodel}")
    _tool("dfpnet_tf.export.infer", f"--model={savedmodel}", f"--input={os.path.join(drive, 'image_02', 'data')}",
          f"--out={os.path.join(out, 'inference')}")

    print("\nDemo results on the held-out synthetic drive (exact ground truth):")
    print(_summary(results))
    print(f"\nEverything is under {out}/: run/ (checkpoints, metrics.jsonl, tensorboard/), eval/, "
          "savedmodel/, inference/ (depth, flow, occlusion pictures and the trajectory).")


def run():
    app.run(main)


if __name__ == "__main__":
    run()
