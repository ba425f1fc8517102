"""Tests of `make bench` (benchmarks/run_all.py) and the figures of benchmarks/common.py.

The fast tests run run_all's real process machinery on small fake benchmarks (plain Python, no
TensorFlow): a benchmark that succeeds, one that fails after writing a figure, one that writes
nothing, one that outlives the budget. The slow test runs every real benchmark through run_all at
the `smoke` preset's tiny sizes.
"""

import collections
import importlib
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from support import benchmarks

BENCH_DIR = benchmarks.BENCH_DIR
# benchmarks/ is not a package: its scripts import each other as siblings (`import common`).
common = benchmarks.load("common")
run_all = benchmarks.load("run_all")

_REFERENCE = common.reference_from_times([0.5, 0.4, 0.6], "test")  # median 0.5 s: 68.85 GFLOP/s


@pytest.fixture
def bench_pythonpath(monkeypatch):
    """benchmarks/ on the PYTHONPATH of every subprocess the test starts, run_all's stages included:
    the fake benchmarks import `common` as the real ones do."""
    monkeypatch.setenv("PYTHONPATH", benchmarks.pythonpath())


def _fake_benchmark(tmp_path, name, body):
    """A benchmark script that builds a ResultFile like the real ones, then runs `body` (run it
    under `bench_pythonpath`)."""
    path = tmp_path / f"{name}.py"
    path.write_text(
        textwrap.dedent(f"""\
        import sys
        import common
        json_out = sys.argv[-1].split("=", 1)[1]
        result = common.ResultFile(json_out, {name!r}, {{"size": 3}})
        reference = result.add_reference(common.reference_from_times([0.25, 0.25], "fake"))
        """)
        + textwrap.dedent(body)
    )
    return run_all.Stage(name, str(path), (), f"fake benchmark {name}")


def test_figure_ratios_follow_their_definitions():
    settings = {"batch": 4}
    time_fig = common.figure("latency", 250.0, "ms", "time", settings, _REFERENCE)
    assert time_fig["ratio"] == pytest.approx(0.5)  # 0.25 s in reference calls of 0.5 s
    assert time_fig["settings"] == settings and time_fig["reference"]["median_s"] == pytest.approx(
        0.5
    )
    assert common.figure("step", 2.0, "s", "time", settings, _REFERENCE)["ratio"] == pytest.approx(
        4.0
    )
    assert common.figure("pairs", 30.0, "pairs/s", "rate", settings, _REFERENCE)[
        "ratio"
    ] == pytest.approx(15.0)
    gflops = common.figure(
        "gf", _REFERENCE["gflop_per_s"] / 4, "GFLOP/s", "gflops", settings, _REFERENCE
    )
    assert gflops["ratio"] == pytest.approx(0.25)
    total = common.memory_total_bytes()
    memory = common.figure("rss", 1.0, "GiB", "memory", settings)
    assert memory["ratio"] == pytest.approx(2**30 / total)
    size = common.figure("file", 3.0, "MiB", "size", settings, ratio=0.1, ratio_of="the directory")
    assert size["ratio"] == 0.1 and "the directory" in size["ratio_definition"]


