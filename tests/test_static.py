"""Checks of the source tree that need no model: pyflakes (names used but never defined or imported,
imports never used, variables assigned but never read), and the collection of the whole suite in one
process (absl flags registered twice). Each would otherwise surface only when its line runs, which
for a fixture of a slow test can be an hour into `make test`."""

import os
import subprocess
import sys

import pytest
from pyflakes import api, reporter

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOURCE_DIRS = ("dfpnet_tf", "data_pipeline", "experiments", "benchmarks", "tests")


class _Collect(reporter.Reporter):
    """Keeps pyflakes' messages as strings instead of printing them."""

    def __init__(self):
        super().__init__(None, None)
        self.messages = []

    def unexpectedError(self, filename, message):  # pylint: disable=invalid-name
        self.messages.append(f"{filename}: {message}")

    def syntaxError(self, filename, msg, lineno, offset, text):  # pylint: disable=invalid-name
        self.messages.append(f"{filename}:{lineno}: {msg}")

    def flake(self, message):
        self.messages.append(str(message))


@pytest.mark.parametrize("directory", SOURCE_DIRS)
def test_pyflakes_finds_nothing(directory):
    collect = _Collect()
    api.checkRecursive([os.path.join(ROOT, directory)], collect)
    assert not collect.messages, "\n".join(collect.messages)


def test_the_check_can_fail(tmp_path):
    """An undefined name in a module is reported (the check is not vacuous)."""
    (tmp_path / "bad.py").write_text("import os\n\n\ndef f():\n    return sys.argv\n")
    collect = _Collect()
    api.checkRecursive([str(tmp_path)], collect)
    assert any("undefined name 'sys'" in message for message in collect.messages), collect.messages
    assert any(
        "'os' imported but unused" in message for message in collect.messages
    ), collect.messages


def test_every_test_module_collects_in_one_process():
    """absl flags are process-global, and pytest imports every test module, and so the tools they
    import, into one process: two tools that define the same flag at import cannot both be imported
    there. The tools that tests import register their flags in `define_flags()`, when run as
    scripts."""
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "--collect-only",
            "-q",
            "-p",
            "no:cacheprovider",
            os.path.join(ROOT, "tests"),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0 and "error" not in done.stdout.splitlines()[-1], done.stdout[-3000:]
