"""Small Keras layers and the convolution block that the DFPNet builders share.

Every layer here is serialisable (`get_config`) and uses dynamic shapes (`tf.shape`), so one
functional model serves any input size that is a multiple of 32 (192x608 and its 90-degree rotation
608x192 alike). The geometry itself (cost volume, warping) is not written here: the layers call
`dfpnet_tf.correlation.cost_volume` and `dfpnet_tf.sampling.warp_with_flow`.
"""

import contextlib

import tensorflow as tf

from dfpnet_tf import correlation, sampling

_PACKAGE = "dfpnet_tf"

# Layer arguments that keep a layer in float32 whatever the global Keras policy: under a mixed
# policy (TrainConfig.precision) the convolutions compute in bfloat16, while everything that carries
# a value the losses or the geometry read exactly (flow in pixels, disparity, pose, the warps, the
# cost volume, the normalisation's moments) stays in float32. bfloat16 keeps 8 bits of mantissa: a
# flow of 100 px would be off by up to 0.25 px, and a sample coordinate near x = 300 by 1 px. Keras
# casts a layer's floating inputs to its own compute dtype, so the boundaries need no explicit
# casts.
FLOAT32 = {"dtype": "float32"}


def conv_gn_act(x, filters, config, name, strides=1):
    """3x3 convolution, GroupNormalization, LeakyReLU (the paper's block "throughout the network").

    The convolution has no bias: GroupNormalization's beta would absorb it.

    Args:
      x: [B, H, W, C] Keras tensor.
      filters: output channels, a multiple of `config.groups`.
      config: `DFPNetConfig` (groups, LeakyReLU slope).
      name: prefix of the three layer names.
      strides: 1, or 2 to halve the resolution.

    Returns:
      [B, H / strides, W / strides, filters] Keras tensor.
    """
    x = tf.keras.layers.Conv2D(
        filters, 3, strides=strides, padding="same", use_bias=False, name=f"{name}_conv"
    )(x)
    x = GroupNorm(groups=config.groups, name=f"{name}_gn")(x)
    return tf.keras.layers.LeakyReLU(alpha=config.leaky_relu_slope, name=f"{name}_act")(x)


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class GroupNorm(tf.keras.layers.GroupNormalization):
    """Keras' GroupNormalization (same weights, same values to float rounding) in fewer ops.

    Keras' layer supports a mask: without one it builds a tensor of ones of the input's size and
    takes frequency-weighted moments over it, three extra full-size products per layer. The network
    never masks, so this one takes plain moments and applies gamma and beta folded into one scale
    and one offset per (sample, channel). The graph of a training step has fewer nodes (less trace
    and Grappler time at every start of a tool) and the forward pass fewer full-size passes over its
    activations.

    The moments are taken per channel over H and W, then combined per group by the law of total
    variance (the group's variance is the mean of its channels' variances plus the variance of
    their means). On the CPU a reduction over the two outer axes of `[N, H, W, C]` is faster than
    one over the axes 1, 2 and 4 of the grouped `[N, H, W, G, C/G]`: 0.26-0.82x the time forward and
    0.26-0.65x with the gradient on the maps of the paper model and the demo's training step
    (`benchmarks/bench_groupnorm.py`), and it sums fewer values into each float32 accumulator.
    """

    def __init__(self, **kwargs):
        super().__init__(**{**FLOAT32, **kwargs})

    def call(self, inputs, mask=None):
        if (
            mask is not None
            or not (self.center and self.scale)
            or self.axis not in (-1, inputs.shape.rank - 1)
        ):
            return super().call(inputs, mask=mask)
        channels = inputs.shape[-1]
        grouped_shape = [-1, self.groups, channels // self.groups]
        channel_mean, channel_variance = tf.nn.moments(inputs, axes=[1, 2], keepdims=True)
        channel_mean = tf.reshape(channel_mean, grouped_shape)
        mean = tf.reduce_mean(channel_mean, axis=-1, keepdims=True)
        variance = tf.reduce_mean(
            tf.reshape(channel_variance, grouped_shape), axis=-1, keepdims=True
        ) + tf.reduce_mean(tf.math.squared_difference(channel_mean, mean), axis=-1, keepdims=True)
        scale = tf.math.rsqrt(variance + self.epsilon) * tf.reshape(self.gamma, grouped_shape[1:])
        offset = tf.reshape(self.beta, grouped_shape[1:]) - mean * scale
        per_channel = [-1, 1, 1, channels]
        return inputs * tf.reshape(scale, per_channel) + tf.reshape(offset, per_channel)


def spatial_dropout(x, config, name, paired=False):
    """SpatialDropout2D at the end of a level block, or `x` itself when the rate is 0.

    Args:
      x: [N, H, W, C] Keras tensor.
      config: `DFPNetConfig` (dropout_rate).
      name: layer name.
      paired: the batch is `FramesToBatch`'s stack (the I_t of B pairs, then their I_t+1): one
        channel mask per pair, shared by its two frames (`PairedSpatialDropout`).

    Returns:
      Keras tensor of `x`'s shape.
    """
    if config.dropout_rate <= 0.0:
        return x
    if paired:
        return PairedSpatialDropout(config.dropout_rate, name=name)(x)
    return tf.keras.layers.SpatialDropout2D(config.dropout_rate, name=name)(x)


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class PairedSpatialDropout(tf.keras.layers.Layer):
    """SpatialDropout2D with one channel mask per frame PAIR of a `FramesToBatch` stack
    `[2B, H, W, C]`.

    Sample i (I_t of pair i) and sample B + i (its I_t+1) drop the same channels. With one mask per
    sample, as `SpatialDropout2D` draws, the two frames of a pair would differ in about `2 rate` of
    their channels even for identical frames, and the cost volume, the flow estimator and the pose
    head, which compare the two pyramids, would mostly see dropout noise instead of the motion
    between the frames.
    """

    def __init__(self, rate, **kwargs):
        super().__init__(**kwargs)
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"dropout rate must be in [0, 1); received {rate}")
        self.rate = float(rate)

    def call(self, inputs, training=None):
        if training is None:
            training = tf.keras.backend.learning_phase()

        def dropped():
            shape = tf.shape(inputs)
            with tf.control_dependencies(
                [
                    tf.debugging.assert_equal(
                        shape[0] % 2,
                        0,
                        message="PairedSpatialDropout needs an even batch (I_t stack, then I_t+1)",
                    )
                ]
            ):
                half = shape[0] // 2
            keep = tf.random.uniform([half, 1, 1, shape[3]], dtype=inputs.dtype) >= self.rate
            scale = tf.cast(keep, inputs.dtype) / (1.0 - self.rate)
            return inputs * tf.concat([scale, scale], axis=0)

        return tf.keras.backend.in_train_phase(dropped, inputs, training=training)

    def get_config(self):
        return {**super().get_config(), "rate": self.rate}


