"""TFLite models of the DFPNet signatures: conversion at a fixed size, quantisation, and the
agreement check.

One `.tflite` per signature, converted from the same serving graph as the SavedModel
(`savedmodel.DFPNetServing`) but traced at a fixed `[1, 192, 608, 3]` uint8 input
(docs/CONVENTIONS.md, 'Sizes': TFLite wants fixed shapes; 192x608 is a multiple of 32, so the traced
graph has no resize).
Inputs stay uint8 RGB and the grayscale conversion is inside the model, so a TFLite caller feeds
camera frames as they come.

Every op of the graph, including the TF Addons bilinear sampling of the flow head's feature warp (a
`tf.gather` based interpolation), converts to TFLite builtin ops: `SELECT_TF_OPS` (the Flex
delegate) is not needed, so the float32, dynamic-range and int8 models all run on the plain TFLite
runtime.

Quantisation (`quantize`):
- `none`: float32.
- `dynamic`: dynamic-range, weights int8, activations float32 (no calibration data needed).
- `int8`: weights and activations int8 (`TFLITE_BUILTINS_INT8`), calibrated on a representative set
  of synthetic textured frame pairs (`synthetic_frame_pairs`); the uint8 input and float32 outputs
  of the signature are kept, so callers do not change. The converter keeps the ops that have no int8
  kernel in float32 between DEQUANTIZE / QUANTIZE pairs: GroupNormalization's DIV and SQUARE and the
  bilinear sampling's FLOOR and CASTs; every convolution, dense layer, cost-volume product and
  gather is int8.

The int8 abort (issue 8) and its repair (`repair_self_differences`): `sampling.warp_with_flow`
replaces non-finite flow values (`tf.math.is_finite`), and the converter lowers `IsFinite(x)` to
`Equal(Sub(x, x), 0)`. Calibration sees `x - x` in [0, 0] and gives it a scale of about 7.8e-9;
TFLite's int8 SUB kernel needs `2 * max(s_x, s_x) / (2^20 * s_out) < 1`
(`QuantizeMultiplierSmallerThanOneExp` in `sub::Prepare`, a `TFLITE_CHECK` that aborts the process
without a message), so every model whose calibrated flow spans more than about 1 px (s_x > 4.1e-3)
died in the interpreter's first allocate/invoke. Giving `x - x` the scale and zero point of `x`
changes no value (0 is exact at any scale) and makes that multiplier 2^-19.
"""

import os
import signal
import subprocess
import sys
import tempfile

import cv2
import numpy as np
import tensorflow as tf
from tensorflow.lite.tools import flatbuffer_utils

from dfpnet_tf.export.savedmodel import INPUT_NAMES

QUANTIZATIONS = ("none", "dynamic", "int8")
TFLITE_HEIGHT = 192  # docs/CONVENTIONS.md, 'Sizes' / paper section 4.2: the training size.
TFLITE_WIDTH = 608
REPRESENTATIVE_PAIRS = 16

