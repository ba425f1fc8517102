"""Trainable parameters per part and FLOPs of one forward pass of DFPNet (what `dfpnet-summary`
prints).

FLOPs are counted analytically from the TensorFlow graph of one inference pass traced at a fixed
input size, op by op (the same rules as TF's profiler, without `tf.compat.v1`):

- `Conv2D`: 2 * (output elements) * kh * kw * C_in (a multiply and an add per weight tap);
- `MatMul` / `BatchMatMulV2`: 2 * M * K * N;
- elementwise arithmetic (`Mul`, `AddV2`, `Sub`, `RealDiv`, `Sigmoid`, `LeakyRelu`, `Rsqrt`, ...):
  1 per output element;
- reductions (`Mean`, `Sum`, `Max`, ...): 1 per input element;
- `ResizeBilinear`: 7 per output element (4 multiplies and 3 adds);
- TF Addons' `dense_image_warp` (a function call, its inner shapes not static): 9 per output value
  (three lerps) + 30 per pixel (sampling coordinates).

The cost volumes are counted in their plain-TF form (the XLA form computes the same values). So the
cost volumes (81 shifted products and channel means per level), the warps, GroupNormalization's
moments and the activations are all included; data movement (`Pad`, `StridedSlice`, `ConcatV2`,
`GatherV2`, ...) counts 0. `summarize` reports the split by op kind.
"""

import collections

import numpy as np
import tensorflow as tf

from dfpnet_tf.model import layers
from dfpnet_tf.model.dfpnet import PART_NAMES, build_dfpnet

_ELEMENTWISE = frozenset(
    """Add AddV2 Sub Mul RealDiv Div DivNoNan Maximum Minimum Neg Square SquaredDifference Sqrt Rsqrt
    Reciprocal Exp Log Sigmoid Tanh Relu LeakyRelu BiasAdd Floor FloorMod Abs Pow Cast Select SelectV2
    Greater GreaterEqual Less LessEqual Equal LogicalAnd ClipByValue""".split()
)
_REDUCTIONS = frozenset("Mean Sum Max Min Prod".split())
_RESIZE_FLOPS_PER_OUTPUT = 7
_CALLS = frozenset(("PartitionedCall", "StatefulPartitionedCall"))
_WARP_FLOPS_PER_VALUE = 9
_WARP_FLOPS_PER_PIXEL = 30


def count_params(model):
    """Trainable parameters of a built DFPNet, by part and in total.

    Args:
      model: a model from `build_dfpnet`.

    Returns:
      (total, {part name: count}) where the parts are the nested models `encoder`, `depth_head`,
      `flow_head`, `pose_head` present in the model, plus `other` for any weight outside them (0 for
      DFPNet; reported so the parts always add up to the total).
    """
    by_part = {}
    counted = 0
    for layer in model.layers:
        if layer.name in PART_NAMES.values():
            by_part[layer.name] = int(sum(np.prod(w.shape) for w in layer.trainable_weights))
            counted += by_part[layer.name]
    total = int(sum(np.prod(w.shape) for w in model.trainable_weights))
    by_part["other"] = total - counted
    return total, by_part


def _elements(shape):
    if not shape.is_fully_defined():
        raise ValueError(
            f"cannot count FLOPs of a tensor of unknown shape {shape}; trace at a fixed size"
        )
    return int(np.prod(shape.as_list(), dtype=np.int64))


