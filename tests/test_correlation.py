"""Exact-answer tests of dfpnet_tf.correlation: the cost volume against a numpy loop, its hand-written
gradient against autodiff and finite differences, batch independence, and the layer's XLA switch."""

import numpy as np
import pytest
import tensorflow as tf

from dfpnet_tf import correlation
from dfpnet_tf.model import layers


@pytest.mark.parametrize("compiled", [False, True])
def test_cost_volume_matches_numpy_loop(compiled, rng):
    f1 = rng.normal(size=(2, 7, 9, 5)).astype(np.float32)
    f2 = rng.normal(size=(2, 7, 9, 5)).astype(np.float32)
    d = 4
    volume = correlation.cost_volume(f1, f2, d, compiled=compiled).numpy()
    assert volume.shape == (2, 7, 9, 81)
    expected = np.zeros_like(volume)
    for b in range(2):
        for y in range(7):
            for x in range(9):
                for dy in range(-d, d + 1):
                    for dx in range(-d, d + 1):
                        yy, xx = y + dy, x + dx
                        if 0 <= yy < 7 and 0 <= xx < 9:
                            expected[b, y, x, (dy + d) * 9 + dx + d] = np.mean(
                                f1[b, y, x] * f2[b, yy, xx]
                            )
    np.testing.assert_allclose(volume, expected, atol=1e-5)


def _autodiff_cost_volume(f1, f2, d):
    """The cost volume as plain shifted products, differentiated by TF's autodiff (the
    implementation the hand-written gradient replaced)."""
    h, w = f1.shape[1], f1.shape[2]
    padded = tf.pad(f2, [[0, 0], [d, d], [d, d], [0, 0]])
    costs = [
        tf.reduce_mean(f1 * padded[:, dy : dy + h, dx : dx + w, :], axis=-1)
        for dy in range(2 * d + 1)
        for dx in range(2 * d + 1)
    ]
    return tf.stack(costs, axis=-1)


def _value_and_gradients(fn, f1, f2, upstream):
    f1, f2 = tf.constant(f1), tf.constant(f2)
    with tf.GradientTape() as tape:
        tape.watch([f1, f2])
        volume = fn(f1, f2)
        loss = tf.reduce_sum(volume * upstream)
    return [volume.numpy()] + [g.numpy() for g in tape.gradient(loss, [f1, f2])]


# Sizes smaller than the window (5 x 3 with d = 4) put every pixel near a border, where shifted
# reads fall outside the image; d = 0 is the plain channel mean.
@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize(
    "shape, d", [((2, 7, 9, 5), 4), ((2, 5, 3, 4), 4), ((3, 6, 8, 3), 2), ((1, 4, 5, 2), 0)]
)
def test_cost_volume_value_and_gradient_match_autodiff(shape, d, compiled):
    rng = np.random.default_rng(7)
    f1, f2 = (rng.normal(size=shape).astype(np.float32) for _ in range(2))
    upstream = rng.normal(size=shape[:3] + ((2 * d + 1) ** 2,)).astype(np.float32)
    got = _value_and_gradients(
        lambda a, b: correlation.cost_volume(a, b, d, compiled=compiled), f1, f2, upstream
    )
    want = _value_and_gradients(lambda a, b: _autodiff_cost_volume(a, b, d), f1, f2, upstream)
    for name, g, w in zip(("volume", "d f1", "d f2"), got, want):
        # float32 rounding of sums of (2d + 1)^2 terms, relative to the largest entry.
        np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-6 * np.abs(w).max(), err_msg=name)
    if not compiled:
        np.testing.assert_array_equal(got[0], want[0])  # the same forward ops


@pytest.mark.parametrize("compiled", [False, True])
def test_cost_volume_gradient_matches_finite_differences(compiled):
    rng = np.random.default_rng(8)
    f1, f2 = (tf.constant(rng.normal(size=(1, 4, 5, 2))) for _ in range(2))  # float64
    # One graph call per probe: eagerly, each of the hundreds of probes ran the 25 shifted products
    # op by op.
    volume = tf.function(lambda a, b: correlation.cost_volume(a, b, 2, compiled=compiled))
    theoretical, numerical = tf.test.compute_gradient(volume, [f1, f2])
    for t, n in zip(theoretical, numerical):
        assert np.abs(t).max() > 0.1
        np.testing.assert_allclose(t, n, atol=1e-8)


