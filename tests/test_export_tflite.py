"""Tests of dfpnet_tf.export.tflite: conversion per signature, quantisation, agreement with the SavedModel."""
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
        assert np.abs(np.diff(a.astype(np.float32), axis=2)).mean() > 1.0  # texture, not a flat frame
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
def exported(tmp_path_factory):
    tf.keras.utils.set_random_seed(1)
    model_dir = str(tmp_path_factory.mktemp("export"))
    serving = savedmodel.export_saved_model(build_dfpnet(DFPNetConfig.tiny()), DFPNetConfig.tiny(), model_dir)
    return serving, savedmodel.load_serving_model(model_dir, required=savedmodel.SIGNATURES)


@pytest.fixture(scope="module")
def pose_float32(exported):
    serving, _ = exported
    return tflite.convert(serving, "pose", HEIGHT, WIDTH)


@pytest.mark.slow
def test_float32_tflite_matches_the_saved_model(exported):
    serving, loaded = exported
    # serving_default holds every op kind of the three task signatures (the flow warp's gathers included).
    flatbuffer = tflite.convert(serving, "serving_default", HEIGHT, WIDTH)
    runner = tflite.load_tflite(flatbuffer)
    details = runner.get_input_details()
    assert set(details) == {"image_t", "image_t1"}
    assert list(details["image_t"]["shape"]) == [1, HEIGHT, WIDTH, 3] and details["image_t"]["dtype"] == np.uint8
    pairs = tflite.synthetic_frame_pairs(2, HEIGHT, WIDTH, seed=9)
    ok, report = tflite.check_against_saved_model(loaded, flatbuffer, "serving_default", "none", pairs)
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
        bias.assign(original + 0.1)  # times pose_scale 0.01: 1e-3 on every pose entry, 10x the bound
        ok, report = tflite.check_against_saved_model(loaded, tflite.convert(serving, "pose", HEIGHT, WIDTH), "pose")
    finally:
        bias.assign(original)
    assert not ok, report


@pytest.mark.slow
@pytest.mark.parametrize("quantize", ["dynamic", "int8"])
def test_quantized_pose_tflite_is_smaller_and_within_its_sanity_bounds(exported, pose_float32, quantize, tmp_path):
    serving, loaded = exported
    paths = tflite.export_tflite(serving, str(tmp_path), ["pose"], quantize, HEIGHT, WIDTH)
    assert paths["pose"].endswith(f"pose.{quantize}.tflite")
    ok, report = tflite.check_against_saved_model(loaded, paths["pose"], "pose", quantize)
    assert ok, report
    assert report["pose"]["value"] > 0.0  # quantisation did change something
    assert os.path.getsize(paths["pose"]) < len(pose_float32)
