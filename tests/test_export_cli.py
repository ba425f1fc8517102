"""Tests of the dfpnet-export command line (dfpnet_tf.export.cli) on a run directory."""

import json
import os

import numpy as np
import pytest
import tensorflow as tf
from support import training
from support.processes import export_cli

from dfpnet_tf.export import savedmodel
from dfpnet_tf.model import DFPNetConfig, build_dfpnet


@pytest.mark.slow
def test_export_from_a_run_directory_restores_its_weights(tmp_path):
    config = DFPNetConfig.tiny()
    tf.keras.utils.set_random_seed(11)
    model = build_dfpnet(config)
    run_dir = str(tmp_path / "run")
    training.fake_run_directory(run_dir, model, config)
    out = str(tmp_path / "export")
    done = export_cli(f"--checkpoint={run_dir}", f"--out={out}")
    assert done.returncode == 0, done.stderr[-3000:]
    loaded = savedmodel.load_serving_model(out, required=savedmodel.SIGNATURES)
    rng = np.random.default_rng(0)
    image_t = rng.integers(0, 256, (1, 64, 96, 3), dtype=np.uint8)
    image_t1 = np.roll(image_t, 1, axis=1)
    exported = loaded.signatures["pose"](
        image_t=tf.constant(image_t), image_t1=tf.constant(image_t1)
    )["pose"]
    # The checkpoint's weights, not a fresh initialisation: the pose equals the saved model's own.
    expected = savedmodel.DFPNetServing(model).serve("pose", image_t, image_t1)["pose"]
    np.testing.assert_allclose(exported.numpy(), expected.numpy(), rtol=1e-4, atol=1e-7)
    with open(os.path.join(out, savedmodel.METADATA_FILE), encoding="utf-8") as f:
        assert json.load(f)["model_config"] == config.to_dict()


@pytest.mark.slow
def test_export_bad_run_directories_fail_with_a_clear_message(tmp_path):
    done = export_cli(f"--checkpoint={tmp_path / 'nope'}", f"--out={tmp_path / 'o'}")
    assert (
        done.returncode != 0 and "does not exist" in done.stderr and "Traceback" not in done.stderr
    )
    (tmp_path / "run").mkdir()
    done = export_cli(f"--checkpoint={tmp_path / 'run'}", f"--out={tmp_path / 'o'}")
    assert done.returncode != 0 and "config.json" in done.stderr and "Traceback" not in done.stderr
    done = export_cli(f"--out={tmp_path / 'o'}")
    assert done.returncode != 0 and "exactly one of --checkpoint" in done.stderr
