"""Tests of dfpnet_tf.export.tflite: conversion per signature, quantisation, agreement with the
SavedModel."""

import os

import numpy as np
import pytest
import tensorflow as tf

from dfpnet_tf.export import savedmodel, tflite
from dfpnet_tf.model import DFPNetConfig, build_dfpnet

# The tests convert at 64x128 (a multiple of 32) to stay fast; the CLI's default is 192x608.
HEIGHT, WIDTH = 64, 128


def test_synthetic_frame_pairs_are_textured_deterministic_and_moving():
    pairs = tflite.synthetic_frame_pairs(3, HEIGHT, WIDTH, seed=5)
    again = tflite.synthetic_frame_pairs(3, HEIGHT, WIDTH, seed=5)
    assert len(pairs) == 3
    for (a, b), (c, d) in zip(pairs, again):
        assert a.shape == b.shape == (1, HEIGHT, WIDTH, 3) and a.dtype == np.uint8
        np.testing.assert_array_equal(a, c)
        np.testing.assert_array_equal(b, d)
        assert a.min() == 0 and a.max() >= 254  # stretched to the full range
        assert (
            np.abs(np.diff(a.astype(np.float32), axis=2)).mean() > 1.0
        )  # texture, not a flat frame
        assert not np.array_equal(a, b)  # the second frame moved


def test_agreement_statistics_are_exact_on_a_known_difference():
    reference = {"flow": np.full((1, 2, 2, 2), 4.0)}
    candidate = {"flow": np.full((1, 2, 2, 2), 4.0)}
    candidate["flow"][0, 0, 0, 0] = 6.0
    stats = tflite.agreement(reference, candidate)["flow"]
    assert stats["max_abs"] == 2.0 and stats["mean_abs"] == 2.0 / 8 and stats["scale"] == 4.0
    assert stats["max_rel"] == 0.5 and stats["mean_rel"] == 2.0 / 8 / 4.0
    with pytest.raises(ValueError, match="shapes differ"):
        tflite.agreement(reference, {"flow": np.zeros((1, 2, 2, 1))})


def test_bad_quantize_and_filenames():
    assert tflite.tflite_filename("depth") == "depth.tflite"
    assert tflite.tflite_filename("flow", "int8") == "flow.int8.tflite"
    with pytest.raises(ValueError, match="quantize must be one of"):
        tflite.tflite_filename("flow", "float16")


@pytest.fixture(scope="module")
def tiny_model_seed():
    """The seed of conftest's `tiny_model`, the model `exported` exports."""
    return 1


@pytest.fixture(scope="module")
def exported(tmp_path_factory, tiny_model):
    model_dir = str(tmp_path_factory.mktemp("export"))
    serving = savedmodel.export_saved_model(tiny_model, DFPNetConfig.tiny(), model_dir)
    return serving, savedmodel.load_serving_model(model_dir, required=savedmodel.SIGNATURES)


@pytest.fixture(scope="module")
def pose_float32(exported):
    serving, _ = exported
    return tflite.convert(serving, "pose", HEIGHT, WIDTH)


@pytest.mark.slow
def test_float32_tflite_matches_the_saved_model(exported):
    serving, loaded = exported
    # serving_default holds every op kind of the three task signatures (the flow warp's gathers
    # included).
    flatbuffer = tflite.convert(serving, "serving_default", HEIGHT, WIDTH)
    runner = tflite.load_tflite(flatbuffer)
    details = runner.get_input_details()
    assert set(details) == {"image_t", "image_t1"}
    assert (
        list(details["image_t"]["shape"]) == [1, HEIGHT, WIDTH, 3]
        and details["image_t"]["dtype"] == np.uint8
    )
    pairs = tflite.synthetic_frame_pairs(2, HEIGHT, WIDTH, seed=9)
    ok, report = tflite.check_against_saved_model(
        loaded, flatbuffer, "serving_default", "none", pairs
    )
    assert set(report) == {"depth", "flow", "occlusion", "pose"}
    assert ok, report


@pytest.mark.slow
def test_the_check_fails_for_a_model_of_other_weights(exported, pose_float32):
    serving, loaded = exported
    ok, _ = tflite.check_against_saved_model(loaded, pose_float32, "pose", "none")
    assert ok
    # The last dense layer's bias: GroupNorm would normalise a scaled convolution kernel away.
    bias = serving.model.get_layer("pose_head").get_layer("l1_pose").bias
    original = bias.numpy()
    try:
        bias.assign(
            original + 0.1
        )  # times pose_scale 0.01: 1e-3 on every pose entry, 10x the bound
        ok, report = tflite.check_against_saved_model(
            loaded, tflite.convert(serving, "pose", HEIGHT, WIDTH), "pose"
        )
    finally:
        bias.assign(original)
    assert not ok, report


@pytest.mark.slow
@pytest.mark.parametrize("quantize", ["dynamic", "int8"])
def test_quantized_pose_tflite_is_smaller_and_within_its_sanity_bounds(
    exported, pose_float32, quantize, tmp_path
):
    serving, loaded = exported
    paths = tflite.export_tflite(serving, str(tmp_path), ["pose"], quantize, HEIGHT, WIDTH)
    assert paths["pose"].endswith(f"pose.{quantize}.tflite")
    ok, report = tflite.check_against_saved_model(loaded, paths["pose"], "pose", quantize)
    assert ok, report
    assert report["pose"]["value"] > 0.0  # quantisation did change something
    assert os.path.getsize(paths["pose"]) < len(pose_float32)


