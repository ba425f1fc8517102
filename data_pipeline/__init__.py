"""Input pipeline of dfpnet-tf: dataset readers, augmentation, the dataset registry and tf.data assembly.

Public entry points (docs/INTERFACES.md):
  DataConfig                 the pipeline's configuration dataclass;
  build_dataset(config, batch_size, seed=0) -> (dataset, pairs_per_epoch);
  plan_stages(config)        scans the configured datasets (used by `dfpnet-data inspect` and the trainer);
  known_datasets()           the registry's names.
The synthetic renderer lives in `data_pipeline.synth` and is not imported here.
"""
from data_pipeline.config import DataConfig
from data_pipeline.pipeline import StagePlan, build_dataset, pairs_per_epoch_of, plan_stages
from data_pipeline.registry import get_dataset, known_datasets, register_dataset, scan_dataset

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
