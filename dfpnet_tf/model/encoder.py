"""The pyramid encoder of DFPNet (paper section 3.1, "pyramidal feature extractor", and 4.3).

`build_encoder` returns a Keras model over single grayscale frames, `[N, H, W, 1]` to a dict keyed
by pyramid level, `"level1"` (H/2) .. `"level5"` (H/32). Each level is three 3x3 convolutions (the
first of stride 2), each followed by GroupNormalization and LeakyReLU, then SpatialDropout2D with
one channel mask per frame pair (`layers.PairedSpatialDropout`).

`encode_frame_pair` runs that one model on both frames of a `[B, H, W, 2]` input in a single pass:
the frames are stacked on the batch axis, encoded with shared weights, and separated again level by
level (paper: "The feature pyramid for both the images is extracted jointly ... Later, the two
pyramids are separated").
"""

import tensorflow as tf

from dfpnet_tf.model import layers
from dfpnet_tf.model.config import NUM_LEVELS

CONVS_PER_LEVEL = 3  # paper section 3.1: "At each level, three convolution layers are used".


def level_key(level):
    """Dict key of pyramid level `level` (1 = H/2 .. 5 = H/32)."""
    return f"level{level}"


def pair_inputs(config):
    """Keras inputs for a head that reads both pyramids: `{"t_level{l}", "t1_level{l}"}`, l =
    1..5."""
    inputs = {}
    for frame in ("t", "t1"):
        for level in range(1, NUM_LEVELS + 1):
            key = f"{frame}_{level_key(level)}"
            inputs[key] = tf.keras.Input(
                shape=(None, None, config.encoder_widths[level - 1]), name=key
            )
    return inputs


def build_encoder(config, name="encoder"):
    """Builds the shared pyramid encoder.

    Args:
      config: `DFPNetConfig` (`encoder_widths`, groups, dropout, LeakyReLU slope).
      name: model name (the summary counts parameters per part by it).

    Returns:
      `tf.keras.Model` from `[N, H, W, 1]` to
      `{"level{l}": [N, H / 2^l, W / 2^l, encoder_widths[l-1]]}` for l = 1..5.
    """
    image = tf.keras.Input(shape=(None, None, 1), name="frame")
    x = image
    pyramid = {}
    for level in range(1, NUM_LEVELS + 1):
        width = config.encoder_widths[level - 1]
        for i in range(CONVS_PER_LEVEL):
            x = layers.conv_gn_act(x, width, config, f"l{level}_{i}", strides=2 if i == 0 else 1)
        # The encoder always runs on a `FramesToBatch` stack when it trains (`encode_frame_pair`);
        # one mask per pair keeps dropout out of the frame-to-frame difference that the flow and
        # pose heads read.
        x = layers.spatial_dropout(x, config, f"l{level}_dropout", paired=True)
        pyramid[level_key(level)] = x
    return tf.keras.Model(image, pyramid, name=name)


def encode_frame_pair(encoder, image_pair):
    """Both frames' pyramids from one encoder pass with shared weights.

    Args:
      encoder: the model of `build_encoder`.
      image_pair: `[B, H, W, 2]` Keras tensor (gray I_t, gray I_t+1).

    Returns:
      (pyramid_t, pyramid_t1): two dicts `{"level{l}": [B, H / 2^l, W / 2^l, C_l]}`.
    """
    stacked = layers.FramesToBatch(name="frames_to_batch")(image_pair)
    joint = encoder(stacked)
    pyramid_t, pyramid_t1 = {}, {}
    for key, features in joint.items():
        pyramid_t[key] = layers.BatchHalf(0, name=f"t_{key}")(features)
        pyramid_t1[key] = layers.BatchHalf(1, name=f"t1_{key}")(features)
    return pyramid_t, pyramid_t1


def encode_frame(encoder, image_pair, index):
    """One frame's pyramid (for heads that need only I_t, such as depth alone).

    Args:
      encoder: the model of `build_encoder`.
      image_pair: `[B, H, W, 2]` Keras tensor.
      index: 0 for I_t, 1 for I_t+1.

    Returns:
      `{"level{l}": [B, H / 2^l, W / 2^l, C_l]}`.
    """
    frame = layers.SelectFrame(index, name=f"frame{index}")(image_pair)
    return encoder(frame)
