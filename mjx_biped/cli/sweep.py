"""Hyperparameter sweeps from the shell: ``python -m mjx_biped.sweep sweeps/schedules.toml``."""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

from mjx_biped.cli.args import Parser, add_cluster_arguments, join_cluster
from mjx_biped.engine import distributed
from mjx_biped.sweep.execute import run
from mjx_biped.sweep.grouping import plan, work
from mjx_biped.sweep.spec import Sweep, SweepError, load, show
from mjx_biped.tasks.offline import training

PROG = "python -m mjx_biped.sweep"


def parser() -> argparse.ArgumentParser:
    p = Parser(
        prog=PROG,
        description="Run a hyperparameter sweep described by a TOML file: of offline simulated-annealing training "
                    "(Algorithm 2 on the Section 4.1 leg raise; task = \"offline\") or of online training in physics "
                    "(Algorithms 3-5; task = \"online\": each setting is one condition of tilt and added mass, "
                    "'chains' robots). Settings x seeds run vmapped, packed into as few compiled programs as their "
                    "static shapes allow. Writes summary.csv, figures and REPORT.md (offline: curves.npz; online: "
                    "traces.npz, envelope.png, com_traces.png) into the sweep's directory. A stopped sweep resumes "
                    "where it stopped (finished groups are kept); a finished one does nothing.",
        epilog="File keys: task, out, baseline, heatmap, thresholds, group_chains, lanes (online), description, [grid] (lists of "
               "values), [[setting]] (label + fields), and any RunConfig field (t0, delta_t, temp_var, delta_epoch, "
               "t_reheat, limits_w, limits_v, k, alpha, beta, greedy, block, hidden, chains = seeds per setting, "
               "epochs, seed, target_energy, ...) or OnlineConfig field (motion, tilt_deg, added_mass, delta_c, delta_e, "
               "ankle_gain, ankle_deadband, max_epochs, physics, max_cycles, ...). See sweeps/*.toml and the docstring of mjx_biped.sweep.spec. "
               "Bad input prints one line and exits with code 2, writing nothing.")
    p.add_argument("file", type=pathlib.Path, help="the sweep file, e.g. sweeps/schedules.toml")
    p.add_argument("--out", type=pathlib.Path, default=None, help="sweep directory (default: the file's 'out')")
    p.add_argument("--plan", action="store_true", help="print the settings and groups, run nothing")
    p.add_argument("--max-groups", type=int, default=None, help="stop after computing this many groups")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--shard-groups", action="store_true",
                   help="several processes: shard every group over all of them, one group after another (default: "
                        "deal the groups to the processes, each computing its own alone, which is faster for groups "
                        "of equal work; fewer groups left than processes are sharded). For groups of very unequal "
                        "work (a sweep over chains or epochs), where dealt ones would leave a process idle. The "
                        "results are the same")
    add_cluster_arguments(p)
    return p


def _shape(sweep: Sweep, g) -> str:
    """A group's static shape in words."""
    s = g.static
    if sweep.task == "online":
        return (f"{s.motion}, {s.physics}, robots per setting {s.chains}, max cycles {s.max_cycles}, K {s.k}, "
                f"hidden {show(s.hidden)}")
    return f"chains {s.chains}, epochs {s.epochs}, K {s.k}, hidden {show(s.hidden)}, block {show(s.block)}"


def plan_text(sweep: Sweep) -> str:
    groups = plan(sweep)
    unit = {"offline": "proposals", "online": "robot-cycles at most"}[sweep.task]
    lines = [f"{sweep.task} sweep {sweep.name} -> {sweep.out}: {len(sweep.configs)} settings, {len(groups)} groups, "
             f"{sum(work(sweep, g) for g in groups):,} {unit}"]
    for n, g in enumerate(groups, 1):
        lines.append(f"group {n} ({g.id}): {_shape(sweep, g)}: " + "; ".join(sweep.labels[i] for i in g.members))
    return "\n".join(lines)


@distributed.fail_fast
def main(argv: list[str] | None = None) -> int:
    ns = parser().parse_args(argv)
    try:
        sweep = load(ns.file)
        if ns.out is not None:
            sweep = dataclasses.replace(sweep, out=ns.out)
        if ns.max_groups is not None and ns.max_groups < 0:
            raise SweepError(f"--max-groups must be >= 0, got {ns.max_groups}")
        if ns.plan:
            print(plan_text(sweep))
            return 0
        from mjx_biped.engine import compilation, devices

        devices.use_cpu_cores(whole_loops=sweep.task == "online")
        join_cluster(ns, PROG)
        compilation.use_cache()
        main_process = distributed.is_main()
        distributed.check_same(f"{sweep.text}\n{sweep.out}\n{ns.max_groups}\n{ns.shard_groups}", "sweeps")
        outcome = run(sweep, progress=not ns.no_progress and main_process, max_groups=ns.max_groups,
                      log=print if main_process else lambda s: None, spread=not ns.shard_groups)
    except (training.ConfigError, distributed.DistributedError) as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    if not main_process:
        return 0
    if outcome.complete and not outcome.up_to_date:
        print((outcome.out / "REPORT.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
