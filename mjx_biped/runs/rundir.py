"""Run directories, shared by offline and online runs: config, overwrite rule, checkpoints, logs.

A run directory (``RunDir``) holds ``config.json`` (a frozen dataclass as
JSON), ``checkpoints/`` (``Checkpoints``: the whole state at chunk boundaries)
and the logs a run appends to between checkpoints (``CsvLog``: a table with a
header, one row per step; ``NpzLog``: one ``.npz`` per chunk).  ``prepare``
refuses a non-empty directory unless asked to overwrite, and overwrites only a
run directory (one holding ``config.json``): a mistyped path never deletes
data.  On resume every log is rewound to the restored checkpoint's step (what
was written after it is dropped), after every check has passed.  Whole files
are written atomically (``atomic_write``).  With several processes
(``engine.distributed``) only process 0 writes (``atomic_write``, ``prepare``,
the logs); every process checks, and a check one process fails fails all.
A run made by N > 1 processes records N (``processes.json``) and resumes with N only.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import json
import os
import pathlib
import shutil
import typing
from typing import Callable, Iterable, Protocol, Sequence

import numpy as np

from mjx_biped.engine import distributed
from mjx_biped.runs import fields, formats
from mjx_biped.runs.checkpoint import Checkpoints
from mjx_biped.runs.fields import ConfigError

PROCESSES = "processes.json"  # the process count of a run made by several processes


def recorded_processes(run_dir: pathlib.Path) -> int:
    """How many processes made the run in ``run_dir`` (1 where ``processes.json`` is absent)."""
    path = pathlib.Path(run_dir) / PROCESSES
    if not path.is_file():
        return 1
    try:
        return int(json.loads(path.read_text())["processes"])
    except (ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"{path} is unreadable: {err}") from None


class JsonConfig:
    """``to_json`` / ``from_json`` for a frozen dataclass of the field types ``runs.fields.kind`` knows.

    ``from_json`` checks what it reads: an object, no unknown keys, and each
    value of its field's kind (tuple fields come back as tuples), so a damaged
    or hand-edited ``config.json`` is one ``ConfigError`` naming the key; its
    ``format`` tag (``runs.formats``: the class name and ``VERSION``) must match.
    """

    VERSION: typing.ClassVar[int] = 1  # of the run directory's layout: raise it when that changes

    def to_json(self) -> str:
        return json.dumps({formats.KEY: formats.tag(type(self).__name__, self.VERSION), **dataclasses.asdict(self)},
                          indent=2)

    @classmethod
    def from_json(cls, text: str, source: object = "config.json"):
        """The config ``text`` holds; messages name ``source`` (the file)."""
        d = json.loads(text)
        if not isinstance(d, dict):
            raise ConfigError(f"{source} holds a JSON {type(d).__name__}, not an object of {cls.__name__} fields")
        formats.check(d.pop(formats.KEY, None), cls.__name__, source, cls.VERSION)
        types = typing.get_type_hints(cls)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ConfigError(f"{source} has unknown keys {sorted(unknown)}")
        for name, value in d.items():
            tp = types[name]
            kind = fields.kind(tp)
            if not (_of_kind(value, kind) or value is None and type(None) in typing.get_args(tp)):
                raise ConfigError(f"{source}: {name} = {json.dumps(value)} is not a {kind}")
            if kind in ("pair", "widths"):
                d[name] = tuple(value)
        return cls(**d)


def _of_kind(value, kind: str) -> bool:
    """Whether a JSON value fits a field of ``kind`` (``fields.kind``)."""
    number = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool)
    integer = lambda x: isinstance(x, int) and not isinstance(x, bool)
    return {
        "int": integer, "float": number, "bool": lambda x: isinstance(x, bool), "str": lambda x: isinstance(x, str),
        "pair": lambda x: isinstance(x, list) and len(x) == 2 and all(map(number, x)),
        "widths": lambda x: isinstance(x, list) and all(map(integer, x)),
    }[kind](value)


def check_destination(run_dir: pathlib.Path, overwrite: bool) -> None:
    """``prepare``'s checks alone, changing nothing: run them before any compile."""
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"run directory {run_dir} exists and is not a directory")
    if run_dir.exists() and any(run_dir.iterdir()):
        if not overwrite:
            raise ConfigError(f"run directory {run_dir} is not empty: pass --resume to continue it "
                              "or --overwrite to replace it")
        if not (run_dir / "config.json").is_file():
            raise ConfigError(f"{run_dir} is not empty and is not a run directory (no config.json): "
                              "--overwrite replaces run directories only")
    check_writable(run_dir)


