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

import csv
import pathlib
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_biped.tasks.online import balance
from mjx_biped.engine import sa
from mjx_biped.viz import plots
from mjx_biped.runs import rundir
from mjx_biped.runs.checkpoint import Checkpoints
from mjx_biped.runs.rundir import ConfigError
from mjx_biped.tasks.online.config import DT, OnlineConfig


class Result(NamedTuple):
    run_dir: pathlib.Path
    config: OnlineConfig
    robots: balance.Robot  # leaves [R, ...]
    table: list[dict]  # the closing table, one dict per group
    seconds: float
    cycles_run: int


def init_robots(config: OnlineConfig, online: balance.Online, settings: balance.Settings) -> balance.Robot:
    keys = sa.chain_keys(config.seed, 1, settings.delta_c.shape[0])[0]
    return online.init(keys, settings)


def _on_disk(robots, cycle) -> dict:
    """A checkpoint: the non-empty leaves of the robots' state (orbax refuses empty arrays), and the cycle."""
    leaves = {str(i): x for i, x in enumerate(jax.tree.leaves(robots)) if np.prod(np.shape(x)) > 0}
    return {"leaves": leaves, "cycle": jnp.int32(cycle)}


def load_config(run_dir: pathlib.Path) -> OnlineConfig:
    """The ``OnlineConfig`` a run directory was made with."""
    return rundir.load_config(run_dir, OnlineConfig)


def restore(run_dir: pathlib.Path, config: OnlineConfig, online: balance.Online,
            settings: balance.Settings, step: int | None = None) -> tuple[balance.Robot, int]:
    """The robots of checkpoint ``step`` (default: the latest) of a run, and its cycle."""
    abstract = jax.eval_shape(lambda: init_robots(config, online, settings))
    with Checkpoints(pathlib.Path(run_dir) / "checkpoints", create=False) as ckpt:
        disk = ckpt.restore(_on_disk(abstract, 0), step)
    leaves = [disk["leaves"].get(str(i), jnp.zeros(x.shape, x.dtype)) for i, x in enumerate(jax.tree.leaves(abstract))]
    return jax.tree.unflatten(jax.tree.structure(abstract), leaves), int(disk["cycle"])


def _record_path(run_dir: pathlib.Path, cycle: int) -> pathlib.Path:
    return run_dir / "records" / f"{cycle:09d}.npz"


def run(config: OnlineConfig, run_dir: str | pathlib.Path, resume: bool = False, overwrite: bool = False,
        progress: bool = True, params: jax.Array | None = None) -> Result:
    """Runs (or resumes) online training into ``run_dir``; see the module docstring for its files.

    ``params`` (``[P]``, fresh runs only) replaces every robot's initial networks,
    e.g. retrained ones driven with ``max_epochs = 0``.
    """
    from tqdm.auto import tqdm

    config.validate()
    run_dir = pathlib.Path(run_dir)
    online = balance.make(config.controller)
    settings = config.settings()
    if not resume:
        rundir.prepare(run_dir, overwrite)
        (run_dir / "records").mkdir()
    if resume:
        robots, cycle = restore(run_dir, config, online, settings)
        if cycle > config.max_cycles:
            raise ConfigError(f"the run is already at cycle {cycle}, past --max-cycles {config.max_cycles}")
        for path in (run_dir / "records").glob("*.npz"):
            if int(path.stem) >= cycle:  # written after the checkpoint
                path.unlink()
        (run_dir / "config.json").write_text(config.to_json())
    else:
        robots, cycle = init_robots(config, online, settings), 0
        if params is not None:
            chain = robots.chain._replace(params=jnp.broadcast_to(params, robots.chain.params.shape))
            robots = robots._replace(chain=chain)
        (run_dir / "config.json").write_text(config.to_json())
    start = cycle
    n_targets = int(settings.motion.shape[1])
    t_start = time.perf_counter()
    with Checkpoints(run_dir / "checkpoints") as ckpt, tqdm(
            total=config.max_cycles, initial=start, disable=not progress, unit="cycle", desc="online",
            dynamic_ncols=True) as bar:
        if not resume:
            ckpt.save(0, _on_disk(robots, 0))
        while cycle < config.max_cycles and (np.asarray(robots.status) == balance.RUNNING).any():
            n = min(config.chunk_cycles, config.max_cycles - cycle)
            n -= n % config.record_every
            if n == 0:
                break
            robots, records = online.run(robots, settings, n)
            np.savez(_record_path(run_dir, cycle), **jax.tree.map(np.asarray, records)._asdict())
            cycle += n
            status = np.asarray(robots.status)
            if cycle // config.checkpoint_every > (cycle - n) // config.checkpoint_every or cycle >= config.max_cycles \
                    or (status != balance.RUNNING).all():
                ckpt.save(cycle, _on_disk(robots, cycle))
            bar.update(n)
            bar.set_postfix(target=f"{np.median(np.asarray(robots.target)) + 1:.0f}/{n_targets}",
                            standing=f"{int(np.sum(status <= balance.COMPLETED))}/{len(status)}",
                            done=int(np.sum(status == balance.COMPLETED)))
    seconds = time.perf_counter() - t_start
    table = finish(run_dir, config, robots, settings, cycle)
    return Result(run_dir, config, robots, table, seconds, cycle - start)




