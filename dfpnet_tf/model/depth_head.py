"""The depth decoder DD of DFPNet (paper section 3.1): U-Net-like, coarse to fine, on the pyramid of
I_t.

Level 5 (H/32) predicts a disparity from the encoder features alone. Every finer level l = 4..1
upsamples the decoder features and the disparity of level l + 1, concatenates them with the encoder
features of level l ("first concatenated with the corresponding features from the pyramid") and
predicts the disparity of level l. A last refinement at the input resolution concatenates the
upsampled level-1 features and disparity with the grayscale I_t itself (the pyramid's base) and
predicts the full-resolution disparity.

Parameterisation: disparity = 1/max_depth + (1/min_depth - 1/max_depth) * sigmoid(logits), depth = 1
/ disparity, so depth is positive and bounded in [min_depth, max_depth] (`layers.BoundedDisparity`).
With `initial_depth`, every logit convolution's bias starts at the logit of that depth's disparity.
"""

import math

import tensorflow as tf

from dfpnet_tf.model import layers
from dfpnet_tf.model.config import NUM_LEVELS
from dfpnet_tf.model.encoder import level_key

CONVS_PER_LEVEL = 2


def initial_logit(config):
    """The logit whose bounded disparity is `1 / config.initial_depth` (0 when initial_depth is
    0)."""
    if not config.initial_depth:
        return 0.0
    min_disp, max_disp = 1.0 / config.max_depth, 1.0 / config.min_depth
    fraction = (1.0 / config.initial_depth - min_disp) / (max_disp - min_disp)
    return math.log(fraction / (1.0 - fraction))


def _predict_disparity(x, config, name):
    """3x3 convolution to one logit channel, then the bounded sigmoid: `[B, h, w, 1]` disparity."""
    logits = tf.keras.layers.Conv2D(
        1,
        3,
        padding="same",
        name=f"{name}_logits",
        bias_initializer=tf.keras.initializers.Constant(initial_logit(config)),
        **layers.FLOAT32,
    )(x)
    return layers.BoundedDisparity(config.min_depth, config.max_depth, name=f"disparity_{name}")(
        logits
    )


def build_depth_head(config, name="depth_head"):
    """Builds the depth decoder.

    Args:
      config: `DFPNetConfig` (`encoder_widths` for the input channels, `depth_widths`,
        `depth_full_res_width`, depth range).
      name: model name.

    Returns:
      `tf.keras.Model` with inputs `{"image": [B, H, W, 1] gray I_t, "level{l}": [B, H/2^l, W/2^l,
      encoder_widths[l-1]]}` and outputs `{"depth", "disparity": [B, H, W, 1], "depth_level{l}",
      "disparity_level{l}": [B, H/2^l, W/2^l, 1]}` for l = 1..5.
    """
    inputs = {"image": tf.keras.Input(shape=(None, None, 1), name="image")}
    for level in range(1, NUM_LEVELS + 1):
        key = level_key(level)
        inputs[key] = tf.keras.Input(shape=(None, None, config.encoder_widths[level - 1]), name=key)

    outputs = {}
    x = disparity = None
    for level in range(NUM_LEVELS, -1, -1):
        if level == NUM_LEVELS:
            x = inputs[level_key(level)]
        else:
            skip = inputs["image"] if level == 0 else inputs[level_key(level)]
            x = tf.keras.layers.Concatenate(name=f"l{level}_concat")(
                [
                    layers.upsample2x(x, f"l{level}_up_features"),
                    skip,
                    layers.upsample2x(disparity, f"l{level}_up_disp"),
                ]
            )
        if level == 0:
            # One convolution at the input resolution: it only sharpens edges against I_t, and a
            # full level block at H x W would cost more FLOPs than all coarser levels together.
            x = layers.conv_gn_act(x, config.depth_full_res_width, config, "l0_0")
            disparity = _predict_disparity(x, config, "l0")
            outputs["disparity"] = disparity
            outputs["depth"] = layers.Reciprocal(name="depth")(disparity)
            continue
        for i in range(CONVS_PER_LEVEL):
            x = layers.conv_gn_act(x, config.depth_widths[level - 1], config, f"l{level}_{i}")
        x = layers.spatial_dropout(x, config, f"l{level}_dropout")
        disparity = _predict_disparity(x, config, f"l{level}")
        outputs[f"disparity_level{level}"] = disparity
        outputs[f"depth_level{level}"] = layers.Reciprocal(name=f"depth_level{level}")(disparity)
    return tf.keras.Model(inputs, outputs, name=name)
