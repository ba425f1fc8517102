"""Tests of dfpnet_tf.model: shapes at every level and both orientations, parameter budget, per-head
sub-models that share weights, serialisation, input checks and the FLOP counter."""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import tensorflow as tf

from dfpnet_tf import correlation
from dfpnet_tf.model import (
    NUM_LEVELS,
    DFPNetConfig,
    build_dfpnet,
    call_both_orders,
    layers,
    model_heads,
    select_heads,
    stats,
)
from dfpnet_tf.model.encoder import build_encoder, encode_frame_pair
from dfpnet_tf.model.stats import count_flops, count_params

PAPER_PARAMS = 8.4e6
HEAD_LAYERS = {"depth": "depth_head", "flow": "flow_head", "pose": "pose_head"}
HEAD_OUTPUT_PREFIXES = {
    "depth": ("depth", "disparity"),
    "flow": ("flow", "occlusion"),
    "pose": ("pose",),
}


@pytest.fixture(scope="module")
def tiny_model_seed():
    """The seed of conftest's `tiny_model` (the tiny DFPNet these tests share)."""
    return 1


@pytest.fixture(scope="module")
def tiny_flops(tiny_model):
    return count_flops(tiny_model, 64, 64)


def _pair(batch, height, width, seed=0):
    return tf.random.stateless_uniform([batch, height, width, 2], seed=[seed, 7])


def _expected_shapes(batch, height, width):
    shapes = {
        "depth": (batch, height, width, 1),
        "disparity": (batch, height, width, 1),
        "flow": (batch, height, width, 2),
        "occlusion": (batch, height, width, 1),
        "pose": (batch, 6),
    }
    for level in range(1, NUM_LEVELS + 1):
        h, w = height // 2**level, width // 2**level
        shapes[f"depth_level{level}"] = (batch, h, w, 1)
        shapes[f"disparity_level{level}"] = (batch, h, w, 1)
        shapes[f"flow_level{level}"] = (batch, h, w, 2)
        shapes[f"occlusion_level{level}"] = (batch, h, w, 1)
        shapes[f"pose_level{level}"] = (batch, 6)
    return shapes


@pytest.mark.parametrize("height,width", [(64, 128), (128, 64)])
def test_output_shapes_at_every_level_and_both_orientations(tiny_model, height, width):
    out = tiny_model(_pair(2, height, width), training=False)
    expected = _expected_shapes(2, height, width)
    assert sorted(out) == sorted(expected)
    for key, shape in expected.items():
        assert tuple(out[key].shape) == shape, key


def test_output_ranges(tiny_model):
    config = DFPNetConfig.tiny()
    out = tiny_model(_pair(2, 64, 96), training=False)
    for key in ["depth"] + [f"depth_level{l}" for l in range(1, NUM_LEVELS + 1)]:
        depth = out[key].numpy()
        assert depth.min() >= config.min_depth * (1 - 1e-5) and depth.max() <= config.max_depth * (
            1 + 1e-5
        ), key
    np.testing.assert_allclose(out["depth"].numpy() * out["disparity"].numpy(), 1.0, rtol=1e-5)
    for key in ["occlusion"] + [f"occlusion_level{l}" for l in range(1, NUM_LEVELS + 1)]:
        occlusion = out[key].numpy()
        assert occlusion.min() >= 0.0 and occlusion.max() <= 1.0, key


def test_initial_depth_sets_every_disparity_bias():
    """initial_depth: each logit bias maps to exactly that depth; an untrained net predicts about
    it."""
    from dfpnet_tf.model import depth_head

    config = dataclasses.replace(DFPNetConfig.tiny(), min_depth=0.01, initial_depth=0.2)
    tf.keras.utils.set_random_seed(1)
    model = build_dfpnet(config)
    head = model.get_layer("depth_head")
    biases = {
        layer.name: layer.bias.numpy() for layer in head.layers if layer.name.endswith("_logits")
    }
    assert len(biases) == NUM_LEVELS + 1, sorted(biases)
    disparity = layers.BoundedDisparity(config.min_depth, config.max_depth)(
        tf.constant(depth_head.initial_logit(config))
    )
    np.testing.assert_allclose(1.0 / disparity.numpy(), 0.2, rtol=1e-6)
    for name, bias in biases.items():
        np.testing.assert_allclose(bias, depth_head.initial_logit(config), rtol=1e-6, err_msg=name)
    median = np.median(model(_pair(1, 64, 96), training=False)["depth"].numpy())
    # The default midpoint would give 2 * min_depth = 0.02; the random kernels spread the logits
    # about the bias.
    assert 0.1 < median < 0.4, median
    assert depth_head.initial_logit(DFPNetConfig.tiny()) == 0.0


