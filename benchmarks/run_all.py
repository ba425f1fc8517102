"""`make bench`: every benchmark of the project in one process tree, gathered into ONE JSON file.

Each benchmark runs as a child process of this one (separate processes keep each peak RSS separate
and every TensorFlow runtime clean), one after another, with `--json_out` pointing into
`<out dir>/parts/`; this process only starts them, shows their progress and assembles their files.
It never imports TensorFlow. Every figure comes with the settings it was measured with and with a
ratio to the reference convolution measured in the same process (benchmarks/common.py), so figures
of runs under different loads can be compared; the reference alone also runs first and last, to show
how the machine's speed moved.

The `default` preset fits the 15-minute budget of `make bench` on the 2-core machine: it keeps the
full-size inference, data, synthesis and export benchmarks, with fewer timed repeats than their own
defaults and TFLite in float32 only, and measures training at a REDUCED batch: 4 pairs in 2
micro-batches of 2 pairs (the paper's share per GPU; the full-size command, batch 16 in 8
micro-batches, takes about a minute per step). The `smoke` preset runs every benchmark at tiny
sizes, for tests. The full-size commands of docs/RESULTS.md stay as they are.

A benchmark that fails (non-zero exit, a missing or incomplete JSON, a timeout) keeps the figures it
wrote before failing; its error goes into the JSON and the run carries on; the exit status is
then 1. A stage may use what is left of `--budget_s` minus `STOP_MARGIN_S` (for stopping a stage and
writing the JSON): a stage still running then is stopped, and the stages after it are recorded as
not run.

    .venv/bin/python benchmarks/run_all.py [--preset=default] [--out=bench_out/bench.json] [--budget_s=900]
        [--only=model,train] [--stage_flag=train:--steps=5] [--list]
"""

import dataclasses
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time

import common
from absl import app, flags

BENCH_DIR = os.path.dirname(os.path.abspath(__file__))
REPO_DIR = os.path.dirname(BENCH_DIR)

FLAGS = flags.FLAGS


def define_flags():
    """Registers this script's flags. Called only when it runs as a script: tests import run_all
    next to other absl tools (dfpnet_tf.export.infer also has an `--out`), and absl flags are
    process-global."""
    flags.DEFINE_enum(
        "preset",
        "default",
        ["default", "smoke"],
        "Stage settings: 'default' for `make bench` (fits 15 minutes), 'smoke' for tiny sizes.",
    )
    flags.DEFINE_string(
        "out",
        os.path.join("bench_out", "bench.json"),
        "The combined JSON; per-benchmark files and logs go beside it, in parts/ and logs/.",
    )
    flags.DEFINE_float("budget_s", 900.0, "Wall-clock budget of the whole run, in seconds.")
    flags.DEFINE_list("only", [], "Run only these stages (default: all of the preset).")
    flags.DEFINE_multi_string(
        "stage_flag", [], "NAME:--flag=value, appended to stage NAME's command (repeatable)."
    )
    flags.DEFINE_float(
        "heartbeat_s", 60.0, "Print a progress line when a stage has been silent this long."
    )
    flags.DEFINE_bool(
        "list", False, "Print the stages of the preset with their commands, and exit."
    )


@dataclasses.dataclass(frozen=True)
class Stage:
    """One benchmark run: `python <script> <args> --json_out=<parts>/<name>.json`."""

    name: str
    script: str
    args: tuple
    description: str


# Stopping a stage (SIGTERM, up to 10 s, SIGKILL) and writing the JSON must also fit in the budget.
STOP_MARGIN_S = 15.0


def _stage(name, script, description, *args):
    return Stage(name, os.path.join(BENCH_DIR, script), tuple(args), description)


