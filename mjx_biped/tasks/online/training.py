"""Online balance training in MJX physics (Algorithms 3-5) from the shell, and its run directory.

    python -m mjx_biped.online --motion frontal --chains 8
    python -m mjx_biped.online --run-dir runs/o --resume --max-cycles 60000

Robots come in perturbation groups that run side by side in one compiled
program: clean, tilted floor (``--tilt-deg``, 0 leaves the group out) and the
sphere on the right forearm (``--added-mass``, 0 leaves it out), ``--chains``
robots each.  A run directory holds ``config.json``, orbax checkpoints of every
robot's whole state, ``records/`` (the subsampled trajectories, one file per
chunk), and at the end ``trajectory.npz``, ``buffer.npz`` (Algorithm 4's
pairs), ``summary.csv`` (one row per robot), ``groups.csv`` (the closing
table) and the figures.  Bad input prints one line and exits with code 2,
changing nothing on disk.

With several processes (``engine.distributed``) the robots are sharded over
every process's devices (each process steps its own: natively its own MuJoCo
calls); process 0 writes the run directory, the processes save and restore
the checkpoints together.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import pathlib
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_biped.engine import distributed, sa
from mjx_biped.engine.keys import chain_keys
from mjx_biped.robot import model
from mjx_biped.runs import checkpoint, formats, loop, resources, rundir
from mjx_biped.runs.fields import ConfigError
from mjx_biped.tasks.online import env, physics, task
from mjx_biped.tasks.online.config import DT, OnlineConfig
from mjx_biped.viz import plots


class Result(NamedTuple):
    run_dir: pathlib.Path
    config: OnlineConfig
    robots: env.Robot  # leaves [R, ...]
    table: list[dict]  # the closing table, one dict per group
    seconds: float
    cycles_run: int
    finished: bool = False  # a resume found the run finished: nothing was run or written


@functools.partial(jax.jit, static_argnums=(0, 1))
def robot_keys(seed: int, n: int) -> jax.Array:
    """The robots' keys ``[n]`` (``chain_keys`` of one setting), as one program: op by op they compile ~10."""
    return chain_keys(seed, 1, n)[0]


def init_robots(config: OnlineConfig, online: env.Online, settings: task.Settings) -> env.Robot:
    return online.init(robot_keys(config.seed, settings.delta_c.shape[0]), settings)


def robot_shapes(config: OnlineConfig, online: env.Online, settings: task.Settings) -> env.Robot:
    """``init_robots``' shapes (``Online.shapes``): nothing allocated, the trace its call reuses."""
    return online.shapes(robot_keys(config.seed, settings.delta_c.shape[0]), settings)


def batch_settings(config: OnlineConfig) -> task.Settings:
    """``config.settings()`` as one compiled program (op by op it compiles ~20), on the host: the loop's first
    placement then slices NumPy arrays onto the devices instead of compiling a reshard for each leaf."""
    return distributed.host(jax.jit(config.settings)())


def abstract_batch(config: OnlineConfig, online: env.Online) -> tuple[env.Robot, task.Settings]:
    """The shapes of the robots and their settings ``[R, ...]``, with nothing allocated or compiled.

    The settings' shapes come from one robot per group; the robots' from
    tracing ``online.init`` on the whole batch (``Online.shapes``), the trace that its call reuses.
    """
    one = jax.eval_shape(dataclasses.replace(config, chains=1).settings)  # [groups, ...]
    n = config.chains * len(config.groups())
    settings = jax.tree.map(lambda x: jax.ShapeDtypeStruct((n, *x.shape[1:]), x.dtype), one)
    return robot_shapes(config, online, settings), settings


def robot_bytes(config: OnlineConfig, online: env.Online) -> float:
    """Bytes of one robot's state and settings (shapes only: nothing is allocated)."""
    one = dataclasses.replace(config, chains=1)
    return resources.nbytes(abstract_batch(one, online)) / len(one.groups())


