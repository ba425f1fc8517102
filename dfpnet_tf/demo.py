"""`make demo`: the main job end to end on the embedded default, the synthetic street scenes.

It runs the project's own command-line tools, each printed with its command line, so that every step
can be repeated by hand:

1. `dfpnet-synth` renders a training set and a held-out test set of several drives (another seed,
   so other streets, slow and fast ones);
2. `dfpnet-train --flagfile=experiments/demo.cfg` trains DFPNet without labels on the training set,
   within a wall-clock budget (`--train_minutes`);
3. `dfpnet-eval` scores depth, flow and pose on the test set against its exact ground truth, next to
   the untrained model (`--untrained`: the same network with its initial weights) and the trivial
   baselines (`--trivial`: a constant depth map, zero flow, zero motion), all three pooled the same
   way over the test drives (every image and flow pair; the pose windows of every drive,
   `--sequence=all`);
4. `dfpnet-export` writes the SavedModel, and `dfpnet-infer` runs it on the first test drive's frames
   (the three evaluations and the export run two at a time, each printed with its output when it
   ends);
5. `results.json` collects every score (`abs_rel`, `epe`, `ate_mean` and the rest of each table),
   and `overview.png` puts a test frame beside its predicted depth, flow and occlusion.

A second `make demo` resumes the run directory (a finished run is not retrained) and repeats the
evaluation.
"""

import glob
import json
import os
import re
import shlex
import subprocess
import sys
import tempfile

import numpy as np
from absl import app, flags

from dfpnet_tf.evaluation.baselines import DRIVE_GLOB

FLAGS = flags.FLAGS


def define_flags():
    """Registers the demo's flags. Called only when it runs as a script: tests import this module
    next to other absl tools (dfpnet_tf.export.infer also has an `--out`), and absl flags are
    process-global."""
    flags.DEFINE_string("out", "demo_out", "Directory for everything the demo writes.")
    flags.DEFINE_string(
        "flagfile_path", os.path.join("experiments", "demo.cfg"), "Training experiment of the demo."
    )
    flags.DEFINE_integer("height", 96, "Height of the rendered frames (a multiple of 32).")
    flags.DEFINE_integer("width", 320, "Width of the rendered frames (a multiple of 32).")
    flags.DEFINE_integer("train_sequences", 4, "Drives rendered for training.")
    flags.DEFINE_integer("train_frames", 26, "Frames per training drive.")
    flags.DEFINE_integer(
        "test_sequences",
        4,
        "Drives of the held-out test set. The first is the drive of --test_sequences=1, bit for bit; "
        "with the default seed two of the four are slow and two fast (docs/RESULTS.md, 'The flow "
        "that leaves the frame').",
    )
    flags.DEFINE_integer("test_frames", 20, "Frames per held-out test drive.")
    flags.DEFINE_integer(
        "test_seed",
        5,
        "Seed of the held-out test drives (the training drives use seed 0; docs/RESULTS.md says "
        "which drives each choice of the demo's experiment was judged on).",
    )
    flags.DEFINE_enum(
        "style",
        "kitti",
        ["kitti", "classic"],
        "Scene style of the rendered drives (dfpnet-synth --style): "
        "kitti has varied speeds, turns, shadows and object masks.",
    )
    flags.DEFINE_float(
        "frame_rate",
        10.0,
        "Frame rate of the rendered drives (dfpnet-synth --frame_rate), KITTI's 10 " "by default.",
    )
    flags.DEFINE_float(
        "train_minutes",
        12.0,
        "Wall-clock budget of the training step (TrainConfig.max_minutes); the "
        "run stops with a checkpoint when it runs out. 0 = no budget.",
    )


def _command(module, args):
    return [sys.executable, "-m", module, *args]


def _printable(command):
    return f"\n$ {' '.join(shlex.quote(c) for c in command)}"


def _env():
    return dict(os.environ, TF_CPP_MIN_LOG_LEVEL=os.environ.get("TF_CPP_MIN_LOG_LEVEL", "2"))


def _tool(module, *args):
    """Runs `python -m module args` and fails the demo with its exit code if it fails."""
    command = _command(module, args)
    print(_printable(command), flush=True)
    result = subprocess.run(command, env=_env(), check=False)
    if result.returncode:
        raise SystemExit(f"demo step failed with exit code {result.returncode}: {module}")


def _tools_side_by_side(steps, width=2):
    """Runs the `(module, args)` steps `width` at a time, each printed with its whole output when it
    ends, in the order given; fails the demo after all have ended if any failed.

    The evaluations and the export after the training are independent, and each spends much of its
    time on one core (importing TensorFlow, building and tracing the model), so two at a time take
    about the time of one on two cores.
    """
    pending, running, failed = list(steps), [], []
    while pending or running:
        while pending and len(running) < width:
            module, args = pending.pop(0)
            command = _command(module, args)
            output = tempfile.TemporaryFile(mode="w+")
            process = subprocess.Popen(
                command, env=_env(), stdout=output, stderr=subprocess.STDOUT, text=True
            )
            running.append((module, command, output, process))
        module, command, output, process = running.pop(0)
        code = process.wait()
        output.seek(0)
        print(_printable(command), flush=True)
        sys.stdout.write(output.read())
        sys.stdout.flush()
        output.close()
        if code:
            failed.append(f"{module} (exit code {code})")
    if failed:
        raise SystemExit(f"demo step failed: {', '.join(failed)}")


