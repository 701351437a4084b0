"""The default job's online loop, as the CLI runs it, against bare physics (issue 9's loop targets).

For each robot count R and backend, in a process of its own set up as ``python
-m mjx_biped.online`` sets itself up (``devices.use_cpu_cores(whole_loops=True)``:
one single-threaded XLA device per core, loops compiled whole): R clean robots
(``OnlineConfig(chains=R, tilt_deg=0, added_mass=0, physics=...)``, the default
job's frontal raise, Δc, Algorithm 3's SA and Algorithm 5) run ``env.make``'s
loop in chunks of ``chunk_cycles`` from the start until every robot has a
verdict (the whole job: a robot anneals in a few percent of its cycles, mostly
at the start of each target), the chunk compiled ahead and not timed.  The
job's rate is the robot-steps its robots ran (each until its verdict: a robot
the loop freezes is not stepped natively) over the loop's wall time.

The yardstick is the bare physics stepping R copies of the model, open loop
(the set-point ramp of the motion, ``benchmarks/online.py``), measured right
before and right after each run of the job in the same process.  A row runs
the job ``--repeats`` times from the same robots (the machine is shared: the
ratio moved by ±15 % between single runs minutes apart); its ratio is the
median over the runs of each run's rate over the median of the two bare rates
beside it.  Native: MuJoCo on 2 threads (``mujoco.rollout.Rollout``, a
persistent pool, ``online.Native``), 1,000 steps per call.  MJX: ``mjx.step``
in a vmapped scan of 1,000 steps, sharded over the devices in the loop's
blocks, the same model and solver settings (``online.bare_mjx``).

    python benchmarks/job.py                                  # print the section
    python benchmarks/job.py --physics native,mjx --robots 12 # also the MJX backend
    python benchmarks/job.py --write BENCHMARKS.md            # also replace it there
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from online import Native, bare_mjx, ramp_controls

from common import code_version, cpu_model, peak_rss_mib, publish

START, END = "<!-- job-bench:start -->", "<!-- job-bench:end -->"
TARGETS = {("native", 12): 0.5, ("native", 64): 0.7}  # issue 9: the loop with SA against bare native
MJX_TARGET = 0.8  # issue 9: the MJX loop against bare MJX, same solver settings
BARE_STEPS = 1000  # steps per call of the bare physics
BARE_REPEAT_S = 2.0
TIMEOUT_S = 1800  # per row (its process is killed past it: a hang)


class BareMjx:
    """``run(repeat_s) -> steps/s``: bare MJX (``online.bare_mjx``) stepping the robots, as ``Native.run``."""

    def __init__(self, m, robots: int, ctrl, block: int):
        import jax

        from mjx_biped.tasks.online import env

        # As the loop: on a CPU, more than one block per device runs on one device (two hang).
        self.fn, self.start, _ = bare_mjx(m, ctrl, robots, block, max_devices=env.mjx_max_devices(robots, block))
        self.steps = robots * ctrl.shape[0]
        jax.block_until_ready(self.fn(self.start))  # the compile

    def run(self, repeat_s: float = 0.0) -> tuple[float, None]:
        import jax

        n, t = 0, time.perf_counter()
        while True:
            jax.block_until_ready(self.fn(self.start))
            n += 1
            wall = time.perf_counter() - t
            if wall >= repeat_s:
                return n * self.steps / wall, None


def measure(robots: int, physics: str, repeats: int = 1) -> dict:
    """This process's row (``--child``): the whole job's loop, ``repeats`` times, each timed between runs of the
    bare physics."""
    import jax
    import numpy as np

    from mjx_biped.robot import model
    from mjx_biped.tasks.online import env, task, training

    config = training.OnlineConfig(chains=robots, tilt_deg=0.0, added_mass=0.0, physics=physics).resolved()
    m = model.load()
    ctrl = ramp_controls(m, config, BARE_STEPS)
    bare = Native(m, robots, ctrl) if physics == "native" else BareMjx(m, robots, ctrl, config.controller.robot_block)
    bare.run()  # warm it
    online = env.make(config.controller)
    settings = training.batch_settings(config)
    robots0 = jax.block_until_ready(training.init_robots(config, online, settings))
    t = time.perf_counter()
    online.prepare(robots0, settings, config.chunk_cycles)
    compile_s = time.perf_counter() - t
    rates, walls, ratios, cpu_s = [bare.run(BARE_REPEAT_S)[0]], [], [], 0.0
    for _ in range(repeats):  # the whole job again from the same robots (the same bits), the bare physics after it
        state, cycles, epochs0 = robots0, 0, int(np.sum(np.asarray(robots0.chain.epoch)))
        t, cpu = time.perf_counter(), time.process_time()
        while cycles < config.max_cycles and not training.decided(state):
            state, _ = online.run(state, settings, config.chunk_cycles)
            cycles += config.chunk_cycles
        jax.block_until_ready(state)
        walls.append(time.perf_counter() - t)
        cpu_s += time.process_time() - cpu
        status, finished = np.asarray(state.status), np.asarray(state.finished)
        steps = int(np.sum(np.where(finished >= 0, np.minimum(finished, cycles), cycles)))  # a verdict stops a robot
        before = rates[-1]
        rates.append(bare.run(BARE_REPEAT_S)[0])
        ratios.append(steps / walls[-1] / statistics.median([before, rates[-1]]))  # against the bare runs beside it
    epochs = int(np.sum(np.asarray(state.chain.epoch))) - epochs0
    wall = statistics.median(walls)
    return dict(robots=robots, physics=physics, cycles=cycles, wall_s=wall, cores_used=cpu_s / sum(walls),
                compile_s=compile_s, rate=steps / wall, bare_rates=rates, ratios=ratios,
                epochs_per_robot_cycle=epochs / steps, completed=int(np.sum(status == task.Verdict.COMPLETED)),
                rss_mib=peak_rss_mib())


def child(robots: int, physics: str, repeats: int) -> dict:
    """``measure`` in a fresh process with the online CLI's device set-up."""
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from mjx_biped.engine import devices; "
            "devices.use_cpu_cores(whole_loops=True); import job, json; "
            "print(json.dumps(job.measure(int(sys.argv[2]), sys.argv[3], int(sys.argv[4]))))")
    out = subprocess.run([sys.executable, "-c", code, os.path.dirname(os.path.abspath(__file__)), str(robots), physics,
                          str(repeats)], check=True, capture_output=True, text=True, timeout=TIMEOUT_S).stdout
    return json.loads(out.strip().splitlines()[-1])


