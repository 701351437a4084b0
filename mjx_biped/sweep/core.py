"""Hyperparameter sweeps of offline SA training (Algorithm 2 on the Section 4.1 task).

A sweep file (TOML, read with ``tomllib``) describes a set of settings, each a
``training.RunConfig``; every key below that is not a sweep key is a
``RunConfig`` field, so any field is sweepable::

    task = "offline"            # the 50-posture frontal leg raise (the only task so far)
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

Settings that share their static shapes (network, K, proposal kind, chains,
epochs, chunk length) are packed along the engine's settings axis S and run
as one compiled program, in groups of at most ``group_chains`` chains, one
group after another (the engine is fastest at ~32 chains per device).  Each
setting anneals with ``RunConfig.seed`` replaced by ``run_seed(config)``, a
hash of the seed and the setting's identity, so its chains do not depend on
which group it landed in or where, and any row can be rerun alone with
``python -m mjx_biped.anneal --seed <run_seed> ...``.

The sweep directory holds ``sweep.toml`` (the file's text), ``groups/<id>.npz``
(each finished group, written atomically: a restarted sweep recomputes none of
them), and, once all are done, ``curves.npz``, ``summary.csv``, the figures and
``REPORT.md``; ``done.json`` marks a sweep whose outputs are up to date.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import io
import itertools
import json
import math
import os
import pathlib
import time
import tomllib
import types
import typing
import zipfile
from typing import Any, Callable, NamedTuple

import numpy as np

from mjx_biped.tasks.offline import training

DEFAULT = training.RunConfig()
FIELDS = typing.get_type_hints(training.RunConfig)
# Fields that only enter the traced settings (sa.Settings), the chain keys or the
# state's values, each made per setting: settings differing in nothing else share
# one compiled program.  Any other field, including ones added later, is treated
# as a static shape.  (t0_acceptance … ladder_top: the automatic T0 and the
# replica-exchange ladder of issue 4, where RunConfig has them.)
DYNAMIC = frozenset({"seed", "t0", "delta_t", "temp_var", "delta_epoch", "t_reheat", "limits_w", "limits_v",
                     "alpha", "beta", "greedy", "target_energy", "t0_acceptance", "t0_samples", "t0_pilots",
                     "ladder_top"}) & set(FIELDS)
# Fields that do not change a chain's trajectory (how long, how it is cut into chunks, what counts as converged).
NOT_IDENTITY = frozenset({"seed", "chains", "epochs", "chunk_epochs", "checkpoint_every", "target_energy"})
TASKS = ("offline",)
SWEEP_KEYS = {"description": str, "claim": str, "task": str, "out": str, "baseline": str, "heatmap": list,
              "thresholds": list, "group_chains": int, "grid": dict, "setting": list}
OUTPUTS = ("curves.npz", "summary.csv", "energy_by_epoch.png", "epochs_to_converge.png", "REPORT.md")
PROG = "python -m mjx_biped.sweep"


class SweepError(training.ConfigError):
    """A sweep file or directory cannot be used; the one-line message names the key."""


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A parsed, validated sweep.

    Attributes:
      source: where it was read from (for messages).
      text: the file's text (copied into the sweep directory).
      out: the sweep directory.
      configs: one ``RunConfig`` per setting, in file order (grid, then [[setting]]).
      labels: one unique label per setting.
      grid: the [grid] keys and their values, in file order.
      n_grid: how many leading settings come from the grid.
      baseline: index of the baseline setting, or None.
      heatmap: two grid keys, or None.
      thresholds: extra convergence thresholds for REPORT.md.
      group_chains: the most settings × chains packed into one call.
      description: free text for the report.
      claim: a claim that each setting converges faster than the baseline
        (REPORT.md opens with its verdict).
    """

    source: str
    text: str
    out: pathlib.Path
    configs: tuple[training.RunConfig, ...]
    labels: tuple[str, ...]
    grid: tuple[tuple[str, tuple], ...]
    n_grid: int
    baseline: int | None = None
    heatmap: tuple[str, str] | None = None
    thresholds: tuple[float, ...] = ()
    group_chains: int = 64
    description: str = ""
    claim: str = ""

    @property
    def name(self) -> str:
        return self.out.name


# ---------------------------------------------------------------- parsing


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


def _fields(table: dict, where: str, skip: tuple[str, ...] = ()) -> dict:
    """The RunConfig fields of a TOML table, typed; unknown keys are errors."""
    out = {}
    for key, value in table.items():
        if key in skip:
            continue
        if key not in FIELDS:
            raise SweepError(f"{where}{key}: unknown key (sweep keys: {', '.join(SWEEP_KEYS)}; "
                             f"RunConfig fields: {', '.join(FIELDS)})")
        out[key] = _coerce(value, FIELDS[key], where + key)
    return out


def _checked(config: training.RunConfig, where: str) -> training.RunConfig:
    try:
        config.validate()
    except training.ConfigError as err:
        raise SweepError(f"{where}: {err}") from None
    return config


def _show(value) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return "[" + ",".join(map(_show, value)) + "]"
    return str(value)