def upsample2x(x, name, **kwargs):
    """Bilinear 2x upsampling with half-pixel centres: coarse pixel i covers fine pixels 2i and
    2i + 1. `kwargs` go to the layer (`**FLOAT32` for a prediction)."""
    return tf.keras.layers.UpSampling2D(size=2, interpolation="bilinear", name=name, **kwargs)(x)


def upsample_flow2x(flow, name):
    """2x bilinear upsampling of a flow field, whose values in pixels double with the resolution.

    Args:
      flow: [B, h, w, 2] in pixels of the coarse level.
      name: prefix of the layer names.

    Returns:
      [B, 2h, 2w, 2] in pixels of the fine level.
    """
    flow = upsample2x(flow, f"{name}_resize", **FLOAT32)
    return tf.keras.layers.Rescaling(2.0, name=f"{name}_scale", **FLOAT32)(flow)


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class CheckInputSize(tf.keras.layers.Layer):
    """Passes `[B, H, W, C]` through unchanged after checking C and that H, W are multiples of
    `multiple`.

    A size known in Python (eager calls, fixed-shape tracing) raises `ValueError`; a size only known
    at run time (a `tf.function` traced with `None` dims) raises `tf.errors.InvalidArgumentError`
    with the same message.
    """

    def __init__(self, multiple, channels, **kwargs):
        super().__init__(**kwargs)
        self.multiple = int(multiple)
        self.channels = int(channels)

    def call(self, inputs):
        shape = inputs.shape
        if shape.rank != 4 or shape[-1] != self.channels:
            raise ValueError(
                f"DFPNet input must be [B, H, W, {self.channels}] (gray I_t, gray I_t+1 stacked); "
                f"received shape {shape}"
            )
        height, width = shape[1], shape[2]
        if height is not None and width is not None:
            if height % self.multiple or width % self.multiple:
                raise ValueError(
                    f"DFPNet input size {height}x{width} (HxW) is not a multiple of {self.multiple} in both "
                    f"dimensions; resize or crop to e.g. {height // self.multiple * self.multiple}x"
                    f"{width // self.multiple * self.multiple}"
                )
            return inputs
        hw = tf.shape(inputs)[1:3]
        message = (
            f"DFPNet input height and width must be multiples of {self.multiple}; received HxW ="
        )
        checks = [
            tf.debugging.Assert(
                tf.reduce_all(tf.math.floormod(hw, self.multiple) == 0), [message, hw]
            )
        ]
        with tf.control_dependencies(checks):
            return tf.identity(inputs)

    def get_config(self):
        return {**super().get_config(), "multiple": self.multiple, "channels": self.channels}


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class FramesToBatch(tf.keras.layers.Layer):
    """`[B, H, W, 2]` (I_t, I_t+1 on channels) to `[2B, H, W, 1]` (I_t images first, then I_t+1).

    This is how the two pyramids are "extracted jointly" (paper section 3.1): one encoder pass with
    shared weights over a doubled batch. GroupNormalization normalises each sample on its own, so
    the two frames do not mix.
    """

    def call(self, inputs):
        return tf.concat([inputs[..., 0:1], inputs[..., 1:2]], axis=0)


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class SelectFrame(tf.keras.layers.Layer):
    """`[B, H, W, 2]` to the single frame `[B, H, W, 1]` at channel `index` (0 = I_t, 1 = I_t+1)."""

    def __init__(self, index, **kwargs):
        super().__init__(**kwargs)
        self.index = int(index)

    def call(self, inputs):
        return inputs[..., self.index : self.index + 1]

    def get_config(self):
        return {**super().get_config(), "index": self.index}


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class BatchHalf(tf.keras.layers.Layer):
    """First (`index` 0) or second (`index` 1) half of the batch: `[2B, ...]` to `[B, ...]`.

    The inverse of `FramesToBatch`, applied to every pyramid level.
    """

    def __init__(self, index, **kwargs):
        super().__init__(**kwargs)
        self.index = int(index)

    def call(self, inputs):
        half = tf.shape(inputs)[0] // 2
        return inputs[self.index * half : (self.index + 1) * half]

    def get_config(self):
        return {**super().get_config(), "index": self.index}


