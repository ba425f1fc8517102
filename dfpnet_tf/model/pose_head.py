"""The pose decoder PD of DFPNet (paper section 3.1): convolutions and global average pooling per
level.

At every level l, from the coarsest (5) to the finest (1), the features of I_t and I_t+1 are
concatenated (relative motion needs both frames) and pass through `pose_convs_per_level`
convolutions.
At levels 1..4 the first of them has stride 2, which keeps the fine levels cheap (the decoder of
level l works at H / 2^(l+1)); level 5 is already small and keeps H/32. Below level 5 the decoder
features of level l + 1, resized to that size, join after the first convolution, which is the
U-Net-like path the paper describes. Global average pooling and a dense layer give a 6-vector; times
`pose_scale` it is a residual that updates the pose of level l + 1:

    pose_5 = pose_scale * d_5,    pose_l = pose_{l+1} + pose_scale * d_l,    output pose = pose_1.

The update is additive in the `(t, axis-angle)` vector rather than an SE(3) composition: for the
small motion between consecutive frames the two differ at second order in the rotation, and the
additive form keeps the graph free of matrix-to-axis-angle conversions and their singularities. The
output is `T_{t->t+1}` (INTERFACES.md).

With `DFPNetConfig.pose_antisymmetric`, the head runs that decoder g on both orders of the pyramids
and outputs `0.5 (g(t, t1) - g(t1, t))` at every level (same weights, twice the pose decoder's
FLOPs): the flipped pair then gets exactly the negated vector, the first-order inverse of the
motion, from the first step on (docs/DESIGN.md, "What makes the demo learn").
"""

import tensorflow as tf

from dfpnet_tf.model import layers
from dfpnet_tf.model.config import NUM_LEVELS
from dfpnet_tf.model.encoder import level_key, pair_inputs


def _pose_decoder(config, name):
    """The decoder of the module docstring: `{"t_level{l}", "t1_level{l}"}` ->
    `{"pose", "pose_level{l}"}`."""
    inputs = pair_inputs(config)
    outputs = {}
    x = pose = None
    for level in range(NUM_LEVELS, 0, -1):
        width = config.pose_widths[level - 1]
        pair = tf.keras.layers.Concatenate(name=f"l{level}_pair")(
            [inputs[f"t_{level_key(level)}"], inputs[f"t1_{level_key(level)}"]]
        )
        y = layers.conv_gn_act(
            pair, width, config, f"l{level}_0", strides=1 if level == NUM_LEVELS else 2
        )
        if level < NUM_LEVELS:
            coarser = layers.ResizeLike(name=f"l{level}_up_features")([x, y])
            y = tf.keras.layers.Concatenate(name=f"l{level}_skip")([y, coarser])
        for i in range(1, config.pose_convs_per_level):
            y = layers.conv_gn_act(y, width, config, f"l{level}_{i}")
        x = layers.spatial_dropout(y, config, f"l{level}_dropout")
        pooled = tf.keras.layers.GlobalAveragePooling2D(name=f"l{level}_pool")(x)
        delta = tf.keras.layers.Dense(6, name=f"l{level}_pose", **layers.FLOAT32)(pooled)
        delta = tf.keras.layers.Rescaling(
            config.pose_scale, name=f"l{level}_pose_scale", **layers.FLOAT32
        )(delta)
        pose = (
            delta
            if level == NUM_LEVELS
            else tf.keras.layers.Add(name=f"l{level}_pose_update", **layers.FLOAT32)([pose, delta])
        )
        outputs[f"pose_level{level}"] = pose
    outputs["pose"] = pose
    return tf.keras.Model(inputs, outputs, name=name)


# The name of the antisymmetric head's inner decoder, by which `is_antisymmetric` recognises the head.
_DECODER = "decoder"


def _antisymmetric(config, name):
    """`0.5 (g(t, t1) - g(t1, t))` with one decoder g, level by level
    (`DFPNetConfig.pose_antisymmetric`)."""
    inputs = pair_inputs(config)
    decoder = _pose_decoder(config, name=_DECODER)
    swapped = {}
    for level in range(1, NUM_LEVELS + 1):
        key = level_key(level)
        swapped[f"t_{key}"], swapped[f"t1_{key}"] = inputs[f"t1_{key}"], inputs[f"t_{key}"]
    ahead, behind = decoder(inputs), decoder(swapped)
    outputs = {}
    for key in ahead:
        difference = tf.keras.layers.Subtract(name=f"{key}_difference", **layers.FLOAT32)(
            [ahead[key], behind[key]]
        )
        outputs[key] = tf.keras.layers.Rescaling(0.5, name=key, **layers.FLOAT32)(difference)
    return tf.keras.Model(inputs, outputs, name=name)


def build_pose_head(config, name="pose_head"):
    """Builds the pose decoder.

    Args:
      config: `DFPNetConfig` (`encoder_widths` for the input channels, `pose_widths`,
        `pose_convs_per_level`, `pose_scale`, `pose_antisymmetric`).
      name: model name.

    Returns:
      `tf.keras.Model` with inputs
      `{"t_level{l}", "t1_level{l}": [B, H/2^l, W/2^l, encoder_widths[l-1]]}` and outputs
      `{"pose": [B, 6], "pose_level{l}": [B, 6]}` for l = 1..5, `(tx, ty, tz, rx, ry, rz)`.
    """
    if config.pose_antisymmetric:
        return _antisymmetric(config, name)
    return _pose_decoder(config, name)


def is_antisymmetric(pose_head):
    """Whether a built pose head is the antisymmetric one (`DFPNetConfig.pose_antisymmetric`), whose
    output for a flipped pair is exactly the negated output for the pair: `0.5 (g(b, a) - g(a, b))`
    is `-0.5 (g(a, b) - g(b, a))` in floating point too, since `x - y` and `y - x` round alike."""
    return any(layer.name == _DECODER for layer in pose_head.layers)
