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
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_biped.tasks.online import env, task
from mjx_biped.engine import sa
from mjx_biped.robot import motion, perturbation
from mjx_biped.tasks.offline import objective
from mjx_biped.viz import plots
from mjx_biped.runs import loop, rundir
from mjx_biped.engine.schedule import make_schedule
from mjx_biped.runs.rundir import ConfigError, JsonConfig
from mjx_biped.tasks.offline.training import INT32_MAX

DT = 0.004  # s per control cycle: one physics step of assets/biped.xml


@dataclasses.dataclass(frozen=True)
class OnlineConfig(JsonConfig):
    """Everything that defines an online run.

    Attributes:
      motion: ``frontal``, ``sagittal`` or a ``.npy`` file of postures ``[N, 20]``.
      chains: robots per perturbation group.
      tilt_deg: floor tilt of the tilted group (degrees; 0: no such group).
      added_mass: sphere on the right forearm of the loaded group (kg; 0: no such group).
      seed: root PRNG seed.
      delta_c: Δc, the most a set-point moves per cycle (rad; paper: 0.00007).
      delta_e: Δe, the error under which a target is learned.
      ankle_gain: Algorithm 5's nudge per cycle, as a share of Δc.
      ankle_deadband: Algorithm 5 acts on imbalances above this share of the foot's load.
      t0, delta_t, temp_var, delta_epoch: the SA schedule (T, DeltaT, TempVar, DeltaEpoch).
      limits_w, limits_v: LimitsW (initial weights), LimitsV (proposal step).
      k: K, proposals per SA epoch.
      max_epochs: SA epochs allowed per control cycle (0: drive with fixed networks).
      alpha, beta: α, β of the error.
      hidden: hidden widths of each joint network.
      max_cycles: control cycles to run at most (a robot still running then has timed out).
      record_every: cycles between trajectory samples.
      chunk_cycles: cycles per compiled chunk (progress granularity; a multiple of ``record_every``).
      checkpoint_every: cycles between checkpoints.
    """

    motion: str = "frontal"
    chains: int = 8
    tilt_deg: float = 1.0
    added_mass: float = round(perturbation.PAPER_ADDED_MASS, 3)
    seed: int = 0
    delta_c: float = 7e-5
    delta_e: float = 0.01
    ankle_gain: float = 0.1
    ankle_deadband: float = 0.1
    t0: float = 1e-3
    delta_t: float = 0.85
    temp_var: int = 5
    delta_epoch: int = 100
    limits_w: tuple[float, float] = (-0.1, 0.1)
    limits_v: tuple[float, float] = (-0.05, 0.05)
    k: int = 50
    max_epochs: int = 4
    alpha: float = 0.75
    beta: float = 0.25
    hidden: tuple[int, ...] = (20,)
    max_cycles: int = 40000
    record_every: int = 25
    chunk_cycles: int = 1000
    checkpoint_every: int = 5000

    def validate(self) -> None:
        """Raises ``ConfigError`` with a one-line message naming the bad option."""
        for name in ("chains", "temp_var", "k", "max_cycles", "record_every", "chunk_cycles", "checkpoint_every"):
            if not 1 <= getattr(self, name) <= INT32_MAX:
                raise ConfigError(f"{flag(name)} must be a positive integer, got {getattr(self, name)}")
        if not 0 <= self.max_epochs <= 1000:
            raise ConfigError(f"--max-epochs must be in [0, 1000], got {self.max_epochs}")
        if not 0 <= self.delta_epoch <= INT32_MAX:
            raise ConfigError(f"--delta-epoch must be >= 0 (0 = never reheat), got {self.delta_epoch}")
        if not 0 <= self.seed < 2 ** 32:
            raise ConfigError(f"--seed must be in [0, 2**32), got {self.seed}")
        for name in ("tilt_deg", "added_mass", "delta_c", "delta_e", "ankle_gain", "ankle_deadband", "t0", "delta_t",
                     "alpha", "beta", "limits_w", "limits_v"):
            if not all(math.isfinite(v) for v in np.atleast_1d(getattr(self, name))):
                raise ConfigError(f"{flag(name)} must be finite, got {getattr(self, name)}")
        if self.chunk_cycles % self.record_every:
            raise ConfigError(f"--chunk-cycles must be a multiple of --record-every ({self.record_every}), "
                              f"got {self.chunk_cycles}")
        if not -45 <= self.tilt_deg <= 45:
            raise ConfigError(f"--tilt-deg must be in [-45, 45], got {self.tilt_deg}")
        if min(self.added_mass, self.t0, self.ankle_gain, self.ankle_deadband) < 0 or self.delta_c <= 0 \
                or self.delta_e <= 0:
            raise ConfigError("--added-mass, --T0, --ankle-gain and --ankle-deadband must be >= 0, "
                              "--delta-c and --delta-e > 0")
        if not 0.0 < self.delta_t <= 1.0:
            raise ConfigError(f"--delta-t must be in (0, 1], got {self.delta_t}")
        for name in ("limits_w", "limits_v"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ConfigError(f"{flag(name)} needs low < high, got [{lo}, {hi}]")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError(f"--hidden needs at least one positive width, got {list(self.hidden)}")
        try:
            motion.load(self.motion)
        except ValueError as err:
            raise ConfigError(str(err)) from None

    @property
    def controller(self) -> task.Controller:
        return task.Controller(hidden=tuple(self.hidden), k=self.k, record_every=self.record_every)

    def groups(self) -> list[tuple[str, float, float]]:
        """``(name, tilt_deg, added_mass)`` of each perturbation group."""
        out = [("clean", 0.0, 0.0)]
        if self.tilt_deg:
            out.append((f"tilt {self.tilt_deg:g} deg", self.tilt_deg, 0.0))
        if self.added_mass:
            out.append((f"mass {self.added_mass:g} kg", 0.0, self.added_mass))
        return out

    def settings(self) -> task.Settings:
        """Per-robot settings ``[R]``, groups one after another."""
        groups = self.groups()
        tilt = np.repeat([g[1] for g in groups], self.chains)
        mass = np.repeat([g[2] for g in groups], self.chains)
        n = len(tilt)
        one = task.Settings(
            sa=sa.Settings(schedule=make_schedule(self.t0, self.delta_t, self.temp_var, self.delta_epoch, None),
                           limits_v=jnp.asarray(self.limits_v, jnp.float32), target_energy=jnp.float32(self.delta_e),
                           task=objective.make_weights(self.alpha, self.beta, self.limits_w)),
            delta_c=jnp.float32(self.delta_c), max_epochs=jnp.int32(self.max_epochs),
            ankle_gain=jnp.float32(self.ankle_gain), ankle_deadband=jnp.float32(self.ankle_deadband),
            perturbation=perturbation.make(0.0, 0.0), motion=jnp.zeros(()))
        batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), one)
        motions = np.repeat([motion.load(self.motion, g[1], g[2]) for g in groups], self.chains, axis=0)
        return batched._replace(perturbation=perturbation.make(tilt, mass), motion=jnp.asarray(motions))