def test_flow_init_scale_sets_the_untrained_flow():
    """The residual kernels' variance is scale x Glorot's, so their spread goes with sqrt(scale);
    the untrained flow, a sum of those residuals, shrinks with it."""
    rms = {}
    for scale in (1e-2, 1e-4):
        config = dataclasses.replace(DFPNetConfig.tiny(), flow_init_scale=scale)
        tf.keras.utils.set_random_seed(3)
        model = build_dfpnet(config)
        kernel = model.get_layer("flow_head").get_layer("l3_flow").kernel.numpy()
        fan_in, fan_out = kernel.shape[0] * kernel.shape[1] * kernel.shape[2], 9 * kernel.shape[3]
        limit = np.sqrt(3.0 * scale / ((fan_in + fan_out) / 2.0))
        assert np.abs(kernel).max() <= limit and np.abs(kernel).max() > 0.9 * limit
        flow = model(_pair(1, 64, 96), training=False)["flow"].numpy()
        rms[scale] = float(np.sqrt(np.mean(flow**2)))
    assert 0.0 < rms[1e-4] < 0.3 * rms[1e-2], rms
    with pytest.raises(ValueError, match="flow_init_scale must be > 0; received 0"):
        DFPNetConfig(flow_init_scale=0)


@pytest.mark.parametrize("value", [0.05, 100.0, 150.0, -1.0])
def test_initial_depth_outside_the_range_is_refused(value):
    with pytest.raises(ValueError, match=f"initial_depth must be 0 .* received {value}"):
        DFPNetConfig(initial_depth=value)


def test_flow_is_upsampled_level1_flow_in_input_pixels(tiny_model):
    out = tiny_model(_pair(1, 64, 64), training=False)
    expected = 2.0 * tf.image.resize(out["flow_level1"], [64, 64], method="bilinear")
    np.testing.assert_allclose(out["flow"].numpy(), expected.numpy(), atol=1e-5)


def test_pose_levels_update_from_coarse_to_fine(tiny_model):
    out = tiny_model(_pair(2, 64, 64), training=False)
    # The pose output is the finest level's, and every level changes it (a residual per level).
    np.testing.assert_array_equal(out["pose"].numpy(), out["pose_level1"].numpy())
    for level in range(1, NUM_LEVELS):
        assert not np.allclose(
            out[f"pose_level{level}"].numpy(), out[f"pose_level{level + 1}"].numpy()
        )


def test_antisymmetric_pose_head_negates_the_flipped_pair_at_every_level(tiny_model):
    import dataclasses

    tf.keras.utils.set_random_seed(2)
    config = dataclasses.replace(DFPNetConfig.tiny(), pose_antisymmetric=True)
    model = build_dfpnet(config)
    assert model.count_params() == tiny_model.count_params()  # one decoder, run on both orders
    pair = _pair(2, 64, 96, seed=3)
    ahead, behind = model(pair, training=False), model(pair[..., ::-1], training=False)
    for key in ["pose"] + [f"pose_level{level}" for level in range(1, NUM_LEVELS + 1)]:
        assert np.abs(ahead[key].numpy()).max() > 1e-4  # not trivially zero
        np.testing.assert_allclose(ahead[key].numpy(), -behind[key].numpy(), atol=1e-7)
    # The default head has no such constraint: an untrained one gives nearly the same vector both
    # ways.
    plain_ahead, plain_behind = (
        tiny_model(pair, training=False),
        tiny_model(pair[..., ::-1], training=False),
    )
    assert not np.allclose(plain_ahead["pose"].numpy(), -plain_behind["pose"].numpy(), atol=1e-5)


