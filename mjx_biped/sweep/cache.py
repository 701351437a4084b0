"""The sweep directory: the ``groups/`` cache of finished groups, and ``done.json``.

The sweep directory holds ``sweep.toml`` (the file's text), ``groups/<id>.npz``
(each finished group, written atomically: a restarted sweep recomputes none of
them), and, once all are done, ``summary.csv``, the figures, ``REPORT.md`` and
``curves.npz`` (offline) or ``traces.npz`` (online); ``done.json`` marks a sweep whose outputs are up to date: it holds
a digest of the plan, the report's keys and the analysis code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import zipfile

import numpy as np

from mjx_biped.engine import distributed
from mjx_biped.runs.rundir import atomic_write, check_writable, write_text
from mjx_biped.sweep.grouping import Group, run_configs
from mjx_biped.sweep.spec import Sweep, SweepError, canonical, digest


def prepare_dir(sweep: Sweep) -> None:
    """Creates the sweep directory, refusing a non-empty folder that is not a sweep directory (several
    processes: process 0 checks and creates it, the others wait and share its refusal)."""
    out = sweep.out
    with distributed.agree(SweepError):
        if not distributed.is_main():
            return
        check_writable(out)
        if out.exists() and not out.is_dir():
            raise SweepError(f"{out} exists and is not a directory")
        if out.exists() and any(out.iterdir()) and not (out / "sweep.toml").is_file():
            raise SweepError(f"{out} is not empty and is not a sweep directory (no sweep.toml): choose another out")
        (out / "groups").mkdir(parents=True, exist_ok=True)
        write_text(out / "sweep.toml", sweep.text)


# ---------------------------------------------------------------- groups/


def _group_file(out: pathlib.Path, group: Group) -> pathlib.Path:
    return out / "groups" / f"{group.id}.npz"


def members_json(sweep: Sweep, group: Group) -> str:
    """The configurations a group's members run, as canonical JSON (stored with the group's arrays)."""
    return canonical([dataclasses.asdict(c) for c in run_configs(sweep, group.members)])


def load_group(sweep: Sweep, group: Group) -> dict[str, np.ndarray] | None:
    """A finished group's arrays, or None if it is missing, unreadable or not this group."""
    try:
        with np.load(_group_file(sweep.out, group)) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        return None
    if "members" not in data or str(data["members"]) != members_json(sweep, group):
        return None
    return data


def save_group(sweep: Sweep, group: Group, data: dict[str, np.ndarray]) -> None:
    """A finished group's arrays (from ``execute.run_group``) into ``groups/<id>.npz``, atomically."""
    atomic_write(_group_file(sweep.out, group), lambda tmp: np.savez_compressed(tmp, **data))


# ---------------------------------------------------------------- done.json


def _code_files() -> list[pathlib.Path]:
    """The analysis code the outputs depend on: every module of this package, and the figures'."""
    from mjx_biped.viz import plots

    return [*sorted(pathlib.Path(__file__).parent.glob("*.py")), pathlib.Path(plots.__file__)]


def _plan_digest(sweep: Sweep, groups) -> str:
    """What the outputs were made from: the groups, the report's keys, and the analysis code (``_code_files``)."""
    code = [hashlib.sha256(m.read_bytes()).hexdigest() for m in _code_files()]
    return digest({"code": code, "groups": [g.id for g in groups], "labels": sweep.labels, "baseline": sweep.baseline,
                   "heatmap": sweep.heatmap, "thresholds": sweep.thresholds, "description": sweep.description,
                   "claim": sweep.claim})


def is_current(sweep: Sweep, groups) -> bool:
    """Whether ``done.json`` matches this plan and code and all the outputs it lists exist."""
    try:
        done = json.loads((sweep.out / "done.json").read_text())
    except (OSError, ValueError):
        return False
    return done.get("plan") == _plan_digest(sweep, groups) and all((sweep.out / f).is_file() for f in done["outputs"])


def mark_done(sweep: Sweep, groups, outputs: list[str]) -> None:
    """Writes ``done.json``: the outputs are those of this plan and code."""
    write_text(sweep.out / "done.json", json.dumps({"plan": _plan_digest(sweep, groups), "outputs": outputs}, indent=2))
