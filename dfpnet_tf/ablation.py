"""An ablation study with the project's own tools: every row of a table trained with several seeds
and scored on held-out synthetic drives.

    python -m dfpnet_tf.ablation --rows=experiments/ablation_demo.txt --out=ablation_out \
        --train_dir=demo_out/synth_train --test_dir=held_out --seeds=0,1

A rows file has one row per line, `name | flags`: the flags are added to the base experiment for that
row, so a row that turns one departure off names only that departure's flag. Lines starting with `#`
are comments. The base is `--base` when given, else the experiment a line `@base PATH` of the rows
file names (so that a study keeps the base it was measured with when the demo's experiment moves on),
else experiments/demo.cfg.

For every row and seed the driver runs `dfpnet-train` (as `python -m dfpnet_tf.training.cli`) into
`OUT/<row>/seed<k>` with `--train=seed=k`, then `dfpnet-eval` for depth, flow and pose on the drive
of `--test_dir`, and the trivial baselines once (a constant depth map, zero flow, zero motion;
scored by the same command). Every score goes to `OUT/results.jsonl` as it comes, so an interrupted
study keeps what it measured and a rerun skips the (row, seed) pairs already scored. The table
printed at the end (and written to `OUT/table.md`) gives each metric and its ratio to the baseline,
as the mean over the seeds and per seed.

A held-out root holds one drive, so that the model and the baselines are scored on the same frames.
To score the same trained runs on another held-out drive, train nothing and point a new study at
the old one:

    python -m dfpnet_tf.ablation --rows=experiments/ablation_demo.txt --out=ablation_drive2 \
        --runs_from=ablation_out --test_dir=held_out_2 --seeds=0,1

The evaluation files then go to `ablation_drive2/<row>/seed<k>`; the runs under `ablation_out` are
only read.
"""

import concurrent.futures
import glob
import json
import os
import shlex
import subprocess
import sys

from absl import app, flags

from dfpnet_tf.evaluation.baselines import DRIVE_GLOB, write_baselines

FLAGS = flags.FLAGS


def define_flags():
    """Registers the driver's flags. Called only when it runs as a script: tests import this module
    next to other absl tools (dfpnet_tf.export.infer also has an `--out`), and absl flags are
    process-global."""
    flags.DEFINE_string(
        "rows", None, "Rows file: one `name | flags` per line (flags added to --base for that row)."
    )
    flags.DEFINE_string(
        "base",
        None,
        "Base training experiment of every row (default: the rows file's `@base`, else "
        f"{DEFAULT_BASE}).",
    )
    flags.DEFINE_string("out", None, "Directory for the runs, results.jsonl and table.md.")
    flags.DEFINE_string(
        "train_dir", None, "Training data: a synthetic dataset root (dfpnet-synth --out)."
    )
    flags.DEFINE_string(
        "test_dir",
        None,
        "Held-out synthetic dataset root holding one drive (dfpnet-synth --sequences=1).",
    )
    flags.DEFINE_string(
        "runs_from",
        None,
        "Train nothing: score the runs of this earlier study (its <row>/seed<k> run directories) on "
        "--test_dir, with the evaluation files under --out.",
    )
    flags.DEFINE_list(
        "seeds", ["0", "1"], "Training seeds (TrainConfig.seed: initialisation and data order)."
    )
    flags.DEFINE_integer("height", 96, "Training and evaluation height (a multiple of 32).")
    flags.DEFINE_integer("width", 320, "Training and evaluation width (a multiple of 32).")
    flags.DEFINE_multi_string(
        "extra", [], "Flags added to every row's training, e.g. --extra=--train=max_minutes=20."
    )
    flags.DEFINE_integer("jobs", 1, "Runs trained at the same time.")
    flags.DEFINE_list("only", [], "Train only these rows (default: every row of the file).")
    flags.DEFINE_bool(
        "table_only", False, "Train nothing: print the table of what results.jsonl already holds."
    )


