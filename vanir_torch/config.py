"""Typed experiment configs: TOML files and `--set key=value` overrides into frozen dataclasses.

Every field is checked at load time: an unknown key, a value of the wrong type, a float that is
not finite (TOML's inf and nan) or a value the dataclass's own checks refuse is a one-line
`ConfigError` naming the field (with its dotted path, e.g. `agents[2].novelty_weight`) and what is
allowed.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import math
import textwrap
import tomllib
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value that cannot be used; the message names the field and the allowed values."""


def from_dict(cls: type[T], data: dict[str, Any], path: str = "") -> T:
    """Build dataclass `cls` from a nested dict, checking every key and type."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path or cls.__name__}: expected a table of fields, got {data!r}")
    hints = get_type_hints(cls)
    fields = {field.name: field for field in dataclasses.fields(cls) if field.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = unknown[0] if unknown[0].isidentifier() else repr(unknown[0])
        raise ConfigError(f"unknown config key {_join(path, key)}; allowed: {', '.join(sorted(fields))}")
    values = {name: _convert(hints[name], value, _join(path, name)) for name, value in data.items()}
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:  # the dataclass's own checks name their fields
        raise ConfigError(f"{path}: {error}" if path else str(error)) from None


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _convert(hint: Any, value: Any, path: str) -> Any:
    """Check `value` against the type `hint` (and convert tables to dataclasses, lists to tuples)."""
    origin = get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, path)
    if origin is Literal:
        allowed = get_args(hint)
        if value not in allowed:
            raise ConfigError(f"{path} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        options = get_args(hint)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(option, value, path)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{path}: no allowed type fits {value!r}")
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path} must be a table, got {value!r}")
        return dict(value)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path} must be a list, got {value!r}")
        (item_hint, *_rest) = get_args(hint) or (Any,)
        return tuple(_convert(item_hint, item, f"{path}[{index}]") for index, item in enumerate(value))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path} must be a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
        return value
    return value


def to_dict(config: Any) -> Any:
    """A dataclass config as plain TOML/JSON-ready data (tuples become lists)."""
    if dataclasses.is_dataclass(config):
        return {field.name: to_dict(getattr(config, field.name)) for field in dataclasses.fields(config)}
    if isinstance(config, (list, tuple)):
        return [to_dict(item) for item in config]
    return config


def to_toml(data: dict[str, Any]) -> str:
    """Plain config data (`to_dict`) as TOML that `load_toml` reads back to the same data: scalars
    and lists first, then each table (`[a.b]`) and list of tables (`[[agents]]`); None is left
    out (a field at None is its default)."""
    lines: list[str] = []
    _toml_table(data, [], lines)
    return "\n".join(lines).strip() + "\n"


def _toml_table(data: dict[str, Any], keys: list[str], lines: list[str]) -> None:
    is_table = lambda value: isinstance(value, dict)  # noqa: E731
    is_table_list = lambda value: isinstance(value, list) and value and all(map(is_table, value))  # noqa: E731
    for key, value in data.items():
        if value is not None and not is_table(value) and not is_table_list(value):
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in data.items():
        if is_table(value):
            lines += ["", f"[{'.'.join(keys + [key])}]"]
            _toml_table(value, keys + [key], lines)
        elif is_table_list(value):
            for item in value:
                lines += ["", f"[[{'.'.join(keys + [key])}]]"]
                _toml_table(item, keys + [key], lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    raise ConfigError(f"cannot write {value!r} as TOML")


def field_help(cls: type, prefix: str = "") -> list[str]:
    """One line per config field of dataclass `cls`, nested tables flattened as `a.b`:
    `key = default: its docstring`, read from the class source so that it cannot drift."""
    docs, hints = _field_docstrings(cls), get_type_hints(cls)
    lines = []
    for field in dataclasses.fields(cls):
        if not field.init:
            continue
        name = _join(prefix, field.name)
        hint = hints[field.name]
        nested = hint if dataclasses.is_dataclass(hint) else next(
            (option for option in get_args(hint) if dataclasses.is_dataclass(option)), None)
        if nested is not None and field.name != "agents":
            lines.append(f"{name}: {docs.get(field.name, '')}")
            lines += field_help(nested, name)
            continue
        default = field.default if field.default is not dataclasses.MISSING else (
            field.default_factory() if field.default_factory is not dataclasses.MISSING else None)
        required = default is None and field.default is dataclasses.MISSING
        shown = "(required)" if required else _toml_value_or_repr(to_dict(default))
        lines.append(f"{name} = {shown}: {docs.get(field.name, '')}")
    return lines


def _toml_value_or_repr(value: Any) -> str:
    try:
        return _toml_value(value)
    except ConfigError:
        return "..." if isinstance(value, (list, dict)) else repr(value)


def _field_docstrings(cls: type) -> dict[str, str]:
    """Field name -> the docstring written under it in the class body (joined to one line)."""
    source = textwrap.dedent(inspect.getsource(cls))
    body = ast.parse(source).body[0].body
    docs = {}
    for statement, following in zip(body, body[1:], strict=False):
        if (isinstance(statement, ast.AnnAssign) and isinstance(statement.target, ast.Name)
                and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)):
            docs[statement.target.id] = " ".join(following.value.value.split())
    return docs


def parse_override(text: str) -> tuple[list[str], Any]:
    """`a.b=value` -> (["a", "b"], value), the value read as TOML (bare words as strings)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key=value, e.g. num_trials=5")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"value = {raw}")["value"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip().split("."), value


def apply_overrides(
    data: dict[str, Any], overrides: list[str], takes: Callable[[list[str], dict[str, Any]], bool] | None = None
) -> dict[str, Any]:
    """Apply `key=value` overrides to nested config data (a copy). `agents.x=...` sets x of every
    agent; takes(keys, table) (optional) says whether a table of a list takes the override (an
    override that no table of its list takes is an error)."""
    data = _deep_copy(data)
    for text in overrides:
        keys, value = parse_override(text)
        targets, in_list = [data], False
        for key in keys[:-1]:
            next_targets = []
            for target in targets:
                child = target.setdefault(key, {})
                in_list = isinstance(child, list)
                next_targets.extend(child if in_list else [child])
            targets = next_targets
        for target in targets:
            if not isinstance(target, dict):
                raise ConfigError(f"override {text!r}: {'.'.join(keys[:-1])} is not a table")
        if in_list and takes is not None:
            targets = [target for target in targets if takes(keys, target)]
            if not targets:
                raise ConfigError(f"override {text!r}: no entry of {'.'.join(keys[:-1])} takes {keys[-1]}")
        for target in targets:
            target[keys[-1]] = value
    return data


def _deep_copy(data: Any) -> Any:
    if isinstance(data, dict):
        return {key: _deep_copy(value) for key, value in data.items()}
    if isinstance(data, list):
        return [_deep_copy(value) for value in data]
    return data


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML config file; anything but a readable UTF-8 TOML file is a ConfigError naming it
    (checked before opening, so that a FIFO cannot block the read)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    if not path.is_file():
        kind = "a folder" if path.is_dir() else "not a regular file"
        raise ConfigError(f"config file {path} is {kind}; name a .toml file")
    try:
        with path.open("rb") as handle:
            return tomllib.load(handle)
    except OSError as error:
        raise ConfigError(f"config file {path} cannot be read: {error.strerror or error}") from None
    except UnicodeDecodeError as error:
        raise ConfigError(f"config file {path} is not UTF-8 text (byte {error.start})") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"config file {path} is not valid TOML: {error}") from None
