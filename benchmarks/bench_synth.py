"""Measures the synthetic generator's speed at the training size (192x608): frames per second.

Two figures, each the median of `--repeats` runs:
  * render: `SyntheticSequence.frame` (ray casting, shading, flow, occlusion), in memory;
  * end to end: `generate` writing every file of the KITTI raw layout (images, depth, flow PNGs,
    .flo, masks).
Wall-clock and process CPU time are both printed: on a shared machine the wall clock includes
waiting for a core. The reference convolution of benchmarks/common.py is timed before each run and
at the end, for the ratios.

    .venv/bin/python benchmarks/bench_synth.py --frames=40 --repeats=3 [--json_out=PATH]
"""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
import shutil
import tempfile
import time

import common
import numpy as np
from absl import app, flags

from data_pipeline.synth import SyntheticSequence, generate

flags.DEFINE_integer("height", 192, "Image height.")
flags.DEFINE_integer("width", 608, "Image width.")
flags.DEFINE_integer("frames", 40, "Frames per run.")
flags.DEFINE_integer("repeats", 3, "Runs per figure; the median is reported.")
flags.DEFINE_bool("moving_cars", True, "Render with moving cars (slightly more work).")
flags.DEFINE_integer(
    "reference_repeats", 5, "Timed calls of the reference convolution before each run."
)
flags.DEFINE_string(
    "json_out", None, "Also write the results as JSON to this path (see benchmarks/common.py)."
)
FLAGS = flags.FLAGS


def _timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def main(argv):
    del argv
    h, w, m = FLAGS.height, FLAGS.width, FLAGS.frames
    settings = {
        "height": h,
        "width": w,
        "frames_per_run": m,
        "repeats": FLAGS.repeats,
        "moving_cars": FLAGS.moving_cars,
    }
    result = common.ResultFile(FLAGS.json_out, "synth", settings)
    # The generator's worker processes are forked from this process: they run NumPy and OpenCV only,
    # never TensorFlow, so the TF runtime loaded here for the reference does not reach into them.
    conv = common.ReferenceConv()
    references = []
    render_runs, write_runs, parallel_runs = [], [], []
    for r in range(FLAGS.repeats):
        references.append(
            result.add_reference(conv.measure(FLAGS.reference_repeats, label=f"before run {r + 1}"))
        )
        seq = SyntheticSequence(r, m, h, w, seed=0, moving_cars=FLAGS.moving_cars)
        render_runs.append(_timed(lambda: [seq.frame(i) for i in range(m)]))
        out = tempfile.mkdtemp(prefix="bench_synth_")
        try:
            write_runs.append(
                _timed(lambda: generate(out, 1, m, h, w, seed=r, moving_cars=FLAGS.moving_cars))
            )
        finally:
            shutil.rmtree(out)
        out = tempfile.mkdtemp(prefix="bench_synth_")
        try:
            parallel_runs.append(
                _timed(
                    lambda: generate(
                        out, 2, m, h, w, seed=r, moving_cars=FLAGS.moving_cars, workers=2
                    )
                )
            )
        finally:
            shutil.rmtree(out)
        print(
            f"run {r + 1}/{FLAGS.repeats}: render {render_runs[-1][0]:.2f} s, generate {write_runs[-1][0]:.2f} s, "
            f"2 workers {parallel_runs[-1][0]:.2f} s",
            flush=True,
        )
    references.append(
        result.add_reference(conv.measure(FLAGS.reference_repeats, label="after the runs"))
    )
    reference = common.pooled_reference(references, "pooled, before each run and at the end")
    print(
        f"{h}x{w}, {m} frames per run, {FLAGS.repeats} runs, moving_cars={FLAGS.moving_cars}, "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"
    )
    for name, runs in (
        ("render (in memory)", render_runs),
        ("end to end (generate, all files)", write_runs),
    ):
        wall = np.median([r[0] for r in runs])
        cpu = np.median([r[1] for r in runs])
        print(
            f"{name:34s} {m / wall:6.1f} frames/s wall ({1000 * wall / m:5.1f} ms/frame), "
            f"{m / cpu:6.1f} frames/s per CPU-second ({1000 * cpu / m:5.1f} ms CPU/frame)"
        )
        result.add(
            common.figure(
                f"synthetic frames/s, {name}, one process",
                m / wall,
                "frames/s",
                "rate",
                dict(settings, workers=1),
                reference,
                frames_per_cpu_second=round(m / cpu, 2),
                wall_s=[round(r[0], 3) for r in runs],
            )
        )
    # Worker processes' CPU time is not this process's, so only the wall clock is meaningful here.
    wall = np.median([r[0] for r in parallel_runs])
    print(
        f"{'end to end, 2 drives, 2 workers':34s} {2 * m / wall:6.1f} frames/s wall "
        f"({1000 * wall / (2 * m):5.1f} ms/frame)"
    )
    result.add(
        common.figure(
            "synthetic frames/s, end to end (generate, all files), 2 drives, 2 worker processes",
            2 * m / wall,
            "frames/s",
            "rate",
            dict(settings, workers=2, drives=2),
            reference,
            wall_s=[round(r[0], 3) for r in parallel_runs],
        )
    )
    result.finish()


if __name__ == "__main__":
    app.run(main)
