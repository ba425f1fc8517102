"""`dfpnet-synth`: writes procedural street sequences with exact ground truth in the KITTI raw
layout.

Example:
    dfpnet-synth --out=/tmp/synth --sequences=2 --frames=50 --height=192 --width=608 --seed=0 --moving_cars
    dfpnet-synth --out=/tmp/synth_classic --style=classic --frame_rate=30 --moving_cars
"""

import os
import time

from absl import app, flags, logging

from data_pipeline.synth import dataset
from dfpnet_tf import cli_help

FLAGS = flags.FLAGS
flags.DEFINE_string(
    "out", None, "Output directory (created if missing); the dataset goes to OUT/2000_01_01/."
)
flags.DEFINE_integer("sequences", 1, "Number of drives to render (>= 1).")
flags.DEFINE_integer(
    "frames", 20, "Frames per drive (>= 2: flow ground truth is written for frames 0..M-2)."
)
flags.DEFINE_integer("height", 192, "Image height in pixels (>= 1).")
flags.DEFINE_integer("width", 608, "Image width in pixels (>= 1).")
flags.DEFINE_integer("seed", 0, "Random seed (>= 0); the same arguments give the same bytes.")
flags.DEFINE_integer(
    "workers",
    min(2, os.cpu_count() or 1),
    "Processes rendering drives in parallel (the output bytes do not depend on it).",
)
flags.DEFINE_bool(
    "moving_cars", False, "Add independently moving cars (a lead car and oncoming traffic)."
)
flags.DEFINE_float(
    "frame_rate",
    10.0,
    "Frames per second (> 0): 10 is KITTI's rate, higher rates give smaller "
    "motions per pair. The camera drives at 0-15 m/s (kitti style) or about 10 m/s (classic).",
)
flags.DEFINE_string(
    "style",
    "kitti",
    "Scene style: 'kitti' (curving streets, speeds from near-stops to 15 m/s, "
    "textures with contrast at every scale, ground shadows) or 'classic' (a straight street at "
    "about 10 m/s with weak textures, the scenes of earlier versions, byte for byte).",
)
flags.DEFINE_integer(
    "margin",
    0,
    "Columns (>= 0) added at each side at the focal length of --width: the images are "
    "width + 2 margin wide, and their central --width columns show what a render without the "
    "margin shows. For training windows of --width columns (loss.crop_width) whose warps "
    "can follow the motion out of the window.",
)
flags.mark_flag_as_required("out")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected positional arguments: {argv[1:]}")
    try:
        dataset.check_arguments(
            FLAGS.sequences,
            FLAGS.frames,
            FLAGS.height,
            FLAGS.width,
            FLAGS.seed,
            FLAGS.frame_rate,
            FLAGS.style,
            FLAGS.margin,
        )
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    start = time.perf_counter()
    drives = dataset.generate(
        FLAGS.out,
        FLAGS.sequences,
        FLAGS.frames,
        FLAGS.height,
        FLAGS.width,
        FLAGS.seed,
        moving_cars=FLAGS.moving_cars,
        workers=FLAGS.workers,
        frame_rate=FLAGS.frame_rate,
        style=FLAGS.style,
        margin=FLAGS.margin,
    )
    seconds = time.perf_counter() - start
    frames = FLAGS.sequences * FLAGS.frames
    logging.info(
        "wrote %d drives, %d frames of %dx%d in %.1f s (%.1f frames/s) under %s",
        len(drives),
        frames,
        FLAGS.height,
        FLAGS.width + 2 * FLAGS.margin,
        seconds,
        frames / seconds,
        FLAGS.out,
    )
    print("\n".join(drives))


def run():
    """Console-script entry point (`dfpnet-synth`); `--help` lists this module's flags."""
    cli_help.run_tool(main, __name__)


if __name__ == "__main__":
    run()
