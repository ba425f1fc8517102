"""Model-mode test sets of dfpnet_tf.evaluation.datasets on tiny fixtures in each dataset's real
layout."""

import json
import os

import cv2
import numpy as np
import pytest
from support import fixtures as fx

from dfpnet_tf import formats
from dfpnet_tf.evaluation import datasets


def _png(path, hw=(8, 16), value=0):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    assert cv2.imwrite(path, np.full(hw + (3,), value, np.uint8))


def test_read_rgb_converts_bgr(tmp_path):
    bgr = np.zeros((2, 2, 3), np.uint8)
    bgr[..., 0] = 200  # blue in OpenCV order
    assert cv2.imwrite(str(tmp_path / "a.png"), bgr)
    rgb = datasets.read_rgb(str(tmp_path / "a.png"))
    assert rgb[0, 0].tolist() == [0, 0, 200]
    with pytest.raises(FileNotFoundError, match="b.png"):
        datasets.read_rgb(str(tmp_path / "b.png"))


def test_kitti_eigen_items(tmp_path, velodyne_drive):
    root = velodyne_drive
    image_dir = os.path.join(root, fx.VELODYNE_DRIVE, "image_02", "data")
    _png(os.path.join(image_dir, "0000000000.png"), (24, 40))
    _png(os.path.join(image_dir, "0000000001.png"), (24, 40))
    split = tmp_path / "test_files.txt"
    split.write_text(f"{fx.VELODYNE_DRIVE} 0 l\n")
    (item,) = datasets.depth_items("kitti_eigen", root, str(split))
    assert item.image_t1.endswith("0000000001.png")
    gt = item.load_gt()
    assert gt.shape == (24, 40) and gt[9, 19] == 10.0 and np.count_nonzero(gt) == 2
    with pytest.raises(ValueError, match="split file"):
        datasets.depth_items("kitti_eigen", root)
    split.write_text(f"{fx.VELODYNE_DRIVE} 5 l\n")
    with pytest.raises(FileNotFoundError, match="no image 0000000005"):
        datasets.depth_items("kitti_eigen", root, str(split))


def test_cityscapes_items_pair_every_second_frame(tmp_path):
    root = str(tmp_path)
    for frame in (19, 21):
        _png(
            os.path.join(
                root,
                "leftImg8bit_sequence",
                "test",
                "bonn",
                f"bonn_000001_{frame:06d}_leftImg8bit.png",
            )
        )
    disparity = os.path.join(root, "disparity", "test", "bonn", "bonn_000001_000019_disparity.png")
    os.makedirs(os.path.dirname(disparity))
    assert cv2.imwrite(disparity, np.full((8, 16), 257, np.uint16))  # 1 px disparity
    camera = os.path.join(root, "camera", "test", "bonn", "bonn_000001_000019_camera.json")
    os.makedirs(os.path.dirname(camera))
    with open(camera, "w") as f:
        json.dump(
            {
                "extrinsic": {"baseline": 0.25},
                "intrinsic": {"fx": 100.0, "fy": 100.0, "u0": 8, "v0": 4},
            },
            f,
        )
    (item,) = datasets.depth_items("cityscapes", root)
    assert item.image_t1.endswith("bonn_000001_000021_leftImg8bit.png") and item.keep_rows == 0.75
    np.testing.assert_allclose(item.load_gt(), np.full((8, 16), 25.0))


def test_kitti_flow_and_sintel_items(tmp_path):
    kitti = tmp_path / "kitti"
    for sub in ("flow_occ", "flow_noc"):
        os.makedirs(kitti / "training" / sub)
        formats.write_kitti_flow_png(
            str(kitti / "training" / sub / "000000_10.png"), np.zeros((8, 16, 2))
        )
    (item,) = datasets.flow_items("kitti_flow", str(kitti))
    assert item.image_t.endswith("image_2/000000_10.png") and item.image_t1.endswith(
        "image_2/000000_11.png"
    )
    assert item.gt_noc.endswith("flow_noc/000000_10.png")
    sintel = tmp_path / "sintel"
    os.makedirs(sintel / "training" / "flow" / "alley_1")
    formats.write_flo(
        str(sintel / "training" / "flow" / "alley_1" / "frame_0003.flo"), np.zeros((8, 16, 2))
    )
    (item,) = datasets.flow_items("sintel", str(sintel), "final")
    assert item.image_t.endswith("final/alley_1/frame_0003.png") and item.image_t1.endswith(
        "frame_0004.png"
    )
    assert item.gt_noc is None
    with pytest.raises(FileNotFoundError, match="flow_occ"):
        datasets.flow_items("kitti_flow", str(tmp_path / "nothing"))


def test_object_maps_of_kitti_flow_and_synthetic_drives(tmp_path):
    training = tmp_path / "kitti" / "training"
    os.makedirs(training / "flow_occ")
    formats.write_kitti_flow_png(str(training / "flow_occ" / "000000_10.png"), np.zeros((8, 16, 2)))
    assert datasets.flow_items("kitti_flow", str(tmp_path / "kitti"))[0].objects is None
    os.makedirs(training / "obj_map")
    with pytest.raises(
        FileNotFoundError, match=r"1 object map\(s\) missing.*obj_map/000000_10.png"
    ):
        datasets.flow_items("kitti_flow", str(tmp_path / "kitti"))
    assert cv2.imwrite(str(training / "obj_map" / "000000_10.png"), np.zeros((8, 16), np.uint8))
    assert datasets.flow_items("kitti_flow", str(tmp_path / "kitti"))[0].objects == str(
        training / "obj_map" / "000000_10.png"
    )

    root = tmp_path / "synth"
    drive = root / "2000_01_01" / "2000_01_01_drive_0000_sync"
    depth_dir = drive / "proj_depth" / "groundtruth" / "image_02"
    os.makedirs(depth_dir)
    os.makedirs(drive / "flow_occ")
    for frame in range(2):
        _png(str(drive / "image_02" / "data" / f"{frame:010d}.png"))
        formats.write_depth_png(str(depth_dir / f"{frame:010d}.png"), np.full((8, 16), 5.0))
    formats.write_kitti_flow_png(str(drive / "flow_occ" / "0000000000.png"), np.zeros((8, 16, 2)))
    assert [item.objects for item in datasets.depth_items("synthetic", str(root))] == [None, None]
    assert datasets.flow_items("synthetic", str(root))[0].objects is None
    os.makedirs(drive / "obj_map")
    for frame in range(2):
        assert cv2.imwrite(str(drive / "obj_map" / f"{frame:010d}.png"), np.ones((8, 16), np.uint8))
    assert [item.objects for item in datasets.depth_items("synthetic", str(root))] == [
        str(drive / "obj_map" / f"{frame:010d}.png") for frame in range(2)
    ]
    assert datasets.flow_items("synthetic", str(root))[0].objects == str(
        drive / "obj_map" / "0000000000.png"
    )


def test_kitti_odometry_sequence(tmp_path):
    for i in range(3):
        _png(str(tmp_path / "sequences" / "10" / "image_2" / f"{i:06d}.png"))
    sequence = datasets.pose_sequence("kitti_odometry", str(tmp_path), "10")
    assert sequence.name == "Seq 10" and len(sequence.images) == 3
    assert sequence.poses == str(tmp_path / "poses" / "10.txt")
    with pytest.raises(FileNotFoundError, match="sequence 09"):
        datasets.pose_sequence("kitti_odometry", str(tmp_path))
    with pytest.raises(ValueError, match="unknown pose dataset"):
        datasets.pose_sequence("sintel", str(tmp_path))
