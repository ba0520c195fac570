"""Dataclass configs: load from TOML, override with ``key=value``, write back, describe for ``--help``.

Every stage's config is a tree of dataclasses. A field's documentation is the string literal written
right under it (an attribute docstring, as CleanRL and tyro read them), and its domain, the values it
accepts, is a :class:`Domain` in its annotation, so the help a command prints is the source itself and
one check (:func:`from_dict`) enforces the domain for ``--set``, ``--config``, sweep files and resumed
configs alike::

    @dataclass(frozen=True)
    class PlantConfig:
        l_r: Annotated[float, Domain(gt=0, le=100)] = 1.0
        \"\"\"distance from the centre of gravity to the rear axle [m]\"\"\"

Every float must be finite unless its domain says otherwise (``Domain(finite=False)``).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import math
import stat
import textwrap
import tomllib
import types
import typing
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Annotated, Any, TypeVar

import tomli_w

from lfbl_data.errors import LfblError

T = TypeVar("T")


class ConfigError(LfblError, ValueError):
    """A config file or override that cannot be used; the message names the key and the fix."""


@dataclass(frozen=True)
class Domain:
    """The values a config field accepts (for a list: each item, plus its length).

    Attributes:
        gt, ge, lt, le: strict and non-strict bounds.
        finite: a float must be finite (NaN and ±inf are refused).
        nonzero: 0 is refused.
        length: a list's exact length; min_length: its least length.
        ordered: a list of numbers must be non-decreasing (a [low, high] range).
        unique: a list's items must differ.
    """

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    finite: bool = True
    nonzero: bool = False
    length: int | None = None
    min_length: int = 0
    ordered: bool = False
    unique: bool = False

    def describe(self) -> str:
        """The domain in a few words for ``--help``, e.g. ``> 0, ≤ 10``."""
        bounds = [
            (self.gt, "> {}"),
            (self.ge, "≥ {}"),
            (self.lt, "< {}"),
            (self.le, "≤ {}"),
        ]
        words = [form.format(_number(b)) for b, form in bounds if b is not None]
        words += ["≠ 0"] if self.nonzero else []
        if self.length is not None:
            words.insert(0, f"{self.length} values")
        elif self.min_length:
            words.insert(0, f"at least {self.min_length} value{'s' if self.min_length > 1 else ''}")
        words += ["low ≤ high"] if self.ordered else []
        words += ["no repeats"] if self.unique else []
        return ", ".join(words)

    def check_item(self, value: Any, key: str) -> None:
        if isinstance(value, float) and self.finite and not math.isfinite(value):
            raise ConfigError(f"config key '{key}' must be a finite number, got {value}")
        if not isinstance(value, int | float) or isinstance(value, bool):
            return
        failed = (
            (self.gt is not None and not value > self.gt)
            or (self.ge is not None and not value >= self.ge)
            or (self.lt is not None and not value < self.lt)
            or (self.le is not None and not value <= self.le)
            or (self.nonzero and value == 0)
        )
        if failed:
            raise ConfigError(f"config key '{key}' must be {self.describe()}, got {value!r}")

    def check(self, value: Any, key: str) -> None:
        if not isinstance(value, tuple):
            self.check_item(value, key)
            return
        if self.length is not None and len(value) != self.length:
            raise ConfigError(
                f"config key '{key}' needs {self.length} values, got {len(value)}: {list(value)}"
            )
        if len(value) < self.min_length:
            raise ConfigError(f"config key '{key}' needs {self.describe()}, got {list(value)}")
        for item in value:
            self.check_item(item, key)
        if self.ordered and any(b < a for a, b in itertools.pairwise(value)):
            raise ConfigError(f"config key '{key}' is a range [low, high] with low ≤ high, got {list(value)}")
        if self.unique and len(set(value)) != len(value):
            raise ConfigError(f"config key '{key}' must not repeat a value, got {list(value)}")


MAX_WHOLE = 2**53
"""The largest whole number a setting takes: every count, step and seed fits a float exactly and numpy's
int64 with room to spare."""


def _number(value: float) -> str:
    return f"{value:g}" if isinstance(value, float) else f"{value:,}"


FINITE = Domain()
"""The domain of a float field that declares none: any finite number."""


def domain_of(kind: Any) -> Domain | None:
    """The :class:`Domain` in an ``Annotated[...]`` field type (None for a plain type)."""
    if typing.get_origin(kind) is Annotated:
        return next((m for m in kind.__metadata__ if isinstance(m, Domain)), None)
    return None


@cache
def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass, read from its source (empty when the source is unavailable)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, after in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def _coerce(value: Any, kind: Any, key: str, base: Any = None) -> Any:
    """Check ``value`` against the annotation ``kind`` and its domain; int → float is the only silent
    conversion."""
    origin = typing.get_origin(kind)
    if origin is Annotated:  # the domain is checked by from_dict, once the value has its type
        return _coerce(value, typing.get_args(kind)[0], key, base)
    if dataclasses.is_dataclass(kind):
        if not isinstance(value, dict):
            raise ConfigError(
                f"config key '{key}' is a table of settings, got {value!r}; write it as [{key}]"
            )
        return from_dict(kind, value, prefix=f"{key}.", base=base)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(kind)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], key)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"config key '{key}' needs a list, got {value!r}; write e.g. {key}=[1.0, 2.0]")
        item = typing.get_args(kind)[0]
        return tuple(_coerce(v, item, f"{key}[]") for v in value)
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"config key '{key}' needs a number, got {value!r}")
        if isinstance(value, int) and abs(value) > 1e300:
            raise ConfigError(f"config key '{key}' is out of range: {value}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key '{key}' needs a whole number, got {value!r}")
        if abs(value) > MAX_WHOLE:
            raise ConfigError(f"config key '{key}' is out of range: {value} (at most {MAX_WHOLE:,} in size)")
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key '{key}' needs true or false, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{key}' needs a string, got {value!r}")
        return value
    if typing.get_origin(kind) is typing.Literal:
        choices = typing.get_args(kind)
        if value not in choices:
            raise ConfigError(f"config key '{key}' must be one of {list(choices)}, got {value!r}")
        return value
    raise TypeError(f"unsupported config field type {kind!r} for '{key}'")


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "", base: T | None = None) -> T:
    """Build a dataclass tree from nested dicts laid over ``base`` (default: ``cls()``), refusing
    unknown keys, wrong types and values the dataclass itself rejects."""
    base = cls() if base is None else base
    kinds = _field_types(cls)
    unknown = sorted(set(data) - set(kinds))
    if unknown:
        known = ", ".join(sorted(kinds))
        raise ConfigError(f"unknown config key '{prefix}{unknown[0]}'; known keys here: {known}")
    values = {
        name: _coerce(value, kinds[name], prefix + name, getattr(base, name)) for name, value in data.items()
    }
    for name, value in values.items():
        if not dataclasses.is_dataclass(value) and value is not None:
            (domain_of(kinds[name]) or FINITE).check(value, prefix + name)
    try:
        return dataclasses.replace(base, **values)
    except ValueError as err:  # a dataclass's own __post_init__ check
        raise ConfigError(f"config '{prefix.rstrip('.')}': {err}" if prefix else str(err)) from None


def _parse_value(text: str) -> Any:
    """A TOML value (number, bool, list, quoted string); anything else is taken as a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    except RecursionError:
        raise ConfigError(f"the value '{text[:40]}...' nests arrays too deep to be a setting") from None


