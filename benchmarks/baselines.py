"""Baselines on the offline energy at the same evaluation budget: energy reached and evaluations/s.

Every method minimises the same energy (Eq. 3 of the default offline task,
``objective.make(task).energy``) from the same initial parameters (the engine's
init, uniform in LimitsW, one set per chain) through the same harness
(``mjx_biped.engine.baselines``: chains vmapped, sharded over the local devices):
our SA engine (paper schedule, automatic T0, greedy T = 0), Adam (optax) at
three learning rates, and, if the optional extra is installed, evosax's
``SimulatedAnnealing`` (its defaults, and matched to our step size and
schedule) and ``CMA_ES``.

Energy reached: the best energy of each chain after 1k, 5k and the budget of
energy evaluations per chain, median and interquartile range over chains.
Evaluations per second over all chains: median of repeats, each method's
repeat followed by a repeat of our engine (paper settings) in the same
process, and the ratio taken against those interleaved engine repeats.

    python benchmarks/baselines.py                        # print the table
    python benchmarks/baselines.py --write BENCHMARKS.md  # also replace its section there
    python benchmarks/baselines.py --quick                # smoke run
"""

from __future__ import annotations

import argparse
import datetime
import math
import platform
import shlex
import statistics
import sys
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjx_biped.engine import baselines, devices, sa
from mjx_biped.engine.runner import device_count_for
from mjx_biped.tasks.offline import objective, training

# The benchmarks' shared helpers (this script's folder is on sys.path when it runs).
from common import code_version, cpu_model, publish, spread

START, END = "<!-- baselines-bench:start -->", "<!-- baselines-bench:end -->"


class Plan(NamedTuple):
    budget: int  # energy evaluations per chain
    chains: int
    cma_chains: int
    cma_budget: int  # CMA-ES: ~1 s per generation here (an 840x840 eigendecomposition)
    repeats: int
    repeat_s: float
    marks: tuple[int, ...]  # evaluation counts the table reports


FULL = Plan(budget=20_000, chains=8, cma_chains=2, cma_budget=1_200, repeats=5, repeat_s=1.0,
            marks=(1_000, 5_000, 20_000))
QUICK = Plan(budget=2_000, chains=2, cma_chains=1, cma_budget=96, repeats=2, repeat_s=0.2, marks=(500, 2_000))
# Evaluations per chain in one compiled call (the engine's: 20 epochs of K = 100).
CALL_EVALUATIONS = 2_000


class Method(NamedTuple):
    label: str
    opt: Any  # baselines.Optimiser
    hyper: Any
    chains: int
    max_devices: int | None = None
    budget: int | None = None  # None: the plan's
    max_call_steps: int | None = None  # a cap on steps per compiled call (slow steps)


def log(msg: str) -> None:
    print(f"[baselines-bench] {msg}", file=sys.stderr, flush=True)


def methods(plan: Plan, energy, cfg, kernel, w, t0_auto: float) -> tuple[list[Method], str | None]:
    """The methods compared, and why evosax's are missing (None if they are there)."""
    one = lambda settings: jax.tree.map(lambda x: x[0], settings)
    sa_opt = baselines.annealing(kernel, cfg.engine)
    greedy = training.RunConfig(**{**cfg.__dict__, "greedy": True})
    out = [Method(label="SA engine, paper schedule (T0 = 1000)", opt=sa_opt,
                  hyper=one(cfg.settings()), chains=plan.chains),
           Method(label=f"SA engine, auto T0 80% (T0 = {t0_auto:.3g})", opt=sa_opt,
                  hyper=one(cfg.settings(t0=t0_auto)), chains=plan.chains),
           Method(label="greedy (same engine, T = 0)", opt=sa_opt,
                  hyper=one(greedy.settings()), chains=plan.chains)]
    adam = baselines.adam(energy)
    for lr in (1e-3, 1e-2, 1e-1):
        out.append(Method(label=f"Adam, lr {lr:g}", opt=adam,
                          hyper=baselines.AdamHyper(learning_rate=jnp.float32(lr), task=w), chains=plan.chains))
    missing = baselines.evosax_missing()
    if missing:
        return out, missing
    n = cfg.task.mlp.n_params
    sa_es, defaults = baselines.evosax_algorithm("SimulatedAnnealing", energy, n, 16)
    out.append(Method(label="evosax SimulatedAnnealing, defaults (pop 16, std 1)", opt=sa_es,
                      hyper=baselines.EvosaxHyper(params=defaults, task=w), chains=plan.chains))
    # Matched: Gaussian steps of our step's size (per-dimension std 0.01: norm ~ 0.29, the std of U(-0.5, 0.5)),
    # k*T starting at our auto T0 and cooling as our schedule does per evaluation (x0.85 every 500).
    matched, defaults = baselines.evosax_algorithm("SimulatedAnnealing", energy, n, 16,
                                                   std_schedule=optax.constant_schedule(0.01))
    hyper = defaults.replace(temperature_init=t0_auto / defaults.boltzmann_constant, temperature_limit=0.0,
                             temperature_decay=0.85 ** (16 / (cfg.temp_var * cfg.k)))
    out.append(Method(label="evosax SimulatedAnnealing, matched (pop 16, std 0.01, our T0 and cooling)", opt=matched,
                      hyper=baselines.EvosaxHyper(params=hyper, task=w), chains=plan.chains))
    cma, defaults = baselines.evosax_algorithm("CMA_ES", energy, n, 24)
    out.append(Method(label=f"evosax CMA_ES (pop 24, std_init 1; one device; budget {plan.cma_budget:,})", opt=cma,
                      hyper=baselines.EvosaxHyper(params=defaults, task=w), chains=plan.cma_chains, max_devices=1,
                      budget=plan.cma_budget, max_call_steps=5))
    return out, None


