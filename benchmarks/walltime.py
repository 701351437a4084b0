"""Offline optimisers at equal wall time: best energy after 2, 10, 30 and 90 s, 64 chains, on both energies.

Each method starts from the engine's init (seed 0; the paper's row in its
LimitsW ±2, every other row, Adam's included, in the default's ±0.5) and runs compiled calls until each mark; the compile is excluded (a first
call is run and thrown away, then the method restarts from its initial
state and the clock starts).  Rows: the paper's settings, the CLI's
converging default (``config.CONVERGING``: local polishing included), that
default without the polish, the default with each engine variant (adaptive
proposal scale, speculative proposals), with more of the time given to
the polish and with L-BFGS steps after the polish's Adam, greedy (T = 0), Adam at
two learning rates, and a plain NumPy single-chain SA (``benchmarks/offline.py``'s,
one chain, the paper's energy only); evosax's ``SimulatedAnnealing`` matched to
the default (``evosax_sa``) where the ``[evosax]`` extra is installed.  A mark
reads the last compiled call that finished within it (``race``).  Per
mark: median, interquartile range and best chain of the best energies; at the
last mark, the share of chains whose 50 output postures are all feasible.

    python benchmarks/walltime.py --write BENCHMARKS.md                  # 2, 10, 30, 90 s
    python benchmarks/walltime.py --seconds 2,10,30 --write BENCHMARKS.md  # shortened
    python benchmarks/walltime.py --seconds 30,90 --energies paper --only "converging default (,Adam, lr 0.01" \
        --section 90s --write BENCHMARKS.md  # a few rows to 90 s, in a section of their own
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import shlex
import sys
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from offline import numpy_anneal, numpy_energy, numpy_init, tree_of

from mjx_biped.engine import baselines, devices
from mjx_biped.robot import model
from mjx_biped.tasks.offline import objective, training
from mjx_biped.tasks.offline.config import CONVERGING

from common import code_version, cpu_model, publish

MARKER = "walltime-bench"
CHAINS = 64
CALL_EPOCHS = 20  # engine epochs per compiled call (2,000 proposals per chain)
ADAM_CALL = 200  # Adam steps per compiled call


class Stepper(NamedTuple):
    """A method as ``init() -> state``, ``advance(state) -> state`` (one call), ``best(state) -> ([C], [C, P])``;
    ``warm()`` compiles everything the clock will run (default: one call from ``init``)."""

    label: str
    init: Callable[[], Any]
    advance: Callable[[Any], Any]
    best: Callable[[Any], tuple[np.ndarray, np.ndarray | None]]
    warm: Callable[[], Any] | None = None


def log(msg: str) -> None:
    print(f"[walltime-bench] {msg}", file=sys.stderr, flush=True)


def engine(label: str, cfg: training.RunConfig) -> Stepper:
    """Our engine through ``training``'s runner and between-chunk rounds (polish included)."""
    runner, _ = training.make_engine(cfg)
    settings, _ = training.start(cfg, runner)
    hook = training.between_chunks(cfg, settings)

    def advance(state):
        state = runner.run(state, settings, n_epochs=CALL_EPOCHS)[0]
        return state if hook is None else hook(state, int(np.asarray(state.epoch)[0, 0]))

    init = lambda: training.start(cfg, runner)[1]
    rounds = np.lcm.reduce([n for n in (cfg.polish_every, cfg.exchange_every) if n] or [1])
    # The compile of every between-chunk round (polish, swaps) too, however late its first epoch.
    warm = lambda: advance(init()) if hook is None else hook(advance(init()), int(rounds))
    return Stepper(label=label, init=init, advance=advance, warm=warm,
                   best=lambda s: (np.asarray(s.best_energy)[0], np.asarray(s.best_params)[0]))


def adam(label: str, cfg: training.RunConfig, lr: float) -> Stepper:
    energy = objective.make(cfg.task).energy
    runner, _ = training.make_engine(cfg)
    settings, state0 = training.start(cfg, runner)
    hyper = baselines.AdamHyper(learning_rate=jnp.float32(lr), task=jax.tree.map(lambda x: x[0], settings.task))
    opt = baselines.adam(energy)
    r = baselines.make_runner(opt)
    return Stepper(label=label, init=lambda: r.init(state0.key[0], state0.params[0], hyper),
                   advance=lambda s: r.run(s, hyper, ADAM_CALL)[0],
                   best=lambda s: (np.asarray(s.best_energy), None))  # Adam keeps its point, not its best


