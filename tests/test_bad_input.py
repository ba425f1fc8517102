"""Bad input and faults (issue 16): corrupt images, damaged checkpoints, a full disk, a killed
export.

Each case asserts the exit code or the exception, the one-line message (what was received, what was
expected), and that nothing was lost: the pairs that decode still arrive, the previous checkpoint or
export is still there and still loads.
"""

import glob
import hashlib
import json
import logging
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import tensorflow as tf
from support import fixtures as fx
from support import processes, training
from tensorflow.python.checkpoint import checkpoint_management
from tensorflow.python.ops import gen_io_ops

from data_pipeline import DataConfig, build_dataset, plan_stages, scan_dataset
from dfpnet_tf.export import savedmodel
from dfpnet_tf.model import DFPNetConfig, build_dfpnet
from dfpnet_tf.training import checkpoint as checkpoint_lib

ROOT = processes.ROOT
HW = (64, 128)
DATE = "2011_09_26"


def _drive(tmp_path, frames, corrupt=(), hw=HW):
    """A KITTI raw drive of `frames` flat frames; the frames numbered in `corrupt` get zeroed pixel
    data."""
    root = str(tmp_path / "kitti")
    drive = fx.make_kitti_raw(root, drives=((DATE, "0001", frames),), hw=hw)[0]
    paths = [os.path.join(drive, "image_02", "data", f"{n:010d}.png") for n in range(frames)]
    for n in corrupt:
        fx.corrupt_body(paths[n])
    return root, paths


def _config(root, **overrides):
    values = dict(
        dataset="kitti_raw", data_dir=root, height=HW[0], width=HW[1], augment=False, shuffle=False
    )
    values.update(overrides)
    return DataConfig(**values)


def _pairs_without(frames, bad):
    return [
        (fx.frame_level(n), fx.frame_level(n + 1))
        for n in range(frames - 1)
        if n not in bad and n + 1 not in bad
    ]


# ------------------------------------------------------------------------------------- corrupt images


@pytest.mark.slow
def test_all_corrupt_drive_stops_training_at_once_naming_the_files(tmp_path):
    root, paths = _drive(tmp_path, 8, corrupt=range(8))
    run_dir = tmp_path / "run"
    start = time.monotonic()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfpnet_tf.training.cli",
            f"--run_dir={run_dir}",
            "--model_preset=tiny",
            "--data=dataset=kitti_raw",
            f"--data=data_dir={root}",
            f"--data=height={HW[0]}",
            f"--data=width={HW[1]}",
            "--train=batch_size=1",
            "--train=epochs=1",
            "--train=image_every=0",
            "--train=progress=false",
        ],
        cwd=ROOT,
        env=processes.env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    elapsed = time.monotonic() - start
    assert proc.returncode != 0, proc.stderr[-3000:]
    assert (
        "8 of the 8 files decoded as a sample cannot be decoded, more than max_bad_fraction=0.25"
        in proc.stderr
    )
    assert f"{paths[0]}: cannot decode (" in proc.stderr
    # tf.data's error-skipping stage, which looped for ever writing these, is gone.
    assert (
        "ignore_errors" not in proc.stderr and "Error raised with error message" not in proc.stderr
    )
    assert not (run_dir / "checkpoints").exists()
    assert elapsed < 240, f"took {elapsed:.0f} s"


_ITERATE = """
import sys
from data_pipeline import DataConfig, build_dataset
config = DataConfig(dataset="kitti_raw", data_dir=sys.argv[1], height=64, width=128, augment=False,
                    decode_check_files=0, max_bad_fraction=float(sys.argv[2]))
for batch in build_dataset(config, batch_size=1)[0].take(50):
    pass
"""