# (metric, baseline file, key in the table); lower is better for all of them.
METRICS = (
    ("abs_rel", "depth"),
    ("abs_rel_fg", "depth"),
    ("epe", "flow"),
    ("epe_fg", "flow"),
    ("ate_mean", "pose"),
)


DEFAULT_BASE = os.path.join("experiments", "demo.cfg")


def rows_base(path):
    """The experiment a rows file's `@base PATH` line names, or None; raises ValueError for a second
    `@base` line or one without a path."""
    base = None
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            line = line.strip()
            if not line.startswith("@base"):
                continue
            value = line[len("@base") :].strip()
            if not value or base is not None:
                raise ValueError(
                    f"{path}:{number}: expected one `@base PATH` line; received {line!r}"
                    + (f" after `@base {base}`" if base else "")
                )
            base = value
    return base


def read_rows(path):
    """Parses a rows file into an ordered list of (name, [flags]); raises ValueError naming a bad
    line."""
    rows = []
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith(("#", "@base")):
                continue
            if "|" not in line:
                raise ValueError(f"{path}:{number}: expected `name | flags`; received {line!r}")
            name, flag_text = (part.strip() for part in line.split("|", 1))
            if not name or not name.replace("_", "").replace("-", "").isalnum():
                raise ValueError(
                    f"{path}:{number}: row name must be letters, digits, _ or -; received {name!r}"
                )
            if name in dict(rows):
                raise ValueError(f"{path}:{number}: row {name!r} appears twice")
            rows.append((name, shlex.split(flag_text)))
    if not rows:
        raise ValueError(f"{path} names no rows")
    return rows


def drive_count(root, name, one=False):
    """The number of synthetic drives under `root`; raises app.UsageError when there is none, or,
    with `one`, more than one (the baselines and the pose protocol score a single drive)."""
    drives = sorted(glob.glob(os.path.join(root, DRIVE_GLOB)))
    if not drives:
        raise app.UsageError(f"--{name}={root} holds no synthetic drive ({DRIVE_GLOB})")
    if one and len(drives) > 1:
        raise app.UsageError(
            f"--{name}={root} holds {len(drives)} drives ({', '.join(map(os.path.basename, drives))}); "
            "a held-out root must hold one: render each held-out drive into a root of its own "
            "(dfpnet-synth --sequences=1) and score each with --runs_from"
        )
    return len(drives)


def _run(command, log_path):
    """Runs a command with its output in `log_path`; returns the exit code."""
    with open(log_path, "a", encoding="utf-8") as log:
        log.write(f"$ {' '.join(shlex.quote(c) for c in command)}\n")
        log.flush()
        env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL=os.environ.get("TF_CPP_MIN_LOG_LEVEL", "2"))
        return subprocess.run(
            command, stdout=log, stderr=subprocess.STDOUT, env=env, check=False
        ).returncode


def _scored(record, log_path, json_dir):
    """`record` with the `metrics` of dfpnet-eval's depth, flow and pose on `--test_dir` for the run
    `record["run_dir"]`, each table written to `json_dir/eval_<task>.json`; or with an `error` if a
    step failed."""
    run_dir = record["run_dir"]
    metrics = {}
    for task in ("depth", "flow", "pose"):
        json_out = os.path.join(json_dir, f"eval_{task}.json")
        code = _run(
            [
                sys.executable,
                "-m",
                "dfpnet_tf.evaluation.cli",
                f"--task={task}",
                f"--model={run_dir}",
                "--dataset=synthetic",
                f"--data_dir={FLAGS.test_dir}",
                f"--json_out={json_out}",
            ],
            log_path,
        )
        if code:
            return dict(record, error=f"evaluation failed; see {log_path}")
        with open(json_out, encoding="utf-8") as f:
            metrics.update(json.load(f))
    return dict(record, metrics=metrics)