@pytest.mark.slow
def test_default_parameter_count_is_the_papers_and_parts_add_up():
    model = build_dfpnet(DFPNetConfig())
    total, by_part = count_params(model)
    assert abs(total - PAPER_PARAMS) <= 0.02 * PAPER_PARAMS, total
    assert total == model.count_params() == sum(by_part.values())
    assert set(by_part) == {"encoder", "depth_head", "flow_head", "pose_head", "other"}
    assert by_part["other"] == 0
    assert all(by_part[p] > 0 for p in ("encoder", "depth_head", "flow_head", "pose_head"))


def test_config_dict_round_trip_and_validation():
    config = DFPNetConfig.tiny()
    restored = DFPNetConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert restored == config
    with pytest.raises(ValueError, match="encoder_widths needs 5 widths"):
        DFPNetConfig(encoder_widths=(8, 8, 8))
    with pytest.raises(ValueError, match="width 12 must be a positive multiple of groups=8"):
        DFPNetConfig(depth_widths=(8, 12, 16, 16, 16))
    with pytest.raises(ValueError, match=r"unknown DFPNetConfig keys \['widths'\]"):
        DFPNetConfig.from_dict({"widths": [1]})


def test_keras_get_config_from_config_round_trip(tiny_model):
    clone = tf.keras.Model.from_config(tiny_model.get_config())
    clone.set_weights(tiny_model.get_weights())
    x = _pair(1, 64, 64, seed=3)
    a = tiny_model(x, training=False)
    b = clone(x, training=False)
    assert sorted(a) == sorted(b)
    for key in a:
        np.testing.assert_allclose(
            a[key].numpy(), b[key].numpy(), rtol=1e-5, atol=1e-6, err_msg=key
        )


@pytest.mark.parametrize("head", ["depth", "flow", "pose"])
def test_single_head_model_equals_full_model_and_has_no_other_head(tiny_model, head):
    sub = select_heads(tiny_model, (head,))
    names = {layer.name for layer in sub.layers}
    assert HEAD_LAYERS[head] in names
    assert not names & (set(HEAD_LAYERS.values()) - {HEAD_LAYERS[head]})
    assert model_heads(sub) == (head,)
    # Same layer objects, hence the same variables.
    assert sub.get_layer("encoder") is tiny_model.get_layer("encoder")
    assert sub.get_layer(HEAD_LAYERS[head]) is tiny_model.get_layer(HEAD_LAYERS[head])
    x = _pair(2, 64, 96, seed=5)
    full = tiny_model(x, training=False)
    alone = sub(x, training=False)
    assert set(alone) == {k for k in full if k.startswith(HEAD_OUTPUT_PREFIXES[head])}
    for key in alone:
        np.testing.assert_allclose(
            alone[key].numpy(), full[key].numpy(), rtol=1e-5, atol=1e-6, err_msg=key
        )


def test_depth_only_model_runs_the_encoder_on_one_frame(tiny_model, tiny_flops):
    depth_only = select_heads(tiny_model, ("depth",))
    full_flops = tiny_flops["by_part"]
    depth_flops = count_flops(depth_only, 64, 64)["by_part"]
    assert set(depth_flops) == {"encoder", "depth_head", "other"}
    assert depth_flops["encoder"] * 2 == full_flops["encoder"]
    assert depth_flops["depth_head"] == full_flops["depth_head"]


def test_build_with_heads_subset_has_only_those_parts():
    model = build_dfpnet(DFPNetConfig.tiny(), heads=("pose", "flow"))
    assert model_heads(model) == ("flow", "pose")
    assert "depth_head" not in {layer.name for layer in model.layers}
    with pytest.raises(ValueError, match="heads must be a non-empty subset"):
        build_dfpnet(DFPNetConfig.tiny(), heads=("segmentation",))


def _one_call_both_orders(model, pair, training):
    """The two orders from one model call on [pairs; flipped pairs], each frame encoded twice."""
    outputs = model(tf.concat([pair, pair[..., ::-1]], axis=0), training=training)
    batch = pair.shape[0]
    return (
        {key: value[:batch] for key, value in outputs.items()},
        {key: value[batch:] for key, value in outputs.items()},
    )


