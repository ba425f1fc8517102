"""Readers on tiny fixtures in the real layouts: pair order, intrinsics, options and every bad
input."""

import dataclasses
import os

import cv2
import numpy as np
import pytest
from support import fixtures as fx

from data_pipeline import DataConfig, known_datasets, scan_dataset
from data_pipeline.records import (
    DEPTH_CITYSCAPES_DISPARITY,
    DEPTH_KITTI_PNG,
    FLOW_FLO,
    FLOW_KITTI_PNG,
)


def _frames(record):
    """(frame number of I_t, frame number of I_t+1) from the file names."""

    def number(path):
        stem = os.path.basename(path).split(".")[0]
        return int(stem.replace("frame_", "").split("_")[-2 if "leftImg8bit" in stem else -1])

    return number(record.image_t), number(record.image_t1)


def test_kitti_raw_pairs_in_drive_then_frame_order_with_p_rect_02(tmp_path):
    fx.make_kitti_raw(str(tmp_path), drives=(("2011_09_26", "0001", 4), ("2011_09_26", "0002", 3)))
    scan = scan_dataset("kitti_raw", str(tmp_path), DataConfig())
    assert [_frames(r) for r in scan.records] == [(0, 1), (1, 2), (2, 3), (0, 1), (1, 2)]
    assert [r.sequence.split("_drive_")[1][:4] for r in scan.records] == ["0001"] * 3 + ["0002"] * 2
    np.testing.assert_allclose(scan.records[0].K_matrix(), fx.KITTI_K, rtol=1e-6)
    assert scan.records[0].image_hw == (64, 96) and scan.num_sequences == 2 and not scan.skipped
    assert scan.depth_format == "" and scan.flow_format == ""


def test_kitti_raw_camera_3_is_optional(tmp_path):
    fx.make_kitti_raw(str(tmp_path), cameras=("02", "03"))
    scan = scan_dataset("kitti_raw", str(tmp_path), DataConfig(kitti_cameras="02,03"))
    assert [("image_03" in r.image_t) for r in scan.records] == [False] * 3 + [True] * 3
    assert len(scan_dataset("kitti_raw", str(tmp_path), DataConfig()).records) == 3


@pytest.mark.parametrize("motion", ["poses", "oxts"])
def test_kitti_raw_skip_static_reads_the_motion_of_every_cameras_frames(tmp_path, motion):
    # Camera 02 lacks the drive's first frame; camera 03's first pair still has its recorded motion.
    fx.make_kitti_raw(str(tmp_path), cameras=("02", "03"), speed=1.0, motion=motion)
    drive = tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync"
    os.remove(drive / "image_02" / "data" / "0000000000.png")
    scan = scan_dataset("kitti_raw", str(tmp_path), DataConfig(kitti_cameras="02,03"))
    assert [(r.sequence[-8:], _frames(r)) for r in scan.records] == [
        ("image_02", (1, 2)),
        ("image_02", (2, 3)),
        ("image_03", (0, 1)),
        ("image_03", (1, 2)),
        ("image_03", (2, 3)),
    ]
    assert not scan.skipped


@pytest.mark.parametrize("motion", ["poses", "oxts"])
def test_kitti_raw_skips_static_pairs_from_poses_or_oxts(tmp_path, motion):
    fx.make_kitti_raw(
        str(tmp_path / "moving"), drives=(("2011_09_26", "0001", 4),), speed=1.0, motion=motion
    )
    fx.make_kitti_raw(
        str(tmp_path / "moving"), drives=(("2011_09_26", "0002", 4),), speed=0.02, motion=motion
    )
    scan = scan_dataset("kitti_raw", str(tmp_path / "moving"), DataConfig())
    assert [r.sequence[:26] for r in scan.records] == ["2011_09_26_drive_0001_sync"] * 3
    assert sum(scan.excluded.values()) == 3 and not scan.skipped
    assert (
        len(
            scan_dataset(
                "kitti_raw", str(tmp_path / "moving"), DataConfig(skip_static=False)
            ).records
        )
        == 6
    )


def test_kitti_raw_skip_static_without_motion_data_names_the_files(tmp_path):
    fx.make_kitti_raw(str(tmp_path), motion="none")
    with pytest.raises(FileNotFoundError, match="poses.txt.*oxts"):
        scan_dataset("kitti_raw", str(tmp_path), DataConfig())
    assert len(scan_dataset("kitti_raw", str(tmp_path), DataConfig(skip_static=False)).records) == 3


@pytest.mark.parametrize(
    "line", ["2011_09_26/2011_09_26_drive_0002_sync 0000000069 l", "2011_09_26_drive_0002"]
)
def test_kitti_raw_excludes_the_drives_of_a_test_split(tmp_path, line):
    fx.make_kitti_raw(
        str(tmp_path / "data"), drives=(("2011_09_26", "0001", 3), ("2011_09_26", "0002", 3))
    )
    split = tmp_path / "test_files.txt"
    split.write_text(line + "\n")
    scan = scan_dataset("kitti_raw", str(tmp_path / "data"), DataConfig(test_split_file=str(split)))
    assert {r.sequence[:21] for r in scan.records} == {"2011_09_26_drive_0001"}
    assert scan.excluded == {"drives of the test split": 1}


