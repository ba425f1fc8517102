"""Quantisation error of the TFLite models: float32, dynamic-range and int8 against the float32
serving graph.

    python benchmarks/bench_quantization.py [--models=trained,default] [--run_dir=demo_out/run]
        [--test_dir=demo_out/synth_test] [--quantize=none,dynamic,int8] [--signature=serving_default]
        [--calibration_dir=demo_out/synth_train] [--frames=drives|synthetic]

For each model, the `--signature` of the serving graph (`savedmodel.DFPNetServing`, the graph the
SavedModel stores) is converted with `tflite.convert` exactly as `dfpnet-export --tflite` does (int8
calibrated on `tflite.REPRESENTATIVE_PAIRS` synthetic noise pairs, or with `--calibration_dir` on
frame pairs of synthetic drives), at the size of the test frames; every TFLite model runs in a child
process (`tflite.run_in_subprocess`, so a kernel abort is reported, not fatal) on every test pair,
and its outputs are compared with the float32 serving graph's on the same pairs:

- `trained`: the run directory's model (`load_model_from_run`), on the synthetic test drive's frame
  pairs.
- `default` / `tiny`: an untrained `DFPNetConfig()` / `DFPNetConfig.tiny()` (seed 0) on the same
  frames: its activations have no learned ranges, so its figures say little about a trained model.

With `--frames=synthetic` the test frames are `tflite.synthetic_frame_pairs` instead (by default the
2 pairs at 64x128 of tests/test_export_tflite.py).

Per output, over all pairs pooled: `mean_rel` = mean |q - f| / mean |f|, `max_abs` = max |q - f|,
plus the output's own measures: flow end-point difference (px, mean and 99th percentile), depth mean
|q - f| / f, occlusion mean |q - f|, pose translation / rotation max |q - f|. Where the test drive
has ground-truth flow (`flow_occ`, its valid pixels), every mode's flow EPE against it is printed
too, to set the quantisation error beside the model's own error. The `check` column is what
`tflite.check_outputs` (the export's agreement check) sees: its statistic for the output, worst over
the pairs, against `tflite.TOLERANCES`.
"""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np
import tensorflow as tf
from absl import app, flags

from dfpnet_tf import formats
from dfpnet_tf.evaluation import datasets
from dfpnet_tf.export import savedmodel, tflite
from dfpnet_tf.model import DFPNetConfig, build_dfpnet
from dfpnet_tf.training.checkpoint import load_model_from_run

FLAGS = flags.FLAGS
flags.DEFINE_list(
    "models",
    ["trained", "default"],
    "Models to measure: trained (--run_dir), default / tiny (untrained DFPNetConfig() / "
    "DFPNetConfig.tiny(), seed 0).",
)
flags.DEFINE_string("run_dir", "demo_out/run", "dfpnet-train run directory of the trained model.")
flags.DEFINE_string(
    "test_dir", "demo_out/synth_test", "Synthetic test drives (frame pairs and ground-truth flow)."
)
flags.DEFINE_list("quantize", list(tflite.QUANTIZATIONS), "TFLite quantisations to measure.")
flags.DEFINE_string("signature", savedmodel.DEFAULT_SIGNATURE, "Signature to convert and compare.")
flags.DEFINE_integer("max_pairs", 0, "Use only the first N test pairs (0 = all).")
flags.DEFINE_enum(
    "frames",
    "drives",
    ["drives", "synthetic"],
    "Test frames: the --test_dir drives, or tflite.synthetic_frame_pairs (no ground truth; the "
    "frames of tests/test_export_tflite.py with the defaults below).",
)
flags.DEFINE_list("synthetic_size", ["64", "128"], "Height, width of the synthetic frames.")
flags.DEFINE_integer("synthetic_pairs", 2, "Number of synthetic pairs.")
flags.DEFINE_integer("synthetic_seed", 9, "Seed of the synthetic pairs.")
flags.DEFINE_integer("threads", 2, "TFLite interpreter threads.")
flags.DEFINE_string(
    "calibration_dir",
    "",
    "int8 calibration on frame pairs of these synthetic drives (e.g. "
    "demo_out/synth_train) instead of the export's synthetic noise pairs.",
)


