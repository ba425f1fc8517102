"""What the configuration dataclasses (model, training, data) share: reading them back from JSON dicts, and
refusing non-finite numbers before anything is built."""

import dataclasses
import math
from typing import Any, Mapping


def check_known_keys(cls, values: Mapping[str, Any]) -> None:
    """Raises ValueError naming the keys of `values` that are not fields of the dataclass `cls`."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(
            f"unknown {cls.__name__} keys {unknown}; expected a subset of {sorted(known)}"
        )


def check_finite_numbers(config) -> None:
    """Raises ValueError naming the first float field of the dataclass `config` that is inf or nan.

    The range checks of the configs compare with `<` and `>`, which nan passes and inf often does (a
    learning rate of inf is > 0); this runs first, so that every config refuses both by name.
    """
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        values = value if isinstance(value, (tuple, list)) else (value,)
        for item in values:
            if isinstance(item, float) and not math.isfinite(item):
                raise ValueError(
                    f"{type(config).__name__}.{field.name} must be a finite number; received {value!r}"
                )
