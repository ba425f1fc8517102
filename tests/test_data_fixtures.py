"""The dataset writers of tests/support/fixtures.py write files the readers of dfpnet_tf.formats
read back."""

import os

import cv2
import numpy as np
from support import fixtures as fx

from dfpnet_tf import formats


def test_writers_produce_readable_files(tmp_path):
    drive = fx.make_kitti_raw(str(tmp_path / "kitti"), with_gt=True)[0]
    image = cv2.imread(os.path.join(drive, "image_02", "data", "0000000002.png"))
    assert image.shape == (64, 96, 3) and image[0, 0, 0] == fx.frame_level(2)
    calib = formats.read_calib_file(str(tmp_path / "kitti" / "2011_09_26" / "calib_cam_to_cam.txt"))
    np.testing.assert_allclose(calib["P_rect_02"].reshape(3, 4)[:, :3], fx.KITTI_K, rtol=1e-6)
    flow, valid = formats.read_kitti_flow_png(os.path.join(drive, "flow_occ", "0000000001.png"))
    assert flow[5, 5, 0] == 2.5 and not valid[0, 0] and valid[0, 1]