# Agreement of a TFLite model with the SavedModel on the same frames, per quantisation and output:
# (statistic, bound). "max_abs" / "mean_abs" are over all elements; "max_rel" / "mean_rel" divide by
# the SavedModel output's mean absolute value (outputs of very different scales share one bound
# then).
# float32: the two runtimes use different convolution kernels and summation orders, nothing else.
# Quantised bounds are sanity checks that catch a broken conversion, not precision claims.
# int8, measured with benchmarks/bench_quantization.py (its "check" column: mean_rel depth / flow /
# pose and mean_abs occlusion, worst pair; docs/RESULTS.md "Quantisation error"):
#   untrained tiny, 64x128, the 2 synthetic pairs of tests/test_export_tflite.py: 0.063 / 0.55 / 0.25, 0.046;
#   untrained default, same (`--models=tiny,default --frames=synthetic`):       0.044 / 0.25 / 0.069, 0.035;
#   untrained default, 96x320, 11 synthetic-drive test pairs (`--models=default`): 0.046 / 0.27 / 0.097, 0.035;
#   trained tiny (demo_out/run), same pairs (`--models=trained`):                0.048 / 0.34 / 0.55, 0.0042.
# (Untrained: the flow head's initialisation of commit c861218.) The bounds are 4x (depth), 1.4x
# (flow), 1.4x (pose) and 4x (occlusion) the worst of these. Flow is loose because five levels of
# residuals each add their own rounding; pose because the trained pose is near zero (|t| ~ 1e-3),
# which makes its relative error large: a model predicting still smaller motions could fail the pose
# bound.
TOLERANCES = {
    "none": {
        "depth": ("max_rel", 1e-3),
        "flow": ("max_abs", 0.05),
        "occlusion": ("max_abs", 1e-3),
        "pose": ("max_abs", 1e-4),
    },
    "dynamic": {
        "depth": ("mean_rel", 0.1),
        "flow": ("mean_rel", 0.15),
        "occlusion": ("mean_abs", 0.05),
        "pose": ("mean_rel", 0.15),
    },
    "int8": {
        "depth": ("mean_rel", 0.25),
        "flow": ("mean_rel", 0.75),
        "occlusion": ("mean_abs", 0.2),
        "pose": ("mean_rel", 0.75),
    },
}


def _check_quantize(quantize):
    if quantize not in QUANTIZATIONS:
        raise ValueError(f"quantize must be one of {QUANTIZATIONS}; received {quantize!r}")


