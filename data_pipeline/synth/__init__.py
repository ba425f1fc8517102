"""Synthetic street-scene sequences with exact depth, flow, occlusion and pose, in KITTI layouts
(issue 6).

`generate` writes a dataset to disk (docs/INTERFACES.md "Synthetic dataset on disk");
`SyntheticSequence` renders the same frames in memory. `scene` builds the geometry, `render`
ray-casts it, `dataset` writes it, `cli` is `dfpnet-synth`.
"""

from data_pipeline.synth.dataset import (
    DATE,
    SyntheticSequence,
    check_arguments,
    drive_name,
    generate,
)

__all__ = ["DATE", "SyntheticSequence", "check_arguments", "drive_name", "generate"]
