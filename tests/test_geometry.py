"""Exact-answer tests of dfpnet_tf.geometry and dfpnet_tf.sampling, with OpenCV and numpy as
oracles."""

import cv2
import numpy as np
import pytest
import tensorflow as tf

from dfpnet_tf import geometry, losses, sampling

K_NP = np.array([[60.0, 0.0, 31.5], [0.0, 58.0, 23.5], [0.0, 0.0, 1.0]], np.float32)


def random_poses(rng, n, max_angle):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0.0, max_angle, size=(n, 1))
    return np.concatenate([rng.normal(size=(n, 3)), axis * angle], axis=1).astype(np.float32)


def test_pose_round_trip_and_rodrigues_oracle(rng):
    poses = random_poses(rng, 32, 3.0)
    poses[0, 3:] = 0.0  # the identity rotation takes the small-angle branch
    poses[1, 3:] = [1e-6, -2e-6, 0.0]
    mats = geometry.pose_vec_to_mat(poses).numpy()
    for pose, mat in zip(poses, mats):
        rotation, _ = cv2.Rodrigues(pose[3:].astype(np.float64))
        np.testing.assert_allclose(mat[:3, :3], rotation, atol=1e-5)
        np.testing.assert_allclose(mat[:3, 3], pose[:3], atol=1e-6)
        np.testing.assert_array_equal(mat[3], [0, 0, 0, 1])
    back = geometry.mat_to_pose_vec(mats).numpy()
    np.testing.assert_allclose(back, poses, atol=2e-4)


def test_inverse_and_compose(rng):
    mats = geometry.pose_vec_to_mat(random_poses(rng, 8, 1.0))
    product = geometry.compose_pose_mats(mats, geometry.invert_pose_mat(mats)).numpy()
    np.testing.assert_allclose(product, np.tile(np.eye(4), (8, 1, 1)), atol=1e-5)
    a, b = geometry.pose_vec_to_mat(random_poses(rng, 2, 1.0)).numpy()
    point = np.array([0.3, -1.0, 4.0, 1.0])
    ab = geometry.compose_pose_mats(a[None], b[None]).numpy()[0]
    np.testing.assert_allclose(ab @ point, a @ (b @ point), atol=1e-5)