# XLA fuses the cost volume's 81 slice / multiply / channel-mean triples into one kernel: 5x faster
# on CPU at level 1 (1 x 96 x 304 x 32: 23 ms against 110 ms; docs/DESIGN.md, "The cost volume"). It
# compiles once per input shape.
_cost_volume_xla = tf.function(
    correlation.cost_volume_to_compile, jit_compile=True, autograph=False
)


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class CostVolume(tf.keras.layers.Layer):
    """PWC-Net cost volume `[B, H, W, C] x 2 -> [B, H, W, (2d + 1)^2]` (`correlation.cost_volume`).

    Args:
      max_displacement: search radius d.
      use_xla: in inference calls (`training` false), run `correlation.cost_volume` as an XLA-compiled
        function: the same values up to float rounding, about 5x faster.
      xla_in_training: with `use_xla`, training calls run the compiled forward and backward kernels
        of `correlation.cost_volume` (`compiled=True`, about 3x faster than the plain kernels for
        forward plus backward). Off, training calls run the plain TF kernels; the model builders
        turn it on through `DFPNetConfig.xla_cost_volume_training`, true by default. (An earlier
        XLA training path, autodiff through one compiled forward, made a 2-replica update differ
        from the 1-replica update by ~5e-5; the compiled hand-written kernels give bitwise the same
        values however the batch is split, tests/test_correlation.py.)
    """

    def __init__(self, max_displacement, use_xla=False, xla_in_training=False, **kwargs):
        super().__init__(**{**FLOAT32, **kwargs})
        self.max_displacement = int(max_displacement)
        self.use_xla = bool(use_xla)
        self.xla_in_training = bool(xla_in_training)

    def call(self, inputs, training=None):
        features_t, features_t1 = inputs
        # `training` is a Python bool (or None) in Keras 2 functional calls; a tensor falls back to
        # plain ops.
        inference = training is None or (isinstance(training, bool) and not training)
        if self.use_xla and inference:
            return _cost_volume_xla(features_t, features_t1, self.max_displacement)
        return correlation.cost_volume(
            features_t,
            features_t1,
            self.max_displacement,
            compiled=self.use_xla and self.xla_in_training,
        )

    def get_config(self):
        return {
            **super().get_config(),
            "max_displacement": self.max_displacement,
            "use_xla": self.use_xla,
            "xla_in_training": self.xla_in_training,
        }


