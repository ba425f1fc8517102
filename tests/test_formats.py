"""Tests for dfpnet_tf.formats: round trips, and byte-level checks against files written directly
with cv2."""

import struct

import cv2
import numpy as np
import pytest

from dfpnet_tf import formats


def test_flo_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    flow = rng.normal(scale=20.0, size=(5, 7, 2)).astype(np.float32)
    path = str(tmp_path / "a.flo")
    formats.write_flo(path, flow)
    back = formats.read_flo(path)
    assert back.shape == (5, 7, 2) and back.dtype == np.float32
    np.testing.assert_array_equal(back, flow)


def test_flo_layout_is_middlebury(tmp_path):
    # Independent oracle: parse the bytes by hand (magic, width, height, interleaved u v row-major).
    flow = np.zeros((2, 3, 2), np.float32)
    flow[1, 2] = (1.5, -2.25)
    path = str(tmp_path / "b.flo")
    formats.write_flo(path, flow)
    raw = open(path, "rb").read()
    magic, width, height = struct.unpack("<fii", raw[:12])
    assert magic == pytest.approx(202021.25) and (width, height) == (3, 2)
    values = np.frombuffer(raw[12:], dtype="<f4").reshape(2, 3, 2)
    np.testing.assert_array_equal(values, flow)


def test_flo_unknown_flow_is_nan_on_read_and_1e10_on_write(tmp_path):
    # Middlebury marks unknown flow with 1e10 (anything above 1e9 in magnitude); the file is written
    # byte by byte.
    values = np.array([[[1.5, -2.0], [1e10, 1e10]], [[-1e10, 0.0], [3.0, 1e9]]], np.float32)
    path = tmp_path / "unknown.flo"
    path.write_bytes(struct.pack("<fii", 202021.25, 2, 2) + values.astype("<f4").tobytes())
    flow = formats.read_flo(str(path))
    np.testing.assert_array_equal(formats.known_flow_mask(flow), [[True, False], [False, True]])
    assert (
        np.isnan(flow[0, 1]).all() and np.isnan(flow[1, 0]).all()
    )  # both channels, though only u is -1e10
    np.testing.assert_array_equal(flow[0, 0], [1.5, -2.0])
    np.testing.assert_array_equal(flow[1, 1], [3.0, 1e9])  # the threshold itself is still known
    out = str(tmp_path / "written.flo")
    formats.write_flo(out, flow)
    written = np.frombuffer(open(out, "rb").read()[12:], dtype="<f4").reshape(2, 2, 2)
    np.testing.assert_array_equal(
        written, [[[1.5, -2.0], [1e10, 1e10]], [[1e10, 1e10], [3.0, 1e9]]]
    )
    np.testing.assert_array_equal(np.isnan(formats.read_flo(out)), np.isnan(flow))
    np.testing.assert_array_equal(
        formats.known_flow_mask(np.array([[[np.inf, 0.0], [-1e9, 1e9]]])), [[False, True]]
    )


def test_obj_map_reader(tmp_path):
    objects = np.array([[0, 0, 3], [1, 1, 0]], np.uint8)
    path = str(tmp_path / "000000_10.png")
    assert cv2.imwrite(path, objects)
    read = formats.read_obj_map(path)
    assert read.dtype == np.uint8
    np.testing.assert_array_equal(read, objects)
    wide = str(tmp_path / "wide.png")
    assert cv2.imwrite(wide, objects.astype(np.uint16))
    with pytest.raises(ValueError, match=r"wide.png.*single-channel uint8.*uint16"):
        formats.read_obj_map(wide)
    colour = str(tmp_path / "colour.png")
    assert cv2.imwrite(colour, np.zeros((2, 3, 3), np.uint8))
    with pytest.raises(ValueError, match=r"shape \(2, 3, 3\)"):
        formats.read_obj_map(colour)


