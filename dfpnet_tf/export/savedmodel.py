"""The serving graph of DFPNet and its SavedModel: one signature per task, uint8 RGB frames of any
size.

Signatures (docs/INTERFACES.md "SavedModel"): `serving_default` (every head of the model), `depth`,
`flow` and `pose`. Each takes `image_t`, `image_t1`: uint8 `[B, H, W, 3]` RGB with dynamic B, H, W,
and returns only its task's outputs at the input resolution: `depth` `[B, H, W, 1]`, `flow`
`[B, H, W, 2]` in pixels of the input, `occlusion` `[B, H, W, 1]`, `pose` `[B, 6]` (`T_{t->t+1}`).

Inside the graph: uint8 -> float32 in [0, 1] -> `tf.image.rgb_to_grayscale` -> bilinear resize of
the stacked pair to the NEAREST multiple of 32 (`network_size`) -> the task's sub-model
(`dfpnet_tf.model.select_heads`, which shares the weights and contains no layer of the other heads)
-> bilinear resize of the dense outputs back to H x W, flow rescaled per axis by W / W_net and H /
H_net. Resize rather than pad: the network is trained on whole frames resized to 192x608, so zero
borders would be an input it never saw (and would corrupt the cost volume and the pose's global
pooling near them); with the nearest multiple of 32 the scale changes by at most 16 px per axis, so
no antialiasing is needed and the flow rescaling is exact per axis.

The SavedModel holds the model's variables and the four signature functions only (no Keras
metadata), so it loads with plain `tf.saved_model.load` in a process that never imports this
project.

An export is written into a hidden staging sibling of its directory and moved into place by one
rename (`atomic_directory`), so a reader never sees a half-written export and a failed or killed one
leaves the previous export whole.
"""

import contextlib
import ctypes
import json
import os
import shutil
import uuid

import tensorflow as tf

from dfpnet_tf.model import HEADS, SIZE_MULTIPLE, model_heads, select_heads

# What each head contributes to a signature's outputs (the `*_level{l}` and disparity outputs stay
# inside: they are training signals, not products).
HEAD_OUTPUTS = {"depth": ("depth",), "flow": ("flow", "occlusion"), "pose": ("pose",)}
DEFAULT_SIGNATURE = "serving_default"
SIGNATURES = (DEFAULT_SIGNATURE,) + HEADS
INPUT_NAMES = ("image_t", "image_t1")
# Written beside saved_model.pb: what produced the SavedModel (for people and for dfpnet-infer's
# logs).
METADATA_FILE = "dfpnet_export.json"


def signature_heads(signature, available=HEADS):
    """The heads a signature runs: all available heads for `serving_default`, else the one named.

    Args:
      signature: one of `SIGNATURES`.
      available: heads of the model being exported.

    Returns:
      Tuple of head names in canonical order.

    Raises:
      ValueError: unknown signature, or a task signature whose head the model lacks.
    """
    if signature == DEFAULT_SIGNATURE:
        return tuple(h for h in HEADS if h in available)
    if signature not in HEADS:
        raise ValueError(f"unknown signature {signature!r}; expected one of {SIGNATURES}")
    if signature not in available:
        raise ValueError(
            f"signature {signature!r} needs the {signature} head; the model has only {tuple(available)}"
        )
    return (signature,)