EVOSAX_POPULATION = 16


def evosax_sa(label: str, cfg: training.RunConfig) -> Stepper:
    """evosax's ``SimulatedAnnealing`` matched to ``cfg``: from the engine's init, Gaussian steps of the norm
    of one uniform LimitsV step (per-dimension std (b − a)/sqrt(12 P)), k·T from ``cfg``'s T0, cooled by
    DeltaT every TempVar · K evaluations as our schedule cools (no reheat); 2,000 evaluations per call."""
    energy = objective.make(cfg.task).energy
    runner, _ = training.make_engine(cfg)
    settings, state0 = training.start(cfg, runner)
    n, pop = cfg.task.mlp.n_params, EVOSAX_POPULATION
    std = (cfg.limits_v[1] - cfg.limits_v[0]) / math.sqrt(12 * n)
    opt, defaults = baselines.evosax_algorithm("SimulatedAnnealing", energy, n, pop,
                                               std_schedule=optax.constant_schedule(std))
    params = defaults.replace(temperature_init=cfg.t0 / defaults.boltzmann_constant, temperature_limit=0.0,
                              temperature_decay=cfg.delta_t ** (pop / (cfg.temp_var * cfg.k)))
    hyper = baselines.EvosaxHyper(params=params, task=jax.tree.map(lambda x: x[0], settings.task))
    r = baselines.make_runner(opt)
    return Stepper(label=label, init=lambda: r.init(state0.key[0], state0.params[0], hyper),
                   advance=lambda s: r.run(s, hyper, CALL_EPOCHS * cfg.k // pop)[0],
                   best=lambda s: (np.asarray(s.inner.best_fitness), np.asarray(s.inner.best_solution)))


def numpy_sa(cfg: training.RunConfig) -> Stepper:
    task = cfg.task
    energy = numpy_energy(tree_of(model.load(), task.support), task, cfg.alpha, cfg.beta)
    rng = np.random.default_rng(0)
    return Stepper(label="NumPy single-chain SA (converging default's schedule; 1 chain)",
                   init=lambda: numpy_init(energy, cfg, task.mlp.n_params, rng),
                   advance=lambda c: numpy_anneal(energy, c, 200, cfg, rng),
                   best=lambda c: (np.array([c.best_energy]), None))


def race(stepper: Stepper, marks: tuple[float, ...]) -> dict[float, np.ndarray]:
    """Best energies ``[C]`` at each mark (s), compile excluded, and the best parameters at the last.

    A mark reads the state of the last call that finished within it: a call (a polish round included)
    that ends past a mark counts from the next mark on, so no method is given time past a mark.
    """
    jax.block_until_ready(stepper.advance(stepper.init()) if stepper.warm is None else stepper.warm())  # thrown away
    state, pending = jax.block_until_ready(stepper.init()), None  # pending: (state, its finish time) past a mark
    out, t0 = {}, time.perf_counter()
    for mark in marks:
        if pending is not None and pending[1] <= mark:
            state, pending = pending[0], None
        while pending is None and time.perf_counter() - t0 < mark:
            after = jax.block_until_ready(stepper.advance(state))
            if (t := time.perf_counter() - t0) <= mark:
                state = after
            else:
                pending = (after, t)
        out[mark] = stepper.best(state)
        log(f"{stepper.label}: {mark:g} s: median {np.median(out[mark][0]):.4f}, best {np.min(out[mark][0]):.4f}")
    return out


# The converging default with one change each: (row label, RunConfig changes).
VARIANTS = (
    ("without the polish", {"polish_every": 0}),
    ("with the previous default's polish (100 steps every 100 epochs)", {"polish_every": 100, "polish_steps": 100}),
    ("+ adaptive proposal scale, a* 0.85", {"adapt_acceptance": 0.85}),
    ("+ adaptive proposal scale, a* 0.7", {"adapt_acceptance": 0.7}),
    ("+ speculative proposals, B = 10", {"speculative": 10}),
    ("polish-heavier: 500 steps every 10 epochs", {"polish_every": 10}),
    ("polish-heavier: 2000 steps every 20 epochs", {"polish_steps": 2000}),
    ("+ 50 L-BFGS steps after each polish's Adam", {"polish_lbfgs_steps": 50}),
    ("+ 200 L-BFGS steps after each polish's Adam", {"polish_lbfgs_steps": 200}),
)


def methods(energy: str, only: tuple[str, ...] = ()) -> list[Stepper]:
    """The rows (``only``: those whose label contains one of these strings; all where empty), built lazily."""
    paper = training.RunConfig(chains=CHAINS, energy=energy)
    default = training.RunConfig(**{**CONVERGING, "chains": CHAINS, "energy": energy})
    variant = lambda changes: training.RunConfig(**{**default.__dict__, **changes})
    rows = [("SA, paper settings (T0 = 1000, LimitsW ±2, LimitsV ±0.5)", lambda label: engine(label, paper)),
            ("SA, converging default (" + ", ".join(f"{k} {v}" for k, v in CONVERGING.items()) + ")",
             lambda label: engine(label, default))]
    rows += [(f"SA, converging default {name}", lambda label, c=changes: engine(label, variant(c)))
             for name, changes in VARIANTS]
    rows += [("greedy (T = 0, converging default's init and polish)",
              lambda label: engine(label, variant({"greedy": True}))),
             ("Adam, lr 0.01", lambda label: adam(label, default, 0.01)),
             ("Adam, lr 0.1", lambda label: adam(label, default, 0.1))]
    if baselines.evosax_missing() is None:
        rows.append((f"evosax SimulatedAnnealing, matched to the converging default (pop {EVOSAX_POPULATION}, no "
                     "polish)", lambda label: evosax_sa(label, default)))
    if energy == "paper":
        rows.append(("NumPy single-chain SA (converging default's schedule; 1 chain)", lambda label: numpy_sa(default)))
    return [make(label) for label, make in rows if not only or any(o in label for o in only)]


def feasible_share(cfg: training.RunConfig, params: np.ndarray | None) -> str:
    if params is None:
        return "n/a"
    report = jax.jit(jax.vmap(objective.make(cfg.task).report, (0, None)))(
        params, jax.tree.map(lambda x: x[0], cfg.settings().task))
    return f"{int(np.sum(np.asarray(report.feasible_share) >= 1.0))}/{len(params)}"


def cell(x: np.ndarray) -> str:
    q25, q50, q75 = np.percentile(x, [25, 50, 75])
    return f"{q50:.5f} [{q25:.5f}, {q75:.5f}] {np.min(x):.5f}"


def measure(marks: tuple[float, ...], energies: tuple[str, ...] = ("paper", "feasible"),
            only: tuple[str, ...] = ()) -> dict[str, list[tuple[str, dict]]]:
    results = {}
    for energy in energies:
        cfg = training.RunConfig(chains=CHAINS, energy=energy)
        results[energy] = [(m.label, race(m, marks)) for m in methods(energy, only)]
        results[energy] = [(label, r, feasible_share(cfg, r[marks[-1]][1])) for label, r in results[energy]]
    return results


def targets(results, marks) -> list[str]:
    """The issue's targets, met / NOT met, at the last mark, for the energies and rows measured."""
    last, ours, out = marks[-1], "SA, converging default (", []
    ok = lambda c: "met" if c else "NOT met"

    def finals(energy: str, key: str) -> list[tuple[np.ndarray, str]]:
        return [(r[last][0], f) for label, r, f in results.get(energy, ()) if label.startswith(key)]

    for energy in results:
        sa_rows, adam_rows = finals(energy, ours), finals(energy, "Adam, lr ")
        if not sa_rows or not adam_rows:
            out.append(f"- {energy} energy, {last:g} s: the default or Adam not measured in this run.")
            continue
        (e, feas), = sa_rows
        adam_med, adam_best = min(np.median(a) for a, _ in adam_rows), min(np.min(a) for a, _ in adam_rows)
        if energy == "paper":
            # Our best configuration: the converging default or one of its variants, the lowest median.
            label, e = min(((label, r[last][0]) for label, r, _ in results[energy]
                            if label.startswith("SA, converging default")), key=lambda x: np.median(x[1]))
            evosax_rows = finals(energy, "evosax SimulatedAnnealing")
            es = evosax_rows[0][0] if evosax_rows else None
            evosax = (f"≤ 0.5 × evosax SA's median {np.median(es):.5f}: {ok(np.median(e) <= 0.5 * np.median(es))}"
                      if es is not None else f"against evosax: {baselines.evosax_missing() or 'not measured'}")
            out.append(f"- paper's energy, {last:g} s, our best configuration ({label.removeprefix('SA, ')}): median "
                       f"{np.median(e):.5f} ≤ 0.5 × Adam's best median {adam_med:.5f}: "
                       f"{ok(np.median(e) <= 0.5 * adam_med)}; our best chain {np.min(e):.5f} ≤ Adam's "
                       f"{adam_best:.5f}: {ok(np.min(e) <= adam_best)}; median {evosax}; whether 0.5 × Adam can be "
                       "reached at all: the free-output bound (`benchmarks/energy_bound.py`).")
        else:
            n_feas = int(feas.split("/")[0])
            out.append(f"- feasible energy, {last:g} s: chains with every posture feasible (converging default) "
                       f"{feas} ≥ 90 %: {ok(n_feas >= 0.9 * CHAINS)}; median {np.median(e):.4f} ≤ Adam's best "
                       f"median {adam_med:.4f}: {ok(np.median(e) <= adam_med)}.")
    return out


def markers(section: str) -> tuple[str, str]:
    name = MARKER + (f"-{section}" if section else "")
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def render(results, marks, command: str, load: tuple[float, float], section: str = "") -> str:
    head = " | ".join(f"{m:g} s: median [IQR] best" for m in marks)
    start, end = markers(section)
    title = "## Offline optimisers at equal wall time" + (f" ({section})" if section else "")
    lines = [start, title, "",
             f"Best energy of each of {CHAINS} chains (seed 0; the engine's init in each row's LimitsW: ±2 for the "
             "paper's row, ±0.5 for the others, Adam's and NumPy's included) after each wall time, "
             "compile excluded (a first compiled call is thrown away, then each method restarts; a mark reads the "
             "last compiled call that finished within it, a polish round included); median "
             "[interquartile range] and the best chain; the last column: chains whose 50 output postures are all "
             "feasible at the last mark (COM inside, no geom > 5 mm under the floor, within the MJCF ranges).", ""]
    for energy, rows in results.items():
        lines += [f"### {energy} energy", "", f"| method | {head} | all feasible |",
                  "|---|" + "---|" * len(marks) + "---|"]
        lines += [f"| {label} | " + " | ".join(cell(r[m][0]) for m in marks) + f" | {f} |" for label, r, f in rows]
        lines.append("")
    lines += ["Targets:", *targets(results, marks), "",
              "- the NumPy SA is one chain (its median = its best); it runs the paper's energy only.",
              f"- load average (1 min) before / after: {load[0]:.2f} / {load[1]:.2f} on a 2-core machine "
              "shared with other jobs; timings are wall clock.",
              f"- machine: {cpu_model()}; jax {jax.__version__}; optax {optax.__version__}; code: {code_version()}; "
              f"date: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M UTC}",
              f"- command: `{command}`", end]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python benchmarks/walltime.py", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", default="2,10,30,90", help="wall-time marks (s), comma-separated")
    p.add_argument("--energies", default="paper,feasible", help="energies, comma-separated (paper, feasible)")
    p.add_argument("--only", default="", help="rows whose label contains one of these comma-separated strings")
    p.add_argument("--section", default="", help=f"write <!-- {MARKER}-SECTION:start/end --> (default: the main one)")
    p.add_argument("--write", metavar="FILE", help=f"replace the section between {' and '.join(markers(''))} in FILE")
    args = p.parse_args(argv)
    marks = tuple(sorted(float(x) for x in args.seconds.split(",")))
    energies = tuple(e for e in args.energies.split(",") if e)
    if not energies or not set(energies) <= {"paper", "feasible"}:
        p.error(f"--energies must name paper and/or feasible, got {args.energies!r}")
    only = tuple(o for o in args.only.split(",") if o)
    devices.use_cpu_cores()
    command = shlex.join(["python", *(sys.argv if argv is None else ["benchmarks/walltime.py", *argv])])
    t, load0 = time.perf_counter(), os.getloadavg()[0]
    results = measure(marks, energies, only)
    return publish(render(results, marks, command, (load0, os.getloadavg()[0]), args.section), args.write,
                   *markers(args.section), log, t)


if __name__ == "__main__":
    sys.exit(main())
