"""Every class of bad input, for each run CLI (``anneal``, ``online``), in-process: exit code 2, one line on
stderr naming what is wrong, and nothing on disk changed (all of it is refused before any compile)."""

import json

import pytest

from mjx_biped.cli import anneal, online
from mjx_biped.tasks.offline.config import RunConfig
from mjx_biped.tasks.online.config import OnlineConfig

CLIS = {"anneal": (anneal.main, RunConfig, OnlineConfig), "online": (online.main, OnlineConfig, RunConfig)}


def _file(t):
    (t / "f").write_text("x")
    return t / "f"


def _folder(t):
    (t / "d").mkdir()
    (t / "d" / "n.txt").write_text("x")
    return t / "d"


def _run_dir(t, config, text=None, **changes):
    """A run directory holding ``config``'s config.json, with ``changes`` to its keys (None: key removed)."""
    d = {**json.loads(config.to_json()), **changes}
    (t / "r").mkdir()
    (t / "r" / "config.json").write_text(text or json.dumps({k: v for k, v in d.items() if v is not None}))
    return ["--run-dir", str(t / "r"), "--resume"]


FRESH = lambda t: ["--run-dir", str(t / "r")]
# case -> (argv(tmp, own config class, other config class), what the line must say); argv prepares the files
CASES = {
    "a file in the way": (lambda t, own, other: ["--run-dir", str(_file(t))], "exists and is not a directory"),
    "a non-empty folder": (lambda t, own, other: ["--run-dir", str(_folder(t))], "is not empty: pass --resume"),
    "--overwrite of a folder that is not a run": (lambda t, own, other: ["--run-dir", str(_folder(t)), "--overwrite"],
                                                  "is not a run directory (no config.json)"),
    "a destination under a file": (lambda t, own, other: ["--run-dir", str(_file(t) / "r")],
                                   "is not a writable directory"),
    "--resume without a run": (lambda t, own, other: ["--run-dir", str(t / "none"), "--resume"], "nothing to resume"),
    "--resume without --run-dir": (lambda t, own, other: ["--resume"], "--resume needs --run-dir"),
    "--resume with --overwrite": (lambda t, own, other: [*_run_dir(t, own()), "--overwrite"], "exclude each other"),
    "a value out of range": (lambda t, own, other: [*FRESH(t), "--chains", "0"], "--chains"),
    "a value not finite": (lambda t, own, other: [*FRESH(t), "--T0", "nan"], "--T0"),
    "a negative alpha": (lambda t, own, other: [*FRESH(t), "--alpha", "-1"], "--alpha"),
    "a run of another kind": (lambda t, own, other: _run_dir(t, other()), "not a "),
    "a run of an older version": (lambda t, own, other: _run_dir(t, own(), format=None),
                                  "written by an older version"),
    "a damaged config.json": (lambda t, own, other: _run_dir(t, own(), text="{"), "is unreadable"),
    "a value of the wrong kind in config.json": (lambda t, own, other: _run_dir(t, own(), chains="many"),
                                                 'chains = "many" is not a int'),
    "a changed setting on --resume": (lambda t, own, other: [*_run_dir(t, own()), "--seed", "7"],
                                      "it cannot resume"),
}


def _snapshot(root):
    return {p.relative_to(root): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("cli", CLIS)
def test_bad_input_is_one_line_exit_2_and_changes_nothing(cli, case, tmp_path, capsys):
    main, own, other = CLIS[cli]
    argv, message = CASES[case]
    argv = argv(tmp_path, own, other)
    before = _snapshot(tmp_path)
    assert main([*argv, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"python -m mjx_biped.{cli}: error: ") and "\n" not in err, err
    assert message in err, err
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("kind, toml", [
    ("offline", "chains = 100000000\nepochs = 10\n[grid]\nt0 = [1.0, 2.0]\n"),
    ("online", 'task = "online"\nphysics = "native"\nchains = 100000000\nmax_cycles = 200\n'
               "[grid]\ntilt_deg = [0.0, 2.0]\n"),
])
def test_a_sweep_that_cannot_fit_is_refused_before_anything_is_written(kind, toml, tmp_path, capsys):
    from mjx_biped.cli import sweep

    (tmp_path / "s.toml").write_text(f'out = "{tmp_path / "out"}"\n{toml}')
    assert sweep.main([str(tmp_path / "s.toml"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "GiB available: use fewer chains" in err, err
    assert not (tmp_path / "out").exists()
