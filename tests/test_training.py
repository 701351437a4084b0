"""Run directories: checkpoints, bit-exact resume, loading controllers, and the CLI's bad input."""

import hashlib
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from mjx_biped.cli import anneal
from mjx_biped.engine import devices
from mjx_biped.runs.checkpoint import CheckpointError, Checkpoints
from mjx_biped.tasks.offline import objective, training

SMALL = dict(chains=4, k=10, chunk_epochs=5, checkpoint_every=5)


def states_equal(a, b):
    for x, y in zip(jax.tree.leaves(a._replace(key=jax.random.key_data(a.key))),
                    jax.tree.leaves(b._replace(key=jax.random.key_data(b.key)))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def tree_digest(path: pathlib.Path) -> dict:
    """Every file's hash and every folder, so that a created folder shows too."""
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(path.rglob("*"))}


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """An uninterrupted 20-epoch run in chunks of 5."""
    d = tmp_path_factory.mktemp("full")
    return training.train(training.RunConfig(epochs=20, **SMALL), d, progress=False)


def test_run_directory_contents(full_run):
    d = full_run.run_dir
    assert (d / "config.json").is_file() and (d / "summary.csv").is_file()
    assert (d / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (d / "metrics.csv").read_text().splitlines()
    assert rows[0].split(",") == list(training.METRIC_FIELDS)
    assert len(rows) == 1 + 20 * 4
    assert sorted(int(p.name) for p in (d / "checkpoints").iterdir() if p.name.isdigit())[-1] == 20
    assert training.load_config(d) == full_run.config


def test_resume_is_bit_identical(full_run, tmp_path):
    cfg = training.RunConfig(epochs=10, **SMALL)
    training.train(cfg, tmp_path, progress=False)
    resumed = training.train(cfg.__class__(**{**cfg.__dict__, "epochs": 20}), tmp_path, resume=True,
                             progress=False)
    states_equal(resumed.state, full_run.state)
    assert (tmp_path / "metrics.csv").read_text() == (full_run.run_dir / "metrics.csv").read_text()


def test_resume_after_a_stop_between_checkpoints_is_bit_identical(full_run, tmp_path):
    """Metrics written after the last checkpoint (a run stopped mid-way) are replaced on resume."""
    cfg = training.RunConfig(epochs=20, **{**SMALL, "checkpoint_every": 10})
    training.train(cfg, tmp_path, progress=False)
    for p in (tmp_path / "checkpoints").iterdir():  # as if stopped after epoch 15
        if p.name == "20":
            __import__("shutil").rmtree(p)
    resumed = training.train(cfg, tmp_path, resume=True, progress=False)
    states_equal(resumed.state, full_run.state)
    assert (tmp_path / "metrics.csv").read_text() == (full_run.run_dir / "metrics.csv").read_text()


def test_chunk_size_does_not_change_the_run(full_run, tmp_path):
    cfg = training.RunConfig(epochs=20, **{**SMALL, "chunk_epochs": 20, "checkpoint_every": 20})
    states_equal(training.train(cfg, tmp_path, progress=False).state, full_run.state)


def test_first_chains_of_a_larger_run_equal_a_smaller_run(full_run, tmp_path):
    large = training.train(training.RunConfig(epochs=20, **{**SMALL, "chains": 8}), tmp_path, progress=False)
    states_equal(jax.tree.map(lambda x: x[:, :4], large.state), full_run.state)


def test_one_device_gives_the_same_run_as_two(full_run, tmp_path):
    """The chain axis is sharded over the local devices: 1 and 2 devices give bit-identical runs.

    The session runs ``devices.use_cpu_cores()`` (2 devices on 2 cores); a
    subprocess runs the same config with the other count, forced by
    ``XLA_FLAGS=--xla_force_host_platform_device_count``, and both the plain
    run and a replica-exchange run with automatic T0 must match.
    """
    from test_exchange import EXCHANGE

    here = len(jax.devices())
    assert here in (1, 2), "the test session should run one CPU device per core (1 or 2 here)"
    other = 1 if here == 2 else 2
    code = ("from mjx_biped.tasks.offline import training; import jax, sys; "
            f"assert len(jax.devices()) == {other}, jax.devices(); "
            f"training.train(training.RunConfig(epochs=20, **{SMALL!r}), sys.argv[1] + '/plain', progress=False); "
            f"training.train(training.RunConfig(epochs=8, **{EXCHANGE!r}), sys.argv[1] + '/exchange', progress=False)")
    env = {**os.environ, "XLA_FLAGS": f"{devices.DEVICE_FLAG}={other}"}
    subprocess.run([sys.executable, "-c", code, str(tmp_path)], check=True, env=env, timeout=300,
                   capture_output=True)
    with Checkpoints(tmp_path / "plain" / "checkpoints") as ckpt:
        states_equal(ckpt.restore(training.abstract_state(full_run.config)), full_run.state)
    cfg = training.RunConfig(epochs=8, **EXCHANGE)
    ours = training.train(cfg, tmp_path / "here", progress=False)
    with Checkpoints(tmp_path / "exchange" / "checkpoints") as ckpt:
        states_equal(ckpt.restore(training.abstract_state(cfg)), ours.state)


def test_use_cpu_cores_compiles_loops_whole_only_where_asked():
    """``devices.LOOP_OPTION`` comes with the devices' flags, for ``whole_loops`` only (the online CLIs); backend
    options or device flags of the caller's own in ``XLA_FLAGS`` win."""
    code = ("import os, sys; from mjx_biped.engine import devices; "
            "devices.use_cpu_cores(whole_loops=sys.argv[1] == 'yes'); print(os.environ.get('XLA_FLAGS', ''))")

    def flags(whole: bool, own: str | None = None) -> str:
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | ({"XLA_FLAGS": own} if own else {})
        return subprocess.run([sys.executable, "-c", code, "yes" if whole else "no"], env=env, check=True,
                              capture_output=True, text=True, timeout=120).stdout.strip()

    assert devices.LOOP_OPTION in flags(True) and devices.THREAD_FLAG in flags(True)
    assert devices.OPTIONS_FLAG not in flags(False) and devices.THREAD_FLAG in flags(False)
    own = f"{devices.OPTIONS_FLAG}=xla_cpu_small_while_loop_byte_threshold=1024"
    assert flags(True, own) == f"{own} {devices.THREAD_FLAG}=false"
    assert flags(True, f"{devices.DEVICE_FLAG}=1") == f"{devices.DEVICE_FLAG}=1"


def test_load_controllers_returns_the_best_networks(full_run, task_fns):
    task, energy, _ = task_fns
    ctrl = training.load_controllers(full_run.run_dir)
    assert ctrl.params.shape == (1, 4, 840) and ctrl.epoch == 20
    w = objective.make_weights()
    e = jax.vmap(energy, (0, None))(ctrl.params[0], w)
    np.testing.assert_allclose(np.asarray(e), np.asarray(ctrl.best_energy[0]), rtol=1e-5)
    assert ctrl(task.postures()).shape == (1, 4, 50, 20)
    for name in ("stable_share", "feasible_share", "min_clearance", "max_range_excess"):
        np.testing.assert_array_equal(getattr(ctrl.report, name)[0], getattr(full_run.report, name))


def test_greedy_run_never_accepts_worse(tmp_path):
    r = training.train(training.RunConfig(epochs=5, greedy=True, **SMALL), tmp_path, progress=False)
    assert int(r.state.worse_accepted.sum()) == 0 and int(r.state.worse.sum()) > 0


def run_cli(capsys, *args):
    try:
        code = anneal.main([*args, "--no-progress"])
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    err = capsys.readouterr().err.strip()
    return code, err


@pytest.mark.parametrize("args,needle", [
    (["--chains", "0"], "--chains"),
    (["--epochs", "-3"], "--epochs"),
    (["-K", "0"], "-K"),
    (["--chunk-epochs", "0"], "--chunk-epochs"),
    (["--delta-t", "0"], "DeltaT"),
    (["--delta-t", "1.2"], "DeltaT"),
    (["--T0", "-1"], "temperatures"),
    (["--T0", "nan"], "--T0"),
    (["--target-energy", "nan"], "--target-energy"),
    (["--alpha", "-0.1"], "--alpha"),
    (["--limits-w=2,-2"], "--limits-w"),
    (["--limits-v=0.5,0.5"], "--limits-v"),
    (["--limits-v=-inf,inf"], "--limits-v"),
    (["--limits-v", "abc"], "--limits-v"),
    (["--seed", "-1"], "--seed"),
    (["--seed", str(2 ** 32)], "--seed"),
    (["--delta-epoch", "3000000000"], "--delta-epoch"),
    (["--hidden", ""], "--hidden"),
    (["--auto-T0", "1.5"], "--auto-T0"),
    (["--auto-T0", "-0.2"], "--auto-T0"),
    (["--auto-T0", "0.8", "--greedy"], "--greedy"),
    (["--auto-T0", "0.8", "--auto-T0-samples", "0"], "--auto-T0-samples"),
    (["--auto-T0", "0.8", "--auto-T0-pilots", "-1"], "--auto-T0-pilots"),
    (["--ladder-rungs", "3"], "--ladder-rungs"),  # 64 chains
    (["--ladder-rungs", "0"], "--ladder-rungs"),
    (["--ladder-rungs", "4", "--ladder-top", "0.5"], "--ladder-top"),
    (["--exchange-every", "5"], "--ladder-rungs"),
    (["--ladder-rungs", "4", "--exchange-every", "-1"], "--exchange-every"),
    (["--energy", "physical"], "--energy"),
    (["--floor-weight", "-1"], "--floor-weight"),
    (["--range-weight", "inf"], "--range-weight"),
    (["--posture-weight", "nan"], "--posture-weight"),
    (["--speculative", "3"], "--speculative"),  # K = 100
    (["--speculative", "0"], "--speculative"),
    (["--adapt-acceptance", "1"], "--adapt-acceptance"),
])
def test_bad_values_exit_2_with_one_line(capsys, tmp_path, args, needle):
    code, err = run_cli(capsys, "--run-dir", str(tmp_path / "new"), *args)
    assert code == 2 and len(err.splitlines()) == 1 and needle in err
    assert not (tmp_path / "new").exists()


def test_resume_of_a_missing_directory(capsys, tmp_path):
    code, err = run_cli(capsys, "--run-dir", str(tmp_path / "nope"), "--resume")
    assert code == 2 and "nothing to resume" in err and len(err.splitlines()) == 1


def test_existing_run_is_never_overwritten_by_mistake(capsys, full_run):
    before = tree_digest(full_run.run_dir)
    for args in (["--epochs", "30"],  # fresh run into a non-empty directory
                 ["--resume", "--hidden", "10"],  # different network shape
                 ["--resume", "--T0", "5"],  # different hyperparameter
                 ["--resume", "--epochs", "10"],  # already past
                 ["--resume", "--overwrite"]):
        code, err = run_cli(capsys, "--run-dir", str(full_run.run_dir), *args)
        assert code == 2 and len(err.splitlines()) == 1, (args, err)
    assert tree_digest(full_run.run_dir) == before


def test_overwrite_replaces_only_run_directories(capsys, tmp_path):
    (tmp_path / "notes.txt").write_text("precious")
    code, err = run_cli(capsys, "--run-dir", str(tmp_path), "--overwrite", "--epochs", "5")
    assert code == 2 and "not a run directory" in err and len(err.splitlines()) == 1
    assert (tmp_path / "notes.txt").read_text() == "precious" and len(list(tmp_path.iterdir())) == 1


@pytest.mark.parametrize("damage", ["no checkpoints", "checkpoints is a file", "no metrics", "bad metrics"])
def test_resume_of_a_damaged_run_changes_nothing(capsys, tmp_path, damage):
    training.train(training.RunConfig(epochs=5, **SMALL), tmp_path, progress=False)
    if damage.startswith("no checkpoints") or damage.startswith("checkpoints is"):
        __import__("shutil").rmtree(tmp_path / "checkpoints")
        if damage == "checkpoints is a file":
            (tmp_path / "checkpoints").write_text("x")
    elif damage == "no metrics":
        (tmp_path / "metrics.csv").unlink()
    else:
        (tmp_path / "metrics.csv").write_text("")
    before = tree_digest(tmp_path)
    code, err = run_cli(capsys, "--run-dir", str(tmp_path), "--resume", "--epochs", "10")
    assert code == 2 and len(err.splitlines()) == 1, err
    assert tree_digest(tmp_path) == before


def test_resume_with_a_checkpoint_of_another_shape(capsys, tmp_path):
    training.train(training.RunConfig(epochs=5, **SMALL), tmp_path, progress=False)
    cfg = (tmp_path / "config.json").read_text().replace('"hidden": [\n    20\n  ]', '"hidden": [\n    10\n  ]')
    assert '"hidden": [\n    10' in cfg
    (tmp_path / "config.json").write_text(cfg)
    code, err = run_cli(capsys, "--run-dir", str(tmp_path), "--resume", "--epochs", "10")
    assert code == 2 and "different configuration" in err and len(err.splitlines()) == 1


def test_resume_of_a_corrupt_checkpoint(capsys, tmp_path):
    training.train(training.RunConfig(epochs=5, **SMALL), tmp_path, progress=False)
    for f in (tmp_path / "checkpoints" / "5").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"\0garbage" * 8)
    with pytest.raises(CheckpointError, match="checkpoint 5 .* is unreadable"):
        training.load_controllers(tmp_path, step=5)  # asked for by step: no fallback
    with pytest.warns(UserWarning, match="checkpoint 5 .* unreadable: using checkpoint 0"):
        assert training.load_controllers(tmp_path).epoch == 0  # the newest intact one
    for f in (tmp_path / "checkpoints" / "0").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"\0garbage" * 8)
    code, err = run_cli(capsys, "--run-dir", str(tmp_path), "--resume", "--epochs", "10")
    assert code == 2 and "unreadable" in err and "no earlier checkpoint is intact" in err and len(err.splitlines()) == 1


