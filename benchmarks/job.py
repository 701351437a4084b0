"""The default job's online loop, as the CLI runs it, against bare native MuJoCo (issue 9's loop targets).

For each robot count R, in a process of its own set up as ``python -m
mjx_biped.online`` sets itself up (``devices.use_cpu_cores(whole_loops=True)``:
one single-threaded XLA device per core, loops compiled whole): R clean robots
(``OnlineConfig(chains=R, tilt_deg=0, added_mass=0)``, the default job's frontal
raise, Δc, Algorithm 3's SA and Algorithm 5) run ``env.make``'s loop in chunks
of ``chunk_cycles`` from the start until every robot has a verdict (the whole
job: a robot anneals in a few percent of its cycles, mostly at the start of each
target), the chunk compiled ahead and not timed.  The job's rate is R × the
cycles run over the loop's wall time.

The yardstick is native MuJoCo stepping R copies of the model on 2 threads
(``mujoco.rollout.Rollout``, a persistent pool, ``benchmarks/online.py``'s
``Native``: open loop, the set-point ramp of the motion, 1,000 steps per call),
measured right before and right after the job in the same process; the ratio is
the job's rate over the median of those native rates.

    python benchmarks/job.py                         # print the section
    python benchmarks/job.py --write BENCHMARKS.md   # also replace it there
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from common import code_version, cpu_model, peak_rss_mib, publish
from online import Native, ramp_controls

START, END = "<!-- job-bench:start -->", "<!-- job-bench:end -->"
TARGETS = {12: 0.5, 64: 0.7}  # issue 9: the loop with SA against bare native, at these robot counts
NATIVE_STEPS = 1000  # steps per native rollout call
NATIVE_REPEAT_S = 2.0


def measure(robots: int) -> dict:
    """This process's row (``--child``): the whole job's loop, timed, between native repeats."""
    import jax
    import numpy as np

    from mjx_biped.robot import model
    from mjx_biped.tasks.online import env, task, training

    config = training.OnlineConfig(chains=robots, tilt_deg=0.0, added_mass=0.0, physics="native").resolved()
    m = model.load()
    native = Native(m, robots, ramp_controls(m, config, NATIVE_STEPS))
    native.run()  # warm the pool
    online = env.make(config.controller)
    settings = training.batch_settings(config)
    robots0 = jax.block_until_ready(training.init_robots(config, online, settings))
    t = time.perf_counter()
    online.prepare(robots0, settings, config.chunk_cycles)
    compile_s = time.perf_counter() - t
    rates = [native.run(NATIVE_REPEAT_S)[0]]
    state, cycles, epochs0 = robots0, 0, int(np.sum(np.asarray(robots0.chain.epoch)))
    t, cpu = time.perf_counter(), time.process_time()
    while cycles < config.max_cycles and not training.decided(state):
        state, _ = online.run(state, settings, config.chunk_cycles)
        cycles += config.chunk_cycles
    jax.block_until_ready(state)
    wall, cpu = time.perf_counter() - t, time.process_time() - cpu
    rates.append(native.run(NATIVE_REPEAT_S)[0])
    rates.append(native.run(NATIVE_REPEAT_S)[0])
    status = np.asarray(state.status)
    epochs = int(np.sum(np.asarray(state.chain.epoch))) - epochs0
    return dict(robots=robots, cycles=cycles, wall_s=wall, cores_used=cpu / wall, compile_s=compile_s,
                rate=robots * cycles / wall, native_rates=rates, epochs_per_robot_cycle=epochs / (robots * cycles),
                completed=int(np.sum(status == task.Verdict.COMPLETED)), rss_mib=peak_rss_mib())


def child(robots: int) -> dict:
    """``measure`` in a fresh process with the online CLI's device set-up."""
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from mjx_biped.engine import devices; "
            "devices.use_cpu_cores(whole_loops=True); import job, json; print(json.dumps(job.measure(int(sys.argv[2]))))")
    out = subprocess.run([sys.executable, "-c", code, os.path.dirname(os.path.abspath(__file__)), str(robots)],
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def render(rows: list[dict], command: str, load: tuple[str, str]) -> str:
    lines = [
        START,
        "## The default job's loop against bare native MuJoCo (the CLI's set-up)",
        "",
        f"`{command}` — code {code_version()}, {cpu_model()}, load average (1, 5, 15 min) before / after: "
        f"{load[0]} / {load[1]}. Each row in its own process set up as the online CLI (one single-threaded XLA "
        "device per core, loops compiled whole): R clean robots on the frontal raise from the start until every "
        "robot has a verdict, the chunk compiled ahead (not timed), against native MuJoCo stepping R copies on "
        f"2 threads (`mujoco.rollout`, open loop, {NATIVE_STEPS:,} steps per call) before and after the job.",
        "",
        "| robots | cycles | loop wall s | robot-steps/s | bare native steps/s (median) | x native | target "
        "| SA epochs per robot-cycle | completed | cores used | compile s | peak RSS MiB |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        native = statistics.median(r["native_rates"])
        target = TARGETS.get(r["robots"])
        verdict = "—" if target is None else f"≥ {target}x: {'met' if r['rate'] / native >= target else 'NOT met'}"
        lines.append(f"| {r['robots']} | {r['cycles']:,} | {r['wall_s']:.1f} | {r['rate']:,.0f} | {native:,.0f} | "
                     f"{r['rate'] / native:.2f}x | {verdict} | {r['epochs_per_robot_cycle']:.3f} | "
                     f"{r['completed']}/{r['robots']} | {r['cores_used']:.2f} | {r['compile_s']:.1f} | "
                     f"{r['rss_mib']:,.0f} |")
    lines.append(END)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", default="12,64", help="comma-separated robot counts (default: 12,64)")
    p.add_argument("--write", metavar="FILE", help="replace the section in FILE (e.g. BENCHMARKS.md)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    load = lambda: " ".join(f"{x:.2f}" for x in os.getloadavg())
    before = load()
    rows = []
    for robots in (int(x) for x in args.robots.split(",")):
        rows.append(child(robots))
        print(f"[job] {rows[-1]}", file=sys.stderr, flush=True)
    command = "python benchmarks/job.py" + (f" --robots {args.robots}" if args.robots != "12,64" else "")
    return publish(render(rows, command, (before, load())), args.write, START, END,
                   lambda m: print(m, file=sys.stderr), t0)


if __name__ == "__main__":
    sys.exit(main())