def _check_memory(config: OnlineConfig, online: env.Online) -> tuple[env.Robot, task.Settings]:
    """Refuses a batch that cannot fit (its robots and settings, ``abstract_batch``); returns their shapes."""
    robots = config.chains * len(config.groups())
    shapes = abstract_batch(config, online)
    resources.check(resources.nbytes(shapes), f"{robots:,} robots", "use fewer --chains")
    return shapes


def run_directory(run_dir: str | pathlib.Path) -> rundir.RunDir:
    """An online run directory: ``config.json``, ``checkpoints/`` and the ``records/`` log."""
    path = pathlib.Path(run_dir)
    return rundir.RunDir(path, logs=(rundir.NpzLog(path / "records"),))


def _on_disk(robots, cycle) -> dict:
    """A checkpoint: the robots' whole state (``Checkpoints`` keys it ``robots/chain/params``, ...) and the cycle."""
    return {"robots": robots, "cycle": jnp.int32(cycle)}


def load_config(run_dir: pathlib.Path) -> OnlineConfig:
    """The ``OnlineConfig`` a run directory was made with (one whose config.json predates
    ``physics`` was run in MJX, the only backend then)."""
    config = rundir.load_config(run_dir, OnlineConfig)
    if config.physics == "auto":
        config = dataclasses.replace(config, physics="mjx")
    return config


def restore(run_dir: pathlib.Path, config: OnlineConfig, online: env.Online,
            settings: task.Settings, step: int | None = None) -> tuple[env.Robot, int]:
    """The robots of checkpoint ``step`` (default: the latest) of a run, and its cycle."""
    abstract = jax.eval_shape(_on_disk, robot_shapes(config, online, settings), 0)
    with run_directory(run_dir).checkpoints(create=False) as ckpt:
        disk = ckpt.restore(abstract, step)
    return disk["robots"], int(disk["cycle"])


def chunk_rule(config: OnlineConfig) -> Callable[[int], int]:
    """Chunks of ``chunk_cycles`` from the current cycle, cut to whole ``record_every`` samples (0: too few left)."""
    def chunk(cycle: int) -> int:
        n = min(config.chunk_cycles, config.max_cycles - cycle)
        return n - n % config.record_every
    return chunk


def decided(robots: env.Robot) -> bool:
    """Every robot has a verdict (none is still running); several processes: every process calls it together."""
    return not (distributed.host(robots.status) == task.Verdict.RUNNING).any()


