"""Throughput on one CPU: 2 processes × 1 device against 1 process × 2 devices and 1 × 1.

The set-ups, each in fresh processes:

- ``1x1``: one process, JAX's default CPU device (one device, multi-threaded);
- ``1x2``: one process, ``devices.use_cpu_cores()`` (one single-threaded device per core: the CLI's set-up);
- ``2x1``: two processes (``engine.distributed``, gloo), each pinned to one core with one device, as
  ``python -m mjx_biped.launch -n 2`` starts them; the batch sharded over the global mesh;
- ``2x1u``: the same, unpinned (each process one single-threaded device, the OS places them).

With ``--sweeps``, two sweeps instead (``SWEEPS``: an offline one of 4 equal groups,
an online one of 2), each run end to end by ``sweep.execute.run`` (outputs
included) on ``1x2`` and on ``2x1`` in both its ways, ``2x1-shard`` (each group
sharded over both processes, ``--shard-groups``) and ``2x1-spread`` (the groups
dealt to the processes, the default), which the same two processes take turns at
(spread, shard, shard, spread, ...): a worker runs the sweep once per way
(compiles included: ``first``), then ``repeats`` times per way into fresh
directories; their section is its own in BENCHMARKS.md.

Offline (64 and 256 chains): the default offline task (paper settings: 840
parameters, 50 postures, K = 100, one weight per proposal) through the library's
runner, one call = one chunk of a run (``RunConfig().chunk_epochs`` epochs through
``training.chunk_runner``: the chunk, then its telemetry on the host, as a run
does it, in every set-up; with several processes that is the chunk's one
all-gather).  A worker compiles, runs one call, then times ``repeats`` repeats of
about ``repeat_s`` seconds (compile excluded).  Online (``ONLINE_ROBOTS`` robots of
the default online run, native physics): one call = ``ONLINE_CYCLES`` control cycles
(``online.run``: the chunk and its records on the host), the same calls in every
set-up (the robots' work changes as they learn, so set-ups run the same cycles).

The set-ups take turns, round after round, so load drifts hit all of them; a
figure is the median over every repeat of every round (± half its min–max range),
a ratio is of two such medians, and the paired ratio is the median over rounds of
the ratio within each round.  Each worker also reports the time per call spent in
``distributed.host`` once its own compute is done (the wait for the slower process,
then what crosses processes: the all-gather of the chunk's outputs).

    python benchmarks/distributed.py                       # print the table
    python benchmarks/distributed.py --write BENCHMARKS.md # also replace its section there
    python benchmarks/distributed.py --quick               # smoke run (64 chains, one round)
    python benchmarks/distributed.py --sweeps --write BENCHMARKS.md  # the sweeps: spread against sharded
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import itertools
import json
import os
import pathlib
import shlex
import statistics
import subprocess
import sys
import tempfile
import time

from common import code_version, cpu_model, publish, spread

CHAINS = (64, 256)
SETUPS = ("1x1", "1x2", "2x1", "2x1u")
ONLINE_SETUPS = ("1x2", "2x1")
ONLINE = "online"  # the --worker value of the online loop
ONLINE_ROBOTS = 8  # per group: 3 groups, 24 robots (the online CLI's default batch)
ONLINE_CYCLES = 200  # one call
K = 100
START, END = "<!-- distributed-bench:start -->", "<!-- distributed-bench:end -->"
SWEEP_SETUPS = ("1x2", "2x1-shard", "2x1-spread")  # 2x1's two ways come from one launch of 2x1
# Two sweeps of equal groups: offline 8 settings x 16 chains in groups of 32 chains (4 groups, paper settings
# but T0 and 200 epochs); online 4 cells of 4 robots (frontal, native, 1,000 cycles) in groups of 8 (2 groups).
SWEEPS = {
    "sweep": """task = "offline"
out = "unused"
epochs = 200
chains = 16
chunk_epochs = 50
group_chains = 32
[grid]
t0 = [0.0001, 0.001, 0.01, 0.1, 1.0, 10.0, 100.0, 1000.0]
""",
    "online-sweep": """task = "online"
