"""Where one control cycle of the native online loop spends its time, stage by stage, on one XLA device.

Every stage runs the same robots (clean, on the frontal motion, from
``training.init_robots``) for the same cycles, in one process, one after
another, median of repeats:

- ``rollout``: ``native.Stepper.step`` called from Python (``mujoco.rollout`` for
  the batch, one ``mj_step`` each, and the warm start / reset check);
- ``no-op callback``: a compiled ``lax.scan`` whose vmapped body is a
  ``jax.pure_callback`` (``vmap_method="broadcast_all"``) with the native step's
  operands and results that returns preallocated arrays: the round trip into
  Python and back;
- ``physics step``: the scan of the vmapped ``physics.make_native`` step alone
  (callback, conversions, rollout);
- ``loop, no physics``: the loop without SA (``max_epochs = 0``) with a step
  that leaves the physics as it is: observer, networks, ankle rule, verdicts;
- ``loop, no SA``: the same with the native step;
- ``loop``: SA as ``OnlineConfig()`` configures it (the first targets: the
  robots anneal), as ``env.make`` runs it (``Env.batch_step``: Algorithm 3 for
  the pending robots only); ``every robot a lane``: ``vmap(Env.step)``, the SA's
  while-loop over every robot, as before ``env.learn_pending``.

    python benchmarks/native_cycle.py                       # print the section
    python benchmarks/native_cycle.py --write BENCHMARKS.md # also replace it there
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import statistics
import sys
import time

from common import code_version, publish

START, END = "<!-- native-cycle:start -->", "<!-- native-cycle:end -->"
CYCLES = 50


def log(msg: str) -> None:
    print(f"[native_cycle] {msg}", file=sys.stderr, flush=True)


def timed(fn, repeats: int) -> float:
    """Median wall seconds of ``fn()`` over ``repeats`` calls (after one warm-up call)."""
    fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def stages(robots: int, repeats: int) -> dict[str, float]:
    """µs per cycle of each stage for ``robots`` robots."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_biped.robot import model, native
    from mjx_biped.tasks.online import env, physics, training

    m = model.load()
    config = training.OnlineConfig(chains=robots, tilt_deg=0.0, added_mass=0.0, physics="native")
    settings = config.settings()
    on = env.make(config.controller)
    robots0 = training.init_robots(config, on, settings)
    e = env.Env.of(config.controller, m)
    nat = e.physics
    p = settings.perturbation
    ctrl = jax.vmap(e.ctrl)(robots0.command)
    out = {}

    stepper_data = jax.tree.map(np.asarray, robots0.data)
    stepper = native.Stepper(m, physics.native_threads())
    state = np.ascontiguousarray(stepper_data.state).view(np.float64)
    warm = np.ascontiguousarray(stepper_data.warmstart).view(np.float64)
    tilt, mass, c64 = np.asarray(p.tilt), np.asarray(p.added_mass), np.asarray(ctrl, np.float64)
    out["rollout (Stepper.step from Python)"] = timed(
        lambda: [stepper.step(tilt, mass, state, warm, c64) for _ in range(CYCLES)], repeats)

    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), robots0.data)
    ready = jax.tree.map(np.asarray, robots0.data), np.ones(robots, bool)

    def noop_step(d, c, pp):
        return jax.pure_callback(lambda *_: ready, (shapes, jax.ShapeDtypeStruct((), jnp.bool_)), pp.tilt,
                                 pp.added_mass, d.state, d.warmstart, c, vmap_method="broadcast_all")

    def scan_of(step):
        body = jax.vmap(step)
        return jax.jit(lambda d: jax.lax.scan(lambda d, _: (body(d, ctrl, p)[0], None), d, None, length=CYCLES)[0])

    for name, step in (("no-op callback", noop_step), ("physics step (callback + conversions + rollout)", nat.step)):
        f = scan_of(step)
        out[name] = timed(lambda: jax.block_until_ready(f(robots0.data)), repeats)

    still = nat._replace(step=lambda d, c, pp: (d, jnp.bool_(True)))
    nosa = settings._replace(max_epochs=jnp.zeros_like(settings.max_epochs))
    for name, phys, s, lanes in (("loop, no physics, no SA", still, nosa, False), ("loop, no SA", nat, nosa, False),
                                 ("loop (SA as configured)", nat, settings, False),
                                 ("loop (SA as configured), every robot a lane", nat, settings, True)):
        stepper_env = dataclasses.replace(e, physics=phys)
        step = jax.vmap(stepper_env.step) if lanes else stepper_env.batch_step
        f = jax.jit(lambda r, s: jax.lax.scan(lambda r, _: (step(r, s), None), r, None, length=CYCLES)[0])
        out[name] = timed(lambda: jax.block_until_ready(f(robots0, s)), repeats)
    return {k: 1e6 * v / CYCLES for k, v in out.items()}


def render(results: dict[int, dict[str, float]], command: str, load: tuple) -> str:
    import jax

    names = list(next(iter(results.values())))
    lines = [START, "## Native loop: one cycle, stage by stage", "",
             "µs per control cycle (the whole batch) on one XLA device (`mujoco.rollout` on "
             f"{os.cpu_count()} threads), {CYCLES} cycles per call, median of repeats; the stages are described in "
             "`benchmarks/native_cycle.py`.", "",
             "| stage | " + " | ".join(f"{r} robots: µs/cycle | µs/robot-step" for r in results) + " |",
             "|---|" + "---:|---:|" * len(results)]
    for n in names:
        lines.append(f"| {n} | " + " | ".join(f"{v[n]:,.0f} | {v[n] / r:,.1f}" for r, v in results.items()) + " |")
    lines.append("")
    for r, v in results.items():
        cb = v["no-op callback"]
        conv = v["physics step (callback + conversions + rollout)"] - cb - v["rollout (Stepper.step from Python)"]
        sa = v["loop (SA as configured)"] - v["loop, no SA"]
        lines.append(f"- {r} robots, the loop with SA {v['loop (SA as configured)']:,.0f} µs per cycle = controller "
                     f"(observer, networks, ankle rule, verdicts) {v['loop, no physics, no SA']:,.0f} + callback "
                     f"round trip {cb:,.0f} + conversions {conv:,.0f} + rollout "
                     f"{v['rollout (Stepper.step from Python)']:,.0f} + SA {sa:,.0f} (the stages' sum against the "
                     f"whole: {v['loop, no physics, no SA'] + v['physics step (callback + conversions + rollout)']:,.0f}"
                     f" vs {v['loop, no SA']:,.0f} without SA).")
    lines += ["", f"- load average (1, 5, 15 min) before / after: {load[0]} / {load[1]}; jax {jax.__version__}",
              f"- code: {code_version()}; command: `{command}`", END]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", metavar="FILE", help=f"replace the section between {START} and {END} in FILE")
    p.add_argument("--robots", default="12,64", help="comma-separated robot counts (default: 12,64)")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    load0 = " ".join(f"{x:.2f}" for x in os.getloadavg())
    results = {}
    for r in (int(x) for x in args.robots.split(",")):
        log(f"{r} robots")
        results[r] = stages(r, args.repeats)
    load1 = " ".join(f"{x:.2f}" for x in os.getloadavg())
    command = "python benchmarks/native_cycle.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    return publish(render(results, command.strip(), (load0, load1)), args.write, START, END, log, t0)


if __name__ == "__main__":
    sys.exit(main())
