"""Parameter resolution shared by every stage: defaults < --params FILE.yaml < --set key=value.

A stage's parameters are a frozen dataclass. Values from YAML or --set are coerced to the field's
annotated type; unknown keys are rejected with the closest known key suggested.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import typing
from pathlib import Path
from typing import Any, Iterable

import yaml

from binpick_cli.errors import InputError
from binpick_cli.formats.document import read_document


_EXPONENT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str, source: str | None) -> Any:
    """Coerce a YAML-parsed value to annotation `tp` or raise InputError naming `where`."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)

    def fail(expected: str) -> InputError:
        return InputError(f"expected {expected}, got {value!r}", file=source, field=where)

    if tp is Any:
        return value
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where, source)
            except InputError:
                pass
        raise fail(" or ".join(_type_name(a) for a in args))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise fail("true or false")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail("an integer")
        return value
    if tp is float:
        if isinstance(value, str) and _EXPONENT.fullmatch(value.strip()):
            return float(value)  # YAML 1.1 (PyYAML) reads 1e-3 and 5E6, which lack a dot, as strings
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise fail("a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise fail("a string")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            if len(args) == 2 and args[1] is Ellipsis:
                raise fail(f"a list of {_type_name(args[0])}")
            raise fail(f"a list [{', '.join(_type_name(a) for a in args)}]")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise fail(f"a list of {len(args)} values")
        return tuple(_coerce(v, a, f"{where}[{i}]", source) for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict:
        if not isinstance(value, dict):
            raise fail("a mapping")
        kt, vt = args or (Any, Any)
        return {_coerce(k, kt, where, source): _coerce(v, vt, f"{where}.{k}", source) for k, v in value.items()}
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise fail(_type_name(tp))


def _fields(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _check_key(key: str, known: Iterable[str], source: str | None) -> None:
    known = list(known)
    if key not in known:
        close = difflib.get_close_matches(key, known, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise InputError(f"unknown parameter{hint}", file=source, field=key)


def resolve(cls: type, params_file: str | Path | None = None, sets: Iterable[str] = ()) -> Any:
    """Build a `cls` params dataclass from defaults, an optional YAML file and `key=value` overrides."""
    types = _fields(cls)
    values: dict[str, Any] = {}
    sources: dict[str, str] = {}  # which file (or --set) gave each key, for cross-field errors
    if params_file is not None:
        path = Path(params_file)
        loaded = read_document(path)
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise InputError("expected a mapping of parameter names to values", file=path)
        for key, value in loaded.items():
            _check_key(str(key), types, str(path))
            values[str(key)] = _coerce(value, types[str(key)], str(key), str(path))
            sources[str(key)] = str(path)
    for item in sets:
        if "=" not in item:
            raise InputError(f"expected key=value, got {item!r}", field="--set")
        key, raw = item.split("=", 1)
        key = key.strip()
        _check_key(key, types, "--set")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError:
            value = raw
        if types[key] is str and not isinstance(value, str):
            value = raw  # `--set name=123` for a string field means the string "123"
        values[key] = _coerce(value, types[key], key, "--set")
        sources[key] = "--set"
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        # Params.__post_init__ raises ValueError("field: message") for cross-field checks.
        msg = str(exc)
        field, _, rest = msg.partition(": ")
        if rest and field in types:
            raise InputError(rest, file=sources.get(field), field=field) from None
        raise InputError(msg) from None


def to_dict(params: Any) -> dict[str, Any]:
    """Params as plain YAML/JSON-friendly values (tuples become lists)."""

    def plain(v: Any) -> Any:
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return {f.name: plain(getattr(params, f.name)) for f in dataclasses.fields(params)}


def to_yaml(params: Any) -> str:
    return yaml.safe_dump(to_dict(params), sort_keys=False, default_flow_style=None)


# -- flat parameters of a stage built from its components' own Params -------------------------------
def flatten(name: str, module: str, base: type, groups: dict[str, type], doc: str) -> type:
    """A frozen dataclass with `base`'s fields, then every field of each component class in
    `groups` under its prefix (e.g. "pnp_" + "ransac"), so a stage's parameters stay flat on the
    command line while each component keeps its own defaults and checks. `base` may define
    `_checks(self)`; every group is also built once so its own checks run, with the errors
    renamed to the prefixed fields."""
    fields: list[tuple[str, Any, Any]] = []
    for cls in (base, *groups.values()):
        prefix = "" if cls is base else next(k for k, v in groups.items() if v is cls)
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            fields.append((prefix + f.name, hints[f.name], dataclasses.field(default=default)))
    base_checks = getattr(base, "_checks", None)

    def post_init(self) -> None:
        if base_checks is not None:
            base_checks(self)
        for prefix in groups:
            try:
                group(self, prefix, groups)
            except ValueError as exc:
                field, _, rest = str(exc).partition(": ")
                names = ", ".join(prefix + f for f in field.split(", "))
                raise ValueError(f"{names}: {rest}" if rest else str(exc)) from None

    cls = dataclasses.make_dataclass(name, fields, frozen=True, namespace={"__post_init__": post_init, "__doc__": doc})
    cls.__module__ = module
    return cls


def group(p: Any, prefix: str, groups: dict[str, type]) -> Any:
    """The component Params of group `prefix` out of a flat stage Params (see `flatten`)."""
    cls = groups[prefix]
    return cls(**{f.name: getattr(p, prefix + f.name) for f in dataclasses.fields(cls)})