@pytest.mark.parametrize("channels", [32, 64])
@pytest.mark.parametrize("compiled", [False, True])
def test_cost_volume_of_a_batch_is_the_batch_of_cost_volumes_bitwise(compiled, channels):
    # The premise of splitting a batch over replicas or micro-batches
    # (tests/test_training_distributed.py): no value or gradient may depend on which other examples
    # share the call. Traced as in a train step; 64 channels take the compiled kernel's chunked means.
    rng = np.random.default_rng(9)
    shape, d = (4, 12, 38, channels), 4
    f1, f2 = (rng.normal(size=shape).astype(np.float32) for _ in range(2))
    upstream = rng.normal(size=shape[:3] + (81,)).astype(np.float32)

    @tf.function
    def value_and_gradients(a, b, u):
        with tf.GradientTape() as tape:
            tape.watch([a, b])
            volume = correlation.cost_volume(a, b, d, compiled=compiled)
            loss = tf.reduce_sum(volume * u)
        return [volume] + tape.gradient(loss, [a, b])

    whole = value_and_gradients(f1, f2, upstream)
    halves = [
        value_and_gradients(f1[i : i + 2], f2[i : i + 2], upstream[i : i + 2]) for i in (0, 2)
    ]
    for name, w, a, b in zip(("volume", "d f1", "d f2"), whole, *halves):
        np.testing.assert_array_equal(
            w.numpy(), np.concatenate([a.numpy(), b.numpy()]), err_msg=name
        )


@pytest.mark.parametrize("channels, chunked", [(32, False), (40, False), (64, True), (96, True)])
def test_compiled_kernel_takes_its_channel_means_in_chunks_where_they_divide(channels, chunked):
    rng = np.random.default_rng(channels)
    f1, f2 = (rng.normal(1.0, 1.0, (2, 6, 10, channels)).astype(np.float32) for _ in range(2))
    graph = (
        tf.function(lambda a, b: correlation._correlate_in_chunks(a, b, 2))
        .get_concrete_function(tf.TensorSpec([None, None, None, channels]), tf.TensorSpec(f2.shape))
        .graph
    )
    reshapes = sum(op.type == "Reshape" for op in graph.get_operations())
    assert reshapes == (25 if chunked else 0)
    # The inference path of the layer traces the same ops inside its own compiled function.
    inference_graph = (
        tf.function(lambda a, b: correlation.cost_volume_to_compile(a, b, 2))
        .get_concrete_function(tf.TensorSpec(f1.shape), tf.TensorSpec(f2.shape))
        .graph
    )
    assert sum(op.type == "Reshape" for op in inference_graph.get_operations()) == reshapes
    plain = correlation.cost_volume(f1, f2, 2, compiled=False).numpy()
    for compiled in (
        correlation.cost_volume(f1, f2, 2, compiled=True),
        layers.CostVolume(2, use_xla=True)([f1, f2], training=False),
    ):
        np.testing.assert_allclose(compiled.numpy(), plain, rtol=1e-5, atol=1e-6)


def test_cost_volume_gradient_is_hand_written():
    # Autodiff of the shifted slices shows up as one StridedSliceGrad (a zero-padded copy of f2) per
    # displacement; the hand-written gradient has none.
    spec = tf.TensorSpec([2, 6, 8, 4], tf.float32)

    @tf.function(input_signature=[spec, spec])
    def gradients(f1, f2):
        with tf.GradientTape() as tape:
            tape.watch([f1, f2])
            loss = tf.reduce_sum(correlation.cost_volume(f1, f2, 2) ** 2)
        return tape.gradient(loss, [f1, f2])

    ops = [op.type for op in gradients.get_concrete_function().graph.get_operations()]
    assert "StridedSliceGrad" not in ops
    assert ops.count("StridedSlice") >= 3 * 25  # forward, spread over f2 and spread over f1


def test_cost_volume_layer_compiles_training_kernels_only_when_asked():
    f1 = tf.random.stateless_normal([2, 8, 8, 4], seed=[1, 2])
    f2 = tf.random.stateless_normal([2, 8, 8, 4], seed=[3, 4])

    def compiled_calls(layer):
        graph = tf.function(lambda: layer([f1, f2], training=True)).get_concrete_function().graph
        return [
            op.get_attr("f").name
            for op in graph.get_operations()
            if op.type in ("PartitionedCall", "StatefulPartitionedCall")
        ]

    assert compiled_calls(layers.CostVolume(2, use_xla=True)) == []
    assert any(
        "_correlate" in name
        for name in compiled_calls(layers.CostVolume(2, use_xla=True, xla_in_training=True))
    )
    assert compiled_calls(layers.CostVolume(2, use_xla=False, xla_in_training=True)) == []
    np.testing.assert_allclose(
        layers.CostVolume(2, use_xla=True, xla_in_training=True)([f1, f2], training=True),
        correlation.cost_volume(f1, f2, 2),
        rtol=1e-5,
        atol=1e-6,
    )


def test_cost_volume_names_the_shape_it_received():
    with pytest.raises(ValueError, match=r"f2 .*\[1, 4, 4, 3\]"):
        correlation.cost_volume(
            np.ones((1, 4, 4, 2), np.float32), np.ones((1, 4, 4, 3), np.float32)
        )