@pytest.mark.parametrize(
    "antisymmetric,heads",
    [
        (False, ("depth", "flow", "pose")),
        (True, ("depth", "flow", "pose")),
        (True, ("pose",)),
        (False, ("depth",)),
    ],
)
def test_both_orders_equal_one_call_on_the_pairs_and_the_flipped_pairs(antisymmetric, heads):
    tf.keras.utils.set_random_seed(4)
    # Without dropout, training mode is deterministic, and the two forms must agree there too.
    config = dataclasses.replace(
        DFPNetConfig.tiny(), pose_antisymmetric=antisymmetric, dropout_rate=0.0
    )
    model = select_heads(build_dfpnet(config), heads)
    pair = _pair(3, 64, 96, seed=6)
    expected = _one_call_both_orders(model, pair, training=True)
    got = call_both_orders(model, pair, training=True)
    for want, have in zip(expected, got):
        assert sorted(have) == sorted(want)
        for key in want:
            assert np.abs(want[key].numpy()).max() > 0, key
            np.testing.assert_allclose(
                have[key].numpy(), want[key].numpy(), rtol=1e-5, atol=1e-6, err_msg=key
            )


def _convolution_batches(function, pair, scope):
    """The batch sizes the Conv2D ops under the name scope `scope` run on, in the graph of
    `function(pair)`."""
    graph = (
        tf.function(function, autograph=False)
        .get_concrete_function(tf.TensorSpec(pair.shape, tf.float32))
        .graph
    )
    return {
        op.inputs[0].shape[0]
        for op in graph.get_operations()
        if op.type == "Conv2D" and f"/{scope}/" in f"/{op.name}"
    }


def test_both_orders_encode_each_frame_once_and_the_antisymmetric_pose_once_per_order():
    config = dataclasses.replace(DFPNetConfig.tiny(), pose_antisymmetric=True)
    model = build_dfpnet(config)
    pair = _pair(3, 64, 64)

    def both(x):
        return call_both_orders(model, x)

    def one_call(x):
        return _one_call_both_orders(model, x, training=False)

    # Six frames (three pairs) against twelve in the one call: every frame once, not once per order.
    assert _convolution_batches(both, pair, "encoder") == {6}
    assert _convolution_batches(one_call, pair, "encoder") == {12}
    # The decoder g runs on (I_t, I_t+1) and on (I_t+1, I_t), three pairs each, not six.
    assert _convolution_batches(both, pair, "decoder") == {3}
    assert _convolution_batches(one_call, pair, "decoder") == {6}


def test_joint_encoding_equals_separate_encoding():
    config = DFPNetConfig.tiny()
    encoder = build_encoder(config)
    image_pair = tf.keras.Input(shape=(None, None, 2))
    pyramid_t, pyramid_t1 = encode_frame_pair(encoder, image_pair)
    joint = tf.keras.Model(image_pair, {"t": pyramid_t, "t1": pyramid_t1})
    x = _pair(2, 64, 64, seed=9)
    out = joint(x, training=False)
    alone_t = encoder(x[..., 0:1], training=False)
    alone_t1 = encoder(x[..., 1:2], training=False)
    for level in range(1, NUM_LEVELS + 1):
        key = f"level{level}"
        assert tuple(out["t"][key].shape) == (
            2,
            64 // 2**level,
            64 // 2**level,
            config.encoder_widths[level - 1],
        )
        np.testing.assert_allclose(
            out["t"][key].numpy(), alone_t[key].numpy(), rtol=1e-5, atol=1e-5
        )
        np.testing.assert_allclose(
            out["t1"][key].numpy(), alone_t1[key].numpy(), rtol=1e-5, atol=1e-5
        )