def parse(data: dict, source: str = "sweep", text: str = "") -> Sweep:
    """Builds a ``Sweep`` from a parsed TOML document; raises ``SweepError`` naming the bad key."""
    where = f"{source}: "
    for key, value in data.items():
        if key in SWEEP_KEYS:
            if not isinstance(value, SWEEP_KEYS[key]) or isinstance(value, bool):
                shape = {dict: "a table", list: "a list"}.get(SWEEP_KEYS[key], _describe(SWEEP_KEYS[key]))
                raise SweepError(f"{where}{key}: expected {shape}, got {value!r}")
        elif key not in FIELDS:
            _fields({key: value}, where)
    task = data.get("task", "offline")
    if task not in TASKS:
        raise SweepError(f"{where}task: unknown task {task!r} (known: {', '.join(TASKS)})")
    fixed = _fields({k: v for k, v in data.items() if k not in SWEEP_KEYS}, where)
    for key, value in fixed.items():
        _checked(training.RunConfig(**{key: value}), f"{where}{key} = {_show(value)}")
    base = _checked(training.RunConfig(**fixed), f"{where}top-level fields")

    grid_table = data.get("grid")
    settings_tables = data.get("setting", [])
    if grid_table is None and not settings_tables:
        raise SweepError(f"{where}grid: missing (give a [grid] table or [[setting]] tables)")
    if grid_table is not None and not grid_table:
        raise SweepError(f"{where}grid: empty (it needs at least one key with a list of values)")
    grid = []
    for key, values in (grid_table or {}).items():
        if key not in FIELDS:
            _fields({key: values}, where + "grid.")
        if not isinstance(values, list):
            raise SweepError(f"{where}grid.{key}: expected a list of values, got {values!r}")
        if not values:
            raise SweepError(f"{where}grid.{key}: empty list of values")
        typed = tuple(_coerce(v, FIELDS[key], f"{where}grid.{key}") for v in values)
        if len(set(typed)) != len(typed):
            raise SweepError(f"{where}grid.{key}: repeated values {list(values)}")
        for v in typed:
            _checked(dataclasses.replace(base, **{key: v}), f"{where}grid.{key} = {_show(v)}")
        grid.append((key, typed))

    configs, labels = [], []
    for combo in itertools.product(*(values for _, values in grid)) if grid else ():
        assignment = dict(zip((k for k, _ in grid), combo))
        label = " ".join(f"{k}={_show(v)}" for k, v in assignment.items())
        configs.append(_checked(dataclasses.replace(base, **assignment), f"{where}grid setting {label}"))
        labels.append(label)
    n_grid = len(configs)
    for i, table in enumerate(settings_tables, 1):
        at = f"{where}setting[{i}]."
        if not isinstance(table, dict):
            raise SweepError(f"{at[:-1]}: expected a table ([[setting]]), got {table!r}")
        label = table.get("label")
        if label is not None and not isinstance(label, str):
            raise SweepError(f"{at}label: expected a string, got {label!r}")
        overrides = _fields(table, at, skip=("label",))
        labels.append(label or (" ".join(f"{k}={_show(v)}" for k, v in overrides.items()) or f"setting {i}"))
        configs.append(_checked(dataclasses.replace(base, **overrides), at[:-1]))
    for i, label in enumerate(labels):
        if labels.index(label) != i:
            raise SweepError(f"{where}setting label {label!r} is used twice")
    seen = {}
    for label, config in zip(labels, configs):
        if config in seen:
            raise SweepError(f"{where}settings {seen[config]!r} and {label!r} are the same configuration")
        seen[config] = label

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
    return Sweep(source=source, text=text, out=pathlib.Path(data.get("out", f"results/{pathlib.Path(source).stem}")),
                 configs=tuple(configs), labels=tuple(labels), grid=tuple(grid), n_grid=n_grid,
                 baseline=None if baseline is None else labels.index(baseline),
                 heatmap=None if heatmap is None else tuple(heatmap), thresholds=thresholds,
                 group_chains=group_chains, description=data.get("description", ""), claim=data.get("claim", ""))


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


# ---------------------------------------------------------------- plan


def _canonical(value) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def _digest(value, n: int = 16) -> str:
    return hashlib.sha256(_canonical(value).encode()).hexdigest()[:n]


def run_seed(config: training.RunConfig) -> int:
    """The seed a setting anneals with: a hash of ``config.seed`` and the setting's identity.

    The identity is every field that changes a chain's trajectory and differs
    from its default (so a field added later with a default changes nothing).
    Chains, epochs, chunking and the convergence threshold are left out: the
    first chains and epochs of a larger sweep are those of a smaller one.
    """
    identity = {k: v for k, v in dataclasses.asdict(config).items()
                if k not in NOT_IDENTITY and v != getattr(DEFAULT, k)}
    return int(_digest({"seed": config.seed, "setting": identity}, 8), 16)


def static_config(config: training.RunConfig) -> training.RunConfig:
    """``config`` with its traced fields at their defaults: what fixes the compiled program."""
    return dataclasses.replace(config, **{k: getattr(DEFAULT, k) for k in DYNAMIC})


