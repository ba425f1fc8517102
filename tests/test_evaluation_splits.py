"""The split files shipped in data_pipeline/splits/: their standard sizes, and both readers taking a
name."""

import os

import pytest
from support import fixtures as fx

from data_pipeline import DataConfig, kitti, scan_dataset, splits
from dfpnet_tf.evaluation import ground_truth

# The published sizes: Eigen et al.'s 697 test frames, the 652 of them with KITTI's improved ground
# truth, and monodepth2's counts of the Zhou et al. split (39,810 training and 4,424 validation
# frames).
STANDARD_SIZES = {
    "eigen": 697,
    "eigen_benchmark": 652,
    "eigen_zhou_train": 39810,
    "eigen_zhou_val": 4424,
}


@pytest.mark.parametrize("name, size", sorted(STANDARD_SIZES.items()))
def test_shipped_split_has_the_standard_size(name, size):
    frames = ground_truth.read_eigen_split(name)
    assert len(frames) == size
    assert len(set(frames)) == size
    assert {side for _, _, side in frames} <= {"l", "r"}


def test_splits_relate_as_published():
    eigen = set(ground_truth.read_eigen_split("eigen"))
    assert {side for _, _, side in eigen} == {"l"}
    assert len({folder for folder, _, _ in eigen}) == 28
    assert set(ground_truth.read_eigen_split("eigen_benchmark")) < eigen
    zhou = ground_truth.read_eigen_split("eigen_zhou_train") + ground_truth.read_eigen_split(
        "eigen_zhou_val"
    )
    # Training on the Zhou split never sees a drive of the Eigen test split.
    assert not {folder for folder, _, _ in zhou} & {folder for folder, _, _ in eigen}
    assert ("2011_09_26/2011_09_26_drive_0002_sync", 69, "l") in eigen


def test_split_path_takes_a_name_or_a_file(tmp_path):
    assert splits.split_path("eigen").endswith(
        os.path.join("data_pipeline", "splits", "eigen", "test_files.txt")
    )
    own = tmp_path / "mine.txt"
    own.write_text("2011_09_26/2011_09_26_drive_0001_sync 3 r\n")
    assert splits.split_path(str(own)) == str(own)
    assert ground_truth.read_eigen_split(str(own)) == [
        ("2011_09_26/2011_09_26_drive_0001_sync", 3, "r")
    ]
    with pytest.raises(
        FileNotFoundError, match=r"'eigne' is neither a shipped split \(eigen, eigen_benchmark"
    ):
        splits.split_path("eigne")
    assert os.path.isfile(
        os.path.join(os.path.dirname(splits.split_path("eigen")), os.pardir, "README.md")
    )


def test_kitti_raw_reader_leaves_out_the_drives_of_a_split_given_by_name(tmp_path):
    assert "2011_09_26_drive_0002" in kitti.read_test_split_drives("eigen")
    assert len(kitti.read_test_split_drives("eigen")) == 28
    # Drive 0002 is in the Eigen test split, drive 0001 is not.
    fx.make_kitti_raw(str(tmp_path), drives=(("2011_09_26", "0001", 3), ("2011_09_26", "0002", 3)))
    scan = scan_dataset("kitti_raw", str(tmp_path), DataConfig(test_split_file="eigen"))
    assert {r.sequence[:21] for r in scan.records} == {"2011_09_26_drive_0001"}
    assert scan.excluded == {"drives of the test split": 1}
    with pytest.raises(FileNotFoundError, match="neither a shipped split"):
        scan_dataset("kitti_raw", str(tmp_path), DataConfig(test_split_file="eigen_test"))
