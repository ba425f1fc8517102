"""Measures the synthetic generator's speed at the training size (192x608): frames per second.

Two figures, each the median of `--repeats` runs:
  * render: `SyntheticSequence.frame` (ray casting, shading, flow, occlusion), in memory;
  * end to end: `generate` writing every file of the KITTI raw layout (images, depth, flow PNGs, .flo, masks).
Wall-clock and process CPU time are both printed: on a shared machine the wall clock includes waiting for a core.

    .venv/bin/python benchmarks/bench_synth.py --frames=40 --repeats=3
"""
import os
import shutil
import tempfile
import time

from absl import app
from absl import flags
import numpy as np

from data_pipeline.synth import SyntheticSequence, generate

flags.DEFINE_integer("height", 192, "Image height.")
flags.DEFINE_integer("width", 608, "Image width.")
flags.DEFINE_integer("frames", 40, "Frames per run.")
flags.DEFINE_integer("repeats", 3, "Runs per figure; the median is reported.")
flags.DEFINE_bool("moving_cars", True, "Render with moving cars (slightly more work).")
FLAGS = flags.FLAGS


def _timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def main(argv):
    del argv
    h, w, m = FLAGS.height, FLAGS.width, FLAGS.frames
    render_runs, write_runs, parallel_runs = [], [], []
    for r in range(FLAGS.repeats):
        seq = SyntheticSequence(r, m, h, w, seed=0, moving_cars=FLAGS.moving_cars)
        render_runs.append(_timed(lambda: [seq.frame(i) for i in range(m)]))
        out = tempfile.mkdtemp(prefix="bench_synth_")
        try:
            write_runs.append(_timed(lambda: generate(out, 1, m, h, w, seed=r, moving_cars=FLAGS.moving_cars)))
        finally:
            shutil.rmtree(out)
        out = tempfile.mkdtemp(prefix="bench_synth_")
        try:
            parallel_runs.append(_timed(lambda: generate(out, 2, m, h, w, seed=r, moving_cars=FLAGS.moving_cars,
                                                         workers=2)))
        finally:
            shutil.rmtree(out)
    print(f"{h}x{w}, {m} frames per run, {FLAGS.repeats} runs, moving_cars={FLAGS.moving_cars}, "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    for name, runs in (("render (in memory)", render_runs), ("end to end (generate, all files)", write_runs)):
        wall = np.median([r[0] for r in runs])
        cpu = np.median([r[1] for r in runs])
        print(f"{name:34s} {m / wall:6.1f} frames/s wall ({1000 * wall / m:5.1f} ms/frame), "
              f"{m / cpu:6.1f} frames/s per CPU-second ({1000 * cpu / m:5.1f} ms CPU/frame)")
    # Worker processes' CPU time is not this process's, so only the wall clock is meaningful here.
    wall = np.median([r[0] for r in parallel_runs])
    print(f"{'end to end, 2 drives, 2 workers':34s} {2 * m / wall:6.1f} frames/s wall "
          f"({1000 * wall / (2 * m):5.1f} ms/frame)")


if __name__ == "__main__":
    app.run(main)
