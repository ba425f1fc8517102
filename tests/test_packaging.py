"""setup.py: exactly one TensorFlow build is required, chosen by DFPNET_TF_BUILD (the Makefile's
TF_BUILD)."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _egg_info(tmp_path, build):
    """Runs `setup.py egg_info` into tmp_path; returns (exit code, requires.txt lines or the error
    text)."""
    env = dict(os.environ)
    env.pop("DFPNET_TF_BUILD", None)
    if build is not None:
        env["DFPNET_TF_BUILD"] = build
    proc = subprocess.run(
        [sys.executable, "setup.py", "-q", "egg_info", f"--egg-base={tmp_path}"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    if proc.returncode:
        return proc.returncode, proc.stderr
    with open(tmp_path / "dfpnet_tf.egg-info" / "requires.txt", encoding="utf-8") as f:
        return 0, [line.strip() for line in f if line.strip() and not line.startswith("[")]


@pytest.mark.parametrize(
    "build,wanted,unwanted",
    [
        (None, "tensorflow-cpu", "tensorflow[and-cuda]"),
        ("cpu", "tensorflow-cpu", "tensorflow[and-cuda]"),
        ("gpu", "tensorflow[and-cuda]", "tensorflow-cpu"),
    ],
)
def test_one_tensorflow_build_is_required(tmp_path, build, wanted, unwanted):
    code, requires = _egg_info(tmp_path, build)
    assert code == 0, requires
    tensorflow = [
        r for r in requires if r.startswith("tensorflow") and not r.startswith("tensorflow-addons")
    ]
    assert len(tensorflow) == 1 and tensorflow[0].startswith(wanted), requires
    assert "<2.16" in tensorflow[0] and ">=2.15" in tensorflow[0]
    assert not any(r.startswith(unwanted) for r in requires)


def test_an_unknown_build_is_refused_naming_the_choices(tmp_path):
    code, message = _egg_info(tmp_path, "tpu")
    assert code != 0
    assert "DFPNET_TF_BUILD='tpu'" in message and "cpu, gpu" in message