def test_dropout_shares_one_mask_per_pair():
    # The same frame twice, in training mode: the two pyramids must be identical at every level, or
    # the flow and pose heads would read dropout noise as motion. Different pairs still get
    # different masks.
    config = DFPNetConfig(**{**DFPNetConfig.tiny().to_dict(), "dropout_rate": 0.5})
    encoder = build_encoder(config)
    image_pair = tf.keras.Input(shape=(None, None, 2))
    pyramid_t, pyramid_t1 = encode_frame_pair(encoder, image_pair)
    joint = tf.keras.Model(image_pair, {"t": pyramid_t, "t1": pyramid_t1})
    frame = _pair(1, 64, 64, seed=5)[..., :1]
    x = tf.tile(frame, [4, 1, 1, 2])
    tf.keras.utils.set_random_seed(3)
    out = joint(x, training=True)
    plain = joint(x, training=False)
    for level in range(1, NUM_LEVELS + 1):
        key = f"level{level}"
        # The same channels dropped in both frames, exactly; the kept values agree to float
        # rounding. The two frames sit in different batch slots of one convolution call, which
        # oneDNN may round
        # differently: up to 1.3e-6 at levels 3-5 without any dropout on a CPU without AVX-512
        # (measured), while a mask of its own per frame changes them by about 0.7 relative.
        dropped_t1 = np.all(out["t1"][key].numpy() == 0.0, axis=(1, 2))
        np.testing.assert_allclose(out["t"][key].numpy(), out["t1"][key].numpy(), rtol=0, atol=1e-5)
        dropped = np.all(out["t"][key].numpy() == 0.0, axis=(1, 2))  # [pairs, C]
        np.testing.assert_array_equal(dropped, dropped_t1)
        # Rate 0.5 on >= 8 channels: some channels dropped, and the four pairs do not all share one
        # mask.
        assert dropped.any(), key
        assert not all(np.array_equal(dropped[0], dropped[i]) for i in range(1, 4)), key
        assert not np.allclose(out["t"][key].numpy(), plain["t"][key].numpy()), key


def test_paired_dropout_is_identity_at_inference_and_rejects_odd_batches():
    layer = layers.PairedSpatialDropout(0.3)
    x = tf.random.stateless_uniform([4, 8, 8, 16], seed=[1, 2])
    np.testing.assert_array_equal(layer(x, training=False).numpy(), x.numpy())
    with pytest.raises(tf.errors.InvalidArgumentError, match="even batch"):
        layer(x[:3], training=True)
    with pytest.raises(ValueError, match="dropout rate must be in"):
        layers.PairedSpatialDropout(1.0)


@pytest.mark.parametrize("height,width", [(64, 100), (48, 64)])
def test_size_not_multiple_of_32_raises_naming_the_size(tiny_model, height, width):
    with pytest.raises(ValueError, match=f"{height}x{width}.*not a multiple of 32"):
        tiny_model(tf.zeros([1, height, width, 2]))


def test_size_check_in_a_graph_with_unknown_size(tiny_model):
    # The pose-only sub-model: the same input check, the smallest graph to trace.
    pose_only = select_heads(tiny_model, ("pose",))
    forward = tf.function(
        lambda x: pose_only(x)["pose"], input_signature=[tf.TensorSpec([1, None, None, 2])]
    )
    assert forward(tf.zeros([1, 64, 64, 2])).shape == (1, 6)
    with pytest.raises(tf.errors.InvalidArgumentError, match="multiples of 32"):
        forward(tf.zeros([1, 64, 80, 2]))


def test_wrong_channel_count_raises(tiny_model):
    # Keras' own input_spec check fires first; its message names both shapes.
    with pytest.raises(
        ValueError, match=r"expected shape=\(None, None, None, 2\), found shape=\(1, 64, 64, 3\)"
    ):
        tiny_model(tf.zeros([1, 64, 64, 3]))


def test_flow_upsampling_doubles_constant_flow():
    flow = tf.keras.Input(shape=(None, None, 2))
    model = tf.keras.Model(flow, layers.upsample_flow2x(flow, "up"))
    constant = tf.ones([1, 4, 6, 2]) * tf.constant([1.5, -0.25])
    np.testing.assert_allclose(
        model(constant).numpy(), np.broadcast_to([3.0, -0.5], (1, 8, 12, 2)), atol=1e-6
    )


