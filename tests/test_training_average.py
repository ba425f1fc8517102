"""The moving average of the weights (`TrainConfig.weight_average`, `training.averaging`): its update
in the distributed step, its place in the checkpoints, and which weights evaluation reads."""

import dataclasses
import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np
import pytest
import tensorflow as tf
from support import training

from dfpnet_tf import losses
from dfpnet_tf.model import build_dfpnet
from dfpnet_tf.training import averaging, loop
from dfpnet_tf.training import checkpoint as checkpoint_lib
from dfpnet_tf.training import config as config_lib
from dfpnet_tf.training import step as step_lib


def _trainable(model):
    return [v.numpy() for v in model.trainable_weights]


def test_the_decay_forgets_the_initial_weights_within_the_first_updates():
    decays = [float(averaging.decay_at(0.99, t)) for t in (1, 2, 1000, 10_000)]
    np.testing.assert_allclose(decays[:3], [2 / 11, 3 / 12, 0.99], rtol=1e-6)
    assert decays[3] == pytest.approx(0.99)


@pytest.mark.slow
def test_the_step_blends_each_update_into_the_average():
    """Three updates of a tiny model under MirroredStrategy: after each, average = d a + (1 - d) w with
    the weights the update left, d = min(0.9, (1 + t) / (10 + t))."""
    images = training.smooth_pairs(4, height=32, width=64, seed=2)
    strategy = tf.distribute.MirroredStrategy(["/cpu:0"])
    with strategy.scope():
        model = build_dfpnet(training.tiny_model_config())
        optimizer = tf.keras.optimizers.Adam(1e-2)
        optimizer.build(model.trainable_variables)
        averaged = averaging.build_averaged_model(model, training.tiny_model_config(), "float32")
    config = losses.LossConfig()
    step_fn = step_lib.make_distributed_step(
        strategy, model, optimizer, config, 4, averaged=averaged, average_decay=0.9
    )
    iterator = iter(training.pair_dataset(images, 4))
    expected = _trainable(model)
    for t in (1, 2, 3):
        logs = step_fn(iterator, losses.default_weights(config))
        assert float(logs["finite"]) == 1.0
        d = min(0.9, (1 + t) / (10 + t))
        expected = [d * a + (1 - d) * w for a, w in zip(expected, _trainable(model))]
    moved = max(float(np.abs(a - w).max()) for a, w in zip(expected, _trainable(model)))
    assert moved > 1e-3  # the average is not the last weights
    for variable, want in zip(averaged.trainable_weights, expected):
        for replica in variable.values:
            np.testing.assert_allclose(replica.numpy(), want, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_a_run_with_an_average_is_evaluated_with_it_and_resumes_it(tmp_path, smooth_pairs):
    """The checkpoint holds both sets of weights; `load_model_from_run` reads the average unless
    told otherwise; a resumed run restores it; a run without one says so when it is asked for."""
    train_config = config_lib.TrainConfig(
        epochs=1,
        batch_size=2,
        steps_per_epoch=6,
        checkpoint_every=3,
        image_every=0,
        progress=False,
        learning_rate=1e-2,
        weight_average=0.5,
    )
    run_dir = str(tmp_path / "run")
    config = training.tiny_model_config()
    dataset = training.pair_dataset(smooth_pairs, 2)
    result = loop.train(run_dir, config, train_config, dataset=dataset)
    assert result.step == 6
    prefix = checkpoint_lib.latest_checkpoint(run_dir)
    assert averaging.has_average(prefix)

    last = checkpoint_lib.load_model_from_run(run_dir, averaged=False)
    for loaded, trained in zip(_trainable(last), _trainable(result.model)):
        np.testing.assert_array_equal(loaded, trained)
    default = checkpoint_lib.load_model_from_run(run_dir)
    gap = max(
        float(np.abs(a - b).max()) for a, b in zip(_trainable(default), _trainable(result.model))
    )
    assert gap > 1e-4  # the default read is the average, not the last step's weights

    # A second run directory resumed from step 3 holds the same average at step 6 as the first.
    resumed_dir = str(tmp_path / "resumed")
    loop.train(resumed_dir, config, dataclasses.replace(train_config, max_steps=3), dataset=dataset)
    loop.train(resumed_dir, config, train_config, dataset=training.pair_dataset(smooth_pairs, 2))
    resumed = checkpoint_lib.load_model_from_run(resumed_dir)
    for a, b in zip(_trainable(resumed), _trainable(default)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)

    plain_dir = str(tmp_path / "plain")
    without = dataclasses.replace(train_config, weight_average=0.0)
    loop.train(plain_dir, config, without, dataset=dataset)
    assert not averaging.has_average(checkpoint_lib.latest_checkpoint(plain_dir))
    with pytest.raises(ValueError, match="holds no averaged weights"):
        checkpoint_lib.load_model_from_run(plain_dir, averaged=True)


def test_weight_average_outside_0_1_is_refused():
    with pytest.raises(ValueError, match=r"weight_average must be in \[0, 1\).*received 1.0"):
        config_lib.TrainConfig(weight_average=1.0)
