"""Selection of the `tf.distribute` strategy, and who in a cluster writes the run directory.

Paper section 4.1 trains with `MirroredStrategy` over several GPUs of one machine; that is the
default here, over the given devices or every visible GPU (the CPU when there is none). When
`TF_CONFIG` names a cluster, training grows past one machine with `MultiWorkerMirroredStrategy`:
every worker runs the same program, the chief writes the run directory, the others write their
(required) checkpoint copies to a scratch directory.
"""

import json
import os
from typing import Sequence

import tensorflow as tf


def cluster_spec_from_env():
    """The parsed `TF_CONFIG` (dict) when it names a cluster of more than one task, else None."""
    raw = os.environ.get("TF_CONFIG", "")
    if not raw:
        return None
    try:
        tf_config = json.loads(raw)
    except json.JSONDecodeError as error:
        raise ValueError(f"TF_CONFIG is not valid JSON ({error}); received {raw[:200]!r}") from None
    cluster = tf_config.get("cluster", {})
    if sum(len(tasks) for tasks in cluster.values()) <= 1:
        return None
    return tf_config


def make_strategy(devices: Sequence[str] = ()) -> tf.distribute.Strategy:
    """MultiWorkerMirroredStrategy under a multi-task `TF_CONFIG`, else MirroredStrategy.

    Must be called before any other TensorFlow op runs when `TF_CONFIG` is set (collective ops are
    configured at start-up).

    Args:
      devices: devices for MirroredStrategy (e.g. `("/cpu:0", "/cpu:1")` for logical CPU devices);
        empty = TensorFlow's default (all visible GPUs, or the CPU).

    Returns:
      the strategy.
    """
    if cluster_spec_from_env() is not None:
        if devices:
            raise ValueError(
                f"devices={list(devices)} cannot be combined with TF_CONFIG: MultiWorkerMirroredStrategy uses each "
                "worker's visible devices"
            )
        return tf.distribute.MultiWorkerMirroredStrategy()
    return tf.distribute.MirroredStrategy(devices=list(devices) or None)


def is_chief(strategy: tf.distribute.Strategy) -> bool:
    """True for the task that writes the run directory (the only task outside a cluster)."""
    resolver = getattr(strategy, "cluster_resolver", None)
    if resolver is None or not resolver.cluster_spec().as_dict():
        return True
    task_type, task_id = resolver.task_type, resolver.task_id
    if task_type == "chief":
        return True
    # Without an explicit chief, worker 0 plays its part (the TensorFlow convention).
    return (
        task_type == "worker" and task_id == 0 and "chief" not in resolver.cluster_spec().as_dict()
    )


def task_label(strategy: tf.distribute.Strategy) -> str:
    """`worker_1`-style name of this task, for the scratch directories of non-chief workers."""
    resolver = getattr(strategy, "cluster_resolver", None)
    if resolver is None or resolver.task_type is None:
        return "local"
    return f"{resolver.task_type}_{resolver.task_id}"