PRESETS = {
    "default": (
        # The cheap stages first: on a crowded machine the budget runs out in the last stages.
        _stage(
            "reference_start",
            "bench_reference.py",
            "reference convolution, start of the run",
            "--repeats=5",
            "--label=start of the run",
        ),
        _stage(
            "data",
            "bench_data.py",
            "input pipeline pairs/s, 375x1242 PNGs to 192x608, batch 8",
            "--frames=48",
            "--batches=6",
            "--repeats=3",
        ),
        _stage(
            "synth", "bench_synth.py", "synthetic frames/s at 192x608", "--frames=20", "--repeats=3"
        ),
        _stage(
            "model",
            "bench_model.py",
            "forward latency and achieved GFLOP/s, paper model, 1x192x608",
            "--model_preset=paper",
            "--height=192",
            "--width=608",
            "--rounds=5",
        ),
        # REDUCED: batch 4 in 2 micro-batches of 2 pairs instead of the paper's 16 (8
        # micro-batches), 3 timed steps. The slice of 2 pairs is the one of the full-size command,
        # but the peak RSS is not: 4.2 GiB here against 7.0 GiB at batch 16 (docs/RESULTS.md), so
        # neither figure stands for the other.
        # Before the export: both write each figure as it is measured, but the export's first rows
        # come sooner, so a budget running out during the export still leaves figures of both.
        _stage(
            "train",
            "bench_train.py",
            "training step time, pairs/s, peak RSS; paper model at REDUCED batch 4",
            "--model_preset=paper",
            "--batch=4",
            "--micro_batches=2",
            "--height=192",
            "--width=608",
            "--steps=3",
        ),
        # TFLite float32 only: each conversion of the full model takes about half a minute, and the
        # dynamic-range models' interpreter slowed down by up to 60x when the machine was
        # oversubscribed.
        _stage(
            "export",
            "bench_export.py",
            "latency of each export signature, SavedModel and TFLite float32, 1x192x608",
            "--config=default",
            "--height=192",
            "--width=608",
            "--repeats=5",
            "--quantize=",
        ),
        _stage(
            "reference_end",
            "bench_reference.py",
            "reference convolution, end of the run",
            "--repeats=5",
            "--label=end of the run",
        ),
    ),
    "smoke": (
        _stage(
            "reference_start",
            "bench_reference.py",
            "reference convolution (smoke)",
            "--repeats=2",
            "--warmup=1",
            "--label=start of the run",
        ),
        _stage(
            "model",
            "bench_model.py",
            "tiny model, 1x64x128 (smoke)",
            "--model_preset=tiny",
            "--height=64",
            "--width=128",
            "--rounds=2",
            "--warmup=1",
            "--noheads_alone",
        ),
        _stage(
            "data",
            "bench_data.py",
            "input pipeline, 6 frames a drive, 64x192 (smoke)",
            "--frames=6",
            "--batches=2",
            "--repeats=1",
            "--batch_size=2",
            "--height=64",
            "--width=192",
            "--reference_repeats=1",
        ),
        _stage(
            "synth",
            "bench_synth.py",
            "synthetic frames, 64x192 (smoke)",
            "--frames=3",
            "--repeats=1",
            "--height=64",
            "--width=192",
            "--reference_repeats=1",
        ),
        _stage(
            "export",
            "bench_export.py",
            "tiny config, 1x64x128, TFLite float32 only (smoke)",
            "--config=tiny",
            "--height=64",
            "--width=128",
            "--repeats=2",
            "--warmup=1",
            "--quantize=",
            "--reference_repeats=1",
        ),
        _stage(
            "train",
            "bench_train.py",
            "tiny model, batch 2, 64x128 (smoke)",
            "--model_preset=tiny",
            "--batch=2",
            "--height=64",
            "--width=128",
            "--steps=1",
            "--reference_repeats=1",
        ),
        _stage(
            "reference_end",
            "bench_reference.py",
            "reference convolution (smoke)",
            "--repeats=2",
            "--warmup=1",
            "--label=end of the run",
        ),
    ),
}


def select_stages(stages, only=(), stage_flags=()):
    """The stages to run, in preset order, with extra flags appended.

    Args:
      stages: the preset's `Stage`s.
      only: names to keep (empty: all).
      stage_flags: strings "NAME:--flag=value".

    Returns:
      a list of `Stage`s.

    Raises:
      ValueError: an unknown stage name in `only` or `stage_flags`, or a malformed stage flag.
    """
    names = [stage.name for stage in stages]
    unknown = sorted(set(only) - set(names))
    if unknown:
        raise ValueError(f"unknown stage(s) {unknown} in --only; the stages are {names}")
    extra = {}
    for item in stage_flags:
        name, sep, value = item.partition(":")
        if not sep or not value.startswith("--"):
            raise ValueError(f"--stage_flag {item!r} is not of the form NAME:--flag=value")
        if name not in names:
            raise ValueError(
                f"unknown stage {name!r} in --stage_flag {item!r}; the stages are {names}"
            )
        extra.setdefault(name, []).append(value)
    return [
        dataclasses.replace(stage, args=stage.args + tuple(extra.get(stage.name, ())))
        for stage in stages
        if not only or stage.name in only
    ]


def _clock(seconds):
    seconds = max(0, int(round(seconds)))
    return f"{seconds // 60}:{seconds % 60:02d}"


