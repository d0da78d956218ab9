"""Frozen-dataclass configs to JSON-able dicts and back.

Run folders (``run.json``) and policy files record the configuration they were made with as
plain JSON; :func:`config_from_dict` rebuilds the typed config from it, so a file loads with no
flags. Tuples become lists in JSON and tuples again here (the configs hold tuples, never lists).
"""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any, Type, TypeVar

T = TypeVar("T")


def config_to_dict(cfg: Any) -> Any:
    """A frozen dataclass (nested) as a JSON-able dict; tuples as lists."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: config_to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (tuple, list)):
        return [config_to_dict(x) for x in cfg]
    return cfg


def _as_tuple(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_as_tuple(x) for x in value)
    return value


def _tuple_item_class(hint: Any) -> Any:
    """X for a ``Tuple[X, ...]`` hint whose X is a dataclass, else None."""
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if args and dataclasses.is_dataclass(args[0]):
            return args[0]
    return None


def config_from_dict(cls: Type[T], data: dict, where: str = "") -> T:
    """``cls`` (a frozen dataclass) rebuilt from :func:`config_to_dict`'s output.

    Fields missing from ``data`` (a file written before a field existed) take the field's
    ``metadata["absent"]`` where it has one (the value that reproduces the behaviour from before
    the field, e.g. a randomization item that did not exist: off), else the class default; a key
    that ``cls`` does not have is a ValueError naming it (a file from another version).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{where or cls.__name__}: expected a dict of settings, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where or cls.__name__}: unknown setting(s) {unknown} for {cls.__name__}")
    kwargs = {}
    for name, value in data.items():
        hint = hints.get(name)
        default = fields[name].default
        sub = type(default) if dataclasses.is_dataclass(default) else (hint if dataclasses.is_dataclass(hint) else None)
        path = f"{where}.{name}" if where else name
        item = _tuple_item_class(hint)
        if sub is not None:
            kwargs[name] = config_from_dict(sub, value, path)
        elif item is not None and isinstance(value, list):
            kwargs[name] = tuple(config_from_dict(item, x, f"{path}[{i}]") for i, x in enumerate(value))
        else:
            kwargs[name] = _as_tuple(value)
    for name, f in fields.items():
        if name not in data and "absent" in f.metadata:
            kwargs[name] = f.metadata["absent"]
    return cls(**kwargs)


def dumps(obj: Any) -> str:
    """JSON text of configs / dicts holding configs (sorted keys, so equal settings give equal text)."""
    return json.dumps(
        config_to_dict(obj) if dataclasses.is_dataclass(obj) else obj, sort_keys=True, default=config_to_dict
    )
