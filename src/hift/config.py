"""Typed configuration: dataclasses loaded from YAML, strict like OSTrack's config.

An unknown key is an error (a typo must not silently fall back to a default), values are checked
against the field's annotated type, and nested dataclasses are filled recursively. A key given
twice in one mapping is an error too (YAML would keep the last silently), and so is a file that is
not UTF-8 text (:func:`read_yaml`).
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any, Mapping, Type, TypeVar

import yaml

from hift.errors import ConfigError

T = TypeVar("T")


def _convert_union(value: Any, args: tuple, where: str) -> Any:
    if value is None and type(None) in args:
        return None
    errors = []
    for option in args:
        if option is type(None):
            continue
        try:
            return _convert(value, option, where)
        except ConfigError as error:
            errors.append(str(error))
    raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")


def _convert_dataclass(value: Any, annotation: Any, where: str) -> Any:
    if isinstance(value, annotation):
        return value
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
    return from_dict(annotation, value, where)


def _convert_sequence(value: Any, origin: Any, args: tuple, where: str) -> Any:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    item = args[0] if args else Any
    items = [_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    return tuple(items) if origin is tuple else items


def _convert_mapping(value: Any, args: tuple, where: str) -> Any:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
    key_type, value_type = args if args else (Any, Any)
    return {_convert(k, key_type, where): _convert(v, value_type, f"{where}.{k}") for k, v in value.items()}


def _convert_literal(value: Any, args: tuple, where: str) -> Any:
    if value not in args:
        raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
    return value


# scalar annotations: (whether a value is accepted, the word for the error, the conversion)
_SCALARS = {
    bool: (lambda v: isinstance(v, bool), "true/false", lambda v: v),
    int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer", lambda v: v),
    float: (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number", float),
    str: (lambda v: isinstance(v, str), "a string", lambda v: v),
}


def _convert_scalar(value: Any, annotation: Any, where: str) -> Any:
    if annotation not in _SCALARS:
        return value
    accepted, word, convert = _SCALARS[annotation]
    if not accepted(value):
        raise ConfigError(f"{where}: expected {word}, got {value!r}")
    return convert(value)


def _convert(value: Any, annotation: Any, where: str) -> Any:
    """``value`` checked against (and converted to) ``annotation``; ConfigError naming ``where``."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        return value
    if origin is typing.Union:
        return _convert_union(value, args, where)
    if dataclasses.is_dataclass(annotation):
        return _convert_dataclass(value, annotation, where)
    if origin in (list, tuple):
        return _convert_sequence(value, origin, args, where)
    if origin is dict:
        return _convert_mapping(value, args, where)
    if origin is typing.Literal:
        return _convert_literal(value, args, where)
    return _convert_scalar(value, annotation, where)


def from_dict(cls: Type[T], data: Mapping[str, Any], where: str = "config") -> T:
    """Build dataclass ``cls`` from a mapping; unknown keys and wrong types raise ConfigError."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ConfigError(
            f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(fields))})"
        )
    kwargs = {k: _convert(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{where}: {error}") from None


def to_dict(obj: Any) -> Any:
    """Plain-data form of a (nested) dataclass, suitable for YAML and checkpoints."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


class _StrictLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping."""

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.setdefault(key, key_node.start_mark.line + 1)
            except TypeError:  # an unhashable key: the base class says so
                break
            if first != key_node.start_mark.line + 1:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice (lines {first} and {key_node.start_mark.line + 1})")
        return super().construct_mapping(node, deep=deep)


def _yaml_problem(error: yaml.YAMLError) -> str:
    """A YAML error in one line: its problem and, where known, the line."""
    problem = getattr(error, "problem", None) or str(error).splitlines()[0]
    mark = getattr(error, "problem_mark", None)
    return f"line {mark.line + 1}: {problem}" if mark is not None else str(problem)


def read_yaml(path: str | Path) -> Any:
    """The YAML document in ``path``, read strictly: UTF-8 text only (a binary file is a ConfigError
    naming the first bad byte), no key given twice in a mapping, each failure one ConfigError line."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as error:
        raise ConfigError(f"{path}: cannot read config ({error.strerror or error})") from None
    try:
        text = raw.decode("utf-8")
        if "\x00" in text:
            raise UnicodeDecodeError("utf-8", raw, raw.index(b"\x00"), raw.index(b"\x00") + 1, "NUL byte")
    except UnicodeDecodeError as error:
        raise ConfigError(f"{path}: not a YAML text file (byte {raw[error.start]:#04x} at offset {error.start} is "
                          "not UTF-8 text)") from None
    try:
        return yaml.load(text, Loader=_StrictLoader)
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML ({_yaml_problem(error)})") from None


def load_yaml(cls: Type[T], path: str | Path) -> T:
    """Load dataclass ``cls`` from a YAML file, strictly."""
    path = Path(path)
    data = read_yaml(path) or {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return from_dict(cls, data, where=str(path))


def preset_path(name: str) -> Path:
    """Path of a YAML preset shipped in ``hift/configs`` (``name`` with or without ``.yaml``)."""
    folder = Path(__file__).parent / "configs"
    path = folder / (name if name.endswith(".yaml") else name + ".yaml")
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in folder.glob("*.yaml")))
        raise ConfigError(f"no preset {name!r} (known: {known})")
    return path