def test_cost_volume_and_warp_layers_call_the_core_functions():
    f1 = tf.random.stateless_uniform([1, 8, 8, 4], seed=[1, 2])
    f2 = tf.random.stateless_uniform([1, 8, 8, 4], seed=[3, 4])
    cost = layers.CostVolume(2)([f1, f2])
    np.testing.assert_allclose(cost.numpy(), correlation.cost_volume(f1, f2, 2).numpy())
    # The XLA-compiled form computes the same values (up to float summation order).
    np.testing.assert_allclose(
        layers.CostVolume(2, use_xla=True)([f1, f2]).numpy(), cost.numpy(), rtol=1e-5
    )
    # Zero displacement channel, (dy + d) * (2d + 1) + (dx + d) = 12, is the channel mean of f1 *
    # f2.
    np.testing.assert_allclose(
        cost.numpy()[..., 12], np.mean(f1.numpy() * f2.numpy(), axis=-1), rtol=1e-6
    )
    # An integer flow of one pixel right: out(y, x) = f2(y, x + 1).
    shift = tf.ones([1, 8, 8, 2]) * tf.constant([1.0, 0.0])
    warped = layers.WarpByFlow()([f2, shift]).numpy()
    np.testing.assert_allclose(warped[:, :, :-1], f2.numpy()[:, :, 1:], atol=1e-5)


def test_flop_count_of_one_convolution_is_exact():
    image = tf.keras.Input(shape=(None, None, 2))
    model = tf.keras.Model(
        image, tf.keras.layers.Conv2D(16, 3, padding="same", use_bias=False)(image)
    )
    flops = count_flops(model, 32, 64)
    assert flops["by_kind"] == {"conv": 2 * 32 * 64 * 16 * 3 * 3 * 2}


def test_flop_count_of_one_warp_follows_its_rule():
    features = tf.keras.Input(shape=(None, None, 3))
    flow = tf.keras.Input(shape=(None, None, 2))
    model = tf.keras.Model([features, flow], layers.WarpByFlow()([features, flow]))

    @tf.function
    def forward(x, f):
        return model([x, f])

    graph = forward.get_concrete_function(
        tf.TensorSpec([1, 16, 32, 3]), tf.TensorSpec([1, 16, 32, 2])
    ).graph
    calls = [
        op
        for op in graph.get_operations()
        if op.type in ("PartitionedCall", "StatefulPartitionedCall")
    ]
    assert [stats._call_flops(op) for op in calls] == [("warp", 16 * 32 * (9 * 3 + 30))]


def test_plain_cost_volumes_context_restores_xla(tiny_model):
    cost_layers = [l for l in tiny_model.submodules if isinstance(l, layers.CostVolume)]
    assert len(cost_layers) == NUM_LEVELS and all(l.use_xla for l in cost_layers)
    with layers.plain_cost_volumes(tiny_model):
        assert not any(l.use_xla for l in cost_layers)
    assert all(l.use_xla for l in cost_layers)


def test_flop_count_includes_the_cost_volumes(tiny_flops):
    config = DFPNetConfig.tiny()
    flops = tiny_flops
    # Each cost volume: (2d + 1)^2 products per pixel and channel, and the channel means over them.
    cost = sum(
        config.cost_volume_channels * (64 // 2**l) ** 2 * config.encoder_widths[l - 1]
        for l in range(1, NUM_LEVELS + 1)
    )
    assert flops["by_kind"]["reduction"] >= cost
    assert flops["by_part"]["flow_head"] >= 2 * cost
    assert flops["total"] == sum(flops["by_kind"].values()) == sum(flops["by_part"].values())
    # One warp per level below the coarsest, on the I_t+1 features of that level.
    assert flops["by_kind"]["warp"] == sum(
        (64 // 2**l) ** 2 * (9 * config.encoder_widths[l - 1] + 30) for l in range(1, NUM_LEVELS)
    )
    assert flops["by_kind"]["conv"] > 0.5 * flops["total"]


@pytest.mark.slow
def test_summary_cli_json(tiny_model):
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2")
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfpnet_tf.model.summary",
            "--height=64",
            "--width=96",
            "--json",
            "--tiny",
        ],
        capture_output=True,
        text=True,
        check=True,
        env=env,
        timeout=120,
    )
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["total_params"] == sum(summary["params_by_part"].values())
    assert summary["total_params"] == tiny_model.count_params()
    assert set(summary["params_by_part"]) == {
        "encoder",
        "depth_head",
        "flow_head",
        "pose_head",
        "other",
    }
    assert summary["flops"] == sum(summary["flops_by_part"].values()) > 0
    assert summary["input_shape"] == [1, 64, 96, 2]


