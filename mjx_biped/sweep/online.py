"""Online sweep groups: cells of robots (Algorithms 3-5 in physics) stacked into one compiled program.

A cell is one online setting (an ``OnlineConfig``): ``chains`` robots that all
carry its floor tilt *and* its added mass.  A group's cells differ only in
traced fields (tilt, mass, Δc, Δe, T0 and the schedule, the ankle rule's gain
and dead band, the SA epoch cap, …: ``task.Settings`` is per robot), so their
robots run side by side as one batch of the environment (``env.make``), in the
one run loop (``runs.loop``), until every robot has a verdict or has run
``max_cycles``: all at once, or ``lanes`` at a time (``Lanes``).  Each cell's
robots are those of an online run of that config alone with seed ``run_seed``
(``training.init_robots``).  With several processes (``engine.distributed``) a
group's robots are sharded over all of them, or over one process's own devices
where the group is dealt to it (``execute.run``).
"""

from __future__ import annotations

import dataclasses
import functools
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


def _outcome(r: env.Robot) -> dict:
    """What a group keeps of a robot's last state."""
    return {"status": r.status, "finished": r.finished, "cycle": r.cycle, "sa_epochs": r.chain.epoch,
            "worst_excursion": r.worst_excursion, "targets": r.target + r.learned, "longest_wait": r.longest_wait}


def _with_rows(a: np.ndarray, rows: np.ndarray, values: np.ndarray) -> np.ndarray:
    """A copy of ``a`` with ``a[rows] = values``."""
    out = np.array(a)
    out[rows] = values
    return out


def _raw_keys(tree):
    """``tree`` with its typed PRNG keys as their raw data (NumPy), for host-side row picking."""
    import jax

    from mjx_biped.engine.keys import is_key

    return jax.tree.map(lambda x: np.asarray(jax.random.key_data(x)) if is_key(x.dtype) else x, tree)


def into_lanes(tree, pool, fresh: np.ndarray, lanes: np.ndarray):
    """``tree`` (``[L, ...]`` on the devices, donated) with lane ``lanes[i]`` set to row ``fresh[i]`` of ``pool``
    (on the host, typed keys as their data: ``_raw_keys``), in place: only those rows go to the devices.  Batches
    are padded to a power of two (one compile per size, not per count), the padding dropped."""
    import jax

    if not len(fresh):
        return tree
    pad = (1 << (len(fresh) - 1).bit_length()) - len(fresh)
    rows = jax.tree.map(lambda x: x[np.concatenate([fresh, np.repeat(fresh[:1], pad)])], pool)
    return _set_rows()(tree, rows, np.concatenate([lanes, np.full(pad, jax.tree.leaves(tree)[0].shape[0])]))


@functools.cache
def _set_rows():
    """``set_rows(tree, rows, lanes)``: ``into_lanes``' compiled program (a lane past the end is dropped)."""
    import jax

    from mjx_biped.engine.keys import is_key

    def put(a, b, lanes):
        if is_key(a.dtype):
            return jax.random.wrap_key_data(jax.random.key_data(a).at[lanes].set(b, mode="drop"),
                                            impl=jax.random.key_impl(a))
        return a.at[lanes].set(b, mode="drop")

    return jax.jit(lambda tree, rows, lanes: jax.tree.map(lambda a, b: put(a, b, lanes), tree, rows),
                   donate_argnums=0)


class Lanes:
    """A group's robots stepped ``lanes`` at a time: a lane whose robot has its verdict (or reached
    ``max_cycles``) takes the group's next robot, so a finished robot stops costing cycles.

    The robots take the lanes in a fixed shuffled order (``ENTRY_SEED``), not
    cell by cell: the lanes are sharded over the devices in blocks, and a cell's
    robots anneal alike (a cell whose robots all stall anneals in every cycle),
    so in cell order one device could hold most of the annealing while the
    other waits (1.5x slower, 192 robots of which 10 % anneal, all on one
    device against spread).  Each robot runs from its own cycle 0 whichever
    lane it gets and whenever (lanes change only between chunks, at a multiple
    of ``record_every``); its arithmetic is that of the robot alone (a batch's
    lanes never meet), so the group's results do not depend on ``lanes`` or
    the order (tested).  A lane left without a robot keeps its last one frozen
    or, timed out, driving on without SA (``max_epochs`` 0), its results
    already taken.
    """

    ENTRY_SEED = 0

    def __init__(self, robots: env.Robot, settings: task.Settings, lanes: int, max_cycles: int):
        import jax

        # The pool on the host (a typed key as its data): a refill sends only its fresh robots to the devices.
        self.pool, self.pool_settings = _raw_keys(distributed.host(robots)), distributed.host(settings)
        self.max_cycles = max_cycles
        n = robots.cycle.shape[0]
        self.order = np.random.default_rng(self.ENTRY_SEED).permutation(n)  # the pool's robots in entry order
        self.robot = self.order[:min(lanes, n)].copy()  # the robot in each lane; -1: none
        self.next = len(self.robot)
        self.robots = jax.tree.map(lambda x: x[self.robot], robots)
        self.settings = jax.tree.map(lambda x: x[self.robot], self.pool_settings)
        self.cycle = np.zeros(len(self.robot), np.int64)
        self.outcomes: dict[int, dict] = {}  # robot -> ``_outcome`` (host)

    def chunk(self, rule: Callable[[int], int]) -> int:
        """Cycles in the next chunk: ``rule``'s, cut so that no robot runs past ``max_cycles`` (0: all done)."""
        live = self.robot >= 0
        return rule(int(self.cycle[live].max())) if live.any() else 0

    def refill(self, robots: env.Robot) -> None:
        """After a chunk: takes the outcomes of the lanes whose robot is done and hands them the next robots.

        Only the lanes' small fields come to the host (the outcomes); the fresh
        robots go into their lanes on the devices (``into_lanes``).
        """
        import jax

        self.robots = robots
        status, cycle = distributed.host((robots.status, robots.cycle))
        self.cycle = np.array(cycle)
        done = np.flatnonzero((self.robot >= 0) & ((status != task.Verdict.RUNNING) | (self.cycle >= self.max_cycles)))
        if not len(done):
            return
        small = robots._replace(data=None, buffer=None, chain=robots.chain._replace(params=None, best_params=None))
        outcome = _outcome(distributed.host(small))
        for lane in done:
            self.outcomes[int(self.robot[lane])] = {k: np.asarray(v[lane]) for k, v in outcome.items()}
        fresh = self.order[self.next:self.next + len(done)]
        lanes, idle = done[:len(fresh)], done[len(fresh):]
        self.next += len(fresh)
        self.robot[done], self.robot[lanes], self.cycle[lanes] = -1, fresh, 0
        settings = jax.tree.map(lambda a, b: _with_rows(a, lanes, b[fresh]), self.settings, self.pool_settings)
        self.settings = settings._replace(max_epochs=_with_rows(settings.max_epochs, idle, 0))
        self.robots = into_lanes(robots, self.pool, fresh, lanes)

    def outcome(self) -> dict[str, np.ndarray]:
        """Every robot's ``_outcome``, ``[N]`` in the group's order (once every lane is empty)."""
        return {k: np.stack([self.outcomes[i][k] for i in range(len(self.outcomes))]) for k in self.outcomes[0]}


