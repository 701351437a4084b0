"""Run directories and the run loop: atomic writes, logs rewound on resume, checkpoints by path name,
and the chunk, checkpoint and stop rules of ``loop.run``."""

import dataclasses
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_biped.runs import loop, rundir
from mjx_biped.runs.checkpoint import CheckpointError, Checkpoints, to_disk
from mjx_biped.runs.rundir import ConfigError, CsvLog, NpzLog, RunDir


@dataclasses.dataclass(frozen=True)
class Cfg(rundir.JsonConfig):
    steps: int = 10
    sizes: tuple[int, ...] = (1, 2)


class Inner(NamedTuple):
    params: jax.Array
    key: jax.Array


class Outer(NamedTuple):
    chain: Inner
    data: dict
    empty: jax.Array


def _tree(seed: int = 0) -> Outer:
    return Outer(chain=Inner(params=jnp.arange(6.0).reshape(2, 3) + seed, key=jax.random.key(seed)),
                 data={"qpos": jnp.full((2,), seed, jnp.int32), "parts": [jnp.ones(3), jnp.zeros((4,))]},
                 empty=jnp.zeros((2, 0), jnp.float32))


# ---------------------------------------------------------------- atomic writes


def test_atomic_write_replaces_the_file_or_leaves_it(tmp_path):
    path = tmp_path / "a.csv"
    rundir.write_text(path, "old")

    def half(tmp):
        tmp.write_text("half writ")
        raise RuntimeError("stopped")
    with pytest.raises(RuntimeError):
        rundir.atomic_write(path, half)
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["a.csv"]
    seen = []
    rundir.atomic_write(path, lambda tmp: (seen.append(tmp), tmp.write_text("new")))
    assert path.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["a.csv"]
    assert seen[0].parent == tmp_path and seen[0].suffix == ".csv"  # same directory, same suffix


# ---------------------------------------------------------------- logs


def test_csv_log_is_truncated_to_the_restored_step(tmp_path):
    log = CsvLog(tmp_path / "metrics.csv", ("epoch", "chain", "energy"))
    log.create()
    log.append([e, c, f"{e * 0.5:.7g}"] for e in range(1, 6) for c in range(2))
    full = log.path.read_text()
    rewind = log.rewind(3)
    assert log.path.read_text() == full  # nothing changes until the rewind is applied
    rewind()
    rows = log.path.read_text().splitlines()
    assert rows[0] == "epoch,chain,energy" and [r.split(",")[0] for r in rows[1:]] == ["1", "1", "2", "2", "3", "3"]
    assert full.startswith(log.path.read_text())


@pytest.mark.parametrize("text", ["", "step,chain,energy\n1,0,2\n", "epoch,chain,energy\nx,0,1\n"])
def test_a_damaged_csv_log_refuses_to_rewind(tmp_path, text):
    log = CsvLog(tmp_path / "metrics.csv", ("epoch", "chain", "energy"))
    log.path.write_text(text)
    with pytest.raises(ConfigError, match="missing or damaged"):
        log.rewind(3)
    assert log.path.read_text() == text


def test_npz_log_drops_the_chunks_written_after_the_step(tmp_path):
    log = NpzLog(tmp_path / "records")
    log.create()
    for step in (0, 10, 20):
        log.write(step, {"x": np.full((10, 2), step)})
    assert sorted(p.name for p in log.directory.iterdir()) == ["000000000.npz", "000000010.npz", "000000020.npz"]
    assert log.read()["x"].shape == (30, 2)
    rewind = log.rewind(20)
    assert len(log.parts()) == 3
    rewind()
    np.testing.assert_array_equal(log.read()["x"][:, 0], np.repeat([0, 10], 10))
    assert NpzLog(tmp_path / "none").read() == {}


# ---------------------------------------------------------------- run directories


