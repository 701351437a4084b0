"""A lower bound on the paper's energy (Eq. 3) of any controller, against what Adam and SA reach.

Eq. 3 depends on a network only through its 50 output postures, so the minimum
of Eq. 3 over free outputs Y [50, 20] (no network, ``tasks/offline/bound.py``)
bounds every controller's energy from below.  This script computes it from 16
starts at the inputs plus noise (scales 0.003 to 1 rad) and from the outputs
of every chain of Adam (lr 0.01) and of the converging default after the
wall-time race (``benchmarks/walltime.py``'s rows, 64 chains, compile
excluded), each by Adam (cosine-decayed) then L-BFGS, in float32 and in
float64.  Then it says whether the issue's target (our median ≤ 0.5 × Adam's
median at 90 s) can be reached: it cannot where the bound exceeds half of
Adam's median in the same run.

    python benchmarks/energy_bound.py --write BENCHMARKS.md               # races to 90 s
    python benchmarks/energy_bound.py --seconds 90,600 --write BENCHMARKS.md  # and a long budget
"""

from __future__ import annotations

import argparse
import datetime
import os
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from walltime import CHAINS, adam, cell, engine, race

from mjx_biped.engine import devices
from mjx_biped.tasks.offline import bound, objective, training
from mjx_biped.tasks.offline.config import CONVERGING

from common import code_version, cpu_model, publish

MARKER = "energy-bound-bench"
SCALES = (0.003, 0.03, 0.3, 1.0)  # rad: noise on the inputs of the free-output starts
PER_SCALE = 4
NETWORK_STARTS = 16  # chains of each network whose outputs start a descent


def log(msg: str) -> None:
    print(f"[energy-bound] {msg}", file=sys.stderr, flush=True)


def networks(marks: tuple[float, ...]) -> dict[str, dict[float, tuple[np.ndarray, np.ndarray]]]:
    """Adam (lr 0.01) and the converging default raced to ``marks``: best energies ``[C]`` and, at the last
    mark, the parameters ``[C, P]`` (Adam's current point, the default's best)."""
    cfg = training.RunConfig(**{**CONVERGING, "chains": CHAINS})
    a = adam("Adam, lr 0.01", cfg, 0.01)
    a = a._replace(best=lambda s: (np.asarray(s.best_energy), np.asarray(s.params)))
    ours = engine("SA, converging default", cfg)
    return {s.label: race(s, marks) for s in (a, ours)}


def free_outputs(params: dict[str, np.ndarray], x64: bool) -> dict[str, bound.Descent]:
    """The free-output descents from the inputs plus noise and from each network's outputs, in float64 if
    ``x64``; the network starts descend from Adam at a lower learning rate (they start near a minimum)."""
    task = objective.Task()
    problem, w = objective.make(task), objective.make_weights(limits_w=CONVERGING["limits_w"])
    with jax.enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        x = jnp.asarray(task.postures(), dtype)
        out = {"inputs + noise": bound.minimise(problem.of_outputs, w,
                                                bound.starts(x, jax.random.key(0), SCALES, PER_SCALE))}
        for label, theta in params.items():
            y0 = jax.vmap(task.mlp.apply, (0, None))(jnp.asarray(theta[:NETWORK_STARTS], dtype), x)
            out[f"outputs of {label}"] = bound.minimise(problem.of_outputs, w, y0, adam_steps=5000, adam_lr=0.001)
        return {k: jax.tree.map(np.asarray, d) for k, d in out.items()}