def check_writable(path: pathlib.Path) -> None:
    """Refuses a ``path`` this process could not create or write in (its nearest existing ancestor decides)."""
    existing = next(p for p in (path, *path.absolute().parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"cannot write {path}: {existing} is not a writable directory")


def prepare(run_dir: pathlib.Path, overwrite: bool) -> None:
    """Creates an empty ``run_dir``; a non-empty one only with ``overwrite``, and only if it is a run directory."""
    if not distributed.is_main():  # several processes: process 0 prepares, the others checked (``RunDir.check``)
        return
    check_destination(run_dir, overwrite)
    try:
        if run_dir.exists() and any(run_dir.iterdir()):
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"cannot write run directory {run_dir}: {err.strerror or err}") from None


def load_config(run_dir: pathlib.Path, cls):
    """The config (of dataclass ``cls``) a run directory was made with."""
    path = pathlib.Path(run_dir) / "config.json"
    if not path.is_file():
        raise ConfigError(f"{run_dir} is not a run directory (no config.json): nothing to resume")
    try:
        return cls.from_json(path.read_text(), path)
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, KeyError) as err:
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


def atomic_write(path: pathlib.Path, write: Callable[[pathlib.Path], None]) -> None:
    """``write(tmp)`` then ``os.replace(tmp, path)``: a reader sees the old file or the new, never half.

    The temporary file lies in ``path``'s directory (so the replace is atomic)
    and keeps its suffix, so writers that infer the format from it (numpy,
    matplotlib) behave as for ``path``.
    """
    if not distributed.is_main():  # several processes: process 0 writes
        return
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: pathlib.Path, text: str) -> None:
    """Writes ``text`` to ``path`` atomically."""
    atomic_write(path, lambda tmp: tmp.write_text(text))


def write_csv(path: pathlib.Path, header: Sequence[str], rows: Iterable[Sequence]) -> None:
    """Writes a CSV table with a header atomically."""
    def write(tmp: pathlib.Path) -> None:
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
    atomic_write(path, write)


class Log(Protocol):
    """What a run appends to between checkpoints, keyed by step."""

    def create(self) -> None:
        """Starts the log of a fresh run."""

    def rewind(self, step: int) -> Callable[[], None]:
        """Checks that the log can go back to ``step`` (``ConfigError`` if not) and returns the change
        that drops what was written after it (only process 0 applies it); nothing is changed before that
        is called."""


@dataclasses.dataclass(frozen=True)
class CsvLog:
    """An append-only CSV table with a header whose first column is the step of the row (1, 2, ...)."""

    path: pathlib.Path
    header: tuple[str, ...]

    def create(self) -> None:
        write_csv(self.path, self.header, [])

    def append(self, rows: Iterable[Sequence]) -> None:
        if not distributed.is_main():
            return
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerows(rows)

    def rewind(self, step: int) -> Callable[[], None]:
        """The rows up to ``step`` stay (later ones were written after the checkpoint)."""
        try:
            with open(self.path, newline="") as f:
                rows = list(csv.reader(f))
            if not rows or tuple(rows[0]) != self.header:
                raise ValueError("its header is not " + ",".join(self.header))
            kept = [r for r in rows[1:] if int(r[0]) <= step]
        except (*formats.DAMAGED, IndexError) as err:
            raise ConfigError(f"{self.path} is missing or damaged ({err}): cannot resume") from None
        return lambda: write_csv(self.path, self.header, kept)


