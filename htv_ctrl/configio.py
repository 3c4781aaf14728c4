"""Configuration as data: frozen dataclasses ⇄ dicts ⇄ TOML, validated by field metadata.

A config section is a frozen dataclass whose fields carry ``metadata`` with any of
``min``, ``max`` (inclusive bounds), ``gt`` (exclusive lower bound), ``choices``,
``unit`` and ``doc``, and ``legacy``.  :func:`from_dict` builds a section from a plain dict, refusing
unknown keys and values of the wrong type or out of range with a ConfigError that
names the dotted key; :func:`to_dict` is its inverse; :func:`set_dotted` applies one
command-line ``key=value`` (``--set pitch.omega_n=6``), :func:`set_all` a list of them
(each key once).  A section may define
``check(self, path)`` for rules across its fields; it runs after the fields passed
(:func:`require_increasing` is the common one: "these fields must increase").

Logs are forever: a configuration read back from a ride log (``legacy=True``) lacks the
keys added after that log was written.  Such a key takes its field's ``legacy`` value —
the value that reproduces what the code did before the key existed (usually "off") —
instead of today's default, so an old log replays bit for bit.  A whole section added
later is built the same way.  :func:`legacy` is the metadata helper.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import tomli_w

from htv_ctrl.errors import ConfigError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


def bounds(lo: float, hi: float, unit: str, doc: str, exclusive: bool = False) -> dict:
    """Field metadata: ``min`` (or ``gt`` when the lower bound is ``exclusive``) and
    ``max`` bound the value; ``unit`` and ``doc`` describe it."""
    return {"gt" if exclusive else "min": lo, "max": hi, "unit": unit, "doc": doc}


def is_finite_number(value: object) -> bool:
    """True for a finite real number (bool excluded)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def require_increasing(section: Any, path: str, names: tuple[str, ...]) -> None:
    """For a section's ``check``: ConfigError naming both dotted keys unless the
    fields ``names`` of ``section`` strictly increase in that order (e.g.
    ``output_min_v < zero_v < output_max_v``)."""
    for low, high in zip(names, names[1:]):
        a, b = getattr(section, low), getattr(section, high)
        if not a < b:
            raise ConfigError(f"{path}.{low} must be below {path}.{high}, got {a} and {b}")


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _describe(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """``value`` as type ``tp`` (float, int, bool, str, a union of them, or a fixed-length
    tuple of them, given as a TOML array), or ConfigError."""
    if typing.get_origin(tp) is tuple:
        items = typing.get_args(tp)
        if not (isinstance(value, (list, tuple)) and len(value) == len(items)):
            raise ConfigError(f"{key} must be {len(items)} values [{', '.join(map(_describe, items))}], "
                              f"got {value!r}")
        return tuple(_coerce(v, item, f"{key}[{i}]") for i, (v, item) in enumerate(zip(value, items)))
    options = typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else (tp,)
    for option in options:
        if option is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                return float(value)
            except OverflowError:  # an int beyond the float range
                raise ConfigError(f"{key} must be a finite number, got an integer beyond the float range") from None
        if option is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if option is bool and isinstance(value, bool):
            return value
        if option is str and isinstance(value, str):
            return value
    expected = " or ".join(_describe(o) for o in options)
    if isinstance(value, str) and str not in options:
        raise ConfigError(f"{key} must be {expected}, got the string {value!r} (write a number or true/false "
                          "without quotes)")
    raise ConfigError(f"{key} must be {expected}, got {value!r}")


def _check_field(f: dataclasses.Field, value: Any, key: str) -> None:
    meta = f.metadata
    if any(isinstance(v, float) and not math.isfinite(v) for v in (value if isinstance(value, tuple) else (value,))):
        raise ConfigError(f"{key} must be a finite number, got {value}")
    if "choices" in meta and isinstance(value, str) and value not in meta["choices"]:
        raise ConfigError(f"{key} must be one of {', '.join(map(str, meta['choices']))}, got {value!r}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "min" in meta and value < meta["min"]:
            raise ConfigError(f"{key} must be >= {meta['min']}, got {value}")
        if "max" in meta and value > meta["max"]:
            raise ConfigError(f"{key} must be <= {meta['max']}, got {value}")
        if "gt" in meta and not value > meta["gt"]:
            raise ConfigError(f"{key} must be > {meta['gt']}, got {value}")


def validate(obj: Any, path: str = "") -> None:
    """Check every field of the section ``obj`` (and its subsections) against its
    metadata, then the section's own ``check``; ConfigError names the dotted key."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        key = f"{path}{f.name}"
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            if not isinstance(value, hints[f.name]):
                raise ConfigError(f"{key} must be a {_describe(hints[f.name])} section, "
                                  f"got {type(value).__name__}")
            validate(value, key + ".")
        else:
            _coerce(value, hints[f.name], key)
            _check_field(f, value, key)
    check = getattr(obj, "check", None)
    if check is not None:
        check(path.rstrip("."))


def _default_of(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def from_dict(cls: type[T], data: dict[str, Any], path: str = "", base: Any = None, legacy: bool = False) -> T:
    """Build section ``cls`` from ``data``; keys it does not give take their values
    from ``base`` (default: the section's defaults — so a partial ``[yaw]`` table keeps
    the yaw defaults for the rest, not those of the class).  ``legacy``: ``data`` was
    read from a ride log, so a key it lacks was added since and takes its field's
    ``legacy`` value where it has one (module docstring)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path.rstrip('.') or 'config'} must be a table, got {data!r}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown config key {path}{unknown[0]} (known here: {', '.join(fields)})")
    kwargs = {}
    for name, f in fields.items():
        default = getattr(base, name) if base is not None else _default_of(f)
        key = f"{path}{name}"
        tp = hints[name]
        is_section = isinstance(tp, type) and dataclasses.is_dataclass(tp)
        if name not in data:
            if legacy and "legacy" in f.metadata:
                kwargs[name] = f.metadata["legacy"]
            elif legacy and is_section:
                kwargs[name] = from_dict(tp, {}, key + ".", default, legacy=True)
            elif default is not dataclasses.MISSING:
                kwargs[name] = default
            else:
                raise ConfigError(f"missing key {key} (it has no default)")
            continue
        value = data[name]
        if is_section:
            kwargs[name] = from_dict(tp, value, key + ".", default, legacy)
        else:
            kwargs[name] = _coerce(value, tp, key)
            _check_field(f, kwargs[name], key)
    obj = cls(**kwargs)
    check = getattr(obj, "check", None)
    if check is not None and path:
        check(path.rstrip("."))
    return obj


def to_dict(obj: Any) -> dict[str, Any]:
    """The plain-dict form of a section (nested sections as nested dicts)."""
    return dataclasses.asdict(obj)


def loads_toml(cls: type[T], text: str, source: str = "config") -> T:
    """Parse TOML text into section ``cls``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: not valid TOML: {err}") from None
    return from_dict(cls, data)


def load_toml(cls: type[T], path: str | Path) -> T:
    """Read a TOML file into section ``cls``."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"cannot read config {path}: {err.strerror or err}") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"config {path} is not UTF-8 text (byte {err.start}); TOML files are UTF-8") from None
    return loads_toml(cls, text, str(path))


def dumps_toml(obj: Any) -> str:
    """TOML text of a section; :func:`loads_toml` reads it back to an equal object."""
    return tomli_w.dumps(to_dict(obj))


def _parse_scalar(text: str) -> Any:
    """A command-line value: TOML syntax first (6, -4.3, true, "x"), then any spelling of
    a float Python reads (NaN, Infinity: refused later as non-finite, like TOML's nan),
    else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def split_assignment(assignment: str) -> tuple[str, str]:
    """(key, value text) of one ``--set KEY=VALUE``, or ConfigError."""
    key, sep, text = assignment.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set needs KEY=VALUE, got {assignment!r}")
    return key, text


def set_all(obj: T, assignments: list[str]) -> T:
    """``obj`` with every ``dotted.key=value`` of ``assignments`` applied in turn
    (:func:`set_dotted`); a key given twice is a ConfigError naming both assignments."""
    seen: dict[str, str] = {}
    for assignment in assignments:
        key, _ = split_assignment(assignment)
        if key in seen:
            raise ConfigError(f"{key} is set twice: {seen[key]!r} and {assignment!r} (--filter sets filter.kind, "
                              "--rate sets rate_hz)")
        seen[key] = assignment
    for assignment in assignments:
        obj = set_dotted(obj, assignment)
    return obj


def set_dotted(obj: T, assignment: str) -> T:
    """``obj`` with one ``dotted.key=value`` applied (e.g. ``pitch.omega_n=6``)."""
    key, text = split_assignment(assignment)
    data = to_dict(obj)
    node = data
    parts = key.split(".")
    for i, part in enumerate(parts[:-1]):
        if not isinstance(node.get(part), dict):
            raise ConfigError(f"unknown config key {'.'.join(parts[: i + 1])}")
        node = node[part]
    if parts[-1] not in node or isinstance(node[parts[-1]], dict):
        raise ConfigError(f"unknown config key {key}")
    node[parts[-1]] = _parse_scalar(text.strip())
    return from_dict(type(obj), data)