def test_run_dir_create_resume_and_the_overwrite_rule(tmp_path):
    path = tmp_path / "run"
    log = CsvLog(path / "metrics.csv", ("step", "value"))
    rd = RunDir(path, logs=(log,))
    rd.create(Cfg(), overwrite=False)
    assert rd.read_config(Cfg) == Cfg() and log.path.read_text().strip() == "step,value"
    log.append([s, s * s] for s in range(1, 9))
    with pytest.raises(ConfigError, match="--resume to continue it"):
        rd.create(Cfg(), overwrite=False)
    with pytest.raises(ConfigError, match="the run is already at epoch 8, past --epochs 5"):
        rd.resume(Cfg(steps=5), 8, 5, "epoch", "--epochs")
    assert rd.read_config(Cfg) == Cfg() and len(log.path.read_text().splitlines()) == 9  # unchanged
    rd.resume(Cfg(steps=20), 4, 20, "epoch", "--epochs")
    assert json.loads((path / "config.json").read_text())["steps"] == 20
    assert log.path.read_text().splitlines()[-1] == "4,16"
    rd.create(Cfg(steps=3), overwrite=True)
    assert rd.read_config(Cfg) == Cfg(steps=3) and log.path.read_text().strip() == "step,value"
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("precious")
    with pytest.raises(ConfigError, match="not a run directory"):
        RunDir(tmp_path / "other").create(Cfg(), overwrite=True)
    assert (tmp_path / "other" / "notes.txt").read_text() == "precious"


# ---------------------------------------------------------------- checkpoints


def test_checkpoints_are_keyed_by_path_names_and_round_trip(tmp_path):
    tree = _tree(3)
    assert list(to_disk(tree)) == ["chain/params", "chain/key", "data/parts/0", "data/parts/1", "data/qpos"]
    with Checkpoints(tmp_path / "ck") as ckpt:
        ckpt.save(5, tree)
        back = ckpt.restore(jax.eval_shape(_tree))
    np.testing.assert_array_equal(jax.random.key_data(back.chain.key), jax.random.key_data(tree.chain.key))
    for a, b in zip(jax.tree.leaves(back._replace(chain=back.chain._replace(key=None))),
                    jax.tree.leaves(tree._replace(chain=tree.chain._replace(key=None)))):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    assert back.empty.shape == (2, 0) and back.empty.dtype == jnp.float32  # not on disk, restored as zeros


def test_a_checkpoint_of_another_shape_is_refused(tmp_path):
    with Checkpoints(tmp_path / "ck") as ckpt:
        ckpt.save(0, _tree())
        other = jax.eval_shape(lambda: _tree()._replace(data={**_tree().data, "qpos": jnp.zeros(3, jnp.int32)}))
        with pytest.raises(CheckpointError, match="data/qpos, expected .3,.: it was made with a different"):
            ckpt.restore(other)
    with pytest.raises(CheckpointError, match="no checkpoint directory"):
        Checkpoints(tmp_path / "none", create=False)


def _damage(step_dir):
    """Truncates every data file of a checkpoint to half its length."""
    for f in (x for x in step_dir.rglob("*") if x.is_file() and x.stat().st_size > 8):
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def test_a_damaged_newest_checkpoint_falls_back_to_the_newest_intact_one(tmp_path):
    with Checkpoints(tmp_path / "ck") as ckpt:
        for step in (10, 20, 30):
            ckpt.save(step, _tree(step))
    _damage(tmp_path / "ck" / "30")
    with Checkpoints(tmp_path / "ck", create=False) as ckpt:
        with pytest.warns(UserWarning, match="checkpoint 30 .* unreadable: using checkpoint 20"):
            back = ckpt.restore(jax.eval_shape(_tree))
        assert ckpt.restored_step == 20
        np.testing.assert_array_equal(back.data["qpos"], _tree(20).data["qpos"])
        with pytest.raises(CheckpointError, match="checkpoint 30 .* is unreadable"):
            ckpt.restore(jax.eval_shape(_tree), 30)  # asked for by step: no fallback
        ckpt.save(30, _tree(31))  # the resumed run saves over the damaged step
        np.testing.assert_array_equal(ckpt.restore(jax.eval_shape(_tree)).data["qpos"], _tree(31).data["qpos"])


def test_every_checkpoint_damaged_is_one_error(tmp_path):
    with Checkpoints(tmp_path / "ck") as ckpt:
        for step in (1, 2):
            ckpt.save(step, _tree(step))
    for step in ("1", "2"):
        _damage(tmp_path / "ck" / step)
    with Checkpoints(tmp_path / "ck", create=False) as ckpt:
        with pytest.raises(CheckpointError, match="checkpoint 1 .* unreadable.*no earlier checkpoint is intact"):
            ckpt.restore(jax.eval_shape(_tree))


# ---------------------------------------------------------------- the loop