def network_size(height, width, multiple=SIZE_MULTIPLE):
    """The size the network runs at: each side rounded to the nearest multiple of `multiple`
    (>= one).

    Works on Python ints and on int32 tensors alike (round half up, integer arithmetic only).

    Args:
      height, width: input size.
      multiple: the network's size multiple (32).

    Returns:
      (net_height, net_width), same types as the inputs.
    """

    def rounded(size):
        nearest = (size + multiple // 2) // multiple * multiple
        if isinstance(nearest, int):
            return max(multiple, nearest)
        return tf.maximum(nearest, multiple)

    return rounded(height), rounded(width)


def _check_frames(image_t, image_t1):
    """Static checks (what is known at trace time) and a run-time check that the two shapes
    agree."""
    for name, image in zip(INPUT_NAMES, (image_t, image_t1)):
        if image.dtype != tf.uint8:
            raise ValueError(
                f"{name} must be uint8 RGB [B, H, W, 3]; received dtype {image.dtype.name}"
            )
        if image.shape.rank != 4 or image.shape[-1] not in (None, 3):
            raise ValueError(f"{name} must be uint8 RGB [B, H, W, 3]; received shape {image.shape}")
    if image_t.shape.is_fully_defined() and image_t1.shape.is_fully_defined():
        if image_t.shape != image_t1.shape:
            raise ValueError(
                f"image_t and image_t1 must have the same shape; received {image_t.shape} and {image_t1.shape}"
            )
        return []
    # Dynamic sizes: the same check, at run time (tf.errors.InvalidArgumentError with this message).
    return [
        tf.debugging.assert_equal(
            tf.shape(image_t),
            tf.shape(image_t1),
            message="image_t and image_t1 must have the same shape [B, H, W, 3]",
        ),
        tf.debugging.assert_positive(
            tf.shape(image_t)[1:3], message="image_t height and width must be > 0"
        ),
    ]


def _size_of(image):
    """(H, W) as Python ints when static, else int32 scalars."""
    static = image.shape[1:3]
    if static.is_fully_defined():
        return int(static[0]), int(static[1])
    dynamic = tf.shape(image)
    return dynamic[1], dynamic[2]


def _same_size(a, b):
    """True only when both sizes are Python ints and equal (then a resize is skipped at trace
    time)."""
    return all(isinstance(v, int) for v in a + b) and tuple(a) == tuple(b)


def preprocess(image_t, image_t1, multiple=SIZE_MULTIPLE):
    """uint8 RGB frames to the network input.

    Args:
      image_t, image_t1: uint8 `[B, H, W, 3]` RGB.
      multiple: size multiple of the network.

    Returns:
      pair: float32 `[B, H_net, W_net, 2]` (gray I_t, gray I_t+1) in [0, 1], `network_size(H, W)`.
      input_size: (H, W), Python ints when static.
      net_size: (H_net, W_net), Python ints when static.

    Raises:
      ValueError: wrong dtype, rank, channels, or static shapes that differ.
    """
    image_t = tf.convert_to_tensor(image_t)
    image_t1 = tf.convert_to_tensor(image_t1)
    checks = _check_frames(image_t, image_t1)
    with tf.control_dependencies(checks):
        gray = [
            tf.image.rgb_to_grayscale(tf.image.convert_image_dtype(image, tf.float32))
            for image in (image_t, image_t1)
        ]
        pair = tf.concat(gray, axis=-1)
    input_size = _size_of(image_t)
    net_size = network_size(*input_size, multiple=multiple)
    if not _same_size(input_size, net_size):
        pair = tf.image.resize(pair, net_size, method="bilinear")
        if all(isinstance(v, int) for v in net_size):
            pair = tf.ensure_shape(pair, [None, net_size[0], net_size[1], 2])
    return pair, input_size, net_size


def postprocess(outputs, input_size, net_size):
    """Network outputs at `net_size` to the serving outputs at `input_size`.

    Args:
      outputs: dict with any of `depth` `[B, h, w, 1]`, `flow` `[B, h, w, 2]` (pixels of h x w),
        `occlusion` `[B, h, w, 1]`, `pose` `[B, 6]`; (h, w) = `net_size`.
      input_size: (H, W) to return to.
      net_size: (h, w) of the outputs.

    Returns:
      Dict with the same keys: dense maps `[B, H, W, C]`, flow in pixels of H x W, pose unchanged.
    """
    same = _same_size(input_size, net_size)
    result = {}
    for key, value in outputs.items():
        if key == "pose":
            result[key] = tf.identity(value, name=key)
            continue
        if not same:
            value = tf.image.resize(value, input_size, method="bilinear")
        if key == "flow" and not same:
            # A displacement of u pixels at W_net columns is u * W / W_net pixels at W columns.
            scale_x = tf.cast(input_size[1], tf.float32) / tf.cast(net_size[1], tf.float32)
            scale_y = tf.cast(input_size[0], tf.float32) / tf.cast(net_size[0], tf.float32)
            value = value * tf.stack([scale_x, scale_y])
        result[key] = tf.identity(value, name=key)
    return result


class DFPNetServing:
    """The per-signature sub-models of one DFPNet and the serving graph around them.

    All sub-models share the model's layers (`select_heads`), so they share its variables; a task
    signature contains no layer of the heads it does not need.

    Args:
      model: a `tf.keras.Model` from `dfpnet_tf.model.build_dfpnet`.
      multiple: the network's size multiple.
    """

    def __init__(self, model, multiple=SIZE_MULTIPLE):
        self.model = model
        self.multiple = int(multiple)
        self.heads = model_heads(model)
        if not self.heads:
            raise ValueError(
                f"model {model.name!r} has no DFPNet head (expected parts named like build_dfpnet's)"
            )
        self.signatures = (DEFAULT_SIGNATURE,) + self.heads
        self.submodels = {}
        for signature in self.signatures:
            heads = signature_heads(signature, self.heads)
            self.submodels[signature] = model if heads == self.heads else select_heads(model, heads)

    def serve(self, signature, image_t, image_t1):
        """The serving computation of one signature (eager or traced).

        Args:
          signature: one of `self.signatures`.
          image_t, image_t1: uint8 `[B, H, W, 3]` RGB.

        Returns:
          Dict of the signature's outputs at the input resolution (module docstring).
        """
        heads = signature_heads(signature, self.heads)
        pair, input_size, net_size = preprocess(image_t, image_t1, self.multiple)
        outputs = self.submodels[signature](pair, training=False)
        wanted = {key: outputs[key] for head in heads for key in HEAD_OUTPUTS[head]}
        return postprocess(wanted, input_size, net_size)

    def function(self, signature, input_shape=(None, None, None, 3)):
        """A `tf.function` of `serve` for one signature, with a fixed input signature.

        Args:
          signature: one of `self.signatures`.
          input_shape: shape of each uint8 input; dynamic by default (the SavedModel), fixed for
            TFLite.

        Returns:
          `tf.function` taking `image_t`, `image_t1` and returning the output dict.
        """
        specs = [tf.TensorSpec(input_shape, tf.uint8, name=name) for name in INPUT_NAMES]

        def serve(image_t, image_t1):
            return self.serve(signature, image_t, image_t1)

        serve.__name__ = signature
        # No AutoGraph: the only branches are on static shapes, taken at trace time.
        return tf.function(serve, input_signature=specs, autograph=False)

    def module(self):
        """A `tf.Module` holding only the variables: the object the SavedModel's signatures hang on.

        Only the variables are tracked (not the Keras objects), so the SavedModel needs no Keras
        metadata and no project code to load. The signature functions are not attributes:
        `tf.saved_model.save` would then serialise each twice (as a restored function and as a
        signature), doubling the file and the save time for no use.
        """
        module = tf.Module(name="dfpnet_serving")
        module.dfpnet_variables = list(self.model.variables)
        return module

    def concrete_functions(self, input_shape=(None, None, None, 3)):
        """`{signature: ConcreteFunction}` for every signature, traced at `input_shape`."""
        return {s: self.function(s, input_shape).get_concrete_function() for s in self.signatures}


_STAGING = "partial"
_REPLACED = "replaced"
_AT_FDCWD = -100
_RENAME_EXCHANGE = 2  # linux/fs.h


def _sibling(out_dir, kind, pid=None):
    """A hidden directory name beside `out_dir`: `.NAME.KIND-PID-RANDOM`."""
    parent, name = os.path.split(out_dir)
    return os.path.join(
        parent, f".{name}.{kind}-{os.getpid() if pid is None else pid}-{uuid.uuid4().hex[:8]}"
    )


def _remove_abandoned_siblings(out_dir):
    """Deletes the staging and replaced siblings of `out_dir` left by exports whose process is gone
    (kill -9)."""
    parent, name = os.path.split(out_dir)
    for entry in os.listdir(parent):
        for kind in (_STAGING, _REPLACED):
            head = f".{name}.{kind}-"
            if not entry.startswith(head):
                continue
            pid_text = entry[len(head) :].split("-", 1)[0]
            if not pid_text.isdigit() or _process_alive(int(pid_text)):
                continue
            shutil.rmtree(os.path.join(parent, entry), ignore_errors=True)


def _process_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        pass
    return True


def _exchange(a, b):
    """Swaps two directories in one step (Linux renameat2 RENAME_EXCHANGE); False where that is
    unavailable."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError, TypeError):
        return False
    renameat2.argtypes = [
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_uint,
    ]
    renameat2.restype = ctypes.c_int
    return renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0


def _install(staging, out_dir):
    """Puts the complete `staging` directory at `out_dir`, replacing what was there, and removes the
    old one."""
    if not os.path.lexists(out_dir):
        os.rename(staging, out_dir)
        return
    if _exchange(staging, out_dir):
        shutil.rmtree(staging)  # now the previous export
        return
    # Without an atomic swap, `out_dir` is absent between the two renames; the previous export is
    # then whole under the `replaced` name, which the next export removes.
    replaced = _sibling(out_dir, _REPLACED)
    os.rename(out_dir, replaced)
    os.rename(staging, out_dir)
    shutil.rmtree(replaced)


@contextlib.contextmanager
def atomic_directory(out_dir):
    """Yields an empty staging directory beside `out_dir`, which replaces `out_dir` when the block
    succeeds.

    The staging directory is on the same file system (a sibling), so the final move is a rename. On
    an exception it is deleted and `out_dir` is left as it was; after a kill -9 it stays behind
    under a hidden name, and the next export to `out_dir` deletes it.

    Args:
      out_dir: the directory to create or replace.

    Yields:
      The path of the staging directory.

    Raises:
      FileExistsError: `out_dir` exists and is not a directory.
    """
    out_dir = os.path.abspath(out_dir)
    if os.path.lexists(out_dir) and not os.path.isdir(out_dir):
        raise FileExistsError(
            f"--out {out_dir} exists and is not a directory; expected a directory or nothing there"
        )
    os.makedirs(os.path.dirname(out_dir), exist_ok=True)
    _remove_abandoned_siblings(out_dir)
    staging = _sibling(out_dir, _STAGING)
    os.mkdir(staging)
    try:
        yield staging
        _install(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def export_saved_model(model, config, out_dir, multiple=SIZE_MULTIPLE, atomic=True):
    """Writes the SavedModel with the per-task signatures.

    Args:
      model: a `tf.keras.Model` from `build_dfpnet` (any subset of heads; usually all three).
      config: the model's `DFPNetConfig` (recorded in `METADATA_FILE`), or None.
      out_dir: directory to write.
      multiple: the network's size multiple.
      atomic: write through `atomic_directory`, so that `out_dir` (created, or replaced when it
        exists) holds either the previous export or the new one; False writes straight into
        `out_dir` (a caller's own staging directory).

    Returns:
      The `DFPNetServing` that was exported (reusable for TFLite conversion).
    """
    if atomic:
        with atomic_directory(out_dir) as staging:
            return export_saved_model(model, config, staging, multiple, atomic=False)
    serving = DFPNetServing(model, multiple)
    os.makedirs(out_dir, exist_ok=True)
    tf.saved_model.save(serving.module(), out_dir, signatures=serving.concrete_functions())
    heads = {s: signature_heads(s, serving.heads) for s in serving.signatures}
    metadata = {
        "signatures": {s: list(h) for s, h in heads.items()},
        "outputs": {s: [k for head in h for k in HEAD_OUTPUTS[head]] for s, h in heads.items()},
        "inputs": {name: "uint8 [B, H, W, 3] RGB" for name in INPUT_NAMES},
        "size_multiple": serving.multiple,
        "resize": "bilinear to the nearest multiple of size_multiple per side, outputs resized back",
        "model_config": config.to_dict() if config is not None else None,
    }
    with open(os.path.join(out_dir, METADATA_FILE), "w", encoding="utf-8") as f:
        json.dump(metadata, f, indent=2)
    return serving


def load_serving_model(model_dir, required=(DEFAULT_SIGNATURE,)):
    """Loads an exported SavedModel with plain TensorFlow and checks its signatures.

    Args:
      model_dir: directory written by `export_saved_model` (or `dfpnet-export`).
      required: signature names that must be present.

    Returns:
      The loaded object; `loaded.signatures[name](image_t=..., image_t1=...)` runs a signature.

    Raises:
      FileNotFoundError: `model_dir` or its `saved_model.pb` does not exist.
      ValueError: the directory is not a loadable SavedModel, or lacks a required signature.
    """
    if not os.path.isdir(model_dir):
        raise FileNotFoundError(
            f"model directory {model_dir!r} does not exist (expected a SavedModel from dfpnet-export)"
        )
    if not os.path.isfile(os.path.join(model_dir, "saved_model.pb")):
        raise FileNotFoundError(
            f"no saved_model.pb in {model_dir!r} (expected a SavedModel from dfpnet-export); it holds "
            f"{sorted(os.listdir(model_dir))}"
        )
    try:
        loaded = tf.saved_model.load(model_dir)
    except (
        Exception
    ) as error:  # TF raises several types (DecodeError, OpError, ValueError) for a bad file.
        raise ValueError(
            f"{model_dir!r} is not a loadable SavedModel (corrupt or incomplete): {type(error).__name__}: {error}"
        ) from error
    missing = [name for name in required if name not in loaded.signatures]
    if missing:
        raise ValueError(
            f"SavedModel {model_dir!r} lacks signatures {missing}; it has {sorted(loaded.signatures)}"
        )
    return loaded
