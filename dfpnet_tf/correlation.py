"""The cost volume of the flow decoder (PWC-Net's correlation, paper section 3.1) and its hand-written
gradient.

`cost_volume` correlates the features of I_t with the (warped) features of I_t+1 over a square
window of displacements. Its forward and backward kernels are plain TensorFlow ops, or the same ops
compiled with XLA; both keep only the two feature maps for the backward pass.
"""

import atexit
import gc

import tensorflow as tf

from dfpnet_tf.geometry import check_last_dims


def _pad_spatial(x, d):
    return tf.pad(x, [[0, 0], [d, d], [d, d], [0, 0]])


def _channel_mean(x, chunk):
    """Mean over the last axis of x [B, H, W, C]; with `chunk` dividing C (and below it), first over
    chunks of `chunk` channels, then over the chunks (the same mean to float rounding)."""
    channels = x.shape[-1]
    if not chunk or channels is None or channels <= chunk or channels % chunk:
        return tf.reduce_mean(x, axis=-1)
    shape = tf.shape(x)
    chunks = tf.reshape(x, tf.concat([shape[:-1], [channels // chunk, chunk]], axis=0))
    return tf.reduce_mean(tf.reduce_mean(chunks, axis=-1), axis=-1)


def _correlate(f1, f2, d, channel_chunk=None):
    """Forward kernel of `cost_volume`: [B, H, W, C] x 2 -> [B, H, W, (2d + 1)^2], plain TF ops.

    Each shifted product waits for the previous cost channel, so one [B, H, W, C] product at a time
    is alive instead of whatever the executor runs ahead (81 of them at worst). `channel_chunk`:
    see `_channel_mean`.
    """
    shape = tf.shape(f1)
    h, w = shape[1], shape[2]
    padded = _pad_spatial(f2, d)
    costs = []
    for dy in range(2 * d + 1):
        for dx in range(2 * d + 1):
            with tf.control_dependencies(costs[-1:]):
                shifted = padded[:, dy : dy + h, dx : dx + w, :]
            costs.append(_channel_mean(f1 * shifted, channel_chunk))
    return tf.stack(costs, axis=-1)


# XLA's CPU code for a mean over a last axis of 64 or 96 channels is slow: at the flow head's levels 2
# and 3 (192x608 input), a mean over chunks of 32, then over the chunks, takes 0.3-0.4x the time, and
# at levels 4 and 5 (128, 192 channels) 0.7-0.9x. Without XLA the chunks are slower, so the plain
# kernel keeps one mean (benchmarks/bench_correlation.py).
COMPILED_CHANNEL_CHUNK = 32


def _correlate_in_chunks(f1, f2, d):
    """`_correlate` with its channel means over chunks of `COMPILED_CHANNEL_CHUNK`: the compiled
    forward kernel."""
    return _correlate(f1, f2, d, channel_chunk=COMPILED_CHANNEL_CHUNK)


def _spread(g, features, d):
    """`sum_k g[..., k] * shift_k(features)`, the adjoint of correlating with `features` (before the
    1/C).

    Args:
      g: [B, H, W, (2d + 1)^2], channel k = (dy + d) * (2d + 1) + (dx + d).
      features: [B, H, W, C]; `shift_k(features)[y, x] = features[y + dy, x + dx]`, zero outside.
      d: search radius.

    Returns:
      [B, H, W, C].
    """
    shape = tf.shape(features)
    h, w = shape[1], shape[2]
    n = 2 * d + 1
    padded = _pad_spatial(features, d)
    total = None
    for dy in range(n):
        for dx in range(n):
            k = dy * n + dx
            # Each term waits for the running sum: two [B, H, W, C] terms alive at a time, where a
            # sum that Grappler rewrites into one AddN would hold all (2d + 1)^2 of them.
            with tf.control_dependencies([] if total is None else [total]):
                term = g[..., k : k + 1] * padded[:, dy : dy + h, dx : dx + w, :]
            total = term if total is None else total + term
    return total


def _transpose_displacements(g, d):
    """`g'[y, x, j] = g[y + jy, x + jx, -j]` (zero where (y + jy, x + jx) is outside): the cost
    gradient seen from the pixel of f2 that each displacement reads, so that
    `d f2 = spread(g', f1) / C`.

    Args:
      g: [B, H, W, (2d + 1)^2].
      d: search radius.

    Returns:
      [B, H, W, (2d + 1)^2].
    """
    shape = tf.shape(g)
    h, w = shape[1], shape[2]
    n = 2 * d + 1
    # Channel n^2 - 1 - k is displacement -k.
    padded = _pad_spatial(g[..., ::-1], d)
    channels = []
    for dy in range(n):
        for dx in range(n):
            channels.append(padded[:, dy : dy + h, dx : dx + w, dy * n + dx])
    return tf.stack(channels, axis=-1)


def _cost_volume_gradients(g, f1, f2, d, spread, transpose):
    """Gradients of `cost_volume` for the upstream gradient g [B, H, W, (2d + 1)^2]:

    `d f1 = sum_k g_k shift_k(f2) / C` and `d f2[q] = sum_k g_k[q - k] f1[q - k] / C`, the second
    written as a spread of the transposed g over f1, so both are the same kernel.
    """
    g = g / tf.cast(tf.shape(f1)[-1], g.dtype)
    return spread(g, f2, d), spread(transpose(g, d), f1, d)


def _compile(kernel):
    return tf.function(kernel, jit_compile=True, reduce_retracing=True, autograph=False)


def compile_per_channel_count(kernel):
    """`kernel(f1, f2, d)` compiled as one tf.function per channel count of f1. With
    `reduce_retracing` a single tf.function relaxes every dimension that differs between its calls,
    and the five levels differ in C, which `_channel_mean` needs statically to take its chunks."""
    compiled = {}

    def call(f1, f2, d):
        channels = f1.shape[-1]
        if channels not in compiled:
            compiled[channels] = _compile(kernel)
        return compiled[channels](f1, f2, d)

    return call


_KERNELS = {
    False: (_correlate, _spread, _transpose_displacements),
    True: (
        compile_per_channel_count(_correlate_in_chunks),
        _compile(_spread),
        _compile(_transpose_displacements),
    ),
}


def _release_compiled_kernels():
    """Frees the compiled kernels' traces at exit, while TensorFlow's modules are still whole.

    A module-level tf.function otherwise lives until the interpreter clears the modules, and when
    TensorFlow's are cleared first, each of its traces fails in `AtomicFunction.__del__`, printing
    "TypeError: 'NoneType' object is not subscriptable". A tf.function sits in reference cycles,
    hence the collection.
    """
    _KERNELS.pop(True, None)
    gc.collect()


atexit.register(_release_compiled_kernels)


def _checked(f1, f2, max_displacement):
    """(f1, f2, d) of `cost_volume`'s arguments, or the error that names what was received."""
    f1 = tf.convert_to_tensor(f1)
    f2 = tf.convert_to_tensor(f2)
    check_last_dims(f1, "f1", 4, [None], "[B, H, W, C]")
    check_last_dims(f2, "f2", 4, [f1.shape[-1]], f"[B, H, W, {f1.shape[-1]}] (as f1)")
    d = int(max_displacement)
    if d < 0:
        raise ValueError(f"max_displacement must be >= 0; received {max_displacement}")
    return f1, f2, d


def cost_volume_to_compile(f1, f2, max_displacement=4):
    """`cost_volume`'s values by the compiled forward kernel's ops, for a caller that compiles the
    function it is traced in and takes no gradient of it (`layers.CostVolume`'s inference calls: the
    whole cost volume in one XLA cluster, shapes static)."""
    f1, f2, d = _checked(f1, f2, max_displacement)
    return _correlate_in_chunks(f1, f2, d)


def cost_volume(f1, f2, max_displacement=4, compiled=False):
    """Correlation of two feature maps over a square window of displacements (PWC-Net's cost
    volume).

    Written in core TF ops (pad plus shifted products) because `tfa.layers.CorrelationCost` does not
    load with tensorflow-cpu (docs/CONVENTIONS.md, 'The stack'). The gradient is written by hand
    (`tf.custom_gradient`): autodiff of the 81 shifted products keeps 81 slices of [B, H, W, C] for
    the backward pass and turns each into a zero-padded [B, H + 2d, W + 2d, C] gradient before
    summing them; the hand-written one keeps only f1 and f2 and sums 81 shifted products in place of
    each (equal to autodiff to float rounding, tests/test_correlation.py).

    Args:
      f1: [B, H, W, C] features of the first image.
      f2: [B, H, W, C] features of the second (usually warped) image.
      max_displacement: d; displacements run over [-d, d] in x and y.
      compiled: run the forward and backward kernels as XLA-compiled functions (about 3x faster on
        CPU; values equal to the plain ops to float rounding, and, like them, independent of how the
        batch is split: every example is computed by the same per-pixel loops).

    Returns:
      [B, H, W, (2d + 1)^2]; channel `(dy + d) * (2d + 1) + (dx + d)` holds
      `mean_c f1[y, x, c] * f2[y + dy, x + dx, c]`, with f2 zero outside the image.
    """
    f1, f2, d = _checked(f1, f2, max_displacement)
    compiled = bool(compiled)

    @tf.custom_gradient
    def volume(a, b):
        def grad(g):
            # The kernels are looked up here, not captured: in a graph, TensorFlow keeps `grad` in its
            # gradient registry until its own modules are cleared at exit, and a captured kernel
            # would live as long (`_release_compiled_kernels`).
            _, spread, transpose = _KERNELS[compiled]
            # The gradient is traced outside the caller's name scope; this one keeps it findable in
            # profiles.
            with tf.name_scope("cost_volume_grad"):
                return _cost_volume_gradients(g, a, b, d, spread, transpose)

        return _KERNELS[compiled][0](a, b, d), grad

    return volume(f1, f2)