SUMMARY_FIELDS = ("robot", "group", "status", "cycles", "sim_seconds", "sa_epochs", "worst_excursion",
                  "targets_learned", "buffer_pairs", "worse_acceptance")


def read_records(run_dir: str | pathlib.Path) -> dict[str, np.ndarray]:
    """The trajectory samples of a run, ``[T, R, ...]`` per ``balance.Record`` field."""
    paths = sorted((pathlib.Path(run_dir) / "records").glob("*.npz"))
    if not paths:
        return {}
    parts = [dict(np.load(p)) for p in paths]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def closing_table(config: OnlineConfig, robots: balance.Robot, cycles: int) -> list[dict]:
    """Per group: completed %, fell %, diverged %, timed out %, median cycles to finish, worst excursion."""
    status = np.asarray(robots.status)
    finished = np.asarray(robots.finished)
    worst = np.asarray(robots.worst_excursion)
    table = []
    for g, (name, _, _) in enumerate(config.groups()):
        sl = slice(g * config.chains, (g + 1) * config.chains)
        st, done = status[sl], status[sl] == balance.COMPLETED
        table.append({
            "group": name, "robots": len(st),
            "completed_pct": 100.0 * done.mean(), "fell_pct": 100.0 * (st == balance.FELL).mean(),
            "diverged_pct": 100.0 * (st == balance.DIVERGED).mean(),
            "timeout_pct": 100.0 * (st == balance.RUNNING).mean(),
            "median_cycles": float(np.median(finished[sl][done])) if done.any() else float("nan"),
            "worst_excursion_m": float(worst[sl].max()),
            "cycles_run": cycles})
    return table


def finish(run_dir: pathlib.Path, config: OnlineConfig, robots: balance.Robot, settings: balance.Settings,
           cycles: int) -> list[dict]:
    """Writes summary.csv, groups.csv, trajectory.npz, buffer.npz and the figures; returns the closing table."""
    r = jax.tree.map(np.asarray, robots._replace(data=None, chain=robots.chain._replace(key=None)))
    names = [g[0] for g in config.groups() for _ in range(config.chains)]
    with open(run_dir / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(SUMMARY_FIELDS)
        for i, name in enumerate(names):
            ran = r.finished[i] if r.finished[i] >= 0 else cycles
            w.writerow([i, name, balance.STATUS_NAMES[r.status[i]], int(ran), f"{ran * DT:.3f}",
                        int(r.chain.epoch[i]), f"{r.worst_excursion[i]:.5f}",
                        int(r.target[i]) + int(r.learned[i]), int(min(r.buffer.count[i], r.buffer.x.shape[1])),
                        f"{sa.acceptance_rate(r.chain.worse_accepted[i], r.chain.worse[i]):.3f}"])
    table = closing_table(config, robots, cycles)
    with open(run_dir / "groups.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    kept = np.minimum(r.buffer.count, r.buffer.x.shape[1])
    np.savez(run_dir / "buffer.npz", x=r.buffer.x, y=r.buffer.y, kept=kept, group=np.array(names))
    records = read_records(run_dir)
    if records:
        np.savez_compressed(run_dir / "trajectory.npz", group=np.array(names), dt=DT, **records)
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
