"""Ground-truth readers of dfpnet_tf.evaluation, on fixtures written by the tests in the datasets'
layouts.

The shared readers (`dfpnet_tf.formats`) are checked here too, against files written by OpenCV
directly (issue 7, point 5): `.flo` against `cv2.readOpticalFlow`, KITTI flow and depth PNGs against
uint16 arrays the test encodes by hand.
"""

import json
import os

import cv2
import numpy as np
import pytest
from support import fixtures as fx

from dfpnet_tf import formats
from dfpnet_tf.evaluation import ground_truth

# ------------------------------------------------------------------------------ velodyne (Eigen split)

_DATE, _DRIVE = fx.VELODYNE_DATE, fx.VELODYNE_DRIVE


def test_velodyne_projection_keeps_nearest_point(velodyne_drive):
    # The points of fx.VELODYNE_POINTS, through its toy calibration (f = 100, c = (20, 10)).
    gt = ground_truth.kitti_velodyne_depth(velodyne_drive, _DRIVE, 0)
    expected = np.zeros((24, 40), np.float32)
    # matlab_offset: the Eigen ground truth puts a point at round(x) - 1, round(y) - 1.
    expected[10 - 1, 20 - 1] = 10.0
    expected[5 - 1, 30 - 1] = 5.0
    np.testing.assert_allclose(gt, expected)
    zero_based = ground_truth.kitti_velodyne_depth(velodyne_drive, _DRIVE, 0, matlab_offset=False)
    assert (
        zero_based[10, 20] == 10.0
        and zero_based[5, 30] == 5.0
        and np.count_nonzero(zero_based) == 2
    )


def test_velodyne_bad_input(tmp_path, velodyne_drive):
    with pytest.raises(FileNotFoundError, match="0000000007.bin"):
        ground_truth.kitti_velodyne_depth(str(tmp_path), _DRIVE, 7)
    broken = tmp_path / "broken.bin"
    np.zeros(5, np.float32).tofile(str(broken))
    with pytest.raises(ValueError, match="multiple of 4"):
        ground_truth.read_velodyne_points(str(broken))
    with pytest.raises(ValueError, match="'P_rect_03'"):
        ground_truth.velodyne_projection(
            formats.read_calib_file(str(tmp_path / _DATE / "calib_velo_to_cam.txt")),
            formats.read_calib_file(str(tmp_path / _DATE / "calib_cam_to_cam.txt")),
            cam=3,
        )


def test_read_eigen_split_both_formats(tmp_path):
    split = tmp_path / "test_files.txt"
    split.write_text(
        f"{_DRIVE} 69 l\n\n{_DRIVE}/image_03/data/0000000012.png {_DRIVE}/image_02/data/0000000012.png\n"
    )
    assert ground_truth.read_eigen_split(str(split)) == [(_DRIVE, 69, "l"), (_DRIVE, 12, "r")]
    split.write_text("nonsense\n")
    with pytest.raises(ValueError, match="test_files.txt:1: cannot parse"):
        ground_truth.read_eigen_split(str(split))
    # A typo in the side would otherwise pick a camera silently.
    split.write_text(f"{_DRIVE} 69 l\n{_DRIVE} 70 x\n")
    with pytest.raises(ValueError, match=f"test_files.txt:2: cannot parse '{_DRIVE} 70 x'"):
        ground_truth.read_eigen_split(str(split))


# ----------------------------------------------------------------------------------- other depth kinds


def test_cityscapes_disparity_to_depth(tmp_path):
    raw = np.array([[0, 1, 257, 513]], np.uint16)  # d = none, 0, 1, 2 px
    disparity = tmp_path / "aachen_000000_000019_disparity.png"
    camera = tmp_path / "aachen_000000_000019_camera.json"
    assert cv2.imwrite(str(disparity), raw)
    camera.write_text(
        json.dumps({"extrinsic": {"baseline": 0.2}, "intrinsic": {"fx": 1000.0, "fy": 1000.0}})
    )
    np.testing.assert_allclose(
        ground_truth.cityscapes_depth(str(disparity), str(camera)), [[0, 0, 200, 100]]
    )
    camera.write_text(json.dumps({"intrinsic": {"fx": 1.0}}))
    with pytest.raises(ValueError, match="baseline"):
        ground_truth.cityscapes_depth(str(disparity), str(camera))