def test_aligned_chunks_end_at_every_multiple_and_at_the_total():
    chunk = loop.aligned_chunks(10, 35, 4)
    steps, step = [], 3
    while step < 35:
        step += chunk(step)
        steps.append(step)
    assert steps == [4, 8, 10, 12, 16, 20, 24, 28, 30, 32, 35]


def _counting(state, n):
    """A chunk of n steps: the state counts steps, the outputs are the steps' numbers."""
    return state + n, np.arange(state + 1, state + n + 1)


def _trace(start=0, total=23, chunk=None, stop=None, every=10):
    seen = {"sink": [], "after": [], "saved": [], "bar": []}
    done = loop.run(start, start, total, _counting, chunk or loop.aligned_chunks(5, total),
                    sink=lambda step, out: seen["sink"].append((step, list(out))),
                    after_chunk=lambda s, step: seen["after"].append(step) or s,
                    checkpoint=loop.Checkpointing(every=every, save=lambda step, s: seen["saved"].append((step, s))),
                    stop=stop, progress=lambda n, s, out: seen["bar"].append(n))
    return done, seen


def test_the_loop_runs_chunks_sinks_hooks_and_checkpoints_in_order():
    done, seen = _trace()
    assert done == loop.Finished(state=23, step=23, outputs=done.outputs) and list(done.outputs) == [21, 22, 23]
    assert [s for s, _ in seen["sink"]] == [0, 5, 10, 15, 20]
    assert sum((out for _, out in seen["sink"]), []) == list(range(1, 24))
    assert seen["after"] == [5, 10, 15, 20, 23] and seen["bar"] == [5, 5, 5, 5, 3]
    assert seen["saved"] == [(10, 10), (20, 20), (23, 23)]  # each multiple of 10, and the end


def test_a_resumed_loop_continues_where_the_whole_one_went():
    whole, seen = _trace()
    first, _ = _trace(total=12)
    resumed, seen_resumed = _trace(start=first.step)
    assert resumed.state == whole.state
    assert [s for s, _ in seen_resumed["sink"]] == [12, 15, 20]  # realigned on the chunk length


def test_the_loop_stops_on_the_predicate_and_saves_there():
    done, seen = _trace(stop=lambda s: s >= 7)
    assert done.step == 10 and seen["saved"] == [(10, 10)]
    done, seen = _trace(stop=lambda s: s >= 6, every=100)
    assert done.step == 10 and seen["saved"] == [(10, 10)]  # saved on stop, not on a multiple
    done, seen = _trace(start=5, stop=lambda s: True)
    assert done == loop.Finished(state=5, step=5, outputs=None) and seen["saved"] == []