def timed_call(runner, state, hyper, n_steps: int):
    """``(state after n_steps, wall seconds)``."""
    t = time.perf_counter()
    state = jax.block_until_ready(runner.run(state, hyper, n_steps)[0])
    return state, time.perf_counter() - t


class Measured(NamedTuple):
    label: str
    chains: int
    devices: int
    evaluations: int  # per step
    best: dict[int, list[float]]  # mark -> best energy per chain
    first_call_s: float
    rates: list[float]  # evaluations/s over all chains, per repeat
    engine_rates: list[float]  # our engine's, interleaved


def measure(plan: Plan) -> tuple[list[Measured], dict]:
    cfg = training.RunConfig(chains=plan.chains, k=100, t0_acceptance=0.8)
    problem = objective.make(cfg.task)
    kernel = sa.make_kernel(cfg.engine, problem.energy, problem.incremental)
    runner, _ = training.make_engine(cfg)
    settings, state = training.start(cfg, runner)
    t0_auto = float(np.asarray(settings.schedule.t0)[0])
    keys, params0 = state.key[0], state.params[0]
    w = jax.tree.map(lambda x: x[0], settings.task)
    grad_ok = baselines.gradient_is_finite(problem.energy, params0, w)
    paper = training.RunConfig(chains=plan.chains, k=100)
    todo, missing = methods(plan, problem.energy, paper, kernel, w, t0_auto)

    # The reference for evaluations/s: our engine, paper settings, through the same harness.
    ref = todo[0]
    ref_runner = baselines.make_runner(ref.opt)
    ref_state = ref_runner.init(keys, params0, ref.hyper)
    ref_steps = CALL_EVALUATIONS // ref.opt.evaluations
    ref_state, _ = timed_call(ref_runner, ref_state, ref.hyper, ref_steps)  # compiles
    ref_state, ref_s = timed_call(ref_runner, ref_state, ref.hyper, ref_steps)
    ref_calls = max(1, round(plan.repeat_s / ref_s))

    results = []
    for m in todo:
        budget = m.budget or plan.budget
        log(f"{m.label}: {budget:,} evaluations x {m.chains} chains")
        r = baselines.make_runner(m.opt, m.max_devices)
        n_steps = math.ceil(budget / m.opt.evaluations)
        per_call = max(1, min(n_steps, CALL_EVALUATIONS // m.opt.evaluations, m.max_call_steps or n_steps))
        trace = baselines.run_budget(m.opt, m.hyper, keys[:m.chains], params0[:m.chains], budget,
                                     steps_per_call=per_call, runner=r)
        best = {mark: [float(x) for x in baselines.best_at(trace, mark)] if mark <= budget else None
                for mark in plan.marks}
        st = r.init(keys[:m.chains], params0[:m.chains], m.hyper)
        st, call_s = timed_call(r, st, m.hyper, per_call)  # compiled already by the budget run
        calls = max(1, round(plan.repeat_s / call_s))
        rates, engine_rates = [], []
        for rep in range(plan.repeats):
            t = time.perf_counter()
            for _ in range(calls):
                st = r.run(st, m.hyper, per_call)[0]
            jax.block_until_ready(st)
            rates.append(calls * per_call * m.opt.evaluations * m.chains / (time.perf_counter() - t))
            t = time.perf_counter()
            for _ in range(ref_calls):
                ref_state = ref_runner.run(ref_state, ref.hyper, ref_steps)[0]
            jax.block_until_ready(ref_state)
            engine_rates.append(ref_calls * ref_steps * ref.opt.evaluations * plan.chains / (time.perf_counter() - t))
        n_dev = device_count_for(m.chains, jax.local_devices()[:m.max_devices])
        results.append(Measured(label=m.label, chains=m.chains, devices=n_dev, evaluations=m.opt.evaluations,
                                best=best, first_call_s=trace.seconds[0], rates=rates, engine_rates=engine_rates))
        log(f"{m.label}: median best {float(np.median(trace.best_energy[-1])):.4f}, "
            f"{statistics.median(rates):,.0f} evaluations/s")
    return results, dict(missing=missing, grad_ok=grad_ok, t0_auto=t0_auto)


def iqr(x: list[float] | None) -> str:
    if x is None:
        return "not run"
    lo, hi = np.percentile(x, [25, 75])
    return f"{statistics.median(x):.4f} [{lo:.4f}, {hi:.4f}]"


def render(results: list[Measured], extra: dict, plan: Plan, command: str, quick: bool) -> str:
    marks = " | ".join(f"best E @ {m:,} evals" for m in plan.marks)
    rows = [f"| method | chains | devices | evals / step | {marks} | evals/s (median) | spread | x our engine | first call s |",
            "|---|---:|---:|---:|" + "---:|" * len(plan.marks) + "---:|---:|---:|---:|"]
    for r in results:
        ratio = statistics.median(r.rates) / statistics.median(r.engine_rates)
        rows.append(f"| {r.label} | {r.chains} | {r.devices} | {r.evaluations} | "
                    + " | ".join(iqr(r.best[m]) for m in plan.marks)
                    + f" | {statistics.median(r.rates):,.0f} | {spread(r.rates)} | {ratio:.3g}x | {r.first_call_s:.1f} |")
    engine_all = [x for r in results for x in r.engine_rates]
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    missing = extra["missing"]
    return "\n".join([
        START,
        "## Baselines at the same evaluation budget" + (" (quick smoke run, not a measurement)" if quick else ""),
        "",
        f"Best energy (Eq. 3, default offline task) reached after a number of energy evaluations per chain, "
        f"median [interquartile range] over chains, every method from the same initial parameters (the engine's "
        f"init, seed 0), budget {plan.budget:,} evaluations per chain (= {plan.budget // 100} epochs of the paper's "
        "K = 100); and energy evaluations per second over all chains.",
        "",
        *rows,
        "",
        *([f"- evosax rows skipped: {missing}."] if missing else []),
        f"- gradients of the energy at the initial parameters are finite: {extra['grad_ok']} (the kinematics' "
        "polynomial sin/cos is differentiable; Adam counts one `value_and_grad` as one evaluation).",
        "- evaluations: our engine counts one proposal as one evaluation (its rank-1 MLP update is cheaper than a "
        "full forward pass; the full pass once per epoch is not counted, +1%); Adam one gradient step; evosax one "
        "population member (the whole population is evaluated batched, full forward passes).",
        f"- x our engine: each method's evaluations/s over the median of our engine's (paper settings, "
        f"{plan.chains} chains, same harness) repeats interleaved with its own; our engine's own median over all "
        f"its repeats: {statistics.median(engine_all):,.0f} evaluations/s.",
        f"- evosax CMA_ES runs on one device, {plan.cma_chains} chain(s), a budget of {plan.cma_budget:,} evaluations: "
        "each generation eigendecomposes the 840x840 covariance (~1 s per generation on this CPU once it is "
        "dense), so the full budget would take hours; and on 2 virtual CPU devices its program hung, on one it runs.",
        "- the auto-T0 row uses `RunConfig(t0_acceptance=0.8)` (`training.start`); the matched evosax SA starts "
        "its k*T at that T0 and cools by 0.85 every 500 evaluations, like our schedule per evaluation.",
        f"- machine: {cpu_model()}; jax {jax.__version__} ({jax.default_backend()}), "
        f"numpy {np.__version__}, Python {platform.python_version()}",
        f"- date: {now}; code: {code_version()}; command: `{command}`",
        f"- method: one process, `devices.use_cpu_cores()`; energy columns from one run of the budget per method "
        f"(compiled calls of {CALL_EVALUATIONS:,} evaluations per chain, fewer for CMA_ES); evaluations/s: median of {plan.repeats} repeats of ~{plan.repeat_s:g} s after "
        "it; spread = half the min-max range over the median; first call s = the budget run's first call "
        "(compile + one call).",
        END,
    ])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python benchmarks/baselines.py",
                                description="SA engine vs greedy, Adam and evosax (SimulatedAnnealing, CMA_ES) on the "
                                            "offline energy at the same evaluation budget. Prints a markdown table.")
    p.add_argument("--write", metavar="FILE", help=f"replace the section between {START} and {END} in FILE")
    p.add_argument("--quick", action="store_true", help="smoke run: small budget, 2 chains")
    args = p.parse_args(argv)
    devices.use_cpu_cores()
    plan = QUICK if args.quick else FULL
    command = shlex.join(["python", *(sys.argv if argv is None else ["benchmarks/baselines.py", *argv])])
    t = time.perf_counter()
    results, extra = measure(plan)
    section = render(results, extra, plan, command, args.quick)
    return publish(section, args.write, START, END, log, t)


if __name__ == "__main__":
    sys.exit(main())