def test_kitti_flow_png_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    # Multiples of 1/64 are encoded exactly.
    flow = (rng.integers(-64 * 100, 64 * 100, size=(4, 6, 2)) / 64.0).astype(np.float32)
    valid = rng.random((4, 6)) > 0.3
    path = str(tmp_path / "f.png")
    formats.write_kitti_flow_png(path, flow, valid)
    back, back_valid = formats.read_kitti_flow_png(path)
    np.testing.assert_array_equal(back_valid, valid)
    np.testing.assert_array_equal(back[valid], flow[valid])
    np.testing.assert_array_equal(back[~valid], 0.0)


def test_kitti_flow_png_rounds_to_nearest_64th(tmp_path):
    flow = np.array([[[0.3, -0.3]]], np.float32)
    path = str(tmp_path / "r.png")
    formats.write_kitti_flow_png(path, flow)
    back, _ = formats.read_kitti_flow_png(path)
    np.testing.assert_allclose(back, np.round(flow * 64) / 64, atol=0)


def test_kitti_flow_png_error_is_at_most_half_a_64th(tmp_path):
    rng = np.random.default_rng(3)
    flow = rng.uniform(-300, 300, size=(16, 16, 2)).astype(np.float32)
    valid = rng.random((16, 16)) > 0.2
    flow[~valid] = np.nan  # invalid pixels may hold anything
    path = str(tmp_path / "e.png")
    formats.write_kitti_flow_png(path, flow, valid)
    back, back_valid = formats.read_kitti_flow_png(path)
    np.testing.assert_array_equal(back_valid, valid)
    assert np.abs(back[valid].astype(np.float64) - flow[valid]).max() <= 0.5 / 64 + 1e-9


def test_read_kitti_flow_png_against_cv2_written_file(tmp_path):
    # A KITTI flow PNG written directly with cv2: BGR order, so channel 0 = valid, 1 = v, 2 = u.
    bgr = np.zeros((2, 2, 3), np.uint16)
    bgr[0, 0] = (1, 2**15 + 64, 2**15 - 128)  # u = -2, v = +1, valid
    bgr[0, 1] = (1, 2**15, 2**15 + 32)  # u = 0.5, v = 0, valid
    bgr[1, 0] = (0, 2**15 + 640, 2**15 + 640)  # invalid: flow reads as 0
    bgr[1, 1] = (1, 0, 65535)  # extremes: u = 511.984375, v = -512
    path = str(tmp_path / "k.png")
    assert cv2.imwrite(path, bgr)
    flow, valid = formats.read_kitti_flow_png(path)
    np.testing.assert_array_equal(valid, [[True, True], [False, True]])
    np.testing.assert_array_equal(flow[0, 0], [-2.0, 1.0])
    np.testing.assert_array_equal(flow[0, 1], [0.5, 0.0])
    np.testing.assert_array_equal(flow[1, 0], [0.0, 0.0])
    np.testing.assert_array_equal(flow[1, 1], [(65535 - 2**15) / 64, -512.0])


def test_write_kitti_flow_png_bytes_match_kitti_encoding(tmp_path):
    flow = np.array([[[-2.0, 1.0], [3.0, 4.0]]], np.float32)
    valid = np.array([[True, False]])
    path = str(tmp_path / "w.png")
    formats.write_kitti_flow_png(path, flow, valid)
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (1, 2, 3)
    np.testing.assert_array_equal(raw[0, 0], [1, 2**15 + 64, 2**15 - 128])
    np.testing.assert_array_equal(
        raw[0, 1], [0, 0, 0]
    )  # invalid pixels are all zero, as in the devkit


def test_depth_png_round_trip_and_invalid(tmp_path):
    depth = np.array([[0.0, 1.0 / 256, 10.5], [80.0, 300.0, np.nan]], np.float32)
    path = str(tmp_path / "d.png")
    formats.write_depth_png(path, depth[..., None])
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(raw, [[0, 1, 2688], [20480, 0, 0]])
    back = formats.read_depth_png(path)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, [[0.0, 1.0 / 256, 10.5], [80.0, 0.0, 0.0]])


