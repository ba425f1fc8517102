"""Augmentation and decoding: K and flow stay right under resize/flip/rotation; photometric sharing;
decoders.

The geometry oracle: a known 3D point X is drawn as a Gaussian blob at its projection K X. After any
transform, the blob's intensity centroid must sit at K' X', where K' is the K the pipeline reports
and X' the point in the transformed camera (mirror: (-X, Y, Z); quarter turn k counter-clockwise:
the camera rolls, X' = (Y, -X, Z) per turn), derived here independently of the code under test.
"""

import os

import cv2
import numpy as np
import pytest
import tensorflow as tf
from support import fixtures as fx

from data_pipeline import DataConfig, augment, build_dataset, decode, records
from dfpnet_tf import formats

_POINT = np.array([0.6, -0.3, 4.0])
_K = np.array([[80.0, 0.0, 78.3], [0.0, 75.0, 46.1], [0.0, 0.0, 1.0]])


def _project(K, X):
    p = K @ X
    return p[:2] / p[2]


def _blob(hw, center, sigma=2.0):
    y, x = np.mgrid[: hw[0], : hw[1]]
    return np.exp(-((x - center[0]) ** 2 + (y - center[1]) ** 2) / (2 * sigma**2))


def _centroid(image):
    image = np.asarray(image, np.float64)
    image = np.clip(image - np.median(image), 0, None)
    y, x = np.mgrid[: image.shape[0], : image.shape[1]]
    return np.array([(x * image).sum(), (y * image).sum()]) / image.sum()


def _transform_point(X, flip, k):
    X = np.array([-X[0], X[1], X[2]]) if flip else np.array(X)
    for _ in range(k):
        X = np.array([X[1], -X[0], X[2]])
    return X


def _element(hw=(96, 160), flow=(3.0, -2.0)):
    """A pair whose frame t has the blob at K X and frame t+1 has it moved by `flow`, with that flow
    as GT."""
    c = _project(_K, _POINT)
    rgb_t = np.repeat(_blob(hw, c)[..., None], 3, -1)
    rgb_t1 = np.repeat(_blob(hw, c + np.array(flow))[..., None], 3, -1)
    return {
        "rgb": tf.constant(np.concatenate([rgb_t, rgb_t1], -1) * 0.8 + 0.1, tf.float32),
        "K": tf.constant(_K, tf.float32),
        "flow_gt": tf.constant(np.broadcast_to(np.array(flow, np.float32), hw + (2,)).copy()),
        "depth_gt": tf.constant(np.full(hw + (1,), _POINT[2], np.float32)),
    }


@pytest.mark.parametrize("flip", [False, True])
@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_projected_point_follows_K_under_resize_flip_rotation(flip, k):
    element = augment.resize(_element(), 64, 96)
    if flip:
        element = augment.flip_horizontal(element)
    batch = augment.rotate_quarter_turns(
        {key: v[None] for key, v in element.items()}, tf.constant(k)
    )
    image = batch["rgb"][0].numpy()
    assert image.shape[:2] == ((96, 64) if k % 2 else (64, 96))
    K_out = batch["K"][0].numpy()
    expected = _project(K_out, _transform_point(_POINT, flip, k))
    np.testing.assert_allclose(_centroid(image[..., 0]), expected, atol=0.05)
    # Flow GT must match the blob's measured displacement between the two frames.
    moved = _centroid(image[..., 3]) - _centroid(image[..., 0])
    c = np.round(expected).astype(int)
    np.testing.assert_allclose(batch["flow_gt"][0, c[1], c[0]].numpy(), moved, atol=0.05)


def test_bottom_crop_keeps_K_and_cuts_rows():
    element = augment.crop_bottom(_element(), 0.25)
    assert element["rgb"].shape[:2] == (72, 160) and element["flow_gt"].shape[:2] == (72, 160)
    np.testing.assert_allclose(element["K"].numpy(), _K)
    np.testing.assert_allclose(
        _centroid(element["rgb"][..., 0].numpy()), _project(_K, _POINT), atol=0.02
    )