FLAGS = {"t0": "--T0", "k": "-K"}
RESUMABLE = {"max_cycles", "chunk_cycles", "checkpoint_every"}


def flag(name: str) -> str:
    return FLAGS.get(name, "--" + name.replace("_", "-"))


class Result(NamedTuple):
    run_dir: pathlib.Path
    config: OnlineConfig
    robots: env.Robot  # leaves [R, ...]
    table: list[dict]  # the closing table, one dict per group
    seconds: float
    cycles_run: int


def init_robots(config: OnlineConfig, online: env.Online, settings: task.Settings) -> env.Robot:
    keys = sa.chain_keys(config.seed, 1, settings.delta_c.shape[0])[0]
    return online.init(keys, settings)


def run_directory(run_dir: str | pathlib.Path) -> rundir.RunDir:
    """An online run directory: ``config.json``, ``checkpoints/`` and the ``records/`` log."""
    path = pathlib.Path(run_dir)
    return rundir.RunDir(path, logs=(rundir.NpzLog(path / "records"),))


def _on_disk(robots, cycle) -> dict:
    """A checkpoint: the robots' whole state (``Checkpoints`` keys it ``robots/chain/params``, ...) and the cycle."""
    return {"robots": robots, "cycle": jnp.int32(cycle)}


def load_config(run_dir: pathlib.Path) -> OnlineConfig:
    """The ``OnlineConfig`` a run directory was made with."""
    return rundir.load_config(run_dir, OnlineConfig)


