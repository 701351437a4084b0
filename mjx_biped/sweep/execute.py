"""Running a sweep: each group as one compiled program, finished groups cached, then the outputs.

Groups run one after another (``grouping.plan``), each sharded over every device; with several
processes (``engine.distributed``) each process computes the groups dealt to it
(``grouping.deal``) on its own devices, and the rest sharded over all; each finished group is
saved in ``groups/`` (``cache``), so a stopped sweep resumes where it stopped,
and a finished one whose ``done.json`` is current does nothing.  Offline
groups run here (``run_group``), online ones in ``online.run_group``; their
outputs come from ``report`` and ``online_report``.
"""

from __future__ import annotations

import contextlib
import pathlib
import time
from typing import Callable, NamedTuple

import numpy as np

from mjx_biped.engine import distributed
from mjx_biped.runs import loop, resources
from mjx_biped.sweep import cache, online, online_report, report
from mjx_biped.sweep.grouping import UNITS, Group, deal, plan, run_configs, work
from mjx_biped.sweep.spec import Sweep, SweepError
from mjx_biped.tasks.offline import training
from mjx_biped.tasks.online import env
from mjx_biped.tasks.online import training as online_training


def _counts_dtype(k: int):
    """The smallest dtype that holds a count of up to K proposals per epoch."""
    return np.uint8 if k < 2 ** 8 else np.uint16 if k < 2 ** 16 else np.int32


def run_group(sweep: Sweep, group: Group, on_chunk: Callable[[int], None] = lambda n: None) -> dict[str, np.ndarray]:
    """Runs one group to the end; returns its arrays (settings first, ``[S, ...]``).

    Each member's settings and state are made from its own ``RunConfig``
    (seed = ``run_seed``), exactly as a single run makes them
    (``training.start``: it resolves an automatic T0); then all are stacked
    along S and run by the one run loop (``runs.loop``) with the chunk rule and
    replica-exchange rounds of ``training.train``.  ``on_chunk(proposals)`` is called after each chunk (the progress bar).
    """
    import jax
    import jax.numpy as jnp

    members = group.members + group.members[-1:] * (group.slots - len(group.members))
    runs = run_configs(sweep, members)
    runner, report_fn = training.make_engine(group.static)  # built once per static shape
    report = training.batch_report(report_fn)
    stack = lambda trees: jax.tree.map(lambda *xs: jnp.concatenate(xs, 0), *trees)
    settings, state = (stack(parts) for parts in zip(*(training.start(c, runner) for c in runs)))
    static = group.static
    infos = []  # one host copy per chunk, leaves [n, S, C]
    state = loop.run(state, 0, static.epochs, training.chunk_runner(runner, settings), training.chunk_rule(static),
                     sink=lambda epoch, info: infos.append(info), after_chunk=training.between_chunks(static, settings),
                     progress=lambda n, st, info: on_chunk(n * len(runs) * static.chains * static.k),
                     watchdog=loop.watchdog(static.watchdog_minutes, f"python -m mjx_biped.sweep: group {group.id}")).state
    state = distributed.host(state)  # several processes: the group's chains whole on each
    real = len(group.members)
    info = jax.tree.map(lambda *xs: np.moveaxis(np.concatenate(xs, 0), 0, 1)[:real], *infos)  # [S, E, C]
    rep = jax.tree.map(lambda x: np.asarray(x)[:real], report(state.best_params, settings.task))
    final = jax.tree.map(lambda x: x[:real], training.host_state(state))
    counts = _counts_dtype(static.k)
    return {
        "members": np.array(cache.members_json(sweep, group)),
        "energy": info.energy.astype(np.float32), "best_energy": info.best_energy.astype(np.float32),
        "worse": info.worse.astype(counts), "worse_accepted": info.worse_accepted.astype(counts),
        "temperature": info.temperature[:, :, 0].astype(np.float32),
        "converged_epoch": final.converged_epoch.astype(np.int32),
        **{f"final_{k}": np.asarray(v, np.float32) for k, v in rep._asdict().items()},
    }


# Per kind: how a group runs, and how the outputs are written.
KINDS = {"offline": (run_group, report.write_outputs), "online": (online.run_group, online_report.write_outputs)}


class Outcome(NamedTuple):
    """What ``run`` did.

    Attributes:
      out: the sweep directory.
      groups: groups in the plan.
      computed: groups computed by this call.
      complete: all groups are done and the outputs written.
      up_to_date: nothing was computed or written (the outputs were current).
      seconds: wall time of this call.
    """

    out: pathlib.Path
    groups: int
    computed: int
    complete: bool
    up_to_date: bool
    seconds: float


def check_memory(sweep: Sweep, group: Group) -> None:
    """Refuses (``ConfigError``, one line) a group whose state cannot fit in the memory available now
    (``runs.resources``: shapes only, nothing allocated)."""
    static, n = group.static, group.slots * group.static.chains
    if sweep.task == "online":
        per = online_training.robot_bytes(static, env.make(static.controller))
    else:
        per = resources.nbytes(training.abstract_state(static)) / static.chains
    resources.check(per * n, f"sweep group {group.id} ({n:,} {'robots' if sweep.task == 'online' else 'chains'})",
                    "use fewer chains or a smaller group_chains")


