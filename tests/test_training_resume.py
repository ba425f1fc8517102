"""kill -9 in the middle of a run, then resume: no step lost beyond the last checkpoint,
bitwise-equal weights.

Three subprocesses of tests/support/training.py `run` (determinism on, seeds fixed, dropout off,
16 steps, a checkpoint every 4): one uninterrupted; one killed with SIGKILL as soon as its first
checkpoint is on disk; the same run directory resumed to the end.
"""

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from support import processes

TOTAL_STEPS = 16


def _latest_step(run_dir):
    index = run_dir / "checkpoints" / "checkpoint"
    if not index.exists():
        return None
    for line in index.read_text().splitlines():
        if line.startswith("model_checkpoint_path:"):
            return int(line.split('"')[1].rsplit("-", 1)[1])
    return None


@pytest.mark.long(minutes=6.3)
@pytest.mark.slow
def test_kill_9_then_resume_is_bitwise_equal(tmp_path):
    reference_dir, killed_dir = tmp_path / "reference", tmp_path / "killed"
    reference = processes.deterministic_run(reference_dir)
    assert reference == {"resumed_from": 0, "step": TOTAL_STEPS}

    proc = subprocess.Popen(
        processes.training_command("run", killed_dir),
        env=processes.support_env(),
        cwd=processes.ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 900
    try:
        while (
            _latest_step(killed_dir) is None and proc.poll() is None and time.monotonic() < deadline
        ):
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    checkpoint_step = _latest_step(killed_dir)
    assert checkpoint_step is not None and checkpoint_step < TOTAL_STEPS
    assert not (killed_dir / "final_weights.npz").exists()

    resumed = processes.deterministic_run(killed_dir)
    # Resumed exactly at the last checkpoint: nothing lost before it.
    assert resumed == {"resumed_from": checkpoint_step, "step": TOTAL_STEPS}
    steps = [
        json.loads(line)["step"] for line in (killed_dir / "metrics.jsonl").read_text().splitlines()
    ]
    assert steps == list(
        range(1, TOTAL_STEPS + 1)
    ), "every step is logged exactly once across kill and resume"

    expected = np.load(reference_dir / "final_weights.npz")
    got = np.load(killed_dir / "final_weights.npz")
    assert sorted(expected.files) == sorted(got.files)
    for key in expected.files:
        np.testing.assert_array_equal(got[key], expected[key], err_msg=key)
    # The metrics of both runs agree too (same batches in the same order after the resume).
    reference_losses = [
        json.loads(l)["loss"] for l in (reference_dir / "metrics.jsonl").read_text().splitlines()
    ]
    killed_losses = [
        json.loads(l)["loss"] for l in (killed_dir / "metrics.jsonl").read_text().splitlines()
    ]
    assert killed_losses == reference_losses
