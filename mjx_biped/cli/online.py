"""Online balance training in physics (Algorithms 3-5) from the shell.

    python -m mjx_biped.online --motion frontal --chains 8
    python -m mjx_biped.online --run-dir runs/o --resume --max-cycles 60000
    python -m mjx_biped.launch -n 2 -- online --motion frontal --chains 4   # two processes, one global mesh

A thin CLI over ``mjx_biped.tasks.online.training``; bad input prints one line and exits with code 2,
changing nothing on disk.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from mjx_biped.cli.args import Parser, add_arguments, add_cluster_arguments, agreed_config, join_cluster
from mjx_biped.engine import compilation, devices, distributed
from mjx_biped.runs import rundir
from mjx_biped.runs.checkpoint import CheckpointError
from mjx_biped.runs.rundir import ConfigError
from mjx_biped.tasks.online.physics import resolve
from mjx_biped.tasks.online.training import DT, OnlineConfig, format_table, load_config, run

PROG = "python -m mjx_biped.online"
TITLES = {"run": "run", "controller": "controller (Algorithms 3-5)", "sa": "annealing"}


def parser() -> argparse.ArgumentParser:
    p = Parser(
        prog=PROG,
        description="Online balance training in physics (Algorithms 3-5): eight joint networks (44 inputs) "
                    "are annealed while the robot follows a leg raise; the support ankle follows the sensor "
                    "rule; set-points move by at most delta_c per 4 ms cycle. Clean, tilted and loaded robots "
                    "run side by side in one compiled program, and the closing table gives completed / fell "
                    "per group.",
        epilog="Ranges take '=' when they start with a minus: --limits-v=-0.05,0.05. "
               "Bad input prints one line and exits with code 2.")
    g = add_arguments(p, OnlineConfig, TITLES)["run"]
    g.add_argument("--run-dir", type=pathlib.Path, default=None, help="run directory (default runs/online-<UTC time>)")
    g.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its latest checkpoint")
    g.add_argument("--overwrite", action="store_true", help="replace a non-empty --run-dir")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_cluster_arguments(p)
    return p


def _config(ns: argparse.Namespace) -> tuple[OnlineConfig, pathlib.Path]:
    if ns.physics is not None:
        ns.physics = resolve(ns.physics)  # so that a resume compares the backends themselves
    return rundir.config_from_args(ns, OnlineConfig, load_config, "online")


@distributed.fail_fast
def main(argv: list[str] | None = None) -> int:
    ns = parser().parse_args(argv)
    devices.use_cpu_cores(whole_loops=True)
    try:
        join_cluster(ns, PROG)  # before ``resolve`` starts JAX's backends
        compilation.use_cache()
        config, run_dir = agreed_config(ns, _config)
        with distributed.agree(ConfigError):
            config.validate()
        distributed.check_divides(config.chains * len(config.groups()),
                                  f"the robot count (--chains × {len(config.groups())} groups)")
        if distributed.is_main():
            print(f"physics: {config.resolved().physics}", flush=True)
        result = run(config, run_dir, resume=ns.resume, overwrite=ns.overwrite,
                     progress=not ns.no_progress and distributed.is_main())
    except (ConfigError, CheckpointError, distributed.DistributedError) as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    if not distributed.is_main():
        return 0
    print(format_table(result.table))
    if result.finished:
        print("the run had finished with its summary written: nothing was run or changed")
        return 0
    print(f"{result.cycles_run} cycles ({result.cycles_run * DT:.1f} s simulated) in {result.seconds:.1f} s; "
          f"Δc = {result.config.delta_c:g} rad/cycle = {result.config.delta_c / DT:g} rad/s; "
          f"run directory {result.run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
