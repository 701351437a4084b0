"""Where one control cycle of the native online loop spends its time, stage by stage, on one XLA device.

Every stage runs the same robots (clean, on the frontal motion, from
``training.init_robots``) for the same cycles, in one process, one after
another, median of repeats:

- ``rollout``: bare native MuJoCo, issue 9's yardstick: one ``mujoco.rollout.Rollout``
  call from Python (2 threads, persistent pool) stepping the batch one
  ``mj_step`` each from the given states and warm starts;
- ``Batch``: the same step with ``mujoco.batch.Batch`` from Python (the state,
  warm start and controls written into its rows, one ``step()``, the rows and
  sensordata read back), the alternative to ``rollout`` that issue 9 names;
- ``Stepper.step``: ``native.Stepper.step`` from Python (that ``Batch`` step,
  the warm start recovered, the reset check): the host side of the
  ``pure_callback`` path;
- ``no-op callback``: a compiled ``lax.scan`` whose vmapped body is a
  ``jax.pure_callback`` (``vmap_method="broadcast_all"``) with the native step's
  operands and results that returns preallocated arrays: the round trip into
  Python and back;
- ``physics step``: the scan of the vmapped ``physics.make_native`` step alone,
  through ``jax.pure_callback`` (callback, conversions, ``Stepper.step``) and as
  the FFI custom call (``robot/native_step.cc``: the batch in C, no Python;
  what the loop uses);
- ``loop, no physics``: the loop without SA (``max_epochs = 0``) with a step
  that leaves the physics as it is: observer, networks, ankle rule, verdicts;
- ``loop, no SA``: the same with the native step (the custom call);
- ``loop``: SA as ``OnlineConfig()`` configures it (the first targets: the
  robots anneal, the worst case), as ``env.make`` runs it (``Env.batch_step``:
  Algorithm 3 for the pending robots only); ``every robot a lane``:
  ``vmap(Env.step)``, the SA's while-loop over every robot, as before
  ``env.learn_pending``;
- ``loop, the whole job``: the default job's loop (``env.make``'s ``run``, records
  included, chunks of ``chunk_cycles``) from the start until every robot has a
  verdict (the default job's ~24k cycles, where a robot anneals in ~4 % of its
  cycles; at most ``max_cycles``): what the job sees, per robot-step run.

Every stage's robots are the clean group of ``OnlineConfig()`` with ``chains`` set to
the robot count (the perturbed groups' models step at the same cost).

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
JOB = "loop (SA as configured), the whole job"


def ran(out) -> int:
    """``CYCLES``, once the stage's ``out`` is computed."""
    import jax

    jax.block_until_ready(out)
    return CYCLES


def log(msg: str) -> None:
    print(f"[native_cycle] {msg}", file=sys.stderr, flush=True)


def timed(fns: dict, repeats: int, warm_ups: dict) -> dict[str, float]:
    """Median wall seconds per cycle of each ``fns[name]()``, which returns the cycles it ran, over ``repeats``
    rounds (after one warm-up call each: ``warm_ups[name]()`` where given, else the stage); a round calls
    every stage once, so that the stages share the machine's load, which shifts on a shared one."""
    for name, fn in fns.items():
        warm_ups.get(name, fn)()
    out = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            cycles = fn()
            out[name].append((time.perf_counter() - t) / cycles)
    return {name: statistics.median(x) for name, x in out.items()}


def bare_rollout(stepper, tilt, mass):
    """``step(state, warm, ctrl)``: one ``mujoco.rollout`` step of the robots from Python (a persistent pool)."""
    import mujoco
    from mujoco import rollout

    pool, datas = rollout.Rollout(nthread=stepper.threads), [mujoco.MjData(stepper.m) for _ in range(stepper.threads)]
    models = stepper.models(tilt, mass)
    return lambda state, warm, ctrl: pool.rollout(models, datas, state, ctrl[:, None, :], nstep=1,
                                                  initial_warmstart=warm)


def bare_batch(stepper, tilt, mass):
    """``step(state, warm, ctrl)``: one ``mujoco.batch.Batch`` step of the robots from Python, as
    ``Stepper.step`` (state rows in, rows and sensordata out; MuJoCo's own warm start)."""
    import mujoco
    from mujoco import batch

    b = batch.Batch(stepper.m, len(tilt), nthread=stepper.threads)
    b.set_models(stepper.models(tilt, mass))
    n, nv = stepper.nstate, stepper.m.nv
    (w, _), (c, nu) = (b._component(x) for x in (mujoco.mjtState.mjSTATE_WARMSTART, mujoco.mjtState.mjSTATE_CTRL))
    sensordata = b.bind("sensordata")

    def step(state, warm, ctrl):
        b.state[:, :n], b.state[:, w:w + nv], b.state[:, c:c + nu] = state, warm, ctrl
        b.step()
        return b.state[:, :n].copy(), b.state[:, w:w + nv].copy(), sensordata.copy()

    return step