def train_and_score(name, row_flags, seed, out, log_name="log.txt"):
    """Trains one (row, seed) and scores it; returns the results.jsonl record."""
    run_dir = os.path.join(out, name, f"seed{seed}")
    os.makedirs(run_dir, exist_ok=True)
    log_path = os.path.join(run_dir, log_name)
    command = [
        sys.executable,
        "-m",
        "dfpnet_tf.training.cli",
        f"--flagfile={FLAGS.base}",
        f"--run_dir={run_dir}",
        f"--data=data_dir={FLAGS.train_dir}",
        f"--data=height={FLAGS.height}",
        f"--data=width={FLAGS.width}",
        f"--train=seed={seed}",
        *row_flags,
        *FLAGS.extra,
    ]
    record = {
        "row": name,
        "seed": int(seed),
        "flags": row_flags + list(FLAGS.extra),
        "run_dir": run_dir,
    }
    if _run(command, log_path):
        return dict(record, error=f"training failed; see {log_path}")
    return _scored(record, log_path, run_dir)


def score_trained(name, row_flags, seed, out):
    """Scores the run `--runs_from/<name>/seed<k>` on `--test_dir` without training it; returns the
    results.jsonl record. Its evaluation files and log go to `out/<name>/seed<k>`."""
    run_dir = os.path.join(FLAGS.runs_from, name, f"seed{seed}")
    score_dir = os.path.join(out, name, f"seed{seed}")
    record = {"row": name, "seed": int(seed), "flags": row_flags, "run_dir": run_dir}
    if not os.path.exists(os.path.join(run_dir, "checkpoints", "checkpoint")):
        return dict(record, error=f"no trained run (checkpoints/checkpoint) in {run_dir}")
    os.makedirs(score_dir, exist_ok=True)
    return _scored(record, os.path.join(score_dir, "log.txt"), score_dir)


def score_baselines(out):
    """The trivial baselines on the held-out drive, scored once by dfpnet-eval in prediction-file
    mode."""
    path = os.path.join(out, "baselines.json")
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    baseline_dir = os.path.join(out, "baselines")
    drive = write_baselines(FLAGS.test_dir, baseline_dir, FLAGS.height, FLAGS.width)
    results = {}
    log_path = os.path.join(out, "baselines_log.txt")
    for task, pred, gt in (
        (
            "depth",
            os.path.join(baseline_dir, "constant_depth.npy"),
            os.path.join(drive, "proj_depth", "groundtruth", "image_02"),
        ),
        ("flow", os.path.join(baseline_dir, "zero_flow"), os.path.join(drive, "flow_occ")),
        ("pose", os.path.join(baseline_dir, "zero_motion.txt"), os.path.join(drive, "poses.txt")),
    ):
        json_out = os.path.join(baseline_dir, f"{task}.json")
        if _run(
            [
                sys.executable,
                "-m",
                "dfpnet_tf.evaluation.cli",
                f"--task={task}",
                f"--pred={pred}",
                f"--gt={gt}",
                f"--json_out={json_out}",
            ],
            log_path,
        ):
            raise SystemExit(f"scoring the {task} baseline failed; see {log_path}")
        with open(json_out, encoding="utf-8") as f:
            results[task] = json.load(f)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(results, f, indent=2, sort_keys=True)
    return results


def read_results(path):
    """The records of results.jsonl, the last one of each (row, seed)."""
    records = {}
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            for line in f:
                record = json.loads(line)
                records[record["row"], record["seed"]] = record
    return records


