"""Parameters declared once: one :class:`Param` per option, everything else derived from it.

To give an algorithm options, subclass :class:`Configurable` and list them in ``PARAMS``, e.g.
``PARAMS = (Param("k", int, 8, low=1, help="neighbours per point"),)``; a stage that is a function declares a
tuple of Params and calls :func:`check_values` on its keyword arguments. A ``Param`` holds the name, the type
(``float``, ``int``, ``bool``, ``str``, ``list``, or ``object`` for "the owner checks it"), the default
(:data:`REQUIRED` when there is none), the range (``low``/``high``, open or closed) or the ``choices``, a
one-line ``help`` and an optional ``unit``; ``auto=True`` also accepts the string ``"auto"`` (a value derived
from the data at run time), ``none_ok=True`` accepts None (no limit / the preset's value) and ``off_ok=True``
accepts False (a step switched off). From that one
declaration come the constructor's validation (one :class:`~forestseg.core.errors.InvalidParameterError` naming
the owner, the parameter, what is allowed and what was given; bools are never numbers), the argparse flags
(:func:`add_arguments`), the TOML schema of ``forestseg run`` (``_config``), ``params()``, a ``repr`` that
shows only the values that differ from the default, and the Markdown table of the docs
(:func:`markdown_table`). Presets are ``PRESETS = {"name": {overrides}}`` on the class, so what a preset
changes is visible at a glance. This module imports numpy only.
"""
from __future__ import annotations

import inspect
import math
import numbers
from dataclasses import dataclass

import numpy as np

from .errors import InvalidParameterError

__all__ = ["Param", "Configurable", "REQUIRED", "AUTO", "check_values", "check_family", "defaults", "params_of",
           "add_arguments", "given_arguments", "parse_text", "markdown_table"]

AUTO = "auto"


class _Required:
    def __repr__(self):
        return "REQUIRED"


#: Default of a parameter that has none (the caller must give it).
REQUIRED = _Required()


@dataclass(frozen=True)
class Param:
    """One option: name, type, default, allowed values, help text and unit."""

    name: str
    type: type
    default: object = REQUIRED
    help: str = ""
    unit: str = ""
    low: float | None = None
    high: float | None = None
    low_open: bool = False  # True: low itself is not allowed
    high_open: bool = False
    choices: tuple | None = None  # allowed values (of the items, for a list)
    item: type = str  # item type of a list
    length: int | None = None  # exact length of a list
    increasing: bool = False  # list items strictly increasing
    auto: bool = False  # also "auto": derived from the data
    none_ok: bool = False  # also None
    off_ok: bool = False  # also False

    # -------------------------------------------------------------------------------------- description
    def allowed(self) -> str:
        """What the parameter accepts, in words."""
        if self.type is bool:
            text = "true or false"
        elif self.type is list:
            what = {float: "numbers", int: "integers", str: "names"}.get(self.item, "values")
            text = f"a list of {self.length} {what}" if self.length else f"a list of {what}"
            if self.increasing:
                text += " in increasing order"
            if self.choices:
                text += " from " + ", ".join(map(str, self.choices))
        elif self.choices is not None:
            text = "one of " + ", ".join(repr(c) if isinstance(c, str) else str(c) for c in self.choices)
        elif self.type in (int, float):
            text = "an integer" if self.type is int else "a number"
            bounds = []
            if self.low is not None:
                bounds.append(f"{'>' if self.low_open else '>='} {self.low:g}")
            if self._high() is not None:
                bounds.append(f"{'<' if self.high_open else '<='} {self._high():g}")
            if bounds:
                text += " " + " and ".join(bounds)
        elif self.type is str:
            text = "a string"
        else:
            text = "a value"
        if self.auto:
            text += ' or "auto"'
        if self.off_ok:
            text += " or false"
        if self.none_ok:
            text += " or none"
        return text

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    # -------------------------------------------------------------------------------------- checks
    def check(self, value, owner: str = ""):
        """The value, normalised (int given for a float becomes float, tuple becomes list); raises
        InvalidParameterError naming `owner`, the parameter, what is allowed and `value`."""
        if value is None and self.none_ok:
            return None
        if self.off_ok and isinstance(value, (bool, np.bool_)) and not value:
            return False
        if self.auto and isinstance(value, str) and value == AUTO:
            return AUTO
        if self.type is object:
            return value
        ok, normal = self._normal(value)
        if not ok:
            prefix = f"{owner}: " if owner else ""
            raise InvalidParameterError(f"{prefix}{self.name} must be {self.allowed()}, got {value!r}")
        return normal

    def _high(self):
        """The upper bound: the declared one, else :data:`~forestseg.limits.MAX_LENGTH` for a length in m."""
        if self.high is None and self.unit == "m":
            from .limits import MAX_LENGTH

            return MAX_LENGTH
        return self.high

    def _normal(self, value):
        if self.type is bool:
            return (True, bool(value)) if isinstance(value, (bool, np.bool_)) else (False, None)
        if self.type is list:
            if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple, np.ndarray)):
                return False, None
            items = []
            for v in value:
                ok, normal = _scalar(self.item, v)
                if not ok or (self.choices is not None and normal not in self.choices):
                    return False, None
                items.append(normal)
            if self.length is not None and len(items) != self.length:
                return False, None
            if self.increasing and any(b <= a for a, b in zip(items, items[1:])):
                return False, None
            return True, items
        ok, normal = _scalar(self.type, value)
        if not ok:
            return False, None
        if self.choices is not None:
            return (normal in self.choices), normal
        if self.type in (int, float):
            if self.low is not None and (normal < self.low or (self.low_open and normal == self.low)):
                return False, None
            high = self._high()
            if high is not None and (normal > high or (self.high_open and normal == high)):
                return False, None
        return True, normal