def _render(out_dir, sequences, frames, seed):
    """Renders the drives, or reuses the ones a previous demo rendered into `out_dir` with the same
    arguments."""
    args = [
        f"--sequences={sequences}",
        f"--frames={frames}",
        f"--height={FLAGS.height}",
        f"--width={FLAGS.width}",
        f"--seed={seed}",
        f"--frame_rate={FLAGS.frame_rate}",
        "--moving_cars",
        f"--style={FLAGS.style}",
    ]
    record = os.path.join(out_dir, "dfpnet_synth_args.json")
    if glob.glob(os.path.join(out_dir, DRIVE_GLOB)):
        previous = None
        if os.path.exists(record):
            with open(record, encoding="utf-8") as f:
                previous = json.load(f)
        if previous != args:
            raise SystemExit(
                f"{out_dir} holds synthetic drives rendered with {previous or 'unrecorded arguments'}, "
                f"but this demo needs {args}: pass another --out or remove {out_dir}"
            )
        print(f"\n(reusing the synthetic drives in {out_dir})")
        return
    _tool("data_pipeline.synth.cli", f"--out={out_dir}", *args)
    with open(record, "w", encoding="utf-8") as f:
        json.dump(args, f)


# The headline metric of each task in results.json, and the baseline it has to beat (lower is
# better).
HEADLINE = {
    "depth": ("abs_rel", "constant_depth"),
    "flow": ("epe", "zero_flow"),
    "pose": ("ate_mean", "zero_motion"),
}
# Scores on the cars alone (the drives' object masks), reported with their ratio to the same
# baseline.
OBJECT_METRICS = {"abs_rel_fg": "constant_depth", "epe_fg": "zero_flow"}


def _read_json(path):
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _results(eval_dir):
    """results.json: every table of the trained model, the untrained model and the baselines, and a
    verdict."""
    results = {"model": {}, "untrained": {}, "baselines": {}, "ahead": {}, "ratio_to_baseline": {}}
    for task, (metric, baseline) in HEADLINE.items():
        results["model"].update(_read_json(os.path.join(eval_dir, f"{task}.json")))
        results["untrained"].update(_read_json(os.path.join(eval_dir, f"untrained_{task}.json")))
        results["baselines"][baseline] = _read_json(os.path.join(eval_dir, f"baseline_{task}.json"))
        model = results["model"][metric]
        rivals = (results["untrained"][metric], results["baselines"][baseline][metric])
        results["ahead"][metric] = bool(all(model < rival for rival in rivals))
    results["ahead_of_every_baseline"] = all(results["ahead"].values())
    for metric, baseline in dict(HEADLINE.values(), **OBJECT_METRICS).items():
        reference = results["baselines"][baseline].get(metric)
        if metric in results["model"] and reference:
            results["ratio_to_baseline"][metric] = results["model"][metric] / reference
    return results


def _training_extent(run_dir):
    """{"steps": trained, "planned_steps": of the schedule (None when the epoch length came from the
    data)}.

    Read from the run's files rather than from the trainer's log: the newest checkpoint's number is
    its step, and config.json holds the schedule.
    """
    numbers = [
        int(m.group(1))
        for path in glob.glob(os.path.join(run_dir, "checkpoints", "ckpt-*.index"))
        if (m := re.search(r"ckpt-(\d+)\.index$", path))
    ]
    with open(os.path.join(run_dir, "config.json"), encoding="utf-8") as f:
        train = json.load(f)["train"]
    planned = train["max_steps"] or (
        train["epochs"] * train["steps_per_epoch"] if train["steps_per_epoch"] else None
    )
    return {"steps": max(numbers, default=0), "planned_steps": planned}


def _summary(results):
    rows = [f"  {'':18s} " + "".join(f"{metric:>10s}" for metric, _ in HEADLINE.values())]
    for label, values in (
        ("DFPNet (trained)", results["model"]),
        ("untrained model", results["untrained"]),
    ):
        rows.append(
            f"  {label:18s} "
            + "".join(f"{values[metric]:10.4f}" for metric, _ in HEADLINE.values())
        )
    rows.append(
        f"  {'trivial baseline':18s} "
        + "".join(
            f"{results['baselines'][baseline][metric]:10.4f}"
            for metric, baseline in HEADLINE.values()
        )
    )
    rows.append("  (constant median depth, zero flow, zero motion; lower is better)")
    rows.append(
        "  Trained / baseline: "
        + ", ".join(
            f"{metric} {ratio:.2f}x" for metric, ratio in results["ratio_to_baseline"].items()
        )
        + " (_fg: the cars alone)"
    )
    verdict = "ahead of" if results["ahead_of_every_baseline"] else "NOT ahead of"
    rows.append(
        f"  The trained model is {verdict} the untrained model and every baseline on all three tasks: "
        + ", ".join(
            f"{metric} {'yes' if ahead else 'no'}" for metric, ahead in results["ahead"].items()
        )
    )
    extent = results.get("training")
    if extent and extent["planned_steps"] and extent["steps"] < extent["planned_steps"]:
        rows.append(
            f"  Training stopped at step {extent['steps']} of {extent['planned_steps']}: the wall-clock budget "
            "(--train_minutes) ran out first, so these are the scores of a shortened run. "
            "`make demo DEMO_FLAGS=--train_minutes=0` trains the whole schedule (it resumes this run)."
        )
    return "\n".join(rows)