@contextlib.contextmanager
def plain_cost_volumes(model):
    """Within the context, every `CostVolume` of `model` (nested models included) runs plain TF ops.

    For graph analysis (FLOP counting) at a fixed size: traced inside, the cost volume's ops appear
    in the graph with static shapes instead of as one compiled function call.
    """
    found = [layer for layer in model.submodules if isinstance(layer, CostVolume)]
    saved = [layer.use_xla for layer in found]
    try:
        for layer in found:
            layer.use_xla = False
        yield
    finally:
        for layer, use_xla in zip(found, saved):
            layer.use_xla = use_xla


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class WarpByFlow(tf.keras.layers.Layer):
    """Backward warp `out(p) = features(p + flow(p))` (`sampling.warp_with_flow`), values only.

    Inputs are `[features [B, H, W, C], flow [B, H, W, 2]]`; returns `[B, H, W, C]`.
    """

    def __init__(self, **kwargs):
        super().__init__(**{**FLOAT32, **kwargs})

    def call(self, inputs):
        features, flow = inputs
        warped, _ = sampling.warp_with_flow(features, flow)
        return warped


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class BoundedDisparity(tf.keras.layers.Layer):
    """Logits to disparity in `[1 / max_depth, 1 / min_depth]` through a sigmoid.

    Bounding the disparity away from 0 and infinity keeps the depth finite and positive, the usual
    guard against the collapse of self-supervised depth (monodepth2's `disp_to_depth`).
    """

    def __init__(self, min_depth, max_depth, **kwargs):
        super().__init__(**{**FLOAT32, **kwargs})
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)

    def call(self, logits):
        min_disp = 1.0 / self.max_depth
        max_disp = 1.0 / self.min_depth
        return min_disp + (max_disp - min_disp) * tf.sigmoid(logits)

    def get_config(self):
        return {**super().get_config(), "min_depth": self.min_depth, "max_depth": self.max_depth}


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class Reciprocal(tf.keras.layers.Layer):
    """Depth = 1 / disparity (the disparity is bounded away from 0 by `BoundedDisparity`)."""

    def __init__(self, **kwargs):
        super().__init__(**{**FLOAT32, **kwargs})

    def call(self, inputs):
        return tf.math.reciprocal(inputs)


@tf.keras.utils.register_keras_serializable(package=_PACKAGE)
class ResizeLike(tf.keras.layers.Layer):
    """Bilinear resize of `[B, h, w, C]` to the height and width of a reference `[B, H, W, *]`.

    Inputs are `[features, reference]`; the size is read with `tf.shape`, so any input size works.
    """

    def call(self, inputs):
        features, reference = inputs
        return tf.image.resize(features, tf.shape(reference)[1:3], method="bilinear")
