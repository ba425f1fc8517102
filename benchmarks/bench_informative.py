"""How informative synthetic drives are for a photometric loss: a flow field optimised directly on
frame pairs.

No network: for each of a few pairs of one held-out drive, a flow field defined on a coarse grid
(1/8 of the image by default, bilinearly upsampled) is optimised with Adam to minimise the
multi-scale image reconstruction loss of DFPNet (L_ir on levels 0..3): at level l the grayscale
frames are area-downsampled by 2^l and the flow is divided by 2^l, `I_{t+1}` is warped with
`dfpnet_tf.sampling.warp_with_flow`, and the Charbonnier penalty
`dfpnet_tf.losses.charbonnier_penalty` is averaged over the pixels that land inside the image. Data
on which a photometric loss can learn flow lets this optimisation find the ground-truth motion; data
whose texture is too weak for the motion leaves it near zero flow.

Printed per scene style and frame rate: the end-point error of zero flow and of the optimised flow,
their ratio, and the correlation of the optimised flow with the ground truth (u and v pooled), on
the pixels that are visible in both frames, per pair and as the median over the pairs. The median
time `SyntheticSequence.frame` takes per frame (rendering and ground truth; the configurations
render in turn, pair by pair, so they share the load) is a figure too, with the reference
convolution of benchmarks/common.py timed beside it. Pairs are taken at the same times of the drive
for every frame rate (10 Hz: KITTI).

    .venv/bin/python benchmarks/bench_informative.py [--styles=classic,kitti] [--frame_rates=10,30]
        [--pairs=8] [--steps=300] [--seed=7] [--data_dir=OUT] [--json_out=PATH]
"""

import glob
import os
import statistics
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import common
import cv2
import numpy as np
from absl import app, flags

flags.DEFINE_list("styles", ["classic", "kitti"], "Scene styles to render (dfpnet-synth --style).")
flags.DEFINE_list(
    "frame_rates", ["10"], "Frame rates (Hz) to render each style at; KITTI records at 10."
)
flags.DEFINE_integer("pairs", 8, "Frame pairs per drive, spread evenly over the drive.")
flags.DEFINE_float("seconds", 5.0, "Length of the held-out drive in seconds (50 frames at 10 Hz).")
flags.DEFINE_integer("steps", 300, "Adam steps per pair.")
flags.DEFINE_float("learning_rate", 0.25, "Adam learning rate, in pixels of flow per step.")
flags.DEFINE_integer(
    "grid_stride", 8, "The flow is defined on a grid this many times coarser than the image."
)
flags.DEFINE_enum(
    "penalty",
    "charbonnier",
    ["charbonnier", "census"],
    "Per-pixel penalty of L_ir: the paper's Charbonnier of the intensity difference, or the census "
    "distance (LossConfig.ir_penalty).",
)
flags.DEFINE_integer("levels", 4, "Pyramid levels of the loss (levels 0 .. levels-1).")
flags.DEFINE_integer("height", 96, "Image height.")
flags.DEFINE_integer("width", 320, "Image width.")
flags.DEFINE_integer(
    "seed", 7, "dfpnet-synth seed of the held-out drive (the demo trains on 0 and tests on 1)."
)
flags.DEFINE_integer("drive", 0, "Index of the held-out drive within the seed.")
flags.DEFINE_bool("moving_cars", True, "Render with moving cars, as the demo does.")
flags.DEFINE_string(
    "data_dir",
    None,
    "Instead of rendering: probe drive --drive of this dfpnet-synth output "
    "directory (frame pairs and flow_noc ground truth read from disk; --styles and --frame_rates "
    "are ignored).",
)
flags.DEFINE_integer(
    "reference_repeats", 5, "Timed calls of the reference convolution before and after."
)
flags.DEFINE_string(
    "json_out", None, "Also write the results as JSON to this path (see benchmarks/common.py)."
)
FLAGS = flags.FLAGS


def _pair_starts(frames, pairs, frame_rate):
    """First frame of each pair, at `frame_rate`: `pairs` times spread evenly over a drive of
    `frames` frames at 10 Hz."""
    last = max(frames - 2, 0) * frame_rate / 10.0
    return [int(round(s)) for s in np.linspace(0.0, last, pairs)]


