"""Offline SA throughput on one CPU: 2 processes × 1 device against 1 process × 2 devices and 1 × 1.

The set-ups, each in fresh processes, on the default offline task (paper
settings: 840 parameters, 50 postures, K = 100, one weight per proposal),
through the library's runner (``training.make_engine`` / ``runner.run``), at 64
and 256 chains:

- ``1x1``: one process, JAX's default CPU device (one device, multi-threaded);
- ``1x2``: one process, ``devices.use_cpu_cores()`` (one single-threaded device per core: the CLI's set-up);
- ``2x1``: two processes (``engine.distributed``, gloo), each pinned to one core with one device, as
  ``python -m mjx_biped.launch -n 2`` starts them; the chains sharded over the global mesh, each call's
  telemetry all-gathered (as a run does per chunk);
- ``2x1u``: the same, unpinned (each process one single-threaded device, the OS places them).

A worker compiles, runs one call, then times ``repeats`` repeats of about
``repeat_s`` seconds (compile excluded).  The set-ups take turns, round after
round, so load drifts hit all of them; a figure is the median over every
repeat of every round, and a ratio is of two such medians.

    python benchmarks/distributed.py                       # print the table
    python benchmarks/distributed.py --write BENCHMARKS.md # also replace its section there
    python benchmarks/distributed.py --quick               # smoke run (64 chains, one round)
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import math
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time

from common import code_version, cpu_model, publish, spread

CHAINS = (64, 256)
SETUPS = ("1x1", "1x2", "2x1", "2x1u")
K = 100
PROPOSALS_PER_CALL = 20_000  # sizes E, the epochs per ``runner.run`` call (a chunk)
START, END = "<!-- distributed-bench:start -->", "<!-- distributed-bench:end -->"
ONE_DEVICE = "--xla_force_host_platform_device_count=1"
TIMEOUT_S = 600  # one worker launch


def log(msg: str) -> None:
    print(f"[{datetime.datetime.now():%H:%M:%S}] {msg}", file=sys.stderr, flush=True)


def worker(ns: argparse.Namespace) -> None:
    """Times the engine at ``ns.worker`` chains in this process (one of several, with the cluster flags)."""
    from mjx_biped.cli.args import join_cluster
    from mjx_biped.engine import devices, distributed

    if ns.setup in ("1x2", "2x1"):
        devices.use_cpu_cores()  # 2x1: pinned to one core, so one device
    join_cluster(ns, "benchmarks/distributed.py")
    import jax

    from mjx_biped.tasks.offline import training

    chains = ns.worker
    cfg = training.RunConfig(chains=chains, k=K)
    runner, _ = training.make_engine(cfg)
    settings = cfg.settings()
    state = training.init_state(cfg, runner, settings)
    n_epochs = max(1, math.ceil(PROPOSALS_PER_CALL / (K * chains)))
    run = lambda s: runner.run(s, settings, n_epochs=n_epochs)[0]
    t = time.perf_counter()
    state = jax.block_until_ready(run(state))
    first_s = time.perf_counter() - t
    t = time.perf_counter()
    state = jax.block_until_ready(run(state))
    calls = max(1, round(ns.repeat_s / (time.perf_counter() - t)))
    calls = int(distributed.main_text(str(calls)))  # every process runs as many calls as process 0
    rates = []
    for _ in range(ns.repeats):
        t = time.perf_counter()
        for _ in range(calls):
            state = run(state)
        jax.block_until_ready(state)
        rates.append(calls * n_epochs * K * chains / (time.perf_counter() - t))
    if distributed.is_main():
        with open(ns.out, "w") as f:
            json.dump(dict(setup=ns.setup, chains=chains, devices=jax.device_count(), processes=jax.process_count(),
                           epochs_per_call=n_epochs, calls=calls, first_call_s=first_s, rates=rates), f)


@contextlib.contextmanager
def _environment(env: dict | None):
    """``os.environ`` replaced by ``env`` (None: unchanged) for the processes started inside."""
    saved = dict(os.environ)
    if env is not None:
        os.environ.update(env)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def run_setup(setup: str, chains: int, repeats: int, repeat_s: float) -> dict:
    """One worker launch of ``setup``: its processes, their result from process 0."""
    from mjx_biped.cli import launch
    from mjx_biped.engine import devices

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "result.json")
        base = [sys.executable, os.path.abspath(__file__), "--worker", str(chains), "--setup", setup, "--out", out,
                "--repeats", str(repeats), "--repeat-s", str(repeat_s)]
        flags = {"1x1": ONE_DEVICE, "2x1u": f"{ONE_DEVICE} {devices.THREAD_FLAG}=false"}.get(setup)
        env = {**os.environ, "XLA_FLAGS": flags} if flags else None
        if setup.startswith("2x1"):
            port = launch.free_port()
            own = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
            with _environment(env):
                procs = launch.start([[*base, *own, "--process-id", str(i)] for i in range(2)],
                                     launch.core_shares(2) if setup == "2x1" else None)
            code = launch.wait(procs)
        else:
            code = subprocess.run(base, env=env, timeout=TIMEOUT_S).returncode
        if code:
            raise RuntimeError(f"the {setup} worker at {chains} chains failed with exit code {code}")
        with open(out) as f:
            return json.load(f)


def measure(chains: tuple[int, ...], rounds: int, repeats: int, repeat_s: float) -> dict:
    """``{(setup, chains): [rates of every repeat of every round]}``, set-ups taking turns."""
    rates: dict[tuple[str, int], list[float]] = {}
    for r in range(rounds):
        for c in chains:
            for setup in SETUPS:
                res = run_setup(setup, c, repeats, repeat_s)
                rates.setdefault((setup, c), []).extend(res["rates"])
                log(f"round {r + 1}/{rounds}: {setup} at {c} chains ({res['devices']} devices): "
                    f"{statistics.median(res['rates']):,.0f} proposals/s (first call {res['first_call_s']:.1f} s)")
    return rates


def render(rates: dict, chains: tuple[int, ...], command: str, load: tuple[float, ...], args) -> str:
    med = {k: statistics.median(v) for k, v in rates.items()}
    lines = [START, "## Several processes on one CPU (offline engine)", "",
             f"- command: `{command}`",
             f"- machine: {cpu_model()}, {os.cpu_count()} cores; load average before / after: "
             f"{load[0]:.2f} / {load[1]:.2f} (1 min)",
             f"- code: {code_version()}; measured {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC",
             f"- method: {args.rounds} rounds, each running every set-up in fresh processes in turn; per launch "
             f"{args.repeats} timed repeats of ~{args.repeat_s:g} s after one warm-up call (compile excluded); "
             f"medians over every repeat; {PROPOSALS_PER_CALL:,} proposals per call (one chunk), paper "
             "settings (840 parameters, 50 postures, K = 100)",
             "- set-ups: 1x1 = one process, JAX's default CPU device; 1x2 = one process, `devices.use_cpu_cores()` "
             "(2 single-threaded devices); 2x1 = 2 processes of one single-threaded device each, pinned to a core, "
             "one global mesh over gloo (`python -m mjx_biped.launch -n 2`); 2x1u = the same, unpinned", "",
             "| chains | " + " | ".join(f"{s} proposals/s" for s in SETUPS)
             + " | 2x1 / 1x2 | 2x1u / 1x2 | 2x1 / 1x1 | 1x2 / 1x1 |",
             "|---:" * (len(SETUPS) + 5) + "|"]
    for c in chains:
        m = {s: med[(s, c)] for s in SETUPS}
        lines.append(f"| {c} | " + " | ".join(f"{m[s]:,.0f} ({spread(rates[(s, c)])})" for s in SETUPS)
                     + f" | {m['2x1'] / m['1x2']:.2f}× | {m['2x1u'] / m['1x2']:.2f}× | {m['2x1'] / m['1x1']:.2f}× "
                       f"| {m['1x2'] / m['1x1']:.2f}× |")
    if 64 in chains:
        r = med[("2x1", 64)] / med[("1x2", 64)]
        lines += ["", f"Target (offline, 64 chains, 2x1 ≥ 0.9× 1x2): {r:.2f}× — {'met' if r >= 0.9 else 'NOT met'}."]
    lines.append(END)
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from mjx_biped.cli.args import add_cluster_arguments

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", metavar="FILE", help=f"replace the section between {START} and {END} in FILE")
    p.add_argument("--quick", action="store_true", help="64 chains, one round, short repeats")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--repeat-s", type=float, default=2.0)
    p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--setup", choices=SETUPS, default="1x2", help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help=argparse.SUPPRESS)
    add_cluster_arguments(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker is not None:
        worker(args)
        return 0
    t = time.perf_counter()
    if args.quick:
        args.rounds, args.repeats, args.repeat_s = 1, 2, 1.0
    chains = CHAINS[:1] if args.quick else CHAINS
    load0 = os.getloadavg()[0]
    rates = measure(chains, args.rounds, args.repeats, args.repeat_s)
    command = "python benchmarks/distributed.py " + " ".join(map(shlex.quote, argv or sys.argv[1:]))
    section = render(rates, chains, command.strip(), (load0, os.getloadavg()[0]), args)
    return publish(section, args.write, START, END, log, t)


if __name__ == "__main__":
    sys.exit(main())