def run(config: OnlineConfig, run_dir: str | pathlib.Path, resume: bool = False, overwrite: bool = False,
        progress: bool = True, params: jax.Array | None = None) -> Result:
    """Runs (or resumes) online training into ``run_dir``; see the module docstring for its files.

    ``params`` (``[P]``, fresh runs only) replaces every robot's initial networks,
    e.g. retrained ones driven with ``max_epochs = 0``.  ``config.physics`` is
    resolved (``auto`` → native or mjx) before it is stored; a run resumes
    only with the backend it was made with (a ``ConfigError`` otherwise).
    """
    config.validate()
    config = config.resolved()
    rd = run_directory(run_dir)
    rd.check(resume, overwrite)  # before any compile
    if resume:
        made = load_config(rd.path).physics
        if made != config.physics:
            raise ConfigError(f"{rd.path} was made with --physics {made}; it cannot resume with {config.physics} "
                              f"(the physics state differs)")
    online = env.make(config.controller)
    shapes = _check_memory(config, online)
    # A fresh run's first chunk compiles on a thread (XLA releases the GIL) while the robots are made: the
    # chunk's compile is the largest single cost of a default run. Several processes compile in the loop.
    ahead = concurrent.futures.ThreadPoolExecutor(1) if not resume and distributed.process_count() == 1 else None
    compiling = ahead and ahead.submit(online.prepare, *shapes, chunk_rule(config)(0))
    settings = batch_settings(config)
    if resume:
        robots, cycle = restore(rd.path, config, online, settings)
        if (cycle >= config.max_cycles or decided(robots)) and rd.summarised():
            # A finished run: nothing to run or write (its files stay byte for byte as they are).
            return Result(run_dir=rd.path, config=config, robots=robots, seconds=0.0, cycles_run=0,
                          table=closing_table(config, robots, cycle), finished=True)
        rd.resume(config, cycle, config.max_cycles, "cycle", "--max-cycles")
    else:
        rd.create(config, overwrite)
        robots, cycle = init_robots(config, online, settings), 0
        if params is not None:
            chain = robots.chain._replace(params=jnp.broadcast_to(params, robots.chain.params.shape))
            robots = robots._replace(chain=chain)
        robots = distributed.host(robots)  # on the host, as the settings are (``batch_settings``)
    records, = rd.logs
    n_targets = int(settings.motion.shape[1])

    def postfix(_, records: env.Record) -> dict:
        """From the chunk's last sample, which every process holds whole (the robots may be spread)."""
        status = np.asarray(records.status[-1])
        return dict(target=f"{np.median(np.asarray(records.target_index[-1])) + 1:.0f}/{n_targets}",
                    standing=f"{int(np.sum(status <= task.Verdict.COMPLETED))}/{len(status)}",
                    done=int(np.sum(status == task.Verdict.COMPLETED)))

    if ahead is not None:
        checkpoint.orbax()  # imported while the chunk compiles
        compiling.result()  # its errors are the loop's
        ahead.shutdown()
    t_start = time.perf_counter()
    with rd.checkpoints() as ckpt, loop.progress_bar(config.max_cycles, cycle, "online", "cycle", postfix,
                                                     progress) as bar:
        if not resume:
            ckpt.save(0, _on_disk(robots, 0))
        done = loop.run(robots, cycle, config.max_cycles, lambda r, n: online.run(r, settings, n), chunk_rule(config),
                        sink=lambda c, rec: records.write(c, jax.tree.map(np.asarray, rec)._asdict()),
                        checkpoint=loop.Checkpointing(every=config.checkpoint_every,
                                                      save=lambda c, r: ckpt.save(c, _on_disk(r, c))),
                        stop=decided, progress=bar,
                        watchdog=loop.watchdog(config.watchdog_minutes, "python -m mjx_biped.online"))
    seconds = time.perf_counter() - t_start
    robots = distributed.host(done.state)  # several processes: the robots whole on each
    table = (finish(rd.path, config, robots, settings, done.step) if distributed.is_main()
             else closing_table(config, robots, done.step))
    return Result(run_dir=rd.path, config=config, robots=robots, table=table, seconds=seconds,
                  cycles_run=done.step - cycle)


SUMMARY_FIELDS = ("robot", "group", "status", "cycles", "sim_seconds", "sa_epochs", "worst_excursion",
                  "targets_learned", "longest_wait", "buffer_pairs", "worse_acceptance")


def read_records(run_dir: str | pathlib.Path) -> dict[str, np.ndarray]:
    """The trajectory samples of a run, ``[T, R, ...]`` per ``env.Record`` field."""
    return rundir.NpzLog(pathlib.Path(run_dir) / "records").read()


def closing_table(config: OnlineConfig, robots: env.Robot, cycles: int) -> list[dict]:
    """Per group: completed %, fell %, diverged %, stalled %, timed out %, median cycles to finish, worst excursion."""
    status = np.asarray(robots.status)
    finished = np.asarray(robots.finished)
    worst = np.asarray(robots.worst_excursion)
    table = []
    for g, (name, _, _) in enumerate(config.groups()):
        sl = slice(g * config.chains, (g + 1) * config.chains)
        st, done = status[sl], status[sl] == task.Verdict.COMPLETED
        table.append({
            "group": name, "robots": len(st),
            "completed_pct": 100.0 * done.mean(), "fell_pct": 100.0 * (st == task.Verdict.FELL).mean(),
            "diverged_pct": 100.0 * (st == task.Verdict.DIVERGED).mean(),
            "stalled_pct": 100.0 * (st == task.Verdict.STALLED).mean(),
            "timeout_pct": 100.0 * (st == task.Verdict.RUNNING).mean(),
            "median_cycles": float(np.median(finished[sl][done])) if done.any() else float("nan"),
            "worst_excursion_m": float(worst[sl].max()),
            "cycles_run": cycles})
    return table