def run_group(sweep: Sweep, group: Group, on_chunk: Callable[[int], None] = lambda n: None) -> dict[str, np.ndarray]:
    """Runs one online group to its end; returns per-robot arrays ``[S, C]`` and COM traces ``[S, C, T, 2]``.

    Its robots run ``sweep.lanes`` at a time (``Lanes``; the padding of a last,
    smaller group left out), or all at once (the padding included, so that the
    group reuses the others' program).  Besides them, ``seconds`` (this call's
    wall time, compile included) and ``robot_steps`` (lanes × cycles stepped:
    the cost) are the group's.  ``on_chunk(robot_cycles)`` is called after each
    chunk (the progress bar).
    """
    import jax
    import jax.numpy as jnp

    t_start = time.perf_counter()
    real = len(group.members)
    members = group.members if sweep.lanes else group.members + group.members[-1:] * (group.slots - real)
    runs = run_configs(sweep, members)
    static = group.static
    online = env.make(static.controller)
    cells = [cell_settings(c) for c in runs]
    stack = lambda trees: jax.tree.map(lambda *xs: jnp.concatenate(xs, 0), *trees)
    settings = stack(cells)
    n = len(members) * static.chains
    pool = Lanes(stack([training.init_robots(c, online, s) for c, s in zip(runs, cells)]), settings,
                 sweep.lanes or n, static.max_cycles)
    every = static.record_every
    com = np.full((n, static.max_cycles // every, 2), np.nan, np.float32)  # each robot's samples, its own cycles

    def sink(_, rec: env.Record) -> None:
        cycle, xy = np.asarray(rec.cycle), np.asarray(rec.com)  # [T, lanes]
        for lane in np.flatnonzero(pool.robot >= 0):
            at = cycle[:, lane] // every - 1
            com[pool.robot[lane], at[at >= 0]] = xy[at >= 0, lane]

    def after(state, _):
        pool.refill(state)
        return pool.robots

    rule = training.chunk_rule(static)
    done = loop.run(pool.robots, 0, n * static.max_cycles, lambda r, c: online.run(r, pool.settings, c),
                    lambda _: pool.chunk(rule), sink=sink, after_chunk=after,
                    progress=lambda c, r, rec: on_chunk(c * len(pool.robot)),
                    watchdog=loop.watchdog(static.watchdog_minutes, f"python -m mjx_biped.sweep: group {group.id}"))
    o = {k: np.asarray(v).reshape(len(members), static.chains)[:real] for k, v in pool.outcome().items()}
    ran = np.where(o["finished"] >= 0, o["finished"], o["cycle"])  # cycles each robot ran
    samples = int(ran.max()) // every
    cycle = every * np.arange(1, samples + 1)
    com = com.reshape(len(members), static.chains, *com.shape[1:])[:real, :, :samples]
    # After its verdict a robot is frozen: its trace ends there.
    com[(o["finished"][..., None] >= 0) & (cycle > o["finished"][..., None])] = np.nan
    each = lambda x: np.broadcast_to(x, (real, *np.shape(x))).copy()  # a value shared by the group, per setting
    return {
        "members": np.array(cache.members_json(sweep, group)),
        "seconds": np.float64(time.perf_counter() - t_start), "robot_steps": np.int64(len(pool.robot) * done.step),
        "status": o["status"].astype(np.int8), "finished": o["finished"].astype(np.int32),
        "sa_epochs": o["sa_epochs"].astype(np.int32), "worst_excursion": o["worst_excursion"].astype(np.float32),
        "targets": o["targets"].astype(np.int16), "longest_wait": o["longest_wait"].astype(np.int32),
        "n_targets": each(np.int16(settings.motion.shape[1])), "cycles_run": ran.max(axis=1).astype(np.int32),
        "record_cycle": each(cycle.astype(np.int32)), "com": com,
    }