def _git_state():
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO_DIR, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO_DIR,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "modified_files": None}
    return {"commit": commit or None, "modified_files": len(dirty.splitlines()) if dirty else 0}


def _tail(path, lines=15):
    try:
        with open(path, errors="replace") as f:
            return f.readlines()[-lines:]
    except OSError:
        return []


def _read_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        return {"unreadable": f"{type(e).__name__}: {e}"}


class _Echo(threading.Thread):
    """Copies a child's stdout to its log and to the console, indented, noting when the last line
    came."""

    def __init__(self, pipe, log_path, prefix, echo):
        super().__init__(daemon=True)
        self.pipe, self.log_path, self.prefix, self.echo = pipe, log_path, prefix, echo
        self.last_output = time.monotonic()

    def run(self):
        with open(self.log_path, "a") as log:
            for line in iter(self.pipe.readline, ""):
                log.write(line)
                log.flush()
                if self.echo:
                    print(f"    {self.prefix}| {line.rstrip()}", flush=True)
                self.last_output = time.monotonic()


def run_stage(
    stage, parts_dir, logs_dir, deadline, clock, python=sys.executable, heartbeat_s=60.0, echo=True
):
    """Runs one stage as a child process until it ends or `deadline` passes.

    Args:
      stage: the `Stage`.
      parts_dir: where the child writes its JSON.
      logs_dir: where its stdout and stderr go (`<name>.log`).
      deadline: `time.monotonic()` value after which the child is stopped.
      clock: a function returning the progress prefix (elapsed / budget) for heartbeat lines.
      python: the interpreter.
      heartbeat_s: silence after which a progress line is printed.
      echo: copy the child's stdout to the console.

    Returns:
      the stage record: name, description, command, started_utc, wall_s, returncode, timed_out,
      peak_rss_gib (from the kernel's accounting of the child), log, result (the child's JSON,
      possibly partial, or None) and error (None when the stage succeeded).
    """
    json_path = os.path.join(parts_dir, f"{stage.name}.json")
    log_path = os.path.join(logs_dir, f"{stage.name}.log")
    for path in (json_path, log_path):
        if os.path.exists(path):
            os.remove(path)
    command = [python, stage.script, *stage.args, f"--json_out={json_path}"]
    record = {
        "name": stage.name,
        "description": stage.description,
        "command": command,
        "started_utc": common.utc_now(),
        "log": log_path,
    }
    env = dict(
        os.environ,
        PYTHONUNBUFFERED="1",
        TF_CPP_MIN_LOG_LEVEL=os.environ.get("TF_CPP_MIN_LOG_LEVEL", "2"),
    )
    start = time.monotonic()
    timed_out = False
    reaped = None
    with open(log_path, "a") as stderr_log:
        # A session of its own, so that stopping the stage also stops its workers (bench_synth forks
        # two).
        proc = subprocess.Popen(
            command,
            cwd=REPO_DIR,
            env=env,
            stdout=subprocess.PIPE,
            stderr=stderr_log,
            text=True,
            start_new_session=True,
        )
        # From here on a Ctrl-C must reach the handler below, which stops the child: the child may
        # already be running its benchmark while this thread is still starting the reader.
        try:
            reader = _Echo(proc.stdout, log_path, stage.name, echo)
            reader.start()
            last_beat = start
            while reaped is None:
                # wait4 rather than Popen.wait: it also returns the child's resource use
                # (its peak RSS).
                pid, status, rusage = os.wait4(proc.pid, os.WNOHANG)
                if pid:
                    reaped = status, rusage
                    break
                now = time.monotonic()
                if now > deadline:
                    timed_out = True
                    reaped = _stop(proc.pid)
                    break
                if now - max(reader.last_output, last_beat) > heartbeat_s:
                    print(
                        f"  {clock()} {stage.name} still running, {_clock(now - start)} in this stage",
                        flush=True,
                    )
                    last_beat = now
                time.sleep(0.2)
        except BaseException:
            # Ctrl-C or any error here: the child must not outlive this process.
            if reaped is None:
                _stop(proc.pid)
            proc.returncode = -1
            raise
        status, rusage = reaped
        proc.returncode = os.waitstatus_to_exitcode(status)
        reader.join(timeout=10)
        if not reader.is_alive():
            # Else something outside the stopped group still holds the pipe: closing it would block
            # until that process ends, so leave it to the garbage collector.
            proc.stdout.close()
    record["wall_s"] = round(time.monotonic() - start, 2)
    record["returncode"] = proc.returncode
    record["timed_out"] = timed_out
    record["peak_rss_gib"] = round(rusage.ru_maxrss / 2**20, 3)  # KiB on Linux
    result = _read_json(json_path)
    record["result"] = result
    record["error"] = _stage_error(proc.returncode, timed_out, result, deadline - start, log_path)
    return record


