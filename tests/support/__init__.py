"""Helpers shared by the test modules: not tests themselves (pytest collects only
`tests/test_*.py`).

The test modules import them as `from support import training`; pytest's default import mode puts
`tests/` on `sys.path` for them (`tests/` has a conftest.py and no `__init__.py`). A subprocess that
needs them gets `tests/` on its PYTHONPATH instead (`processes.support_env()`).

- `training`: in-memory smooth frame pairs and their dataset, the tiny model configuration without
  dropout, a small Dense model, a fake run directory, and the entry point of the subprocess tests
  (`python -m support.training replicas|run|worker ...`).
- `fixtures`: writers of tiny datasets in the real on-disk layouts (KITTI raw, odometry, Cityscapes,
  Sintel, the velodyne scans of the Eigen split) and of broken files.
- `processes`: the environment of the tests' subprocesses and the commands they run
  (`dfpnet-export`, `dfpnet-eval`, `support.training`).
- `benchmarks`: loads the scripts of `benchmarks/` by path (`benchmarks/` is not a package).

This package imports nothing itself, so that `python -m support.training` does not import its module
twice.
"""
