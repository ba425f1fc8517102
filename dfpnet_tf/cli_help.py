"""The start of every console script: `--help` prints the tool's own usage text and flags, and exits 0.

absl's `--help` prints the docstring and the key flags of `__main__`, then exits with status 1. Under a
console script `__main__` is pip's wrapper, which has neither, so the help said only `USAGE: ... [flags]`.
`run_tool` lends the tool module's docstring and flags to `__main__`, answers `--help` itself with status 0
(asking for help is not a failure), and otherwise hands over to `absl.app.run`. Run as `python -m module`,
the module is `__main__` already and the lending changes nothing.
"""
import sys
from typing import Callable, List

from absl import app, flags

# absl's spellings of the short help (`--help`, its alias `--helpshort`, and `-?`), with one or two dashes.
_HELP_ARGUMENTS = ("--help", "-help", "--helpshort", "-helpshort", "-?")


def _asks_for_help(argv: List[str]) -> bool:
    """Whether a help flag stands among the flags of `argv` (before a `--` that ends them)."""
    arguments = argv[1:]
    if "--" in arguments:
        arguments = arguments[: arguments.index("--")]
    return any(argument in _HELP_ARGUMENTS for argument in arguments)


def run_tool(main: Callable[[List[str]], None], module_name: str) -> None:
    """Runs `main` through `absl.app.run`, with `module_name`'s docstring and flags as the tool's help.

    Args:
        main: the tool's `main(argv)`.
        module_name: `__name__` of the module that defines the tool's flags and whose docstring (first line:
            what the tool does; then its usage) is the help text.
    """
    sys.modules["__main__"].__doc__ = sys.modules[module_name].__doc__
    # absl's short help lists the key flags of the module named sys.argv[0], the __main__ of the process.
    for flag in flags.FLAGS.get_key_flags_for_module(module_name):
        flags.FLAGS.register_key_flag_for_module(sys.argv[0], flag)
    if _asks_for_help(sys.argv):
        app.usage(shorthelp=True, writeto_stdout=True)
        print("\nTry --helpfull to get a list of all flags.")
        sys.exit(0)
    app.run(main)
