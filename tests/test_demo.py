"""The demo's verdict (results.json) from the evaluation tables, without training: which scores are
ahead of every rival, and each score's ratio to its trivial baseline, the cars included when the
drive has them."""

import json

import pytest

from dfpnet_tf import demo


def _write(directory, name, table):
    (directory / f"{name}.json").write_text(json.dumps(table))


def _tables(directory, model_depth):
    _write(directory, "depth", model_depth)
    _write(directory, "flow", {"epe": 0.5, "epe_fg": 0.9})
    _write(directory, "pose", {"ate_mean": 0.02})
    _write(directory, "untrained_depth", {"abs_rel": 0.45})
    _write(directory, "untrained_flow", {"epe": 6.0})
    _write(directory, "untrained_pose", {"ate_mean": 0.2})
    _write(directory, "baseline_depth", {"abs_rel": 0.4, "abs_rel_fg": 0.3})
    _write(directory, "baseline_flow", {"epe": 1.0, "epe_fg": 2.0})
    _write(directory, "baseline_pose", {"ate_mean": 0.1})


def test_results_give_the_verdict_and_the_ratios_cars_included(tmp_path):
    _tables(tmp_path, {"abs_rel": 0.2, "abs_rel_fg": 0.36})
    results = demo._results(str(tmp_path))  # pylint: disable=protected-access
    assert results["ahead"] == {"abs_rel": True, "epe": True, "ate_mean": True}
    assert results["ahead_of_every_baseline"]
    ratios = results["ratio_to_baseline"]
    assert ratios.keys() == {"abs_rel", "epe", "ate_mean", "abs_rel_fg", "epe_fg"}
    assert abs(ratios["abs_rel"] - 0.5) < 1e-12 and abs(ratios["abs_rel_fg"] - 1.2) < 1e-12
    assert abs(ratios["epe_fg"] - 0.45) < 1e-12 and abs(ratios["ate_mean"] - 0.2) < 1e-12
    assert "abs_rel_fg 1.20x" in demo._summary(results)  # pylint: disable=protected-access


def test_a_model_behind_a_rival_is_not_ahead_and_a_drive_without_cars_has_no_car_ratio(tmp_path):
    _tables(tmp_path, {"abs_rel": 0.42})
    results = demo._results(str(tmp_path))  # pylint: disable=protected-access
    assert (
        results["ahead"]["abs_rel"] is False
    )  # behind the constant map (0.4), ahead of untrained (0.45)
    assert not results["ahead_of_every_baseline"]
    assert "abs_rel_fg" not in results["ratio_to_baseline"]


def _run_dir(directory, checkpoint_steps, train):
    (directory / "checkpoints").mkdir(parents=True)
    for step in checkpoint_steps:
        (directory / "checkpoints" / f"ckpt-{step}.index").write_text("")
    (directory / "config.json").write_text(json.dumps({"train": train}))
    return str(directory)


def test_a_run_cut_by_the_time_budget_is_named_in_the_summary(tmp_path):
    _tables(tmp_path, {"abs_rel": 0.2})
    results = demo._results(str(tmp_path))  # pylint: disable=protected-access
    schedule = {"max_steps": 0, "epochs": 4, "steps_per_epoch": 150}
    results["training"] = demo._training_extent(  # pylint: disable=protected-access
        _run_dir(tmp_path / "cut", [150, 231], schedule)
    )
    assert results["training"] == {"steps": 231, "planned_steps": 600}
    assert "Training stopped at step 231 of 600" in demo._summary(results)  # pylint: disable=protected-access
    results["training"] = demo._training_extent(  # pylint: disable=protected-access
        _run_dir(tmp_path / "whole", [450, 600], schedule)
    )
    assert results["training"] == {"steps": 600, "planned_steps": 600}
    assert "Training stopped" not in demo._summary(results)  # pylint: disable=protected-access
    # max_steps bounds the schedule when set; an epoch length left to the data gives no planned
    # total.
    capped = demo._training_extent(  # pylint: disable=protected-access
        _run_dir(tmp_path / "capped", [10], dict(schedule, max_steps=40))
    )
    assert capped == {"steps": 10, "planned_steps": 40}
    unknown = demo._training_extent(  # pylint: disable=protected-access
        _run_dir(tmp_path / "unknown", [10], dict(schedule, steps_per_epoch=0))
    )
    assert unknown == {"steps": 10, "planned_steps": None}


def test_steps_side_by_side_print_in_order_and_a_failure_stops_the_demo_after_all_ended(
    tmp_path, capsys
):
    first, last = tmp_path / "first.json", tmp_path / "last.json"
    first.write_text('{"first": 1}')
    last.write_text('{"last": 2}')
    steps = [
        ("json.tool", [str(first)]),
        ("json.tool", [str(tmp_path / "missing.json")]),
        ("json.tool", [str(last)]),
    ]
    with pytest.raises(SystemExit, match=r"demo step failed: json\.tool \(exit code 2\)"):
        demo._tools_side_by_side(steps)  # pylint: disable=protected-access
    printed = capsys.readouterr().out
    order = [printed.index(text) for text in ('"first": 1', "missing.json", '"last": 2')]
    assert order == sorted(order), printed
    assert printed.count("\n$ ") == 3