def stages(robots: int, repeats: int) -> tuple[dict[str, float], int]:
    """µs per cycle of each stage for ``robots`` robots, and the cycles of the whole job."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_biped.robot import model, native
    from mjx_biped.tasks.online import env, physics, task, training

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
    for name, one in (("rollout (mujoco.rollout from Python)", bare_rollout(stepper, tilt, mass)),
                      ("Batch (mujoco.batch from Python)", bare_batch(stepper, tilt, mass)),
                      ("Stepper.step from Python", lambda s, w, c: stepper.step(tilt, mass, s, w, c))):
        out[name] = lambda one=one: len([one(state, warm, c64) for _ in range(CYCLES)])

    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), robots0.data)
    ready = jax.tree.map(np.asarray, robots0.data), np.ones(robots, bool)

    def noop_step(d, c, pp):
        return jax.pure_callback(lambda *_: ready, (shapes, jax.ShapeDtypeStruct((), jnp.bool_)), pp.tilt,
                                 pp.added_mass, d.state, d.warmstart, c, vmap_method="broadcast_all")

    def scan_of(step):
        body = jax.vmap(step)
        return jax.jit(lambda d: jax.lax.scan(lambda d, _: (body(d, ctrl, p)[0], None), d, None, length=CYCLES)[0])

    def loop_of(step):
        return jax.jit(lambda r, s: jax.lax.scan(lambda r, _: (step(r, s), None), r, None, length=CYCLES)[0])

    callback = physics.make_native(m, ffi=False)
    for name, step in (("no-op callback", noop_step), ("physics step (pure_callback + Stepper)", callback.step),
                       ("physics step (FFI custom call)", nat.step)):
        f = scan_of(step)
        out[name] = lambda f=f: ran(f(robots0.data))

    still = nat._replace(step=lambda d, c, pp, active=True: (d, jnp.bool_(True)))
    nosa = settings._replace(max_epochs=jnp.zeros_like(settings.max_epochs))
    for name, phys, s, lanes in (("loop, no physics, no SA", still, nosa, False), ("loop, no SA", nat, nosa, False),
                                 ("loop (SA as configured)", nat, settings, False),
                                 ("loop (SA as configured), every robot a lane", nat, settings, True)):
        stepper_env = dataclasses.replace(e, physics=phys)
        f = loop_of(jax.vmap(stepper_env.step) if lanes else stepper_env.batch_step)
        out[name] = lambda f=f, s=s: ran(f(robots0, s))

    job_cycles = []

    def whole_job() -> int:
        """The job's loop until every robot has a verdict (or ``max_cycles``): the cycles run."""
        r, n = robots0, 0
        while n < config.max_cycles and (np.asarray(r.status) == task.Verdict.RUNNING).any():
            r, n = on.run(r, settings, config.chunk_cycles)[0], n + config.chunk_cycles
        job_cycles.append(n)
        return n

    out[JOB] = whole_job
    first_chunk = lambda: ran(on.run(robots0, settings, config.chunk_cycles))  # compiles the job's program
    return {k: 1e6 * v for k, v in timed(out, repeats, {JOB: first_chunk}).items()}, job_cycles[0]


def render(results: dict[int, dict[str, float]], job_cycles: dict[int, int], command: str, load: tuple) -> str:
    import jax

    names = list(next(iter(results.values())))
    cycles = " / ".join(f"{n:,}" for n in job_cycles.values())
    lines = [START, "## Native loop: one cycle, stage by stage", "",
             "µs per control cycle (the whole batch) on one XLA device (`mujoco.rollout` on "
             f"{os.cpu_count()} threads), {CYCLES} cycles per call (the whole job: until every robot has a "
             f"verdict, {cycles} cycles), median of repeats, each repeat a round over every stage; the stages are "
             "described in `benchmarks/native_cycle.py`.", "",
             "| stage | " + " | ".join(f"{r} robots: µs/cycle | µs/robot-step" for r in results) + " |",
             "|---|" + "---:|---:|" * len(results)]
    for n in names:
        lines.append(f"| {n} | " + " | ".join(f"{v[n]:,.0f} | {v[n] / r:,.1f}" for r, v in results.items()) + " |")
    lines.append("")
    for r, v in results.items():
        bare, ffi = v["rollout (mujoco.rollout from Python)"], v["physics step (FFI custom call)"]
        sa = v["loop (SA as configured)"] - v["loop, no SA"]
        lines.append(f"- {r} robots: bare rollout against the loop without SA {bare / v['loop, no SA']:.2f}x, with SA "
                     f"{bare / v['loop (SA as configured)']:.2f}x; the physics step in the loop against bare rollout: "
                     f"custom call {bare / ffi:.2f}x, pure_callback "
                     f"{bare / v['physics step (pure_callback + Stepper)']:.2f}x; bare Batch against bare "
                     f"rollout {bare / v['Batch (mujoco.batch from Python)']:.2f}x, Stepper.step "
                     f"{bare / v['Stepper.step from Python']:.2f}x. The loop with SA "
                     f"{v['loop (SA as configured)']:,.0f} µs per cycle = controller (observer, networks, ankle rule, "
                     f"verdicts) {v['loop, no physics, no SA']:,.0f} + physics step {ffi:,.0f} + SA {sa:,.0f} (the "
                     f"stages' sum against the whole: {v['loop, no physics, no SA'] + ffi:,.0f} vs "
                     f"{v['loop, no SA']:,.0f} without SA). **The loop with SA against bare rollout: "
                     f"{bare / v[JOB]:.2f}x over the whole job** ({job_cycles[r]:,} cycles; issue 9's target: "
                     f"≥ 0.5x at 12 robots, ≥ 0.7x at 64), {bare / v['loop (SA as configured)']:.2f}x in the first "
                     f"{CYCLES} cycles (every robot anneals: the worst case).")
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
    results, job_cycles = {}, {}
    for r in (int(x) for x in args.robots.split(",")):
        log(f"{r} robots")
        results[r], job_cycles[r] = stages(r, args.repeats)
    load1 = " ".join(f"{x:.2f}" for x in os.getloadavg())
    command = "python benchmarks/native_cycle.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    return publish(render(results, job_cycles, command.strip(), (load0, load1)), args.write, START, END, log, t0)


if __name__ == "__main__":
    sys.exit(main())