def test_cli_process_exit_code_and_no_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "mjx_biped.anneal", "--chains", "0", "--run-dir", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines()[-1].startswith("python -m mjx_biped.anneal: error:")


def test_cli_runs_and_prints_the_summary(capsys, tmp_path):
    code = anneal.main(["--run-dir", str(tmp_path), "--epochs", "5", "--chains", "4", "-K", "10",
                        "--chunk-epochs", "5", "--checkpoint-every", "5", "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0
    for needle in ("best #", "median #", "worst #", "stable", "feasible", "converged", "worse moves accepted",
                   "Eq. 2", str(tmp_path)):
        assert needle in out
    # without --paper: the converging default, and the summary says how it differs from the paper
    assert "--T0 0.0001 (paper: 1000)" in out and "--limits-v -0.2,0.2 (paper: -0.5,0.5)" in out
    assert training.load_config(tmp_path).t0 == 1e-4


def test_paper_flag_gives_the_papers_settings_and_flags_override_it(capsys, tmp_path):
    code = anneal.main(["--paper", "--run-dir", str(tmp_path), "--epochs", "5", "--chains", "4", "-K", "10",
                        "--T0", "5", "--no-progress"])
    out = capsys.readouterr().out
    cfg = training.load_config(tmp_path)
    assert code == 0 and cfg == training.RunConfig(epochs=5, chains=4, k=10, t0=5.0)
    line = next(x for x in out.splitlines() if x.startswith("settings differing"))
    assert "--T0 5 (paper: 1000)" in line and "--limits-v" not in line and "-K 10 (paper: 100)" in line


def test_polish_lowers_the_best_and_chunking_cannot_move_it(tmp_path):
    cfg = training.RunConfig(epochs=5, polish_every=5, polish_steps=20, **SMALL)
    plain = training.train(training.RunConfig(epochs=5, **SMALL), tmp_path / "plain", progress=False)
    polished = training.train(cfg, tmp_path / "polished", progress=False)
    before, after = (np.asarray(r.state.best_energy)[0] for r in (plain, polished))
    assert polished.polishes == 1 and np.all(after <= before) and np.any(after < before)
    moved = (after < before)[:, None]  # a polished chain moves to its polished best; the others stay put
    np.testing.assert_array_equal(np.asarray(polished.state.params)[0], np.where(
        moved, np.asarray(polished.state.best_params)[0], np.asarray(plain.state.params)[0]))
    longer = training.RunConfig(**{**cfg.__dict__, "epochs": 10})
    a = training.train(longer, tmp_path / "a", progress=False)
    b = training.train(training.RunConfig(**{**longer.__dict__, "chunk_epochs": 3}), tmp_path / "b", progress=False)
    states_equal(a.state, b.state)
    assert a.polishes == b.polishes == 2
