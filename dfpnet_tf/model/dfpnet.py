"""`build_dfpnet`: assembles the encoder and the three heads into one functional DFPNet (paper
section 3.1).

The model is built on `tf.keras.Input(shape=(None, None, 2))`, so the same weights run on 192x608
and on its 90-degree rotation 608x192. It is made of four nested part models, named `encoder`,
`depth_head`, `flow_head` and `pose_head` (the summary counts parameters per part by these names).

Each head can be run alone (paper section 1: tasks chosen "even at runtime"):
`build_dfpnet(config, heads=("depth",))` builds only what depth needs, and
`select_heads(model, heads)` builds a sub-model that reuses the SAME part models (and so the same
weights) as a built model while computing no unused head.
A depth-only model encodes I_t alone; flow and pose encode both frames in one batched pass.

`call_both_orders(model, image_pair)` runs a built model on the pairs and on the same pairs flipped
(the training step's two passes, paper section 3.3.4) with each frame encoded once.
"""

import contextlib

import tensorflow as tf

from dfpnet_tf.model import layers
from dfpnet_tf.model.config import SIZE_MULTIPLE
from dfpnet_tf.model.depth_head import build_depth_head
from dfpnet_tf.model.encoder import build_encoder, encode_frame, encode_frame_pair
from dfpnet_tf.model.flow_head import build_flow_head
from dfpnet_tf.model.pose_head import build_pose_head, is_antisymmetric

HEADS = ("depth", "flow", "pose")
PART_NAMES = {"encoder": "encoder", "depth": "depth_head", "flow": "flow_head", "pose": "pose_head"}


def _check_heads(heads):
    heads = tuple(heads)
    unknown = [h for h in heads if h not in HEADS]
    if not heads or unknown or len(set(heads)) != len(heads):
        raise ValueError(
            f"heads must be a non-empty subset of {HEADS} without repeats; received {heads}"
        )
    # Canonical order, so ("pose", "depth") and ("depth", "pose") build the same graph.
    return tuple(h for h in HEADS if h in heads)


def _assemble(parts, heads, name):
    """Wires the part models into a functional model on `[B, H, W, 2]` for the given heads."""
    image_pair = tf.keras.Input(shape=(None, None, 2), name="image")
    checked = layers.CheckInputSize(SIZE_MULTIPLE, 2, name="check_input_size")(image_pair)
    if "flow" in heads or "pose" in heads:
        pyramid_t, pyramid_t1 = encode_frame_pair(parts["encoder"], checked)
    else:
        pyramid_t, pyramid_t1 = encode_frame(parts["encoder"], checked, 0), None
    outputs = {}
    if "depth" in heads:
        frame_t = layers.SelectFrame(0, name="image_t")(checked)
        outputs.update(parts["depth"]({"image": frame_t, **pyramid_t}))
    if pyramid_t1 is not None:
        pair = {f"t_{k}": v for k, v in pyramid_t.items()}
        pair.update({f"t1_{k}": v for k, v in pyramid_t1.items()})
        for head in ("flow", "pose"):
            if head in heads:
                outputs.update(parts[head](pair))
    return tf.keras.Model(image_pair, outputs, name=name)


@contextlib.contextmanager
def _keras_policy(precision):
    """Layers created inside compute in `precision` (a Keras policy name); the global policy is
    restored."""
    previous = tf.keras.mixed_precision.global_policy()
    tf.keras.mixed_precision.set_global_policy(precision)
    try:
        yield
    finally:
        tf.keras.mixed_precision.set_global_policy(previous)


# Built with AutoGraph off: no layer's `call` has control flow on tensors (the train step, traced with
# autograph=False, calls them unconverted too), and converting each subclassed layer's `call` for the
# functional construction parses and rewrites its source at every start of a tool.
@tf.autograph.experimental.do_not_convert
def build_dfpnet(config, heads=HEADS, name="dfpnet", precision="float32"):
    """Builds DFPNet with fresh weights.

    Args:
      config: `DFPNetConfig`.
      heads: any non-empty subset of ("depth", "flow", "pose").
      name: model name.
      precision: Keras policy of the layers, "float32" or a mixed policy such as "mixed_bfloat16"
        (`TrainConfig.precision`): the variables and every output are float32 either way
        (`layers.FLOAT32` keeps the predictions, warps and cost volumes in float32).

    Returns:
      `tf.keras.Model` from `[B, H, W, 2]` (gray I_t, gray I_t+1; H, W multiples of 32) to a dict
      with the keys of the requested heads (INTERFACES.md): `depth`, `disparity` `[B, H, W, 1]` and
      their `*_level{l}`; `flow` `[B, H, W, 2]`, `occlusion` `[B, H, W, 1]` and their `*_level{l}`;
      `pose` `[B, 6]` and `pose_level{l}`.

    Raises:
      ValueError: for unknown heads; when called, for an input whose H or W is not a multiple of 32.
    """
    heads = _check_heads(heads)
    builders = {"depth": build_depth_head, "flow": build_flow_head, "pose": build_pose_head}
    with _keras_policy(precision):
        parts = {"encoder": build_encoder(config, name=PART_NAMES["encoder"])}
        for head in heads:
            parts[head] = builders[head](config, name=PART_NAMES[head])
        return _assemble(parts, heads, name)


