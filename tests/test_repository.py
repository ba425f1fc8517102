"""The repository's own rules that no linter checks: functions that fit on a screen (README,
"Reading the code"), and no file that points to a document outside the repository."""

import ast
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("dfpnet_tf", "data_pipeline")
MAX_FUNCTION_LINES = 80
# The training loop's entry point only wires the run together: build, step until done, finish.
MAX_TRAIN_LINES = 60


def _functions(path):
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.lineno, node.end_lineno - node.lineno + 1


def _package_files():
    files = sorted(path for package in PACKAGES for path in (ROOT / package).rglob("*.py"))
    assert files, f"no Python files under {PACKAGES} in {ROOT}"
    return files


def test_no_package_function_runs_past_80_lines():
    too_long = [
        f"{path.relative_to(ROOT)}:{line} {name} ({length} lines)"
        for path in _package_files()
        for name, line, length in _functions(path)
        if length > MAX_FUNCTION_LINES
    ]
    assert not too_long, f"functions over {MAX_FUNCTION_LINES} lines: {too_long}"


def test_the_training_loops_train_stays_under_60_lines():
    lengths = [
        length
        for name, _, length in _functions(ROOT / "dfpnet_tf" / "training" / "loop.py")
        if name == "train"
    ]
    assert lengths, "dfpnet_tf/training/loop.py defines no function named train"
    assert (
        lengths[0] < MAX_TRAIN_LINES
    ), f"train is {lengths[0]} lines, expected < {MAX_TRAIN_LINES}"


def _tracked_files():
    try:
        listed = subprocess.run(
            ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.split()
    except (OSError, subprocess.CalledProcessError) as error:
        pytest.skip(f"not a git checkout ({error}); the tracked files are unknown")
    return [ROOT / name for name in listed if (ROOT / name).is_file()]


def test_no_tracked_file_points_outside_the_repository():
    # The two names are built so that this file does not contain them itself.
    outside = ("REFERENCE" + ".md", ".." + "/shared")
    hits = []
    for path in _tracked_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue  # images and other binaries
        hits += [f"{path.relative_to(ROOT)}: {name}" for name in outside if name in text]
    assert not hits, f"files that name a document outside the repository: {hits}"
