"""`dfpnet-data inspect`: checks a dataset on disk before a long run.

    dfpnet-data inspect --dataset=kitti_raw --data_dir=/data/kitti_raw [--json]
    dfpnet-data inspect --dataset=video --data_dir=clip.mp4 --data=fov_deg=90 --data=frame_stride=3

Reports the sequences, pairs, files skipped (each with its reason), pairs excluded on purpose and
warnings, the image sizes, and the K of the first pair before and after cropping/resizing to the
training size. Any other DataConfig field is set as in dfpnet-train, `--data=field=value`
(repeatable). With `--json` it prints one JSON object with the keys `dataset`, `data_dir`,
`sequences`, `pairs`, `skipped` (list of {path, reason}), `excluded`, `warnings`, `image_size` ([h,
w] of the first pair), `image_sizes` ({"HxW": pairs}), `training_size`, `K` ({"original", "resized"}
3x3 lists) and `ground_truth`.
Exit status 1 when the dataset has no usable pair.
"""

import collections
import json
import sys

from absl import app, flags

from dfpnet_tf import cli_help

flags.DEFINE_string("dataset", "synthetic", "Registry name of the dataset to inspect.")
flags.DEFINE_string("data_dir", None, "Root directory of the dataset.")
flags.DEFINE_bool("json", False, "Print the report as one JSON object instead of text.")
flags.DEFINE_integer("height", 192, "Training height used to show the resized K.")
flags.DEFINE_integer("width", 608, "Training width used to show the resized K.")
flags.DEFINE_string(
    "validate", "header", "'header' (PNG signature, IHDR, IEND) or 'decode' (also decode each PNG)."
)
flags.DEFINE_string("kitti_cameras", "02", "KITTI raw cameras, '02' or '02,03'.")
flags.DEFINE_bool("skip_static", True, "KITTI raw: leave out pairs whose camera did not move.")
flags.DEFINE_string("test_split_file", "", "KITTI raw: split file whose drives are excluded.")
flags.DEFINE_string("cityscapes_split", "train", "Cityscapes split directory.")
flags.DEFINE_float(
    "sintel_nominal_focal", 0.0, "Sintel focal length (px) to use without camdata_left/."
)
flags.DEFINE_multi_string(
    "data",
    [],
    "DataConfig override field=value (repeatable), applied after the flags "
    "above, e.g. fov_deg=90 or intrinsics=K.txt for dataset=video.",
)
FLAGS = flags.FLAGS


def build_report(config):
    """Scans `config.dataset` and returns the report dict (see the module docstring).

    Raises:
      ValueError / FileNotFoundError: from the registry and the readers.
    """
    import numpy as np

    from data_pipeline import registry
    from dfpnet_tf import geometry

    result = registry.get_dataset(config.dataset).scan(config.data_dir, config)
    sizes = collections.Counter(f"{r.image_hw[0]}x{r.image_hw[1]}" for r in result.records)
    report = {
        "dataset": config.dataset,
        "data_dir": config.data_dir,
        "sequences": result.num_sequences,
        "pairs": len(result.records),
        "skipped": [{"path": s.path, "reason": s.reason} for s in result.skipped],
        "excluded": dict(result.excluded),
        "warnings": list(result.warnings),
        "image_size": None,
        "image_sizes": dict(sizes),
        "training_size": [config.height, config.width],
        "K": None,
        "ground_truth": {"depth": result.depth_format or None, "flow": result.flow_format or None},
    }
    if result.records:
        first = result.records[0]
        h, w = first.image_hw
        kept = int(round(h * (1.0 - result.crop_bottom)))
        K = first.K_matrix()
        resized = geometry.resize_intrinsics(
            geometry.crop_intrinsics(K.astype(np.float32), 0, 0),
            (kept, w),
            (config.height, config.width),
        )
        report["image_size"] = [h, w]
        report["K"] = {
            "original": K.tolist(),
            "resized": np.asarray(resized, np.float64).round(6).tolist(),
        }
        if result.crop_bottom:
            report["crop_bottom"] = {"fraction": result.crop_bottom, "rows_kept": kept}
    return report


def _print_text(report):
    print(f"dataset {report['dataset']} at {report['data_dir']}")
    print(
        f"  sequences: {report['sequences']}   pairs: {report['pairs']}   skipped: {len(report['skipped'])}"
    )
    for skip in report["skipped"]:
        print(f"    skipped {skip['path']}: {skip['reason']}")
    for reason, count in report["excluded"].items():
        print(f"  excluded on purpose: {count} {reason}")
    for warning in report["warnings"]:
        print(f"  warning: {warning}")
    print(f"  image sizes (HxW: pairs): {report['image_sizes']}")
    print(f"  ground truth: {report['ground_truth']}")
    if report["K"]:
        print(f"  K of the first pair ({report['image_size'][0]}x{report['image_size'][1]}):")
        for row in report["K"]["original"]:
            print("    " + " ".join(f"{v:10.4f}" for v in row))
        print(f"  K after resizing to {report['training_size'][0]}x{report['training_size'][1]}:")
        for row in report["K"]["resized"]:
            print("    " + " ".join(f"{v:10.4f}" for v in row))


def main(argv):
    if len(argv) != 2 or argv[1] != "inspect":
        raise app.UsageError(
            f"expected the command 'inspect', got {argv[1:]}; "
            "usage: dfpnet-data inspect --dataset=NAME --data_dir=DIR [--json]"
        )
    if not FLAGS.data_dir:
        raise app.UsageError("--data_dir is required")
    from data_pipeline.config import DataConfig

    config = DataConfig(
        dataset=FLAGS.dataset,
        data_dir=FLAGS.data_dir,
        height=FLAGS.height,
        width=FLAGS.width,
        validate=FLAGS.validate,
        kitti_cameras=FLAGS.kitti_cameras,
        skip_static=FLAGS.skip_static,
        test_split_file=FLAGS.test_split_file,
        cityscapes_split=FLAGS.cityscapes_split,
        sintel_nominal_focal=FLAGS.sintel_nominal_focal,
    )
    if FLAGS.data:
        from dfpnet_tf.training.config import apply_overrides

        config = apply_overrides(config, FLAGS.data, "data")
    report = build_report(config)
    if FLAGS.json:
        print(json.dumps(report, indent=2))
    else:
        _print_text(report)
    return 0 if report["pairs"] else 1


def run():
    """Console-script entry point (`dfpnet-data`); `--help` lists this module's flags."""
    cli_help.run_tool(main, __name__)


if __name__ == "__main__":
    sys.exit(run())