def synthetic_frame_pairs(count, height=TFLITE_HEIGHT, width=TFLITE_WIDTH, seed=0):
    """Random textured frame pairs with a plausible small motion, for calibration and checks.

    Each first frame is multi-octave smooth colour noise (coarse layouts plus fine texture, the
    spectrum of natural images rather than white noise); the second frame is the first under a
    random small zoom and translation (`cv2.warpAffine`), as a forward-moving camera would see it.

    Args:
      count: number of pairs.
      height, width: frame size.
      seed: numpy seed.

    Returns:
      List of `(image_t, image_t1)`, each uint8 `[1, height, width, 3]` RGB.
    """
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(count):
        frame = np.zeros((height, width, 3), np.float32)
        for octave in range(1, 6):
            cells = 2**octave
            coarse = rng.uniform(-1.0, 1.0, (cells, cells * max(1, width // height), 3)).astype(
                np.float32
            )
            frame += cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC) / octave
        frame = (frame - frame.min()) / max(float(frame.max() - frame.min()), 1e-6)
        image_t = np.clip(frame * 255.0, 0, 255).astype(np.uint8)
        zoom = 1.0 + rng.uniform(0.0, 0.04)
        shift = rng.uniform(-3.0, 3.0, 2)
        centre = ((width - 1) / 2.0, (height - 1) / 2.0)
        affine = cv2.getRotationMatrix2D(centre, 0.0, zoom)
        affine[:, 2] += shift
        image_t1 = cv2.warpAffine(
            image_t, affine, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )
        pairs.append((image_t[None], image_t1[None]))
    return pairs


def convert(
    serving,
    signature,
    height=TFLITE_HEIGHT,
    width=TFLITE_WIDTH,
    quantize="none",
    representative_pairs=None,
):
    """Converts one signature to a TFLite flatbuffer at a fixed input size, batch 1.

    Args:
      serving: `savedmodel.DFPNetServing`.
      signature: one of `serving.signatures`.
      height, width: the fixed input size.
      quantize: one of `QUANTIZATIONS`.
      representative_pairs: `(image_t, image_t1)` uint8 `[1, height, width, 3]` pairs for `int8`;
        defaults to `REPRESENTATIVE_PAIRS` synthetic pairs.

    Returns:
      The `.tflite` model as bytes; its one signature has inputs `image_t`, `image_t1` and the
      SavedModel signature's outputs.
    """
    _check_quantize(quantize)
    if signature not in serving.signatures:
        raise ValueError(f"unknown signature {signature!r}; the model has {serving.signatures}")
    function = serving.function(signature, (1, height, width, 3)).get_concrete_function()
    converter = tf.lite.TFLiteConverter.from_concrete_functions([function], serving.module())
    if quantize != "none":
        converter.optimizations = [tf.lite.Optimize.DEFAULT]
    if quantize == "int8":
        pairs = representative_pairs or synthetic_frame_pairs(
            REPRESENTATIVE_PAIRS, height, width, seed=1
        )
        for image_t, _ in pairs:
            if image_t.shape != (1, height, width, 3):
                raise ValueError(
                    f"representative frames must be uint8 [1, {height}, {width}, 3]; received {image_t.shape}"
                )

        def representative_dataset():
            for image_t, image_t1 in pairs:
                yield {"image_t": image_t, "image_t1": image_t1}

        converter.representative_dataset = representative_dataset
        converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
    flatbuffer = converter.convert()
    if quantize == "int8":
        flatbuffer, _ = repair_self_differences(flatbuffer)
        check_int8_sub_kernels(flatbuffer)
    return flatbuffer


# TFLite's general 8-bit SUB kernel (tensorflow/lite/kernels/sub.cc, PrepareGeneralSubOp) shifts its
# inputs left by 20 bits and needs the output multiplier 2 * max(s1, s2) / (2^20 * s_out) in (0, 1);
# outside it, QuantizeMultiplierSmallerThanOneExp aborts the process. ADD has the same formula but,
# measured on TF 2.15 (an ADD output scale shrunk to 1e-9 by hand), its kernel runs; SUB aborts (gdb
# backtrace: sub::Prepare -> PrepareGeneralSubOp -> QuantizeMultiplierSmallerThanOneExp -> abort).
# TF issue #60815 reports the ADD case on TF 2.12; PR #61698 names SUB as affected too.
_SUB_LEFT_SHIFT = 20
_EIGHT_BIT = (
    flatbuffer_utils.schema_fb.TensorType.INT8,
    flatbuffer_utils.schema_fb.TensorType.UINT8,
)


def _sub_operators(model):
    """`(subgraph, operator)` of every SUB of a flatbuffer object model."""
    for subgraph in model.subgraphs:
        for operator in subgraph.operators:
            if flatbuffer_utils.opcode_to_name(model, operator.opcodeIndex) == "SUB":
                yield subgraph, operator


def _scale(tensor):
    quantization = tensor.quantization
    if quantization is None or quantization.scale is None or len(quantization.scale) != 1:
        return None
    return float(quantization.scale[0])


def repair_self_differences(flatbuffer):
    """Gives every 8-bit `x - x` of a quantised model the scale and zero point of `x` (module
    docstring).

    `x - x` is 0 for every `x`, and 0 is exact under any scale with any zero point in range, so no
    value changes; only the SUB kernel's output multiplier does, from above 1 (abort) to 2^-19.

    Args:
      flatbuffer: `.tflite` model bytes.

    Returns:
      `(flatbuffer, count)`: the repaired model bytes (the input bytes unchanged when `count` is 0)
      and the number of SUBs repaired.
    """
    model = flatbuffer_utils.convert_bytearray_to_object(bytearray(flatbuffer))
    count = 0
    for subgraph, operator in _sub_operators(model):
        if operator.inputs[0] != operator.inputs[1]:
            continue
        source = subgraph.tensors[operator.inputs[0]]
        target = subgraph.tensors[operator.outputs[0]]
        if target.type not in _EIGHT_BIT or _scale(source) is None:
            continue
        target.quantization.scale = list(source.quantization.scale)
        target.quantization.zeroPoint = list(source.quantization.zeroPoint)
        target.quantization.min = source.quantization.min
        target.quantization.max = source.quantization.max
        count += 1
    if not count:
        return flatbuffer, 0
    return bytes(flatbuffer_utils.convert_object_to_bytearray(model)), count


def check_int8_sub_kernels(flatbuffer):
    """Raises, at conversion time, for an 8-bit SUB whose quantisation would abort the TFLite
    interpreter.

    Args:
      flatbuffer: `.tflite` model bytes.

    Raises:
      ValueError: naming every offending SUB's output tensor, its scales and its output multiplier.
    """
    model = flatbuffer_utils.convert_bytearray_to_object(bytearray(flatbuffer))
    bad = []
    for subgraph, operator in _sub_operators(model):
        output = subgraph.tensors[operator.outputs[0]]
        if output.type not in _EIGHT_BIT:
            continue
        scales = [
            _scale(subgraph.tensors[i]) for i in list(operator.inputs) + list(operator.outputs)
        ]
        if any(s is None for s in scales):
            bad.append(f"{output.name.decode()} (no per-tensor scale: {scales})")
            continue
        s1, s2, s_out = scales
        multiplier = (
            2.0 * max(s1, s2) / ((1 << _SUB_LEFT_SHIFT) * s_out) if s_out > 0 else float("inf")
        )
        if not (s1 > 0 and s2 > 0 and 0.0 < multiplier < 1.0):
            bad.append(
                f"{output.name.decode()} (input scales {s1:.3g}, {s2:.3g}, output scale {s_out:.3g}: "
                f"output multiplier {multiplier:.3g})"
            )
    if bad:
        raise ValueError(
            f"{len(bad)} int8 SUB op(s) have a quantisation TFLite's SUB kernel aborts on (it needs "
            f"2 * max(input scales) / (2^{_SUB_LEFT_SHIFT} * output scale) in (0, 1)): "
            + "; ".join(bad)
        )


def tflite_filename(signature, quantize="none"):
    """`<signature>.tflite` for float32, `<signature>.<quantize>.tflite` otherwise."""
    _check_quantize(quantize)
    return f"{signature}.tflite" if quantize == "none" else f"{signature}.{quantize}.tflite"


def export_tflite(
    serving, out_dir, signatures=None, quantize="none", height=TFLITE_HEIGHT, width=TFLITE_WIDTH
):
    """Writes one `.tflite` per signature.

    Args:
      serving: `savedmodel.DFPNetServing`.
      out_dir: directory to write (created).
      signatures: signature names; defaults to all of `serving.signatures`.
      quantize: one of `QUANTIZATIONS`.
      height, width: the fixed input size.

    Returns:
      `{signature: path}`.
    """
    os.makedirs(out_dir, exist_ok=True)
    paths = {}
    pairs = (
        synthetic_frame_pairs(REPRESENTATIVE_PAIRS, height, width, seed=1)
        if quantize == "int8"
        else None
    )
    for signature in signatures or serving.signatures:
        flatbuffer = convert(serving, signature, height, width, quantize, pairs)
        path = os.path.join(out_dir, tflite_filename(signature, quantize))
        with open(path, "wb") as f:
            f.write(flatbuffer)
        paths[signature] = path
    return paths


def load_tflite(path_or_bytes, num_threads=None):
    """A signature runner of a `.tflite` model:
    `runner(image_t=..., image_t1=...) -> {name: array}`.

    Args:
      path_or_bytes: file path or flatbuffer bytes.
      num_threads: interpreter threads (None = TFLite's default).

    Raises:
      FileNotFoundError: a path that does not exist.
    """
    if isinstance(path_or_bytes, (bytes, bytearray)):
        interpreter = tf.lite.Interpreter(
            model_content=bytes(path_or_bytes), num_threads=num_threads
        )
    else:
        if not os.path.isfile(path_or_bytes):
            raise FileNotFoundError(f"no TFLite model at {path_or_bytes!r}")
        interpreter = tf.lite.Interpreter(model_path=path_or_bytes, num_threads=num_threads)
    names = list(interpreter.get_signature_list())
    if len(names) != 1:
        raise ValueError(f"expected one signature in the TFLite model; found {names}")
    return interpreter.get_signature_runner(names[0])


def agreement(reference, candidate):
    """Error statistics of `candidate` outputs against `reference` outputs (same keys, same shapes).

    Args:
      reference, candidate: `{name: array}`.

    Returns:
      `{name: {"max_abs", "mean_abs", "max_rel", "mean_rel", "scale"}}`; relative figures divide by
      `scale` = mean |reference|.
    """
    stats = {}
    for name, ref in reference.items():
        ref = np.asarray(ref, np.float64)
        cand = np.asarray(candidate[name], np.float64)
        if ref.shape != cand.shape:
            raise ValueError(
                f"output {name!r}: shapes differ, reference {ref.shape} vs candidate {cand.shape}"
            )
        diff = np.abs(cand - ref)
        scale = max(float(np.mean(np.abs(ref))), 1e-12)
        stats[name] = {
            "max_abs": float(diff.max()),
            "mean_abs": float(diff.mean()),
            "max_rel": float(diff.max()) / scale,
            "mean_rel": float(diff.mean()) / scale,
            "scale": scale,
        }
    return stats


def check_outputs(references, candidates, quantize="none"):
    """Checks candidate outputs against reference outputs, pair by pair, with
    `TOLERANCES[quantize]`.

    Args:
      references, candidates: lists (one entry per frame pair) of `{name: array}` with the same
        keys.
      quantize: how the candidate was quantised (selects the tolerances).

    Returns:
      `(ok, report)`: `ok` is True when every output is within tolerance; `report` maps output name
      to its statistics plus `"statistic"`, `"bound"`, `"value"`, the worst over the pairs.
    """
    _check_quantize(quantize)
    if len(references) != len(candidates) or not references:
        raise ValueError(
            f"need one candidate per reference (at least one); received {len(references)} "
            f"references and {len(candidates)} candidates"
        )
    report = {}
    for reference, candidate in zip(references, candidates):
        for name, stats in agreement(reference, candidate).items():
            statistic, bound = TOLERANCES[quantize][name]
            worst = report.get(name)
            if worst is None or stats[statistic] > worst["value"]:
                report[name] = {
                    **stats,
                    "statistic": statistic,
                    "bound": bound,
                    "value": stats[statistic],
                }
    ok = all(entry["value"] <= entry["bound"] for entry in report.values())
    return ok, report


def _input_size(tflite_model):
    """(H, W) of a `.tflite`'s `image_t` input (the signature runner allocates nothing before a
    call)."""
    shape = load_tflite(tflite_model).get_input_details()[INPUT_NAMES[0]]["shape"]
    return int(shape[1]), int(shape[2])


def check_against_saved_model(
    saved_model, tflite_model, signature, quantize="none", pairs=None, isolated=False
):
    """Runs a TFLite model and the SavedModel signature on the same frames and checks `TOLERANCES`.

    Args:
      saved_model: object from `tf.saved_model.load` (or `savedmodel.load_serving_model`); or any
        callable `f(image_t=..., image_t1=...) -> {name: tensor}` in its place
        (`saved_model.signatures[signature]` is used when it has `signatures`), for example
        `DFPNetServing.function(signature, shape)`.
      tflite_model: path or bytes of the signature's `.tflite`.
      signature: the SavedModel signature it was converted from.
      quantize: how it was quantised (selects the tolerances).
      pairs: `(image_t, image_t1)` uint8 `[1, H, W, 3]` at the TFLite size; defaults to 2 synthetic
        pairs.
      isolated: run the TFLite model in a child process (`run_in_subprocess`), so that a kernel
        abort raises `RuntimeError` here instead of killing this process.

    Returns:
      `(ok, report)` of `check_outputs`.
    """
    _check_quantize(quantize)
    if pairs is None:
        height, width = _input_size(tflite_model)
        pairs = synthetic_frame_pairs(2, height, width, seed=2)
    reference_fn = (
        saved_model.signatures[signature] if hasattr(saved_model, "signatures") else saved_model
    )
    references = [
        {
            k: v.numpy()
            for k, v in reference_fn(image_t=tf.constant(a), image_t1=tf.constant(b)).items()
        }
        for a, b in pairs
    ]
    if isolated:
        candidates = run_in_subprocess(tflite_model, pairs)
    else:
        runner = load_tflite(tflite_model)
        candidates = [runner(**{INPUT_NAMES[0]: a, INPUT_NAMES[1]: b}) for a, b in pairs]
    return check_outputs(references, candidates, quantize)


def _run_saved_inputs(model_path, inputs_path, outputs_path, num_threads):
    """The child side of `run_in_subprocess`: runs every pair of an `.npz` and saves the outputs."""
    try:
        import resource  # POSIX only

        # An abort is the expected failure here: no core file of a process holding TensorFlow (GBs).
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    except (ImportError, ValueError, OSError):
        pass
    runner = load_tflite(model_path, num_threads)
    with np.load(inputs_path) as inputs:
        frames_t, frames_t1 = inputs[INPUT_NAMES[0]], inputs[INPUT_NAMES[1]]
    results = {}
    for index in range(frames_t.shape[0]):
        outputs = runner(**{INPUT_NAMES[0]: frames_t[index], INPUT_NAMES[1]: frames_t1[index]})
        for name, value in outputs.items():
            results[f"{index}/{name}"] = value
    np.savez(outputs_path, **results)


def _describe_exit(returncode):
    if returncode < 0:
        try:
            return f"signal {signal.Signals(-returncode).name}"
        except ValueError:
            return f"signal {-returncode}"
    return f"exit code {returncode}"


def run_in_subprocess(tflite_model, pairs, num_threads=None, timeout=1200):
    """Runs a TFLite model on frame pairs in a child Python process, so a kernel abort cannot kill
    the caller.

    A TFLite kernel that fails a `TFLITE_CHECK` aborts the whole process (no Python exception); run
    in a child, the abort becomes a `RuntimeError` here that names the signal and the child's last
    stderr lines.

    Args:
      tflite_model: path or bytes of a `.tflite` with inputs `image_t`, `image_t1`.
      pairs: `(image_t, image_t1)` uint8 `[1, H, W, 3]` at the model's input size.
      num_threads: interpreter threads (None = TFLite's default).
      timeout: seconds before the child is killed (`subprocess.TimeoutExpired`).

    Returns:
      One `{output name: array}` per pair, in order.

    Raises:
      RuntimeError: the child died (abort, segfault) or failed.
    """
    if not pairs:
        raise ValueError(
            "run_in_subprocess needs at least one (image_t, image_t1) pair; received none"
        )
    with tempfile.TemporaryDirectory(prefix="dfpnet_tflite_") as tmp:
        if isinstance(tflite_model, (bytes, bytearray)):
            model_path = os.path.join(tmp, "model.tflite")
            with open(model_path, "wb") as f:
                f.write(bytes(tflite_model))
        else:
            if not os.path.isfile(tflite_model):
                raise FileNotFoundError(f"no TFLite model at {tflite_model!r}")
            model_path = tflite_model
        inputs_path = os.path.join(tmp, "inputs.npz")
        outputs_path = os.path.join(tmp, "outputs.npz")
        np.savez(
            inputs_path,
            **{
                INPUT_NAMES[0]: np.stack([p[0] for p in pairs]),
                INPUT_NAMES[1]: np.stack([p[1] for p in pairs]),
            },
        )
        code = (
            "import sys; from dfpnet_tf.export.tflite import _run_saved_inputs; "
            "_run_saved_inputs(sys.argv[1], sys.argv[2], sys.argv[3], "
            "None if sys.argv[4] == 'None' else int(sys.argv[4]))"
        )
        command = [
            sys.executable,
            "-c",
            code,
            model_path,
            inputs_path,
            outputs_path,
            str(num_threads),
        ]
        result = subprocess.run(
            command, capture_output=True, text=True, timeout=timeout, check=False
        )
        if result.returncode != 0 or not os.path.isfile(outputs_path):
            tail = "\n".join(result.stderr.strip().splitlines()[-15:])
            raise RuntimeError(
                f"the TFLite interpreter process running {os.path.basename(model_path)} died with "
                f"{_describe_exit(result.returncode)}; its last stderr lines:\n{tail}"
            )
        with np.load(outputs_path) as saved:
            outputs = [{} for _ in pairs]
            for key in saved.files:
                index, name = key.split("/", 1)
                outputs[int(index)][name] = saved[key]
    return outputs