@pytest.mark.slow
@pytest.mark.parametrize(
    "fraction, message",
    [
        (
            "0.25",
            "of its 8 files cannot be decoded, more than max_bad_fraction=0.25 of them, e.g. ",
        ),
        ("1.0", "none of its 7 pairs loads, e.g. "),
    ],
)
def test_all_corrupt_drive_found_only_by_tf_data_stops_instead_of_hanging(
    tmp_path, fraction, message
):
    root, paths = _drive(tmp_path, 8, corrupt=range(8))
    proc = subprocess.run(
        [sys.executable, "-c", _ITERATE, root, fraction],
        cwd=ROOT,
        env=processes.env(),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode != 0
    assert "InvalidArgumentError" in proc.stderr and message in proc.stderr, proc.stderr[-3000:]
    assert f"{paths[0]}: cannot decode (" in proc.stderr


@pytest.mark.parametrize("cache", [False, True])
def test_one_corrupt_file_is_named_once_per_pair_and_the_others_arrive(tmp_path, caplog, cache):
    root, paths = _drive(tmp_path, 10, corrupt=[4])
    config = _config(root, decode_check_files=0, cache=cache)
    with caplog.at_level(logging.WARNING):
        levels = [
            lv for b in build_dataset(config, batch_size=1)[0].take(14) for lv in fx.frame_levels(b)
        ]
    assert levels == _pairs_without(10, {4}) * 2  # two epochs of the 7 pairs without frame 4
    skips = [r.getMessage() for r in caplog.records if "skipping the pair" in r.getMessage()]
    assert len(skips) == 2, skips  # pairs 3 -> 4 and 4 -> 5, the first time only
    assert all(
        f"{paths[4]}: cannot decode (" in s and "(1 of 10 files fail so far" in s for s in skips
    )


def test_the_up_front_sample_finds_a_corrupt_file_before_training(tmp_path, caplog):
    root, paths = _drive(tmp_path, 10, corrupt=[4])
    with caplog.at_level(logging.WARNING):
        scan = plan_stages(_config(root))[0].sources[0][2]
    assert [(r.image_t, r.image_t1) for r in scan.records] == [
        (paths[n], paths[n + 1]) for n in (0, 1, 2, 5, 6, 7, 8)
    ]
    assert [s.path for s in scan.skipped] == [paths[4]] and scan.skipped[0].reason.startswith(
        "cannot decode ("
    )
    assert f"skipping {paths[4]}: cannot decode" in caplog.text


def test_too_many_corrupt_files_in_the_sample_stop_with_examples(tmp_path):
    root, paths = _drive(tmp_path, 10, corrupt=[2, 5, 8])
    with pytest.raises(ValueError) as error:
        build_dataset(_config(root), batch_size=1)
    message = str(error.value)
    assert "\n" not in message
    assert (
        "3 of the 10 files decoded as a sample cannot be decoded, more than max_bad_fraction=0.25"
        in message
    )
    assert f"e.g. {paths[2]}: cannot decode (" in message
    # A higher bound accepts the same dataset, without the three frames.
    scan = plan_stages(_config(root, max_bad_fraction=0.5))[0].sources[0][2]
    assert len(scan.records) == 9 - 6


def test_strict_mode_stops_at_the_first_corrupt_pair_naming_the_file(tmp_path):
    root, paths = _drive(tmp_path, 10, corrupt=[4])
    with pytest.raises(tf.errors.InvalidArgumentError) as error:
        list(build_dataset(_config(root, strict=True), batch_size=1)[0].take(9))
    assert f"{paths[4]}: cannot decode (" in error.value.message
    assert "strict mode; set strict=False to skip such files" in error.value.message


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("max_bad_fraction", 1.5, "max_bad_fraction=1.5: expected a fraction in [0, 1]"),
        ("max_bad_fraction", float("nan"), "max_bad_fraction=nan: expected a fraction in [0, 1]"),
        ("decode_check_files", -1, "decode_check_files=-1: expected an integer >= 0"),
    ],
)
def test_decode_fault_settings_are_validated(field, value, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        DataConfig(**{field: value})


def test_a_frame_of_another_size_mid_drive_skips_its_pairs_only(tmp_path):
    root, paths = _drive(tmp_path, 6)
    fx.write_png(paths[3], fx.flat_frame(3, (64, 120)))
    scan = scan_dataset("kitti_raw", root, DataConfig())
    assert [(r.image_t, r.image_t1) for r in scan.records] == [
        (paths[n], paths[n + 1]) for n in (0, 1, 4)
    ]
    assert [(s.path, s.reason) for s in scan.skipped] == [
        (
            paths[3],
            "frames differ in size: the other frames of this sequence are 64x128, this one is 64x120 "
            "(height x width); its pairs are left out",
        )
    ]
    with pytest.raises(
        ValueError, match="0000000003.png: frames differ in size.*64x128.*64x120.*strict mode"
    ):
        scan_dataset("kitti_raw", root, DataConfig(strict=True))


# ---------------------------------------------------------------------------------- checkpoints: read


def _keeper(run_dir, model=None):
    """RunCheckpoints over a small Dense model (or `model`) with fresh step, epoch and iterator."""
    if model is None:
        model, optimizer = training.small_dense_model()
    else:
        optimizer = tf.keras.optimizers.Adam(1e-3)
        optimizer.build(model.trainable_variables)
    step, epoch = tf.Variable(0, dtype=tf.int64), tf.Variable(0, dtype=tf.int64)
    keeper = checkpoint_lib.RunCheckpoints(
        str(run_dir), model, optimizer, step, epoch, iter(tf.data.Dataset.range(9))
    )
    return keeper, model, step


def _save_at(keeper, model, step, number):
    """Sets the weights to `number` everywhere, saves at step `number`; returns the weights."""
    for variable in model.weights:
        variable.assign(tf.fill(variable.shape, float(number)))
    step.assign(number)
    assert keeper.save().endswith(f"ckpt-{number}")
    return [w.numpy() for w in model.weights]


def _damage(prefix, how):
    data = glob.glob(prefix + ".data-*")[0]
    if how == "truncated data":
        fx.truncate(data)
    elif how == "flipped data bytes":
        # The epoch counter, the first tensor of the shard. (Flipped bytes inside the iterator
        # state, the next one, can crash TF's RestoreV2 outright: docs/DESIGN.md "Errors and
        # faults".)
        raw = bytearray(open(data, "rb").read())
        raw[0:8] = bytes(b ^ 0xFF for b in raw[0:8])
        open(data, "wb").write(bytes(raw))
    elif how == "missing data":
        os.remove(data)
    elif how == "empty index":
        open(prefix + ".index", "wb").close()


@pytest.mark.parametrize(
    "how, reason",
    [
        ("truncated data", "IndexError: Read less bytes than requested"),
        ("flipped data bytes", "DataLossError: "),
        ("missing data", "OpError: "),
        ("empty index", "OpError: file is too short to be an sstable"),
    ],
)
def test_resume_falls_back_over_a_damaged_newest_checkpoint_and_says_so(
    tmp_path, caplog, how, reason
):
    keeper, model, step = _keeper(tmp_path)
    older = _save_at(keeper, model, step, 3)
    _save_at(keeper, model, step, 6)
    _damage(str(tmp_path / "checkpoints" / "ckpt-6"), how)
    resumed, fresh_model, fresh_step = _keeper(tmp_path)
    with caplog.at_level(logging.WARNING):
        assert resumed.restore_latest() == str(tmp_path / "checkpoints" / "ckpt-3")
    assert int(fresh_step.numpy()) == 3
    for got, expected in zip(fresh_model.weights, older):
        np.testing.assert_array_equal(got.numpy(), expected)
    skipped = [
        r.getMessage() for r in caplog.records if r.getMessage().startswith("skipping checkpoint")
    ]
    assert (
        len(skipped) == 1
        and f"{tmp_path}/checkpoints/ckpt-6: it cannot be read ({reason}" in skipped[0]
    ), skipped
    if how == "missing data":
        assert (
            "ckpt-6.data-00000-of-00001; No such file or directory); trying an older one"
            in skipped[0]
        )


def test_every_checkpoint_damaged_is_one_error_naming_each_with_its_reason(tmp_path):
    keeper, model, step = _keeper(tmp_path)
    for number in (3, 6):
        _save_at(keeper, model, step, number)
        _damage(str(tmp_path / "checkpoints" / f"ckpt-{number}"), "truncated data")
    with pytest.raises(ValueError) as error:
        _keeper(tmp_path)[0].restore_latest()
    assert str(error.value) == (
        f"no checkpoint of {tmp_path}/checkpoints can be read: ckpt-6 (IndexError: Read less "
        "bytes than requested); ckpt-3 (IndexError: Read less bytes than requested)"
    )


def test_an_unreadable_index_does_not_hide_the_checkpoint_files(tmp_path, caplog):
    keeper, model, step = _keeper(tmp_path)
    _save_at(keeper, model, step, 3)
    newest = _save_at(keeper, model, step, 6)
    (tmp_path / "checkpoints" / "checkpoint").write_text("model_checkpoint_path: \"ckpt-6\n{{{")
    resumed, fresh_model, fresh_step = _keeper(tmp_path)
    with caplog.at_level(logging.WARNING):
        assert resumed.restore_latest().endswith("ckpt-6")
    assert int(fresh_step.numpy()) == 6 and np.array_equal(
        fresh_model.weights[0].numpy(), newest[0]
    )
    assert "lists no checkpoint; trying the checkpoint files found beside it" in caplog.text


def test_a_checkpoint_of_another_model_shape_is_a_mismatch_not_damage(tmp_path):
    keeper, model, step = _keeper(tmp_path)
    _save_at(keeper, model, step, 3)
    inputs = tf.keras.Input((3,))
    wider = tf.keras.Model(inputs, tf.keras.layers.Dense(5)(inputs))
    with pytest.raises(
        checkpoint_lib.CheckpointMismatchError,
        match=r"ckpt-3 does not fit the model: .*"
        r"only in the checkpoint: \[\(2,\), \(3, 2\)\], only in the model: \[\(3, 5\), \(5,\)\]",
    ):
        _keeper(tmp_path, wider)[0].restore_latest()


def test_export_weights_fall_back_over_a_damaged_checkpoint(tmp_path, caplog):
    keeper, model, step = _keeper(tmp_path)
    older = _save_at(keeper, model, step, 3)
    _save_at(keeper, model, step, 6)
    _damage(str(tmp_path / "checkpoints" / "ckpt-6"), "truncated data")
    fresh, _ = training.small_dense_model()
    with caplog.at_level(logging.WARNING):
        assert checkpoint_lib.restore_model_weights(fresh, str(tmp_path)).endswith("ckpt-3")
    np.testing.assert_array_equal(fresh.weights[0].numpy(), older[0])
    assert "ckpt-6: it cannot be read (IndexError: Read less bytes than requested)" in caplog.text


@pytest.mark.long(minutes=6.5)
@pytest.mark.slow
def test_a_training_run_resumes_from_the_checkpoint_before_a_truncated_one(tmp_path):
    run_dir = tmp_path / "run"
    assert processes.deterministic_run(run_dir) == {"resumed_from": 0, "step": 16}
    _damage(str(run_dir / "checkpoints" / "ckpt-16"), "truncated data")
    proc = subprocess.run(
        processes.training_command("run", run_dir),
        env=processes.support_env(),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"resumed_from": 12, "step": 16}
    assert (
        f"skipping checkpoint {run_dir}/checkpoints/ckpt-16: it cannot be read (IndexError"
        in proc.stderr
    )
    steps = [
        json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()
    ]
    assert steps == list(range(1, 17)), "steps 13-16 are logged once, by the resumed run"


# ------------------------------------------------------------------------------- checkpoints: write


def _snapshot(directory):
    """{name: bytes} of the entries of `directory` (None for a subdirectory)."""
    paths = {name: os.path.join(directory, name) for name in os.listdir(directory)}
    return {
        name: None if os.path.isdir(path) else open(path, "rb").read()
        for name, path in paths.items()
    }


def _raise_disk_full(*args, **kwargs):
    raise tf.errors.ResourceExhaustedError(
        None, None, "/x/ckpt-6_temp/part-00000-of-00001; No space left on device"
    )


@pytest.mark.parametrize(
    "stage, target",
    [
        ("the shards", (gen_io_ops, "merge_v2_checkpoints")),
        ("the index", (checkpoint_management, "update_checkpoint_state_internal")),
    ],
)
def test_a_failed_save_leaves_the_previous_checkpoints_and_index_as_they_were(
    tmp_path, monkeypatch, stage, target
):
    keeper, model, step = _keeper(tmp_path)
    older = _save_at(keeper, model, step, 3)
    directory = str(tmp_path / "checkpoints")
    before = _snapshot(directory)
    monkeypatch.setattr(*target, _raise_disk_full)
    step.assign(6)
    with pytest.raises(OSError) as error:
        keeper.save()
    assert str(error.value) == (
        f"cannot write checkpoint {directory}/ckpt-6 (ResourceExhaustedError: /x/ckpt-6_temp/"
        "part-00000-of-00001; No space left on device); the previous checkpoints and the "
        f"index are as they were (latest: {directory}/ckpt-3)"
    )
    assert _snapshot(directory) == before  # no ckpt-6 file, no ckpt-6_temp/, the same index
    monkeypatch.undo()
    resumed, fresh_model, _ = _keeper(tmp_path)
    assert resumed.restore_latest().endswith("ckpt-3")
    np.testing.assert_array_equal(fresh_model.weights[0].numpy(), older[0])
    assert keeper.save().endswith("ckpt-6")  # the next save, once there is room, works


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs mounted in tmp_path (skips where mounting is not permitted)."""
    mount_point = tmp_path / "disk"
    mount_point.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount_point)],
        capture_output=True,
        text=True,
        check=False,
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", str(mount_point)], check=False)


def _wide_model():
    inputs = tf.keras.Input((3,))
    return tf.keras.Model(inputs, tf.keras.layers.Dense(12000)(inputs))


def test_a_full_disk_leaves_the_previous_checkpoint_and_no_temp_directory(small_disk):
    # 48k weights + Adam's two slots: one 576 KB checkpoint fits in 1 MiB, a second one does not.
    keeper, model, step = _keeper(small_disk / "run", _wide_model())
    older = _save_at(keeper, model, step, 3)
    directory = str(small_disk / "run" / "checkpoints")
    before = _snapshot(directory)
    step.assign(6)
    with pytest.raises(
        OSError,
        match=r"cannot write checkpoint .*ckpt-6 \(ResourceExhaustedError: .*No space left "
        r"on device\); the previous checkpoints and the index are as they were",
    ):
        keeper.save()
    assert _snapshot(directory) == before
    resumed, fresh_model, fresh_step = _keeper(small_disk / "run", _wide_model())
    assert resumed.restore_latest().endswith("ckpt-3") and int(fresh_step.numpy()) == 3
    np.testing.assert_array_equal(fresh_model.weights[0].numpy(), older[0])


# --------------------------------------------------------------------------------- run configuration


def test_an_invalid_config_json_is_named_in_one_line(tmp_path):
    (tmp_path / "config.json").write_text('{"model": {"encoder_widths": [8, 8,]}}')
    with pytest.raises(ValueError) as error:
        checkpoint_lib.load_model_from_run(str(tmp_path))
    assert str(error.value) == (
        f"{tmp_path}/config.json is not valid JSON (Expecting value: line 1 column 36 "
        "(char 35)); expected the configuration dfpnet-train writes"
    )
    (tmp_path / "config.json").write_text('{"train": {}}')
    with pytest.raises(
        ValueError, match=r"config.json has no 'model' section \(found \['train'\]\)"
    ):
        checkpoint_lib.load_model_from_run(str(tmp_path))
    (tmp_path / "config.json").write_text('{"model": {"encoder_width": 8}}')
    with pytest.raises(
        ValueError,
        match=r"config.json: its 'model' section is not a valid DFPNetConfig \(unknown "
        r"DFPNetConfig keys \['encoder_width'\]",
    ):
        checkpoint_lib.load_model_from_run(str(tmp_path))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A run directory of the tiny DFPNet with two checkpoints (7, then 9 of other weights); the
    weights of 7."""
    run_dir = str(tmp_path_factory.mktemp("tiny_run") / "run")
    config = DFPNetConfig.tiny()
    tf.keras.utils.set_random_seed(11)
    model = build_dfpnet(config)
    training.fake_run_directory(run_dir, model, config)
    at_7 = model.get_weights()
    model.set_weights([w + 0.5 for w in at_7])
    tf.train.CheckpointManager(
        tf.train.Checkpoint(model=model), os.path.join(run_dir, "checkpoints"), 2
    ).save(checkpoint_number=9)
    model.set_weights(at_7)
    return run_dir, model


def _copy_run(run_dir, destination):
    subprocess.run(["cp", "-r", run_dir, str(destination)], check=True)
    return str(destination)


@pytest.mark.slow
def test_a_config_json_edited_to_another_width_is_named_on_load_and_export(tiny_run, tmp_path):
    run_dir = _copy_run(tiny_run[0], tmp_path / "run")
    path = os.path.join(run_dir, "config.json")
    values = json.load(open(path))
    values["model"]["encoder_widths"] = [16, 16, 16, 16, 16]
    json.dump(values, open(path, "w"))
    with pytest.raises(checkpoint_lib.CheckpointMismatchError) as error:
        checkpoint_lib.load_model_from_run(run_dir)
    message = str(error.value)
    assert message.startswith(
        f"{path} describes another model than the run's checkpoints hold (was its 'model' "
        f"section edited after training?): checkpoint {run_dir}/checkpoints/ckpt-9 does not fit"
    )
    assert "shapes only in the checkpoint: [(3, 3, 1, 8)" in message and "\n" not in message
    done = processes.export_cli(f"--checkpoint={run_dir}", f"--out={tmp_path / 'export'}")
    assert (
        done.returncode == 1
        and done.stderr.strip().splitlines()[-1] == f"dfpnet-export: error: {message}"
    )
    assert "Traceback" not in done.stderr and not (tmp_path / "export").exists()


@pytest.mark.slow
def test_export_falls_back_over_a_truncated_checkpoint_and_says_so(tiny_run, tmp_path):
    run_dir = _copy_run(tiny_run[0], tmp_path / "run")
    _damage(os.path.join(run_dir, "checkpoints", "ckpt-9"), "truncated data")
    out = tmp_path / "export"
    done = processes.export_cli(f"--checkpoint={run_dir}", f"--out={out}")
    assert done.returncode == 0, done.stderr[-3000:]
    assert (
        f"skipping checkpoint {run_dir}/checkpoints/ckpt-9: it cannot be read (IndexError: Read less bytes than "
        "requested); trying an older one"
    ) in done.stderr
    loaded = savedmodel.load_serving_model(str(out), required=("pose",))
    image_t = np.random.default_rng(0).integers(0, 256, (1, 64, 128, 3), dtype=np.uint8)
    image_t1 = np.roll(image_t, 2, axis=2)
    got = loaded.signatures["pose"](image_t=tf.constant(image_t), image_t1=tf.constant(image_t1))[
        "pose"
    ]
    expected = savedmodel.DFPNetServing(tiny_run[1]).serve("pose", image_t, image_t1)[
        "pose"
    ]  # checkpoint 7
    np.testing.assert_allclose(got.numpy(), expected.numpy(), rtol=1e-4, atol=1e-7)


@pytest.mark.slow
def test_export_of_an_invalid_config_json_is_one_line(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text("{")
    done = processes.export_cli(f"--checkpoint={tmp_path / 'run'}", f"--out={tmp_path / 'export'}")
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines()[-1] == (
        f"dfpnet-export: error: {tmp_path}/run/config.json is not valid JSON (Expecting property name enclosed in "
        "double quotes: line 1 column 2 (char 1)); expected the configuration dfpnet-train writes"
    )


# ------------------------------------------------------------------------------------------ export


def _tree(directory):
    """{relative path: sha256} of every file under `directory`."""
    digests = {}
    for base, _, files in os.walk(directory):
        for name in files:
            path = os.path.join(base, name)
            digests[os.path.relpath(path, directory)] = hashlib.sha256(
                open(path, "rb").read()
            ).hexdigest()
    return digests


def _siblings(out):
    return sorted(
        p for p in os.listdir(os.path.dirname(out)) if p.startswith(f".{os.path.basename(out)}.")
    )


@pytest.mark.parametrize("swap", ["exchange", "two renames"])
def test_a_failed_export_leaves_the_previous_one_and_a_complete_one_replaces_it(
    tmp_path, monkeypatch, swap
):
    if swap == "two renames":
        monkeypatch.setattr(savedmodel, "_exchange", lambda a, b: False)
    out = str(tmp_path / "export")
    with savedmodel.atomic_directory(out) as staging:
        open(os.path.join(staging, "old"), "w").close()
    with pytest.raises(RuntimeError, match="converter failed"):
        with savedmodel.atomic_directory(out) as staging:
            open(os.path.join(staging, "new"), "w").close()
            raise RuntimeError("converter failed")
    assert os.listdir(out) == ["old"] and _siblings(out) == []
    with savedmodel.atomic_directory(out) as staging:
        open(os.path.join(staging, "new"), "w").close()
        assert os.listdir(out) == ["old"]  # replaced only once the new export is complete
    assert os.listdir(out) == ["new"] and _siblings(out) == []
    assert oct(os.stat(out).st_mode & 0o777) == oct(0o777 & ~_umask())


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_the_staging_directory_of_a_killed_export_is_removed_by_the_next_one(tmp_path):
    out = str(tmp_path / "export")
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    abandoned = os.path.join(tmp_path, f".export.partial-{dead.stdout.strip()}-0123abcd")
    running = os.path.join(tmp_path, f".export.partial-{os.getpid()}-4567cdef")  # a live process's
    for path in (abandoned, running):
        os.makedirs(os.path.join(path, "variables"))
    with savedmodel.atomic_directory(out):
        pass
    assert _siblings(out) == [os.path.basename(running)]
    open(tmp_path / "file", "w").close()
    with pytest.raises(
        FileExistsError, match=f"--out {tmp_path}/file exists and is not a directory"
    ):
        with savedmodel.atomic_directory(str(tmp_path / "file")):
            pass


def _kill_mid_export(out):
    """Starts an export (with TFLite, so it runs for a while after the SavedModel), kills it with
    SIGKILL once its staging directory holds saved_model.pb."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dfpnet_tf.export.cli",
            "--untrained_config=tiny",
            f"--out={out}",
            "--tflite",
            "--check=false",
        ],
        env=processes.env(),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    pattern = os.path.join(
        os.path.dirname(out), f".{os.path.basename(out)}.partial-{proc.pid}-*", "saved_model.pb"
    )
    deadline = time.monotonic() + 600
    try:
        while not glob.glob(pattern) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the export ended before it could be killed"


@pytest.mark.long(minutes=5.2)
@pytest.mark.slow
def test_kill_9_mid_export_leaves_nothing_or_the_previous_export_intact(tmp_path):
    out = str(tmp_path / "export")
    _kill_mid_export(out)
    assert not os.path.exists(out)
    done = processes.export_cli("--untrained_config=tiny", f"--out={out}")
    assert done.returncode == 0, done.stderr[-3000:]
    assert _siblings(out) == []  # the killed export's staging directory is gone
    previous = _tree(out)
    _kill_mid_export(out)
    assert _tree(out) == previous
    savedmodel.load_serving_model(out, required=savedmodel.SIGNATURES)


# ------------------------------------------------------------------------------------- runs that stop


def _train_command(run_dir, *extra):
    """dfpnet-train on the smoke experiment's synthetic drives, made long enough to be stopped by
    hand."""
    return [
        sys.executable,
        "-m",
        "dfpnet_tf.training.cli",
        "--flagfile=experiments/smoke.cfg",
        f"--run_dir={run_dir}",
        "--train=epochs=1",
        "--train=steps_per_epoch=1000",
        "--train=checkpoint_every=1000",
        "--train=log_every=1",
        "--train=image_every=0",
        "--train=progress=false",
        *extra,
    ]


def _logged_steps(run_dir):
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    with open(path, encoding="utf-8") as f:
        return [json.loads(line)["step"] for line in f if line.strip()]


@pytest.mark.long(minutes=6.4)
@pytest.mark.slow
@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_in_training_writes_a_checkpoint_and_the_run_resumes_from_it(
    tmp_path, signum, status
):
    run_dir = str(tmp_path / "run")
    proc = subprocess.Popen(
        _train_command(run_dir),
        cwd=ROOT,
        env=processes.env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 600
        while (
            len(_logged_steps(run_dir)) < 2 and proc.poll() is None and time.monotonic() < deadline
        ):
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before the signal"
        proc.send_signal(signum)
        _, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == status, stderr[-3000:]
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr
    line = stderr.strip().splitlines()[-1]
    assert line.startswith(f"dfpnet-train: stopped by {signal.Signals(signum).name} at step "), line
    stopped_at = int(line.split(" at step ")[1].split(";")[0])
    # The checkpoint is the step it stopped at (checkpoint_every=1000 would have written none before
    # 1000).
    assert checkpoint_lib.latest_checkpoint(run_dir).endswith(f"ckpt-{stopped_at}")
    assert _logged_steps(run_dir)[-1] == stopped_at
    if signum == signal.SIGINT:
        resumed = subprocess.run(
            _train_command(run_dir, f"--train=max_steps={stopped_at + 1}"),
            cwd=ROOT,
            env=processes.env(),
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert resumed.returncode == 0, resumed.stderr[-3000:]
        assert f"finished at step {stopped_at + 1} (resumed from {stopped_at})" in resumed.stderr
        assert _logged_steps(run_dir) == list(range(1, stopped_at + 2))


def test_the_first_signal_asks_for_a_stop_and_leaves_the_second_to_the_system():
    from dfpnet_tf.training import interrupt

    before = signal.getsignal(signal.SIGINT)
    with interrupt.StopRequest() as stop:
        assert stop.received is None
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.1)  # Python runs the handler between two bytecodes of the main thread
        assert stop.received == "SIGTERM"
        # A second signal would now end the process at once: both are back to the system's default
        # action.
        assert (
            signal.getsignal(signal.SIGINT) is signal.SIG_DFL
            and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
        )
    assert signal.getsignal(signal.SIGINT) is before
    assert interrupt.exit_code("SIGINT") == 130 and interrupt.exit_code("SIGTERM") == 143
    assert interrupt.StopRequest(enabled=False).__enter__().received is None


@pytest.mark.slow
@pytest.mark.parametrize(
    "override, message",
    [
        (
            "--train=learning_rate=inf",
            "TrainConfig.learning_rate must be a finite number; received inf",
        ),
        ("--train=loss.lambda_p=nan", "LossConfig.lambda_p must be a finite number; received nan"),
        ("--data=max_bad_fraction=nan", "max_bad_fraction=nan: expected a fraction in [0, 1]"),
    ],
)
def test_a_non_finite_setting_is_refused_before_anything_is_written(tmp_path, override, message):
    run_dir = tmp_path / "run"
    done = subprocess.run(
        _train_command(run_dir, override),
        cwd=ROOT,
        env=processes.env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert (
        done.returncode == 1 and message in done.stderr and "Traceback" not in done.stderr
    ), done.stderr[-3000:]
    assert not run_dir.exists()


@pytest.mark.slow
def test_micro_batches_that_do_not_divide_the_batch_stop_before_config_json(tmp_path):
    run_dir = tmp_path / "run"
    done = subprocess.run(
        _train_command(run_dir, "--train=micro_batches=3"),
        cwd=ROOT,
        env=processes.env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr[-3000:]
    assert done.stderr.strip().splitlines()[-1] == (
        "dfpnet-train: error: batch_size=2 does not split evenly across 1 replicas x micro_batches=3; expected a "
        "multiple of 3"
    )
    assert not (run_dir / "config.json").exists()


@pytest.mark.slow
def test_a_run_whose_every_step_was_skipped_raises_instead_of_returning(tmp_path):
    from dfpnet_tf.training import config as config_lib
    from dfpnet_tf.training import loop, reporting

    images = training.smooth_pairs(4, seed=2)
    images[:, 3, 3, 0] = np.nan  # every batch
    train_config = config_lib.TrainConfig(
        epochs=1,
        batch_size=2,
        steps_per_epoch=3,
        log_every=1,
        image_every=0,
        max_nonfinite_steps=5,
        progress=False,
    )
    with pytest.raises(
        loop.NonFiniteLossError, match=r"every one of the 3 steps of this run \(steps 1-3\)"
    ):
        loop.train(
            str(tmp_path),
            training.tiny_model_config(),
            train_config,
            dataset=training.pair_dataset(images, 2),
        )
    # Every step was logged, as strict JSON, with its skip counted.
    with open(tmp_path / "metrics.jsonl", encoding="utf-8") as f:
        lines = f.read().splitlines()
    records = [
        json.loads(line, parse_constant=lambda name: pytest.fail(f"{name} in metrics.jsonl"))
        for line in lines
    ]
    assert records == reporting.read_metrics(str(tmp_path))
    assert [r["nonfinite_skipped"] for r in records] == [1, 2, 3]


def test_metrics_log_writes_non_finite_values_as_null_and_names_them(tmp_path):
    from dfpnet_tf.training import reporting

    log = reporting.MetricsLog(str(tmp_path))
    log.write({"step": 1, "loss": float("nan"), "grad_norm": float("inf"), "lr": 1e-3})
    log.write({"step": 2, "loss": 0.5})
    text = (tmp_path / "metrics.jsonl").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert reporting.read_metrics(str(tmp_path)) == [
        {
            "step": 1,
            "loss": None,
            "grad_norm": None,
            "lr": 1e-3,
            "nonfinite": ["grad_norm", "loss"],
        },
        {"step": 2, "loss": 0.5},
    ]
    # A file written before (Python's NaN) is rewritten strictly on resume.
    (tmp_path / "metrics.jsonl").write_text('{"step": 1, "loss": NaN}\n{"step": 3, "loss": 1.0}\n')
    reporting.MetricsLog(str(tmp_path), resume_step=2)
    assert (
        tmp_path / "metrics.jsonl"
    ).read_text() == '{"loss": null, "nonfinite": ["loss"], "step": 1}\n'


def test_a_truncated_video_is_read_up_to_the_cut_with_both_frame_counts_named(tmp_path, caplog):
    import cv2

    from dfpnet_tf.export import infer

    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 64))
    rng = np.random.default_rng(0)
    for _ in range(17):
        writer.write(rng.integers(0, 256, (64, 128, 3), dtype=np.uint8))
    writer.release()
    with caplog.at_level(logging.WARNING):
        assert len(list(infer.iter_frames(path))) == 17
    assert "header announces" not in caplog.text
    data = open(path, "rb").read()
    cut = str(tmp_path / "cut.avi")
    open(cut, "wb").write(data[: len(data) // 2])
    with caplog.at_level(logging.WARNING):
        read = len(list(infer.iter_frames(cut)))
    assert 0 < read < 17
    assert f"video {cut} ends after {read} of the 17 frames its header announces" in caplog.text


def test_a_run_directory_whose_config_json_is_not_json_is_named_when_training_resumes(
    tmp_path, smooth_pairs
):
    from dfpnet_tf.training import config as config_lib
    from dfpnet_tf.training import loop

    (tmp_path / "config.json").write_text('{"model": ')
    train_config = config_lib.TrainConfig(epochs=1, batch_size=2, steps_per_epoch=1, progress=False)
    with pytest.raises(ValueError) as error:
        loop.train(
            str(tmp_path),
            training.tiny_model_config(),
            train_config,
            dataset=training.pair_dataset(smooth_pairs, 2),
        )
    assert str(error.value) == (
        f"{tmp_path}/config.json is not valid JSON (Expecting value: line 1 column 11 (char "
        "10)); expected the configuration dfpnet-train writes"
    )
    assert (tmp_path / "config.json").read_text() == '{"model": '  # left as it was


@pytest.mark.slow
@pytest.mark.parametrize(
    "command",
    [
        ["-m", "data_pipeline.inspect_cli", "inspect", "--dataset=kitti_raw", "--data_dir=DIR"],
        [
            "-m",
            "dfpnet_tf.training.cli",
            "--run_dir=RUN",
            "--model_preset=tiny",
            "--data=dataset=kitti_raw",
            "--data=data_dir=DIR",
            "--data=height=64",
            "--data=width=128",
        ],
    ],
)
def test_a_missing_dataset_is_one_line_without_a_traceback(tmp_path, command):
    missing, run_dir = tmp_path / "no_such_dataset", tmp_path / "run"
    args = [a.replace("DIR", str(missing)).replace("RUN", str(run_dir)) for a in command]
    done = subprocess.run(
        [sys.executable, *args],
        cwd=ROOT,
        env=processes.env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    tool = "dfpnet-data" if "inspect" in args else "dfpnet-train"
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr[-3000:]
    assert done.stderr.strip().splitlines()[-1] == (
        f"{tool}: error: directory {missing} not found; expected the KITTI raw layout "
        "<root>/<date>/<date>_drive_<id>_sync/image_02/data/%010d.png with <root>/<date>/calib_cam_to_cam.txt"
    )
    assert not run_dir.exists()


@pytest.mark.parametrize(
    "flag, message",
    [
        (
            "--height=100",
            "--height=100: expected a positive multiple of 32 (the encoder halves it 5 times)",
        ),
        ("--batch=0", "--batch=0: expected a positive integer"),
    ],
)
def test_dfpnet_summary_refuses_a_size_the_encoder_cannot_take_in_one_line(flag, message):
    done = subprocess.run(
        [sys.executable, "-m", "dfpnet_tf.model.summary", flag],
        cwd=ROOT,
        env=processes.env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert (
        done.returncode == 1
        and done.stderr.strip().splitlines()[-1] == f"dfpnet-summary: error: {message}"
    )
