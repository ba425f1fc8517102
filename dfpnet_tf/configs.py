"""What the configuration dataclasses (model, training, data) share: reading them back from JSON
dicts, and refusing non-finite numbers before anything is built."""

import dataclasses
import math
from typing import Any, ClassVar, Dict, Mapping


def check_known_keys(cls, values: Mapping[str, Any]) -> None:
    """Raises ValueError naming the keys of `values` that are not fields of the dataclass `cls`."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(
            f"unknown {cls.__name__} keys {unknown}; expected a subset of {sorted(known)}"
        )


class JsonConfig:
    """`to_dict` / `from_dict` of the configuration dataclasses, which the run directory's
    config.json holds.

    `to_dict` gives a JSON-ready dict: tuples become lists and nested configs nested dicts.
    `from_dict` inverts it and refuses unknown keys by name (`check_known_keys`), nested configs
    included; a subclass names its nested config fields and their classes in `NESTED`.
    """

    NESTED: ClassVar[Mapping[str, type]] = {}

    def to_dict(self) -> Dict[str, Any]:
        """JSON-ready dict of every field."""
        return _jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]):
        """Inverse of `to_dict`; unknown keys raise a `ValueError` naming them."""
        check_known_keys(cls, values)
        values = dict(values)
        for name, nested in cls.NESTED.items():
            if name in values:
                values[name] = nested.from_dict(values[name])
        return cls(**values)


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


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
