"""Static checks of the source tree: names used but never defined or imported, imports never used, and
variables assigned but never read. Each would otherwise surface only when its line runs, which for a
fixture of a slow test can be an hour into `make test`."""
import os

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
    assert any("'os' imported but unused" in message for message in collect.messages), collect.messages