def _guarded_function(height, width):
    """A small serving-like function whose int8 model has the `x - x` of `tf.math.is_finite` (the
    flow warp's non-finite guard): uint8 inputs to a field spanning about 8 units, guarded, plus the
    second frame."""

    specs = [tf.TensorSpec([1, height, width, 3], tf.uint8, name=n) for n in savedmodel.INPUT_NAMES]

    @tf.function(input_signature=specs)
    def guarded(image_t, image_t1):
        field = tf.cast(image_t, tf.float32) / 32.0 - 4.0
        field = tf.where(tf.math.is_finite(field), field, tf.zeros_like(field))
        return {"flow": field[..., :2] + tf.cast(image_t1, tf.float32)[..., :2] / 255.0}

    return guarded


def _int8_without_repair(function, pairs):
    converter = tf.lite.TFLiteConverter.from_concrete_functions(
        [function.get_concrete_function()], tf.Module()
    )
    converter.optimizations = [tf.lite.Optimize.DEFAULT]
    converter.representative_dataset = lambda: ({"image_t": a, "image_t1": b} for a, b in pairs)
    converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
    return converter.convert()


def test_the_is_finite_subtraction_aborts_int8_tflite_and_the_repair_is_exact():
    pairs = tflite.synthetic_frame_pairs(4, 32, 32, seed=3)
    function = _guarded_function(32, 32)
    raw = _int8_without_repair(function, pairs)
    # The bug: the converter's x - x gets a [0, 0] range, which TFLite's SUB kernel aborts on.
    with pytest.raises(ValueError, match=r"1 int8 SUB op\(s\).*IsFinite"):
        tflite.check_int8_sub_kernels(raw)
    with pytest.raises(RuntimeError, match="died with signal SIGABRT"):
        tflite.run_in_subprocess(raw, pairs[:1])
    repaired, count = tflite.repair_self_differences(raw)
    assert count == 1
    tflite.check_int8_sub_kernels(repaired)
    assert tflite.repair_self_differences(repaired)[1] == 1  # idempotent: same op, already valid
    outputs = tflite.run_in_subprocess(repaired, pairs[:2])
    for (image_t, image_t1), output in zip(pairs[:2], outputs):
        expected = function(tf.constant(image_t), tf.constant(image_t1))["flow"].numpy()
        # Only int8 rounding separates the two: the output spans about 9 units over 255 levels
        # (0.035 a step) and the largest gap measured on these pairs is 0.050; a guard that zeroed x
        # would be off by up to 4.
        np.testing.assert_allclose(output["flow"], expected, atol=0.1)


def test_repair_leaves_float_models_alone_and_the_runner_reports_bad_input(tmp_path):
    flatbuffer = tf.lite.TFLiteConverter.from_concrete_functions(
        [_guarded_function(32, 32).get_concrete_function()], tf.Module()
    ).convert()
    assert tflite.repair_self_differences(flatbuffer) == (
        flatbuffer,
        0,
    )  # float32 SUB: nothing to repair
    tflite.check_int8_sub_kernels(flatbuffer)
    with pytest.raises(ValueError, match="at least one"):
        tflite.run_in_subprocess(flatbuffer, [])
    with pytest.raises(FileNotFoundError, match="no TFLite model"):
        tflite.run_in_subprocess(
            str(tmp_path / "missing.tflite"), tflite.synthetic_frame_pairs(1, 32, 32)
        )


@pytest.mark.long(minutes=5.7)
@pytest.mark.slow
@pytest.mark.parametrize("config_name", ["tiny", "default"])
def test_int8_serving_default_runs_in_a_subprocess_and_agrees_with_the_serving_graph(config_name):
    # Both aborted in the TFLite interpreter before the x - x repair (issue 8): run isolated, so a
    # regression fails this test with the signal instead of killing pytest.
    config = DFPNetConfig.tiny() if config_name == "tiny" else DFPNetConfig()
    tf.keras.utils.set_random_seed(0)
    serving = savedmodel.DFPNetServing(build_dfpnet(config))
    flatbuffer = tflite.convert(serving, "serving_default", HEIGHT, WIDTH, "int8")
    # The guards of the four feature warps (levels 4..1); unrepaired, their multipliers were 3.5-7.9
    # here.
    assert tflite.repair_self_differences(flatbuffer)[1] == 4
    reference = serving.function(
        "serving_default", (1, HEIGHT, WIDTH, 3)
    )  # the graph the SavedModel stores
    pairs = tflite.synthetic_frame_pairs(2, HEIGHT, WIDTH, seed=9)
    ok, report = tflite.check_against_saved_model(
        reference, flatbuffer, "serving_default", "int8", pairs, isolated=True
    )
    assert set(report) == {"depth", "flow", "occlusion", "pose"}
    assert ok, report
    assert all(entry["value"] > 0.0 for entry in report.values())  # really quantised