def test_photometric_shares_parameters_between_frames_and_is_stateless():
    rng = np.random.default_rng(0)
    frame = rng.uniform(0.2, 0.8, (32, 32, 3)).astype(np.float32)
    element = {
        "rgb": tf.constant(np.concatenate([frame, frame], -1)),
        "K": tf.constant(_K, tf.float32),
    }
    args = dict(prob=1.0, brightness=0.2, contrast=0.2, saturation=0.2, hue=0.1)
    out = augment.photometric(element, tf.constant([3, 4]), **args)["rgb"].numpy()
    np.testing.assert_array_equal(out[..., :3], out[..., 3:])
    assert np.abs(out[..., :3] - frame).max() > 0.01
    again = augment.photometric(element, tf.constant([3, 4]), **args)["rgb"].numpy()
    other = augment.photometric(element, tf.constant([3, 5]), **args)["rgb"].numpy()
    np.testing.assert_array_equal(out, again)
    assert np.abs(out - other).max() > 1e-3
    unchanged = augment.photometric(element, tf.constant([3, 4]), **{**args, "prob": 0.0})[
        "rgb"
    ].numpy()
    np.testing.assert_array_equal(unchanged[..., :3], frame)


def test_grayscale_is_itu601_of_the_augmented_rgb():
    rng = np.random.default_rng(1)
    rgb = rng.uniform(0, 1, (16, 16, 6)).astype(np.float32)
    out = augment.to_network_input({"rgb": tf.constant(rgb), "K": tf.constant(_K, tf.float32)})
    expected = np.stack(
        [
            cv2.cvtColor(rgb[..., :3], cv2.COLOR_RGB2GRAY),
            cv2.cvtColor(rgb[..., 3:], cv2.COLOR_RGB2GRAY),
        ],
        -1,
    )
    np.testing.assert_allclose(out["image"].numpy(), expected, atol=1e-3)


def test_random_rotation_draws_every_quarter_turn_uniformly():
    batch = {"rgb": tf.zeros([1, 64, 96, 6]), "K": tf.constant(_K[None], tf.float32)}
    shapes = [
        augment.random_rotation(batch, tf.constant([7, i]), 0.75)["K"][0, 0, 2].numpy()
        for i in range(200)
    ]
    counts = {value: shapes.count(value) for value in set(shapes)}
    assert len(counts) == 4 and min(counts.values()) > 30


@pytest.mark.slow
def test_pipeline_K_matches_blob_for_every_augmented_element(tmp_path):
    """End to end: whatever flip and rotation each batch got, the K it carries projects X onto the
    blob."""
    hw = (96, 160)
    drive = fx.make_kitti_raw(str(tmp_path), drives=(("2011_09_26", "0001", 2),), hw=hw)[0]
    image = (np.repeat(_blob(hw, _project(_K, _POINT))[..., None], 3, -1) * 200 + 20).astype(
        np.uint8
    )
    for n in range(2):
        fx.write_png(os.path.join(drive, "image_02", "data", f"{n:010d}.png"), image)
    fx.write_kitti_raw_calib(
        os.path.join(str(tmp_path), "2011_09_26", "calib_cam_to_cam.txt"), K=_K
    )
    config = DataConfig(
        dataset="kitti_raw", data_dir=str(tmp_path), height=64, width=96, photometric_prob=0.0
    )
    dataset, pairs = build_dataset(config, batch_size=1, seed=5)
    seen = set()
    for batch in dataset.take(24):
        K_out, gray = batch["K"][0].numpy(), batch["image"][0, ..., 0].numpy()
        errors = {
            (f, k): np.abs(_project(K_out, _transform_point(_POINT, f, k)) - _centroid(gray)).max()
            for f in (False, True)
            for k in range(4)
            if (gray.shape[0] == 96) == (k % 2 == 1)
        }
        best = min(errors, key=errors.get)
        assert errors[best] < 0.06, errors
        seen.add(best)
    assert pairs == 1 and len(seen) >= 5  # flips and rotations really happened