def test_synthetic_reads_kitti_layout_with_ground_truth(tmp_path):
    fx.make_kitti_raw(str(tmp_path), with_gt=True)
    scan = scan_dataset("synthetic", str(tmp_path), DataConfig())
    assert scan.name == "synthetic" and len(scan.records) == 3
    assert scan.depth_format == DEPTH_KITTI_PNG and scan.flow_format == FLOW_KITTI_PNG
    assert scan.records[1].depth_gt.endswith("proj_depth/groundtruth/image_02/0000000001.png")
    assert scan.records[1].flow_gt.endswith("flow_occ/0000000001.png")


def test_kitti_odometry_reads_p2(tmp_path):
    fx.make_kitti_odometry(str(tmp_path), sequences=(("00", 3), ("01", 2)))
    scan = scan_dataset("kitti_odometry", str(tmp_path), DataConfig())
    assert [(r.sequence, _frames(r)) for r in scan.records] == [
        ("00", (0, 1)),
        ("00", (1, 2)),
        ("01", (0, 1)),
    ]
    np.testing.assert_allclose(scan.records[0].K_matrix(), fx.KITTI_K, rtol=1e-9)
    only = scan_dataset("kitti_odometry", str(tmp_path), DataConfig(odometry_sequences="01"))
    assert [r.sequence for r in only.records] == ["01"]


def test_cityscapes_stride_two_camera_json_and_disparity(tmp_path):
    fx.make_cityscapes(
        str(tmp_path), snippets=(("000000", 5), ("000001", 3)), disparity=1 + 256 * 4
    )
    scan = scan_dataset("cityscapes", str(tmp_path), DataConfig())
    assert [(r.sequence, _frames(r)) for r in scan.records] == [
        ("aachen_000000", (0, 2)),
        ("aachen_000000", (1, 3)),
        ("aachen_000000", (2, 4)),
        ("aachen_000001", (0, 2)),
    ]
    c = fx.CITYSCAPES_CAMERA
    np.testing.assert_allclose(
        scan.records[0].K_matrix(), [[c["fx"], 0, c["u0"]], [0, c["fy"], c["v0"]], [0, 0, 1]]
    )
    assert scan.crop_bottom == 0.25 and scan.depth_format == DEPTH_CITYSCAPES_DISPARITY
    assert scan.records[0].depth_scale == pytest.approx(c["baseline"] * c["fx"])
    assert (
        len(scan_dataset("cityscapes", str(tmp_path), DataConfig(cityscapes_stride=1)).records) == 6
    )


def test_cityscapes_without_camera_file_raises(tmp_path):
    fx.make_cityscapes(str(tmp_path))
    for name in os.listdir(tmp_path / "camera" / "train" / "aachen"):
        os.remove(tmp_path / "camera" / "train" / "aachen" / name)
    with pytest.raises(FileNotFoundError, match="aachen_000000_000000_camera.json"):
        scan_dataset("cityscapes", str(tmp_path), DataConfig())


@pytest.mark.parametrize("name,offset", [("sintel_clean", 0), ("sintel_final", 1)])
def test_sintel_passes_flow_and_camera_files(tmp_path, name, offset):
    fx.make_sintel(str(tmp_path))
    scan = scan_dataset(name, str(tmp_path), DataConfig())
    assert [_frames(r) for r in scan.records] == [(1, 2), (2, 3)]
    assert cv2.imread(scan.records[0].image_t)[0, 0, 0] == fx.frame_level(1) + offset
    assert scan.flow_format == FLOW_FLO and scan.records[1].flow_gt.endswith(
        "flow/alley_1/frame_0002.flo"
    )
    np.testing.assert_allclose(scan.records[1].K_matrix(), fx.KITTI_K * [[1.02], [1], [1]])


def test_sintel_without_camdata_needs_a_nominal_focal(tmp_path):
    fx.make_sintel(str(tmp_path), with_cam=False)
    with pytest.raises(FileNotFoundError, match="camdata_left"):
        scan_dataset("sintel_clean", str(tmp_path), DataConfig())
    scan = scan_dataset("sintel_clean", str(tmp_path), DataConfig(sintel_nominal_focal=50.0))
    np.testing.assert_allclose(
        scan.records[0].K_matrix(), [[50, 0, 47.5], [0, 50, 31.5], [0, 0, 1]]
    )


# ---- bad input ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name,layout",
    [
        ("kitti_raw", "calib_cam_to_cam"),
        ("kitti_odometry", "sequences/NN"),
        ("cityscapes", "leftImg8bit_sequence"),
        ("sintel_clean", "frame_%04d"),
    ],
)
def test_missing_directory_names_path_and_layout(tmp_path, name, layout):
    missing = str(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError) as error:
        scan_dataset(name, missing, DataConfig())
    assert "nowhere" in str(error.value) and layout in str(error.value)