def render(rows: list[dict], command: str, load: tuple[str, str]) -> str:
    lines = [
        START,
        "## The default job's loop against bare physics (the CLI's set-up)",
        "",
        f"`{command}` — code {code_version()}, {cpu_model()}, load average (1, 5, 15 min) before / after: "
        f"{load[0]} / {load[1]}. Each row in its own process set up as the online CLI (one single-threaded XLA "
        "device per core, loops compiled whole): R clean robots on the frontal raise from the start until every "
        "robot has a verdict, the chunk compiled ahead (not timed), against the bare physics stepping R copies "
        f"open loop ({BARE_STEPS:,} steps per call) before and after each run of the job: native MuJoCo on 2 "
        "threads (`mujoco.rollout`), or MJX sharded as the loop. A row runs the job `--repeats` times from the same "
        "robots; x bare is the median of each run's ratio to the bare runs beside it (range: the lowest and "
        "highest); loop wall s and robot-steps/s are the median run's, cores used the mean.",
        "",
        "| robots | physics | cycles | loop wall s | robot-steps/s (until each verdict) | bare steps/s (median) "
        "| x bare | range | target | SA epochs per robot-cycle | completed | cores used | compile s | peak RSS MiB |",
        "|---:|---|---:|---:|---:|---:|---:|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        bare, ratio = statistics.median(r["bare_rates"]), statistics.median(r["ratios"])
        target = TARGETS.get((r["physics"], r["robots"]), MJX_TARGET if r["physics"] == "mjx" else None)
        verdict = "—" if target is None else f"≥ {target}x: {'met' if ratio >= target else 'NOT met'}"
        lines.append(f"| {r['robots']} | {r['physics']} | {r['cycles']:,} | {r['wall_s']:.1f} | {r['rate']:,.0f} | "
                     f"{bare:,.0f} | {ratio:.2f}x | {min(r['ratios']):.2f}-{max(r['ratios']):.2f}x | {verdict} | "
                     f"{r['epochs_per_robot_cycle']:.3f} | "
                     f"{r['completed']}/{r['robots']} | {r['cores_used']:.2f} | {r['compile_s']:.1f} | "
                     f"{r['rss_mib']:,.0f} |")
    lines.append(END)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", default="12,64", help="comma-separated robot counts (default: 12,64)")
    p.add_argument("--physics", default="native", help="comma-separated backends, of native,mjx (default: native)")
    p.add_argument("--repeats", type=int, default=3, help="runs of the job per row (default: 3)")
    p.add_argument("--write", metavar="FILE", help="replace the section in FILE (e.g. BENCHMARKS.md)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    load = lambda: " ".join(f"{x:.2f}" for x in os.getloadavg())
    before = load()
    rows = []
    for physics in args.physics.split(","):
        for robots in (int(x) for x in args.robots.split(",")):
            rows.append(child(robots, physics, args.repeats))
            print(f"[job] {rows[-1]}", file=sys.stderr, flush=True)
    command = "python benchmarks/job.py" + "".join(f" --{k} {v}" for k, v in (("robots", args.robots), (
        "physics", args.physics), ("repeats", args.repeats)) if v != p.get_default(k))
    return publish(render(rows, command, (before, load())), args.write, START, END,
                   lambda m: print(m, file=sys.stderr), t0)


if __name__ == "__main__":
    sys.exit(main())