def _rendered_pairs(configs):
    """Renders the pairs of the held-out drive for every (style, frame rate) in `configs`.

    The configurations take turns pair by pair, so that their render times share the machine's load
    alike.

    Returns:
        (pairs, seconds): dicts keyed by configuration. pairs: list of (rgb_t, rgb_t1 uint8
        [H, W, 3], flow float32 [H, W, 2], valid bool [H, W] = in view and not occluded, start
        frame); seconds: the time of each `SyntheticSequence.frame` call (rendering and ground
        truth).
    """
    from data_pipeline.synth import SyntheticSequence

    kitti_frames = max(int(round(FLAGS.seconds * 10.0)), 2)
    drives = {}
    for style, rate in configs:
        starts = _pair_starts(kitti_frames, FLAGS.pairs, rate)
        drives[style, rate] = (
            starts,
            SyntheticSequence(
                FLAGS.drive,
                starts[-1] + 2,
                FLAGS.height,
                FLAGS.width,
                FLAGS.seed,
                moving_cars=FLAGS.moving_cars,
                frame_rate=rate,
                style=style,
            ),
        )
    pairs = {config: [] for config in configs}
    seconds = {config: [] for config in configs}
    for k in range(FLAGS.pairs):
        for config in configs:
            starts, sequence = drives[config]
            begin = time.perf_counter()
            first = sequence.frame(starts[k])
            middle = time.perf_counter()
            second = sequence.frame(starts[k] + 1)
            seconds[config] += [middle - begin, time.perf_counter() - middle]
            valid = first["in_view"] & ~first["occluded"]
            pairs[config].append((first["rgb"], second["rgb"], first["flow"], valid, starts[k]))
    return pairs, seconds


def _read_pairs(data_dir, drive):
    """The pairs of drive `drive` of a dfpnet-synth directory, chosen as `_rendered_pairs` chooses
    them."""
    from data_pipeline.synth import DATE, drive_name
    from dfpnet_tf import formats

    drive_dir = os.path.join(data_dir, DATE, drive_name(drive))
    flows = sorted(glob.glob(os.path.join(drive_dir, "flow_noc", "*.png")))
    if not flows:
        raise FileNotFoundError(
            f"no flow_noc/*.png under {drive_dir}: expected a drive written by dfpnet-synth"
        )
    starts = sorted(set(int(round(s)) for s in np.linspace(0, len(flows) - 1, FLAGS.pairs)))
    pairs = []
    for start in starts:
        images = []
        for index in (start, start + 1):
            path = os.path.join(drive_dir, "image_02", "data", f"{index:010d}.png")
            image = cv2.imread(path)
            if image is None:
                raise FileNotFoundError(
                    f"{path} is missing: the drive needs frame {index} for the pair {start}"
                )
            images.append(image[..., ::-1])
        flow, valid = formats.read_kitti_flow_png(flows[start])
        pairs.append((images[0], images[1], flow.astype(np.float32), valid, start))
    return pairs


