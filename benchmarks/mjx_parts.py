"""Where the MJX loop's time goes at the default job's size: its parts against bare MJX, in one process.

In a process set up as the online CLI (one single-threaded XLA device per
core, loops compiled whole), for R clean robots of the default job (as
``job.py``), repeats of 1,000 cycles of each part, interleaved (the machine is
shared: each row's ratio is the median of its per-repeat ratios to the bare
repeat just before it):

- ``bare MJX``: ``mjx.step`` on whole ``mjx.Data`` of the nominal model, shared
  open-loop controls (``online.bare_mjx``, the yardstick of ``job.py``);
- ``the loop's physics``: the MJX backend's ``step`` alone (``physics.MjxData``,
  each robot's perturbation overrides, the non-finite guard), in a vmapped scan
  with the same controls;
- ``loop, no SA`` / ``loop``: ``env.make``'s loop from the job's robots after
  ``--windows`` chunks of 1,000 cycles, with ``max_epochs = 0`` and as
  configured.

Per cycle of the whole batch: wall µs and CPU µs per core (``process_time`` over
the devices), medians over the repeats.

    python benchmarks/mjx_parts.py                      # print the section
    python benchmarks/mjx_parts.py --write BENCHMARKS.md
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

from common import code_version, cpu_model, publish

START, END = "<!-- mjx-parts:start -->", "<!-- mjx-parts:end -->"
CYCLES = 1000


def measure(robots: int, windows: list[int], repeats: int) -> dict[str, list[tuple[float, float]]]:
    """``{part: [(wall µs, cpu µs per core) per cycle, one per repeat]}``, the parts interleaved."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from online import bare_mjx, ramp_controls

    from mjx_biped.engine import runner
    from mjx_biped.robot import model
    from mjx_biped.tasks.online import env, physics, training

    config = training.OnlineConfig(chains=robots, tilt_deg=0.0, added_mass=0.0, physics="mjx").resolved()
    m, block = model.load(), config.controller.robot_block
    ctrl = ramp_controls(m, config, CYCLES)
    devices = env.mjx_max_devices(robots, block)  # as the loop (on a CPU, more than a block per device: one)
    bare, start, _ = bare_mjx(m, ctrl, robots, block, max_devices=devices)
    settings = training.batch_settings(config)
    backend, controls = physics.make("mjx", m), jnp.asarray(ctrl, jnp.float32)

    def run_block(d, p, n):
        step = lambda d, c: (jax.vmap(lambda di, pi: backend.step(di, c, pi)[0])(d, p), None)
        return jax.lax.scan(step, d, controls)[0], ()

    alone = runner.make_batch(run_block, axis=0, inputs_axis=0, block=block, max_devices=devices, check_vma=False)
    data, perturbation = alone.place(jax.vmap(backend.init)(settings.perturbation), settings.perturbation)
    online = env.make(config.controller)
    no_sa = settings._replace(max_epochs=np.zeros_like(settings.max_epochs))
    state, states = training.init_robots(config, online, settings), {}
    for w in range(max(windows)):
        if w in windows:
            states[w] = state
        state = online.run(state, settings, CYCLES)[0]
    states = {w: jax.block_until_ready(states.get(w, state)) for w in windows}
    parts = {"bare MJX": lambda: bare(start), "the loop's physics": lambda: alone.run(data, perturbation, CYCLES)[0]}
    for w in windows:
        parts[f"loop, no SA (from cycle {w * CYCLES:,})"] = lambda s=states[w]: online.run(s, no_sa, CYCLES)[0]
        parts[f"loop (from cycle {w * CYCLES:,})"] = lambda s=states[w]: online.run(s, settings, CYCLES)[0]
    for f in parts.values():
        jax.block_until_ready(f())  # the compiles
    cores = len(jax.local_devices())

    def timed(f) -> tuple[float, float]:
        t, cpu = time.perf_counter(), time.process_time()
        jax.block_until_ready(f())
        return (time.perf_counter() - t) * 1e6 / CYCLES, (time.process_time() - cpu) * 1e6 / CYCLES / cores

    out = {k: [] for k in parts}
    for _ in range(repeats):
        for k, f in parts.items():
            out[k].append(timed(f))
    return out


def render(robots: int, out: dict, command: str, load: tuple[str, str]) -> str:
    bare = out["bare MJX"]
    lines = [
        START,
        "## Where the MJX loop's time goes (the default job's size)",
        "",
        f"`{command}` — code {code_version()}, {cpu_model()}, load average (1, 5, 15 min) before / after: "
        f"{load[0]} / {load[1]}. {robots} clean robots, in one process set up as the online CLI; {len(bare)} "
        f"interleaved repeats of {CYCLES:,} cycles of each part; µs per cycle of the whole batch (medians); "
        "x bare: the median of each repeat's ratio to the bare repeat before it, in wall and in CPU time per core.",
        "",
        "| part | wall µs | CPU µs per core | x bare (wall) | x bare (CPU) |",
        "|---|---:|---:|---:|---:|",
    ]
    for k, v in out.items():
        ratio = lambda i: statistics.median(b[i] / x[i] for x, b in zip(v, bare))
        lines.append(f"| {k} | {statistics.median(x[0] for x in v):,.0f} | {statistics.median(x[1] for x in v):,.0f} "
                     f"| {ratio(0):.2f}x | {ratio(1):.2f}x |")
    lines.append(END)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=12, help="robots (default: 12, the default job's)")
    p.add_argument("--windows", default="3,12", help="chunks of 1,000 cycles run before the loop's parts start "
                                                     "(comma-separated; default: 3,12)")
    p.add_argument("--repeats", type=int, default=7, help="repeats of each part (default: 7)")
    p.add_argument("--write", metavar="FILE", help="replace the section in FILE (e.g. BENCHMARKS.md)")
    args = p.parse_args(argv)
    from mjx_biped.engine import devices

    devices.use_cpu_cores(whole_loops=True)
    t0 = time.perf_counter()
    load = lambda: " ".join(f"{x:.2f}" for x in os.getloadavg())
    before = load()
    out = measure(args.robots, [int(w) for w in args.windows.split(",")], args.repeats)
    command = "python benchmarks/mjx_parts.py" + "".join(f" --{k} {v}" for k, v in (
        ("robots", args.robots), ("windows", args.windows), ("repeats", args.repeats)) if v != p.get_default(k))
    return publish(render(args.robots, out, command, (before, load())), args.write, START, END,
                   lambda msg: print(msg, file=sys.stderr), t0)


if __name__ == "__main__":
    sys.exit(main())