@pytest.mark.slow
def test_same_weights_run_at_192x608_and_608x192(tiny_model):
    for height, width in [(192, 608), (608, 192)]:
        out = tiny_model(_pair(1, height, width), training=False)
        for key, shape in _expected_shapes(1, height, width).items():
            assert tuple(out[key].shape) == shape, (height, width, key)


def test_encoder_parameters_match_the_analytic_count():
    # Per level: 3 bias-free 3x3 convolutions, each followed by GroupNorm (gamma and beta per
    # channel).
    for config in (DFPNetConfig.tiny(), DFPNetConfig()):
        expected, channels_in = 0, 1
        for width in config.encoder_widths:
            for _ in range(3):
                expected += 9 * channels_in * width + 2 * width
                channels_in = width
        assert build_encoder(config).count_params() == expected


def test_every_weight_gets_a_gradient(tiny_model):
    x = _pair(1, 64, 64, seed=11)
    with tf.GradientTape() as tape:
        out = tiny_model(x, training=True)
        loss = sum(tf.reduce_mean(tf.abs(value)) for value in out.values())
    grads = tape.gradient(loss, tiny_model.trainable_variables)
    missing = [v.name for v, g in zip(tiny_model.trainable_variables, grads) if g is None]
    assert not missing
    assert all(np.isfinite(g.numpy()).all() for g in grads)


def test_xla_cost_volume_training_off_compiles_the_cost_volume_only_in_inference_graphs():
    config = dataclasses.replace(DFPNetConfig.tiny(), xla_cost_volume_training=False)
    flow_only = select_heads(build_dfpnet(config), ("flow",))
    x = _pair(1, 64, 64, seed=13)

    def compiled_cost_volumes(training):
        graph = (
            tf.function(lambda: flow_only(x, training=training)["flow"])
            .get_concrete_function()
            .graph
        )
        calls = [
            op
            for op in graph.get_operations()
            if op.type in ("PartitionedCall", "StatefulPartitionedCall")
        ]
        return sum("cost_volume" in op.get_attr("f").name for op in calls)

    assert compiled_cost_volumes(False) == NUM_LEVELS
    assert compiled_cost_volumes(True) == 0


def test_training_compiles_the_cost_volume_kernels_of_every_level_by_default():
    flow_only = select_heads(build_dfpnet(DFPNetConfig.tiny()), ("flow",))
    x = _pair(1, 64, 64, seed=13)
    graph = tf.function(lambda: flow_only(x, training=True)["flow"]).get_concrete_function().graph
    names = [
        op.get_attr("f").name
        for op in graph.get_operations()
        if op.type in ("PartitionedCall", "StatefulPartitionedCall")
    ]
    assert sum("_correlate" in name for name in names) == NUM_LEVELS, names


