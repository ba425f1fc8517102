"""The tests' subprocesses: the environment they run in and the commands they run.

Each test that starts a tool or a fresh TensorFlow does it through these, so that every such process
sees the checkout under test first (PYTHONPATH) and no TF_CONFIG left over from the shell.
"""

import json
import os
import subprocess
import sys

TESTS = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOT = os.path.dirname(TESTS)


def env(**extra):
    """os.environ with TensorFlow's C++ logging quiet, PYTHONPATH the checkout, no TF_CONFIG; then
    `extra`."""
    environment = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2", PYTHONPATH=ROOT)
    environment.pop("TF_CONFIG", None)
    environment.update(extra)
    return environment


def support_env(**extra):
    """`env(**extra)` with `tests/` on PYTHONPATH too, so that `python -m support.training`
    imports."""
    return env(PYTHONPATH=os.pathsep.join([TESTS, ROOT]), **extra)


def training_command(mode, *args):
    """The command of support/training.py's entry point (run it with `env=support_env()`)."""
    return [sys.executable, "-m", "support.training", mode, *(str(a) for a in args)]


def deterministic_run(run_dir):
    """`support.training run RUN_DIR` to its end: the JSON summary it prints last."""
    proc = subprocess.run(
        training_command("run", run_dir),
        env=support_env(),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _quiet_env():
    return dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2")


def export_cli(*args):
    """`dfpnet-export ARGS` (python -m dfpnet_tf.export.cli); the CompletedProcess, whatever its
    exit code."""
    return subprocess.run(
        [sys.executable, "-m", "dfpnet_tf.export.cli", *args],
        capture_output=True,
        text=True,
        env=_quiet_env(),
        timeout=600,
        check=False,
    )


def eval_cli(*args, expect_ok=True, timeout=120):
    """`dfpnet-eval ARGS` (python -m dfpnet_tf.evaluation.cli), asserting it succeeds (or fails,
    with expect_ok=False); the CompletedProcess."""
    result = subprocess.run(
        [sys.executable, "-m", "dfpnet_tf.evaluation.cli", *args],
        capture_output=True,
        text=True,
        env=_quiet_env(),
        timeout=timeout,
    )
    assert (result.returncode == 0) == expect_ok, result.stdout + result.stderr
    return result
