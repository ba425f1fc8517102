"""The ablation driver (`python -m dfpnet_tf.ablation`): its rows file, its table, and one tiny
study end to end."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest
from support.training import experiment_train_config

from dfpnet_tf import ablation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _write(path, text):
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
    return path


def test_rows_file_parses_names_and_flags(tmp_path):
    path = _write(
        tmp_path / "rows.txt",
        "# comment\n\nrecipe |\nno_ssim | --train=loss.ssim_weight=0 --model=x=1\n",
    )
    assert ablation.read_rows(path) == [
        ("recipe", []),
        ("no_ssim", ["--train=loss.ssim_weight=0", "--model=x=1"]),
    ]


def test_a_rows_file_may_name_its_base_experiment(tmp_path):
    path = _write(tmp_path / "rows.txt", "# rows\n@base experiments/x.cfg\nrecipe |\n")
    assert ablation.rows_base(path) == "experiments/x.cfg"
    assert ablation.read_rows(path) == [("recipe", [])]
    assert ablation.rows_base(_write(tmp_path / "plain.txt", "recipe |\n")) is None
    with pytest.raises(ValueError, match="expected one `@base PATH` line"):
        ablation.rows_base(_write(tmp_path / "two.txt", "@base a.cfg\n@base b.cfg\nrecipe |\n"))
    with pytest.raises(ValueError, match="expected one `@base PATH` line"):
        ablation.rows_base(_write(tmp_path / "empty.txt", "@base\nrecipe |\n"))


@pytest.mark.parametrize(
    "text,message",
    [
        ("recipe --flag\n", "expected `name | flags`"),
        ("a b | --x\n", "row name must be"),
        ("a |\na | --x\n", "appears twice"),
        ("# nothing\n", "names no rows"),
    ],
)
def test_bad_rows_files_are_refused_naming_the_line(tmp_path, text, message):
    with pytest.raises(ValueError, match=message):
        ablation.read_rows(_write(tmp_path / "rows.txt", text))


def test_table_gives_means_and_ratios_to_the_baselines():
    rows = [("recipe", []), ("off", ["--x"])]
    records = {
        ("recipe", 0): {
            "row": "recipe",
            "seed": 0,
            "metrics": {"abs_rel": 0.1, "epe": 1.0, "ate_mean": 0.01},
        },
        ("recipe", 1): {
            "row": "recipe",
            "seed": 1,
            "metrics": {"abs_rel": 0.3, "epe": 3.0, "ate_mean": 0.03},
        },
        ("off", 0): {"row": "off", "seed": 0, "error": "training failed"},
    }
    baselines = {"depth": {"abs_rel": 0.4}, "flow": {"epe": 4.0}, "pose": {"ate_mean": 0.2}}
    text = ablation.table(rows, records, baselines)
    lines = text.splitlines()
    assert (
        lines[0]
        == "| row | seeds | abs_rel (x baseline) | epe (x baseline) | ate_mean (x baseline) |"
    )
    assert lines[2] == "| baseline | - | 0.4000 | 4.0000 | 0.2000 |"
    assert lines[3] == (
        "| recipe | 0,1 | 0.2000 (0.50x; 0.25 / 0.75) | 2.0000 (0.50x; 0.25 / 0.75) "
        "| 0.0200 (0.10x; 0.05 / 0.15) |"
    )
    assert len(lines) == 4  # the failed row has no scores


@pytest.mark.long(minutes=7.5)
@pytest.mark.slow
def test_a_tiny_study_trains_scores_and_resumes(tmp_path):
    data = tmp_path / "data"
    held_out = tmp_path / "held_out"
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2")
    other_drive = tmp_path / "held_out_2"
    for out, seed, sequences in ((data, 0, 1), (held_out, 1, 1), (other_drive, 2, 1)):
        subprocess.run(
            [
                sys.executable,
                "-m",
                "data_pipeline.synth.cli",
                f"--out={out}",
                f"--sequences={sequences}",
                "--frames=6",
                "--height=64",
                "--width=128",
                f"--seed={seed}",
            ],
            cwd=ROOT,
            env=env,
            check=True,
            capture_output=True,
        )
    # One row trained: the table of several rows is
    # test_table_gives_means_and_ratios_to_the_baselines, and each row costs a training and three
    # evaluation processes.
    rows = _write(tmp_path / "rows.txt", "ssim | --train=loss.ssim_weight=0.85\n")
    command = [
        sys.executable,
        "-m",
        "dfpnet_tf.ablation",
        f"--rows={rows}",
        f"--out={tmp_path / 'study'}",
        f"--train_dir={data}",
        f"--test_dir={held_out}",
        "--seeds=0",
        "--height=64",
        "--width=128",
        "--base=experiments/smoke.cfg",
        "--extra=--train=epochs=1",
        "--extra=--train=steps_per_epoch=2",
    ]
    first = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    with open(tmp_path / "study" / "results.jsonl", encoding="utf-8") as f:
        records = [json.loads(line) for line in f]
    assert [r["row"] for r in records] == ["ssim"]
    with open(os.path.join(records[0]["run_dir"], "config.json"), encoding="utf-8") as f:
        assert (
            json.load(f)["train"]["loss"]["ssim_weight"] == 0.85
        )  # the row's flag reached the training
    assert records[0]["metrics"]["abs_rel"] > 0 and records[0]["metrics"]["epe"] > 0, records
    assert "| ssim | 0 |" in first.stdout
    # A second call finds every (row, seed) scored and trains nothing.
    second = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0 and "0 runs to train" in second.stdout, second.stdout[-2000:]
    # --table_only with a new row trains nothing and leaves the unscored row out of the table.
    rows.write_text("ssim | --train=loss.ssim_weight=0.85\nmore | --train=loss.auto_mask=true\n")
    third = subprocess.run(
        command + ["--table_only"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert third.returncode == 0 and "0 runs to train" in third.stdout, third.stdout[-2000:]
    assert "| ssim | 0 |" in third.stdout and "| more |" not in third.stdout
    # --runs_from scores the trained run on another drive without training or touching it.
    run_dir = records[0]["run_dir"]
    before = {
        name: os.path.getmtime(os.path.join(run_dir, name))
        for name in os.listdir(run_dir)
        if name.startswith("eval_")
    }
    checkpoints = sorted(os.listdir(os.path.join(run_dir, "checkpoints")))
    # This time the base comes from the rows file's `@base` line instead of --base.
    rows.write_text(
        "@base experiments/smoke.cfg\nssim | --train=loss.ssim_weight=0.85\n"
        "more | --train=loss.auto_mask=true\n"
    )
    rescore = [
        f"--out={tmp_path / 'rescored'}" if c.startswith("--out=") else c
        for c in command
        if not c.startswith(("--train_dir=", "--test_dir=", "--base="))
    ] + [f"--runs_from={tmp_path / 'study'}", f"--test_dir={other_drive}"]
    fourth = subprocess.run(rescore, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert "base experiment: experiments/smoke.cfg" in fourth.stdout, fourth.stdout[-2000:]
    # Both rows of the rows file are asked for; the one never trained gets an error record.
    assert fourth.returncode == 0 and "2 runs to score" in fourth.stdout, fourth.stdout[-2000:]
    with open(tmp_path / "rescored" / "results.jsonl", encoding="utf-8") as f:
        rescored = sorted((json.loads(line) for line in f), key=lambda r: r["row"])
    assert "no trained run" in rescored[0]["error"] and rescored[0]["row"] == "more"
    rescored = rescored[1:]
    assert [r["run_dir"] for r in rescored] == [run_dir]
    assert rescored[0]["metrics"]["abs_rel"] != records[0]["metrics"]["abs_rel"]
    assert os.path.exists(tmp_path / "rescored" / "ssim" / "seed0" / "eval_depth.json")
    assert not os.path.exists(tmp_path / "rescored" / "ssim" / "seed0" / "checkpoints")
    assert sorted(os.listdir(os.path.join(run_dir, "checkpoints"))) == checkpoints
    assert before == {name: os.path.getmtime(os.path.join(run_dir, name)) for name in before}


def _drives(root, count):
    for k in range(count):
        os.makedirs(os.path.join(root, "2000_01_01", f"2000_01_01_drive_{k:04d}_sync"))
    return str(root)


def test_a_held_out_root_must_hold_exactly_one_drive(tmp_path):
    from absl import app  # pylint: disable=import-outside-toplevel

    assert ablation.drive_count(_drives(tmp_path / "one", 1), "test_dir", one=True) == 1
    assert ablation.drive_count(_drives(tmp_path / "three", 3), "train_dir") == 3
    with pytest.raises(app.UsageError, match="holds 3 drives .*drive_0000_sync.*must hold one"):
        ablation.drive_count(str(tmp_path / "three"), "test_dir", one=True)
    with pytest.raises(app.UsageError, match="holds no synthetic drive"):
        ablation.drive_count(str(tmp_path / "none"), "test_dir", one=True)


def test_every_row_of_the_shipped_10hz_study_names_real_config_fields():
    """A typo in a row would only show after an hour of training the rows before it."""
    from data_pipeline import DataConfig  # pylint: disable=import-outside-toplevel
    from dfpnet_tf.model import DFPNetConfig  # pylint: disable=import-outside-toplevel
    from dfpnet_tf.training import config as train_config  # pylint: disable=import-outside-toplevel

    path = os.path.join(ROOT, "experiments", "ablation_10hz.txt")
    rows = ablation.read_rows(path)
    assert os.path.exists(os.path.join(ROOT, ablation.rows_base(path)))
    assert {"demo_recipe", "paper", "pose_scale_10x", "floor_free"} <= {name for name, _ in rows}
    for name, flags in rows:
        model = [f[len("--model=") :] for f in flags if f.startswith("--model=")]
        train = [f[len("--train=") :] for f in flags if f.startswith("--train=")]
        data = [f[len("--data=") :] for f in flags if f.startswith("--data=")]
        assert len(model) + len(train) + len(data) == len(flags), (name, flags)
        train_config.apply_overrides(DFPNetConfig.tiny(), model, "model")
        train_config.apply_overrides(train_config.TrainConfig(), train, "train")
        train_config.apply_overrides(DataConfig(), data, "data")


@pytest.mark.slow  # imports TensorFlow (through the training config)
def test_the_study_base_keeps_the_objective_its_rows_were_measured_with():
    # The 10 Hz study's base reads the demo's experiment and undoes what the demo changed since the
    # study's rows were measured; a new departure in demo.cfg must be undone here too, or every row
    # of the study silently changes meaning.
    base = ablation.rows_base(os.path.join(ROOT, "experiments", "ablation_10hz.txt"))
    assert base == "experiments/ablation_10hz.cfg"
    study = experiment_train_config(base)
    demo = experiment_train_config("experiments/demo.cfg")
    assert (study.loss.lambda_sd, study.loss.lambda_rc, study.loss.rc_mean_over) == (
        1.0,
        0.0,
        "outside",
    )
    assert (demo.loss.lambda_sd, demo.loss.lambda_rc, demo.loss.rc_mean_over) == (
        0.0,
        0.05,
        "image",
    )
    # The rows were trained for 600 steps, 4 epochs of 150; the demo now trains 8.
    assert (study.epochs, study.steps_per_epoch) == (4, 150)
    assert (demo.epochs, demo.steps_per_epoch) == (8, 150)
    # The rows keep no moving average of the weights; the demo reads one.
    assert (study.weight_average, demo.weight_average) == (0.0, 0.99)
    # Apart from those, the study's training is the demo's.
    as_demo = dataclasses.replace(
        study,
        loss=dataclasses.replace(study.loss, lambda_sd=0.0, lambda_rc=0.05, rc_mean_over="image"),
        epochs=8,
        weight_average=0.99,
    )
    assert as_demo == demo