def _overview(drive, inference_dir, path, index=3):
    """One test frame beside the predicted depth, flow and occlusion of its pair, stacked
    vertically."""
    import cv2  # pylint: disable=import-outside-toplevel

    frames = sorted(glob.glob(os.path.join(drive, "image_02", "data", "*.png")))
    index = min(index, len(frames) - 2)
    stem = f"{index:06d}.png"
    panels = [cv2.imread(frames[index])]
    for kind in ("depth", "flow", "occlusion"):
        panel = cv2.imread(os.path.join(inference_dir, kind, stem))
        if panel is None:
            raise FileNotFoundError(
                f"dfpnet-infer did not write {os.path.join(inference_dir, kind, stem)}"
            )
        panels.append(panel)
    cv2.imwrite(path, np.concatenate(panels, axis=0))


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
    _render(test_dir, FLAGS.test_sequences, FLAGS.test_frames, seed=FLAGS.test_seed)
    _train(run_dir, train_dir)
    savedmodel = os.path.join(out, "savedmodel")
    _tools_side_by_side(
        _evaluations(run_dir, test_dir, eval_dir)
        + [("dfpnet_tf.export.cli", [f"--checkpoint={run_dir}", f"--out={savedmodel}"])]
    )
    drive = sorted(glob.glob(os.path.join(test_dir, DRIVE_GLOB)))[0]
    inference_dir = _infer(out, savedmodel, drive)
    _overview(drive, inference_dir, os.path.join(out, "overview.png"))
    _report(out, eval_dir, run_dir)


def _train(run_dir, train_dir):
    """Step 2: dfpnet-train on the rendered training drives, within the wall-clock budget."""
    _tool(
        "dfpnet_tf.training.cli",
        f"--flagfile={FLAGS.flagfile_path}",
        f"--run_dir={run_dir}",
        f"--data=data_dir={train_dir}",
        f"--data=height={FLAGS.height}",
        f"--data=width={FLAGS.width}",
        f"--train=max_minutes={FLAGS.train_minutes}",
    )


def _evaluations(run_dir, test_dir, eval_dir):
    """Step 3: the dfpnet-eval steps of the trained model, the untrained model and the trivial
    predictions on the test drives, one JSON per task and source in `eval_dir`."""
    # One evaluation per source for all three tasks: a model is built and traced once, not once per
    # task.
    return [
        (
            "dfpnet_tf.evaluation.cli",
            [
                f"--task={','.join(HEADLINE)}",
                *source,
                "--dataset=synthetic",
                f"--data_dir={test_dir}",
                "--sequence=all",
                f"--json_out={os.path.join(eval_dir, prefix + '{task}.json')}",
                "--train_data=synthetic",
            ],
        )
        for prefix, source in (
            ("", [f"--model={run_dir}"]),
            ("untrained_", [f"--model={run_dir}", "--untrained", "--name=untrained"]),
            ("baseline_", ["--trivial", "--name=trivial baselines"]),
        )
    ]


def _infer(out, savedmodel, drive):
    """Step 4, after dfpnet-export (run beside the evaluations): dfpnet-infer of the SavedModel on
    the test drive's frames; returns the inference folder."""
    inference_dir = os.path.join(out, "inference")
    _tool(
        "dfpnet_tf.export.infer",
        f"--model={savedmodel}",
        f"--input={os.path.join(drive, 'image_02', 'data')}",
        f"--out={inference_dir}",
    )
    return inference_dir


def _report(out, eval_dir, run_dir):
    """Step 5: writes out/results.json and prints the summary table and where everything is."""
    results = _results(eval_dir)
    results["training"] = _training_extent(run_dir)
    with open(os.path.join(out, "results.json"), "w", encoding="utf-8") as f:
        json.dump(results, f, indent=2, sort_keys=True)
    print(
        f"\nDemo results on the {FLAGS.test_sequences} held-out synthetic drive(s) (exact ground truth):"
    )
    print(_summary(results))
    print(
        f"\nEverything is under {out}/: results.json, overview.png, run/ (checkpoints, metrics.jsonl, "
        "tensorboard/), eval/ (every table as JSON), savedmodel/, inference/ (depth, flow, occlusion pictures "
        "and the trajectory)."
    )


def run():
    define_flags()
    app.run(main)


if __name__ == "__main__":
    run()
