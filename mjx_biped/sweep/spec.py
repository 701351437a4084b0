"""Sweep files: the TOML spec of a hyperparameter sweep, parsed and validated into a ``Sweep``.

A sweep file (TOML, read with ``tomllib``) describes a set of settings, each a
``training.RunConfig`` (``task = "offline"``) or an ``OnlineConfig``
(``task = "online"``); every key below that is not a sweep key is a field of
that class, so any field is sweepable.  Without ``task`` the kind is read from
the keys (a field only ``OnlineConfig`` has makes it online); a file mixing
offline-only and online-only fields is refused::

    task = "offline"            # offline: the 50-posture frontal leg raise; online: Algorithms 3-5 in physics
    out = "results/paper"       # output directory (relative to the working directory)
    epochs = 1000               # any RunConfig field at the top level: fixed for all settings
    chains = 64                 # seeds (independent chains) per setting
    baseline = "greedy"         # the label every other setting is compared against (optional)
    heatmap = ["t0", "delta_epoch"]  # two [grid] keys for the heat map (optional)
    thresholds = [0.05]         # extra convergence thresholds for REPORT.md (optional)
    group_chains = 64           # the most settings × chains in one compiled call (default 64)

    [grid]                      # Cartesian product, keys in this order (first varies slowest)
    t0 = [0.001, 1000.0]        # T
    delta_epoch = [0, 100]      # DeltaEpoch (0 = never reheat)

    [[setting]]                 # one more setting (fields over the top-level ones)
    label = "greedy"
    greedy = true

Each setting anneals with ``RunConfig.seed`` replaced by ``run_seed(config)``,
a hash of the seed and the setting's identity, so its chains do not depend on
which group it landed in or where, and any row can be rerun alone with
``python -m mjx_biped.anneal --seed <run_seed> ...``.

An online setting is one *condition*: all its ``chains`` robots carry both its
``tilt_deg`` and its ``added_mass`` (the online CLI's clean / tilted / loaded
groups are three settings of a sweep); ``mjx_biped.sweep.online`` runs them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import pathlib
import tomllib
import types
import typing
from typing import Any

from mjx_biped.runs import fields
from mjx_biped.tasks.offline import training
from mjx_biped.tasks.online.config import OnlineConfig


@dataclasses.dataclass(frozen=True)
class Kind:
    """What a sweep of one config class knows of it, all from the fields' declarations (``runs.fields``).

    Attributes:
      task: the sweep file's ``task``.
      cls: the config class (``RunConfig`` or ``OnlineConfig``).
      default: its default instance.
      fields: field name -> type hint.
      dynamic: fields that only enter the traced settings, the keys or the
        state's values, made per setting: settings differing in nothing else
        share one compiled program (declared ``traced``).  Every other field
        is a static shape.
      not_identity: fields that do not change a trajectory (how long, how it
        is chunked, what counts as converged).
    """

    task: str
    cls: type
    default: Any
    fields: dict
    dynamic: frozenset
    not_identity: frozenset

    @classmethod
    def of(cls, task: str, config_cls: type) -> Kind:
        hints = typing.get_type_hints(config_cls)
        return cls(task=task, cls=config_cls, default=config_cls(), fields=hints,
                   dynamic=fields.traced_fields(config_cls),
                   not_identity=frozenset(hints) - fields.identity_fields(config_cls))


KINDS = {"offline": Kind.of("offline", training.RunConfig), "online": Kind.of("online", OnlineConfig)}
TASKS = tuple(KINDS)


def kind_of(config) -> Kind:
    """The ``Kind`` of a config instance."""
    return next(k for k in KINDS.values() if isinstance(config, k.cls))

SWEEP_KEYS = {"description": str, "claim": str, "task": str, "out": str, "baseline": str, "heatmap": list,
              "thresholds": list, "group_chains": int, "lanes": int, "grid": dict, "setting": list}


class SweepError(training.ConfigError):
    """A sweep file or directory cannot be used; the one-line message names the key."""


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A parsed, validated sweep.

    Attributes:
      source: where it was read from (for messages).
      text: the file's text (copied into the sweep directory).
      out: the sweep directory.
      configs: one config (``kind.cls``) per setting, in file order (grid, then [[setting]]).
      labels: one unique label per setting.
      grid: the [grid] keys and their values, in file order.
      n_grid: how many leading settings come from the grid.
      baseline: index of the baseline setting, or None.
      heatmap: two grid keys, or None.
      thresholds: extra convergence thresholds for REPORT.md.
      group_chains: the most settings × chains packed into one call.
      lanes: online: robots stepped at once within a group, a finished robot's
        lane taking the group's next robot (``online.Lanes``); None: all at once.
      description: free text for the report.
      claim: a claim that each setting converges faster than the baseline
        (REPORT.md opens with its verdict).
      task: ``offline`` or ``online`` (``KINDS``).
    """

    source: str
    text: str
    out: pathlib.Path
    configs: tuple[Any, ...]
    labels: tuple[str, ...]
    grid: tuple[tuple[str, tuple], ...]
    n_grid: int
    baseline: int | None = None
    heatmap: tuple[str, str] | None = None
    thresholds: tuple[float, ...] = ()
    group_chains: int = 64
    lanes: int | None = None
    description: str = ""
    claim: str = ""
    task: str = "offline"

    @property
    def name(self) -> str:
        return self.out.name

    @property
    def kind(self) -> Kind:
        return KINDS[self.task]


