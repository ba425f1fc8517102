"""Shared pieces of the training tests: in-memory pairs, small models, a fake run directory, and the
entry point of the subprocess tests.

Multi-replica, multi-worker and kill -9 tests need a fresh TensorFlow per process (logical devices
and collectives are configured before TensorFlow initialises), so they run this module in a
subprocess, with `tests/` on its PYTHONPATH (`processes.support_env()`,
`processes.training_command(...)`):

    python -m support.training replicas OUT.json
    python -m support.training run RUN_DIR            (deterministic run; RUN_DIR/final_weights.npz)
    python -m support.training worker RUN_DIR OUT.npz  (under TF_CONFIG)

By hand, from the repository root:
`PYTHONPATH=tests:. python -m support.training replicas OUT.json`.
"""

import dataclasses
import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import cv2
import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SIZE = 64
FOCAL = 50.0


def smooth_pairs(count, height=SIZE, width=SIZE, shift=2, seed=0):
    """[count, H, W, 2] float32 pairs: a blurred-noise frame and the same frame moved `shift` px
    right."""
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(count):
        canvas = cv2.GaussianBlur(
            rng.uniform(0, 1, (height, width + 8)).astype(np.float32), (0, 0), 2.0
        )
        canvas = (canvas - canvas.min()) / (canvas.max() - canvas.min())
        pairs.append(
            np.stack([canvas[:, 4 : 4 + width], canvas[:, 4 - shift : 4 - shift + width]], axis=-1)
        )
    return np.stack(pairs).astype(np.float32)


def intrinsics(count, height=SIZE, width=SIZE):
    K = np.array([[FOCAL, 0, (width - 1) / 2], [0, FOCAL, (height - 1) / 2], [0, 0, 1]], np.float32)
    return np.repeat(K[None], count, axis=0)


def pair_dataset(images, batch_size):
    """Infinite dataset of GLOBAL batches over `images`, in order (deterministic,
    checkpointable)."""
    import tensorflow as tf

    elements = {"image": images, "K": intrinsics(len(images), images.shape[1], images.shape[2])}
    return (
        tf.data.Dataset.from_tensor_slices(elements).repeat().batch(batch_size, drop_remainder=True)
    )


def tiny_model_config():
    from dfpnet_tf.model import DFPNetConfig

    # Dropout off: it draws stateful random numbers, which no checkpoint or replica split
    # reproduces.
    return dataclasses.replace(DFPNetConfig.tiny(), dropout_rate=0.0)


def small_dense_model():
    """A Dense(2) model on 3 inputs and its built Adam optimizer: the cheapest thing to
    checkpoint."""
    import tensorflow as tf

    inputs = tf.keras.Input((3,))
    model = tf.keras.Model(inputs, tf.keras.layers.Dense(2)(inputs))
    optimizer = tf.keras.optimizers.Adam(1e-3)
    optimizer.build(model.trainable_variables)
    return model, optimizer


def fake_run_directory(run_dir, model, config):
    """A run directory as dfpnet-train lays it out (INTERFACES.md): config.json and a checkpoint of
    `model=`."""
    import tensorflow as tf

    os.makedirs(run_dir)
    with open(os.path.join(run_dir, "config.json"), "w", encoding="utf-8") as f:
        json.dump({"model": config.to_dict(), "train": {}, "data": {}}, f)
    manager = tf.train.CheckpointManager(
        tf.train.Checkpoint(model=model), os.path.join(run_dir, "checkpoints"), 1
    )
    manager.save(checkpoint_number=7)


def _train_overrides(path):
    overrides = []
    with open(path, encoding="utf-8") as f:
        for line in (line.strip() for line in f):
            if line.startswith("--flagfile="):
                overrides += _train_overrides(os.path.join(_ROOT, line[len("--flagfile=") :]))
            elif line.startswith("--train="):
                overrides.append(line[len("--train=") :])
    return overrides


def experiment_train_config(cfg):
    """The `TrainConfig` of an experiment file (`cfg` relative to the checkout): its `--train=`
    values in the order absl applies them, nested `--flagfile=` lines expanded in place. The project
    reads experiment files only through absl's flag parsing; this is the few lines a test needs."""
    from dfpnet_tf.training import config as train_config

    overrides = _train_overrides(os.path.join(_ROOT, cfg))
    return train_config.apply_overrides(train_config.TrainConfig(), overrides, "train")


def weights_of(model):
    return {f"{i:04d}_{v.name}": v.numpy() for i, v in enumerate(model.weights)}


