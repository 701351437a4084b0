"""Online balance training in MJX physics (Algorithms 3-5) from the shell.

    python -m mjx_biped.online --motion frontal --chains 8
    python -m mjx_biped.online --run-dir runs/o --resume --max-cycles 60000

A thin CLI over ``mjx_biped.tasks.online.training``; bad input prints one line and exits with code 2,
changing nothing on disk.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from mjx_biped.engine import devices
from mjx_biped.runs import rundir
from mjx_biped.cli.args import Parser, pair, widths
from mjx_biped.runs.checkpoint import CheckpointError
from mjx_biped.tasks.online.training import DT, RESUMABLE, ConfigError, OnlineConfig, flag, format_table, load_config, run


DEFAULTS = OnlineConfig()


def parser() -> argparse.ArgumentParser:
    d = DEFAULTS
    p = Parser(
        prog="python -m mjx_biped.online",
        description="Online balance training in MJX physics (Algorithms 3-5): eight joint networks (44 inputs) "
                    "are annealed while the robot follows a leg raise; the support ankle follows the sensor "
                    "rule; set-points move by at most delta_c per 4 ms cycle. Clean, tilted and loaded robots "
                    "run side by side in one compiled program, and the closing table gives completed / fell "
                    "per group.",
        epilog="Ranges take '=' when they start with a minus: --limits-v=-0.05,0.05. "
               "Bad input prints one line and exits with code 2.")
    g = p.add_argument_group("run")
    g.add_argument("--motion", default=None, help=f"frontal (right hip roll to 90 deg), sagittal (right hip pitch "
                                                  f"to 90 deg) or an .npy file of postures [N, 20] (default {d.motion})")
    g.add_argument("--chains", type=int, default=None, help=f"robots per perturbation group (default {d.chains})")
    g.add_argument("--tilt-deg", type=float, default=None,
                   help=f"floor tilt about X of the tilted group, degrees; 0 = no tilted group (default {d.tilt_deg:g})")
    g.add_argument("--added-mass", type=float, default=None,
                   help=f"kg of the 0.1 m sphere on the right forearm of the loaded group; 0 = no loaded group "
                        f"(default {d.added_mass:g})")
    g.add_argument("--seed", type=int, default=None, help=f"root PRNG seed (default {d.seed})")
    g.add_argument("--max-cycles", type=int, default=None,
                   help=f"control cycles (4 ms) at most; on --resume, how far to continue (default {d.max_cycles})")
    g.add_argument("--record-every", type=int, default=None,
                   help=f"cycles between trajectory samples (default {d.record_every})")
    g.add_argument("--chunk-cycles", type=int, default=None,
                   help=f"cycles per compiled chunk, a multiple of --record-every (default {d.chunk_cycles})")
    g.add_argument("--checkpoint-every", type=int, default=None,
                   help=f"cycles between orbax checkpoints (default {d.checkpoint_every})")
    g.add_argument("--run-dir", type=pathlib.Path, default=None, help="run directory (default runs/online-<UTC time>)")
    g.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its latest checkpoint")
    g.add_argument("--overwrite", action="store_true", help="replace a non-empty --run-dir")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    c = p.add_argument_group("controller (Algorithms 3-5)")
    c.add_argument("--delta-c", type=float, default=None,
                   help=f"Δc, most a set-point moves per cycle in rad (default {d.delta_c:g} = {d.delta_c / DT:g} rad/s)")
    c.add_argument("--delta-e", type=float, default=None, help=f"Δe, error under which a target is learned (default {d.delta_e:g})")
    c.add_argument("--ankle-gain", type=float, default=None,
                   help=f"Algorithm 5's nudge per cycle as a share of Δc (default {d.ankle_gain:g})")
    c.add_argument("--ankle-deadband", type=float, default=None,
                   help=f"Algorithm 5 acts on sensor imbalances above this share of the foot's load (default {d.ankle_deadband:g})")
    c.add_argument("--max-epochs", type=int, default=None, help=f"SA epochs allowed per control cycle (default {d.max_epochs})")
    c.add_argument("--alpha", type=float, default=None, help=f"α, weight of mean |target - output| (default {d.alpha})")
    c.add_argument("--beta", type=float, default=None, help=f"β, weight of the commanded posture's COM distance (default {d.beta})")
    c.add_argument("--hidden", type=widths, default=None, help=f"hidden widths of each joint network (default {','.join(map(str, d.hidden))})")
    h = p.add_argument_group("annealing")
    h.add_argument("--T0", dest="t0", type=float, default=None, help=f"T, initial temperature (default {d.t0:g})")
    h.add_argument("--delta-t", type=float, default=None, help=f"DeltaT, cooling factor (default {d.delta_t})")
    h.add_argument("--temp-var", type=int, default=None, help=f"TempVar, SA epochs between coolings (default {d.temp_var})")
    h.add_argument("--delta-epoch", type=int, default=None, help=f"DeltaEpoch, SA epochs between reheats, 0 = never (default {d.delta_epoch})")
    h.add_argument("--limits-w", type=pair, default=None, help=f"LimitsW 'LOW,HIGH', initial weights (default {','.join(map(str, d.limits_w))})")
    h.add_argument("--limits-v", type=pair, default=None, help=f"LimitsV 'LOW,HIGH', proposal step (default {','.join(map(str, d.limits_v))})")
    h.add_argument("-K", dest="k", type=int, default=None, help=f"K, proposals per SA epoch (default {d.k})")
    return p


def _config(ns: argparse.Namespace) -> tuple[OnlineConfig, pathlib.Path]:
    return rundir.config_from_args(ns, OnlineConfig, load_config, RESUMABLE, flag, "online")


def main(argv: list[str] | None = None) -> int:
    ns = parser().parse_args(argv)
    devices.use_cpu_cores()
    try:
        config, run_dir = _config(ns)
        result = run(config, run_dir, resume=ns.resume, overwrite=ns.overwrite, progress=not ns.no_progress)
    except (ConfigError, CheckpointError) as err:
        print(f"python -m mjx_biped.online: error: {err}", file=sys.stderr)
        return 2
    print(format_table(result.table))
    print(f"{result.cycles_run} cycles ({result.cycles_run * DT:.1f} s simulated) in {result.seconds:.1f} s; "
          f"Δc = {result.config.delta_c:g} rad/cycle = {result.config.delta_c / DT:g} rad/s; "
          f"run directory {result.run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