# ---------------------------------------------------------------- values


def _describe(hint) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_describe(a) for a in args if a is not type(None))
    if origin is typing.Literal:
        return "one of " + ", ".join(map(repr, args))
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0]).removeprefix('a ').removeprefix('an ')}s"
        return f"a list of {len(args)} {_describe(args[0]).removeprefix('a ').removeprefix('an ')}s"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(hint, str(hint))


def _coerce(value: Any, hint, where: str) -> Any:
    """``value`` from TOML as the field type ``hint``, or a SweepError naming ``where``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        for option in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, option, where)
            except SweepError:
                pass
    elif origin is typing.Literal:
        if value in args and not isinstance(value, bool):
            return value
    elif origin is tuple and isinstance(value, list):
        item_hints = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(item_hints) == len(value):
            return tuple(_coerce(v, h, where) for v, h in zip(value, item_hints))
    elif hint is bool and isinstance(value, bool):
        return value
    elif hint is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    elif hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    elif hint is str and isinstance(value, str):
        return value
    raise SweepError(f"{where}: expected {_describe(hint)}, got {value!r}")


def _fields(kind: Kind, table: dict, where: str, skip: tuple[str, ...] = ()) -> dict:
    """The config fields of a TOML table, typed; unknown keys (and the other kind's fields) are errors."""
    out = {}
    for key, value in table.items():
        if key in skip:
            continue
        if key not in kind.fields:
            other = next((k for k in KINDS.values() if key in k.fields), None)
            if other is not None:
                raise SweepError(f"{where}{key}: a field of {other.task} sweeps, not of this {kind.task} sweep "
                                 f"(a sweep is one kind: task = {kind.task!r})")
            raise SweepError(f"{where}{key}: unknown key (sweep keys: {', '.join(SWEEP_KEYS)}; "
                             f"{kind.cls.__name__} fields: {', '.join(kind.fields)})")
        out[key] = _coerce(value, kind.fields[key], where + key)
    return out


def _checked(config, where: str):
    try:
        config.validate()
    except training.ConfigError as err:
        raise SweepError(f"{where}: {err}") from None
    return config


def show(value) -> str:
    """A field value as labels and tables write it: ``true``, ``0.001``, ``[20,10]``."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return "[" + ",".join(map(show, value)) + "]"
    return str(value)


# ---------------------------------------------------------------- parsing


def _field_keys(data: dict):
    """``(where, key)`` of every config-field key of the file: top level, [grid], [[setting]]."""
    yield from (("", k) for k in data if k not in SWEEP_KEYS)
    grid = data.get("grid")
    yield from (("grid.", k) for k in (grid if isinstance(grid, dict) else {}))
    settings = data.get("setting")
    for i, table in enumerate(settings if isinstance(settings, list) else [], 1):
        yield from ((f"setting[{i}].", k) for k in (table if isinstance(table, dict) else {}) if k != "label")


def _task(data: dict, where: str) -> str:
    """The sweep's kind: its ``task``, or read from the keys; a file mixing offline-only and online-only fields is refused."""
    task = data.get("task")
    if task is not None:
        if not isinstance(task, str) or task not in KINDS:
            raise SweepError(f"{where}task: unknown task {task!r} (known: {', '.join(TASKS)})")
        return task
    keys = list(_field_keys(data))
    only = {t: [at + k for at, k in keys if k in kind.fields and not any(k in o.fields for o in KINDS.values()
                                                                        if o is not kind)]
            for t, kind in KINDS.items()}
    if only["offline"] and only["online"]:
        raise SweepError(f"{where}{only['online'][0]}: an online field in a sweep that also sets the offline field "
                         f"{only['offline'][0]} (a sweep is one kind: set task = \"offline\" or \"online\")")
    return "online" if only["online"] else "offline"


def _base(data: dict, kind: Kind, where: str):
    """The top level: sweep keys of the right type, and the fixed fields as a valid config of ``kind``."""
    for key, value in data.items():
        if key in SWEEP_KEYS:
            if not isinstance(value, SWEEP_KEYS[key]) or isinstance(value, bool):
                shape = {dict: "a table", list: "a list"}.get(SWEEP_KEYS[key], _describe(SWEEP_KEYS[key]))
                raise SweepError(f"{where}{key}: expected {shape}, got {value!r}")
        elif key not in kind.fields:
            _fields(kind, {key: value}, where)
    fixed = _fields(kind, {k: v for k, v in data.items() if k not in SWEEP_KEYS}, where)
    for key, value in fixed.items():
        _checked(kind.cls(**{key: value}), f"{where}{key} = {show(value)}")
    return _checked(kind.cls(**fixed), f"{where}top-level fields")


def _grid(data: dict, kind: Kind, base, where: str) -> tuple[tuple[str, tuple], ...]:
    """The [grid] keys and their typed values, each value valid over ``base``."""
    grid_table = data.get("grid")
    if grid_table is None and not data.get("setting", []):
        raise SweepError(f"{where}grid: missing (give a [grid] table or [[setting]] tables)")
    if grid_table is not None and not grid_table:
        raise SweepError(f"{where}grid: empty (it needs at least one key with a list of values)")
    grid = []
    for key, values in (grid_table or {}).items():
        if key not in kind.fields:
            _fields(kind, {key: values}, where + "grid.")
        if not isinstance(values, list):
            raise SweepError(f"{where}grid.{key}: expected a list of values, got {values!r}")
        if not values:
            raise SweepError(f"{where}grid.{key}: empty list of values")
        typed = tuple(_coerce(v, kind.fields[key], f"{where}grid.{key}") for v in values)
        if len(set(typed)) != len(typed):
            raise SweepError(f"{where}grid.{key}: repeated values {list(values)}")
        for v in typed:
            _checked(dataclasses.replace(base, **{key: v}), f"{where}grid.{key} = {show(v)}")
        grid.append((key, typed))
    return tuple(grid)


def _settings(data: dict, kind: Kind, base, grid, where: str) -> tuple[list, list, int]:
    """The settings' configs and labels (the grid's product, then each [[setting]]), and how many are the grid's."""
    configs, labels = [], []
    for combo in itertools.product(*(values for _, values in grid)) if grid else ():
        assignment = dict(zip((k for k, _ in grid), combo))
        label = " ".join(f"{k}={show(v)}" for k, v in assignment.items())
        configs.append(_checked(dataclasses.replace(base, **assignment), f"{where}grid setting {label}"))
        labels.append(label)
    n_grid = len(configs)
    for i, table in enumerate(data.get("setting", []), 1):
        at = f"{where}setting[{i}]."
        if not isinstance(table, dict):
            raise SweepError(f"{at[:-1]}: expected a table ([[setting]]), got {table!r}")
        label = table.get("label")
        if label is not None and not isinstance(label, str):
            raise SweepError(f"{at}label: expected a string, got {label!r}")
        overrides = _fields(kind, table, at, skip=("label",))
        labels.append(label or (" ".join(f"{k}={show(v)}" for k, v in overrides.items()) or f"setting {i}"))
        configs.append(_checked(dataclasses.replace(base, **overrides), at[:-1]))
    for i, label in enumerate(labels):
        if labels.index(label) != i:
            raise SweepError(f"{where}setting label {label!r} is used twice")
    seen = {}
    for label, config in zip(labels, configs):
        if config in seen:
            raise SweepError(f"{where}settings {seen[config]!r} and {label!r} are the same configuration")
        seen[config] = label
    return configs, labels, n_grid


def parse(data: dict, source: str = "sweep", text: str = "") -> Sweep:
    """Builds a ``Sweep`` from a parsed TOML document; raises ``SweepError`` naming the bad key."""
    where = f"{source}: "
    task = _task(data, where)
    kind = KINDS[task]
    base = _base(data, kind, where)
    grid = _grid(data, kind, base, where)
    configs, labels, n_grid = _settings(data, kind, base, grid, where)
    baseline = data.get("baseline")
    if "claim" in data and baseline is None:
        raise SweepError(f"{where}claim: needs a baseline to compare against")
    if baseline is not None and baseline not in labels:
        raise SweepError(f"{where}baseline: no setting is labelled {baseline!r} (labels: {', '.join(map(repr, labels))})")
    heatmap = data.get("heatmap")
    if heatmap is not None:
        keys = [k for k, _ in grid]
        if not all(isinstance(h, str) for h in heatmap) or len(heatmap) != 2 or len(set(heatmap)) != 2 or not all(h in keys for h in heatmap):
            raise SweepError(f"{where}heatmap: expected two different [grid] keys (of {keys}), got {heatmap!r}")
    thresholds = tuple(_coerce(t, float, f"{where}thresholds") for t in data.get("thresholds", []))
    if not all(math.isfinite(t) for t in thresholds):
        raise SweepError(f"{where}thresholds: must be finite numbers, got {list(thresholds)}")
    group_chains = data.get("group_chains", 64)
    if group_chains < 1:
        raise SweepError(f"{where}group_chains: must be a positive integer, got {group_chains}")
    lanes = data.get("lanes")
    if lanes is not None and task != "online":
        raise SweepError(f"{where}lanes: only online sweeps step robots in lanes (task = \"online\")")
    if lanes is not None and lanes < 1:
        raise SweepError(f"{where}lanes: must be a positive integer, got {lanes}")
    return Sweep(source=source, text=text, out=pathlib.Path(data.get("out", f"results/{pathlib.Path(source).stem}")),
                 configs=tuple(configs), labels=tuple(labels), grid=grid, n_grid=n_grid,
                 baseline=None if baseline is None else labels.index(baseline),
                 heatmap=None if heatmap is None else tuple(heatmap), thresholds=thresholds,
                 group_chains=group_chains, lanes=lanes, description=data.get("description", ""), claim=data.get("claim", ""),
                 task=task)


def load(path: str | pathlib.Path) -> Sweep:
    """Reads and validates a sweep file; raises ``SweepError`` with a one-line message."""
    path = pathlib.Path(path)
    try:
        text = path.read_text()
        data = tomllib.loads(text)
    except OSError as err:
        raise SweepError(f"{path}: cannot read ({err.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise SweepError(f"{path}: not valid TOML ({err})") from None
    return parse(data, str(path), text)


# ---------------------------------------------------------------- identity


def canonical(value) -> str:
    """``value`` as canonical JSON (sorted keys, no spaces): what the digests hash."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def digest(value, n: int = 16) -> str:
    """The first ``n`` hex digits of the SHA-256 of ``canonical(value)``."""
    return hashlib.sha256(canonical(value).encode()).hexdigest()[:n]


def run_seed(config) -> int:
    """The seed a setting anneals with: a hash of ``config.seed`` and the setting's identity.

    The identity is every field that changes a chain's trajectory and differs
    from its default (so a field added later with a default changes nothing).
    Chains, epochs, chunking and the convergence threshold are left out: the
    first chains and epochs of a larger sweep are those of a smaller one.
    """
    kind = kind_of(config)
    identity = {k: v for k, v in dataclasses.asdict(config).items()
                if k not in kind.not_identity and v != getattr(kind.default, k)}
    return int(digest({"seed": config.seed, "setting": identity}, 8), 16)
