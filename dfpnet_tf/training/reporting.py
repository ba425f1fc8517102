"""What a run reports: RUN/metrics.jsonl, TensorBoard scalars and images, the console progress bar.

- `MetricsLog` appends one JSON object per logged step; on resume it drops the records beyond the
  restored step, so that a `kill -9` and resume leave each step logged once (the held-out
  evaluation's `eval_curve.jsonl` goes through it too).
- `TensorBoardLog` writes scalars (each loss term, the health measures, learning rate, lambda_sd,
  gradient norm, steps/s) and images (input, depth, flow colour, occlusion, synthesised views).
- `ProgressBar` draws `step/total [=====>    ] ETA` on one console line, and prints warnings
  above it.
Flow pictures use `dfpnet_tf.visualize.flow_to_color`, the colour wheel of dfpnet-infer's PNGs.
"""

import json
import math
import os
import sys
import time
from typing import Dict, Mapping

import numpy as np
import tensorflow as tf

from dfpnet_tf import visualize

METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"


class MetricsLog:
    """Appends JSON records to `RUN/metrics.jsonl` (or another file of the run directory).

    Args:
      run_dir: the run directory.
      resume_step: the step the run resumes from; records with a larger `step` (written after the
        last checkpoint by a process that was killed) are dropped, records without a `step` kept.
      filename: the file in `run_dir`.
    """

    def __init__(self, run_dir: str, resume_step: int = 0, filename: str = METRICS_FILE):
        self.path = os.path.join(run_dir, filename)
        if os.path.exists(self.path):
            kept = []
            with open(self.path, encoding="utf-8") as f:
                for line in f:
                    try:
                        record = json.loads(line)
                    except json.JSONDecodeError:
                        continue  # a line cut short by a kill
                    if record.get("step", 0) <= resume_step:
                        kept.append(
                            json.dumps(strict_json_record(record), sort_keys=True, allow_nan=False)
                        )
            tmp = self.path + ".tmp"
            with open(tmp, "w", encoding="utf-8") as f:
                f.writelines(line + "\n" for line in kept)
            os.replace(tmp, self.path)

    def write(self, record: Mapping[str, object]):
        """Appends one record (flushed, so that a killed run keeps what it logged).

        The file is strict JSON (`strict_json_record`): a non-finite value is written as null and
        named under `"nonfinite"`, since Python's `NaN` and `Infinity` are rejected by most other
        parsers.
        """
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(strict_json_record(record), sort_keys=True, allow_nan=False) + "\n")


def strict_json_record(record: Mapping[str, object]) -> Dict[str, object]:
    """`record` with each non-finite float value replaced by None, their keys listed under
    `"nonfinite"`.

    Args:
      record: a flat dict of JSON-ready values.

    Returns:
      a new dict; `"nonfinite"` (sorted keys) is present only when a value was replaced.
    """
    out, replaced = {}, []
    for key, value in record.items():
        if isinstance(value, float) and not math.isfinite(value):
            out[key] = None
            replaced.append(key)
        else:
            out[key] = value
    if replaced:
        out["nonfinite"] = sorted(replaced)
    return out


def read_metrics(run_dir: str, filename: str = METRICS_FILE):
    """The records of `RUN/metrics.jsonl` (or of `filename` in the run directory) as a list of
    dicts."""
    with open(os.path.join(run_dir, filename), encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


class TensorBoardLog:
    """Scalar and image summaries under `RUN/tensorboard`.

    Args:
      run_dir: the run directory.
      max_images: images per summary.
    """

    def __init__(self, run_dir: str, max_images: int = 2):
        self._writer = tf.summary.create_file_writer(os.path.join(run_dir, TENSORBOARD_DIR))
        self._max_images = max_images

    def scalars(self, step: int, values: Mapping[str, float]):
        with self._writer.as_default(step=step):
            for key, value in values.items():
                tf.summary.scalar(key, value)

    def images(self, step: int, pictures: Mapping[str, tf.Tensor]):
        """Writes the pictures of `step.make_picture_fn` (flow colour-coded, the rest as they
        are)."""
        with self._writer.as_default(step=step):
            for key, value in pictures.items():
                if key == "flow":
                    # The same colour wheel as dfpnet-infer's pictures (OpenCV, BGR -> RGB).
                    image = (
                        np.stack([visualize.flow_to_color(f)[..., ::-1] for f in value.numpy()])
                        / 255.0
                    )
                else:
                    image = tf.clip_by_value(value, 0.0, 1.0)
                tf.summary.image(f"images/{key}", image, max_outputs=self._max_images)

    def flush(self):
        self._writer.flush()


def format_values(values: Mapping[str, float]) -> str:
    """`name value` pairs joined by spaces, 4 significant digits: `loss 0.1234 |t| 0.00213`."""
    return " ".join(f"{k} {v:.4g}" for k, v in values.items())


def _duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    hours, rest = divmod(seconds, 3600)
    minutes, seconds = divmod(rest, 60)
    return f"{hours:d}:{minutes:02d}:{seconds:02d}" if hours else f"{minutes:d}:{seconds:02d}"


class ProgressBar:
    """One console line: `step 120/500 [=====>      ] 24% 1.9 step/s ETA 3:20 loss 0.1234`.

    Args:
      total: step the run ends at.
      start: step the run (re)starts from; the rate and ETA count only the steps of this process.
      stream: where to draw (stderr).
      width: characters of the bar.
    """

    def __init__(self, total: int, start: int = 0, stream=None, width: int = 30):
        self._total = max(total, 1)
        self._start = start
        self._stream = stream or sys.stderr
        self._width = width
        self._t0 = time.monotonic()
        self._drawn = 0

    def line(self, step: int, values: Dict[str, float]) -> str:
        done = min(step / self._total, 1.0)
        filled = int(self._width * done)
        bar = (
            "=" * filled + (">" if filled < self._width else "") + " " * (self._width - filled - 1)
        )
        elapsed = time.monotonic() - self._t0
        rate = (step - self._start) / elapsed if elapsed > 0 and step > self._start else 0.0
        eta = (self._total - step) / rate if rate > 0 else float("nan")
        eta_text = _duration(eta) if math.isfinite(eta) else "?"
        extras = format_values(values)
        return f"step {step}/{self._total} [{bar[: self._width]}] {100 * done:3.0f}% {rate:.2f} step/s ETA {eta_text} {extras}"

    def update(self, step: int, values: Dict[str, float]):
        line = self.line(step, values)
        self._drawn = len(line)
        self._stream.write("\r" + line)
        self._stream.flush()

    def message(self, text: str):
        """Prints `text` on a line of its own over the bar; the next `update` draws the bar below
        it."""
        # Padded to the bar's length, which a plain carriage return would leave showing behind a
        # short text.
        self._stream.write("\r" + text.ljust(self._drawn) + "\n")
        self._stream.flush()

    def close(self):
        self._stream.write("\n")
        self._stream.flush()
