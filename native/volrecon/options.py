"""Typed, self-checking option sets: a frozen dataclass whose fields say their type, range and
help, checked on construction. Every method's ``Options`` is one; the add-on and the CLIs read
the same metadata to draw their settings and flags."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .errors import InputError



def option(default, *, help: str, choices: tuple | None = None, low: float | None = None,
           high: float | None = None, low_open: bool = False, high_open: bool = False, kind: str | None = None,
           nullable: bool = False, shown: bool = False, label: str | None = None):
    """A method option: a dataclass field whose metadata says how to check it and how the add-on
    and the CLIs show it.

    Parameters
    ----------
    default
        The value when the user gives none.
    help : str
        One sentence a user reads in a tooltip or ``--help``.
    choices : tuple of str, optional
        The allowed values of a text option.
    low, high : float, optional
        Bounds of a number; ``low_open``/``high_open`` exclude the bound itself.
    kind : {"int", "float", "str", "bool", "pair", "array"}, optional
        Inferred from ``default`` unless it is None.
    nullable : bool
        None is allowed (and means "choose for me").
    shown : bool
        The Blender panel shows it (and keeps it in the .blend).
    label : str, optional
        The panel's label (default: the name in title case).
    """
    if kind is None:
        kind = {bool: "bool", int: "int", float: "float", str: "str"}[type(default)]
    meta = dict(help=help, choices=choices, low=low, high=high, low_open=low_open, high_open=high_open, kind=kind,
                nullable=nullable or default is None, shown=shown, label=label)
    if kind == "array":
        return field(default=default, metadata=meta, compare=False, repr=False)
    return field(default=default, metadata=meta)


def _allowed(meta: dict) -> str:
    """The allowed values in words, for messages and help."""
    if meta["choices"]:
        text = "one of " + ", ".join(repr(c) for c in meta["choices"])
    elif meta["kind"] in ("int", "float"):
        what = "an integer" if meta["kind"] == "int" else "a number"
        lo, hi = meta["low"], meta["high"]
        if lo is not None and hi is not None:
            text = f"{what} in {'(' if meta['low_open'] else '['}{lo:g}, {hi:g}{')' if meta['high_open'] else ']'}"
        elif lo is not None:
            text = f"{what} {'>' if meta['low_open'] else '>='} {lo:g}"
        elif hi is not None:
            text = f"{what} {'<' if meta['high_open'] else '<='} {hi:g}"
        else:
            text = what
    elif meta["kind"] == "bool":
        text = "True or False"
    elif meta["kind"] == "pair":
        text = "two different view indices"
    elif meta["kind"] == "array":
        text = "an array"
    else:
        text = "text"
    return text + (" or None" if meta["nullable"] else "")


def _checked(owner: str, name: str, meta: dict, value):
    """``value`` cast to the option's type, or InputError naming the option and what it allows."""
    def refuse():
        raise InputError(f"{owner} option {name} must be {_allowed(meta)}, got {value!r}")

    if value is None:
        if not meta["nullable"]:
            refuse()
        return None
    kind = meta["kind"]
    if kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            refuse()
        return bool(value)
    if kind == "str":
        if not isinstance(value, str) or (meta["choices"] and value not in meta["choices"]):
            refuse()
        return value
    if kind == "pair":
        try:
            pair = tuple(int(v) for v in value)
        except (TypeError, ValueError):
            refuse()
        if len(pair) != 2 or pair[0] == pair[1] or min(pair) < 0 or any(
                isinstance(v, bool) or float(v) != int(v) for v in value):
            refuse()
        return pair
    if kind == "array":
        return value
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        refuse()
    if kind == "int":
        if float(value) != int(value):
            refuse()
        value = int(value)
    else:
        value = float(value)
        if not np.isfinite(value):
            refuse()
    lo, hi = meta["low"], meta["high"]
    if lo is not None and (value < lo or (meta["low_open"] and value == lo)):
        refuse()
    if hi is not None and (value > hi or (meta["high_open"] and value == hi)):
        refuse()
    return value


@dataclass(frozen=True)
class MethodOptions:
    """Base of every method's frozen ``Options``: each field is checked and cast on construction,
    so an Options that exists is valid. A subclass adds cross-field rules in :meth:`_check`."""

    method_name: ClassVar[str] = "method"

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if "kind" not in f.metadata:
                continue
            object.__setattr__(self, f.name, _checked(self.method_name, f.name, f.metadata, getattr(self, f.name)))
        self._check()

    def _check(self) -> None:
        """Rules that join several fields (none by default)."""

    @classmethod
    def specs(cls) -> list[tuple[str, Any, dict]]:
        """(name, default, metadata) of every option, in declaration order."""
        return [(f.name, f.default, dict(f.metadata)) for f in dataclasses.fields(cls) if "kind" in f.metadata]

    @classmethod
    def from_dict(cls, values: dict):
        """Options from keyword values, refusing names this method does not have."""
        known = [name for name, _, _ in cls.specs()]
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise InputError(f"unknown option(s) for {cls.method_name}: {', '.join(unknown)}; "
                             f"known: {', '.join(known) or 'none'}")
        return cls(**values)

    def changed(self) -> dict:
        """The options that differ from their defaults (for reports)."""
        out = {}
        for name, default, meta in self.specs():
            value = getattr(self, name)
            if meta["kind"] != "array" and value != default:
                out[name] = list(value) if isinstance(value, tuple) else value
        return out


def allowed_values(meta: dict) -> str:
    """What an option allows, in words (for help texts)."""
    return _allowed(meta)




# ---------------------------------------------------------------- command lines


def flag_name(method: str, name: str) -> str:
    """The command-line flag of a method's option: ``--space-carving-threshold``."""
    return "--" + f"{method}_{name}".replace("_", "-")


def _parse_value(meta: dict):
    kind = meta["kind"]

    def parse(text: str):
        if meta["nullable"] and text.strip().lower() == "none":
            return None
        if kind == "bool":
            low = text.strip().lower()
            if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise ValueError(text)
            return low in ("true", "1", "yes", "on")
        if kind == "int":
            return int(text)
        if kind == "float":
            return float(text)
        if kind == "pair":
            return tuple(part.strip() for part in text.split(","))
        return text

    parse.__name__ = kind  # argparse names the type in its error message
    return parse


def add_option_flags(parser, methods: dict) -> None:
    """A flag for every option of every method (none for arrays), each defaulting to "not given"."""
    for name, m in methods.items():
        group = parser.add_argument_group(f"{name} options")
        for option_name, default, meta in m.Options.specs():
            if meta["kind"] == "array":
                continue
            shown = "none" if default is None else (",".join(map(str, default)) if isinstance(default, tuple)
                                                    else default)
            group.add_argument(flag_name(name, option_name), dest=f"{name}__{option_name}", default=None,
                               type=_parse_value(meta), choices=meta["choices"], metavar=meta["kind"].upper()
                               if not meta["choices"] else None,
                               help=f"{meta['help']}; {_allowed(meta)} (default {shown})")


def options_given(args, method: str, specs) -> dict:
    """The options of ``method`` given on a command line parsed with :func:`add_option_flags`."""
    out = {}
    for option_name, _, meta in specs:
        value = getattr(args, f"{method}__{option_name}", None)
        if value is not None:
            out[option_name] = value
    return out