class Group(NamedTuple):
    """Settings packed along S into one call of one compiled program.

    Attributes:
      id: a hash of the group's configurations (the name of its result file).
      static: the shared static configuration.
      members: indices of its settings in ``Sweep.configs``.
      slots: its settings axis S; a last, smaller group is padded with copies
        of its last member (results dropped) so that it reuses the program.
    """

    id: str
    static: training.RunConfig
    members: tuple[int, ...]
    slots: int


def _runs(sweep: Sweep, members) -> list[training.RunConfig]:
    """The configurations the members actually run: their seed replaced by ``run_seed``."""
    return [dataclasses.replace(sweep.configs[i], seed=run_seed(sweep.configs[i])) for i in members]


def plan(sweep: Sweep) -> tuple[Group, ...]:
    """Groups the settings: same static shapes together, in file order, at most ``group_chains`` chains each.

    Settings of one static shape are split into groups of one size S (the last
    one padded up to it), so that they all share one compiled program.
    """
    by_shape: dict[training.RunConfig, list[int]] = {}
    for i, config in enumerate(sweep.configs):
        by_shape.setdefault(static_config(config), []).append(i)
    groups = []
    for static, members in by_shape.items():
        size = min(len(members), max(1, sweep.group_chains // static.chains))
        for start in range(0, len(members), size):
            chunk = tuple(members[start:start + size])
            ident = {"slots": size, "members": [dataclasses.asdict(c) for c in _runs(sweep, chunk)]}
            groups.append(Group(_digest(ident), static, chunk, size))
    return tuple(groups)


def proposals(sweep: Sweep, group: Group) -> int:
    """Proposals a group evaluates: settings (with padding) × chains × epochs × K."""
    return group.slots * group.static.chains * group.static.epochs * group.static.k


# ---------------------------------------------------------------- files


def atomic_write(path: pathlib.Path, write: Callable[[pathlib.Path], None]) -> None:
    """``write(tmp)`` then ``os.replace(tmp, path)``: a reader sees the old file or the new, never half.

    The temporary file keeps ``path``'s suffix, so writers that infer the
    format from it (numpy, matplotlib) behave as for ``path``.
    """
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_text(path: pathlib.Path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


def _group_file(out: pathlib.Path, group: Group) -> pathlib.Path:
    return out / "groups" / f"{group.id}.npz"


def _members_json(sweep: Sweep, group: Group) -> str:
    return _canonical([dataclasses.asdict(c) for c in _runs(sweep, group.members)])


def _load_group(sweep: Sweep, group: Group) -> dict[str, np.ndarray] | None:
    """A finished group's arrays, or None if it is missing, unreadable or not this group."""
    try:
        with np.load(_group_file(sweep.out, group)) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        return None
    if "members" not in data or str(data["members"]) != _members_json(sweep, group):
        return None
    return data


def _prepare_dir(sweep: Sweep) -> None:
    """Creates the sweep directory, refusing a non-empty folder that is not a sweep directory."""
    out = sweep.out
    if out.exists() and not out.is_dir():
        raise SweepError(f"{out} exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not (out / "sweep.toml").is_file():
        raise SweepError(f"{out} is not empty and is not a sweep directory (no sweep.toml): choose another out")
    (out / "groups").mkdir(parents=True, exist_ok=True)
    _write_text(out / "sweep.toml", sweep.text)


# ---------------------------------------------------------------- execution


@functools.cache
def _engine(static: training.RunConfig):
    """The compiled runner and batched report of a static shape (built once per process)."""
    import jax

    runner, report_fn = training.make_engine(static)
    return runner, jax.jit(jax.vmap(jax.vmap(report_fn, (0, None)), (0, 0)))


def _counts_dtype(k: int):
    return np.uint8 if k < 2 ** 8 else np.uint16 if k < 2 ** 16 else np.int32


def _start(config: training.RunConfig, runner) -> tuple:
    """A setting's settings ``[1]`` and state ``[1, C]`` at epoch 0, made as a single run makes them
    (``training.start``: it resolves an automatic T0)."""
    return training.start(config, runner)


def _exchange(static: training.RunConfig):
    """The replica-exchange swap round of a static shape (``training.make_exchange``), or None."""
    return training.make_exchange(static)


def run_group(sweep: Sweep, group: Group, on_chunk: Callable[[int], None] = lambda n: None) -> dict[str, np.ndarray]:
    """Runs one group to the end; returns its arrays (settings first, ``[S, ...]``).

    Each member's settings and state are made from its own ``RunConfig``
    (seed = ``run_seed``), exactly as a single run makes them; then all are
    stacked along S and run in chunks of ``chunk_epochs`` (ending at each
    replica-exchange round, where the config has one, as ``training.train``
    does).  ``on_chunk(proposals)`` is called after each chunk (the progress bar).
    """
    import jax
    import jax.numpy as jnp

    members = group.members + group.members[-1:] * (group.slots - len(group.members))
    runs = _runs(sweep, members)
    runner, report = _engine(group.static)
    stack = lambda trees: jax.tree.map(lambda *xs: jnp.concatenate(xs, 0), *trees)
    settings, state = (stack(parts) for parts in zip(*(_start(c, runner) for c in runs)))
    static = group.static
    swap = _exchange(static)
    infos, epoch = [], 0
    while epoch < static.epochs:
        n = min(static.chunk_epochs - epoch % static.chunk_epochs, static.epochs - epoch)
        if swap is not None:
            n = min(n, static.exchange_every - epoch % static.exchange_every)
        state, info = runner.run(state, settings, n_epochs=n)
        infos.append(jax.tree.map(np.asarray, info))  # leaves [n, S, C]
        epoch += n
        if swap is not None and epoch % static.exchange_every == 0:
            state = swap(state, settings)[0]
        on_chunk(n * len(runs) * static.chains * static.k)
    real = len(group.members)
    info = jax.tree.map(lambda *xs: np.moveaxis(np.concatenate(xs, 0), 0, 1)[:real], *infos)  # [S, E, C]
    rep = jax.tree.map(lambda x: np.asarray(x)[:real], report(state.best_params, settings.task))
    final = jax.tree.map(lambda x: x[:real], training.host_state(state))
    counts = _counts_dtype(static.k)
    return {
        "members": np.array(_members_json(sweep, group)),
        "energy": info.energy.astype(np.float32), "best_energy": info.best_energy.astype(np.float32),
        "worse": info.worse.astype(counts), "worse_accepted": info.worse_accepted.astype(counts),
        "temperature": info.temperature[:, :, 0].astype(np.float32),
        "converged_epoch": final.converged_epoch.astype(np.int32),
        **{f"final_{k}": np.asarray(v, np.float32) for k, v in rep._asdict().items()},
    }


class Outcome(NamedTuple):
    """What ``run`` did.

    Attributes:
      out: the sweep directory.
      groups: groups in the plan.
      computed: groups computed by this call.
      complete: all groups are done and the outputs written.
      up_to_date: nothing was computed or written (the outputs were current).
      seconds: wall time of this call.
    """

    out: pathlib.Path
    groups: int
    computed: int
    complete: bool
    up_to_date: bool
    seconds: float


def _plan_digest(sweep: Sweep, groups) -> str:
    """What the outputs were made from: the groups, the report's keys, and the analysis code (this module, plots)."""
    code = [hashlib.sha256(pathlib.Path(m).read_bytes()).hexdigest() for m in (__file__, _plots_file())]
    return _digest({"code": code, "groups": [g.id for g in groups], "labels": sweep.labels, "baseline": sweep.baseline,
                    "heatmap": sweep.heatmap, "thresholds": sweep.thresholds, "description": sweep.description,
                    "claim": sweep.claim})


def _plots_file() -> str:
    from mjx_biped.viz import plots

    return plots.__file__


def _is_current(sweep: Sweep, groups) -> bool:
    try:
        done = json.loads((sweep.out / "done.json").read_text())
    except (OSError, ValueError):
        return False
    return done.get("plan") == _plan_digest(sweep, groups) and all((sweep.out / f).is_file() for f in done["outputs"])


def run(sweep: Sweep, progress: bool = True, max_groups: int | None = None,
        log: Callable[[str], None] = lambda s: None) -> Outcome:
    """Runs (or resumes) a sweep into ``sweep.out`` and writes its outputs.

    Finished groups (``groups/<id>.npz``) are loaded, not recomputed; if every
    group is done and ``done.json`` matches the plan, nothing is done at all.

    Args:
      sweep: from ``load``/``parse``.
      progress: a tqdm bar over all the sweep's proposals.
      max_groups: stop after computing this many groups (outputs are written
        only once every group is done); None: run to the end.
      log: receives one-line progress messages.
    """
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    groups = plan(sweep)
    if _is_current(sweep, groups):
        log(f"sweep {sweep.name}: all {len(groups)} groups done and the outputs are up to date in {sweep.out}; nothing to do")
        return Outcome(sweep.out, len(groups), 0, True, True, time.perf_counter() - t_start)
    _prepare_dir(sweep)
    results = {g.id: _load_group(sweep, g) for g in groups}
    todo = [g for g in groups if results[g.id] is None]
    shapes = len({g.static for g in groups})
    log(f"sweep {sweep.name}: {len(sweep.configs)} settings in {len(groups)} groups ({shapes} compiled "
        f"shape{'s' * (shapes > 1)}); {len(groups) - len(todo)} done, {len(todo)} to run -> {sweep.out}")
    computed = 0
    with tqdm(total=sum(proposals(sweep, g) for g in groups), disable=not progress, unit="prop",
              unit_scale=True, desc=f"sweep {sweep.name}", dynamic_ncols=True,
              initial=sum(proposals(sweep, g) for g in groups if results[g.id] is not None)) as bar:
        for g in todo:
            if max_groups is not None and computed >= max_groups:
                log(f"sweep {sweep.name}: stopped after {computed} groups (max_groups); run again to resume")
                return Outcome(sweep.out, len(groups), computed, False, False, time.perf_counter() - t_start)
            bar.set_postfix(group=f"{groups.index(g) + 1}/{len(groups)}", settings=len(g.members))
            data = run_group(sweep, g, bar.update)
            atomic_write(_group_file(sweep.out, g), lambda tmp: np.savez_compressed(tmp, **data))
            results[g.id] = data
            computed += 1
    write_outputs(sweep, groups, results)
    log(f"sweep {sweep.name}: wrote {', '.join(OUTPUTS)} to {sweep.out} ({computed} groups computed, "
        f"{time.perf_counter() - t_start:.0f} s)")
    return Outcome(sweep.out, len(groups), computed, True, False, time.perf_counter() - t_start)


# ---------------------------------------------------------------- statistics


def censored_epochs(converged_epoch: np.ndarray, epochs: int) -> np.ndarray:
    """Epochs to converge with chains that never converged censored at ``epochs + 1``."""
    c = np.asarray(converged_epoch)
    return np.where(c >= 0, c, epochs + 1).astype(float)


def first_epoch_at_most(best_energy: np.ndarray, threshold: float) -> np.ndarray:
    """Per chain, the first epoch (from 1) whose best energy is ≤ ``threshold``; -1 if none.

    Args:
      best_energy: ``[E, C]`` best-so-far energy after each epoch.
    """
    hit = np.asarray(best_energy) <= threshold
    return np.where(hit.any(axis=0), hit.argmax(axis=0) + 1, -1)


def median_interval(x: np.ndarray, n_boot: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the median (fixed seed: the same data give the same interval)."""
    x = np.asarray(x, float)
    rng = np.random.default_rng(seed)
    medians = np.median(x[rng.integers(0, len(x), (n_boot, len(x)))], axis=1)
    lo, hi = np.percentile(medians, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


class Test(NamedTuple):
    """A two-sided Mann–Whitney U test of ``a`` against ``b``, with effect sizes.

    Attributes:
      u: U of ``a`` (pairs with a > b, ties counting ½).
      p: two-sided p-value (asymptotic with tie correction where there are ties); NaN if all values tie.
      less: common-language effect size P(a < b) + ½·P(a = b).
      rank_biserial: 2·less − 1, in [−1, 1]; positive when ``a`` tends to be smaller.
    """

    u: float
    p: float
    less: float
    rank_biserial: float


def mann_whitney(a: np.ndarray, b: np.ndarray) -> Test:
    """Mann–Whitney U of ``a`` vs ``b`` (scipy) and its common-language / rank-biserial effect sizes."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.all(np.concatenate([a, b]) == a[0]):
        u, p = 0.5 * len(a) * len(b), float("nan")
    else:
        res = stats.mannwhitneyu(a, b, alternative="two-sided")
        u, p = float(res.statistic), float(res.pvalue)
    less = 1.0 - u / (len(a) * len(b))
    return Test(u, p, less, 2 * less - 1)


def _window(epochs: int) -> int:
    """Epochs that make the 'start' and the 'end' of a run for acceptance rates."""
    return min(10, max(1, epochs // 10))


def _rate(num: np.ndarray, den: np.ndarray) -> float:
    den = float(np.sum(den))
    return float(np.sum(num)) / den if den > 0 else float("nan")


class Setting(NamedTuple):
    """One setting's results, gathered from its group (arrays ``[E, C]`` or ``[C]``)."""

    index: int
    label: str
    config: training.RunConfig
    run_seed: int
    data: dict[str, np.ndarray]

    @property
    def epochs_to_converge(self) -> np.ndarray:
        return censored_epochs(self.data["converged_epoch"], self.config.epochs)

    def at(self, threshold: float) -> np.ndarray:
        """Censored epochs to reach best energy ≤ ``threshold``."""
        return censored_epochs(first_epoch_at_most(self.data["best_energy"], threshold), self.config.epochs)


def gather(sweep: Sweep, groups, results: dict[str, dict]) -> list[Setting]:
    """Per-setting results in file order."""
    out = [None] * len(sweep.configs)
    for g in groups:
        data = results[g.id]
        for j, i in enumerate(g.members):
            per = {k: v[j] for k, v in data.items() if k != "members"}
            out[i] = Setting(i, sweep.labels[i], sweep.configs[i], run_seed(sweep.configs[i]), per)
    return out


SUMMARY_STATS = ("chains", "epochs", "run_seed", "best_energy_median", "best_energy_iqr", "best_energy_q25",
                 "best_energy_q75", "stable_share", "all_stable_share", "converge_epoch_median",
                 "converge_epoch_ci_low", "converge_epoch_ci_high", "converged_share", "worse_acceptance_start",
                 "worse_acceptance_end", "worse_acceptance_all", "temperature_start", "temperature_end")


def summary_row(s: Setting) -> dict:
    """One row of ``summary.csv``: the setting's statistics over its seeds."""
    d, cfg, w = s.data, s.config, _window(s.config.epochs)
    best = d["final_energy"]
    q25, q50, q75 = np.percentile(best, [25, 50, 75])
    conv = s.epochs_to_converge
    lo, hi = median_interval(conv)
    return {
        "chains": cfg.chains, "epochs": cfg.epochs, "run_seed": s.run_seed,
        "best_energy_median": q50, "best_energy_iqr": q75 - q25, "best_energy_q25": q25, "best_energy_q75": q75,
        "stable_share": float(np.mean(d["final_stable_share"])),
        "all_stable_share": float(np.mean(d["final_stable_share"] >= 1.0)),
        "converge_epoch_median": float(np.median(conv)), "converge_epoch_ci_low": lo, "converge_epoch_ci_high": hi,
        "converged_share": float(np.mean(d["converged_epoch"] >= 0)),
        "worse_acceptance_start": _rate(d["worse_accepted"][:w], d["worse"][:w]),
        "worse_acceptance_end": _rate(d["worse_accepted"][-w:], d["worse"][-w:]),
        "worse_acceptance_all": _rate(d["worse_accepted"], d["worse"]),
        "temperature_start": float(d["temperature"][0]), "temperature_end": float(d["temperature"][-1]),
    }


def varied_fields(sweep: Sweep) -> list[str]:
    """RunConfig fields whose value differs between the settings."""
    return [f for f in FIELDS if len({getattr(c, f) for c in sweep.configs}) > 1]


def _cell(x) -> str:
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x)).lower()
    if isinstance(x, (float, np.floating)):
        return f"{x:.6g}"
    if isinstance(x, tuple):
        return _show(x)
    return str(x)


def summary_csv(sweep: Sweep, settings: list[Setting], rows: list[dict]) -> str:
    varied = varied_fields(sweep)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["setting", "label", *varied, *SUMMARY_STATS])
    for s, row in zip(settings, rows):
        w.writerow([s.index, s.label, *(_cell(getattr(s.config, f)) for f in varied),
                    *(_cell(row[k]) for k in SUMMARY_STATS)])
    return buf.getvalue()


# ---------------------------------------------------------------- report


def _epochs_text(value: float, epochs: int) -> str:
    """An epoch count; ``>E`` for the censored value E + 1."""
    return f">{epochs}" if value > epochs else f"{value:g}"


def _p_text(p: float) -> str:
    return "n/a (all values tie)" if not math.isfinite(p) else f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


def _conv_text(s: Setting, conv: np.ndarray) -> str:
    lo, hi = median_interval(conv)
    n_conv = int(np.sum(conv <= s.config.epochs))
    return (f"median {_epochs_text(float(np.median(conv)), s.config.epochs)} epochs "
            f"(95 % CI [{_epochs_text(lo, s.config.epochs)}, {_epochs_text(hi, s.config.epochs)}]; "
            f"{n_conv}/{len(conv)} converged)")


def _verdict(t: Test, a: str, b: str, faster: str, slower: str) -> str:
    if not (math.isfinite(t.p) and t.p < 0.05):
        return "no significant difference at the 5 % level"
    return f"{a} {faster if t.less > 0.5 else slower} than {b} (p < 0.05)"


def convergence_sentence(a: Setting, b: Setting, threshold: float | None = None) -> str:
    """One sentence: epochs to converge of ``a`` vs ``b`` with medians, intervals, U, p and effect sizes."""
    ca, cb = (a.epochs_to_converge, b.epochs_to_converge) if threshold is None else (a.at(threshold), b.at(threshold))
    tau = a.config.target_energy if threshold is None else threshold
    t = mann_whitney(ca, cb)
    return (f"Epochs until the best energy is ≤ {tau:g}: **{a.label}** {_conv_text(a, ca)} against "
            f"**{b.label}** {_conv_text(b, cb)}; Mann–Whitney U = {t.u:g}, two-sided p = {_p_text(t.p)}; "
            f"a chain of {a.label} converges first with probability {t.less:.2f} (rank-biserial r = {t.rank_biserial:+.2f}): "
            f"{_verdict(t, a.label, b.label, 'converges faster', 'converges slower')}.")


def claim_verdict(a: Setting, b: Setting) -> str:
    """Whether ``a`` converges faster than ``b`` (the primary threshold), with the test's numbers."""
    ca, cb = a.epochs_to_converge, b.epochs_to_converge
    t = mann_whitney(ca, cb)
    if math.isfinite(t.p) and t.p < 0.05:
        verdict = "**Supported**" if t.less > 0.5 else "**Contradicted**"
    else:
        verdict = "**Not shown** (no significant difference)"
    return (f"{verdict} for **{a.label}** against **{b.label}**: {_conv_text(a, ca)} against {_conv_text(b, cb)} "
            f"(best energy ≤ {a.config.target_energy:g}); Mann–Whitney p = {_p_text(t.p)}, "
            f"P({a.label} converges first) = {t.less:.2f}, rank-biserial r = {t.rank_biserial:+.2f}; "
            f"best energy after {a.config.epochs} epochs {np.median(a.data['final_energy']):.4f} against "
            f"{np.median(b.data['final_energy']):.4f} (medians).")


def energy_sentence(a: Setting, b: Setting) -> str:
    """One sentence: best energy reached by ``a`` vs ``b`` with medians, IQRs, p and effect sizes."""
    ea, eb = a.data["final_energy"], b.data["final_energy"]
    t = mann_whitney(ea, eb)
    iqr = lambda e: "–".join(f"{q:.4f}" for q in np.percentile(e, [25, 75]))
    return (f"Best energy after {a.config.epochs} epochs: **{a.label}** median {np.median(ea):.4f} (IQR {iqr(ea)}) "
            f"against **{b.label}** {np.median(eb):.4f} (IQR {iqr(eb)}); Mann–Whitney p = {_p_text(t.p)}; "
            f"a chain of {a.label} ends lower with probability {t.less:.2f} (rank-biserial r = {t.rank_biserial:+.2f}): "
            f"{_verdict(t, a.label, b.label, 'reaches lower energies', 'ends higher')}.")


def acceptance_sentence(s: Setting, row: dict) -> str:
    """One sentence: the share of worse proposals accepted at the start, at the end and over the run."""
    w, e = _window(s.config.epochs), s.config.epochs
    pct = lambda x: "n/a" if not math.isfinite(x) else f"{x:.4%}" if 0.999 < x < 1 else f"{x:.1%}"
    temps = s.data["temperature"]
    return (f"**{s.label}** accepts {pct(row['worse_acceptance_start'])} of worse proposals in epochs 1–{w} "
            f"(T = {temps[0]:.4g} to {temps[w - 1]:.4g}), {pct(row['worse_acceptance_end'])} in epochs {e - w + 1}–{e} "
            f"(T = {temps[-w]:.4g} to {temps[-1]:.4g}) and {pct(row['worse_acceptance_all'])} over the whole run.")


def is_paper_schedule(config: training.RunConfig) -> bool:
    """The paper's annealing: T = 1000, DeltaT = 0.85, TempVar = 5, DeltaEpoch = 100, reheat to T, LimitsV ±0.5, K = 100."""
    keys = ("t0", "delta_t", "temp_var", "delta_epoch", "t_reheat", "limits_v", "k", "block")
    return not config.greedy and all(getattr(config, k) == getattr(DEFAULT, k) for k in keys)


def fastest(settings: list[Setting]) -> list[Setting]:
    """Settings ordered by median censored epochs to converge, then converged share, mean epochs, best energy."""
    key = lambda s: (np.median(s.epochs_to_converge), -np.mean(s.data["converged_epoch"] >= 0),
                     np.mean(s.epochs_to_converge), np.median(s.data["final_energy"]), s.index)
    return sorted(settings, key=key)


def report_md(sweep: Sweep, settings: list[Setting], rows: list[dict]) -> str:
    """``REPORT.md``: each comparison in one sentence with its numbers, then the table of all settings."""
    base = settings[sweep.baseline] if sweep.baseline is not None else None
    lines = [f"# Sweep `{sweep.name}`", ""]
    if sweep.description:
        lines += [sweep.description.strip(), ""]
    chains = sorted({s.config.chains for s in settings})
    epochs = sorted({s.config.epochs for s in settings})
    lines += [f"{len(settings)} settings × {'/'.join(map(str, chains))} seeds, {'/'.join(map(str, epochs))} epochs of "
              f"K = {'/'.join(sorted({str(s.config.k) for s in settings}))} proposals, on the offline leg-raise task "
              f"(Section 4.1; energy Eq. 3). Converged = best energy ≤ target_energy "
              f"({'/'.join(sorted({f'{s.config.target_energy:g}' for s in settings}))}); a chain that never converges "
              f"is censored at epochs + 1, so medians and the Mann–Whitney U test rank it after every converged "
              f"chain (as a tie among the censored). Intervals: percentile bootstrap of the median (2000 resamples). "
              f"Effect size: the probability that a chain of the first setting converges first (ties ½), "
              f"and the rank-biserial r = 2·P − 1. Acceptance is of worse proposals (ΔE > 0), pooled over seeds."
              + (f" p-values are per comparison, not corrected for the {len(settings) - 1} comparisons with the "
                 f"baseline (Bonferroni: 0.05/{len(settings) - 1} = {0.05 / (len(settings) - 1):.2g})."
                 if base is not None and len(settings) > 2 else ""), ""]
    if sweep.claim:
        lines += ["## The claim", "", f"> {sweep.claim.strip()}", ""]
        for s in (x for x in settings if x is not base):
            lines.append(f"- {claim_verdict(s, base)}")
        lines.append("")
    if base is not None:
        others = [s for s in settings if s is not base]
        lines += [f"## Against the baseline, {base.label}", ""]
        for s in others:
            lines.append(f"- {convergence_sentence(s, base)}")
            for tau in sweep.thresholds:
                lines.append(f"- {convergence_sentence(s, base, tau)}")
            lines.append(f"- {energy_sentence(s, base)}")
        lines.append("")
    order = fastest(settings)
    lines += ["## Fastest to converge", ""]
    top = order[0]
    sentence = f"- Fastest: **{top.label}**, {_conv_text(top, top.epochs_to_converge)}"
    if len(order) > 1:
        t = mann_whitney(top.epochs_to_converge, order[1].epochs_to_converge)
        sentence += (f"; runner-up **{order[1].label}**, {_conv_text(order[1], order[1].epochs_to_converge)}; "
                     f"between the two, Mann–Whitney p = {_p_text(t.p)} (rank-biserial r = {t.rank_biserial:+.2f})")
    lines += [sentence + ".", ""]
    lines += ["## Acceptance of worse moves", ""]
    picked = [*(x.index for x in settings if is_paper_schedule(x.config)), top.index,
              *([base.index] if base is not None else [])]
    for s in (settings[i] for i in dict.fromkeys(picked)):
        note = " (the paper's schedule)" if is_paper_schedule(s.config) else ""
        lines.append(f"- {acceptance_sentence(s, rows[s.index])[:-1]}{note}.")
    lines += ["", "## All settings", "",
              "| setting | converged | epochs to converge, median [95 % CI] | best energy, median (IQR) | stable postures "
              "| worse accepted, start → end |", "|---|---|---|---|---|---|"]
    for s in settings:
        r = rows[s.index]
        e = s.config.epochs
        lines.append(f"| {s.label} | {r['converged_share']:.0%} | {_epochs_text(r['converge_epoch_median'], e)} "
                     f"[{_epochs_text(r['converge_epoch_ci_low'], e)}, {_epochs_text(r['converge_epoch_ci_high'], e)}] "
                     f"| {r['best_energy_median']:.4f} ({r['best_energy_iqr']:.4f}) | {r['stable_share']:.0%} "
                     f"| {r['worse_acceptance_start']:.1%} → {r['worse_acceptance_end']:.1%} |")
    lines += ["", f"Common to all settings: {_common(sweep)}. Each row can be rerun alone with "
              "`python -m mjx_biped.anneal --seed <run_seed>` and its fields (run_seed is in summary.csv).", ""]
    return "\n".join(lines)


def _common(sweep: Sweep) -> str:
    varied = set(varied_fields(sweep))
    c = sweep.configs[0]
    return ", ".join(f"{f}={_show(getattr(c, f))}" for f in FIELDS if f not in varied and f not in NOT_IDENTITY)


# ---------------------------------------------------------------- outputs


def _plot(out: pathlib.Path, name: str, draw: Callable[[pathlib.Path], None]) -> None:
    atomic_write(out / name, draw)


def _heatmap_panels(sweep: Sweep, settings: list[Setting]):
    """Pooled median epochs to converge and median best energy over the grid settings of each (x, y) cell."""
    (kx, xs), (ky, ys) = (next(g for g in sweep.grid if g[0] == k) for k in sweep.heatmap)
    conv = np.full((len(ys), len(xs)), np.nan)
    energy = np.full_like(conv, np.nan)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            cell = [s for s in settings[:sweep.n_grid] if getattr(s.config, kx) == x and getattr(s.config, ky) == y]
            conv[i, j] = np.median(np.concatenate([s.epochs_to_converge for s in cell]))
            energy[i, j] = np.median(np.concatenate([s.data["final_energy"] for s in cell]))
    epochs = max(s.config.epochs for s in settings)
    return [("epochs to converge (median over seeds and other keys)", conv, lambda v: _epochs_text(v, epochs)),
            ("best energy (median)", energy, lambda v: f"{v:.3g}")], (kx, list(xs)), (ky, list(ys))


def write_outputs(sweep: Sweep, groups, results: dict[str, dict]) -> None:
    """``curves.npz``, ``summary.csv``, the figures and ``REPORT.md`` (each written atomically), then ``done.json``."""
    from mjx_biped.viz import plots

    out = sweep.out
    settings = gather(sweep, groups, results)
    rows = [summary_row(s) for s in settings]
    curves = {f"s{s.index}_{k}": s.data[k] for s in settings
              for k in ("best_energy", "energy", "worse", "worse_accepted", "temperature")}
    curves["labels"] = np.array(sweep.labels)
    atomic_write(out / "curves.npz", lambda tmp: np.savez_compressed(tmp, **curves))
    _write_text(out / "summary.csv", summary_csv(sweep, settings, rows))
    picked = [*([sweep.baseline] if sweep.baseline is not None else []), *(s.index for s in fastest(settings)[:5])]
    shown = settings if len(settings) <= 6 else [settings[i] for i in dict.fromkeys(picked)]
    _plot(out, "energy_by_epoch.png", lambda p: plots.energy_by_epoch(
        {s.label: (s.data["best_energy"], s.data["energy"]) for s in shown}, p,
        title=f"sweep {sweep.name}: energy by epoch" + ("" if len(shown) == len(settings) else " (baseline and 5 fastest)")))
    _plot(out, "epochs_to_converge.png", lambda p: plots.converge_epochs(
        [s.label for s in settings], np.array([r["converge_epoch_median"] for r in rows]),
        np.array([r["converge_epoch_ci_low"] for r in rows]), np.array([r["converge_epoch_ci_high"] for r in rows]),
        np.array([r["converged_share"] for r in rows]), np.array([s.config.epochs + 1 for s in settings]), p,
        title=f"sweep {sweep.name}: epochs until the best energy is ≤ "
              f"{'/'.join(sorted({f'{s.config.target_energy:g}' for s in settings}))}"))
    outputs = list(OUTPUTS)
    if sweep.heatmap is not None:
        panels, x, y = _heatmap_panels(sweep, settings)
        _plot(out, "heatmap.png", lambda p: plots.heatmaps(panels, x, y, p, title=f"sweep {sweep.name}"))
        outputs.append("heatmap.png")
    _write_text(out / "REPORT.md", report_md(sweep, settings, rows))
    _write_text(out / "done.json", json.dumps({"plan": _plan_digest(sweep, groups), "outputs": outputs}, indent=2))
