"""What the configuration dataclasses (model, training, data) share: reading them back from JSON dicts."""
import dataclasses
from typing import Any, Mapping


def check_known_keys(cls, values: Mapping[str, Any]) -> None:
    """Raises ValueError naming the keys of `values` that are not fields of the dataclass `cls`."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {unknown}; expected a subset of {sorted(known)}")
