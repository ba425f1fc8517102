"""The learning test: DFPNet trained without labels on synthetic drives beats its untrained self and
the trivial baselines on depth, flow and pose, scored against the drives' exact ground truth.

It runs the demo driver (render, train, evaluate, export, infer) on `experiments/learning_test.cfg`:
the demo's experiment with 4 of its 8 epochs (600 steps), with op determinism and no wall-clock cap
(a fixed number of steps whatever the machine's load). The thresholds come from measured runs of the
demo's experiment at 600 steps (MEASURED_FRACTION) and keep half of each measured improvement as the
required margin.
"""

import dataclasses
import json
import os
import subprocess
import sys

import pytest
from support.training import experiment_train_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Measured at 600 steps, scored on the demo's four held-out test drives pooled (docs/RESULTS.md,
# "Learning test"): four times as the ablation's row `rigid_consistency_hundredth`, which is the demo's
# experiment on the same training drives (training seeds 0-3, scored by `dfpnet-eval --sequence=all` on
# the demo's test set), and twice with this test's command, `python -m dfpnet_tf.demo --out=OUT
# --flagfile_path=experiments/learning_test.cfg --train_minutes=0`. Held-out scores (ablation seeds
# 0-3; test command runs 1, 2):
# - AbsRel 0.1871, 0.2235, 0.2094, 0.2153; 0.2069, 0.2226 (constant depth 0.4554, untrained 0.4837);
# - EPE 3.3376, 3.2466, 3.5536, 3.5850; 3.2813, 3.6369 (zero flow 5.9070, untrained 9.8233);
# - ATE 0.0357, 0.0405, 0.0323, 0.0429; 0.0308, 0.0381 (zero motion 0.5280, untrained 0.5162).
# The untrained scores and the data agree bit for bit between runs; the trained ones do not, despite op
# determinism (docs/RESULTS.md), so the thresholds are set from the worst of the runs of each metric:
# its trained score as a fraction of the better of the untrained model and the trivial baseline.
# Since the demo averages the rigid consistency term over the image, four runs of this test's command
# scored AbsRel 0.2337, 0.2214, 0.1969, 0.2084, EPE 3.0919, 3.5975, 3.1467, 3.4286 and ATE 0.0410,
# 0.0373, 0.0326, 0.0337 (fractions at worst 0.513, 0.609, 0.079): inside the thresholds below, which
# stay, since the rule on those four runs alone would loosen AbsRel's (0.757) and move the others by
# less than 0.003. With the moving average of the weights (`weight_average=0.99`), one run of `make test`
# scored AbsRel 0.2254, EPE 2.9911, ATE 0.0350, inside them too.
MEASURED_FRACTION = {
    "abs_rel": 0.2235 / 0.4554,
    "epe": 3.6369 / 5.9070,
    "ate_mean": 0.0429 / 0.5162,
}
# The margin: at least half of each measured improvement must remain (a fraction halfway between the
# measured one and 1, the score of no learning): AbsRel <= 0.745, EPE <= 0.808, ATE <= 0.542 of the
# better of the two.
REQUIRED_FRACTION = {
    metric: 0.5 * (1.0 + fraction) for metric, fraction in MEASURED_FRACTION.items()
}


@pytest.mark.slow  # imports TensorFlow (through the training config)
def test_the_learning_test_trains_the_demos_experiment_for_600_steps():
    # The thresholds below were measured with the demo's experiment at 600 steps: the test's file may
    # only shorten the demo's schedule to that, fix op determinism and drop the TensorBoard images.
    test = experiment_train_config("experiments/learning_test.cfg")
    demo = experiment_train_config("experiments/demo.cfg")
    assert test.epochs * test.steps_per_epoch == 600 and test.max_steps == 0
    assert (
        dataclasses.replace(
            test, epochs=demo.epochs, deterministic=demo.deterministic, image_every=demo.image_every
        )
        == demo
    )


@pytest.mark.long(minutes=30)
@pytest.mark.slow
def test_trained_model_beats_untrained_and_trivial_baselines(tmp_path):
    out = tmp_path / "learn"
    command = [
        sys.executable,
        "-m",
        "dfpnet_tf.demo",
        f"--out={out}",
        "--flagfile_path=experiments/learning_test.cfg",
        "--train_minutes=0",
    ]
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2")
    # A guard against a hang, not a speed requirement: the run is a fixed 600 steps. Two runs side by
    # side on the two cores took 29-30 minutes each; at the slowest this machine kind has been
    # measured (400 steps in 48.5 minutes beside another run), 600 steps would take about 73.
    result = subprocess.run(
        command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=4800
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    with open(out / "results.json", encoding="utf-8") as f:
        results = json.load(f)
    baseline_of = {"abs_rel": "constant_depth", "epe": "zero_flow", "ate_mean": "zero_motion"}
    report = {}
    for metric, baseline in baseline_of.items():
        best_other = min(results["untrained"][metric], results["baselines"][baseline][metric])
        report[metric] = results["model"][metric] / best_other
    failed = {m: round(f, 3) for m, f in report.items() if not f <= REQUIRED_FRACTION[m]}
    assert not failed, (
        f"trained / best(untrained, baseline) = {report}; required at most {REQUIRED_FRACTION}; "
        f"results: {json.dumps(results, indent=1)[:3000]}"
    )
