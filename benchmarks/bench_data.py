"""Measures the input pipeline's throughput in pairs/s at the training size, reading PNG files.

Writes a KITTI-raw-layout dataset of textured 375x1242 frames (the KITTI camera size) with OpenCV
into a temporary directory, then times `build_dataset` (batch 8, 192x608 by default) with full
augmentation, without augmentation, and with the in-memory cache. Prints the median pairs/s over
repeated timed runs. The reference convolution of benchmarks/common.py is timed before each setting,
for the ratios.

    .venv/bin/python benchmarks/bench_data.py [--frames=48] [--batches=12] [--repeats=3] [--json_out=PATH]
"""

import os
import shutil
import statistics
import tempfile
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import common
import cv2
import numpy as np
from absl import app, flags

flags.DEFINE_integer("frames", 48, "Frames written per drive (two drives).")
flags.DEFINE_integer("batches", 12, "Batches timed per run.")
flags.DEFINE_integer("repeats", 3, "Timed runs per setting (the median is reported).")
flags.DEFINE_integer("batch_size", 8, "Batch size.")
flags.DEFINE_integer("height", 192, "Training height.")
flags.DEFINE_integer("width", 608, "Training width.")
flags.DEFINE_string(
    "out_dir", "", "Where to write the PNGs (default: a temporary directory, removed at the end)."
)
flags.DEFINE_integer(
    "reference_repeats", 5, "Timed calls of the reference convolution before each setting."
)
flags.DEFINE_string(
    "json_out", None, "Also write the results as JSON to this path (see benchmarks/common.py)."
)
FLAGS = flags.FLAGS

_SOURCE_HW = (375, 1242)


def _write_dataset(root, frames):
    """Writes two drives of smooth random textures (PNG sizes like real street scenes, ~0.5-1
    MB)."""
    rng = np.random.default_rng(0)
    date_dir = os.path.join(root, "2011_09_26")
    os.makedirs(date_dir, exist_ok=True)
    K = (
        "7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 "
        "2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03"
    )
    with open(os.path.join(date_dir, "calib_cam_to_cam.txt"), "w") as f:
        f.write(f"calib_time: 09-Jan-2012 13:57:47\nP_rect_02: {K}\n")
    base = cv2.GaussianBlur(
        rng.uniform(0, 255, (_SOURCE_HW[0], _SOURCE_HW[1] + 4 * frames, 3)).astype(np.float32),
        (0, 0),
        3,
    )
    noise = rng.normal(0, 6, base.shape).astype(np.float32)
    texture = np.clip(base * 2 - 128 + noise, 0, 255).astype(np.uint8)
    for drive in ("0001", "0002"):
        image_dir = os.path.join(date_dir, f"2011_09_26_drive_{drive}_sync", "image_02", "data")
        os.makedirs(image_dir, exist_ok=True)
        for n in range(frames):
            cv2.imwrite(
                os.path.join(image_dir, f"{n:010d}.png"), texture[:, 4 * n : 4 * n + _SOURCE_HW[1]]
            )


def _time(config, batch_size, batches, repeats):
    from data_pipeline import build_dataset

    dataset, _ = build_dataset(config, batch_size, seed=0)
    iterator = iter(dataset)
    for _ in range(3):  # warm-up: tracing, AUTOTUNE, and filling the cache when enabled
        next(iterator)
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(batches):
            next(iterator)
        rates.append(batches * batch_size / (time.perf_counter() - start))
    return statistics.median(rates), rates


def main(argv):
    del argv
    from data_pipeline import DataConfig

    settings = {
        "source_frames": f"2 drives x {FLAGS.frames} PNG frames of {_SOURCE_HW[0]}x{_SOURCE_HW[1]}",
        "height": FLAGS.height,
        "width": FLAGS.width,
        "batch_size": FLAGS.batch_size,
        "batches_per_run": FLAGS.batches,
        "repeats": FLAGS.repeats,
        "warmup_batches": 3,
    }
    result = common.ResultFile(FLAGS.json_out, "data", settings)
    root = FLAGS.out_dir or tempfile.mkdtemp(prefix="bench_data_")
    try:
        _write_dataset(root, FLAGS.frames)
        png_bytes = np.mean(
            [
                os.path.getsize(os.path.join(dp, f))
                for dp, _, fs in os.walk(root)
                for f in fs
                if f.endswith(".png")
            ]
        )
        print(
            f"dataset: {root}, 2 drives x {FLAGS.frames} frames of {_SOURCE_HW[0]}x{_SOURCE_HW[1]}, "
            f"mean PNG {png_bytes / 1e6:.2f} MB; output {FLAGS.height}x{FLAGS.width}, batch {FLAGS.batch_size}, "
            f"{os.cpu_count()} CPUs",
            flush=True,
        )
        result.detail("mean_png_mb", round(png_bytes / 1e6, 3))
        conv = common.ReferenceConv()
        table = {
            "full augmentation (photometric, flip, rotation)": dict(augment=True),
            "no augmentation (decode + resize + gray)": dict(augment=False),
            "full augmentation, cache=True": dict(augment=True, cache=True),
        }
        for label, overrides in table.items():
            reference = result.add_reference(
                conv.measure(FLAGS.reference_repeats, label=f"before: {label}")
            )
            config = DataConfig(
                dataset="kitti_raw",
                data_dir=root,
                height=FLAGS.height,
                width=FLAGS.width,
                skip_static=False,
                **overrides,
            )
            median, rates = _time(config, FLAGS.batch_size, FLAGS.batches, FLAGS.repeats)
            print(
                f"{label:52s} median {median:7.1f} pairs/s   runs {[round(r, 1) for r in rates]}",
                flush=True,
            )
            result.add(
                common.figure(
                    f"input pipeline pairs/s, {label}",
                    median,
                    "pairs/s",
                    "rate",
                    dict(settings, **overrides),
                    reference,
                    runs=[round(r, 2) for r in rates],
                )
            )
        result.finish()
    finally:
        if not FLAGS.out_dir:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    app.run(main)