def optimise_flow(rgb_t, rgb_t1, steps, learning_rate, grid_stride, levels, penalty="charbonnier"):
    """Minimises the multi-scale L_ir over a coarse flow grid, from zero flow.

    Args:
        rgb_t: uint8 [H, W, 3] frame t; rgb_t1: uint8 [H, W, 3] frame t + 1 (H and W divisible by
            2^(levels-1)).
        steps: Adam steps.
        learning_rate: Adam learning rate (pixels per step).
        grid_stride: the flow grid has ceil(H / grid_stride) x ceil(W / grid_stride) nodes.
        levels: pyramid levels of the loss.
        penalty: "charbonnier" or "census", the per-pixel error of L_ir.

    Returns:
        (flow float32 [H, W, 2] in pixels, the final loss).
    """
    import tensorflow as tf

    from dfpnet_tf import losses, sampling

    height, width = rgb_t.shape[:2]
    if height % 2 ** (levels - 1) or width % 2 ** (levels - 1):
        raise ValueError(
            f"image size {height}x{width} is not divisible by 2^{levels - 1} for {levels} levels"
        )
    gray = [
        tf.image.rgb_to_grayscale(tf.constant(image[None], tf.float32) / 255.0)
        for image in (rgb_t, rgb_t1)
    ]
    sizes = [(height >> level, width >> level) for level in range(levels)]
    pyramid = [
        [
            g if level == 0 else tf.image.resize(g, size, method="area")
            for level, size in enumerate(sizes)
        ]
        for g in gray
    ]
    grid = tf.Variable(tf.zeros([1, -(-height // grid_stride), -(-width // grid_stride), 2]))
    optimizer = tf.keras.optimizers.Adam(learning_rate)

    def upsampled(size, level):
        return tf.image.resize(grid, size, method="bilinear") / 2.0**level

    @tf.function
    def step():
        with tf.GradientTape() as tape:
            total = 0.0
            for level, size in enumerate(sizes):
                warped, valid = sampling.warp_with_flow(pyramid[1][level], upsampled(size, level))
                if penalty == "census":
                    error, interior = losses.census_error(pyramid[0][level], warped)
                    valid = valid * interior
                else:
                    error = losses.charbonnier_penalty(pyramid[0][level] - warped)
                total += losses.masked_mean(error, valid)[0]
            loss = total / len(sizes)
        optimizer.apply_gradients([(tape.gradient(loss, grid), grid)])
        return loss

    loss = None
    for _ in range(steps):
        loss = step()
    return upsampled(sizes[0], 0)[0].numpy(), float(loss)


def flow_scores(flow, gt, valid):
    """Scores of `flow` [H, W, 2] against `gt` [H, W, 2] on the pixels of `valid` [H, W]: EPE of
    zero flow and of `flow`, their ratio (comparable across motions of different sizes; 0 for no
    motion), and the correlation of `flow` with `gt` (u and v pooled; 0 where either is
    constant)."""
    zero_epe = float(np.linalg.norm(gt, axis=-1)[valid].mean())
    epe = float(np.linalg.norm(flow - gt, axis=-1)[valid].mean())
    predicted, truth = flow[valid].ravel(), gt[valid].ravel()
    correlation = (
        float(np.corrcoef(predicted, truth)[0, 1])
        if predicted.std() > 0 and truth.std() > 0
        else 0.0
    )
    return {
        "zero_epe": zero_epe,
        "epe": epe,
        "epe_ratio": epe / zero_epe if zero_epe > 0 else 0.0,
        "correlation": correlation,
    }


_SCORES = ("zero_epe", "epe", "epe_ratio", "correlation")


def _header():
    return f"{'zero-flow EPE':>14s} {'optimised EPE':>14s} {'EPE ratio':>10s} {'correlation':>12s}"


def _scores_line(scores):
    return (
        f"{scores['zero_epe']:14.2f} {scores['epe']:14.2f} {scores['epe_ratio']:10.3f} "
        f"{scores['correlation']:12.3f}"
    )


def _probe(label, pairs, result):
    """Optimises every pair, prints its table, records it in `result`; returns the medians."""
    rows = []
    for rgb_t, rgb_t1, gt, valid, start in pairs:
        flow, loss = optimise_flow(
            rgb_t,
            rgb_t1,
            FLAGS.steps,
            FLAGS.learning_rate,
            FLAGS.grid_stride,
            FLAGS.levels,
            FLAGS.penalty,
        )
        rows.append(
            dict(flow_scores(flow, gt, valid), pair=start, loss=loss, visible=float(valid.mean()))
        )
    medians = {key: statistics.median(row[key] for row in rows) for key in _SCORES}
    print(f"\n{label}: {len(rows)} pairs, {FLAGS.height}x{FLAGS.width}, {FLAGS.steps} Adam steps")
    print(f"{'pair':>6s} {_header()} {'visible':>8s}")
    for row in rows:
        print(f"{row['pair']:6d} {_scores_line(row)} {row['visible']:8.2f}")
    print(f"{'median':>6s} {_scores_line(medians)}")
    result.detail(label, {"median": medians, "pairs": rows})
    return medians


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected positional arguments: {argv[1:]}")
    if FLAGS.pairs < 1 or FLAGS.steps < 1:
        raise app.UsageError(
            f"--pairs and --steps must be >= 1, got {FLAGS.pairs} and {FLAGS.steps}"
        )
    settings = {
        "height": FLAGS.height,
        "width": FLAGS.width,
        "pairs": FLAGS.pairs,
        "seconds": FLAGS.seconds,
        "steps": FLAGS.steps,
        "learning_rate": FLAGS.learning_rate,
        "grid_stride": FLAGS.grid_stride,
        "levels": FLAGS.levels,
        "penalty": FLAGS.penalty,
        "seed": FLAGS.seed,
        "drive": FLAGS.drive,
        "moving_cars": FLAGS.moving_cars,
        "data_dir": FLAGS.data_dir,
    }
    if not FLAGS.data_dir:
        from data_pipeline.synth import check_arguments

        for style in FLAGS.styles:
            for rate in FLAGS.frame_rates:
                check_arguments(1, 2, FLAGS.height, FLAGS.width, FLAGS.seed, float(rate), style)
    result = common.ResultFile(FLAGS.json_out, "informative", settings)
    if FLAGS.data_dir:
        _probe(
            f"{FLAGS.data_dir} drive {FLAGS.drive}",
            _read_pairs(FLAGS.data_dir, FLAGS.drive),
            result,
        )
        result.finish()
        return
    conv = common.ReferenceConv()
    references = [
        result.add_reference(conv.measure(FLAGS.reference_repeats, label="before rendering"))
    ]
    configs = [(style, float(rate)) for style in FLAGS.styles for rate in FLAGS.frame_rates]
    pairs, seconds = _rendered_pairs(configs)
    references.append(
        result.add_reference(conv.measure(FLAGS.reference_repeats, label="after rendering"))
    )
    reference = common.pooled_reference(references, "pooled, before and after rendering")
    summary = []
    for style, rate in configs:
        medians = _probe(f"style={style}, {rate:g} Hz", pairs[style, rate], result)
        summary.append((style, rate, medians, statistics.median(seconds[style, rate])))
        result.add(
            common.figure(
                f"render time per frame, style={style}, {rate:g} Hz",
                1000 * summary[-1][3],
                "ms",
                "time",
                dict(settings, style=style, frame_rate=rate),
                reference,
                frames_timed=len(seconds[style, rate]),
            )
        )
    print(
        f"\nsummary (medians over pairs; render time: median over the {2 * FLAGS.pairs} rendered frames)"
    )
    print(f"{'style':>8s} {'rate':>5s} {_header()} {'render ms':>10s}")
    for style, rate, medians, render_s in summary:
        print(f"{style:>8s} {rate:5g} {_scores_line(medians)} {1000 * render_s:10.1f}")
    result.finish()


if __name__ == "__main__":
    app.run(main)