def test_bilinear_sample_matches_cv2_remap(rng):
    image = rng.uniform(size=(1, 24, 32, 3)).astype(np.float32)
    # cv2.remap quantises sample positions to 1/32 pixel (INTER_TAB_SIZE), so the oracle is exact
    # only on that lattice; coordinates are drawn on it to compare the interpolation itself.
    coords = np.round(rng.uniform(0, [31, 23], size=(1, 20, 30, 2)) * 32) / 32
    coords = coords.astype(np.float32)
    values, valid = sampling.bilinear_sample(image, coords)
    expected = cv2.remap(
        image[0],
        coords[0, ..., 0],
        coords[0, ..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    assert values.shape == (1, 20, 30, 3)
    assert np.abs(values.numpy()[0] - expected).max() <= 1e-4
    assert valid.numpy().min() == 1.0


def test_bilinear_sample_flags_outside_samples():
    image = np.ones((2, 4, 5, 1), np.float32)
    coords = np.array([[[[-0.5, 1.0], [4.0, 3.0], [4.01, 1.0], [2.0, 3.5]]]], np.float32).repeat(
        2, 0
    )
    _, valid = sampling.bilinear_sample(image, coords)
    np.testing.assert_array_equal(valid.numpy()[..., 0], [[[0, 1, 0, 0]], [[0, 1, 0, 0]]])


def test_non_finite_coordinates_are_invalid_samples_not_crashes():
    image = np.ones((1, 4, 5, 1), np.float32)
    coords = np.array([[[[np.nan, 1.0], [2.0, np.inf], [1.0, 1.0]]]], np.float32)
    values, valid = sampling.bilinear_sample(image, coords)
    np.testing.assert_array_equal(valid.numpy()[0, 0, :, 0], [0, 0, 1])
    assert np.all(np.isfinite(values.numpy()))
    flow = np.zeros((1, 4, 5, 2), np.float32)
    flow[0, 1, 2] = [np.nan, 0.0]
    warped, valid = sampling.warp_with_flow(image, flow)
    assert valid.numpy()[0, 1, 2, 0] == 0 and valid.numpy().sum() == 19
    assert np.all(np.isfinite(warped.numpy()))


def test_warp_with_flow_convention(rng):
    image = rng.uniform(size=(2, 8, 10, 1)).astype(np.float32)
    flow = np.zeros((2, 8, 10, 2), np.float32)
    flow[..., 0] = 2.0  # u: sample two columns to the right
    flow[..., 1] = -1.0  # v: one row up
    warped, valid = sampling.warp_with_flow(image, flow)
    np.testing.assert_allclose(warped.numpy()[:, 1:, :8], image[:, :-1, 2:], atol=1e-6)
    assert valid.numpy()[:, 0].max() == 0 and valid.numpy()[:, 1:, 8:].max() == 0
    assert valid.numpy()[:, 1:, :8].min() == 1


def test_identity_pose_gives_identity_warp_and_zero_flow(rng):
    depth = rng.uniform(1.0, 50.0, size=(2, 48, 64, 1)).astype(np.float32)
    identity = geometry.pose_vec_to_mat(np.zeros((2, 6), np.float32))
    flow = geometry.rigid_flow(depth, identity, K_NP).numpy()
    assert np.abs(flow).max() < 1e-3
    image = rng.uniform(size=(2, 48, 64, 1)).astype(np.float32)
    coords, z = geometry.source_coords(depth, identity, np.tile(K_NP, (2, 1, 1)))
    warped, valid = sampling.bilinear_sample(image, coords)
    np.testing.assert_allclose(warped.numpy(), image, atol=1e-3)
    np.testing.assert_allclose(z.numpy(), depth, rtol=1e-5)
    assert valid.numpy().mean() > 0.95


def test_fronto_parallel_plane_sideways_translation_gives_constant_flow():
    z, tx = 8.0, 0.4
    depth = np.full((3, 48, 64, 1), z, np.float32)
    pose = np.zeros((3, 6), np.float32)
    pose[:, 0] = tx
    flow = geometry.rigid_flow(depth, geometry.pose_vec_to_mat(pose), K_NP).numpy()
    np.testing.assert_allclose(flow[..., 0], K_NP[0, 0] * tx / z, atol=1e-3)
    np.testing.assert_allclose(flow[..., 1], 0.0, atol=1e-3)


def test_backproject_project_round_trip_dynamic_shapes(rng):
    @tf.function(
        input_signature=[tf.TensorSpec([None, None, None, 1]), tf.TensorSpec([None, 3, 3])]
    )
    def round_trip(depth, K):
        pixels, z = geometry.project(geometry.backproject(depth, K), K)
        return pixels, z

    for batch, h, w in [(1, 32, 64), (3, 64, 32)]:
        depth = rng.uniform(1.0, 30.0, size=(batch, h, w, 1)).astype(np.float32)
        pixels, z = round_trip(depth, np.tile(K_NP, (batch, 1, 1)))
        np.testing.assert_allclose(
            pixels.numpy(), geometry.pixel_grid(batch, h, w).numpy(), atol=2e-3
        )
        np.testing.assert_allclose(z.numpy(), depth, rtol=1e-5)


def test_gradients_through_projection_and_sampling_are_finite(rng):
    image = tf.constant(rng.uniform(size=(2, 32, 48, 1)), tf.float32)
    depth = tf.Variable(rng.uniform(2.0, 20.0, size=(2, 32, 48, 1)), dtype=tf.float32)
    pose = tf.Variable(
        np.concatenate([np.zeros((1, 6)), random_poses(rng, 1, 0.05)]), dtype=tf.float32
    )
    with tf.GradientTape() as tape:
        coords, _ = geometry.source_coords(depth, geometry.pose_vec_to_mat(pose), K_NP)
        warped, valid = sampling.bilinear_sample(image, coords)
        loss = tf.reduce_mean(losses.charbonnier(warped - image) * valid)
    grads = tape.gradient(loss, [depth, pose])
    for grad in grads:
        assert grad is not None and np.all(np.isfinite(grad.numpy()))
    assert np.abs(grads[1].numpy()).sum() > 0


def _project_np(K, point):
    p = K @ point
    return p[:2] / p[2]


def _bright_pixel_image(h, w, x, y):
    image = np.zeros((h, w, 1), np.float32)
    image[y, x] = 1.0
    return image


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_rotate_intrinsics_follows_rot90_pixels(k):
    h, w = 48, 64
    point = np.array([1.5, -0.7, 6.0])
    # Choose the point so that it projects exactly onto a pixel centre.
    x, y = np.round(_project_np(K_NP, point)).astype(int)
    point = np.linalg.inv(K_NP) @ np.array([x, y, 1.0]) * 6.0
    rotated = tf.image.rot90(_bright_pixel_image(h, w, x, y), k).numpy()[..., 0]
    ry, rx = np.unravel_index(np.argmax(rotated), rotated.shape)
    rolled = [
        point,
        [point[1], -point[0], point[2]],
        [-point[0], -point[1], point[2]],
        [-point[1], point[0], point[2]],
    ][k]
    K_rot = geometry.rotate_intrinsics(K_NP, k, h, w).numpy()
    np.testing.assert_allclose(_project_np(K_rot, np.array(rolled)), [rx, ry], atol=1e-4)


def test_rotate_intrinsics_with_tensor_k_on_batch():
    ks = tf.constant([0, 1, 2, 3])
    batched = geometry.rotate_intrinsics(np.tile(K_NP, (4, 1, 1)), 1, 48, 64).numpy()
    for k in range(4):
        np.testing.assert_allclose(
            geometry.rotate_intrinsics(K_NP, ks[k], 48, 64).numpy(),
            geometry.rotate_intrinsics(K_NP, k, 48, 64).numpy(),
        )
    np.testing.assert_allclose(batched[2], geometry.rotate_intrinsics(K_NP, 1, 48, 64).numpy())


def test_flip_intrinsics_projects_mirrored_point_to_flipped_pixel():
    w = 64
    point = np.array([1.2, 0.4, 5.0])
    x, y = _project_np(K_NP, point)
    K_flip = geometry.flip_intrinsics_horizontal(K_NP, w).numpy()
    np.testing.assert_allclose(_project_np(K_flip, point * [-1, 1, 1]), [w - 1 - x, y], atol=1e-4)


def test_crop_intrinsics_follows_crop():
    point = np.array([1.0, 0.5, 5.0])
    x, y = _project_np(K_NP, point)
    K_crop = geometry.crop_intrinsics(K_NP, top=5, left=9).numpy()
    np.testing.assert_allclose(_project_np(K_crop, point), [x - 9, y - 5], atol=1e-5)


def test_resize_intrinsics_follows_tf_image_resize():
    h, w, oh, ow = 48, 64, 32, 96
    # A ramp image whose value is the source x (or y) coordinate: after resizing, the value at a
    # pixel tells which source coordinate it came from, so the projected pixel must carry the
    # original projection.
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    ramp = np.stack([xs, ys], -1)[None]
    resized = tf.image.resize(ramp, [oh, ow], method="bilinear").numpy()[0]
    point = np.array([0.5, 0.3, 7.0])
    x, y = _project_np(K_NP, point)
    K_new = geometry.resize_intrinsics(K_NP, (h, w), (oh, ow)).numpy()
    nx, ny = _project_np(K_new, point)
    sampled, _ = sampling.bilinear_sample(resized[None], np.array([[[[nx, ny]]]], np.float32))
    np.testing.assert_allclose(sampled.numpy().ravel(), [x, y], atol=1e-3)


def test_bad_shapes_name_received_and_expected():
    with pytest.raises(ValueError, match=r"\[B, 6\].*\[2, 5\]"):
        geometry.pose_vec_to_mat(np.zeros((2, 5), np.float32))
    with pytest.raises(ValueError, match=r"\[B, H, W, 1\].*\[2, 4, 4\]"):
        geometry.backproject(np.ones((2, 4, 4), np.float32), K_NP)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, 3\].*\[4, 4\]"):
        geometry.resize_intrinsics(np.eye(4, dtype=np.float32), (4, 4), (8, 8))
    with pytest.raises(ValueError, match=r"\[B, h, w, 2\].*\[1, 4, 4, 3\]"):
        sampling.bilinear_sample(
            np.ones((1, 4, 4, 1), np.float32), np.ones((1, 4, 4, 3), np.float32)
        )
