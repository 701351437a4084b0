"""Hyperparameters declared once: each config field carries its flag, help, bounds and role.

A config is a frozen dataclass whose fields are ``param(default, ...)``; from
the declarations come the CLI flag of each field (``flag``), the one
validation of single fields (``check``: finite floats, bounds, LOW < HIGH
pairs, non-empty widths), what may change on resume (``resumable``), and what
a sweep may trace per setting or must treat as a shape (``traced_fields``,
``identity_fields``).  ``mjx_biped.cli.args.add_arguments`` builds the
parser from them.  Rules across fields stay in each class's ``validate``.

Types: ``int`` (int32 in the compiled programs: at most ``INT32_MAX`` unless
``high`` says otherwise), ``float`` (finite), ``float | None``, ``bool``,
``str``, ``tuple[float, float]`` (an interval: LOW < HIGH, each bounded) and
``tuple[int, ...]`` (widths: at least one, each bounded).
"""

from __future__ import annotations

import dataclasses
import math
import typing

INT32_MAX = 2 ** 31 - 1


class ConfigError(ValueError):
    """A run cannot start as asked; the message says what to change."""


@dataclasses.dataclass(frozen=True)
class Param:
    """What is declared of one field besides its default (see ``param``)."""

    help: str
    symbol: str | None = None
    flag: str | None = None
    group: str = "run"
    traced: bool = False
    resumable: bool = False
    identity: bool = True
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    note: str | None = None
    metavar: str | None = None
    choices: tuple[str, ...] | None = None


def param(default, *, help: str, **declared) -> dataclasses.Field:
    """A config field with its default and its declaration.

    Args:
      default: the default value (a paper value where the paper gives one).
      help: what the field is, for ``--help`` (the symbol and default are added).
      symbol: the paper's symbol (T, DeltaT, K, α, …), shown in help and errors.
      flag: the CLI flag, where it is not ``--field-name``.
      group: the ``--help`` section (a key of the CLI's section titles).
      traced: made per setting (traced settings, chain keys or state values):
        settings differing only in traced fields share one compiled program.
      resumable: may change on ``--resume`` (it does not change the result).
      identity: changes a chain's trajectory (a sweep's setting identity).
      low, high, low_open, high_open: bounds of the value (each element of a
        pair or widths); closed unless ``*_open``.
      note: said after the bound in an error, e.g. "0 = never reheat".
      metavar: the value's name in ``--help``.
      choices: the values a ``str`` field may take (``--help`` lists them).
    """
    return dataclasses.field(default=default, metadata={"param": Param(help=help, **declared)})


def declaration(cls, name: str) -> Param:
    """The ``Param`` of field ``name`` of config class ``cls``."""
    return cls.__dataclass_fields__[name].metadata["param"]


def like(cls, name: str, default, **changes) -> dataclasses.Field:
    """A field declared as ``cls``'s field ``name`` (rules, symbol, flag), with its own default and ``changes``."""
    return param(default, **{**dataclasses.asdict(declaration(cls, name)), **changes})


def declarations(cls) -> dict[str, tuple[Param, typing.Any]]:
    """``name -> (Param, type)`` of every field of ``cls``, in declaration order."""
    hints = typing.get_type_hints(cls)
    return {f.name: (f.metadata["param"], hints[f.name]) for f in dataclasses.fields(cls)}


def flag(cls, name: str) -> str:
    """The CLI flag of field ``name`` of ``cls``."""
    return declaration(cls, name).flag or "--" + name.replace("_", "-")


def traced_fields(cls) -> frozenset[str]:
    """Fields made per setting: settings differing only in these share one compiled program."""
    return frozenset(n for n, (p, _) in declarations(cls).items() if p.traced)


def identity_fields(cls) -> frozenset[str]:
    """Fields that change a chain's trajectory (not how long it runs, how it is chunked, what counts as converged)."""
    return frozenset(n for n, (p, _) in declarations(cls).items() if p.identity)


def resumable(cls) -> frozenset[str]:
    """Fields that may change on ``--resume``: neither changes the result."""
    return frozenset(n for n, (p, _) in declarations(cls).items() if p.resumable)


def show(value) -> str:
    """A value as the CLI writes it: ``-2.0,2.0`` for a tuple, ``%g`` for a float."""
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return f"{value:g}" if isinstance(value, float) else str(value)


def kind(tp) -> str:
    """``int``, ``float``, ``bool``, ``str``, ``pair`` or ``widths`` of a field's annotation."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple:
        return "widths" if args[1:] == (Ellipsis,) else "pair"
    if args:  # X | None
        return next(a for a in args if a is not type(None)).__name__
    return tp.__name__


def _bounds(p: Param, integer: bool) -> str:
    """The bounds of ``p`` in words: "in (0, 1]", ">= 0", "a positive integer (at most …)"."""
    low, high = p.low, INT32_MAX if integer and p.high is None else p.high
    if integer and low == 1 and high == INT32_MAX:
        return f"a positive integer (at most {INT32_MAX})"
    fmt = lambda x: show(int(x) if integer else float(x))
    if low is not None and high is not None:
        return f"in {'(' if p.low_open else '['}{fmt(low)}, {fmt(high)}{')' if p.high_open else ']'}"
    if low is not None:
        return f"{'>' if p.low_open else '>='} {fmt(low)}"
    return f"{'<' if p.high_open else '<='} {fmt(high)}" if high is not None else ""


def _within(p: Param, integer: bool, x) -> bool:
    high = INT32_MAX if integer and p.high is None else p.high
    return ((p.low is None or (x > p.low if p.low_open else x >= p.low))
            and (high is None or (x < high if p.high_open else x <= high)))


def _problem(p: Param, k: str, value) -> str | None:
    """What is wrong with one field's ``value`` (None: nothing)."""
    if k == "str" and p.choices is not None and value not in p.choices:
        return f"must be one of {', '.join(p.choices)}, got {value!r}"
    if value is None or k in ("bool", "str"):
        return None
    integer = k in ("int", "widths")
    items = value if isinstance(value, tuple) else (value,)
    if not integer and not all(math.isfinite(x) for x in items):
        return f"must be finite, got {show(value) if isinstance(value, tuple) else value}"
    if k == "pair" and not items[0] < items[1]:
        return f"needs low < high, got [{items[0]}, {items[1]}]"
    if k == "widths" and (not items or not all(_within(p, True, x) for x in items)):
        return f"needs at least one width, each {_bounds(p, True)}, got {list(value)}"
    if not all(_within(p, integer, x) for x in items):
        note = f" ({p.note})" if p.note else ""
        return f"must be {_bounds(p, integer)}{note}, got {value}"
    return None


def check(config) -> None:
    """Raises ``ConfigError`` with a one-line message naming the first field that breaks its declaration."""
    cls = type(config)
    for name, (p, tp) in declarations(cls).items():
        problem = _problem(p, kind(tp), getattr(config, name))
        if problem:
            shown = flag(cls, name)
            symbol = f" ({p.symbol})" if p.symbol and p.symbol != shown.lstrip("-") else ""
            raise ConfigError(f"{shown}{symbol} {problem}")