def table(rows, records, baselines):
    """Markdown table: per row, the mean over seeds of each metric and its ratio to the baseline."""
    present = [m for m, _ in METRICS if any(m in r.get("metrics", {}) for r in records.values())]
    header = "| row | seeds | " + " | ".join(f"{m} (x baseline)" for m in present) + " |"
    lines = [header, "|" + " --- |" * (2 + len(present))]
    lines.append(
        "| baseline | - | "
        + " | ".join(f"{baselines[dict(METRICS)[m]].get(m, float('nan')):.4f}" for m in present)
        + " |"
    )
    for name, _ in rows:
        runs = [r for (row, _), r in sorted(records.items()) if row == name and "metrics" in r]
        if not runs:
            continue
        cells = []
        for metric in present:
            values = [r["metrics"][metric] for r in runs if metric in r["metrics"]]
            base = baselines[dict(METRICS)[metric]].get(metric)
            if not values or not base:
                cells.append("-")
                continue
            mean = sum(values) / len(values)
            per_seed = " / ".join(f"{v / base:.2f}" for v in values)
            cells.append(f"{mean:.4f} ({mean / base:.2f}x; {per_seed})")
        seeds = ",".join(str(r["seed"]) for r in runs)
        lines.append(f"| {name} | {seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _checked_rows():
    """Checks the flags (raising app.UsageError naming the bad one), settles `--base`, and returns
    the rows of `--rows`."""
    needed = ("rows", "out", "test_dir") + (() if FLAGS.runs_from else ("train_dir",))
    for name in needed:
        if not getattr(FLAGS, name):
            raise app.UsageError(f"--{name} is required")
    if FLAGS.runs_from and os.path.abspath(FLAGS.runs_from) == os.path.abspath(FLAGS.out):
        raise app.UsageError(
            f"--runs_from and --out are both {FLAGS.out}: a rescoring needs its own --out"
        )
    for name in ("train_dir", "test_dir"):
        if getattr(FLAGS, name):
            drive_count(getattr(FLAGS, name), name, one=name == "test_dir")
    rows = read_rows(FLAGS.rows)
    if not FLAGS.base:
        FLAGS.base = rows_base(FLAGS.rows) or DEFAULT_BASE
    if not os.path.exists(FLAGS.base):
        raise app.UsageError(f"base experiment {FLAGS.base} does not exist")
    unknown = sorted(set(FLAGS.only) - {name for name, _ in rows})
    if unknown:
        raise app.UsageError(f"--only names rows that {FLAGS.rows} does not have: {unknown}")
    return rows


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    rows = _checked_rows()
    print(f"base experiment: {FLAGS.base}", flush=True)
    os.makedirs(FLAGS.out, exist_ok=True)
    results_path = os.path.join(FLAGS.out, "results.jsonl")
    baselines = score_baselines(FLAGS.out)
    done = read_results(results_path)
    todo = [
        (name, row_flags, int(seed))
        for name, row_flags in rows
        for seed in FLAGS.seeds
        if (not FLAGS.only or name in FLAGS.only)
        and "metrics" not in done.get((name, int(seed)), {})
        and not FLAGS.table_only
    ]
    scored = sum(
        "metrics" in done.get((name, int(seed)), {}) for name, _ in rows for seed in FLAGS.seeds
    )
    print(
        f"{len(todo)} runs to {'score' if FLAGS.runs_from else 'train'} ({len(rows)} rows x "
        f"{len(FLAGS.seeds)} seeds, {scored} already scored)",
        flush=True,
    )
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, FLAGS.jobs)) as pool:
        futures = [
            pool.submit(
                score_trained if FLAGS.runs_from else train_and_score,
                name,
                row_flags,
                seed,
                FLAGS.out,
            )
            for name, row_flags, seed in todo
        ]
        for future in concurrent.futures.as_completed(futures):
            record = future.result()
            with open(results_path, "a", encoding="utf-8") as f:
                f.write(json.dumps(record, sort_keys=True) + "\n")
            print(
                f"{record['row']} seed {record['seed']}: "
                + (
                    record["error"]
                    if "error" in record
                    else ", ".join(
                        f"{m} {record['metrics'][m]:.4f}"
                        for m, _ in METRICS
                        if m in record["metrics"]
                    )
                ),
                flush=True,
            )
    text = table(rows, read_results(results_path), baselines)
    with open(os.path.join(FLAGS.out, "table.md"), "w", encoding="utf-8") as f:
        f.write(text + "\n")
    print(text)


def run():
    define_flags()
    app.run(main)


if __name__ == "__main__":
    run()