def as_override(key: str, value: Any) -> str:
    """The ``key=value`` override (as ``--set`` takes it) that sets ``key`` to the Python ``value``."""
    return f"{key}={tomli_w.dumps({'v': value}).partition('=')[2].strip()}"


def apply_override(data: dict[str, Any], override: str) -> None:
    """Apply one ``dotted.key=value`` override to a nested dict in place."""
    key, sep, text = override.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"override '{override}' is not of the form key=value (e.g. --set plant.l_r=1.0)")
    *parents, leaf = key.split(".")
    node = data
    for part in parents:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override '{override}': '{part}' is a value, not a table of settings")
    node[leaf] = _parse_value(text.strip())


def read_toml(path: str | Path, what: str) -> dict:
    """The TOML table in ``path``; ``what`` names the file in the error (e.g. "sweep file").

    Raises:
        ConfigError: the file is missing, a folder, or not valid UTF-8 TOML.
    """
    try:
        if not stat.S_ISREG(Path(path).stat().st_mode) and not Path(path).is_dir():  # a FIFO never ends
            raise ConfigError(
                f"{what} '{path}' is not a regular file (a FIFO or a device): give a .toml file"
            )
        if Path(path).stat().st_size > MAX_TOML_BYTES:
            raise ConfigError(
                f"{what} '{path}' is {Path(path).stat().st_size:,} bytes, over the {MAX_TOML_BYTES:,} a "
                "settings file may have: is it the file you meant?"
            )
        return tomllib.loads(Path(path).read_text(encoding="utf-8-sig"))  # a Windows editor's BOM is fine
    except FileNotFoundError:
        raise ConfigError(f"{what} '{path}' does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"{what} '{path}' is a folder: give a .toml file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{what} '{path}' is not valid TOML: {err}") from None
    except RecursionError:
        raise ConfigError(f"{what} '{path}' nests arrays or tables too deep to be settings") from None


MAX_TOML_BYTES = 1 << 20
"""The largest settings file read (lfbl's own are under 2 KB; a sweep's grid is a few KB)."""


def load_config(
    cls: type[T],
    path: Path | str | list[Path | str] | None = None,
    overrides: list[str] | tuple[str, ...] = (),
) -> T:
    """Defaults ← TOML file(s), in order ← ``key=value`` overrides, checked against ``cls``."""
    data: dict[str, Any] = {}
    paths = path if isinstance(path, list) else [] if path is None else [path]
    for one in paths:
        _merge(data, read_toml(one, "config file"))
    for override in overrides:
        apply_override(data, override)
    return from_dict(cls, data)


def _merge(into: dict[str, Any], data: dict[str, Any]) -> None:
    for key, value in data.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def to_dict(config: Any) -> dict[str, Any]:
    """The config as plain nested dicts (tuples become lists, None values are left out for TOML)."""

    def clean(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items() if v is not None}
        if isinstance(value, tuple | list):
            return [clean(v) for v in value]
        return value

    return clean(dataclasses.asdict(config))


def to_toml(config: Any) -> str:
    """The resolved config as TOML text, loadable again with :func:`load_config`."""
    return tomli_w.dumps(to_dict(config))


def _optional_dataclass(kind: Any) -> type | None:
    """X of a field typed ``X | None`` where X is a dataclass (None otherwise)."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(inner) == 1 and dataclasses.is_dataclass(inner[0]):
            return inner[0]
    return None


def describe(config: Any, prefix: str = "") -> list[str]:
    """One line per settable key of a config instance: ``key = value  doc``, for ``--help``."""
    lines: list[str] = []
    cls = type(config)
    docs = field_docs(cls)
    for field in dataclasses.fields(cls):
        value = getattr(config, field.name)
        if dataclasses.is_dataclass(value):
            lines.extend(describe(value, f"{prefix}{field.name}."))
            continue
        optional = _optional_dataclass(_field_types(cls)[field.name])
        if value is None and optional is not None:  # an optional table, e.g. a signal of a mapping
            keys = ", ".join(f.name for f in dataclasses.fields(optional))
            lines.append(f"  {prefix}{field.name}.{{{keys}}}  {docs.get(field.name, '')} (optional)".rstrip())
            continue
        shown = list(value) if isinstance(value, tuple) else value
        domain = domain_of(_field_types(cls)[field.name])
        accepts = f" [{domain.describe()}]" if domain is not None and domain.describe() else ""
        lines.append(f"  {prefix}{field.name} = {shown!r}  {docs.get(field.name, '')}{accepts}".rstrip())
    return lines
