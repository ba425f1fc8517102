"""setup.py: exactly one TensorFlow build is required, chosen by DFPNET_TF_BUILD (the Makefile's
TF_BUILD); the Makefile keeps the build .venv holds unless TF_BUILD is given."""

import os
import shutil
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


@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
@pytest.mark.parametrize(
    "gpu_stamp,args,build",
    [
        (False, [], "cpu"),
        (True, [], "gpu"),  # a plain `make` after `make TF_BUILD=gpu` keeps the CUDA build
        (True, ["TF_BUILD=cpu"], "cpu"),  # switching back is explicit
        (False, ["TF_BUILD=gpu"], "gpu"),
    ],
)
def test_the_makefile_keeps_the_installed_tensorflow_build(tmp_path, gpu_stamp, args, build):
    # A copy of the Makefile in an empty folder, with the stamp file alone standing for the venv;
    # `make -pn` prints the variables without running a recipe.
    shutil.copy(os.path.join(ROOT, "Makefile"), tmp_path / "Makefile")
    if gpu_stamp:
        (tmp_path / ".venv").mkdir()
        (tmp_path / ".venv" / ".installed-gpu").touch()
    env = dict(os.environ)
    env.pop("TF_BUILD", None)
    proc = subprocess.run(
        ["make", "-pn", *args, "clean"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    variables = dict(line.split(" := ", 1) for line in proc.stdout.splitlines() if " := " in line)
    other = "tensorflow-cpu" if build == "gpu" else "tensorflow"
    assert (variables["STAMP"], variables["OTHER_TF"]) == (f".venv/.installed-{build}", other)
    assert not (tmp_path / ".venv" / ".installed-cpu").exists()
