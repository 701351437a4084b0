"""Online sweep groups: cells of robots (Algorithms 3-5 in physics) stacked into one compiled program.

A cell is one online setting (an ``OnlineConfig``): ``chains`` robots that all
carry its floor tilt *and* its added mass.  A group's cells differ only in
traced fields (tilt, mass, Δc, Δe, T0 and the schedule, the ankle rule's gain
and dead band, the SA epoch cap, …: ``task.Settings`` is per robot), so their
robots run side by side as one batch of the environment (``env.make``), in the
one run loop (``runs.loop``), until every robot has a verdict or the group
reaches ``max_cycles``.  Each cell's robots are those of an online run of that
config alone with seed ``run_seed`` (``training.init_robots``).  With several
processes (``engine.distributed``) a group's robots are sharded over all of them.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from mjx_biped.engine import distributed
from mjx_biped.robot import motion, perturbation
from mjx_biped.runs import loop
from mjx_biped.sweep import cache
from mjx_biped.sweep.grouping import Group, run_configs
from mjx_biped.sweep.spec import Sweep
from mjx_biped.tasks.online import env, task, training
from mjx_biped.tasks.online.config import OnlineConfig


def cell_settings(config: OnlineConfig) -> task.Settings:
    """Per-robot settings ``[chains]`` of one cell: every robot with ``tilt_deg`` and ``added_mass`` together."""
    import jax.numpy as jnp

    alone = dataclasses.replace(config, tilt_deg=0.0, added_mass=0.0).settings()  # the clean group only
    n = config.chains
    postures = motion.load(config.motion, config.tilt_deg, config.added_mass)
    return alone._replace(perturbation=perturbation.make(np.full(n, config.tilt_deg), np.full(n, config.added_mass)),
                          motion=jnp.broadcast_to(jnp.asarray(postures), (n, *postures.shape)))


def run_group(sweep: Sweep, group: Group, on_chunk: Callable[[int], None] = lambda n: None) -> dict[str, np.ndarray]:
    """Runs one online group to its end; returns per-robot arrays ``[S, C]`` and COM traces ``[S, C, T, 2]``.

    Besides them, ``seconds`` (this call's wall time, compile included) and
    ``robot_steps`` (robots stepped, padding included, × cycles run) are the
    group's.  ``on_chunk(robot_cycles)`` is called after each chunk (the progress bar).
    """
    import jax
    import jax.numpy as jnp

    t_start = time.perf_counter()
    members = group.members + group.members[-1:] * (group.slots - len(group.members))
    runs = run_configs(sweep, members)
    static = group.static
    online = env.make(static.controller)
    cells = [cell_settings(c) for c in runs]
    stack = lambda trees: jax.tree.map(lambda *xs: jnp.concatenate(xs, 0), *trees)
    settings = stack(cells)
    robots = stack([training.init_robots(c, online, s) for c, s in zip(runs, cells)])
    records = []  # per chunk: (the cycles of its samples [n], COM [n, R, 2])
    every = static.record_every
    done = loop.run(robots, 0, static.max_cycles, lambda r, n: online.run(r, settings, n),
                    training.chunk_rule(static), sink=lambda first, rec: records.append(
                        (first + every * np.arange(1, len(rec.com) + 1), np.asarray(rec.com))),
                    stop=training.decided, progress=lambda n, r, rec: on_chunk(n * len(runs) * static.chains),
                    watchdog=loop.watchdog(static.watchdog_minutes, f"python -m mjx_biped.sweep: group {group.id}"))
    real, shape = len(group.members), (group.slots, static.chains)
    per = lambda x: np.asarray(x).reshape(*shape, *np.shape(x)[1:])[:real]
    r = distributed.host(done.state)  # several processes: the group's robots whole on each
    finished = per(r.finished)
    cycle = np.concatenate([c for c, _ in records], 0)  # [T]
    com = np.moveaxis(np.concatenate([x for _, x in records], 0), 0, 1)  # [R, T, 2]
    com = per(com).astype(np.float32)
    # After its verdict a robot is frozen: its trace ends there.
    ended = (finished[..., None] >= 0) & (cycle[None, None, :] > finished[..., None])
    com[ended] = np.nan
    each = lambda x: np.broadcast_to(x, (real, *np.shape(x))).copy()  # a value shared by the group, per setting
    return {
        "members": np.array(cache.members_json(sweep, group)),
        "seconds": np.float64(time.perf_counter() - t_start), "robot_steps": np.int64(np.prod(shape) * done.step),
        "status": per(r.status).astype(np.int8), "finished": finished.astype(np.int32),
        "sa_epochs": per(r.chain.epoch).astype(np.int32), "worst_excursion": per(r.worst_excursion).astype(np.float32),
        "targets": (per(r.target) + per(r.learned)).astype(np.int16),
        "n_targets": each(np.int16(settings.motion.shape[1])), "cycles_run": each(np.int32(done.step)),
        "record_cycle": each(cycle.astype(np.int32)), "com": com,
    }