# trajectory.npz's column names: ``joints``/``command`` columns, ``output``/``target`` (the eight networks'),
# ``motion``'s (a posture of every DOF), ``root`` (the free joint's qpos).
NAMES = {"joint_names": np.array(model.JOINT_NAMES), "net_joints": np.array(task.NET_JOINTS),
         "dof_names": np.array(model.DOF_NAMES), "root_names": np.array(["x", "y", "z", "qw", "qx", "qy", "qz"])}


def finish(run_dir: pathlib.Path, config: OnlineConfig, robots: env.Robot, settings: task.Settings,
           cycles: int) -> list[dict]:
    """Writes groups.csv, buffer.npz, trajectory.npz, the figures and, last, summary.csv; returns the closing
    table.

    ``trajectory.npz`` holds every ``env.Record`` field ``[T, R, ...]``, the float64 physics state after each
    sample (``time``, ``qpos``, ``qvel``, ``warmstart``: natively MuJoCo's own, bit for bit, so an
    independent MuJoCo re-drives a robot from any sample with the ``command`` of the samples that follow
    when ``record_every`` is 1), each robot's ``motion`` postures ``[R, N, DOFs]`` and the column names.
    """
    r = jax.tree.map(np.asarray, robots._replace(data=None, chain=robots.chain._replace(key=None)))
    names = [g[0] for g in config.groups() for _ in range(config.chains)]
    rows = []
    for i, name in enumerate(names):
        ran = r.finished[i] if r.finished[i] >= 0 else cycles
        rows.append([i, name, task.Verdict(r.status[i]).label, int(ran), f"{ran * DT:.3f}",
                     int(r.chain.epoch[i]), f"{r.worst_excursion[i]:.5f}",
                     int(r.target[i]) + int(r.learned[i]), int(r.longest_wait[i]), int(min(r.buffer.count[i], r.buffer.x.shape[1])),
                     f"{sa.acceptance_rate(r.chain.worse_accepted[i], r.chain.worse[i]):.3f}"])
    table = closing_table(config, robots, cycles)
    rundir.write_csv(run_dir / "groups.csv", list(table[0]), [list(t.values()) for t in table])
    kept = np.minimum(r.buffer.count, r.buffer.x.shape[1])
    rundir.atomic_write(run_dir / "buffer.npz", lambda tmp: np.savez(
        tmp, format=formats.tag("buffer"), x=r.buffer.x, y=r.buffer.y, kept=kept, group=np.array(names)))
    records = read_records(run_dir)
    if records:
        state = physics.decode(config.physics, records.pop("restart"))
        # The figures are drawn on a thread of their own while zlib, which lets go of the GIL, compresses
        # trajectory.npz: the two overlap on two cores.
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            figures = pool.submit(plots.online_figures, records, names, run_dir, delta_c=config.delta_c)
            rundir.atomic_write(run_dir / "trajectory.npz", lambda tmp: np.savez_compressed(
                tmp, format=formats.tag("trajectory"), group=np.array(names), dt=DT, physics=config.physics,
                **records, **state, motion=np.asarray(settings.motion), **NAMES))
        figures.result()
    rundir.write_csv(run_dir / "summary.csv", SUMMARY_FIELDS, rows)  # last: it marks a finished run
    return table


def format_table(table: list[dict]) -> str:
    head = f"{'group':<16}{'robots':>7}{'completed':>11}{'fell':>7}{'diverged':>10}{'stalled':>9}{'timeout':>9}" \
           f"{'median cycles':>15}{'worst COM excursion':>21}"
    rows = [head, "-" * len(head)]
    for t in table:
        rows.append(f"{t['group']:<16}{t['robots']:>7}{t['completed_pct']:>10.0f}%{t['fell_pct']:>6.0f}%"
                    f"{t['diverged_pct']:>9.0f}%{t['stalled_pct']:>8.0f}%{t['timeout_pct']:>8.0f}%"
                    f"{t['median_cycles']:>15.0f}"
                    f"{t['worst_excursion_m']:>+19.4f} m")
    return "\n".join(rows)