def _load_pairs(test_dir, max_pairs):
    """Test frame pairs as uint8 `[1, H, W, 3]` and their ground-truth flow (`[H, W, 2]`, valid
    `[H, W]`)."""
    items = datasets.flow_items("synthetic", test_dir)
    if max_pairs:
        items = items[:max_pairs]
    pairs, truths = [], []
    for item in items:
        image_t, image_t1 = datasets.read_rgb(item.image_t), datasets.read_rgb(item.image_t1)
        pairs.append((image_t[None], image_t1[None]))
        truths.append(formats.read_kitti_flow_png(item.gt))
    sizes = {p[0].shape for p in pairs}
    if len(sizes) != 1:
        raise ValueError(
            f"test frames of {test_dir!r} differ in size ({sorted(sizes)}); the TFLite size is fixed"
        )
    return pairs, truths


def _calibration_pairs(calibration_dir, height, width):
    """`tflite.REPRESENTATIVE_PAIRS` frame pairs spread evenly over the drives of
    `calibration_dir`."""
    items = datasets.flow_items("synthetic", calibration_dir)
    chosen = [items[int(i)] for i in np.linspace(0, len(items) - 1, tflite.REPRESENTATIVE_PAIRS)]
    pairs = [
        (datasets.read_rgb(item.image_t)[None], datasets.read_rgb(item.image_t1)[None])
        for item in chosen
    ]
    if any(p[0].shape != (1, height, width, 3) for p in pairs):
        raise ValueError(
            f"calibration frames of {calibration_dir!r} must be {height}x{width} like the test frames"
        )
    return pairs


def _pooled(outputs):
    """List of `{name: [1, ...]}` to `{name: [N, ...]}`."""
    return {name: np.concatenate([o[name] for o in outputs], axis=0) for name in outputs[0]}


def _flow_epe(flow, truths):
    """Mean EPE (px) of `[N, H, W, 2]` flow against the ground truth, over valid pixels."""
    errors = []
    for predicted, (truth, valid) in zip(flow, truths):
        epe = np.linalg.norm(predicted - truth, axis=-1)
        errors.append(epe[valid > 0])
    return float(np.mean(np.concatenate(errors)))


def _measures(reference, candidate):
    """The printed figures of one mode: per output, the `tflite.agreement` statistics and its own
    measures."""
    stats = tflite.agreement(reference, candidate)
    rows = {}
    for name, entry in stats.items():
        ref, cand = np.asarray(reference[name], np.float64), np.asarray(candidate[name], np.float64)
        extra = {}
        if name == "flow":
            epe = np.linalg.norm(cand - ref, axis=-1)
            extra = {"epe_mean_px": float(epe.mean()), "epe_p99_px": float(np.percentile(epe, 99))}
        elif name == "depth":
            extra = {"abs_rel": float(np.mean(np.abs(cand - ref) / ref))}
        elif name == "pose":
            diff = np.abs(cand - ref)
            extra = {
                "translation_max": float(diff[:, :3].max()),
                "rotation_max": float(diff[:, 3:].max()),
                "translation_scale": float(np.abs(ref[:, :3]).mean()),
                "rotation_scale": float(np.abs(ref[:, 3:]).mean()),
            }
        rows[name] = {**entry, **extra}
    return rows


def _format_extra(name, row):
    if name == "flow":
        return f"EPE mean {row['epe_mean_px']:.3g} px, p99 {row['epe_p99_px']:.3g} px"
    if name == "depth":
        return f"abs rel {row['abs_rel']:.3g}"
    if name == "pose":
        return (
            f"t max {row['translation_max']:.3g} (|t| mean {row['translation_scale']:.3g}), "
            f"r max {row['rotation_max']:.3g} (|r| mean {row['rotation_scale']:.3g})"
        )
    return ""


