"""Several processes on JAX's distributed runtime: two local processes (gloo, localhost) against one.

Each multi-process run goes through ``python -m mjx_biped.launch`` with a
timeout; a process that outlives it is killed with its process group and the
test fails.
"""

import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from test_sweep import tiny_file
from test_training import states_equal, tree_digest

from mjx_biped import sweep
from mjx_biped.cli import anneal, online
from mjx_biped.cli import sweep as sweep_cli
from mjx_biped.runs.checkpoint import Checkpoints
from mjx_biped.sweep.grouping import deal, plan
from mjx_biped.tasks.offline import training
from mjx_biped.tasks.online import env
from mjx_biped.tasks.online import training as online_training

ROOT = pathlib.Path(__file__).resolve().parents[1]
TIMEOUT_S = 120  # one launch: two processes, their compiles and the run
FLAGS = ["--chains", "4", "-K", "10", "--chunk-epochs", "5", "--checkpoint-every", "5", "--no-progress"]
# 2 robots in each of the 3 groups (3 per process), native physics, checkpoints at each 100-cycle chunk
ONLINE = ["--motion", "frontal", "--chains", "2", "--physics", "native", "--chunk-cycles", "100",
          "--checkpoint-every", "100", "--record-every", "25", "--no-progress"]
ONLINE_FILES = ("summary.csv", "groups.csv", "config.json", "buffer.npz", "trajectory.npz")


def launch(*args, command: str = "anneal", n: int = 2, timeout: float = TIMEOUT_S) -> subprocess.CompletedProcess:
    """``python -m mjx_biped.launch -n N -- COMMAND ARGS``, its process group killed after ``timeout``."""
    proc = subprocess.Popen([sys.executable, "-m", "mjx_biped.launch", "-n", str(n), "--", command, *map(str, args)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"the launch did not end within {timeout} s: {args}")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def errors(text: str) -> list[str]:
    return [line for line in text.splitlines() if "error:" in line]


def final_state(run_dir: pathlib.Path, epochs: int):
    cfg = training.load_config(run_dir)
    with Checkpoints(run_dir / "checkpoints", create=False) as ckpt:
        return ckpt.restore(training.abstract_state(cfg), epochs)


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    """The reference: 20 epochs in this process (2 devices here, 1 under ``XLA_FLAGS``; 1 × 1 and 1 × 2
    give the same run, ``test_training.test_one_device_gives_the_same_run_as_two``)."""
    d = tmp_path_factory.mktemp("one") / "run"
    assert anneal.main([*FLAGS, "--epochs", "20", "--run-dir", str(d)]) == 0
    return d


@pytest.mark.timeout(3 * TIMEOUT_S)
def test_two_processes_killed_and_resumed_give_the_one_process_run(one_process, tmp_path, capsys):
    """2 processes × 1 device, killed after a checkpoint and resumed by 2 processes: the same metrics,
    summary and final state as 1 process uninterrupted; resuming it with 1 process is refused."""
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "mjx_biped.launch", "-n", "2", "--", "anneal", "--epochs", "20",
                             "--run-dir", str(killed), *FLAGS], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.monotonic() + TIMEOUT_S
    while not (killed / "checkpoints" / "5").is_dir() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    steps = Checkpoints(killed / "checkpoints", create=False).all_steps()
    assert 5 in steps and 20 not in steps, f"the kill did not land mid-run: checkpoints {steps}"

    before = tree_digest(killed)
    capsys.readouterr()
    assert anneal.main(["--resume", "--run-dir", str(killed), "--no-progress"]) == 2
    line, = errors(capsys.readouterr().err)
    assert "made by 2 processes" in line and tree_digest(killed) == before

    resumed = launch("--resume", "--run-dir", killed, "--no-progress")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"run directory: {killed}" in resumed.stdout  # process 0's summary table
    for name in ("metrics.csv", "summary.csv", "config.json"):
        assert (killed / name).read_text() == (one_process / name).read_text(), name
    states_equal(final_state(killed, 20), final_state(one_process, 20))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_process(i: int, port: int, *args, command: str = "anneal") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", f"mjx_biped.{command}", *map(str, args), "--coordinator",
                             f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})


def finish(procs: list[subprocess.Popen], timeout: float) -> list[tuple[int, str]]:
    """Every process's exit code and stderr; all are killed (and the test fails) after ``timeout``."""
    try:
        errs = [p.communicate(timeout=timeout)[1] for p in procs]
        return [(p.returncode, err) for p, err in zip(procs, errs)]
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail(f"a process did not end within {timeout} s")
    finally:
        for p in procs:
            p.wait()