def test_cityscapes_pairs_match_by_name(tmp_path):
    for kind, suffix in (("disparity", "_disparity.png"), ("camera", "_camera.json")):
        os.makedirs(tmp_path / kind / "bonn")
        (tmp_path / kind / "bonn" / f"bonn_000001_000019{suffix}").write_text("x")
    pairs = ground_truth.cityscapes_pairs(str(tmp_path / "disparity"), str(tmp_path / "camera"))
    assert pairs == [
        (
            str(tmp_path / "disparity" / "bonn" / "bonn_000001_000019_disparity.png"),
            str(tmp_path / "camera" / "bonn" / "bonn_000001_000019_camera.json"),
        )
    ]
    os.remove(tmp_path / "camera" / "bonn" / "bonn_000001_000019_camera.json")
    with pytest.raises(FileNotFoundError, match="no camera file"):
        ground_truth.cityscapes_pairs(str(tmp_path / "disparity"), str(tmp_path / "camera"))


def test_depth_png_reader_against_cv2_uint16(tmp_path):
    raw = np.array([[0, 256, 1000], [65535, 1, 12800]], np.uint16)
    assert cv2.imwrite(str(tmp_path / "0000000005.png"), raw)
    assert ground_truth.depth_png_files(str(tmp_path)) == [str(tmp_path / "0000000005.png")]
    np.testing.assert_array_equal(
        ground_truth.read_depth_png(str(tmp_path / "0000000005.png")),
        raw.astype(np.float32) / 256.0,
    )


def test_empty_or_missing_ground_truth_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="holds no .png"):
        ground_truth.depth_png_files(str(tmp_path))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ground_truth.flow_files(str(tmp_path / "missing"))


# ------------------------------------------------------------------------------------------------- flow


def test_flo_reader_against_cv2(tmp_path):
    rng = np.random.default_rng(0)
    flow = rng.normal(scale=5.0, size=(6, 9, 2)).astype(np.float32)
    path = str(tmp_path / "frame_0001.flo")
    assert cv2.writeOpticalFlow(path, flow)
    read, valid = ground_truth.read_flow(path)
    assert valid is None
    np.testing.assert_array_equal(read, cv2.readOpticalFlow(path))
    np.testing.assert_array_equal(read, flow)
    # The Middlebury layout itself: magic, width, height, interleaved (u, v).
    raw = np.fromfile(path, np.float32)
    assert raw[0] == np.float32(202021.25)
    assert tuple(np.frombuffer(raw[1:3].tobytes(), np.int32)) == (9, 6)
    np.testing.assert_array_equal(raw[3:].reshape(6, 9, 2), flow)


def test_kitti_flow_png_reader_against_cv2_uint16(tmp_path):
    u = np.array([[0.0, -1.5, 100.25]])
    v = np.array([[2.0, 0.015625, -300.0]])
    valid = np.array([[1, 0, 1]], np.uint16)
    bgr = np.stack(
        [valid, (v * 64 + 2**15).astype(np.uint16), (u * 64 + 2**15).astype(np.uint16)], axis=-1
    )
    path = str(tmp_path / "000000_10.png")
    assert cv2.imwrite(path, bgr)
    flow, mask = ground_truth.read_flow(path)
    np.testing.assert_array_equal(mask, [[True, False, True]])
    np.testing.assert_allclose(flow[0, 0], [0.0, 2.0])
    np.testing.assert_allclose(flow[0, 2], [100.25, -300.0])


def test_flow_files_and_noc_sibling(tmp_path):
    occ, noc = tmp_path / "flow_occ", tmp_path / "flow_noc"
    occ.mkdir()
    noc.mkdir()
    (occ / "b.png").write_text("x")
    (occ / "a.png").write_text("x")
    assert ground_truth.flow_files(str(occ)) == [str(occ / "a.png"), str(occ / "b.png")]
    assert ground_truth.noc_directory(str(occ) + "/") == str(noc)
    assert ground_truth.noc_directory(str(noc)) is None
    (occ / "c.flo").write_text("x")
    with pytest.raises(ValueError, match="mixes"):
        ground_truth.flow_files(str(occ))
