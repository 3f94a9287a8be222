"""Typed dataclass configs <-> plain dicts / YAML, with dotted ``key=value`` overrides.

Every component has one dataclass config; a config file is the YAML of those dataclasses
(nested dataclasses are nested mappings). Loading checks every key and every value against
the dataclass type hints, so a typo or a wrong type is a one-line
:class:`odinseg.errors.InputError` naming the dotted key, never a silently ignored setting.

Supported field types: ``bool``, ``int``, ``float`` (ints accepted; so are strings such as
``1e-4``, which YAML 1.1 reads as text), ``str``, ``Literal[...]``, ``X | None``,
``tuple[X, ...]``, ``tuple[X, Y]``, ``list[X]``, ``dict[str, X]``, nested dataclasses and
``Any``.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from odinseg.errors import InputError

T = TypeVar("T")


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    """Resolved type hints of a dataclass's init fields (string annotations evaluated)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def _is_dataclass_type(hint: Any) -> bool:
    return isinstance(hint, type) and dataclasses.is_dataclass(hint)


def _type_name(hint: Any) -> str:
    if hint is type(None):
        return "null"
    if isinstance(hint, type):
        return "mapping" if dataclasses.is_dataclass(hint) else hint.__name__
    return str(hint).replace("typing.", "")


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def config_to_dict(config: Any) -> Any:
    """A dataclass (or nested values) as plain dicts/lists/scalars, ready for YAML or JSON."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return {f.name: config_to_dict(getattr(config, f.name))
                for f in dataclasses.fields(config) if f.init}
    if isinstance(config, Mapping):
        return {str(k): config_to_dict(v) for k, v in config.items()}
    if isinstance(config, (list, tuple)):
        return [config_to_dict(v) for v in config]
    if isinstance(config, Path):
        return str(config)
    return config


def _wrong(key: str, hint: Any, value: Any) -> InputError:
    return InputError(f"config key '{key}': expected {_type_name(hint)}, got {_describe(value)}")


def _convert(value: Any, hint: Any, key: str, base: Any = None) -> Any:
    """``value`` checked/converted to ``hint``; ``base`` is the current value (partial mappings)."""
    if hint is Any:
        return value
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        if value is None:
            if type(None) in args:
                return None
            raise _wrong(key, hint, value)
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return _convert(value, option, key, base)
            except InputError as error:
                errors.append(error)
        if len(options) == 1:
            raise errors[0]
        raise _wrong(key, hint, value)
    if origin is typing.Literal:
        if value in args and not (isinstance(value, bool) and not any(isinstance(a, bool) for a in args)):
            return value
        raise InputError(f"config key '{key}': expected one of {list(args)}, got {_describe(value)}")
    if _is_dataclass_type(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, Mapping):
            raise _wrong(key, hint, value)
        return config_from_dict(hint, value, base=base if isinstance(base, hint) else None, prefix=key)
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise _wrong(key, hint, value)
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _wrong(key, hint, value)
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise _wrong(key, hint, value)
    if hint is str:
        if isinstance(value, str):
            return value
        raise _wrong(key, hint, value)
    if hint is Path:
        if isinstance(value, (str, Path)):
            return Path(value)
        raise _wrong(key, hint, value)
    if origin in (tuple, list):
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
            raise _wrong(key, hint, value)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise InputError(f"config key '{key}': expected {len(args)} values, got {len(value)}")
            items = [_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            item_hint = args[0] if args else Any
            items = [_convert(v, item_hint, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise _wrong(key, hint, value)
        key_hint, value_hint = args if args else (Any, Any)
        return {_convert(k, key_hint, f"{key}.<key>"): _convert(v, value_hint, f"{key}.{k}")
                for k, v in value.items()}
    if isinstance(hint, type) and isinstance(value, hint):
        return value
    raise _wrong(key, hint, value)


def config_from_dict(cls: type[T], data: Mapping[str, Any], *, base: T | None = None,
                     prefix: str = "") -> T:
    """Build dataclass ``cls`` from ``data``, checking every key and type.

    Keys missing from ``data`` take their value from ``base`` when given (so a partial mapping
    updates an existing config, e.g. a preset), else the dataclass default.
    """
    if not _is_dataclass_type(cls):
        raise TypeError(f"config_from_dict: {cls!r} is not a dataclass type")
    if not isinstance(data, Mapping):
        where = f"config key '{prefix}'" if prefix else "config"
        raise InputError(f"{where}: expected a mapping, got {_describe(data)}")
    types_ = _field_types(cls)
    dotted = f"{prefix}." if prefix else ""
    for name in data:
        if name not in types_:
            valid = ", ".join(types_)
            raise InputError(f"unknown config key '{dotted}{name}' (valid keys: {valid})")
    values = {}
    for name, hint in types_.items():
        current = getattr(base, name) if base is not None else None
        if name in data:
            values[name] = _convert(data[name], hint, f"{dotted}{name}", current)
        elif base is not None:
            values[name] = current
    try:
        return cls(**values)
    except TypeError as error:  # a required field without a value
        raise InputError(f"config{' ' + repr(prefix) if prefix else ''}: {error}") from None


def _parse_override(text: str) -> tuple[list[str], Any]:
    import yaml

    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise InputError(f"override {text!r}: expected key=value (e.g. optim.lr=1e-4)")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    parts = key.split(".")
    if any(not p for p in parts):
        raise InputError(f"override {text!r}: malformed key {key!r}")
    return parts, value


def apply_overrides(config: T, overrides: Sequence[str]) -> T:
    """``config`` with dotted ``key=value`` overrides applied (values parsed as YAML scalars/lists).

    ``apply_overrides(cfg, ["model.decoder.layers=6", "optim.lr=1e-4"])``; every key and value
    is checked against the dataclass types (unknown key / wrong type -> InputError).
    """
    if not overrides:
        return config
    data = config_to_dict(config)
    for text in overrides:
        parts, value = _parse_override(text)
        node: Any = data
        hint: Any = type(config)
        for depth, part in enumerate(parts):
            dotted = ".".join(parts[: depth + 1])
            if _is_dataclass_type(hint):
                types_ = _field_types(hint)
                if part not in types_:
                    valid = ", ".join(types_)
                    raise InputError(f"unknown config key '{dotted}' (valid keys: {valid})")
                hint = types_[part]
                options = [a for a in typing.get_args(hint) if a is not type(None)]
                if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(options) == 1:
                    hint = options[0]
            elif typing.get_origin(hint) is dict:
                hint = typing.get_args(hint)[1] if typing.get_args(hint) else Any
            elif hint is Any and isinstance(node, dict):
                pass  # free-form mapping (checked later by whoever reads it)
            else:
                raise InputError(f"config key '{'.'.join(parts[:depth])}' has no sub-key '{part}'")
            if depth == len(parts) - 1:
                node[part] = value
            else:
                if node.get(part) is None:
                    node[part] = config_to_dict(hint()) if _is_dataclass_type(hint) else {}
                node = node[part]
                if not isinstance(node, dict):
                    raise InputError(f"config key '{dotted}' has no sub-key '{parts[depth + 1]}'")
    return config_from_dict(type(config), data)


def load_config(path: str | Path, cls: type[T], *, base: T | None = None) -> T:
    """Read the YAML file ``path`` into ``cls`` (partial files update ``base`` / the defaults)."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"config file {path}: not found") from None
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"config file {path}: cannot read ({error})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(f"config file {path}: invalid YAML{where}") from None
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise InputError(f"config file {path}: expected a mapping at the top level, got {_describe(data)}")
    try:
        return config_from_dict(cls, data, base=base)
    except InputError as error:
        raise InputError(f"config file {path}: {error}") from None


def save_config(config: Any, path: str | Path) -> None:
    """Write ``config`` (a dataclass) to ``path`` as YAML, keys in field order."""
    import yaml

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(config_to_dict(config), sort_keys=False, default_flow_style=None)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