def test_missing_calibration_files_raise(tmp_path):
    fx.make_kitti_raw(str(tmp_path / "raw"))
    os.remove(tmp_path / "raw" / "2011_09_26" / "calib_cam_to_cam.txt")
    with pytest.raises(FileNotFoundError, match="calib_cam_to_cam.txt.*P_rect_02"):
        scan_dataset("kitti_raw", str(tmp_path / "raw"), DataConfig())
    fx.make_kitti_odometry(str(tmp_path / "odo"))
    os.remove(tmp_path / "odo" / "sequences" / "00" / "calib.txt")
    with pytest.raises(FileNotFoundError, match="00/calib.txt.*P2"):
        scan_dataset("kitti_odometry", str(tmp_path / "odo"), DataConfig())


def test_truncated_png_is_skipped_with_reason_or_raises_when_strict(tmp_path):
    drive = fx.make_kitti_raw(str(tmp_path), drives=(("2011_09_26", "0001", 5),))[0]
    bad = os.path.join(drive, "image_02", "data", "0000000002.png")
    fx.truncate(bad)
    scan = scan_dataset("kitti_raw", str(tmp_path), DataConfig())
    assert [_frames(r) for r in scan.records] == [(0, 1), (3, 4)]
    assert [(s.path, s.reason) for s in scan.skipped] == [
        (bad, "truncated PNG (no IEND chunk at the end)")
    ]
    with pytest.raises(ValueError, match="0000000002.png.*truncated"):
        scan_dataset("kitti_raw", str(tmp_path), DataConfig(strict=True))


def test_corrupt_png_body_is_found_by_decode_validation(tmp_path):
    drive = fx.make_kitti_raw(str(tmp_path), drives=(("2011_09_26", "0001", 3),))[0]
    bad = os.path.join(drive, "image_02", "data", "0000000001.png")
    data = bytearray(open(bad, "rb").read())
    data[40:-20] = bytes(len(data) - 60)  # zero the compressed pixels, keep the header and IEND
    open(bad, "wb").write(bytes(data))
    assert (
        len(scan_dataset("kitti_raw", str(tmp_path), DataConfig()).records) == 2
    )  # the header looks sound
    with pytest.raises(ValueError, match="no usable pair"):
        scan_dataset("kitti_raw", str(tmp_path), DataConfig(validate="decode"))


def test_short_sequence_is_skipped_and_counted(tmp_path):
    fx.make_kitti_raw(str(tmp_path), drives=(("2011_09_26", "0001", 3), ("2011_09_26", "0002", 1)))
    scan = scan_dataset("kitti_raw", str(tmp_path), DataConfig())
    assert len(scan.records) == 2 and scan.num_sequences == 2
    assert len(scan.skipped) == 1 and "0002_sync/image_02/data" in scan.skipped[0].path
    assert "1 frame(s)" in scan.skipped[0].reason


def test_pair_with_frames_of_different_sizes_raises_in_strict_mode(tmp_path):
    # By default the odd frame's pairs are skipped with both sizes (tests/test_bad_input.py); strict
    # stops.
    drive = fx.make_kitti_raw(str(tmp_path))[0]
    fx.write_png(
        os.path.join(drive, "image_02", "data", "0000000001.png"), fx.flat_frame(1, (64, 90))
    )
    with pytest.raises(ValueError, match="differ in size.*64x96.*64x90"):
        scan_dataset("kitti_raw", str(tmp_path), DataConfig(strict=True))


def test_unknown_dataset_lists_known_names(tmp_path):
    with pytest.raises(ValueError) as error:
        scan_dataset("kitty", str(tmp_path), DataConfig())
    for name in (
        "kitti_raw",
        "kitti_odometry",
        "cityscapes",
        "sintel_clean",
        "sintel_final",
        "synthetic",
    ):
        assert name in str(error.value) and name in known_datasets()


def test_config_rejects_sizes_that_are_not_multiples_of_32():
    with pytest.raises(ValueError, match="height=100.*multiple of 32"):
        DataConfig(height=100)
    assert DataConfig.from_dict(DataConfig(width=96).to_dict()) == DataConfig(width=96)
    with pytest.raises(ValueError, match="unknown DataConfig keys"):
        DataConfig.from_dict({"heigth": 64})


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("kitti_cameras", "", r"kitti_cameras='' names no camera: expected '02', '03' or '02,03'"),
        ("kitti_cameras", " , ", r"kitti_cameras=' , ' names no camera"),
        ("kitti_cameras", "01", r"kitti_cameras='01': expected cameras '02' and/or '03'"),
        ("cityscapes_stride", 1.5, r"cityscapes_stride=1.5: expected an integer >= 1"),
        ("cityscapes_stride", 0, r"cityscapes_stride=0: expected an integer >= 1"),
    ],
)
def test_config_refuses_bad_camera_and_stride_fields(field, value, message):
    with pytest.raises(ValueError, match=message):
        DataConfig(**{field: value})


def test_data_config_is_frozen_and_replaced_whole():
    # A config shared by the scan, the pipeline and the run's config.json cannot change under one of
    # them.
    config = DataConfig(height=64, width=96)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.height = 128
    assert dataclasses.replace(config, height=128).height == 128 and config.height == 64