@pytest.mark.parametrize(
    "args, message",
    [
        (("x", 1.0, "ms", "speed", {}, _REFERENCE), "kind 'speed'"),
        (("x", 1.0, "min", "time", {}, _REFERENCE), "unit 'min'"),
        (("x", 1.0, "pairs", "rate", {}, _REFERENCE), "unit 'pairs'"),
        (("x", 1.0, "TFLOP/s", "gflops", {}, _REFERENCE), "unit 'TFLOP/s'"),
        (("x", 1.0, "ms", "time", {}), "needs a reference"),
        (("x", 1.0, "MiB", "size", {}), "explicit ratio"),
    ],
)
def test_figure_rejects_bad_input(args, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        common.figure(*args)


def test_reference_needs_a_timed_call():
    with pytest.raises(ValueError, match="at least one"):
        common.reference_from_times([])


def test_select_stages():
    stages = run_all.PRESETS["default"]
    picked = run_all.select_stages(stages, ["train", "model"], ["train:--steps=5"])
    assert [s.name for s in picked] == ["model", "train"]  # preset order, not the order asked
    assert picked[1].args[-1] == "--steps=5" and "--steps=5" not in picked[0].args
    with pytest.raises(ValueError, match=r"unknown stage\(s\) \['nope'\]"):
        run_all.select_stages(stages, ["nope"])
    with pytest.raises(ValueError, match="not of the form"):
        run_all.select_stages(stages, (), ["train--steps=5"])
    with pytest.raises(ValueError, match="unknown stage 'nope'"):
        run_all.select_stages(stages, (), ["nope:--steps=5"])


@pytest.mark.parametrize("preset", sorted(run_all.PRESETS))
def test_preset_flags_exist_in_their_scripts(preset):
    """Every flag a preset passes is defined by its script (absl would abort the stage
    otherwise)."""
    for stage in run_all.PRESETS[preset]:
        with open(stage.script) as f:
            source = f.read()
        defined = set(re.findall(r'flags\.DEFINE_\w+\(\s*"(\w+)"', source)) | {"json_out"}
        assert "json_out" in re.findall(r'flags\.DEFINE_\w+\(\s*"(\w+)"', source), stage.script
        for arg in stage.args:
            name = arg[2:].split("=", 1)[0]
            if name.startswith("no") and name[2:] in defined:
                name = name[2:]
            assert name in defined, f"{preset}/{stage.name}: {arg} is not a flag of {stage.script}"


def test_run_keeps_figures_of_failed_stages_and_fails_at_the_end(
    tmp_path, capsys, bench_pythonpath
):
    ok = _fake_benchmark(
        tmp_path,
        "ok",
        """\
        print("measuring", flush=True)
        result.add(common.figure("latency", 100.0, "ms", "time", {"size": 3}, reference))
        result.finish()
        """,
    )
    crash = _fake_benchmark(
        tmp_path,
        "crash",
        """\
        result.add(common.figure("rate", 8.0, "pairs/s", "rate", {"size": 3}, reference))
        print("about to fail", file=sys.stderr, flush=True)
        sys.exit(3)
        """,
    )
    (tmp_path / "silent.py").write_text("print('nothing measured')\n")
    silent = run_all.Stage(
        "silent", str(tmp_path / "silent.py"), (), "exits 0 without writing its JSON"
    )
    after = _fake_benchmark(tmp_path, "after", "result.finish()\n")
    out = tmp_path / "out" / "bench.json"
    report, status = run_all.run(
        [ok, crash, silent, after], str(out), budget_s=120, heartbeat_s=1000
    )

    assert status == 1 and not report["ok"] and report["complete"] and report["within_budget"]
    assert json.loads(out.read_text()) == json.loads(json.dumps(report))
    assert [s["name"] for s in report["stages"]] == ["ok", "crash", "silent", "after"]  # carried on
    errors = {e["stage"]: e["error"] for e in report["errors"]}
    assert set(errors) == {"crash", "silent"}
    assert (
        errors["crash"].startswith("exit code 3; its JSON is incomplete")
        and "about to fail" in errors["crash"]
    )
    assert errors["silent"].startswith("wrote no JSON")
    figures = {(f["benchmark"], f["name"]): f for f in report["figures"]}
    assert set(figures) == {("ok", "latency"), ("crash", "rate")}
    assert figures[("ok", "latency")]["ratio"] == pytest.approx(0.4)  # 0.1 s / 0.25 s
    assert figures[("crash", "rate")]["ratio"] == pytest.approx(2.0)  # 8 pairs/s * 0.25 s
    assert all(f["settings"] == {"size": 3} for f in figures.values())
    assert (
        report["machine"]["cpu_count"] == os.cpu_count()
        and len(report["machine"]["load_average_1_5_15"]) == 3
    )
    assert len(report["reference_convolution"]["measurements"]) == 3  # ok, crash, after
    ok_stage = report["stages"][0]
    assert (
        ok_stage["returncode"] == 0 and ok_stage["error"] is None and ok_stage["peak_rss_gib"] > 0
    )
    assert "measuring" in open(ok_stage["log"]).read()
    assert "ok| measuring" in capsys.readouterr().out


def test_budget_stops_a_stage_and_its_workers_and_skips_the_rest(tmp_path, bench_pythonpath):
    pid_file = tmp_path / "worker.pid"
    slow = _fake_benchmark(
        tmp_path,
        "slow",
        f"""\
        import subprocess, time
        worker = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
        open({str(pid_file)!r}, "w").write(str(worker.pid))
        result.add(common.figure("first", 1.0, "s", "time", {{"size": 3}}, reference))
        time.sleep(120)
        """,
    )
    never = _fake_benchmark(tmp_path, "never", "result.finish()\n")
    start = time.monotonic()
    budget = run_all.STOP_MARGIN_S + 3  # 3 s for the stage
    report, status = run_all.run(
        [slow, never], str(tmp_path / "bench.json"), budget_s=budget, heartbeat_s=1000, echo=False
    )
    assert time.monotonic() - start < budget + 5
    assert status == 1 and not report["ok"] and report["within_budget"]
    slow_stage, never_stage = report["stages"]
    assert slow_stage["timed_out"] and slow_stage["error"].startswith("stopped: still running")
    assert never_stage["error"].startswith(f"not run: the budget of {budget:.0f} s")
    assert [f["name"] for f in report["figures"]] == ["first"]  # written before the stop, kept
    worker = int(pid_file.read_text())
    for _ in range(50):  # the stopped worker is reaped by init; give it a moment
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            break
        with open(f"/proc/{worker}/stat") as f:
            if f.read().split(") ")[1].startswith("Z"):
                break
        time.sleep(0.1)
    else:
        pytest.fail(f"worker {worker} of the stopped stage is still running")


def test_list_prints_the_stages_without_running_them():
    out = subprocess.run(
        [sys.executable, os.path.join(BENCH_DIR, "run_all.py"), "--list"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    for stage in run_all.PRESETS["default"]:
        assert stage.name in out and os.path.basename(stage.script) in out
    assert "--batch=4" in out and "--micro_batches=2" in out


@pytest.mark.long(minutes=14)
@pytest.mark.slow
def test_smoke_preset_runs_every_benchmark(tmp_path):
    """Every real benchmark at tiny sizes through run_all: one JSON, every figure with ratio and
    settings."""
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [
            sys.executable,
            os.path.join(BENCH_DIR, "run_all.py"),
            "--preset=smoke",
            f"--out={out}",
            "--budget_s=1200",
        ],
        capture_output=True,
        text=True,
        timeout=1500,
    )
    report = json.loads(out.read_text())
    assert proc.returncode == 0, (report["errors"], proc.stdout[-3000:])
    assert report["ok"] and not report["errors"]
    names = [stage.name for stage in run_all.PRESETS["smoke"]]
    assert [s["name"] for s in report["stages"]] == names
    by_stage = {}
    for entry in report["figures"]:
        by_stage.setdefault(entry["benchmark"], []).append(entry)
        assert entry["ratio"] is not None and entry["ratio"] > 0, entry
        assert entry["settings"], entry
    assert set(by_stage) == set(names)
    train = {f["name"]: f for f in by_stage["train"]}
    assert train["training peak RSS"]["settings"]["batch"] == 2
    assert {"training step time (median)", "training pairs/s"} <= set(train)
    export = [
        f["settings"]["signature"]
        for f in by_stage["export"]
        if f["kind"] == "time" and "signature" in f["settings"]
    ]
    assert sorted(set(export)) == ["depth", "flow", "pose", "serving_default"]
    reference_names = {
        f["name"]
        for f in by_stage["export"]
        if f["settings"].get("model") == "reference convolution"
    }
    assert reference_names == {"export latency, reference convolution, TFLite float32"}
    for stage in report["stages"]:
        assert report["results"][stage["name"]]["complete"], stage["name"]


def test_interrupt_stops_the_stage_and_keeps_its_figures(tmp_path, bench_pythonpath):
    """Ctrl-C (SIGINT to run_all) stops the running benchmark; the JSON keeps what was measured."""
    started = tmp_path / "started"
    slow = _fake_benchmark(
        tmp_path,
        "slow",
        f"""\
        import time
        result.add(common.figure("first", 1.0, "s", "time", {{"size": 3}}, reference))
        open({str(started)!r}, "w").close()
        time.sleep(120)
        """,
    )
    (tmp_path / "driver.py").write_text(
        textwrap.dedent(f"""\
        import signal
        import sys
        # A suite started in the background by a non-interactive shell (`make test &`) inherits SIGINT as
        # ignored, and so would this driver, which Ctrl-C is meant to reach: give it Python's default handler.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        import run_all  # from benchmarks/, on PYTHONPATH (bench_pythonpath)
        stage = run_all.Stage("slow", {slow.script!r}, (), "sleeps")
        report, status = run_all.run([stage], {str(tmp_path / "bench.json")!r}, budget_s=120, heartbeat_s=1000)
        sys.exit(status)
        """)
    )
    driver = subprocess.Popen(
        [sys.executable, str(tmp_path / "driver.py")], stdout=subprocess.DEVNULL
    )
    try:
        # Only once the stage runs is run_all's SIGINT handler in place: a signal sent earlier (the
        # imports of a crowded machine can take longer than the 30 s this loop once allowed) hits
        # Python's default handler and the driver exits 1 with a KeyboardInterrupt.
        deadline = time.monotonic() + 300
        while not started.exists() and time.monotonic() < deadline and driver.poll() is None:
            time.sleep(0.1)
        assert started.exists(), f"the fake stage never started (driver exit code {driver.poll()})"
        driver.send_signal(signal.SIGINT)
        # The driver may take up to 10 s to stop the stage (SIGTERM, then SIGKILL) and up to 20 s
        # for the two git calls of the report (10 s timeout each) before it exits; 30 s, the old
        # bound, left no margin.
        assert driver.wait(timeout=120) == 130
    finally:
        if driver.poll() is None:
            driver.kill()
    report = json.loads((tmp_path / "bench.json").read_text())
    assert not report["complete"] and report["errors"] == [
        {"stage": "slow", "error": "interrupted (Ctrl-C)"}
    ]
    assert [f["name"] for f in report["figures"]] == ["first"]


def test_result_file_replaces_a_refined_figure(tmp_path):
    path = tmp_path / "part.json"
    result = common.ResultFile(str(path), "x", {"a": 1})
    result.add(common.figure("step", 2.0, "s", "time", {}, _REFERENCE, steps=1))
    result.add(common.figure("other", 1.0, "s", "time", {}, _REFERENCE))
    result.add(common.figure("step", 3.0, "s", "time", {}, _REFERENCE, steps=2))
    data = json.loads(path.read_text())
    assert [(f["name"], f["value"]) for f in data["figures"]] == [("step", 3.0), ("other", 1.0)]
    assert data["figures"][0]["steps"] == 2 and not data["complete"]
    result.finish()
    assert json.loads(path.read_text())["complete"]


def test_profile_self_times_subtract_nested_events_exactly():
    bench_profile = benchmarks.load("bench_profile")

    # A parent [0, 100) holding two children [10, 30) and [40, 90); the second holds [50, 60); then
    # a sibling.
    events = [("parent", 0, 100), ("a", 10, 20), ("b", 40, 50), ("c", 50, 10), ("next", 100, 5)]
    assert sorted(bench_profile.self_times(events)) == sorted(
        [("parent", 30), ("a", 20), ("b", 40), ("c", 10), ("next", 5)]
    )


@pytest.mark.parametrize(
    "scope,op_type,family",
    [
        ("dfpnet/encoder/l1_0_conv/Conv2D", "Conv2D", "convolution"),
        (
            "gradients/dfpnet/encoder/l1_0_conv/Conv2D_grad/Conv2DBackpropFilter",
            "Conv2DBackpropFilter",
            "convolution",
        ),
        ("dfpnet/encoder/l1_0_gn/moments/mean", "Mean", "GroupNorm"),
        (
            "dfpnet/flow_head/l4_warp/dense_image_warp/GatherV2",
            "GatherV2",
            "warp (bilinear gather)",
        ),
        ("dfpnet/flow_head/l3_cost_volume/strided_slice", "StridedSlice", "cost volume"),
        (
            "dfpnet/depth_head/l2_up_features/resize/ResizeBilinear",
            "ResizeBilinear",
            "resize / pool",
        ),
        ("dfpnet/pose_head/l1_pool/Mean", "Mean", "resize / pool"),
        ("dfpnet/depth_head/l2_concat/concat", "ConcatV2", "concat / slice / pad"),
        ("dfpnet/encoder/l1_0_act/LeakyRelu", "LeakyRelu", "activation"),
        ("Adam/update_3/ResourceApplyAdam", "ResourceApplyAdam", "optimizer"),
        ("dfpnet/flow_head/cluster_0", "_XlaRun", "cost volume"),
        ("truediv_3", "RealDiv", "other"),
    ],
)
def test_profile_families_follow_scope_then_type(scope, op_type, family):
    bench_profile = benchmarks.load("bench_profile")

    assert bench_profile.family_of(scope, op_type) == family


@pytest.mark.parametrize(
    "name,expected",
    [
        ("dfpnet/encoder/l1_0_conv/Conv2D:Conv2D", ("convolution", "Conv2D")),
        (
            "ExecutorState::ProcessAsync::Start",
            ("cost volume (XLA-compiled, async kernel)", "ExecutorState::ProcessAsync::Start"),
        ),
        ("ParallelFor", ("intra-op shards (op not named)", "ParallelFor")),
        ("ExecutorState::Process", None),
        ("KernelAndDeviceFunc::Run", None),
        ("dfpnet/StatefulPartitionedCall:StatefulPartitionedCall", None),
    ],
)
def test_profile_counts_async_kernels_and_shards_as_work_not_overhead(name, expected):
    bench_profile = benchmarks.load("bench_profile")

    assert bench_profile.classify(name) == expected


def test_profile_module_can_be_imported_beside_the_tools():
    """Its flags are registered only when it runs as a script (`--model` is also dfpnet-infer's
    flag)."""
    importlib.import_module("dfpnet_tf.export.infer")  # registers its flags
    bench_profile = benchmarks.load("bench_profile")

    assert callable(bench_profile.define_flags)


def test_groupnorm_benchmark_times_three_equal_computations():
    """The textbook grouped moments, Keras' layer and the project's layer that the benchmark times
    give the same map, so its ratios compare implementations, not different functions."""
    bench_groupnorm = benchmarks.load("bench_groupnorm")

    functions = bench_groupnorm.timed_functions((2, 8, 12, 16))
    forward = {name: fns[0]().numpy() for name, fns in functions.items()}
    gradients = {name: [g.numpy() for g in fns[1]()] for name, fns in functions.items()}
    for name in ("keras", "project"):
        np.testing.assert_allclose(forward[name], forward["grouped"], rtol=0, atol=1e-5)
        for a, b in zip(gradients[name], gradients["grouped"]):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_profile_reads_only_tensorflow_threads_of_the_trace(tmp_path):
    """The calling thread is named after the process (`bench_profile.p` when run as a script,
    `python` otherwise); its `KernelAndDeviceFunc::Run` spans whole calls and must not count as
    executor overhead."""
    from tensorflow.tsl.profiler.protobuf import (  # pylint: disable=import-outside-toplevel
        xplane_pb2,
    )

    bench_profile = benchmarks.load("bench_profile")
    space = xplane_pb2.XSpace()
    plane = space.planes.add(name="/host:CPU")
    names = {
        1: "KernelAndDeviceFunc::Run",
        2: "ExecutorState::Process",
        3: "dfpnet/encoder/l1_0_conv/Conv2D:Conv2D",
        4: "ParallelFor",
    }
    for metadata_id, name in names.items():
        plane.event_metadata[metadata_id].id = metadata_id
        plane.event_metadata[metadata_id].name = name
    caller = plane.lines.add(name="bench_profile.p")
    caller.events.add(metadata_id=1, offset_ps=0, duration_ps=10**12)
    worker = plane.lines.add(name="tf_Compute/123")
    worker.events.add(metadata_id=2, offset_ps=0, duration_ps=9 * 10**11)
    worker.events.add(metadata_id=3, offset_ps=10**11, duration_ps=6 * 10**11)
    other = plane.lines.add(name="tf_Compute/456")
    other.events.add(metadata_id=4, offset_ps=2 * 10**11, duration_ps=3 * 10**11)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "host.xplane.pb").write_bytes(space.SerializeToString())

    per_op, per_block, overhead = bench_profile.read_trace(str(tmp_path))

    assert overhead == pytest.approx(0.3)  # the executor's own 0.9 s minus its 0.6 s convolution
    assert per_op == {
        ("convolution", "Conv2D"): pytest.approx(0.6),
        ("intra-op shards (op not named)", "ParallelFor"): pytest.approx(0.3),
    }
    assert per_block == {
        "encoder/l1_0": pytest.approx(0.6),
        bench_profile.UNATTRIBUTED: pytest.approx(0.3),
    }


@pytest.mark.parametrize(
    "name,block",
    [
        ("dfpnet/encoder/l1_0_conv/Conv2D:Conv2D", "encoder/l1_0"),
        ("dfpnet/depth_head/l0_0_gn/moments/mean:Mean", "depth_head/l0_0"),
        ("dfpnet/flow_head/l3_cost_volume/strided_slice:StridedSlice", "flow_head/l3_cost_volume"),
        (
            "gradients/dfpnet/pose_head/l2_1_conv/Conv2D_grad/Conv2DBackpropInput:Conv2DBackpropInput",
            "pose_head/l2_1",
        ),
        ("ParallelFor", None),
        ("truediv_3:RealDiv", None),
        ("dfpnet/encoder:Identity", None),
    ],
)
def test_profile_blocks_join_a_blocks_convolution_normalisation_and_activation(name, block):
    bench_profile = benchmarks.load("bench_profile")

    assert bench_profile.block_of(name) == (block or bench_profile.UNATTRIBUTED)


def test_profile_block_table_sums_each_part_and_ranks_the_blocks():
    bench_profile = benchmarks.load("bench_profile")
    per_block = collections.Counter(
        {
            "encoder/l1_0": 0.3,
            "encoder/l2_0": 0.15,
            "depth_head/l0_0": 0.4,
            "flow_head/l1_0": 0.2,
            bench_profile.UNATTRIBUTED: 0.5,
        }
    )

    text, rows = bench_profile.block_table(per_block, total=1.5, calls=2, count=2)

    assert rows["encoder"] == {"ms_per_call": 225.0, "share": 0.3}
    assert rows["depth_head/l0_0"] == {"ms_per_call": 200.0, "share": 0.2667}
    assert "encoder/l2_0" not in rows  # only the 2 heaviest blocks
    names = [line.split(" | ")[0].strip("| ") for line in text.splitlines()[2:]]
    # Each part once, then the blocks; the unattributed time is a part of its own, not a block.
    assert names == [
        bench_profile.UNATTRIBUTED,
        "encoder",
        "depth_head",
        "flow_head",
        "depth_head/l0_0",
        "encoder/l1_0",
    ]


_FAKE_RAFT_CHILD = """
import json, sys
settings = json.loads(sys.argv[1])
print(json.dumps({"ready": True, "torch": "fake", "params": {"small": 1}}), flush=True)
for line in sys.stdin:
    if line.split()[1] != "small":
        sys.exit(3)
    print(json.dumps({"seconds": [0.1 * (k + 1) for k in range(settings[4])]}), flush=True)
"""


def test_raft_child_answers_each_request_with_its_calls_seconds():
    """The line protocol with the child that holds the RAFT models: one JSON line when it is ready,
    then one per `time NAME` request, with `calls` times."""
    bench_raft = benchmarks.load("bench_raft")

    child = bench_raft.RaftChild(sys.executable, [8, 8, 1, 1, 3, 0, ["small"]], _FAKE_RAFT_CHILD)
    try:
        assert child.info == {"ready": True, "torch": "fake", "params": {"small": 1}}
        assert child.time("small") == pytest.approx([0.1, 0.2, 0.3])
        assert child.time("small") == pytest.approx([0.1, 0.2, 0.3])
    finally:
        child.close()


def test_raft_child_that_dies_is_an_error_naming_what_it_was_doing():
    bench_raft = benchmarks.load("bench_raft")

    child = bench_raft.RaftChild(sys.executable, [8, 8, 1, 1, 2, 0, ["small"]], _FAKE_RAFT_CHILD)
    try:
        with pytest.raises(RuntimeError, match=r"ended while timing raft_large \(exit status 3"):
            child.time("large")
        # Asked again once it has ended, it says the same, not a broken pipe.
        with pytest.raises(RuntimeError, match=r"ended while timing raft_small \(exit status 3"):
            child.time("small")
    finally:
        child.close()
    # This project's Python has no torch (nor RAFT at 8x8 pixels, if it had): the real child ends
    # while it builds the models.
    with pytest.raises(RuntimeError, match="ended while building the RAFT models"):
        bench_raft.RaftChild(sys.executable, [8, 8, 1, 1, 2, 0, ["small"]])


def test_raft_child_with_a_missing_python_names_it_and_the_install_command(tmp_path):
    bench_raft = benchmarks.load("bench_raft")
    missing = str(tmp_path / "no_venv" / "bin" / "python")

    with pytest.raises(FileNotFoundError, match=r"--raft_python=.*no_venv.* --install"):
        bench_raft.RaftChild(missing, [8, 8, 1, 1, 2, 0, ["small"]])