@pytest.mark.timeout(TIMEOUT_S)
def test_unreachable_coordinator_and_mismatched_configs_end_every_process(tmp_path):
    """No coordinator within --join-timeout: one line, exit 2.  Processes given different configs: one
    line on each, exit 2, no run directory written (anneal and online)."""
    lone = [start_process(1, free_port(), "--join-timeout", 3, "--run-dir", tmp_path / f"lone-{c}", command=c)
            for c in ("anneal", "online")]
    port, online_port = free_port(), free_port()
    pair = [start_process(i, port, "--run-dir", tmp_path / "pair", *FLAGS[:-1], "--seed", i) for i in (0, 1)]
    online_pair = [start_process(i, online_port, "--run-dir", tmp_path / "online-pair", *ONLINE, "--seed", i,
                                 command="online") for i in (0, 1)]
    for code, err in finish([*lone, *pair, *online_pair], TIMEOUT_S - 10):
        assert code == 2, err[-2000:]
        line, = errors(err)
        assert "could not join" in line or "different configs" in line
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("flags, says", [
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"], "--process-id must be in"),
    (["--coordinator", "127.0.0.1", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--num-processes", "2"], "go together"),
    (["--join-timeout", "0"], "--join-timeout"),
])
@pytest.mark.parametrize("cli", [anneal, online], ids=["anneal", "online"])
def test_bad_cluster_flags_are_one_line(cli, flags, says, tmp_path, capsys):
    assert cli.main([*flags, "--run-dir", str(tmp_path / "r"), "--no-progress"]) == 2
    line, = errors(capsys.readouterr().err)
    assert says in line and not (tmp_path / "r").exists()


def test_launcher_bad_input_is_one_line():
    for args in (["-n", "0", "anneal"], ["-n", "2", "anneal", "--process-id", "1"], ["-n", "2", "train"],
                 ["-n", "2", "retrain"]):
        done = subprocess.run([sys.executable, "-m", "mjx_biped.launch", *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) <= 2, done.stderr
        assert "error:" in done.stderr.strip().splitlines()[-1]


def test_groups_are_dealt_in_whole_rounds_by_work_and_the_rest_shared(tmp_path):
    """``grouping.deal``: each group to the least loaded process, the most work first; fewer left than processes
    are shared (sharded over all); one process computes everything alone."""
    sw = sweep.load(tiny_file(tmp_path))
    g = plan(sw)  # 4 groups of equal work
    assert deal(sw, g, 1) == ((g,), ())
    assert deal(sw, g, 2) == (((g[0], g[2]), (g[1], g[3])), ())
    assert deal(sw, g, 3) == (((g[0],), (g[1],), (g[2],)), (g[3],))
    assert deal(sw, g, 5) == (((),) * 5, g)
    big = (*g[:3], g[3]._replace(slots=3 * g[3].slots))  # 3 units of work against 1 each
    assert deal(sw, big, 2) == (((big[3],), big[:3]), ())


@pytest.mark.timeout(3 * TIMEOUT_S)
def test_a_sweep_over_two_processes_resumes_and_equals_one_process(tmp_path):
    """3 groups over 2 processes: stopped after 2 (dealt one to each process, each saving its own) and resumed
    (the last group sharded over both), the sweep's tables equal a 1-process sweep's; nothing is recomputed."""
    def make(name):  # 5 settings, 2 per group; the same sweep name (it heads REPORT.md) in two folders
        (tmp_path / name).mkdir()
        return (tiny_file(tmp_path / name, "tiny", t0="[0.001, 0.1, 1.0, 1000.0]", delta_epoch="[0]"),
                tmp_path / name / "tiny")

    one, one_out = make("one")
    assert sweep_cli.main([str(one), "--no-progress"]) == 0
    two, two_out = make("two")
    first = launch(two, "--no-progress", "--max-groups", 2, command="sweep")
    assert first.returncode == 0, first.stderr[-2000:]
    assert "3 to run (1+1 dealt to the 2 processes, 0 sharded over all)" in first.stdout
    done = sorted((two_out / "groups").iterdir())
    before = [f.read_bytes() for f in done]
    second = launch(two, "--no-progress", command="sweep")
    assert second.returncode == 0, second.stderr[-2000:]
    assert "2 done, 1 to run (0+0 dealt to the 2 processes, 1 sharded over all)" in second.stdout
    assert [f.read_bytes() for f in done] == before
    for name in ("summary.csv", "REPORT.md"):
        assert (two_out / name).read_text() == (one_out / name).read_text(), name


def online_state(run_dir: pathlib.Path, cycle: int):
    """The robots of an online run's checkpoint at ``cycle``, every leaf as NumPy (keys as their data)."""
    cfg = online_training.load_config(run_dir)
    robots, at = online_training.restore(run_dir, cfg, env.make(cfg.controller), cfg.settings(), cycle)
    assert at == cycle
    return [np.asarray(x) for x in jax.tree.leaves(robots._replace(chain=robots.chain._replace(
        key=jax.random.key_data(robots.chain.key))))]


@pytest.mark.timeout(3 * TIMEOUT_S)
def test_online_over_two_processes_stopped_and_resumed_equals_one_process(tmp_path, capsys):
    """2 processes × 1 device (native physics: each process steps its own robots), stopped at 100 cycles and
    resumed to 200 by 2 processes: summary, closing table, buffer, trajectory and final robots bit for bit
    those of 1 process × 2 devices uninterrupted; resuming it with 1 process is refused, nothing changed."""
    one, two = tmp_path / "one", tmp_path / "two"
    assert online.main([*ONLINE, "--max-cycles", "200", "--run-dir", str(one)]) == 0
    first = launch(*ONLINE, "--max-cycles", 100, "--run-dir", two, command="online")
    assert first.returncode == 0, first.stderr[-2000:]
    assert "100 cycles" in first.stdout and (two / "processes.json").is_file()

    before = tree_digest(two)
    capsys.readouterr()
    assert online.main(["--resume", "--run-dir", str(two), "--max-cycles", "200", "--no-progress"]) == 2
    line, = errors(capsys.readouterr().err)
    assert "made by 2 processes" in line and tree_digest(two) == before

    resumed = launch("--resume", "--run-dir", two, "--max-cycles", 200, "--no-progress", command="online")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"run directory {two}" in resumed.stdout  # process 0's closing lines
    for name in ONLINE_FILES:
        assert (two / name).read_bytes() == (one / name).read_bytes(), name
    for a, b in zip(online_state(two, 200), online_state(one, 200)):
        np.testing.assert_array_equal(a, b)
