"""Settings from plain mappings (a YAML or JSON file, ``wp-eval --config``) into the nested
dataclass configs of the pipeline, with errors that name the offending key."""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping

from ..errors import InputError

__all__ = ["config_from_mapping"]


def config_from_mapping(cls, data, where: str = "config"):
    """An instance of dataclass ``cls`` from ``data``: None (defaults), an instance of
    ``cls`` (returned as is) or a mapping of field names to values, nested mappings for
    nested dataclass fields (lists become tuples where the field is a tuple).

    Raises:
        InputError: an unknown key (named, with the valid ones), or a mapping where
            ``data`` should be one.
    """
    if data is None:
        return cls()
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise InputError(f"{where} must be a mapping of {cls.__name__} settings, got "
                         f"{type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise InputError(f"{where}: unknown setting(s) {', '.join(map(str, unknown))}; "
                         f"{cls.__name__} has {', '.join(fields)}")
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in data.items():
        kind = hints[name]
        # A dataclass field, or an optional one (``X | None``) given a mapping.
        nested = [k for k in (kind, *typing.get_args(kind)) if dataclasses.is_dataclass(k)]
        if nested and isinstance(value, Mapping):
            value = config_from_mapping(nested[0], value, f"{where}.{name}")
        elif typing.get_origin(kind) is tuple and isinstance(value, list):
            value = tuple(value)
        values[name] = value
    return cls(**values)
