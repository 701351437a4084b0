"""Offline optimisers at equal wall time: best energy after 2, 10, 30 and 90 s, 64 chains, on both energies.

Each method starts from the engine's init (seed 0; the paper's row in its
LimitsW ±2, every other row, Adam's included, in the default's ±0.5) and runs compiled calls until each mark; the compile is excluded (a first
call is run and thrown away, then the method restarts from its initial
state and the clock starts).  Rows: the paper's settings, the CLI's
converging default (``config.CONVERGING``: local polishing included), that
default without the polish, greedy (T = 0), Adam at two learning rates,
and a plain NumPy single-chain SA (``benchmarks/offline.py``'s, one chain, the
paper's energy only); evosax's ``SimulatedAnnealing`` where installed.  Per
mark: median, interquartile range and best chain of the best energies; at the
last mark, the share of chains whose 50 output postures are all feasible.

    python benchmarks/walltime.py --write BENCHMARKS.md                  # 2, 10, 30, 90 s
    python benchmarks/walltime.py --seconds 2,10,30 --write BENCHMARKS.md  # shortened
"""

from __future__ import annotations

import argparse
import datetime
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

START, END = "<!-- walltime-bench:start -->", "<!-- walltime-bench:end -->"
CHAINS = 64
CALL_EPOCHS = 20  # engine epochs per compiled call (2,000 proposals per chain)
ADAM_CALL = 200  # Adam steps per compiled call