def _replicas(out_path):
    """Two steps on 2 logical CPU replicas, on 1 replica, and on 1 replica in 2 micro-batches, from
    the same weights and global batches.

    Plain SGD: the test is about the distribution (slicing, loss scaled by the global batch,
    all-reduce); Adam's normalised first steps would amplify the float summation-order differences
    of near-zero gradients into differences of the order of the learning rate that say nothing about
    it.
    """
    import tensorflow as tf

    cpu = tf.config.list_physical_devices("CPU")[0]
    tf.config.set_logical_device_configuration(cpu, [tf.config.LogicalDeviceConfiguration()] * 2)
    # Deterministic kernels, so that the only difference left is the order of the cross-replica sum.
    tf.config.experimental.enable_op_determinism()
    from dfpnet_tf import losses
    from dfpnet_tf.model import build_dfpnet
    from dfpnet_tf.training import step

    images = smooth_pairs(8, seed=3)
    tf.keras.utils.set_random_seed(0)
    initial = build_dfpnet(tiny_model_config()).get_weights()
    results = {}
    for name, devices, micro_batches in (
        ("two", ["/cpu:0", "/cpu:1"], 1),
        ("one", ["/cpu:0"], 1),
        ("micro", ["/cpu:0"], 2),
    ):
        strategy = tf.distribute.MirroredStrategy(devices)
        with strategy.scope():
            model = build_dfpnet(tiny_model_config())
            model.set_weights(initial)
            optimizer = tf.keras.optimizers.SGD(learning_rate=0.1)
            optimizer.build(model.trainable_variables)
        step_fn = step.make_distributed_step(
            strategy,
            model,
            optimizer,
            losses.LossConfig(),
            global_batch_size=4,
            micro_batches=micro_batches,
        )
        iterator = iter(pair_dataset(images, 4))
        step_losses, updates = [], []
        for _ in range(2):
            step_losses.append(
                float(step_fn(iterator, losses.default_weights(losses.LossConfig()))["loss"])
            )
            updates.append([w - w0 for w, w0 in zip(model.get_weights(), initial)])
        results[name] = (strategy.num_replicas_in_sync, step_losses, updates)
        if name == "one":
            # The single-replica loss of the second batch at the weights the two replicas reached
            # after their first step. The second steps of "two" and "one" start up to 4e-7 apart
            # (the summation order), which moves this loss by about 1e-5 (3e-5 relative, measured),
            # more than the bound; at the same weights the two agree to the last bit.
            model.set_weights([w0 + u for w0, u in zip(initial, results["two"][2][0])])
            second = iter(pair_dataset(images, 4).skip(1))
            results["one_at_two_weights"] = float(
                step_fn(second, losses.default_weights(losses.LossConfig()))["loss"]
            )

    def max_diff(name, k):
        return max(
            float(np.max(np.abs(a - b))) for a, b in zip(results[name][2][k], results["one"][2][k])
        )

    diffs = [max_diff("two", k) for k in range(2)]
    with open(out_path, "w", encoding="utf-8") as f:
        json.dump(
            {
                "replicas": [results["two"][0], results["one"][0]],
                "loss": [results["two"][1], results["one"][1]],
                "one_at_two_weights": results["one_at_two_weights"],
                "max_update": [
                    max(float(np.max(np.abs(u))) for u in results["one"][2][k]) for k in range(2)
                ],
                "max_update_diff": diffs,
                "num_weights": len(initial),
                "micro_loss": results["micro"][1],
                "micro_update_diff": max_diff("micro", 0),
            },
            f,
        )


def _deterministic_run(run_dir):
    from dfpnet_tf.training import config, loop

    images = smooth_pairs(8, seed=5)
    train_config = config.TrainConfig(
        epochs=2,
        batch_size=2,
        steps_per_epoch=8,
        checkpoint_every=4,
        keep_checkpoints=10,
        log_every=1,
        image_every=0,
        deterministic=True,
        seed=7,
        progress=False,
    )
    result = loop.train(run_dir, tiny_model_config(), train_config, dataset=pair_dataset(images, 2))
    np.savez(os.path.join(run_dir, "final_weights.npz"), **weights_of(result.model))
    print(json.dumps({"resumed_from": result.resumed_from, "step": result.step}))


def _worker(run_dir, out_path):
    from dfpnet_tf.training import config, loop, strategy

    # The collective strategy first: it must exist before any other TensorFlow op runs.
    multi_worker = strategy.make_strategy()
    images = smooth_pairs(6, seed=9)
    train_config = config.TrainConfig(
        epochs=1,
        batch_size=2,
        steps_per_epoch=3,
        checkpoint_every=2,
        log_every=1,
        image_every=0,
        progress=False,
    )
    result = loop.train(
        run_dir,
        tiny_model_config(),
        train_config,
        dataset=pair_dataset(images, 2),
        strategy=multi_worker,
    )
    np.savez(out_path, **weights_of(result.model))
    print(json.dumps({"step": result.step, "loss": result.logs["loss"]}))


def main(argv):
    mode = argv[1] if len(argv) > 1 else None
    if mode == "replicas":
        _replicas(argv[2])
    elif mode == "run":
        _deterministic_run(argv[2])
    elif mode == "worker":
        _worker(argv[2], argv[3])
    else:
        raise SystemExit(f"unknown mode {mode!r}; expected replicas, run or worker")


if __name__ == "__main__":
    main(sys.argv)