out = "unused"
motion = "frontal"
physics = "native"
chains = 4
max_cycles = 1000
group_chains = 8
[grid]
tilt_deg = [0.0, 0.5, 1.0, 1.5]
""",
}
SWEEP_START, SWEEP_END = "<!-- distributed-sweep-bench:start -->", "<!-- distributed-sweep-bench:end -->"
ONE_DEVICE = "--xla_force_host_platform_device_count=1"
TIMEOUT_S = 600  # one worker launch


def log(msg: str) -> None:
    print(f"[{datetime.datetime.now():%H:%M:%S}] {msg}", file=sys.stderr, flush=True)


def _offline(chains: int):
    """``(call, state, work per call)`` of the offline engine at ``chains``: one chunk of a run."""
    from mjx_biped.tasks.offline import training

    cfg = training.RunConfig(chains=chains, k=K)
    runner, _ = training.make_engine(cfg)
    settings = cfg.settings()
    chunk = training.chunk_runner(runner, settings)
    return (lambda s: chunk(s, cfg.chunk_epochs)[0]), training.init_state(cfg, runner, settings), \
        cfg.chunk_epochs * K * chains


def _online():
    """``(call, robots, robot-steps per call)`` of the online loop: ``ONLINE_CYCLES`` cycles, records on the host."""
    import jax
    import numpy as np

    from mjx_biped.tasks.online import env, training
    from mjx_biped.tasks.online.config import OnlineConfig

    cfg = OnlineConfig(chains=ONLINE_ROBOTS, physics="native").resolved()
    online, settings = env.make(cfg.controller), cfg.settings()

    def call(robots):
        robots, records = online.run(robots, settings, ONLINE_CYCLES)
        jax.tree.map(np.asarray, records)
        return robots
    n = ONLINE_ROBOTS * len(cfg.groups())
    return call, training.init_robots(cfg, online, settings), n * ONLINE_CYCLES


def sweep_worker(ns: argparse.Namespace) -> None:
    """Runs the sweep ``ns.worker`` (of ``SWEEPS``) in this process (one of several, with the cluster flags),
    each run into a fresh directory beside ``ns.out``: once per way (2x1: spread and sharded), then
    ``ns.repeats`` times per way, timed, the ways taking turns (ABBA)."""
    from mjx_biped.cli.args import join_cluster
    from mjx_biped.engine import devices, distributed
    from mjx_biped.sweep import execute, grouping, spec

    devices.use_cpu_cores()
    join_cluster(ns, "benchmarks/distributed.py")
    import jax

    where = pathlib.Path(ns.out).parent  # shared by the processes
    if distributed.is_main():
        (where / "sweep.toml").write_text(SWEEPS[ns.worker])
    distributed.barrier("sweep file")
    sweep = spec.load(where / "sweep.toml")
    work = sum(grouping.work(sweep, g) for g in grouping.plan(sweep))

    runs = itertools.count()

    def once(way: str) -> float:
        i = next(runs)
        distributed.barrier(f"run {i}")  # the processes start together
        t = time.perf_counter()
        outcome = execute.run(dataclasses.replace(sweep, out=where / f"run-{i}"), progress=False,
                              spread=way == "2x1-spread")
        assert outcome.complete and outcome.computed == outcome.groups
        return time.perf_counter() - t
    ways = SWEEP_SETUPS[1:] if distributed.process_count() > 1 else SWEEP_SETUPS[:1]
    first = {w: once(w) for w in ways}
    rates = {w: [] for w in ways}
    for r in range(ns.repeats):
        for w in ways if r % 2 else ways[::-1]:
            rates[w].append(work / once(w))
    if distributed.is_main():
        with open(ns.out, "w") as f:
            json.dump({w: dict(setup=w, devices=jax.device_count(), processes=jax.process_count(),
                               groups=len(grouping.plan(sweep)), first_call_s=first[w], rates=rates[w])
                       for w in ways}, f)


def worker(ns: argparse.Namespace) -> None:
    """Times the offline engine at ``ns.worker`` chains (or the online loop) in this process (one of several,
    with the cluster flags)."""
    from mjx_biped.cli.args import join_cluster
    from mjx_biped.engine import devices, distributed

    if ns.setup in ("1x2", "2x1"):
        devices.use_cpu_cores()  # 2x1: pinned to one core, so one device
    join_cluster(ns, "benchmarks/distributed.py")
    import jax

    gather_s = []
    host = distributed.host

    def timed_host(tree):  # the runner looks ``distributed.host`` up at each call
        jax.block_until_ready(tree)  # the chunk's compute, which ``host`` would wait for, is not counted
        t = time.perf_counter()
        out = host(tree)
        gather_s.append(time.perf_counter() - t)
        return out
    distributed.host = timed_host
    online = ns.worker == ONLINE
    call, state, work = _online() if online else _offline(int(ns.worker))
    t = time.perf_counter()
    state = jax.block_until_ready(call(state))
    first_s = time.perf_counter() - t
    t = time.perf_counter()
    state = jax.block_until_ready(call(state))
    calls = 1 if online else max(1, round(ns.repeat_s / (time.perf_counter() - t)))
    calls = int(distributed.main_text(str(calls)))  # every process runs as many calls as process 0
    rates, gather_s[:] = [], []
    for _ in range(ns.repeats):
        t = time.perf_counter()
        for _ in range(calls):
            state = call(state)
        jax.block_until_ready(state)
        rates.append(calls * work / (time.perf_counter() - t))
    if distributed.is_main():
        with open(ns.out, "w") as f:
            json.dump(dict(setup=ns.setup, devices=jax.device_count(), processes=jax.process_count(), calls=calls,
                           first_call_s=first_s, rates=rates,
                           gather_ms=1e3 * sum(gather_s) / (calls * ns.repeats)), f)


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


def run_setup(setup: str, workload: str, repeats: int, repeat_s: float) -> dict:
    """One worker launch of ``setup`` on ``workload`` (a chain count, or ``online``): its processes, their
    result from process 0."""
    from mjx_biped.cli import launch
    from mjx_biped.engine import devices

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "result.json")
        base = [sys.executable, os.path.abspath(__file__), "--worker", workload, "--setup", setup, "--out", out,
                "--repeats", str(repeats), "--repeat-s", str(repeat_s)]
        flags = {"1x1": ONE_DEVICE, "2x1u": f"{ONE_DEVICE} {devices.THREAD_FLAG}=false"}.get(setup)
        env = {**os.environ, "XLA_FLAGS": flags} if flags else None
        if setup.startswith("2x1"):
            port = launch.free_port()
            own = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
            with _environment(env):
                procs = launch.start([[*base, *own, "--process-id", str(i)] for i in range(2)],
                                     None if setup == "2x1u" else launch.core_shares(2))
            code = launch.wait(procs)
        else:
            code = subprocess.run(base, env=env, timeout=TIMEOUT_S).returncode
        if code:
            raise RuntimeError(f"the {setup} worker on {workload} failed with exit code {code}")
        with open(out) as f:
            return json.load(f)


def setups_of(workload: str) -> tuple[str, ...]:
    return SWEEP_SETUPS if workload in SWEEPS else ONLINE_SETUPS if workload == ONLINE else SETUPS


def launches_of(workload: str) -> tuple[str, ...]:
    """The set-ups launched for ``workload`` (a sweep's 2x1 launch times both its ways)."""
    return ("1x2", "2x1") if workload in SWEEPS else setups_of(workload)


def measure(workloads: tuple[str, ...], rounds: int, repeats: int, repeat_s: float) -> dict:
    """``{(setup, workload): [the result of each round]}``, set-ups taking turns within each round."""
    results: dict[tuple[str, str], list[dict]] = {}
    for r in range(rounds):
        for w in workloads:
            for launched in launches_of(w):
                out = run_setup(launched, w, repeats, repeat_s)
                for setup, res in (out.items() if w in SWEEPS else [(launched, out)]):
                    results.setdefault((setup, w), []).append(res)
                    host = f", {res['gather_ms']:.2f} ms per call in distributed.host" if "gather_ms" in res else ""
                    log(f"round {r + 1}/{rounds}: {setup} on {w} ({res['devices']} devices): "
                        f"{statistics.median(res['rates']):,.0f}/s{host} (first call {res['first_call_s']:.1f} s); "
                        f"load {os.getloadavg()[0]:.2f}")
    return results


def _figures(results: dict, workload: str):
    """Per set-up: every repeat's rate, and the median rate of each round."""
    every = {s: [x for res in results[(s, workload)] for x in res["rates"]] for s in setups_of(workload)}
    rounds = {s: [statistics.median(res["rates"]) for res in results[(s, workload)]] for s in setups_of(workload)}
    return every, rounds


def _paired(rounds: dict, a: str, b: str) -> str:
    """The median over rounds of a / b within each round, with its range."""
    r = [x / y for x, y in zip(rounds[a], rounds[b])]
    return f"{statistics.median(r):.2f}× ({min(r):.2f}–{max(r):.2f})"


def _row(results: dict, workload: str, ratios: tuple[tuple[str, str], ...]) -> tuple[str, float]:
    every, rounds = _figures(results, workload)
    med = {s: statistics.median(v) for s, v in every.items()}
    gather = statistics.median(res["gather_ms"] for res in results[("2x1", workload)])
    row = (" | ".join(f"{med[s]:,.0f} ({spread(every[s])})" for s in setups_of(workload))
           + " | " + " | ".join(f"{med[a] / med[b]:.2f}×" for a, b in ratios)
           + f" | {_paired(rounds, '2x1', '1x2')} | {gather:.1f} |")
    return row, med["2x1"] / med["1x2"]


def render_sweeps(results: dict, command: str, load: tuple[float, ...], args) -> str:
    """The sweeps' section: per sweep and set-up the work per second, the first run's seconds, the ratios."""
    ratios = (("2x1-spread", "2x1-shard"), ("2x1-spread", "1x2"), ("2x1-shard", "1x2"))
    lines = [SWEEP_START, "## Several processes on one CPU: a sweep's groups spread or sharded", "",
             f"- command: `{command}`",
             f"- machine: {cpu_model()}, {os.cpu_count()} cores; load average before / after: "
             f"{load[0]:.2f} / {load[1]:.2f} (1 min)",
             f"- code: {code_version()}; measured {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC",
             f"- method: {args.rounds} rounds, each launching 1x2 and then 2x1 in fresh processes; per launch, per way "
             f"of running the sweep (2x1: spread and sharded, in the same two processes), the sweep once (compiles "
             f"included: `first s`; 2x1-shard's runs first in its launch, so it also pays the processes' one-time "
             f"costs, imports and the first outputs, which 2x1-spread's then does not), then {args.repeats} timed "
             "runs into fresh directories, 2x1's two ways taking "
             "turns (spread, shard, shard, spread, …); a run is `sweep.execute.run` end to end (groups, `groups/`, "
             "outputs); figures are medians over every timed run (± half the min–max range); the paired ratio is the "
             "median over rounds of the ratio of the two ways' medians within a round's 2x1 launch",
             "- sweeps (`SWEEPS` in the script): offline 8 settings × 16 chains, 200 epochs, K = 100, in 4 groups of "
             "32 chains; online 4 cells × 4 robots (frontal, native, 1,000 cycles) in 2 groups of 8 robots",
             "- set-ups: 1x2 = one process, 2 single-threaded devices; 2x1-shard = 2 pinned processes of one device "
             "each, every group sharded over both (`--shard-groups`); 2x1-spread = the same processes, the groups "
             "dealt to them, each computed alone (the default)", "",
             "| sweep | " + " | ".join(f"{s} work/s" for s in SWEEP_SETUPS) + " | "
             + " | ".join(f"{s} first s" for s in SWEEP_SETUPS) + " | "
             + " | ".join(f"{a} / {b}" for a, b in ratios) + " | spread / shard paired |",
             "|---" + "|---:" * (2 * len(SWEEP_SETUPS) + len(ratios) + 1) + "|"]
    for w in SWEEPS:
        every, rounds = _figures(results, w)
        med = {s: statistics.median(v) for s, v in every.items()}
        first = {s: statistics.median(res["first_call_s"] for res in results[(s, w)]) for s in SWEEP_SETUPS}
        unit = "robot-cycles" if w == "online-sweep" else "proposals"
        lines.append(f"| {w} ({results[(SWEEP_SETUPS[0], w)][0]['groups']} groups; {unit}) | "
                     + " | ".join(f"{med[s]:,.0f} ({spread(every[s])})" for s in SWEEP_SETUPS) + " | "
                     + " | ".join(f"{first[s]:.1f}" for s in SWEEP_SETUPS) + " | "
                     + " | ".join(f"{med[a] / med[b]:.2f}×" for a, b in ratios)
                     + f" | {_paired(rounds, '2x1-spread', '2x1-shard')} |")
    lines.append(SWEEP_END)
    return "\n".join(lines)


def render(results: dict, workloads: tuple[str, ...], command: str, load: tuple[float, ...], args) -> str:
    from mjx_biped.tasks.offline.config import RunConfig

    chains = [w for w in workloads if w != ONLINE]
    ratios = (("2x1", "1x2"), ("2x1u", "1x2"), ("2x1", "1x1"), ("1x2", "1x1"))
    lines = [START, "## Several processes on one CPU (offline engine, online loop)", "",
             f"- command: `{command}`",
             f"- machine: {cpu_model()}, {os.cpu_count()} cores; load average before / after: "
             f"{load[0]:.2f} / {load[1]:.2f} (1 min)",
             f"- code: {code_version()}; measured {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC",
             f"- method: {args.rounds} rounds, each running every set-up in fresh processes in turn; per launch "
             f"{args.repeats} timed repeats after one warm-up call (compile excluded); figures are medians over "
             "every repeat (± half the min–max range); the paired ratio is the median over rounds of the ratio "
             "within a round (its range in brackets); `host ms` is 2x1's time per call in `distributed.host` after "
             "the process's own compute has finished: the wait for the slower process, then the all-gather of the "
             "call's outputs (all that crosses processes)",
             f"- offline: one call = one chunk of a run ({RunConfig().chunk_epochs} epochs, its telemetry copied to "
             f"the host), repeats of ~{args.repeat_s:g} s; paper settings (840 parameters, 50 postures, K = {K})",
             f"- online: the default online batch ({ONLINE_ROBOTS} robots × 3 groups, native physics), one call = "
             f"{ONLINE_CYCLES} cycles (records copied to the host), every set-up running the same cycles",
             "- set-ups: 1x1 = one process, JAX's default CPU device; 1x2 = one process, `devices.use_cpu_cores()` "
             "(2 single-threaded devices); 2x1 = 2 processes of one single-threaded device each, pinned to a core, "
             "one global mesh over gloo (`python -m mjx_biped.launch -n 2`); 2x1u = the same, unpinned", ""]
    if chains:
        lines += ["| chains | " + " | ".join(f"{s} proposals/s" for s in SETUPS)
                  + " | " + " | ".join(f"{a} / {b}" for a, b in ratios) + " | 2x1 / 1x2 paired | host ms |",
                  "|---:" * (len(SETUPS) + len(ratios) + 3) + "|"]
        for c in chains:
            row, r = _row(results, c, ratios)
            lines.append(f"| {c} | {row}")
            if c == "64":
                target = r
        lines.append("")
    if ONLINE in workloads:
        lines += ["| online robots | 1x2 robot-steps/s | 2x1 robot-steps/s | 2x1 / 1x2 | 2x1 / 1x2 paired | host ms |",
                  "|---:" * 6 + "|", f"| {3 * ONLINE_ROBOTS} | {_row(results, ONLINE, (('2x1', '1x2'),))[0]}", ""]
    if "64" in chains:
        lines += [f"Target (offline, 64 chains, 2x1 ≥ 0.9× 1x2): {target:.2f}× — {'met' if target >= 0.9 else 'NOT met'}."]
    lines.append(END)
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from mjx_biped.cli.args import add_cluster_arguments

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", metavar="FILE", help=f"replace the section between {START} and {END} in FILE")
    p.add_argument("--quick", action="store_true", help="64 chains, one round, short repeats")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--repeat-s", type=float, default=2.0)
    p.add_argument("--no-online", action="store_true", help="leave out the online loop's row")
    p.add_argument("--sweeps", action="store_true", help="measure the sweeps (SWEEPS: groups spread or sharded) "
                                                         "instead, into their own section")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--setup", choices=SETUPS, default="1x2", help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help=argparse.SUPPRESS)
    add_cluster_arguments(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker is not None:
        (sweep_worker if args.worker in SWEEPS else worker)(args)
        return 0
    t = time.perf_counter()
    if args.quick:
        args.rounds, args.repeats, args.repeat_s = 1, 2, 1.0
    workloads = tuple(SWEEPS) if args.sweeps else \
        tuple(map(str, CHAINS[:1] if args.quick else CHAINS)) + (() if args.no_online else (ONLINE,))
    load0 = os.getloadavg()[0]
    results = measure(workloads, args.rounds, args.repeats, args.repeat_s)
    command = ("python benchmarks/distributed.py " + " ".join(map(shlex.quote, argv or sys.argv[1:]))).strip()
    load = (load0, os.getloadavg()[0])
    if args.sweeps:
        return publish(render_sweeps(results, command, load, args), args.write, SWEEP_START, SWEEP_END, log, t)
    return publish(render(results, workloads, command, load, args), args.write, START, END, log, t)


if __name__ == "__main__":
    sys.exit(main())