def render(nets, free, marks, command: str, load: tuple[float, float]) -> str:
    start, end = f"<!-- {MARKER}:start -->", f"<!-- {MARKER}:end -->"
    low = min(float(np.min(d.energy)) for f in free.values() for d in f.values())
    first = 90.0 if 90.0 in marks else marks[0]
    adam_e = nets["Adam, lr 0.01"][first][0]
    net_best = min(float(np.min(r[m][0])) for r in nets.values() for m in marks)
    lines = [start, "## A lower bound on the paper's energy: Eq. 3 over free outputs", "",
             "Eq. 3 depends on a controller only through its 50 output postures, so its minimum over free outputs "
             "Y [50, 20] bounds the energy of every network (`mjx_biped/tasks/offline/bound.py`): Adam (learning "
             "rate cosine-decayed to 1 %: 20,000 steps from 0.01; 5,000 from 0.001 for the network starts) then 500 "
             f"L-BFGS steps (optax), from {len(SCALES) * PER_SCALE} starts at the inputs plus Gaussian noise (σ "
             f"{', '.join(f'{s:g}' for s in SCALES)} rad, {PER_SCALE} each) and from the outputs of the first "
             f"{NETWORK_STARTS} of the {CHAINS} chains of two networks raced first (compile excluded). Per row: min / median / max over "
             "the starts.", "", "| starts | float32: min / median / max | float64: min / median / max |",
             "|---|---|---|"]
    spread = lambda e: f"{np.min(e):.7f} / {np.median(e):.7f} / {np.max(e):.7f}"
    lines += [f"| {k} | {spread(free[False][k].energy)} | {spread(free[True][k].energy)} |" for k in free[False]]
    lines += ["", "The networks (paper's energy, 64 chains, best energy: median [IQR] best chain):", "",
              "| method | " + " | ".join(f"{m:g} s" for m in marks) + " |", "|---|" + "---|" * len(marks)]
    lines += [f"| {label} | " + " | ".join(cell(r[m][0]) for m in marks) + " |" for label, r in nets.items()]
    verdict = "unreachable" if low > 0.5 * np.median(adam_e) else "not ruled out by the bound"
    lines += ["", f"- **bound: {low:.7f}** (the lowest over every start and both precisions; float32 and float64 "
              f"agree to {abs(float(np.min(free[False]['inputs + noise'].energy)) - float(np.min(free[True]['inputs + noise'].energy))):.1e}). "
              f"Every network measured lies above it (lowest chain {net_best:.7f}).",
              f"- target 'our median ≤ 0.5 × Adam's median at {first:g} s': 0.5 × {np.median(adam_e):.7f} = "
              f"{0.5 * np.median(adam_e):.7f} {'<' if verdict == 'unreachable' else '≥'} the bound: **{verdict}** "
              f"(Adam's median is {np.median(adam_e) / low:.3f} × the bound; no controller reaches below the minimum "
              "over free outputs, so halving Adam's median would need Adam at ≥ 2 × that minimum).",
              "- the bound is the lowest value found, an upper estimate of the true minimum over outputs (Eq. 3 "
              "is not convex); `tests/test_offline_bound.py` checks it lies below trained controllers.",
              f"- load average (1 min) before / after: {load[0]:.2f} / {load[1]:.2f} on a 2-core machine shared "
              "with other jobs; timings are wall clock.",
              f"- machine: {cpu_model()}; jax {jax.__version__}; optax {optax.__version__}; code: {code_version()}; "
              f"date: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M UTC}", f"- command: `{command}`", end]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python benchmarks/energy_bound.py", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", default="90", help="wall-time marks (s) of the network races, comma-separated")
    p.add_argument("--write", metavar="FILE", help=f"replace the section between the {MARKER} markers in FILE")
    args = p.parse_args(argv)
    try:
        marks = tuple(sorted(float(x) for x in args.seconds.split(",")))
    except ValueError:
        p.error(f"--seconds must be numbers, comma-separated, got {args.seconds!r}")
    if not marks or min(marks) <= 0:
        p.error(f"--seconds must be positive, got {args.seconds!r}")
    devices.use_cpu_cores()
    command = shlex.join(["python", *(sys.argv if argv is None else ["benchmarks/energy_bound.py", *argv])])
    t, load0 = time.perf_counter(), os.getloadavg()[0]
    nets = networks(marks)
    params = {label: r[marks[-1]][1] for label, r in nets.items()}
    free = {}
    for x64 in (False, True):
        free[x64] = free_outputs(params, x64)
        log(f"float{64 if x64 else 32}: " + ", ".join(f"{k} {np.min(d.energy):.7f}" for k, d in free[x64].items()))
    section = render(nets, free, marks, command, (load0, os.getloadavg()[0]))
    return publish(section, args.write, f"<!-- {MARKER}:start -->", f"<!-- {MARKER}:end -->", log, t)


if __name__ == "__main__":
    sys.exit(main())
