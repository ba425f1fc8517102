"""Input pipeline of dfpnet-tf: dataset readers, augmentation, the dataset registry and tf.data
assembly.

Public entry points (docs/INTERFACES.md):
  DataConfig                 the pipeline's configuration dataclass;
  build_dataset(config, batch_size, seed=0) -> (dataset, pairs_per_epoch);
  plan_stages(config)        scans the configured datasets (used by `dfpnet-data inspect` and the trainer);
  known_datasets()           the registry's names.
The synthetic renderer lives in `data_pipeline.synth` and is not imported here.
"""

import importlib

# Loaded on first use, so that `data_pipeline.synth` (numpy and OpenCV only) starts without
# TensorFlow.
_EXPORTS = {
    "DataConfig": "data_pipeline.config",
    "StagePlan": "data_pipeline.pipeline",
    "build_dataset": "data_pipeline.pipeline",
    "pairs_per_epoch_of": "data_pipeline.pipeline",
    "plan_stages": "data_pipeline.pipeline",
    "get_dataset": "data_pipeline.registry",
    "known_datasets": "data_pipeline.registry",
    "register_dataset": "data_pipeline.registry",
    "scan_dataset": "data_pipeline.registry",
}


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'data_pipeline' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


__all__ = [
    "DataConfig",
    "StagePlan",
    "build_dataset",
    "get_dataset",
    "known_datasets",
    "pairs_per_epoch_of",
    "plan_stages",
    "register_dataset",
    "scan_dataset",
]
