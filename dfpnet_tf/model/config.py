"""`DFPNetConfig`: the architecture of DFPNet as data (paper section 3.1 and 4.3).

Every width of every level of the encoder and of the three decoder heads lives here, together with
the regularisation (GroupNorm groups, SpatialDropout2D rate), the LeakyReLU slope and the depth
range of the bounded-disparity output. The builders in this package read nothing else. The defaults
give 8,405,859 trainable parameters (the paper reports ~8.4 M): encoder 1.63 M, depth 1.64 M, flow
3.79 M, pose 1.36 M. `DFPNetConfig.tiny()` gives 112,835 parameters, for fast tests.

Widths are tuples indexed by pyramid level: element `i` belongs to level `i + 1`, whose resolution
is `H / 2^(i + 1)`; level 5 is the coarsest.
"""

import dataclasses
from typing import Tuple

from dfpnet_tf.configs import JsonConfig, check_finite_numbers

NUM_LEVELS = 5  # paper section 4.3: "We use 5 pyramid levels".
SIZE_MULTIPLE = 2**NUM_LEVELS  # H and W must halve cleanly five times.


@dataclasses.dataclass(frozen=True)
class DFPNetConfig(JsonConfig):
    """Widths and hyper-parameters of the DFPNet encoder and heads.

    Attributes:
      encoder_widths: channels of the encoder at levels 1..5 (each level: 3 convolutions, the first
        of stride 2).
      depth_widths: channels of the depth decoder at levels 1..5 (2 convolutions per level).
      depth_full_res_width: channels of the depth decoder's last refinement at the input resolution.
      flow_widths: channels of the flow estimator at levels 1..5 (`flow_convs_per_level`
        convolutions).
      flow_convs_per_level: convolutions of the flow estimator at every level.
      pose_widths: channels of the pose decoder at levels 1..5 (`pose_convs_per_level` convolutions,
        the first of stride 2 at levels 1..4 to keep the fine levels cheap).
      pose_convs_per_level: convolutions of the pose decoder at every level.
      groups: GroupNormalization groups; every width above must be divisible by it.
      dropout_rate: SpatialDropout2D rate at the end of every level block (0 disables it).
      leaky_relu_slope: negative slope of every LeakyReLU.
      min_depth: smallest depth the bounded disparity can express (model units, metres on KITTI).
      max_depth: largest depth the bounded disparity can express.
      initial_depth: depth an untrained depth head predicts, set through the bias of every disparity
        logit (0: bias 0, the sigmoid's midpoint, which is a depth of about 2 * min_depth).
        Monocular training keeps roughly the scale it starts at, so at the midpoint everything
        nearer than half the initial depth presses against min_depth (docs/DESIGN.md, "The depth
        floor").
      max_displacement: search radius d of the flow cost volume, (2d + 1)^2 channels.
      pose_scale: factor on the pose decoder's raw outputs, so an untrained net predicts
        near-identity motion (SfMLearner / monodepth2 use 0.01).
      flow_init_scale: variance scale of the flow head's residual convolutions (Glorot uniform times
        this factor; flow_head.py): how much random flow an untrained network predicts.
      pose_antisymmetric: the pose head outputs `0.5 (g(I_t, I_t+1) - g(I_t+1, I_t))` with one
        decoder g (pose_head.py), so it cannot give the same motion for a pair and its flip
        (docs/DESIGN.md).
      xla_cost_volume: in inference calls, compute the cost volumes as XLA-compiled functions (same
        values up to rounding, about 5x faster on CPU); training calls use plain TF ops unless
        `xla_cost_volume_training`. False gives a graph of plain TF ops everywhere (for example for
        a converter that rejects compiled functions).
      xla_cost_volume_training: with `xla_cost_volume`, training calls too run the cost volume's
        forward and hand-written backward kernels XLA-compiled (`correlation.cost_volume(compiled=
        True)`; values equal to the plain kernels to float rounding, and the same however the batch
        is split over replicas). False runs training on the plain TF kernels (docs/DESIGN.md, "The
        cost volume").
    """

    encoder_widths: Tuple[int, ...] = (32, 64, 96, 128, 192)
    depth_widths: Tuple[int, ...] = (32, 64, 96, 128, 192)
    depth_full_res_width: int = 16
    flow_widths: Tuple[int, ...] = (32, 64, 96, 160, 208)
    flow_convs_per_level: int = 3
    pose_widths: Tuple[int, ...] = (32, 48, 64, 96, 128)
    pose_convs_per_level: int = 2
    groups: int = 8
    dropout_rate: float = 0.1
    leaky_relu_slope: float = 0.1
    min_depth: float = 0.1
    max_depth: float = 100.0
    initial_depth: float = 0.0
    max_displacement: int = 4
    pose_scale: float = 0.01
    pose_antisymmetric: bool = False
    flow_init_scale: float = 1e-2
    xla_cost_volume: bool = True
    xla_cost_volume_training: bool = True

    def __post_init__(self):
        check_finite_numbers(self)
        # Tuples, so that a config built from JSON lists is hashable and compares equal to the
        # original.
        for name in ("encoder_widths", "depth_widths", "flow_widths", "pose_widths"):
            widths = tuple(int(w) for w in getattr(self, name))
            object.__setattr__(self, name, widths)
            if len(widths) != NUM_LEVELS:
                raise ValueError(
                    f"{name} needs {NUM_LEVELS} widths (levels 1..{NUM_LEVELS}); received {widths}"
                )
            for w in widths:
                self._check_width(name, w)
        self._check_width("depth_full_res_width", self.depth_full_res_width)
        for name in ("flow_convs_per_level", "pose_convs_per_level"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1; received {getattr(self, name)}")
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ValueError(f"dropout_rate must be in [0, 1); received {self.dropout_rate}")
        if not 0.0 < self.min_depth < self.max_depth:
            raise ValueError(
                f"need 0 < min_depth < max_depth; received min_depth={self.min_depth}, max_depth={self.max_depth}"
            )
        if self.initial_depth and not self.min_depth < self.initial_depth < self.max_depth:
            raise ValueError(
                f"initial_depth must be 0 (the sigmoid's midpoint) or inside (min_depth, max_depth) = "
                f"({self.min_depth}, {self.max_depth}); received {self.initial_depth}"
            )
        if self.flow_init_scale <= 0:
            raise ValueError(f"flow_init_scale must be > 0; received {self.flow_init_scale}")
        if self.max_displacement < 0:
            raise ValueError(f"max_displacement must be >= 0; received {self.max_displacement}")

    def _check_width(self, name, width):
        if width < 1 or width % self.groups:
            raise ValueError(
                f"{name}: width {width} must be a positive multiple of groups={self.groups} (GroupNormalization)"
            )

    @property
    def cost_volume_channels(self) -> int:
        """(2d + 1)^2 channels of the cost volume."""
        return (2 * self.max_displacement + 1) ** 2

    @classmethod
    def tiny(cls) -> "DFPNetConfig":
        """A configuration of widths 8-16 (112,835 parameters) for fast tests of the training
        code."""
        return cls(
            encoder_widths=(8, 8, 16, 16, 16),
            depth_widths=(8, 8, 16, 16, 16),
            depth_full_res_width=8,
            flow_widths=(8, 8, 16, 16, 16),
            flow_convs_per_level=2,
            pose_widths=(8, 8, 16, 16, 16),
            pose_convs_per_level=1,
            groups=4,
            max_displacement=2,
        )