def restore(run_dir: pathlib.Path, config: OnlineConfig, online: env.Online,
            settings: task.Settings, step: int | None = None) -> tuple[env.Robot, int]:
    """The robots of checkpoint ``step`` (default: the latest) of a run, and its cycle."""
    abstract = jax.eval_shape(lambda: _on_disk(init_robots(config, online, settings), 0))
    with run_directory(run_dir).checkpoints(create=False) as ckpt:
        disk = ckpt.restore(abstract, step)
    return disk["robots"], int(disk["cycle"])


def _chunk_rule(config: OnlineConfig) -> Callable[[int], int]:
    """Chunks of ``chunk_cycles`` from the current cycle, cut to whole ``record_every`` samples (0: too few left)."""
    def chunk(cycle: int) -> int:
        n = min(config.chunk_cycles, config.max_cycles - cycle)
        return n - n % config.record_every
    return chunk


def _decided(robots: env.Robot) -> bool:
    """Every robot has a verdict (none is still running)."""
    return not (np.asarray(robots.status) == task.Verdict.RUNNING).any()


def run(config: OnlineConfig, run_dir: str | pathlib.Path, resume: bool = False, overwrite: bool = False,
        progress: bool = True, params: jax.Array | None = None) -> Result:
    """Runs (or resumes) online training into ``run_dir``; see the module docstring for its files.

    ``params`` (``[P]``, fresh runs only) replaces every robot's initial networks,
    e.g. retrained ones driven with ``max_epochs = 0``.
    """
    config.validate()
    rd = run_directory(run_dir)
    online = env.make(config.controller)
    settings = config.settings()
    if resume:
        robots, cycle = restore(rd.path, config, online, settings)
        rd.resume(config, cycle, config.max_cycles, "cycle", "--max-cycles")
    else:
        rd.create(config, overwrite)
        robots, cycle = init_robots(config, online, settings), 0
        if params is not None:
            chain = robots.chain._replace(params=jnp.broadcast_to(params, robots.chain.params.shape))
            robots = robots._replace(chain=chain)
    records, = rd.logs
    n_targets = int(settings.motion.shape[1])

    def postfix(robots: env.Robot, _) -> dict:
        status = np.asarray(robots.status)
        return dict(target=f"{np.median(np.asarray(robots.target)) + 1:.0f}/{n_targets}",
                    standing=f"{int(np.sum(status <= task.Verdict.COMPLETED))}/{len(status)}",
                    done=int(np.sum(status == task.Verdict.COMPLETED)))

    t_start = time.perf_counter()
    with rd.checkpoints() as ckpt, loop.progress_bar(config.max_cycles, cycle, "online", "cycle", postfix,
                                                     progress) as bar:
        if not resume:
            ckpt.save(0, _on_disk(robots, 0))
        done = loop.run(robots, cycle, config.max_cycles, lambda r, n: online.run(r, settings, n), _chunk_rule(config),
                        sink=lambda c, rec: records.write(c, jax.tree.map(np.asarray, rec)._asdict()),
                        checkpoint=loop.Checkpointing(every=config.checkpoint_every,
                                                      save=lambda c, r: ckpt.save(c, _on_disk(r, c))),
                        stop=_decided, progress=bar)
    seconds = time.perf_counter() - t_start
    table = finish(rd.path, config, done.state, settings, done.step)
    return Result(rd.path, config, done.state, table, seconds, done.step - cycle)