def _stop(pid):
    """Stops the child `pid` and its process group: SIGTERM, SIGKILL after 10 s; returns its wait4
    status.

    Returns:
      (status, rusage) of the reaped child.
    """
    try:
        os.killpg(pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    reaped = None
    for _ in range(50):
        done, status, rusage = os.wait4(pid, os.WNOHANG)
        if done:
            reaped = status, rusage
            break
        time.sleep(0.2)
    try:
        # Also whatever the child had started and left behind in its group.
        os.killpg(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    if reaped is None:
        _, status, rusage = os.wait4(pid, 0)
        reaped = status, rusage
    return reaped


def _stage_error(returncode, timed_out, result, allowed_s, log_path):
    if timed_out:
        return f"stopped: still running when the run's budget ran out ({allowed_s:.0f} s were left for it)"
    problems = []
    if returncode != 0:
        problems.append(
            f"exit code {returncode}" if returncode > 0 else f"killed by signal {-returncode}"
        )
    if result is None:
        problems.append("wrote no JSON")
    elif "unreadable" in result:
        problems.append(f"its JSON is unreadable ({result['unreadable']})")
    elif not result.get("complete"):
        problems.append("its JSON is incomplete (the benchmark stopped before the end)")
    if not problems:
        return None
    tail = "".join(_tail(log_path)).strip()
    return "; ".join(problems) + (f"; last lines of the log:\n{tail}" if tail else "")


def assemble(records, settings, started_utc, wall_s, budget_s, machine_start, complete):
    """The combined JSON: run facts, machine, every stage record and every figure tagged by
    benchmark.

    Args:
      records: the stage records of `run_stage` (and of stages not run), in order.
      settings: the run's own settings (preset, out, budget, stages asked for).
      started_utc: when the run started.
      wall_s: the run's wall time so far.
      budget_s: the budget.
      machine_start: `common.machine_info()` at the start.
      complete: whether every stage has been tried.

    Returns:
      a JSON-ready dict.
    """
    figures = []
    for record in records:
        result = record.get("result") or {}
        for entry in result.get("figures", []):
            figures.append(dict(entry, benchmark=record["name"]))
    errors = [{"stage": r["name"], "error": r["error"]} for r in records if r.get("error")]
    references = [
        dict(ref, benchmark=r["name"])
        for r in records
        for ref in (r.get("result") or {}).get("references", [])
    ]
    return {
        "schema": "dfpnet-bench/1",
        "command": list(sys.argv),
        "settings": settings,
        "started_utc": started_utc,
        "finished_utc": common.utc_now() if complete else None,
        "complete": complete,
        "wall_s": round(wall_s, 2),
        "budget_s": budget_s,
        "within_budget": wall_s <= budget_s,
        "ok": complete and not errors and wall_s <= budget_s,
        "machine": dict(
            machine_start,
            load_average_1_5_15_end=[round(x, 2) for x in os.getloadavg()],
            git=_git_state(),
        ),
        "ratio_definitions": common.RATIO_DEFINITIONS,
        "reference_convolution": {
            "shape": list(common.REFERENCE_SHAPE),
            "gflop": common.REFERENCE_FLOPS / 1e9,
            "measurements": [
                {
                    k: ref[k]
                    for k in (
                        "benchmark",
                        "label",
                        "median_s",
                        "gflop_per_s",
                        "load_average",
                        "utc",
                    )
                }
                for ref in references
            ],
        },
        "stages": [{k: v for k, v in r.items() if k != "result"} for r in records],
        "errors": errors,
        "figures": figures,
        "results": {r["name"]: r.get("result") for r in records},
    }


def run(
    stages, out_path, budget_s, python=sys.executable, heartbeat_s=60.0, echo=True, settings=None
):
    """Runs `stages` in order within `budget_s` and writes the combined JSON to `out_path` after
    each stage.

    Returns:
      (the combined dict, the exit status: 0 when every stage succeeded within the budget, 130 when
      interrupted with Ctrl-C, else 1).
    """
    out_dir = os.path.dirname(os.path.abspath(out_path))
    parts_dir, logs_dir = os.path.join(out_dir, "parts"), os.path.join(out_dir, "logs")
    os.makedirs(parts_dir, exist_ok=True)
    os.makedirs(logs_dir, exist_ok=True)
    settings = dict(settings or {}, budget_s=budget_s, stages=[s.name for s in stages])
    started_utc, machine_start = common.utc_now(), common.machine_info()
    start = time.monotonic()
    deadline = start + max(0.0, budget_s - STOP_MARGIN_S)

    def clock():
        return f"[{_clock(time.monotonic() - start)} of {_clock(budget_s)}]"

    print(
        f"{clock()} {len(stages)} stages, load average {machine_start['load_average_1_5_15']} on "
        f"{machine_start['cpu_count']} CPUs; JSON: {out_path}",
        flush=True,
    )
    records = []
    for index, stage in enumerate(stages, 1):
        if time.monotonic() >= deadline:
            records.append(
                {
                    "name": stage.name,
                    "description": stage.description,
                    "result": None,
                    "error": f"not run: the budget of {budget_s:.0f} s was used up before it",
                }
            )
            print(
                f"{clock()} ({index}/{len(stages)}) {stage.name}: NOT RUN, budget used up",
                flush=True,
            )
        else:
            print(
                f"{clock()} ({index}/{len(stages)}) {stage.name}: {stage.description}", flush=True
            )
            try:
                record = run_stage(
                    stage, parts_dir, logs_dir, deadline, clock, python, heartbeat_s, echo
                )
            except KeyboardInterrupt:
                # run_stage has stopped the child; keep what it and the stages before it measured.
                records.append(
                    {
                        "name": stage.name,
                        "description": stage.description,
                        "error": "interrupted (Ctrl-C)",
                        "result": _read_json(os.path.join(parts_dir, f"{stage.name}.json")),
                    }
                )
                report = assemble(
                    records,
                    settings,
                    started_utc,
                    time.monotonic() - start,
                    budget_s,
                    machine_start,
                    complete=False,
                )
                common.write_json(out_path, report)
                print(
                    f"{clock()} ({index}/{len(stages)}) {stage.name}: INTERRUPTED; the figures so far are in "
                    f"{out_path}",
                    flush=True,
                )
                return report, 130
            records.append(record)
            status = (
                "ok"
                if record["error"] is None
                else "FAILED: " + record["error"].split("; last lines")[0]
            )
            count = len((record["result"] or {}).get("figures", []))
            print(
                f"{clock()} ({index}/{len(stages)}) {stage.name}: {status} in {_clock(record['wall_s'])}, "
                f"{count} figures, peak RSS {record['peak_rss_gib']:.2f} GiB",
                flush=True,
            )
        report = assemble(
            records,
            settings,
            started_utc,
            time.monotonic() - start,
            budget_s,
            machine_start,
            complete=index == len(stages),
        )
        common.write_json(out_path, report)
    return report, 0 if report["ok"] else 1


def print_summary(report):
    print("\nfigure | value | ratio to the reference (see ratio_definitions)")
    for entry in report["figures"]:
        ratio = "" if entry["ratio"] is None else f"{entry['ratio']:.3g}"
        print(
            f"  [{entry['benchmark']}] {entry['name']} | {entry['value']:.4g} {entry['unit']} | {ratio}"
        )
    for error in report["errors"]:
        print(f"ERROR in {error['stage']}: {error['error']}")
    budget = "within" if report["within_budget"] else "OVER"
    print(
        f"\nwall {_clock(report['wall_s'])} ({budget} the budget of {_clock(report['budget_s'])}), "
        f"load average {report['machine']['load_average_1_5_15']} at the start, "
        f"{report['machine']['load_average_1_5_15_end']} at the end; {len(report['figures'])} figures, "
        f"{len(report['errors'])} errors",
        flush=True,
    )


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    stages = select_stages(PRESETS[FLAGS.preset], FLAGS.only, FLAGS.stage_flag)
    if FLAGS.list:
        for stage in stages:
            print(
                f"{stage.name}: {stage.description}\n    {shlex.join([stage.script, *stage.args])}"
            )
        return 0
    settings = {
        "preset": FLAGS.preset,
        "out": FLAGS.out,
        "only": FLAGS.only,
        "stage_flags": FLAGS.stage_flag,
    }
    report, status = run(
        stages, FLAGS.out, FLAGS.budget_s, heartbeat_s=FLAGS.heartbeat_s, settings=settings
    )
    print_summary(report)
    return status


if __name__ == "__main__":
    define_flags()
    app.run(main)
