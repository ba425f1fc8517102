"""build_dataset: pair order, determinism and exact resume, mixes, stages, cache, bad files, the
CLI."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import tensorflow as tf
from support import fixtures as fx

from data_pipeline import DataConfig, build_dataset, plan_stages


def _kitti(tmp_path, frames=5, **kwargs):
    root = str(tmp_path / "kitti")
    fx.make_kitti_raw(root, drives=(("2011_09_26", "0001", frames),), **kwargs)
    return root


def test_pairs_arrive_in_order_as_gray_t_then_t1(tmp_path):
    config = DataConfig(
        dataset="kitti_raw",
        data_dir=_kitti(tmp_path),
        height=64,
        width=96,
        augment=False,
        shuffle=False,
    )
    dataset, pairs = build_dataset(config, batch_size=2)
    batches = list(dataset.take(4))
    assert pairs == 4
    got = [levels for b in batches for levels in fx.frame_levels(b)]
    order = [(fx.frame_level(n), fx.frame_level(n + 1)) for n in range(4)]
    assert got == order + order  # epoch 0 then epoch 1, batches cross the epoch boundary
    assert batches[0]["image"].shape == (2, 64, 96, 2) and batches[0]["rgb"].shape == (2, 64, 96, 6)
    assert batches[0]["K"].shape == (2, 3, 3) and "depth_gt" not in batches[0]


def test_shuffle_is_a_per_epoch_permutation_fixed_by_the_seed(tmp_path):
    config = DataConfig(
        dataset="kitti_raw", data_dir=_kitti(tmp_path, frames=9), height=32, width=64, augment=False
    )

    def order(seed):
        dataset, _ = build_dataset(config, batch_size=8, seed=seed)
        return [levels[0] for b in dataset.take(3) for levels in fx.frame_levels(b)]

    a, b = order(1), order(2)
    assert a == order(1) and a != b
    for epoch in range(3):
        assert sorted(a[8 * epoch : 8 * epoch + 8]) == [fx.frame_level(n) for n in range(8)]
    assert a[:8] != a[8:16]


@pytest.mark.slow
def test_iterator_checkpoint_resumes_exactly_with_augmentation(tmp_path):
    config = DataConfig(
        dataset="synthetic", data_dir=_kitti(tmp_path, with_gt=True), height=64, width=96
    )
    dataset, _ = build_dataset(config, batch_size=2, seed=3)
    iterator = iter(dataset)
    for _ in range(3):
        next(iterator)
    checkpoint = tf.train.Checkpoint(iterator=iterator)
    path = checkpoint.save(str(tmp_path / "ckpt" / "it"))
    expected = [next(iterator) for _ in range(3)]
    fresh = iter(build_dataset(config, batch_size=2, seed=3)[0])
    tf.train.Checkpoint(iterator=fresh).restore(path)
    for want in expected:
        got = next(fresh)
        for key in want:
            np.testing.assert_array_equal(got[key].numpy(), want[key].numpy(), err_msg=key)


@pytest.mark.slow
def test_cache_gives_the_same_stream(tmp_path):
    root = _kitti(tmp_path, with_gt=True)
    streams = []
    for cache in (False, True):
        config = DataConfig(dataset="synthetic", data_dir=root, height=64, width=96, cache=cache)
        streams.append(list(build_dataset(config, batch_size=2, seed=4)[0].take(5)))
    for plain, cached in zip(*streams):
        for key in plain:
            np.testing.assert_array_equal(plain[key].numpy(), cached[key].numpy(), err_msg=key)


def test_ground_truth_is_resized_and_scaled(tmp_path):
    config = DataConfig(
        dataset="synthetic",
        data_dir=_kitti(tmp_path, with_gt=True),
        height=32,
        width=64,
        augment=False,
        shuffle=False,
    )
    batch = next(iter(build_dataset(config, batch_size=2)[0]))
    # Fixture: depth 5 + n (row 0 invalid), flow (1.5 + n, -0.25) px at 96x64 (column 0 invalid).
    np.testing.assert_allclose(batch["depth_gt"][:, 10, 10, 0], [5.0, 6.0], atol=1 / 256)
    np.testing.assert_allclose(
        batch["flow_gt"][:, 10, 10].numpy(), [[1.0, -0.125], [5 / 3, -0.125]], atol=1e-3
    )
    assert batch["flow_valid"][0, 10, 0, 0] == 0.0 and batch["flow_valid"][0, 10, 10, 0] == 1.0


@pytest.mark.slow
def test_mix_weights_hold_and_each_sample_carries_its_own_K(tmp_path):
    fx.make_cityscapes(
        str(tmp_path / "cs"), snippets=(("000000", 6),), hw=(64, 96), disparity=1 + 256 * 8
    )
    kitti = _kitti(tmp_path)
    config = DataConfig(
        dataset="cityscapes:0.8,kitti_raw:0.2",
        data_dirs=f"cityscapes={tmp_path}/cs,kitti_raw={kitti}",
        height=32,
        width=64,
        augment=False,
    )
    dataset, pairs = build_dataset(config, batch_size=50, seed=0)
    fx_values = np.concatenate([b["K"][:, 0, 0].numpy() for b in dataset.take(20)])
    kitti_fx = fx.KITTI_K[0, 0] * 64 / 96
    cs_fx = fx.CITYSCAPES_CAMERA["fx"] * 64 / 96
    is_cs = np.isclose(fx_values, cs_fx, atol=1e-3)
    assert np.all(is_cs | np.isclose(fx_values, kitti_fx, atol=1e-3))
    assert abs(is_cs.mean() - 0.8) < 0.04  # 1000 draws: 4 standard deviations
    assert pairs == 4 + 4
    batch = next(
        iter(dataset)
    )  # Cityscapes has depth GT, KITTI raw has none: zeros for its samples
    cs = np.isclose(batch["K"][:, 0, 0].numpy(), cs_fx, atol=1e-3)
    assert np.all(batch["depth_gt"].numpy()[~cs] == 0) and np.all(
        batch["depth_gt"].numpy()[cs][:, 5, 5] > 0
    )


def test_stages_run_cityscapes_then_kitti(tmp_path):
    fx.make_cityscapes(str(tmp_path / "cs"), snippets=(("000000", 6),), hw=(64, 96))
    kitti = _kitti(tmp_path)
    config = DataConfig(
        stages="cityscapes@2;kitti_raw@1",
        data_dirs=f"cityscapes={tmp_path}/cs,kitti_raw={kitti}",
        height=32,
        width=64,
        augment=False,
    )
    plans = plan_stages(config)
    assert [p.pairs_per_epoch for p in plans] == [4, 4] and [p.epochs for p in plans] == [2, None]
    dataset, pairs = build_dataset(config, batch_size=3, seed=0, plans=plans)
    fx_values = [b["K"][0, 0, 0].numpy() for b in dataset.take(6)]
    cs_fx = fx.CITYSCAPES_CAMERA["fx"] * 64 / 96
    assert (
        np.allclose(fx_values[:2], cs_fx) and not np.isclose(fx_values[2:], cs_fx).any()
    )  # 2*4//3 = 2 steps
    assert pairs == 4


def test_unknown_dataset_and_missing_dirs_fail_early(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset 'kitty'.*kitti_raw"):
        build_dataset(DataConfig(dataset="kitty", data_dir=str(tmp_path)), 1)
    with pytest.raises(ValueError, match="no directory for dataset 'cityscapes'"):
        build_dataset(
            DataConfig(dataset="cityscapes:1,kitti_raw:1", data_dirs=f"kitti_raw={tmp_path}"), 1
        )
    with pytest.raises(ValueError, match="weight of 'kitti_raw' is 0"):
        build_dataset(DataConfig(dataset="cityscapes:1,kitti_raw:0", data_dir=str(tmp_path)), 1)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        build_dataset(DataConfig(dataset="kitti_raw", data_dir=str(tmp_path / "nowhere")), 1)


def test_corrupt_png_found_only_at_decode_does_not_crash_the_epoch(tmp_path):
    root = _kitti(tmp_path, frames=4)
    fx.corrupt_body(
        os.path.join(
            root, "2011_09_26", "2011_09_26_drive_0001_sync", "image_02", "data", "0000000001.png"
        )
    )
    config = DataConfig(
        dataset="kitti_raw", data_dir=root, height=32, width=64, augment=False, shuffle=False
    )
    levels = [
        lv for b in build_dataset(config, batch_size=1)[0].take(3) for lv in fx.frame_levels(b)
    ]
    assert (
        levels == [(fx.frame_level(2), fx.frame_level(3))] * 3
    )  # the two pairs using frame 1 are dropped
    strict = DataConfig(
        dataset="kitti_raw", data_dir=root, height=32, width=64, augment=False, strict=True
    )
    with pytest.raises(tf.errors.InvalidArgumentError):
        list(build_dataset(strict, batch_size=1)[0].take(3))


@pytest.mark.slow
def test_inspect_cli_json_report(tmp_path):
    root = _kitti(tmp_path, frames=4)
    fx.truncate(
        os.path.join(
            root, "2011_09_26", "2011_09_26_drive_0001_sync", "image_02", "data", "0000000003.png"
        )
    )
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "data_pipeline.inspect_cli",
            "inspect",
            "--dataset=kitti_raw",
            f"--data_dir={root}",
            "--json",
            "--height=32",
            "--width=64",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"},
        check=True,
    )
    report = json.loads(out.stdout)
    assert report["pairs"] == 2 and report["sequences"] == 1 and report["image_size"] == [64, 96]
    assert (
        report["skipped"][0]["reason"].startswith("truncated PNG") and len(report["skipped"]) == 1
    )
    np.testing.assert_allclose(report["K"]["original"], fx.KITTI_K, rtol=1e-6)
    K = fx.KITTI_K
    sx, sy = 64 / 96, 32 / 64
    np.testing.assert_allclose(
        report["K"]["resized"],
        [
            [K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5],
            [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5],
            [0, 0, 1],
        ],
        rtol=1e-5,
    )
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "data_pipeline.inspect_cli",
            "inspect",
            "--dataset=kitty",
            f"--data_dir={root}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode != 0 and "known datasets" in bad.stderr