def test_a_chunk_rule_of_zero_ends_the_run():
    done, seen = _trace(chunk=lambda step: min(4, 23 - step) // 2 * 2)  # whole pairs only
    assert done.step == 22 and seen["bar"] == [4] * 5 + [2] and seen["saved"] == [(12, 12), (20, 20)]


@pytest.mark.parametrize("text, message", [
    ("[1, 2]", "holds a JSON list, not an object"),
    ('{"chains": "many"}', 'chains = "many" is not a int'),
    ('{"chains": true}', "chains = true is not a int"),
    ('{"limits_v": [1]}', "limits_v = \\[1\\] is not a pair"),
    ('{"hidden": [2.5]}', "hidden = \\[2.5\\] is not a widths"),
    ('{"chains": null}', "chains = null is not a int"),
    ('{"nope": 1}', "unknown keys \\['nope'\\]"),
    ("{", "is unreadable"),
])
def test_a_damaged_config_json_is_one_error(tmp_path, text, message):
    from mjx_biped.tasks.offline.config import RunConfig

    tagged = lambda text: text.replace("{", '{"format": "RunConfig/1", ', 1) if len(text) > 1 else text
    (tmp_path / "config.json").write_text(tagged(text))
    with pytest.raises(ConfigError, match=message):
        rundir.load_config(tmp_path, RunConfig)
    (tmp_path / "config.json").write_text(tagged('{"t_reheat": null, "t0": 5}'))
    assert rundir.load_config(tmp_path, RunConfig).t_reheat is None  # None where the field is optional


def test_the_watchdog_ends_a_stalled_chunk_with_one_line_and_leaves_a_fast_one_alone(tmp_path):
    import subprocess
    import sys

    fast = loop.run(0, 0, 3, lambda s, n: (s + n, None), lambda s: 1, watchdog=loop.Watchdog(seconds=30, what="t"))
    assert fast.step == 3
    code = ("import time; from mjx_biped.runs import loop; "
            "loop.run(0, 0, 5, lambda s, n: (time.sleep(60 if s else 0) or s + n, None), lambda s: 1, "
            "watchdog=loop.Watchdog(seconds=1.0, what='demo run'))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == loop.EXIT_CODE
    assert p.stderr.strip() == ("demo run: no progress for 1 s in the chunk from step 1 (a hang?); stopped, "
                                "the last checkpoint is intact")


def test_an_unwritable_destination_is_one_error_before_anything_is_made(tmp_path):
    import os

    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="cannot write .*file/run: .*file is not a writable directory"):
        rundir.check_destination(tmp_path / "file" / "run", overwrite=False)
    assert not (tmp_path / "file" / "run").exists()
    locked = tmp_path / "locked"
    locked.mkdir()
    os.chmod(locked, 0o500)
    try:
        if not os.access(locked, os.W_OK):  # root ignores permission bits: then only the case above applies
            with pytest.raises(ConfigError, match="cannot write .*locked/run: .*locked is not a writable directory"):
                rundir.check_destination(locked / "run", overwrite=False)
    finally:
        os.chmod(locked, 0o700)


@pytest.mark.parametrize("kind", ["offline", "online"])
def test_runs_check_their_destination_before_compiling(tmp_path, monkeypatch, kind):
    if kind == "offline":
        from mjx_biped.tasks.offline import training as runs
        from mjx_biped.tasks.offline.config import RunConfig as Config
        monkeypatch.setattr(runs, "make_engine", lambda *a: pytest.fail("compiled before checking"))
        go = lambda path, **kw: runs.train(Config(chains=2, epochs=1), path, progress=False, **kw)
    else:
        from mjx_biped.tasks.online import training as runs
        from mjx_biped.tasks.online.config import OnlineConfig as Config
        monkeypatch.setattr(runs.env, "make", lambda *a: pytest.fail("compiled before checking"))
        go = lambda path, **kw: runs.run(Config(chains=1, max_cycles=25), path, progress=False, **kw)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="cannot write .*file/run: .*file is not a writable directory"):
        go(tmp_path / "file" / "run")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("x")
    with pytest.raises(ConfigError, match="is not empty"):
        go(tmp_path / "full")
    with pytest.raises(ConfigError, match="no config.json"):
        go(tmp_path / "none", resume=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "full"]
    assert [p.name for p in (tmp_path / "full").iterdir()] == ["notes.txt"]


def test_a_watchdog_of_zero_minutes_is_none():
    assert loop.watchdog(0.0, "x") is None
    assert loop.watchdog(1.5, "x") == loop.Watchdog(seconds=90.0, what="x")


def test_resuming_a_finished_offline_run_changes_nothing_and_a_lost_summary_comes_back_equal(tmp_path, capsys):
    from mjx_biped.cli import anneal

    args = ["--run-dir", str(tmp_path / "r"), "--chains", "4", "--epochs", "10", "--chunk-epochs", "5", "-K", "10",
            "--hidden", "4", "--no-progress"]
    assert anneal.main(args) == 0
    files = {p: p.read_bytes() for p in (tmp_path / "r").rglob("*") if p.is_file()}
    capsys.readouterr()
    assert anneal.main([*args, "--resume", "--chunk-epochs", "2"]) == 0
    assert "nothing was run or changed" in capsys.readouterr().out
    assert {p: p.read_bytes() for p in (tmp_path / "r").rglob("*") if p.is_file()} == files
    summary = tmp_path / "r" / "summary.csv"
    summary.unlink()  # killed after the last checkpoint, before the summary
    assert anneal.main([*args, "--resume"]) == 0
    assert summary.read_bytes() == files[summary]


@pytest.mark.parametrize("argv", [["anneal", "--chains", "100000000"], ["anneal", "--chains", "2", "--hidden", "100000000"],
                                  ["online", "--chains", "10000000"]])
def test_a_run_that_cannot_fit_is_refused_before_anything_is_allocated(tmp_path, capsys, argv):
    from mjx_biped.cli import anneal, online

    main = {"anneal": anneal.main, "online": online.main}[argv[0]]
    assert main([*argv[1:], "--run-dir", str(tmp_path / "r"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "GiB available" in err and "needs about" in err
    assert not (tmp_path / "r").exists()
