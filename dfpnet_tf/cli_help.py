"""The start of every console script: `--help` prints the tool's own usage text and flags, and
exits 0.

absl's `--help` prints the docstring and the key flags of `__main__`, then exits with status 1.
Under a console script `__main__` is pip's wrapper, which has neither, so the help said only
`USAGE: ... [flags]`. `run_tool` lends the tool module's docstring and flags to `__main__`, answers
`--help` itself with status 0 (asking for help is not a failure), and otherwise hands over to
`absl.app.run`. Run as `python -m module`, the module is `__main__` already and the lending changes
nothing.

`run_tool` also keeps the project's error convention: a user error (`ValueError` or `OSError`: a bad
value, bad data, a missing or unreadable file) ends the tool with one line, `TOOL: error: MESSAGE`,
on stderr and exit status 1, with no traceback unless the environment sets `DFPNET_TRACEBACK=1`. Any
other exception is a bug and keeps its traceback.
"""

import os
import sys
from typing import Callable, List, Tuple, Type

from absl import app, flags

# The exceptions that mean bad input rather than a bug.
USER_ERRORS: Tuple[Type[BaseException], ...] = (ValueError, OSError)
TRACEBACK_ENV = "DFPNET_TRACEBACK"
# The console-script name of each tool module (setup.py), for the error line under `python -m`.
TOOLS = {
    "dfpnet_tf.model.summary": "dfpnet-summary",
    "dfpnet_tf.training.cli": "dfpnet-train",
    "dfpnet_tf.evaluation.cli": "dfpnet-eval",
    "dfpnet_tf.export.cli": "dfpnet-export",
    "dfpnet_tf.export.infer": "dfpnet-infer",
    "data_pipeline.inspect_cli": "dfpnet-data",
    "data_pipeline.synth.cli": "dfpnet-synth",
}

# absl's spellings of the short help (`--help`, its alias `--helpshort`, and `-?`), with one or two
# dashes.
_HELP_ARGUMENTS = ("--help", "-help", "--helpshort", "-helpshort", "-?")


def _asks_for_help(argv: List[str]) -> bool:
    """Whether a help flag stands among the flags of `argv` (before a `--` that ends them)."""
    arguments = argv[1:]
    if "--" in arguments:
        arguments = arguments[: arguments.index("--")]
    return any(argument in _HELP_ARGUMENTS for argument in arguments)


def one_line_errors(main: Callable[[List[str]], None], tool: str) -> Callable[[List[str]], None]:
    """`main` with each user error (`USER_ERRORS`) turned into one line on stderr and exit status 1.

    Args:
        main: the tool's `main(argv)`.
        tool: the name the line starts with.

    Returns:
        the wrapped `main`; with `DFPNET_TRACEBACK=1` in the environment, user errors propagate
        unchanged.
    """

    def wrapped(argv):
        try:
            return main(argv)
        except USER_ERRORS as error:
            if os.environ.get(TRACEBACK_ENV, "0") not in ("", "0"):
                raise
            message = " ".join(str(error).split()) or type(error).__name__
            sys.stderr.write(f"{tool}: error: {message}\n")
            sys.exit(1)

    return wrapped


def run_tool(main: Callable[[List[str]], None], module_name: str) -> None:
    """Runs `main` through `absl.app.run`, with `module_name`'s docstring and flags as the tool's
    help, and user errors as one line (`one_line_errors`).

    Args:
        main: the tool's `main(argv)`.
        module_name: `__name__` of the module that defines the tool's flags and whose docstring
            (first line: what the tool does; then its usage) is the help text.
    """
    sys.modules["__main__"].__doc__ = sys.modules[module_name].__doc__
    # absl's short help lists the key flags of the module named sys.argv[0], the __main__ of the
    # process.
    for flag in flags.FLAGS.get_key_flags_for_module(module_name):
        flags.FLAGS.register_key_flag_for_module(sys.argv[0], flag)
    if _asks_for_help(sys.argv):
        app.usage(shorthelp=True, writeto_stdout=True)
        print("\nTry --helpfull to get a list of all flags.")
        sys.exit(0)
    tool = TOOLS.get(module_name, os.path.basename(sys.argv[0]))
    if module_name == "__main__":  # `python -m package.module`: name it by its file
        spec = getattr(sys.modules["__main__"], "__spec__", None)
        tool = TOOLS.get(getattr(spec, "name", ""), tool)
    app.run(one_line_errors(main, tool))