@tf.autograph.experimental.do_not_convert
def select_heads(model, heads, name=None):
    """A sub-model of a built DFPNet with only `heads`, sharing its part models (and weights).

    Args:
      model: a model from `build_dfpnet` that has every head in `heads`.
      heads: non-empty subset of the model's heads.
      name: model name; defaults to `dfpnet_<heads joined by _>`.

    Returns:
      `tf.keras.Model` on `[B, H, W, 2]` whose outputs are those of `heads` only. It contains no
      layer of the other heads, so it computes none of them.
    """
    heads = _check_heads(heads)
    available = {layer.name: layer for layer in model.layers}
    missing = [PART_NAMES[h] for h in ("encoder",) + heads if PART_NAMES[h] not in available]
    if missing:
        raise ValueError(
            f"model {model.name!r} has no part {missing}; it has layers {sorted(available)}"
        )
    parts = {"encoder": available[PART_NAMES["encoder"]]}
    parts.update({h: available[PART_NAMES[h]] for h in heads})
    return _assemble(parts, heads, name or "dfpnet_" + "_".join(heads))


def model_heads(model):
    """The heads present in a built DFPNet, in canonical order."""
    names = {layer.name for layer in model.layers}
    return tuple(h for h in HEADS if PART_NAMES[h] in names)


def call_both_orders(model, image_pair, training=False):
    """The outputs of a built DFPNet on the pairs (I_t, I_t+1) and on the flipped pairs (I_t+1, I_t).

    The same values as `model(concat([image_pair, flipped pairs]))` cut into its two halves, for
    less work. That call encodes every frame twice, once as the first frame of a pair and once as
    the second; here the encoder runs once over the 2B frames, and each order reads the pyramids in
    its own order. With the antisymmetric pose head (`pose_head.is_antisymmetric`) the flipped
    pairs' pose at every level is the negated pose of the pairs, as that head computes it, so its
    decoder runs once per order of the frames instead of twice. The depth and flow heads see the
    same inputs as in the one call. In training mode the encoder's dropout draws one mask per pair,
    which both orders share (the one call draws one per pair and order).

    Args:
      model: a model from `build_dfpnet` or `select_heads`.
      image_pair: `[B, H, W, 2]` (gray I_t, gray I_t+1); H and W multiples of 32.
      training: Keras training flag (dropout).

    Returns:
      (outputs on the pairs, outputs on the flipped pairs): two dicts with the model's output keys
      and leading axis B.
    """
    parts = {layer.name: layer for layer in model.layers}
    heads = model_heads(model)
    checked = parts["check_input_size"](image_pair)
    batch = tf.shape(checked)[0]
    # [I_t of the B pairs; their I_t+1]: the first frames of the pairs, then of the flipped pairs.
    frames = tf.concat([checked[..., 0:1], checked[..., 1:2]], axis=0)
    pyramid = parts[PART_NAMES["encoder"]](frames, training=training)
    # The second frames of the two orders: the same pyramids with their halves swapped.
    swapped = {key: tf.concat([v[batch:], v[:batch]], axis=0) for key, v in pyramid.items()}
    both = {}
    if "depth" in heads:
        both.update(parts[PART_NAMES["depth"]]({"image": frames, **pyramid}, training=training))
    pair = {f"t_{key}": v for key, v in pyramid.items()}
    pair.update({f"t1_{key}": v for key, v in swapped.items()})
    if "flow" in heads:
        both.update(parts[PART_NAMES["flow"]](pair, training=training))
    pose_head = parts[PART_NAMES["pose"]] if "pose" in heads else None
    antisymmetric = pose_head is not None and is_antisymmetric(pose_head)
    if pose_head is not None and not antisymmetric:
        both.update(pose_head(pair, training=training))
    forward = {key: value[:batch] for key, value in both.items()}
    backward = {key: value[batch:] for key, value in both.items()}
    if antisymmetric:
        pose = pose_head({key: value[:batch] for key, value in pair.items()}, training=training)
        forward.update(pose)
        backward.update({key: -value for key, value in pose.items()})
    return forward, backward