def _scalar(kind, value):
    """(ok, value as `kind`) for one scalar; bools are not numbers, floats must be finite."""
    if kind is float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            return False, None
        value = float(value)
        return math.isfinite(value), value
    if kind is int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
            return False, None
        return True, int(value)
    if kind is str:
        return isinstance(value, str), value
    if kind is bool:
        return isinstance(value, (bool, np.bool_)), bool(value) if isinstance(value, (bool, np.bool_)) else None
    return True, value


def check_values(owner: str, params, values: dict, fill: bool = True) -> dict:
    """Check `values` against the declaration `params`: unknown names and bad values raise
    InvalidParameterError; with `fill`, missing names take their defaults (a missing REQUIRED one raises)."""
    by_name = {p.name: p for p in params}
    for name in values:
        if name not in by_name:
            raise InvalidParameterError(f"{owner}: unknown parameter {name!r} "
                                        f"(known: {', '.join(by_name) or 'none'})")
    out = {}
    for p in params:
        if p.name in values:
            out[p.name] = p.check(values[p.name], owner)
        elif fill:
            if p.default is REQUIRED:
                raise InvalidParameterError(f"{owner}: {p.name} is required ({p.allowed()})")
            out[p.name] = p.default
    return out


def defaults(params) -> dict:
    """Name -> default of every parameter that has one."""
    return {p.name: p.default for p in params if p.default is not REQUIRED}


# ------------------------------------------------------------------------------------------ classes
class Configurable:
    """Base of the algorithm classes: keyword (or positional, in declaration order) arguments checked
    against ``PARAMS``; frozen, comparable, hashable; ``params()``, ``replace()``, ``preset()`` and a short
    repr come from the declaration."""

    PARAMS: tuple = ()
    PRESETS: dict = {}

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        signature = [inspect.Parameter(p.name, inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                       default=inspect.Parameter.empty if p.default is REQUIRED else p.default)
                     for p in cls.PARAMS]
        cls.__signature__ = inspect.Signature(signature)
        for name, overrides in cls.PRESETS.items():  # a preset is checked when the class is defined
            check_values(f"{cls.__name__} preset {name!r}", cls.PARAMS, overrides, fill=False)

    def __init__(self, *args, **kwargs):
        owner = type(self).__name__
        if len(args) > len(self.PARAMS):
            raise InvalidParameterError(f"{owner}: takes at most {len(self.PARAMS)} positional arguments")
        for p, value in zip(self.PARAMS, args):
            if p.name in kwargs:
                raise InvalidParameterError(f"{owner}: {p.name} given twice")
            kwargs[p.name] = value
        for name, value in check_values(owner, self.PARAMS, kwargs).items():
            object.__setattr__(self, name, value)

    def __setattr__(self, name, value):
        raise AttributeError(f"{type(self).__name__} is immutable; use .replace({name}=...)")

    def params(self) -> dict:
        """Every parameter's value, in declaration order."""
        return {p.name: getattr(self, p.name) for p in self.PARAMS}

    def replace(self, **changes):
        return type(self)(**{**self.params(), **changes})

    @classmethod
    def preset(cls, name: str, **overrides):
        """The preset's values (``PRESETS[name]``) with `overrides` on top."""
        if name not in cls.PRESETS:
            raise InvalidParameterError(f"{cls.__name__}: unknown preset {name!r} "
                                        f"(choose from {', '.join(cls.PRESETS) or 'none'})")
        return cls(**{**cls.PRESETS[name], **overrides})

    def _key(self):
        return tuple(_hashable(v) for v in self.params().values())

    def __eq__(self, other):
        return type(other) is type(self) and other._key() == self._key()

    def __hash__(self):
        return hash((type(self).__name__, self._key()))

    def __repr__(self):
        changed = [f"{p.name}={getattr(self, p.name)!r}" for p in self.PARAMS
                   if p.default is REQUIRED or getattr(self, p.name) != p.default]
        return f"{type(self).__name__}({', '.join(changed)})"


def check_family(algorithm, family: str, verb: str) -> None:
    """Refuse an algorithm of another family than the verb's (a ground filter given to ``segment_trees``)."""
    if getattr(algorithm, "family", None) != family:
        raise InvalidParameterError(f"{verb}: expected a {family} algorithm, got {type(algorithm).__name__} "
                                    f"({getattr(algorithm, 'family', 'no family')})")