def test_mixed_bfloat16_model_computes_in_bfloat16_and_predicts_in_float32():
    """`build_dfpnet(precision="mixed_bfloat16")`: the convolutions compute in bfloat16, the
    variables and every output are float32 (layers.FLOAT32 on the prediction paths), the global
    policy is restored, and with the same weights the predictions stay within bfloat16 rounding of
    the float32 model's."""
    config = DFPNetConfig.tiny()
    exact_model = build_dfpnet(config)
    mixed_model = build_dfpnet(config, precision="mixed_bfloat16")
    assert tf.keras.mixed_precision.global_policy().name == "float32"
    mixed_model.set_weights(exact_model.get_weights())
    convs = [layer for layer in mixed_model.submodules if isinstance(layer, tf.keras.layers.Conv2D)]
    assert sum(layer.compute_dtype == "bfloat16" for layer in convs) > len(convs) // 2
    float32_kinds = (
        layers.CostVolume,
        layers.WarpByFlow,
        layers.GroupNorm,
        layers.BoundedDisparity,
    )
    assert all(
        layer.compute_dtype == "float32"
        for layer in mixed_model.submodules
        if isinstance(layer, float32_kinds)
    )
    assert {v.dtype.name for v in mixed_model.variables} == {"float32"}
    frames = np.random.default_rng(0).random((1, 64, 96, 2)).astype(np.float32)
    exact, mixed = exact_model(frames, training=False), mixed_model(frames, training=False)
    assert {value.dtype.name for value in mixed.values()} == {"float32"}
    # The mean difference relative to the mean magnitude: measured at random initialisation (four
    # initialisations) 0.1-0.3 % for depth, 0.3-0.7 % for occlusion, 1.6-2.5 % for pose and 1.9-4.7
    # % for the flow, whose untrained values are small and carry the rounding of every residual
    # update.
    for key in ("depth", "flow", "pose", "occlusion"):
        a, b = exact[key].numpy(), mixed[key].numpy()
        relative = float(np.abs(a - b).mean() / np.abs(a).mean())
        assert 0.0 < relative <= 0.1, (
            key,
            relative,
        )  # > 0: the convolutions really ran in bfloat16


def test_group_norm_stays_accurate_on_a_full_resolution_map_off_zero():
    """The depth head's full-resolution block normalises 16 channels of 192x608: 233,472 values per
    group. Per-channel moments over H and W, combined per group, stay within 3e-5 of float64 there
    (grouped moments over the axes 1, 2 and 4 were 1.7e-4 off on this map)."""
    from dfpnet_tf.model.layers import GroupNorm  # pylint: disable=import-outside-toplevel

    rng = np.random.default_rng(5)
    x = rng.normal(3.0, 1.0, size=(1, 192, 608, 16)).astype(np.float32)
    layer = GroupNorm(groups=8)
    layer.build(x.shape)
    gamma = rng.uniform(0.5, 2.0, 16).astype(np.float32)
    beta = rng.normal(size=16).astype(np.float32)
    layer.set_weights([gamma, beta])
    grouped = x.astype(np.float64).reshape(1, 192, 608, 8, 2)
    mean = grouped.mean(axis=(1, 2, 4), keepdims=True)
    variance = grouped.var(axis=(1, 2, 4), keepdims=True)
    expected = ((grouped - mean) / np.sqrt(variance + layer.epsilon)).reshape(
        x.shape
    ) * gamma + beta
    np.testing.assert_allclose(layer(tf.constant(x)).numpy(), expected, rtol=0, atol=3e-5)


@pytest.mark.parametrize(
    "shape,groups", [((3, 8, 12, 32), 8), ((2, 5, 7, 16), 4), ((1, 4, 4, 8), 8)]
)
def test_group_norm_equals_keras_group_normalization(shape, groups):
    from dfpnet_tf.model.layers import GroupNorm  # pylint: disable=import-outside-toplevel

    rng = np.random.default_rng(3)
    x = tf.constant(rng.normal(1.0, 3.0, size=shape).astype(np.float32))
    ours, keras = GroupNorm(groups=groups), tf.keras.layers.GroupNormalization(groups=groups)
    weights = [
        rng.uniform(0.5, 2.0, shape[-1]).astype(np.float32),
        rng.normal(size=shape[-1]).astype(np.float32),
    ]
    for layer in (ours, keras):
        layer.build(x.shape)
        layer.set_weights(weights)
    np.testing.assert_allclose(ours(x).numpy(), keras(x).numpy(), rtol=0, atol=1e-5)
    with tf.GradientTape(persistent=True) as tape:
        tape.watch(x)
        losses = [tf.reduce_sum(tf.square(layer(x)) * x) for layer in (ours, keras)]
    for a, b in zip(
        tape.gradient(losses[0], [x, *ours.trainable_weights]),
        tape.gradient(losses[1], [x, *keras.trainable_weights]),
    ):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-4, atol=1e-3)
    # Same variables under the same names, so checkpoints of either layer restore into the other.
    assert [v.name for v in ours.weights] == [
        v.name.replace("group_normalization", "group_norm") for v in keras.weights
    ]