class Stepper(NamedTuple):
    """A method as ``init() -> state``, ``advance(state) -> state`` (one call), ``best(state) -> ([C], [C, P])``."""

    label: str
    init: Callable[[], Any]
    advance: Callable[[Any], Any]
    best: Callable[[Any], tuple[np.ndarray, np.ndarray | None]]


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

    return Stepper(label=label, init=lambda: training.start(cfg, runner)[1], advance=advance,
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


def numpy_sa(cfg: training.RunConfig) -> Stepper:
    task = cfg.task
    energy = numpy_energy(tree_of(model.load(), task.support), task, cfg.alpha, cfg.beta)
    rng = np.random.default_rng(0)
    return Stepper(label="NumPy single-chain SA (converging default's schedule; 1 chain)",
                   init=lambda: numpy_init(energy, cfg, task.mlp.n_params, rng),
                   advance=lambda c: numpy_anneal(energy, c, 200, cfg, rng),
                   best=lambda c: (np.array([c.best_energy]), None))


def race(stepper: Stepper, marks: tuple[float, ...]) -> dict[float, np.ndarray]:
    """Best energies ``[C]`` at each mark (s), compile excluded, and the best parameters at the last."""
    jax.block_until_ready(stepper.advance(stepper.init()))  # compiles; thrown away
    state = stepper.init()
    jax.block_until_ready(state)
    out, t0 = {}, time.perf_counter()
    for mark in marks:
        while time.perf_counter() - t0 < mark:
            state = jax.block_until_ready(stepper.advance(state))
        out[mark] = stepper.best(state)
        log(f"{stepper.label}: {mark:g} s: median {np.median(out[mark][0]):.4f}, best {np.min(out[mark][0]):.4f}")
    return out


def methods(energy: str) -> list[Stepper]:
    paper = training.RunConfig(chains=CHAINS, energy=energy)
    default = training.RunConfig(**{**CONVERGING, "chains": CHAINS, "energy": energy})
    out = [engine("SA, paper settings (T0 = 1000, LimitsW ±2, LimitsV ±0.5)", paper),
           engine("SA, converging default (" + ", ".join(f"{k} {v}" for k, v in CONVERGING.items()) + ")", default),
           engine("SA, converging default without the polish",
                  training.RunConfig(**{**default.__dict__, "polish_every": 0})),
           engine("greedy (T = 0, converging default's init and polish)",
                  training.RunConfig(**{**default.__dict__, "greedy": True})),
           adam("Adam, lr 0.01", default, 0.01), adam("Adam, lr 0.1", default, 0.1)]
    if energy == "paper":
        out.append(numpy_sa(default))
    return out


def feasible_share(cfg: training.RunConfig, params: np.ndarray | None) -> str:
    if params is None:
        return "n/a"
    report = jax.jit(jax.vmap(objective.make(cfg.task).report, (0, None)))(
        params, jax.tree.map(lambda x: x[0], cfg.settings().task))
    return f"{int(np.sum(np.asarray(report.feasible_share) >= 1.0))}/{len(params)}"


def cell(x: np.ndarray) -> str:
    q25, q50, q75 = np.percentile(x, [25, 50, 75])
    return f"{q50:.4f} [{q25:.4f}, {q75:.4f}] {np.min(x):.4f}"


def measure(marks: tuple[float, ...]) -> dict[str, list[tuple[str, dict]]]:
    results = {}
    for energy in ("paper", "feasible"):
        cfg = training.RunConfig(chains=CHAINS, energy=energy)
        results[energy] = [(m.label, race(m, marks)) for m in methods(energy)]
        results[energy] = [(label, r, feasible_share(cfg, r[marks[-1]][1])) for label, r in results[energy]]
    return results


def targets(results, marks) -> list[str]:
    """The issue's targets, met / NOT met, at the last mark."""
    last = marks[-1]
    med = lambda rows, key: np.median(next(r for label, r, _ in rows if label.startswith(key))[last][0])
    low = lambda rows, key: np.min(next(r for label, r, _ in rows if label.startswith(key))[last][0])
    paper = results["paper"]
    ours, ours_best = med(paper, "SA, converging default ("), low(paper, "SA, converging default (")
    adam_med = min(med(paper, "Adam, lr 0.01"), med(paper, "Adam, lr 0.1"))
    adam_best = min(low(paper, "Adam, lr 0.01"), low(paper, "Adam, lr 0.1"))
    ok = lambda c: "met" if c else "NOT met"
    feas = next(f for label, _, f in results["feasible"] if label.startswith("SA, converging default ("))
    n_feas = int(feas.split("/")[0])
    f_ours = med(results["feasible"], "SA, converging default (")
    f_adam = min(med(results["feasible"], "Adam, lr 0.01"), med(results["feasible"], "Adam, lr 0.1"))
    return [
        f"- paper's energy, {last:g} s: the converging default's median {ours:.4f} ≤ 0.5 × Adam's best median {adam_med:.4f}: "
        f"{ok(ours <= 0.5 * adam_med)}; our best chain {ours_best:.4f} ≤ Adam's {adam_best:.4f}: "
        f"{ok(ours_best <= adam_best)}; evosax: not installed, not measured.",
        f"- feasible energy, {last:g} s: chains with every posture feasible (converging default) {feas} ≥ 90 %: "
        f"{ok(n_feas >= 0.9 * CHAINS)}; median {f_ours:.4f} ≤ Adam's best median {f_adam:.4f}: {ok(f_ours <= f_adam)}.",
    ]


def render(results, marks, command: str, load: tuple[float, float]) -> str:
    head = " | ".join(f"{m:g} s: median [IQR] best" for m in marks)
    lines = [START, "## Offline optimisers at equal wall time", "",
             f"Best energy of each of {CHAINS} chains (seed 0; the engine's init in each row's LimitsW: ±2 for the "
             "paper's row, ±0.5 for the others, Adam's and NumPy's included) after each wall time, "
             "compile excluded (a first compiled call is thrown away, then each method restarts); median "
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
              f"- command: `{command}`", END]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python benchmarks/walltime.py", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", default="2,10,30,90", help="wall-time marks (s), comma-separated")
    p.add_argument("--write", metavar="FILE", help=f"replace the section between {START} and {END} in FILE")
    args = p.parse_args(argv)
    marks = tuple(sorted(float(x) for x in args.seconds.split(",")))
    devices.use_cpu_cores()
    command = shlex.join(["python", *(sys.argv if argv is None else ["benchmarks/walltime.py", *argv])])
    t, load0 = time.perf_counter(), os.getloadavg()[0]
    results = measure(marks)
    return publish(render(results, marks, command, (load0, os.getloadavg()[0])), args.write, START, END, log, t)


if __name__ == "__main__":
    sys.exit(main())
