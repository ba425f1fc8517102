"""Distributed training: 2 logical-CPU replicas vs 1, and MultiWorkerMirroredStrategy on loopback.

Each case runs in fresh subprocesses (`python -m support.training`, tests/support/training.py):
logical devices and collectives can only be configured before TensorFlow initialises.
"""

import json
import os
import socket
import subprocess

import numpy as np
import pytest
from support import processes


def _free_ports(count):
    sockets = []
    for _ in range(count):
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.bind(("127.0.0.1", 0))
        sockets.append(s)
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


@pytest.mark.long(minutes=6.2)
@pytest.mark.slow
def test_two_replicas_and_micro_batches_make_the_same_update_as_one(tmp_path):
    out = tmp_path / "out.json"
    proc = subprocess.run(
        processes.training_command("replicas", out),
        env=processes.support_env(),
        cwd=processes.ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    result = json.loads(out.read_text())
    assert result["replicas"] == [2, 1]
    assert result["num_weights"] > 10
    # The first step: the same weights and batch, so the same loss up to the order of the
    # cross-replica sum.
    np.testing.assert_allclose(result["loss"][0][0], result["loss"][1][0], rtol=1e-5)
    # The second: the two replicas' loss against the single replica's at the very same weights.
    np.testing.assert_allclose(result["loss"][0][1], result["one_at_two_weights"], rtol=1e-5)
    assert (
        min(result["max_update"]) > 1e-3
    ), "the steps must move the weights for the comparison to mean anything"
    # The update of one step from the same weights: equal up to the order in which the examples'
    # gradients are summed. Bounded relative to the largest update, because how far two summation
    # orders drift apart depends on the CPU's kernels: 1.7e-5 on updates of 4.1e-2 (4e-4) on an AMD
    # EPYC without AVX-512, with the loss equal to the last digit and the very same 1.7e-5 for two
    # micro-batches on one replica, which has no cross-replica sum; under 1e-5 on updates of 6e-2 on
    # the machines before. A slicing, scaling or all-reduce error moves the update by a sizeable
    # fraction.
    largest = max(result["max_update"])
    assert result["max_update_diff"][0] <= 2e-3 * largest, result
    # After two steps: the second starts from weights that differ by that much, and the objective's
    # hard masks (inside the image, forward-backward occlusion threshold) make its gradient
    # discontinuous, so only a loose bound holds: measured 3.6e-3 on updates of 4.2e-2 (0.085) on
    # that AMD CPU, 5e-5 on updates of 6e-2 before.
    assert result["max_update_diff"][1] <= 0.25 * largest, result
    # Gradient accumulation over 2 micro-batches: the same first update.
    np.testing.assert_allclose(result["micro_loss"][0], result["loss"][1][0], rtol=1e-5)
    assert result["micro_update_diff"] <= 2e-3 * largest, result


@pytest.mark.slow
def test_multi_worker_mirrored_two_local_workers_end_equal(tmp_path):
    ports = _free_ports(2)
    cluster = {"worker": [f"127.0.0.1:{p}" for p in ports]}
    run_dir = tmp_path / "run"
    procs = []
    for index in range(2):
        tf_config = json.dumps({"cluster": cluster, "task": {"type": "worker", "index": index}})
        out = tmp_path / f"weights_{index}.npz"
        procs.append(
            subprocess.Popen(
                processes.training_command("worker", run_dir, out),
                env=processes.support_env(TF_CONFIG=tf_config),
                cwd=processes.ROOT,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        )
    outputs = []
    try:
        for proc in procs:
            stdout, stderr = proc.communicate(timeout=900)
            outputs.append((proc.returncode, stdout, stderr))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    for code, stdout, stderr in outputs:
        assert code == 0, stderr[-4000:]
    summaries = [json.loads(stdout.strip().splitlines()[-1]) for _, stdout, _ in outputs]
    assert [s["step"] for s in summaries] == [3, 3]
    assert summaries[0]["loss"] == summaries[1]["loss"]
    first, second = (np.load(tmp_path / f"weights_{i}.npz") for i in range(2))
    assert sorted(first.files) == sorted(second.files) and len(first.files) > 10
    for key in first.files:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)
    # The chief (worker 0) wrote the run directory; worker 1's scratch checkpoints were cleaned up.
    assert (run_dir / "checkpoints" / "checkpoint").exists()
    assert (run_dir / "metrics.jsonl").exists()
    assert not any(name.startswith(".scratch") for name in os.listdir(run_dir))
