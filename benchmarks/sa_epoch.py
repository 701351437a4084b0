"""Online SA epochs (Algorithm 3's kernel, K = 50) with and without XLA:CPU's small-loop option: one robot alone,
and a vmapped group of robots (``Controller.sa_group``).

Each variant runs in its own process (XLA reads its flags once), on one
single-threaded CPU device: the robots of ``OnlineConfig()``'s clean group at
their start, their first target's task, ``--epochs`` epochs in one
``fori_loop``, median over 7 calls after the compile, per robot-epoch.
``whole``: ``devices.use_cpu_cores``' ``LOOP_OPTION`` (loops without scatter
compiled into one function; a group's one-weight additions lane by lane,
``sa.add_at``); ``op by op``: XLA's default threshold (1,024 bytes), which runs
an epoch's proposal loop op by op.  Robot 0's final parameters must agree to
the bit between the variants for the rows to count as the same computation; the
table says if they do.

    python benchmarks/sa_epoch.py                        # print the section
    python benchmarks/sa_epoch.py --write BENCHMARKS.md  # also replace it there
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from mjx_biped.engine.devices import LOOP_OPTION

from common import code_version, cpu_model, publish

START, END = "<!-- sa-epoch:start -->", "<!-- sa-epoch:end -->"
REPEATS = 7
VARIANTS = {"whole (the online CLIs)": LOOP_OPTION, "op by op (XLA's default)": "xla_cpu_small_while_loop_byte_threshold=1024"}


def measure(epochs: int, group: int) -> dict:
    """This process's measurement (``--child``): compile seconds, µs per robot-epoch (median, min), a digest of
    robot 0's result."""
    import statistics

    import jax
    import jax.numpy as jnp

    from mjx_biped.robot import model
    from mjx_biped.tasks.online import env, training
    from mjx_biped.tasks.online.config import OnlineConfig

    config = OnlineConfig(chains=group, physics="native", tilt_deg=0.0, added_mass=0.0).resolved()
    e = env.Env.of(config.controller, model.load())
    settings = training.batch_settings(config)
    robots = jax.jit(jax.vmap(e.init))(training.robot_keys(config.seed, group), settings)
    tasks = jax.jit(jax.vmap(e.sense))(robots, settings).task

    def anneal(chain, task, s):
        s_cycle = s.sa._replace(task=task)
        return jax.lax.fori_loop(0, epochs, lambda i, c: e.kernel.step(c, s_cycle)[0], chain)

    lone = lambda *a: jax.tree.map(lambda x: x[None], anneal(*jax.tree.map(lambda x: x[0], a)))
    run = jax.jit(lone if group == 1 else jax.vmap(anneal))
    args = (robots.chain, tasks, settings)
    t = time.perf_counter()
    out = jax.block_until_ready(run(*args))
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(REPEATS):
        t = time.perf_counter()
        out = jax.block_until_ready(run(*args))
        times.append((time.perf_counter() - t) / epochs / group * 1e6)
    digest = float(jnp.sum(out.best_params[0] * jnp.arange(out.best_params.shape[1]))) + float(out.best_energy[0])
    return {"compile_s": compile_s, "median_us": statistics.median(times), "min_us": min(times), "digest": digest}


def child(option: str, epochs: int, group: int) -> dict:
    """``measure`` in a process of its own whose XLA runs with the backend option ``option``."""
    flags = f"--xla_force_host_platform_device_count=1 --xla_cpu_multi_thread_eigen=false " \
            f"--xla_backend_extra_options={option}"
    env = dict(os.environ, XLA_FLAGS=flags)
    out = subprocess.run([sys.executable, __file__, "--child", "--epochs", str(epochs), "--group", str(group)],
                         env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def render(results: dict[tuple[str, int], list[dict]], epochs: int, command: str) -> str:
    import statistics

    median = lambda rs: statistics.median(r["median_us"] for r in rs)
    base = median(results[("op by op (XLA's default)", min(group for _, group in results))])
    digests = {r["digest"] for rs in results.values() for r in rs}
    rows = [f"| {group} | {name} | {median(rs):.1f} | {min(r['min_us'] for r in rs):.1f} | {base / median(rs):.2f}x | "
            f"{statistics.median(r['compile_s'] for r in rs):.1f} |" for (name, group), rs in results.items()]
    return "\n".join([
        START,
        "## Online SA epochs, compiled whole or op by op (XLA:CPU)",
        "",
        f"`{command}` — code {code_version()}, {cpu_model()}, {epochs} epochs of the robots' first target "
        f"(K = 50), one single-threaded device, each variant in its own process, alternated, "
        f"{len(next(iter(results.values())))} processes each, median of {REPEATS} calls per process.",
        "",
        "| robots (vmapped) | loops | µs per robot-epoch (median) | min | speed-up (against the first op-by-op row) "
        "| compile + first call, s |",
        "|---:|---|---:|---:|---:|---:|",
        *rows,
        "",
        "- Robot 0's parameters after the run: " + ("the same to the bit in every variant." if len(digests) == 1
                                                     else "**differ** between the variants (rounding)."),
        END,
    ])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--groups", default="1,8", help="robots per vmapped group, comma-separated (default: 1,8)")
    p.add_argument("--processes", type=int, default=2, help="processes per variant, alternated")
    p.add_argument("--write", metavar="FILE", help="replace the section in FILE (e.g. BENCHMARKS.md)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--group", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.epochs, args.group)))
        return 0
    t0 = time.perf_counter()
    variants = [(name, int(g)) for g in args.groups.split(",") for name in VARIANTS]
    results = {v: [] for v in variants}
    for _ in range(args.processes):
        for name, group in variants:
            results[(name, group)].append(child(VARIANTS[name], args.epochs, group))
            print(f"{name}, {group}: {results[(name, group)][-1]}", file=sys.stderr)
    command = "python benchmarks/sa_epoch.py" + (f" --epochs {args.epochs}" if args.epochs != 200 else "") + (
        f" --groups {args.groups}" if args.groups != "1,8" else "")
    return publish(render(results, args.epochs, command), args.write, START, END,
                   lambda m: print(m, file=sys.stderr), t0)


if __name__ == "__main__":
    sys.exit(main())
