"""Suite-wide pytest set-up: the order in which tests start, and the fixtures several test modules
share.

The suite runs on two workers (`pytest -n 2 --dist worksteal`, Makefile). A test marked `long` runs
for many minutes; started last, it would run alone on one worker while the other sits idle, and the
suite would take its whole length on top of everything else. So `long` tests start first, the
longest first (`@pytest.mark.long(minutes=M)`: M is its time in a full-suite run of `--durations`,
on a loaded machine, a ranking rather than a promise), then the other `slow` ones, then the quick
ones, which fill the gaps at the end (a stable sort: within each group the collection order stays).

The helpers the test modules share are the package `tests/support/` (its `__init__.py` lists them),
imported as `from support import training` without touching `sys.path`: pytest's default import mode
puts this directory on it, since `tests/` is not a package. Their asserts are rewritten as the
tests' are.

Fixtures:
- `rng` gives each test its own numpy generator, seeded from the test's id, so that a test draws the
  same values whichever tests ran before it and on whichever worker.
- `tiny_model`: the tiny DFPNet (`DFPNetConfig.tiny()`, dropout on), built once per module after
  `tf.keras.utils.set_random_seed(tiny_model_seed)`; a module that needs other weights overrides the
  module-scoped `tiny_model_seed` (0 here).
- `smooth_pairs`: two smooth frame pairs (`training.smooth_pairs(2, seed=1)`), a fresh array per
  test.
- `velodyne_drive`: the velodyne drive of the Eigen split (`fixtures.write_velodyne_drive` of
  `fixtures.VELODYNE_POINTS`) written into the test's tmp_path; its root.
The fixtures import what they need when they run: this module imports neither TensorFlow, which
would slow down every quick run, nor support.training, which sets TF_CPP_MIN_LOG_LEVEL.
"""

import zlib

import numpy as np
import pytest

# Before any test module imports them.
pytest.register_assert_rewrite("support")


@pytest.fixture
def rng(request):
    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode("utf-8")))


@pytest.fixture(scope="module")
def tiny_model_seed():
    return 0


@pytest.fixture(scope="module")
def tiny_model(tiny_model_seed):
    import tensorflow as tf  # pylint: disable=import-outside-toplevel

    from dfpnet_tf.model import (  # pylint: disable=import-outside-toplevel
        DFPNetConfig,
        build_dfpnet,
    )

    tf.keras.utils.set_random_seed(tiny_model_seed)
    return build_dfpnet(DFPNetConfig.tiny())


@pytest.fixture
def smooth_pairs():
    from support import training  # pylint: disable=import-outside-toplevel

    return training.smooth_pairs(2, seed=1)


@pytest.fixture
def velodyne_drive(tmp_path):
    from support import fixtures  # pylint: disable=import-outside-toplevel

    root = str(tmp_path)
    fixtures.write_velodyne_drive(root, fixtures.VELODYNE_POINTS)
    return root


def _start_rank(item):
    long = item.get_closest_marker("long")
    if long:
        return (0, -float(long.kwargs.get("minutes", 0)))
    if item.get_closest_marker("slow"):
        return (1, 0.0)
    return (2, 0.0)


def pytest_collection_modifyitems(config, items):
    items.sort(key=_start_rank)
