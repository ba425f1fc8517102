"""DFPNet model (paper section 3.1): config, pyramid encoder, depth / flow / pose heads,
assembly."""

from dfpnet_tf.model.config import NUM_LEVELS, SIZE_MULTIPLE, DFPNetConfig
from dfpnet_tf.model.dfpnet import (
    HEADS,
    PART_NAMES,
    build_dfpnet,
    call_both_orders,
    model_heads,
    select_heads,
)

__all__ = [
    "DFPNetConfig",
    "HEADS",
    "NUM_LEVELS",
    "PART_NAMES",
    "SIZE_MULTIPLE",
    "build_dfpnet",
    "call_both_orders",
    "model_heads",
    "select_heads",
]