def _hashable(value):
    return tuple(value) if isinstance(value, list) else value


def params_of(cls) -> tuple:
    """The declared Params of an algorithm class (its ``PARAMS``; none for a class without them)."""
    return tuple(getattr(cls, "PARAMS", ()))


# ------------------------------------------------------------------------------------------ command line
def parse_text(p: Param, text: str):
    """A command-line or ``--set`` string as the parameter's value (TOML literal rules: true/false,
    numbers, comma-separated lists, bare strings), checked."""
    value = _literal(p, text)
    return p.check(value, p.name)


def _literal(p: Param, text: str):
    """The value a text stands for (or the text itself when it is not one: the check then says so)."""
    text = text.strip()
    if p.auto and text == AUTO:
        return AUTO
    if p.none_ok and text.lower() in ("none", "null"):
        return None
    if p.off_ok and text.lower() in ("false", "off", "no"):
        return False
    if p.type is list:
        body = text[1:-1] if text.startswith("[") and text.endswith("]") else text
        try:
            return [_scalar_text(p.item, t) for t in body.split(",") if t.strip()]
        except ValueError:
            return text
    if p.type is object:  # the owner checks: guess the TOML type
        for kind in (bool, int, float):
            try:
                return _scalar_text(kind, text, strict=True)
            except ValueError:
                continue
        return text.strip("\"'")
    try:
        return _scalar_text(p.type, text, strict=True)
    except ValueError:
        return text


def _scalar_text(kind, text: str, strict: bool = False):
    text = text.strip()
    if kind is bool:
        if text.lower() in ("true", "on", "yes"):
            return True
        if text.lower() in ("false", "off", "no"):
            return False
        raise ValueError(text)
    if kind is int:
        return int(text)
    if kind is float:
        return float(text)
    return text.strip("\"'")


def add_arguments(parser, params, defaults_shown: dict | None = None, skip=(), aliases: dict | None = None) -> None:
    """One flag per parameter (``--name-with-dashes``; bools get ``--x/--no-x``), value None unless given,
    so :func:`given_arguments` knows what the user set. The help shows the unit and the default."""
    import argparse

    shown = defaults_shown or {}
    for p in params:
        if p.name in skip:
            continue
        text = describe(p, shown.get(p.name, p.default)).replace("%", "%%")
        flags = [p.flag, *(aliases or {}).get(p.name, ())]
        if p.type is bool:
            parser.add_argument(*flags, dest=p.name, action=argparse.BooleanOptionalAction, default=None, help=text)
            continue
        metavar = "{" + ",".join(map(str, p.choices)) + "}" if p.choices and p.type is not list else None
        parser.add_argument(*flags, dest=p.name, type=_argtype(p), default=None, help=text, metavar=metavar,
                            required=p.default is REQUIRED)


def describe(p: Param, default=None) -> str:
    """A flag's help: what it does, its unit, what it accepts and its default (`default`: the one shown,
    default the declared one). An option left out (default None) says itself what happens then."""
    default = p.default if default is None else default
    unset = default is None and p.none_ok
    tail = "" if default is REQUIRED or unset else f" [{_show(default)}]"
    unit = f", {p.unit}" if p.unit else ""
    allowed = "" if p.type is object else f"; {p.allowed().removesuffix(' or none') if unset else p.allowed()}"
    return f"{p.help.rstrip('.')}{unit}{allowed}{tail}".lstrip("; ")


def _argtype(p: Param):
    """Converts the text only; the check (one InvalidParameterError line naming the option) is
    :func:`given_arguments`'s, so a bad value exits like any other bad parameter."""
    def convert(text):
        return _literal(p, text)

    convert.__name__ = p.type.__name__ if p.type is not object else "value"
    return convert


def given_arguments(args, params, owner: str = "") -> dict:
    """The parameters set on the command line (those whose value is not None), checked."""
    out = {}
    for p in params:
        value = getattr(args, p.name, None)
        if value is not None:
            try:
                out[p.name] = p.check(value)
            except InvalidParameterError:
                shown = ",".join(map(str, value)) if isinstance(value, list) else value
                raise InvalidParameterError(f"{owner + ': ' if owner else ''}{p.flag} must be {p.allowed()}, "
                                            f"got {shown!r}") from None
    return out


def _show(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return ",".join(_show(v) for v in value)
    if value is None:
        return "none"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


# ------------------------------------------------------------------------------------------ docs
def markdown_table(params, title: str | None = None, prefix: str = "") -> str:
    """The parameters as a Markdown table: name, default, allowed values, unit, meaning."""
    rows = ["| parameter | default | allowed | unit | meaning |", "|---|---|---|---|---|"]
    for p in params:
        default = "required" if p.default is REQUIRED else f"`{_show(p.default)}`"
        cell = p.help.replace("|", "\\|")
        rows.append(f"| `{prefix}{p.name}` | {default} | {p.allowed()} | {p.unit} | {cell} |")
    head = f"### {title}\n\n" if title else ""
    return head + "\n".join(rows) + "\n"
