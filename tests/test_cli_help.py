"""`--help` of every console script in setup.py: exit status 0, the tool's description and its own
flags."""

import ast
import os
import re
import subprocess
import sys

import pytest

from dfpnet_tf import cli_help

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"}


def _console_scripts():
    """(script name, module) for every console_scripts entry of setup.py."""
    with open(os.path.join(ROOT, "setup.py"), encoding="utf-8") as handle:
        text = handle.read()
    return re.findall(r'"([\w-]+)=([\w.]+):run"', text)


def _defined_flags(module):
    """Names of the flags a module defines itself (`flags.DEFINE_*("name", ...)`), read from its
    source."""
    path = os.path.join(ROOT, *module.split(".")) + ".py"
    with open(path, encoding="utf-8") as handle:
        tree = ast.parse(handle.read())
    names = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr.startswith("DEFINE_")
            and node.args
            and isinstance(node.args[0], ast.Constant)
        ):
            names.append(node.args[0].value)
    return names, ast.get_docstring(tree).splitlines()[0]


def test_setup_declares_the_seven_tools():
    assert [name for name, _ in _console_scripts()] == [
        "dfpnet-summary",
        "dfpnet-train",
        "dfpnet-eval",
        "dfpnet-export",
        "dfpnet-infer",
        "dfpnet-data",
        "dfpnet-synth",
    ]


@pytest.mark.slow
@pytest.mark.parametrize("script, module", _console_scripts())
def test_help_lists_the_tools_own_flags_and_exits_0(script, module):
    executable = os.path.join(os.path.dirname(sys.executable), script)
    assert os.path.isfile(executable), f"{executable} is not installed (pip install -e .)"
    done = subprocess.run(
        [executable, "--help"], capture_output=True, text=True, env=ENV, timeout=300, check=False
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    names, description = _defined_flags(module)
    assert len(names) >= 3, f"{module} defines only {names}"
    assert description in done.stdout
    missing = [
        name for name in names if not re.search(rf"--(\[no\])?{re.escape(name)}:", done.stdout)
    ]
    assert not missing, f"{script} --help does not list {missing}:\n{done.stdout}"


def test_help_is_recognised_only_among_the_flags():
    assert cli_help._asks_for_help(["tool", "--help"])
    assert cli_help._asks_for_help(["tool", "--out=x", "-?"])
    assert cli_help._asks_for_help(["tool", "inspect", "--helpshort"])
    assert not cli_help._asks_for_help(["tool", "--out=--help"])
    assert not cli_help._asks_for_help(["tool", "--", "--help"])
    assert not cli_help._asks_for_help(["tool", "--helpfull"])