def test_decoders_match_the_formats_readers(tmp_path):
    rng = np.random.default_rng(2)
    flow = rng.uniform(-20, 20, (8, 12, 2)).astype(np.float32)
    valid = rng.uniform(size=(8, 12)) > 0.3
    formats.write_kitti_flow_png(str(tmp_path / "f.png"), flow, valid)
    formats.write_flo(str(tmp_path / "f.flo"), flow)
    depth = rng.uniform(1, 80, (8, 12)).astype(np.float32)
    formats.write_depth_png(str(tmp_path / "d.png"), depth)
    hw = tf.constant([8, 12])
    got_flow, got_valid = decode.read_flow(
        tf.constant(str(tmp_path / "f.png")), tf.constant(""), hw, records.FLOW_KITTI_PNG
    )
    ref_flow, ref_valid = formats.read_kitti_flow_png(str(tmp_path / "f.png"))
    np.testing.assert_array_equal(got_flow.numpy(), ref_flow)
    np.testing.assert_array_equal(got_valid.numpy()[..., 0], ref_valid)
    got_flo, flo_valid = decode.read_flow(
        tf.constant(str(tmp_path / "f.flo")), tf.constant(""), hw, records.FLOW_FLO
    )
    np.testing.assert_array_equal(got_flo.numpy(), formats.read_flo(str(tmp_path / "f.flo")))
    assert flo_valid.numpy().min() == 1.0
    got_depth = decode.read_depth(
        tf.constant(str(tmp_path / "d.png")), tf.constant(0.0), hw, records.DEPTH_KITTI_PNG
    )
    np.testing.assert_array_equal(
        got_depth.numpy()[..., 0], formats.read_depth_png(str(tmp_path / "d.png"))
    )
    none_flow, none_valid = decode.read_flow(tf.constant(""), tf.constant(""), hw, records.FLOW_FLO)
    assert none_flow.shape == (8, 12, 2) and none_valid.numpy().max() == 0.0


def test_cityscapes_disparity_decodes_to_baseline_fx_over_d(tmp_path):
    raw = np.array([[0, 1, 257, 1 + 256 * 10]], np.uint16)
    fx.write_png(str(tmp_path / "disp.png"), raw)
    depth = decode.read_depth(
        tf.constant(str(tmp_path / "disp.png")),
        tf.constant(0.2 * 2000.0),
        tf.constant([1, 4]),
        records.DEPTH_CITYSCAPES_DISPARITY,
    )
    np.testing.assert_allclose(depth.numpy()[0, :, 0], [0.0, 0.0, 400.0, 40.0], rtol=1e-6)


def test_fused_photometric_matches_tf_image_adjust_ops():
    rng = np.random.default_rng(3)
    frame = rng.uniform(0.1, 0.9, (24, 20, 3)).astype(np.float32)
    element = {
        "rgb": tf.constant(np.concatenate([frame, frame[::-1]], -1)),
        "K": tf.constant(_K, tf.float32),
    }
    seed = tf.constant([9, 1])
    out = augment.photometric(element, seed, 1.0, 0.2, 0.2, 0.2, 0.1)["rgb"].numpy()
    u = tf.random.stateless_uniform([5], seed=seed).numpy()
    for frame_index, reference in enumerate([frame, frame[::-1]]):
        x = np.clip(reference * (1 + 0.2 * (2 * u[1] - 1)), 0, 1)
        x = np.clip(tf.image.adjust_contrast(x, 1 + 0.2 * (2 * u[2] - 1)).numpy(), 0, 1)
        x = tf.image.adjust_saturation(x, 1 + 0.2 * (2 * u[3] - 1))
        x = np.clip(tf.image.adjust_hue(x, 0.1 * (2 * u[4] - 1)).numpy(), 0, 1)
        np.testing.assert_allclose(out[..., 3 * frame_index : 3 * frame_index + 3], x, atol=2e-5)