def _build(name):
    if name == "trained":
        return load_model_from_run(FLAGS.run_dir), f"trained ({FLAGS.run_dir})"
    if name in ("default", "tiny"):
        tf.keras.utils.set_random_seed(0)
        config = DFPNetConfig() if name == "default" else DFPNetConfig.tiny()
        return build_dfpnet(
            config
        ), f"DFPNetConfig{'()' if name == 'default' else '.tiny()'} untrained (seed 0)"
    raise ValueError(f"unknown model {name!r}; expected trained, default or tiny")


def _measure_model(name, pairs, truths):
    model, label = _build(name)
    serving = savedmodel.DFPNetServing(model)
    if FLAGS.signature not in serving.signatures:
        raise ValueError(
            f"unknown signature {FLAGS.signature!r}; the model has {serving.signatures}"
        )
    height, width = pairs[0][0].shape[1:3]
    function = serving.function(FLAGS.signature, (1, height, width, 3))
    references = [
        {k: v.numpy() for k, v in function(tf.constant(a), tf.constant(b)).items()}
        for a, b in pairs
    ]
    reference = _pooled(references)
    print(
        f"\n## {label}: {model.count_params()} parameters, signature {FLAGS.signature}, "
        f"{len(pairs)} {FLAGS.frames} test pairs at {height}x{width}",
        flush=True,
    )
    if truths and "flow" in reference:
        print(
            f"float32 serving graph: flow EPE against ground truth {_flow_epe(reference['flow'], truths):.3f} px",
            flush=True,
        )
    calibration = (
        _calibration_pairs(FLAGS.calibration_dir, height, width) if FLAGS.calibration_dir else None
    )
    print(
        f"int8 calibration: {FLAGS.calibration_dir or 'the export default (synthetic noise)'} "
        f"({tflite.REPRESENTATIVE_PAIRS} pairs)",
        flush=True,
    )
    print(
        "| mode | size | output | scale (mean abs) | mean_rel | max_abs | own measure | check (worst pair) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |", flush=True)
    results = {}
    for quantize in FLAGS.quantize:
        flatbuffer = tflite.convert(serving, FLAGS.signature, height, width, quantize, calibration)
        candidates = tflite.run_in_subprocess(flatbuffer, pairs, FLAGS.threads)
        candidate = _pooled(candidates)
        rows = _measures(reference, candidate)
        _, report = tflite.check_outputs(references, candidates, quantize)
        size = f"{len(flatbuffer) / 2**20:.2f} MiB"
        for output, row in rows.items():
            check = report[output]
            verdict = "ok" if check["value"] <= check["bound"] else "FAILS"
            print(
                f"| {quantize} | {size} | {output} | {row['scale']:.4g} | {row['mean_rel']:.3g} | "
                f"{row['max_abs']:.3g} | {_format_extra(output, row)} | {check['statistic']} "
                f"{check['value']:.3g} of {check['bound']:g}: {verdict} |",
                flush=True,
            )
        if truths and "flow" in candidate:
            epe = _flow_epe(candidate["flow"], truths)
            print(f"| {quantize} | | flow vs ground truth | | | | EPE {epe:.3f} px | |", flush=True)
        results[quantize] = rows
    return results


def main(argv):
    del argv
    for quantize in FLAGS.quantize:
        if quantize not in tflite.QUANTIZATIONS:
            raise ValueError(
                f"--quantize entries must be in {tflite.QUANTIZATIONS}; received {quantize!r}"
            )
    if FLAGS.frames == "drives":
        pairs, truths = _load_pairs(FLAGS.test_dir, FLAGS.max_pairs)
    else:
        if len(FLAGS.synthetic_size) != 2:
            raise ValueError(
                f"--synthetic_size must be HEIGHT,WIDTH; received {FLAGS.synthetic_size}"
            )
        height, width = (int(v) for v in FLAGS.synthetic_size)
        pairs = tflite.synthetic_frame_pairs(
            FLAGS.synthetic_pairs, height, width, seed=FLAGS.synthetic_seed
        )
        truths = None
    print(
        f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} (1/5/15 min) at start; "
        f"tensorflow {tf.__version__}",
        flush=True,
    )
    for name in FLAGS.models:
        _measure_model(name, pairs, truths)
    print(
        f"\nload: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} (1/5/15 min) at end",
        flush=True,
    )


if __name__ == "__main__":
    app.run(main)
