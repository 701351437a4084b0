"""Run directories, shared by offline and online runs: a JSON config, and the overwrite rule.

A run directory holds ``config.json`` (a frozen dataclass as JSON) and what the
run writes.  ``prepare`` refuses a non-empty directory unless asked to
overwrite, and overwrites only a run directory (one holding ``config.json``):
a mistyped path never deletes data.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import pathlib
import shutil

from mjx_biped.runs import fields
from mjx_biped.runs.fields import ConfigError


class JsonConfig:
    """``to_json`` / ``from_json`` for a frozen dataclass whose tuple fields come back as tuples."""

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_json(cls, text: str):
        d = json.loads(text)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(fields)
        if unknown:
            raise ConfigError(f"config.json has unknown keys {sorted(unknown)}")
        for name, value in d.items():
            if isinstance(value, list) and isinstance(fields[name].default, tuple):
                d[name] = tuple(value)
        return cls(**d)


def prepare(run_dir: pathlib.Path, overwrite: bool) -> None:
    """Creates an empty ``run_dir``; a non-empty one only with ``overwrite``, and only if it is a run directory."""
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"run directory {run_dir} exists and is not a directory")
    if run_dir.exists() and any(run_dir.iterdir()):
        if not overwrite:
            raise ConfigError(f"run directory {run_dir} is not empty: pass --resume to continue it "
                              "or --overwrite to replace it")
        if not (run_dir / "config.json").is_file():
            raise ConfigError(f"{run_dir} is not empty and is not a run directory (no config.json): "
                              "--overwrite replaces run directories only")
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)


def load_config(run_dir: pathlib.Path, cls):
    """The config (of dataclass ``cls``) a run directory was made with."""
    path = pathlib.Path(run_dir) / "config.json"
    if not path.is_file():
        raise ConfigError(f"{run_dir} is not a run directory (no config.json): nothing to resume")
    try:
        return cls.from_json(path.read_text())
    except (json.JSONDecodeError, TypeError, KeyError) as err:
        raise ConfigError(f"{path} is unreadable: {err}") from None


def _show(value) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def config_from_args(ns: argparse.Namespace, cls, load, prefix: str):
    """``(config, run_dir)`` of a CLI call: the flags given (not None) over ``cls``'s defaults, or on
    ``--resume`` over the stored config, where only the ``fields.resumable`` fields may change."""
    names = {f.name for f in dataclasses.fields(cls)}
    resumable = fields.resumable(cls)
    flag = lambda name: fields.flag(cls, name)
    given = {k: v for k, v in vars(ns).items() if k in names and v is not None}
    if ns.resume:
        if ns.run_dir is None:
            raise ConfigError("--resume needs --run-dir")
        if ns.overwrite:
            raise ConfigError("--resume and --overwrite exclude each other")
        stored = load(ns.run_dir)
        clash = {k: v for k, v in given.items() if k not in resumable and getattr(stored, k) != v}
        if clash:
            k, v = next(iter(clash.items()))
            raise ConfigError(f"{ns.run_dir} was made with {flag(k)} {_show(getattr(stored, k))}; it cannot resume "
                              f"with {_show(v)} (only {', '.join(sorted(map(flag, resumable)))} may change)")
        return dataclasses.replace(stored, **{k: v for k, v in given.items() if k in resumable}), ns.run_dir
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%d-%H%M%S")
    return cls(**given), ns.run_dir or pathlib.Path("runs") / f"{prefix}-{stamp}"
