"""The README's "Your own video" commands end to end, on a clip this test writes with OpenCV's
VideoWriter.

clip -> dfpnet-data inspect -> dfpnet-train from scratch -> dfpnet-train
--flagfile=experiments/own_video.cfg (fine-tune, init_from the first run) -> dfpnet-export ->
dfpnet-infer (depth video, trajectory). The metric outputs of dfpnet-infer need a network that has
learned the road (the ground-plane fit refuses a depth map without one), so
tests/test_metric_scale.py covers them on depth maps with a known road instead.
"""

import glob
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from dfpnet_tf.training import checkpoint

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2")
HEIGHT, WIDTH = 64, 192
# Small and short: the flagfile's dashcam settings stay, only the size and the schedule shrink.
SMALL = [
    "--model_preset=tiny",
    f"--data=height={HEIGHT}",
    f"--data=width={WIDTH}",
    "--data=frame_stride=1",
    "--data=fov_deg=90",
    "--train=epochs=1",
    "--train=steps_per_epoch=2",
    "--train=batch_size=2",
    "--train=checkpoint_every=2",
    "--train=log_every=1",
    "--train=image_every=2",
    "--train=progress=false",
]


def _tool(module, *args, timeout=900):
    proc = subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    assert proc.returncode == 0, f"{module} {args}\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    return proc


def _write_clip(tmp_path):
    """A 30 fps MJPG clip of a rendered synthetic drive (frames 0-8), as a dashcam would record
    it."""
    synth = tmp_path / "synth"
    _tool(
        "data_pipeline.synth.cli",
        f"--out={synth}",
        "--sequences=1",
        "--frames=9",
        f"--height={HEIGHT}",
        f"--width={WIDTH}",
        "--seed=3",
        "--moving_cars",
        timeout=300,
    )
    frames = sorted(glob.glob(str(synth / "*" / "*_sync" / "image_02" / "data" / "*.png")))
    assert len(frames) == 9
    clip = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for path in frames:
        writer.write(cv2.imread(path))
    writer.release()
    return clip


@pytest.mark.long(minutes=10)
@pytest.mark.slow
def test_a_clip_trains_fine_tunes_exports_and_runs(tmp_path):
    clip = _write_clip(tmp_path)
    cache = f"--data=video_cache_dir={tmp_path / 'cache'}"
    report = _tool(
        "data_pipeline.inspect_cli",
        "inspect",
        "--dataset=video",
        f"--data_dir={clip}",
        f"--height={HEIGHT}",
        f"--width={WIDTH}",
        "--data=fov_deg=90",
        cache,
        "--json",
        timeout=300,
    )
    scan = json.loads(report.stdout)
    # 9 frames give 8 pairs, kept or left out as static (a near-stop of the drive).
    assert scan["dataset"] == "video" and scan["sequences"] == 1, scan
    assert scan["pairs"] >= 4 and scan["pairs"] + scan["excluded"].get("static pairs", 0) == 8, scan
    assert scan["training_size"] and scan["K"]["original"][0][0] == pytest.approx(
        (WIDTH / 2) / np.tan(np.pi / 4)
    )

    first, tuned = tmp_path / "first", tmp_path / "tuned"
    common = ["--flagfile=experiments/own_video.cfg", f"--data=data_dir={clip}", cache, *SMALL]
    _tool("dfpnet_tf.training.cli", *common, f"--run_dir={first}", "--train=init_from=")
    assert checkpoint.latest_checkpoint(str(first))
    fine = _tool(
        "dfpnet_tf.training.cli", *common, f"--run_dir={tuned}", f"--train=init_from={first}"
    )
    assert str(first) in fine.stdout + fine.stderr  # the loop names the weights it started from
    with open(tuned / "config.json", encoding="utf-8") as f:
        config = json.load(f)
    assert config["data"]["dataset"] == "video" and config["train"]["init_from"] == str(first)
    assert config["data"]["fov_deg"] == 90.0 and config["data"]["skip_static"] is True

    export = tmp_path / "export"
    _tool("dfpnet_tf.export.cli", f"--checkpoint={tuned}", f"--out={export}")
    pred = tmp_path / "pred"
    _tool(
        "dfpnet_tf.export.infer",
        f"--model={export}",
        f"--input={clip}",
        f"--out={pred}",
        "--noprogress",
        timeout=600,
    )
    assert len(glob.glob(str(pred / "depth" / "*.npy"))) == 8
    assert np.load(pred / "depth" / "000000.npy").shape == (HEIGHT, WIDTH)
    video = cv2.VideoCapture(str(pred / "depth.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 8
    video.release()
    assert (pred / "trajectory.png").is_file() and len(
        (pred / "trajectory.txt").read_text().splitlines()
    ) == 9