def run(sweep: Sweep, progress: bool = True, max_groups: int | None = None,
        log: Callable[[str], None] = lambda s: None, spread: bool = True) -> Outcome:
    """Runs (or resumes) a sweep into ``sweep.out`` and writes its outputs.

    Finished groups (``groups/<id>.npz``) are loaded, not recomputed; if every
    group is done and ``done.json`` matches the plan, nothing is done at all.
    With several processes (``engine.distributed``) the groups to run are dealt
    to them (``grouping.deal``): each computes its own alone, on its own devices
    (``distributed.alone``), and saves them in ``groups/`` (on a file system all
    of them see); the rest, fewer than the processes, and with ``spread=False``
    every group, are sharded over all processes.  Then they meet and process 0
    reads the others' groups from ``groups/`` and writes the outputs.

    Args:
      sweep: from ``load``/``parse``.
      progress: a tqdm bar over all the sweep's proposals (online: robot-cycles, at most).
      max_groups: compute at most this many groups in all (outputs are written
        only once every group is done); None: run to the end.
      log: receives one-line progress messages.
      spread: deal the groups to the processes (else shard each over all of them).
    """
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    groups = plan(sweep)
    outcome = lambda computed, complete, up_to_date: Outcome(
        out=sweep.out, groups=len(groups), computed=computed, complete=complete, up_to_date=up_to_date,
        seconds=time.perf_counter() - t_start)
    if cache.is_current(sweep, groups):
        log(f"sweep {sweep.name}: all {len(groups)} groups done and the outputs are up to date in {sweep.out}; nothing to do")
        return outcome(0, True, True)
    results = {g.id: cache.load_group(sweep, g) for g in groups}
    missing = [g for g in groups if results[g.id] is None]
    todo = missing[:max_groups]
    distributed.check_same(" ".join(g.id for g in todo), "lists of finished groups (the sweep directory must be on "
                           "a file system every process sees)")
    processes = distributed.process_count()
    own, shared = deal(sweep, todo, processes) if spread else (((),) * processes, tuple(todo))
    for g in todo:  # before anything is written or compiled
        check_memory(sweep, g)
    for g in shared:  # the batch sharded over the processes: chains (offline), robots (online)
        n, what = (g.slots * g.static.chains, "robot count (settings × chains)") if sweep.task == "online" else \
            (g.static.chains, "chains")
        distributed.check_divides(n, f"group {g.id}'s {what}")
    cache.prepare_dir(sweep)
    shapes = len({g.static for g in groups})
    how = "" if processes == 1 else (f" ({'+'.join(str(len(o)) for o in own)} dealt to the {processes} processes, "
                                     f"{len(shared)} sharded over all)")
    log(f"sweep {sweep.name}: {len(sweep.configs)} settings in {len(groups)} groups ({shapes} compiled "
        f"shape{'s' * (shapes > 1)}); {len(groups) - len(missing)} done, {len(missing)} to run{how} -> {sweep.out}")
    run_one, write_outputs = KINDS[sweep.task]
    mine = own[distributed.process_index()]
    with tqdm(total=sum(work(sweep, g) for g in groups), disable=not progress, unit=UNITS[sweep.task][0],
              unit_scale=True, desc=f"sweep {sweep.name}", dynamic_ncols=True,
              initial=sum(work(sweep, g) for g in groups if results[g.id] is not None)) as bar:
        for g in (*mine, *shared):
            bar.set_postfix(group=f"{groups.index(g) + 1}/{len(groups)}", settings=len(g.members))
            with distributed.alone() if g in mine else contextlib.nullcontext():
                results[g.id] = run_one(sweep, g, bar.update)
                cache.save_group(sweep, g, results[g.id])
        distributed.barrier(f"sweep {sweep.name}: {len(todo)} groups computed")
        with distributed.agree(SweepError):  # process 0 reads the groups the others computed
            for g in [g for g in todo if results[g.id] is None] if distributed.is_main() else ():
                results[g.id] = cache.load_group(sweep, g)
                if results[g.id] is None:
                    raise SweepError(f"group {g.id}, computed by another process, is not in {sweep.out / 'groups'}: "
                                     "the sweep directory must be on a file system every process sees")
                bar.update(work(sweep, g))
    if len(todo) < len(missing):
        log(f"sweep {sweep.name}: stopped after {len(todo)} groups (max_groups); run again to resume")
        return outcome(len(todo), False, False)
    if distributed.is_main():
        outputs = write_outputs(sweep, groups, results)
        cache.mark_done(sweep, groups, outputs)
        log(f"sweep {sweep.name}: wrote {', '.join(outputs)} to {sweep.out} ({len(todo)} groups computed, "
            f"{time.perf_counter() - t_start:.0f} s)")
    return outcome(len(todo), True, False)
