"""Suite-wide pytest set-up: the order in which tests start.

The suite runs on two workers (`pytest -n 2 --dist worksteal`, Makefile). A test marked `long` runs for
many minutes; started last, it would run alone on one worker while the other sits idle, and the suite
would take its whole length on top of everything else. So `long` tests start first, the longest first
(`@pytest.mark.long(minutes=M)`: M is its time in a full-suite run of `--durations`, on a loaded
machine, a ranking rather than a promise), then the other `slow` ones, then the quick ones, which fill
the gaps at the end (a stable sort: within each group the collection order stays).

Test modules import their shared helpers (`import test_training_support as support`) without touching
`sys.path`: pytest's default import mode puts this directory on it, since `tests/` is not a package.

The `rng` fixture gives each test its own numpy generator, seeded from the test's id, so that a test draws
the same values whichever tests ran before it and on whichever worker.
"""

import zlib

import numpy as np
import pytest


@pytest.fixture
def rng(request):
    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode("utf-8")))


def _start_rank(item):
    long = item.get_closest_marker("long")
    if long:
        return (0, -float(long.kwargs.get("minutes", 0)))
    if item.get_closest_marker("slow"):
        return (1, 0.0)
    return (2, 0.0)


def pytest_collection_modifyitems(config, items):
    items.sort(key=_start_rank)
