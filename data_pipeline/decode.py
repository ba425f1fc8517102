"""tf.data-side decoders: images and ground truth from file paths, in core TF ops only.

These run inside `Dataset.map` with `num_parallel_calls=AUTOTUNE`, so they avoid `tf.numpy_function`
(which holds the GIL and serialises the pipeline). The encodings match `dfpnet_tf.formats`, which
the tests use as the independent oracle.

`file_error` and `pair_errors` are the eager counterparts that say why a file or a pair fails to
decode: the pipeline calls them on a sample before training and on every pair that fails while
training.
"""

import re
from typing import List, Tuple

import tensorflow as tf

from data_pipeline import records

_KITTI_FLOW_OFFSET = 2.0**15
_KITTI_FLOW_SCALE = 64.0
_KITTI_DEPTH_SCALE = 256.0
_FLO_HEADER_FLOATS = 3  # float32 magic, int32 width, int32 height


def read_rgb(path: tf.Tensor) -> tf.Tensor:
    """Decodes a PNG to RGB.

    Args:
      path: scalar string tensor.

    Returns:
      [H, W, 3] uint8.
    """
    return tf.io.decode_png(tf.io.read_file(path), channels=3, dtype=tf.uint8)


def _optional(path, hw, channels, decode_fn):
    """`decode_fn(path)` when `path` is non-empty, else zeros [H, W, channels] (0 = no ground
    truth)."""
    return tf.cond(
        tf.equal(path, ""),
        lambda: tf.zeros(tf.concat([hw, [channels]], 0), tf.float32),
        lambda: tf.ensure_shape(decode_fn(path), [None, None, channels]),
    )


def read_depth(path: tf.Tensor, scale: tf.Tensor, hw: tf.Tensor, encoding: str) -> tf.Tensor:
    """Decodes ground-truth depth of frame t.

    Args:
      path: scalar string; "" gives an all-invalid map.
      scale: Cityscapes `baseline * fx` (unused for KITTI PNGs).
      hw: [2] int32 image size, used for the all-invalid map.
      encoding: `records.DEPTH_KITTI_PNG` or `records.DEPTH_CITYSCAPES_DISPARITY`.

    Returns:
      [H, W, 1] float32 metres, 0 = invalid.
    """

    def kitti(p):
        raw = tf.io.decode_png(tf.io.read_file(p), channels=1, dtype=tf.uint16)
        return tf.cast(raw, tf.float32) / _KITTI_DEPTH_SCALE

    def cityscapes(p):
        raw = tf.cast(tf.io.decode_png(tf.io.read_file(p), channels=1, dtype=tf.uint16), tf.float32)
        disparity = (raw - 1.0) / 256.0
        # p = 0 marks no measurement and p = 1 a zero disparity (infinitely far): both invalid.
        return tf.where(disparity > 0.0, scale / tf.maximum(disparity, 1e-6), 0.0)

    decoders = {records.DEPTH_KITTI_PNG: kitti, records.DEPTH_CITYSCAPES_DISPARITY: cityscapes}
    if encoding not in decoders:
        raise ValueError(f"depth encoding {encoding!r}: expected one of {sorted(decoders)}")
    return _optional(path, hw, 1, decoders[encoding])


def read_flow(path: tf.Tensor, invalid_path: tf.Tensor, hw: tf.Tensor, encoding: str):
    """Decodes ground-truth forward flow t -> t+1 and its validity.

    Args:
      path: scalar string; "" gives zero flow, all invalid.
      invalid_path: scalar string, a Sintel invalid mask (non-zero = invalid); "" = every pixel
        valid.
      hw: [2] int32 image size.
      encoding: `records.FLOW_KITTI_PNG` or `records.FLOW_FLO`.

    Returns:
      (flow [H, W, 2] float32 (u, v) pixels, valid [H, W, 1] float32 in {0, 1}).
    """
    if encoding == records.FLOW_KITTI_PNG:

        def decode(p):
            # TF decodes in file order R, G, B (unlike OpenCV's BGR): R = u, G = v, B = valid.
            raw = tf.cast(
                tf.io.decode_png(tf.io.read_file(p), channels=3, dtype=tf.uint16), tf.float32
            )
            valid = tf.cast(raw[..., 2:3] > 0, tf.float32)
            return tf.concat(
                [(raw[..., :2] - _KITTI_FLOW_OFFSET) / _KITTI_FLOW_SCALE * valid, valid], -1
            )
    elif encoding == records.FLOW_FLO:

        def decode(p):
            values = tf.io.decode_raw(tf.io.read_file(p), tf.float32, little_endian=True)
            flow = tf.reshape(values[_FLO_HEADER_FLOATS:], tf.concat([hw, [2]], 0))

            def mask(q):
                return tf.cast(tf.io.decode_png(tf.io.read_file(q), channels=1) == 0, tf.float32)

            valid = tf.cond(
                tf.equal(invalid_path, ""),
                lambda: tf.ones(tf.concat([hw, [1]], 0)),
                lambda: mask(invalid_path),
            )
            return tf.concat([flow, valid], -1)
    else:
        raise ValueError(
            f"flow encoding {encoding!r}: expected {records.FLOW_KITTI_PNG!r} or {records.FLOW_FLO!r}"
        )
    packed = _optional(path, hw, 3, decode)
    return packed[..., :2], packed[..., 2:]


# An eager op error reads "{{function_node __wrapped__DecodePng_...}} Invalid PNG data
# [Op:DecodePng]"; the reason is the middle.
_OP_ERROR_NOISE = re.compile(r"\{\{function_node [^}]*\}\}|\[Op:[^\]]*\]( name: \S*)?")


def error_text(error: Exception) -> str:
    """The one-line gist of an exception: TF's node names and op tags stripped, the first line
    kept."""
    text = error.message if isinstance(error, tf.errors.OpError) else str(error)
    lines = _OP_ERROR_NOISE.sub("", text).strip().splitlines()
    return lines[0].strip() if lines else type(error).__name__


def file_error(path: str, image_hw: Tuple[int, int]) -> str:
    """Why the pipeline cannot decode one file, or "" when it can.

    Args:
      path: a PNG (image or ground truth) or a Sintel .flo file.
      image_hw: the size of the pair's frames, which a .flo file must match.

    Returns:
      "" for a sound file, else the reason, e.g. "cannot decode (Invalid PNG. Failed to initialize
      decoder.)".
    """
    if path.endswith(".flo"):
        return records.check_flo(path, image_hw)
    try:
        tf.io.decode_png(tf.io.read_file(path))
    except tf.errors.OpError as error:
        return f"cannot decode ({error_text(error)})"
    return ""


def pair_errors(record: records.PairRecord) -> List[Tuple[str, str]]:
    """Why a pair failed to load: [(path, reason)] for each of its files that fails, at least one
    entry.

    A pair fails without any file failing on its own when a frame was replaced by one of another
    size after the scan; the entry then names the frame and both sizes.
    """
    paths = record.files()
    errors = []
    for path in paths:
        reason = file_error(path, record.image_hw)
        if reason:
            errors.append((path, reason))
    if errors:
        return errors
    for path in paths:
        if path.endswith(".png"):
            height, width = (int(v) for v in tf.shape(tf.io.decode_png(tf.io.read_file(path)))[:2])
            if (height, width) != tuple(record.image_hw):
                return [
                    (
                        path,
                        f"is {height}x{width} now, the scan found {record.image_hw[0]}x{record.image_hw[1]} "
                        "(the file changed on disk since the scan)",
                    )
                ]
    return [
        (record.image_t, "the pair failed to load although each of its files decodes on its own")
    ]
