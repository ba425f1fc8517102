"""The scripts of `benchmarks/`, loaded by path: `benchmarks/` is not a package, and its scripts
import each other as siblings (`import common`), as they do when run as scripts.

`load("run_all")` executes benchmarks/run_all.py once, as the module `run_all` in sys.modules (after
benchmarks/common.py as `common`, which every script imports), so that the sibling imports inside
the scripts find them without `benchmarks/` on sys.path. A subprocess that imports them gets
`benchmarks/` on its PYTHONPATH instead (`pythonpath()`).
"""

import importlib.util
import os
import sys

BENCH_DIR = os.path.join(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "benchmarks"
)


def load(name):
    """The module of benchmarks/<name>.py, executed on the first call and the same module
    afterwards."""
    path = os.path.join(BENCH_DIR, f"{name}.py")
    loaded = sys.modules.get(name)
    if loaded is not None:
        if os.path.abspath(getattr(loaded, "__file__", None) or "") != path:
            raise ImportError(
                f"a module {name!r} from {getattr(loaded, '__file__', None)} is already imported; "
                f"expected {path}"
            )
        return loaded
    if name != "common":
        load("common")
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None:
        raise ImportError(f"no benchmark script {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def pythonpath():
    """PYTHONPATH for a subprocess that imports the benchmark scripts: benchmarks/, then the
    caller's."""
    return os.pathsep.join([BENCH_DIR] + [p for p in [os.environ.get("PYTHONPATH")] if p])