def test_poses_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(2)
    rotations = [cv2.Rodrigues(rng.normal(scale=0.3, size=3))[0] for _ in range(4)]
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, :3] = rotations
    poses[:, :3, 3] = rng.normal(scale=50.0, size=(4, 3))
    path = str(tmp_path / "poses.txt")
    formats.write_poses_file(path, poses)
    lines = open(path).read().splitlines()
    assert len(lines) == 4 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_array_equal(formats.read_poses_file(path), poses)
    formats.write_poses_file(path, poses[:, :3, :])  # [N, 3, 4] is accepted too
    np.testing.assert_array_equal(formats.read_poses_file(path), poses)


def test_read_poses_kitti_text(tmp_path):
    path = tmp_path / "00.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1.000000e+00 0 0 0.5 0 1 0 -1 0 0 1 2.5e+00\n")
    poses = formats.read_poses_file(str(path))
    assert poses.shape == (2, 4, 4)
    np.testing.assert_array_equal(poses[1, :, 3], [0.5, -1.0, 2.5, 1.0])


def test_read_calib_file(tmp_path):
    path = tmp_path / "calib_cam_to_cam.txt"
    path.write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
        "S_rect_02: 1.242000e+03 3.750000e+02\n"
        "P_rect_02: 721.5 0 609.5 44.8 0 721.5 172.8 0.2 0 0 1 0.0027\n"
    )
    calib = formats.read_calib_file(str(path))
    assert "calib_time" not in calib
    np.testing.assert_array_equal(calib["S_rect_02"], [1242.0, 375.0])
    np.testing.assert_array_equal(
        calib["P_rect_02"].reshape(3, 4)[:, :3], [[721.5, 0, 609.5], [0, 721.5, 172.8], [0, 0, 1]]
    )


@pytest.mark.parametrize(
    "reader",
    [
        formats.read_flo,
        formats.read_kitti_flow_png,
        formats.read_depth_png,
        formats.read_poses_file,
        formats.read_calib_file,
        formats.read_obj_map,
    ],
)
def test_readers_name_missing_path(tmp_path, reader):
    missing = str(tmp_path / "nope" / "missing.file")
    with pytest.raises(FileNotFoundError, match="missing.file"):
        reader(missing)


def test_readers_reject_unparsable_files(tmp_path):
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"not a real file")
    for reader in (
        formats.read_flo,
        formats.read_kitti_flow_png,
        formats.read_depth_png,
        formats.read_obj_map,
    ):
        with pytest.raises(ValueError, match="junk.bin"):
            reader(str(junk))
    gray8 = str(tmp_path / "gray8.png")
    cv2.imwrite(gray8, np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="uint16"):
        formats.read_kitti_flow_png(gray8)
    with pytest.raises(ValueError, match="uint16"):
        formats.read_depth_png(gray8)
    bad_poses = tmp_path / "bad_poses.txt"
    bad_poses.write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="12 numbers"):
        formats.read_poses_file(str(bad_poses))
    bad_calib = tmp_path / "bad_calib.txt"
    bad_calib.write_text("no separator here\n")
    with pytest.raises(ValueError, match="key: v1"):
        formats.read_calib_file(str(bad_calib))


def test_writers_reject_bad_shapes(tmp_path):
    with pytest.raises(ValueError, match=r"\[H, W, 2\]"):
        formats.write_flo(str(tmp_path / "x.flo"), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="valid must have shape"):
        formats.write_kitti_flow_png(str(tmp_path / "x.png"), np.zeros((3, 3, 2)), np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"\[N, 4, 4\]"):
        formats.write_poses_file(str(tmp_path / "p.txt"), np.zeros((2, 2, 4)))
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        formats.write_depth_png(str(tmp_path / "d.png"), np.zeros((2, 2, 2)))