SUMMARY_FIELDS = ("robot", "group", "status", "cycles", "sim_seconds", "sa_epochs", "worst_excursion",
                  "targets_learned", "buffer_pairs", "worse_acceptance")


def read_records(run_dir: str | pathlib.Path) -> dict[str, np.ndarray]:
    """The trajectory samples of a run, ``[T, R, ...]`` per ``env.Record`` field."""
    return rundir.NpzLog(pathlib.Path(run_dir) / "records").read()


def closing_table(config: OnlineConfig, robots: env.Robot, cycles: int) -> list[dict]:
    """Per group: completed %, fell %, diverged %, timed out %, median cycles to finish, worst excursion."""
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
            "timeout_pct": 100.0 * (st == task.Verdict.RUNNING).mean(),
            "median_cycles": float(np.median(finished[sl][done])) if done.any() else float("nan"),
            "worst_excursion_m": float(worst[sl].max()),
            "cycles_run": cycles})
    return table


def finish(run_dir: pathlib.Path, config: OnlineConfig, robots: env.Robot, settings: task.Settings,
           cycles: int) -> list[dict]:
    """Writes summary.csv, groups.csv, trajectory.npz, buffer.npz and the figures; returns the closing table."""
    r = jax.tree.map(np.asarray, robots._replace(data=None, chain=robots.chain._replace(key=None)))
    names = [g[0] for g in config.groups() for _ in range(config.chains)]
    rows = []
    for i, name in enumerate(names):
        ran = r.finished[i] if r.finished[i] >= 0 else cycles
        rows.append([i, name, task.Verdict(r.status[i]).label, int(ran), f"{ran * DT:.3f}",
                     int(r.chain.epoch[i]), f"{r.worst_excursion[i]:.5f}",
                     int(r.target[i]) + int(r.learned[i]), int(min(r.buffer.count[i], r.buffer.x.shape[1])),
                     f"{sa.acceptance_rate(r.chain.worse_accepted[i], r.chain.worse[i]):.3f}"])
    rundir.write_csv(run_dir / "summary.csv", SUMMARY_FIELDS, rows)
    table = closing_table(config, robots, cycles)
    rundir.write_csv(run_dir / "groups.csv", list(table[0]), [list(t.values()) for t in table])
    kept = np.minimum(r.buffer.count, r.buffer.x.shape[1])
    rundir.atomic_write(run_dir / "buffer.npz", lambda tmp: np.savez(tmp, x=r.buffer.x, y=r.buffer.y, kept=kept,
                                                                      group=np.array(names)))
    records = read_records(run_dir)
    if records:
        rundir.atomic_write(run_dir / "trajectory.npz", lambda tmp: np.savez_compressed(
            tmp, group=np.array(names), dt=DT, **records))
        plots.online_figures(records, names, run_dir, delta_c=config.delta_c)
    return table


def format_table(table: list[dict]) -> str:
    head = f"{'group':<16}{'robots':>7}{'completed':>11}{'fell':>7}{'diverged':>10}{'timeout':>9}" \
           f"{'median cycles':>15}{'worst COM excursion':>21}"
    rows = [head, "-" * len(head)]
    for t in table:
        rows.append(f"{t['group']:<16}{t['robots']:>7}{t['completed_pct']:>10.0f}%{t['fell_pct']:>6.0f}%"
                    f"{t['diverged_pct']:>9.0f}%{t['timeout_pct']:>8.0f}%{t['median_cycles']:>15.0f}"
                    f"{t['worst_excursion_m']:>+19.4f} m")
    return "\n".join(rows)