def _op_flops(op):
    """(kind, FLOPs) of one graph op, kind None for ops that count 0."""
    kind = op.type
    if kind == "Conv2D":
        kh, kw, cin, _ = op.inputs[1].shape.as_list()
        return "conv", 2 * _elements(op.outputs[0].shape) * kh * kw * cin
    if kind in ("MatMul", "BatchMatMulV2"):
        a = op.inputs[0].shape.as_list()
        transpose_a = op.get_attr("transpose_a") if kind == "MatMul" else op.get_attr("adj_x")
        k = a[-2] if transpose_a else a[-1]
        return "matmul", 2 * _elements(op.outputs[0].shape) * k
    if kind in _ELEMENTWISE:
        return "elementwise", _elements(op.outputs[0].shape)
    if kind in _REDUCTIONS:
        return "reduction", _elements(op.inputs[0].shape)
    if kind == "ResizeBilinear":
        return "resize", _RESIZE_FLOPS_PER_OUTPUT * _elements(op.outputs[0].shape)
    return None, 0


def _call_flops(op):
    """(kind, FLOPs) of a function-call op, from the shapes at the call (the called graph's are not
    static).

    Only TF Addons' `dense_image_warp` (a `tf.function`) is expected: per output value three lerps
    (3 subtractions, 3 multiplies, 3 additions), plus `_WARP_FLOPS_PER_PIXEL` for the sampling
    coordinates (offsets, floors, clamps, the four linear indices). Any other call raises, so
    nothing goes uncounted.
    """
    function_name = op.get_attr("f").name
    if "dense_image_warp" not in function_name:
        raise ValueError(f"no FLOP rule for the function {function_name!r} called by {op.name}")
    image, flow = op.inputs[0], op.inputs[1]
    pixels = _elements(flow.shape) // 2
    return "warp", pixels * (_WARP_FLOPS_PER_VALUE * image.shape[-1] + _WARP_FLOPS_PER_PIXEL)


def _part_of(op_name, model_name):
    """The DFPNet part an op belongs to, from its name scope `<model>/<part>/...`."""
    scopes = op_name.split("/")
    if len(scopes) > 1 and scopes[0] == model_name and scopes[1] in PART_NAMES.values():
        return scopes[1]
    return "other"


def count_flops(model, height, width, batch=1):
    """FLOPs of one inference forward pass at a fixed size (rules in the module docstring).

    Args:
      model: a model from `build_dfpnet`.
      height: input height (a multiple of 32).
      width: input width (a multiple of 32).
      batch: batch size.

    Returns:
      dict with `total` (int), `by_part` ({part: int}, the parts present plus `other` for ops
      outside them, such as the input check) and `by_kind` ({conv, matmul, elementwise, reduction,
      resize,
      warp: int}, the kinds present).
    """

    @tf.function(autograph=False)
    def forward(x):
        return model(x, training=False)

    # The XLA-compiled cost volume is a function call whose graph was traced with unknown sizes when
    # the model was built; the plain ops compute the same values and show their shapes.
    with layers.plain_cost_volumes(model):
        graph = forward.get_concrete_function(
            tf.TensorSpec([batch, height, width, 2], tf.float32)
        ).graph
    present = {layer.name for layer in model.layers}
    by_part = collections.Counter({name: 0 for name in PART_NAMES.values() if name in present})
    by_part["other"] = 0
    by_kind = collections.Counter()
    for op in graph.get_operations():
        part = _part_of(op.name, model.name)
        kind, flops = _call_flops(op) if op.type in _CALLS else _op_flops(op)
        if kind is None:
            continue
        by_kind[kind] += flops
        by_part[part] += flops
    return {"total": int(sum(by_kind.values())), "by_part": dict(by_part), "by_kind": dict(by_kind)}


def summarize(config, height, width, batch=1):
    """Parameter and FLOP summary of a full DFPNet built from `config`.

    Returns:
      dict with `total_params`, `params_by_part`, `flops`, `flops_by_part`, `flops_by_kind`,
      `input_shape`.
    """
    model = build_dfpnet(config)
    total, by_part = count_params(model)
    flops = count_flops(model, height, width, batch)
    return {
        "input_shape": [batch, height, width, 2],
        "total_params": total,
        "params_by_part": by_part,
        "flops": flops["total"],
        "flops_by_part": flops["by_part"],
        "flops_by_kind": flops["by_kind"],
    }
