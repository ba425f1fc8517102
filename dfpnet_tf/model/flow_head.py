"""The optical-flow decoder FD of DFPNet (paper section 3.1), after PWC-Net (Sun et al. 2018).

Level 5 (H/32) correlates the two frames' features directly (the coarser flow is zero). At every
finer level l = 4..1 the flow of level l + 1 is upsampled 2x (its pixel values doubled), the I_t+1
features are backward-warped onto the grid of I_t with it, the cost volume of the I_t features
against the warped I_t+1 features is built, and an estimator of `flow_convs_per_level` convolutions
sees the cost volume, both feature sets, the upsampled flow and the upsampled estimator features of
level l + 1. It predicts a residual that is added to the upsampled flow ("incrementally updated"),
and, through a sigmoid, the occlusion mask of that level. The level-1 (H/2) flow and mask are
upsampled 2x to the input resolution.

Initialisation: the residual convolutions start 10x smaller than Glorot's (variance scale 1e-2,
`DFPNetConfig.flow_init_scale`). With the default initialiser each level adds about one level pixel
of random flow, which the upsampling doubles five times: an untrained network then predicts about 23
input pixels of random flow (RMS, measured on the tiny preset), every warp of the estimator samples
garbage, and training first spends its steps undoing that instead of matching. Scaled down, the
untrained flow is about 2-3 pixels RMS (1.8 and 2.9 for two seeds on random frames at 96x320) and
warps start near identity (PWC-Net and UFlow start their residual flows near zero too, by scaling
the targets). Scale 1e-2 against 1e-4 and 1 (Glorot), one run each: supervised on random global
shifts of up to 6 px (tiny preset, 400 Adam steps at 5e-4), the end-point error was 3.0, 3.8 and 4.7
px (zero flow: 4.8); a smaller start makes Adam spend its first hundreds of steps growing the
weights.

Which frame is warped: the paper writes that "a warp is applied to the feature set of I_t". The flow
is `F_{t->t+1}` on the grid of I_t (INTERFACES.md), and backward warping can only resample an image
onto the grid the flow is defined on, so, as in PWC-Net, the I_t+1 features are sampled at
`p + F(p)` and compared with the I_t features at p. This is the only coherent reading with backward
warping.
"""

import tensorflow as tf

from dfpnet_tf.model import layers
from dfpnet_tf.model.config import NUM_LEVELS
from dfpnet_tf.model.encoder import level_key, pair_inputs


def _residual_init(scale):
    """Glorot uniform with `scale` of its variance (`DFPNetConfig.flow_init_scale`, module
    docstring). A new instance per layer: Keras gives an unseeded initialiser instance the same
    values on every call."""
    return tf.keras.initializers.VarianceScaling(
        scale=scale, mode="fan_avg", distribution="uniform"
    )


def _cost_volume(config, level):
    """The cost-volume layer of `level`."""
    return layers.CostVolume(
        config.max_displacement,
        config.xla_cost_volume,
        config.xla_cost_volume_training,
        name=f"l{level}_cost_volume",
    )


def build_flow_head(config, name="flow_head"):
    """Builds the flow decoder.

    Args:
      config: `DFPNetConfig` (`encoder_widths` for the input channels, `flow_widths`,
        `flow_convs_per_level`, `max_displacement`).
      name: model name.

    Returns:
      `tf.keras.Model` with inputs
      `{"t_level{l}", "t1_level{l}": [B, H/2^l, W/2^l, encoder_widths[l-1]]}` and outputs `{"flow":
      [B, H, W, 2] (pixels of the input), "occlusion": [B, H, W, 1] in [0, 1], "flow_level{l}": [B,
      H/2^l, W/2^l, 2] (pixels of level l), "occlusion_level{l}": [B, H/2^l, W/2^l, 1]}`.
    """
    inputs = pair_inputs(config)
    outputs = {}
    x = flow = None
    for level in range(NUM_LEVELS, 0, -1):
        features_t = inputs[f"t_{level_key(level)}"]
        features_t1 = inputs[f"t1_{level_key(level)}"]
        if level == NUM_LEVELS:
            cost = _cost_volume(config, level)([features_t, features_t1])
            x = tf.keras.layers.Concatenate(name=f"l{level}_concat")(
                [cost, features_t, features_t1]
            )
        else:
            up_flow = layers.upsample_flow2x(flow, f"l{level}_up_flow")
            up_features = layers.upsample2x(x, f"l{level}_up_features")
            warped_t1 = layers.WarpByFlow(name=f"l{level}_warp")([features_t1, up_flow])
            cost = _cost_volume(config, level)([features_t, warped_t1])
            x = tf.keras.layers.Concatenate(name=f"l{level}_concat")(
                [cost, features_t, warped_t1, up_flow, up_features]
            )
        for i in range(config.flow_convs_per_level):
            x = layers.conv_gn_act(x, config.flow_widths[level - 1], config, f"l{level}_{i}")
        x = layers.spatial_dropout(x, config, f"l{level}_dropout")
        delta = tf.keras.layers.Conv2D(
            2,
            3,
            padding="same",
            kernel_initializer=_residual_init(config.flow_init_scale),
            name=f"l{level}_flow",
            **layers.FLOAT32,
        )(x)
        flow = (
            delta
            if level == NUM_LEVELS
            else tf.keras.layers.Add(name=f"l{level}_flow_update", **layers.FLOAT32)(
                [up_flow, delta]
            )
        )
        occlusion = tf.keras.layers.Conv2D(
            1, 3, padding="same", activation="sigmoid", name=f"l{level}_occlusion", **layers.FLOAT32
        )(x)
        outputs[f"flow_level{level}"] = flow
        outputs[f"occlusion_level{level}"] = occlusion
    outputs["flow"] = layers.upsample_flow2x(flow, "flow")
    # Bilinear interpolation is a convex combination, so the mask stays in [0, 1].
    outputs["occlusion"] = layers.upsample2x(occlusion, "occlusion", **layers.FLOAT32)
    return tf.keras.Model(inputs, outputs, name=name)