@dataclasses.dataclass(frozen=True)
class NpzLog:
    """A directory of ``.npz`` files, one per chunk, named by the chunk's first step (zero-padded)."""

    directory: pathlib.Path

    def create(self) -> None:
        if distributed.is_main():
            self.directory.mkdir()

    def parts(self) -> list[pathlib.Path]:
        """The chunks' files in step order."""
        return sorted(p for p in self.directory.glob("*.npz") if p.stem.isdigit())

    def write(self, step: int, arrays: dict[str, np.ndarray]) -> None:
        atomic_write(self.directory / f"{step:09d}.npz", lambda tmp: np.savez(tmp, **arrays))

    def read(self) -> dict[str, np.ndarray]:
        """Every field's chunks concatenated along the first axis (``{}`` for no chunks); a damaged
        chunk or chunks that do not fit together: ``ConfigError`` naming the file."""
        parts = []
        for p in self.parts():
            try:
                with np.load(p) as z:
                    parts.append({k: z[k] for k in z.files})
            except formats.DAMAGED as err:
                raise ConfigError(f"{p} is damaged ({err or type(err).__name__}); remove it and resume "
                                  "from an earlier checkpoint") from None
        try:
            return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
        except (KeyError, ValueError) as err:
            raise ConfigError(f"the chunks in {self.directory} do not fit together ({err})") from None

    def rewind(self, step: int) -> Callable[[], None]:
        """The chunks that start before ``step`` stay (later ones were written after the checkpoint);
        a missing directory is a ``ConfigError``."""
        if not self.directory.is_dir():
            raise ConfigError(f"{self.directory} is missing: cannot resume (the run's records are gone)")
        late = [p for p in self.parts() if int(p.stem) >= step]

        def drop() -> None:
            for p in late if distributed.is_main() else ():
                p.unlink()
        return drop


@dataclasses.dataclass(frozen=True)
class RunDir:
    """A run directory: its config, checkpoints and logs.

    Attributes:
      path: the directory.
      logs: what the run appends to between checkpoints (rewound on resume).
    """

    path: pathlib.Path
    logs: tuple[Log, ...] = ()

    def __truediv__(self, name: str) -> pathlib.Path:
        return self.path / name

    def summarised(self) -> bool:
        """Whether the run's end ran to completion: it writes ``summary.csv`` last, so that marks a finished run."""
        return (self.path / "summary.csv").is_file()

    def checkpoints(self, create: bool = True) -> Checkpoints:
        """The run's checkpoints; ``create=False`` (for reading) refuses a run without any."""
        return Checkpoints(self.path / "checkpoints", create=create)

    def read_config(self, cls):
        """The config (of dataclass ``cls``) the run was made with."""
        return load_config(self.path, cls)

    def write_config(self, config: JsonConfig) -> None:
        write_text(self.path / "config.json", config.to_json())

    def create(self, config: JsonConfig, overwrite: bool) -> None:
        """A fresh run: ``prepare``'s overwrite rule, then the config, empty logs and the process count."""
        with distributed.agree(ConfigError):  # every process waits until process 0 has written
            prepare(self.path, overwrite)
            for log in self.logs:
                log.create()
            if distributed.process_count() > 1:
                write_text(self.path / PROCESSES, json.dumps({"processes": distributed.process_count()}))
            self.write_config(config)

    def check(self, resume: bool, overwrite: bool) -> None:
        """What ``create`` or ``resume`` would refuse of the directory itself, changing nothing (run it before
        any compile): a fresh run's destination (``check_destination``), or a resumed run's config.json and
        writability and process count.  Every process checks; one's refusal is every process's."""
        with distributed.agree(ConfigError):
            if not resume:
                check_destination(self.path, overwrite)
                return
            if not (self.path / "config.json").is_file():
                raise ConfigError(f"{self.path} is not a run directory (no config.json): nothing to resume")
            check_writable(self.path)
            made, now = recorded_processes(self.path), distributed.process_count()
            if made != now:
                raise ConfigError(f"{self.path} was made by {made} process{'es' * (made > 1)}; it resumes with "
                                  f"{made} only (--num-processes {made}), not {now}")

    def resume(self, config: JsonConfig, step: int, total: int, unit: str, total_flag: str) -> None:
        """Continues a run restored at ``step``: refuses one past ``total``, rewinds every log to ``step``
        and writes ``config`` (the resumable fields may have changed), only once every check has passed."""
        with distributed.agree(ConfigError):
            if step > total:
                raise ConfigError(f"the run is already at {unit} {step}, past {total_flag} {total}")
            rewinds = [log.rewind(step) for log in self.logs]
            self.write_config(config)
            for rewind in rewinds:
                rewind()
