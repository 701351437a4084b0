"""Online loop throughput: physics steps per second of the full controller loop against native MuJoCo.

Measures physics steps per second (robots x control cycles per second) of the
online loop of Algorithm 3 (``env.make(controller).run``: the eight joint
networks, simulated annealing while the error is above Δe, the ankle rule and
one ``mjx.step`` per cycle), built from ``training.OnlineConfig`` the way the CLI
builds it, at 1, 64 and 256 robots.  To find where the time goes, the same
robots and the same chunk are also run as:

- ``mjx``: bare MJX stepping in a vmapped ``lax.scan`` (``mjx.put_model(m,
  impl="jax")``, the model as shipped: float32, Newton 4 iterations / 8 line
  search), sharded over the devices in blocks of 64 as the loop is, with the
  open-loop controls below;
- ``loop, no SA``: the full loop with ``max_epochs = 0`` (networks, ankle rule,
  verdicts and MJX; no annealing);
- ``loop``: the full loop with SA as ``OnlineConfig()`` configures it;
- ``mjx f64 1/4``: bare MJX in float64 with Newton 1 iteration / 4 line search
  (DESIGN.md §4's faster setting), in its own x64 process.

The baseline is native MuJoCo (C, float64) stepping the same model with the same
number of robots on 2 threads (``mujoco.rollout.Rollout(nthread=2)``), open
loop: the loop's set-point ramp without networks (every set-point moves toward
the motion's next posture by at most Δc per step).  The machine is shared and
noisy, so each worker times a native repeat right after each of its own repeats,
and a row's ratio is against the native repeats interleaved with it.

Every configuration runs in its own subprocess with a timeout, and one that uses
no CPU for a minute is killed as deadlocked (peak RSS is that process's
``ru_maxrss``; compile time is its first call).  ``--only loop-nosa-buf1`` also
measures the loop without SA and with an Algorithm 4 buffer of one pair (what
the 1024-pair buffer costs); it is not part of the default run.

    python benchmarks/online.py                       # print the table
    python benchmarks/online.py --write BENCHMARKS.md # also replace its section there
    python benchmarks/online.py --quick               # smoke run (1 and 64 robots, short repeats)
    python benchmarks/online.py --robots 64 --only loop-nosa-buf1   # one configuration
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import datetime
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import threading
import time
from typing import NamedTuple

from common import code_version, cpu_model, peak_rss_mib, publish, spread

CONFIG_KW = dict(tilt_deg=0.0, added_mass=0.0, delta_c=0.0005)  # clean robots only; Δc large enough to move
ROBOTS = (1, 12, 64, 256)
QUICK_ROBOTS = (1, 64)
NATIVE_THREADS = 2
IDLE_S = 60  # a worker without CPU time for this long has deadlocked
NATIVE_REPEAT_S = 0.5  # each native repeat: rollouts of the chunk, back to back, for at least this long
START, END = "<!-- online-bench:start -->", "<!-- online-bench:end -->"


class Kind(NamedTuple):
    name: str  # worker argument
    label: str  # table label
    x64: bool
    min_robots: int = 1  # measured only from min_robots to max_robots robots (to keep the whole run short)
    max_robots: int = 1 << 30
    default: bool = True  # False: only with --only
    physics: str = "mjx"  # the loop rows' backend (OnlineConfig.physics)


KINDS = (Kind(name="mjx", label="bare MJX (f32, Newton 4/8)", x64=False),
         Kind(name="loop-nosa", label="MJX loop, no SA (max_epochs = 0)", x64=False),
         Kind(name="loop", label="MJX loop, SA as configured", x64=False),
         Kind(name="native-loop-nosa", label="native loop, no SA (max_epochs = 0)", x64=False, physics="native"),
         Kind(name="native-loop", label="native loop, SA as configured", x64=False, physics="native"),
         Kind(name="mjx-fast", label="bare MJX (f64, Newton 1/4)", x64=True, min_robots=64, max_robots=64),
         Kind(name="loop-nosa-buf1", label="MJX loop, no SA, Algorithm 4 buffer of 1 pair", x64=False,
              default=False))
KIND = {k.name: k for k in KINDS}


class Plan(NamedTuple):
    """``cycles`` per compiled call; ``repeats`` repeats of at least ``repeat_s`` seconds each."""

    cycles: int
    repeats: int
    repeat_s: float
    timeout_s: float  # per worker


FULL = Plan(cycles=25, repeats=3, repeat_s=1.0, timeout_s=600)
QUICK = Plan(cycles=25, repeats=2, repeat_s=0.2, timeout_s=300)


def log(msg: str) -> None:
    print(f"[online-bench] {msg}", file=sys.stderr, flush=True)


# --- Open-loop controls and native MuJoCo -------------------------------------------------------

def ramp_controls(m, config, n: int):
    """``[n, nu]`` the loop's set-point ramp without networks: toward each posture of the motion by ≤ Δc."""
    import numpy as np

    from mjx_biped.robot import model, motion

    b = model.index(m)
    postures = motion.load(config.motion)[:, b.moving_dof].astype(np.float64)
    command, target = np.zeros(len(b.actuator_ids)), 0
    ctrl = np.zeros((n, m.nu))
    for t in range(n):
        goal = postures[target]
        command = command + np.clip(goal - command, -config.delta_c, config.delta_c)
        if np.max(np.abs(goal - command)) == 0.0:
            target = min(target + 1, len(postures) - 1)
        ctrl[t, b.actuator_ids] = command
    return ctrl


class Native:
    """``robots`` copies of the model from ``qpos0`` stepped open loop by ``mujoco.rollout`` on 2 threads."""

    def __init__(self, m, robots: int, ctrl):
        import mujoco
        import numpy as np
        from mujoco import rollout

        self.m, self.robots, self.nstep = m, robots, ctrl.shape[0]
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state = np.zeros(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, state, spec)
        self.initial = np.tile(state, (robots, 1))
        self.ctrl = np.tile(ctrl[None], (robots, 1, 1))
        self.datas = [mujoco.MjData(m) for _ in range(NATIVE_THREADS)]
        self.pool = rollout.Rollout(nthread=NATIVE_THREADS)
        self.qpos = slice(1, 1 + m.nq)  # FULLPHYSICS = time, qpos, qvel, act, ...

    def run(self, repeat_s: float = 0.0):
        """Rollouts of ``nstep`` steps for at least ``repeat_s`` s; returns (steps/s, final qpos ``[R, nq]``)."""
        n, t = 0, time.perf_counter()
        while True:
            state, _ = self.pool.rollout(self.m, self.datas, self.initial, self.ctrl, nstep=self.nstep)
            n += 1
            wall = time.perf_counter() - t
            if wall >= repeat_s:
                return n * self.robots * self.nstep / wall, state[:, -1, self.qpos]


# --- One configuration, in its own process -----------------------------------------------------

def bare_mjx(m, ctrl, robots: int, block: int, max_devices: int | None = None):
    """``fn(d0) -> d``: ``robots`` MJX copies stepped through ``ctrl`` in a vmapped scan, sharded as the loop (on at
    most ``max_devices`` devices)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from mjx_biped.engine import runner

    mx = mjx.put_model(m, impl="jax")
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    ctrl = jnp.asarray(ctrl, dtype)
    d0 = jax.jit(lambda: mjx.forward(mx, mjx.make_data(mx)))()
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (robots, *x.shape)), d0)

    def run_block(d, inputs, n):
        def body(d, c):
            return jax.vmap(lambda di: mjx.step(mx, di.replace(ctrl=c)))(d), None

        return jax.lax.scan(body, d, ctrl)[0], ()

    bare = runner.make_batch(run_block, axis=0, block=block, max_devices=max_devices, check_vma=False)
    batch, _ = bare.place(batch, ())
    return (lambda d: bare.run(d, (), len(ctrl))[0]), batch, runner.device_count_for(robots)


def compiled_call(kind: Kind, config, m, ctrl, robots: int, plan: Plan):
    """``(call, state, devices)``: ``call(state) -> state`` runs one compiled chunk of the row's configuration."""
    import jax
    import jax.numpy as jnp

    from mjx_biped.engine import runner
    from mjx_biped.tasks.online import env, training

    if kind.name.startswith("mjx"):
        fn, start, n_dev = bare_mjx(m, ctrl, robots, config.controller.robot_block)
        jax.block_until_ready(start)
        return (lambda s: fn(start)), start, n_dev  # every call steps the same robots from qpos0 with the same controls
    controller = config.controller
    if kind.name == "loop-nosa-buf1":  # what the per-robot buffer of 1024 pairs costs the loop
        controller = dataclasses.replace(controller, buffer_size=1)
    on = env.make(controller)
    settings = config.settings()
    if "loop-nosa" in kind.name:
        settings = settings._replace(max_epochs=jnp.zeros_like(settings.max_epochs))
    state = jax.block_until_ready(training.init_robots(config, on, settings))
    return (lambda s: on.run(s, settings, plan.cycles)[0]), state, runner.device_count_for(robots)


def measure(kind: Kind, robots: int, plan: Plan, call, state, native: Native):
    """``(state, timing, epochs0)``: the first call, a steady call, then ``plan.repeats`` timed repeats.

    Each repeat is followed by a native one; ``epochs0`` is the loop's SA epochs
    where the repeats start (None for bare MJX).
    """
    import jax
    import numpy as np

    def timed(s):
        t = time.perf_counter()
        s = jax.block_until_ready(call(s))
        return s, time.perf_counter() - t

    log(f"{kind.name} x {robots}: compiling ({plan.cycles} cycles per call)")
    state, first_call_s = timed(state)
    epochs0 = np.asarray(state.chain.epoch) if hasattr(state, "chain") else None
    c = time.process_time()
    state, call_s = timed(state)
    calls = max(1, round(plan.repeat_s / call_s))
    rates, native_rates = [], []
    cpu, wall = 0.0, 0.0
    if calls == 1:  # a slow configuration: the steady call is the first repeat
        cpu, wall = time.process_time() - c, call_s
        rates.append(plan.cycles * robots / call_s)
        native_rates.append(native.run(NATIVE_REPEAT_S)[0])
        log(f"{kind.name} x {robots}: repeat 1/{plan.repeats} (the steady call): {rates[-1]:,.0f} steps/s, "
            f"native {native_rates[-1]:,.0f}")
    elif epochs0 is not None:
        epochs0 = np.asarray(state.chain.epoch)
    for r in range(len(rates), plan.repeats):
        t, c = time.perf_counter(), time.process_time()
        for _ in range(calls):
            state = call(state)
        jax.block_until_ready(state)
        w = time.perf_counter() - t
        cpu += time.process_time() - c
        wall += w
        rates.append(calls * plan.cycles * robots / w)
        native_rates.append(native.run(NATIVE_REPEAT_S)[0])
        log(f"{kind.name} x {robots}: repeat {r + 1}/{plan.repeats}: {rates[-1]:,.0f} steps/s, "
            f"native {native_rates[-1]:,.0f}")
    timing = dict(calls_per_repeat=calls, first_call_s=first_call_s, call_s=call_s, rates=rates,
                  native_rates=native_rates, cores_used=cpu / wall)
    return state, timing, epochs0


def loop_notes(state, epochs0, cycles: int) -> dict:
    """The loop's SA epochs per robot-cycle over the ``cycles`` since ``epochs0``, and where its robots stand."""
    import numpy as np

    from mjx_biped.tasks.online import task

    spent = (np.asarray(state.chain.epoch) - epochs0) / cycles
    status = np.asarray(state.status)
    return dict(epochs_mean=float(spent.mean()), epochs_max=float(spent.max()),
                running=int(np.sum(status == task.Verdict.RUNNING)),
                fell=int(np.sum(status == task.Verdict.FELL)),
                target=float(np.median(np.asarray(state.target))))


def bare_notes(state, native: Native, m) -> dict:
    """How far bare MJX ends from native after the same controls."""
    import numpy as np

    _, q_native = native.run()
    q = np.asarray(state.qpos, np.float64)
    return dict(root_z_diff_mm=1e3 * float(np.max(np.abs(q[:, 2] - q_native[:, 2]))),
                joint_diff_mrad=1e3 * float(np.max(np.abs(q[:, 7:] - q_native[:, 7:]))),
                root_z_drop_mm=1e3 * float(np.max(m.qpos0[2] - q_native[:, 2])))


def worker(kind: Kind, robots: int, plan: Plan) -> dict:
    """One row, measured in this process: setup, compile, steady repeats against native, and the row's notes."""
    import jax

    if kind.x64:
        jax.config.update("jax_enable_x64", True)

    from mjx_biped.robot import model
    from mjx_biped.tasks.online import training

    rss_import = peak_rss_mib()
    config = training.OnlineConfig(chains=robots, physics=kind.physics, **CONFIG_KW)
    m = model.load()
    if kind.name == "mjx-fast":
        m = copy.deepcopy(m)  # model.load() is cached: never mutate it
        m.opt.iterations, m.opt.ls_iterations = 1, 4
    ctrl = ramp_controls(m, config, plan.cycles)
    native = Native(model.load(), robots, ctrl)
    native.run()  # warm the pool

    t = time.perf_counter()
    call, state, n_dev = compiled_call(kind, config, m, ctrl, robots, plan)
    setup_s = time.perf_counter() - t
    state, timing, epochs0 = measure(kind, robots, plan, call, state, native)
    if epochs0 is not None:  # the loop: SA epochs spent, robots still running
        extra = loop_notes(state, epochs0, cycles=plan.repeats * timing["calls_per_repeat"] * plan.cycles)
    else:  # bare MJX: how far from native after the same controls
        extra = bare_notes(state, native, m)
    return dict(kind=kind.name, robots=robots, devices=n_dev, cycles=plan.cycles, setup_s=setup_s, **timing,
                rss_import_mib=rss_import, rss_peak_mib=peak_rss_mib(), **extra)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (Linux ``/proc``; 0 where unreadable)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def run_worker(kind: Kind, robots: int, quick: bool, plan: Plan) -> dict:
    """Measures in a fresh process (the library's device set-up); a row that times out, hangs or fails says so.

    A worker that uses no CPU for ``IDLE_S`` seconds is deadlocked (DESIGN.md §4: MJX on two XLA
    host devices has deadlocked at large batches): it is killed and its row reports it.
    """
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", kind.name, str(robots)] + (["--quick"] if quick else [])
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    out, started, last_cpu, last_busy = [], time.monotonic(), 0.0, time.monotonic()
    reader = threading.Thread(target=lambda: out.append(p.stdout.read()), daemon=True)
    reader.start()
    while p.poll() is None:
        time.sleep(1.0)
        now, cpu = time.monotonic(), cpu_seconds(p.pid)
        if cpu > last_cpu + 0.05:
            last_cpu, last_busy = cpu, now
        error = (f"timed out after {plan.timeout_s:g} s" if now - started > plan.timeout_s else
                 f"deadlocked: killed after {now - last_busy:.0f} s without CPU time, {now - started:.0f} s in"
                 if now - last_busy > IDLE_S else None)
        if error:
            p.kill()
            p.wait()
            log(f"{kind.name} x {robots}: {error}")
            return dict(kind=kind.name, robots=robots, error=error)
    reader.join()
    if p.returncode != 0:
        log(f"{kind.name} x {robots}: failed (exit {p.returncode})")
        return dict(kind=kind.name, robots=robots, error=f"failed (exit {p.returncode})")
    return json.loads(out[0].strip().splitlines()[-1])


# --- Report --------------------------------------------------------------------------------------


def ratio(r: dict) -> float:
    return statistics.median(r["rates"]) / statistics.median(r["native_rates"])


def note(r: dict) -> str:
    if "epochs_mean" in r:
        standing = f"{r['running']}/{r['robots']} running, {r['fell']} fell, median target {r['target'] + 1:.0f}"
        if r["kind"].endswith("loop"):
            return (f"SA epochs per robot-cycle: mean {r['epochs_mean']:.2f}, busiest robot "
                    f"{r['epochs_max']:.2f}; {standing}")
        return standing
    if "root_z_diff_mm" in r:
        return (f"vs native after {r['cycles']} steps: root height {1e3 * r['root_z_diff_mm']:.2g} µm, "
                f"joints {1e3 * r['joint_diff_mrad']:.2g} µrad")
    return ""


def where_time_goes(results: list[dict]) -> list[str]:
    """µs per robot-step of each stage, from the differences between the rows at each robot count."""
    lines = []
    for robots in sorted({r["robots"] for r in results}):
        rate = {r["kind"]: statistics.median(r["rates"]) for r in results if r["robots"] == robots and "rates" in r}
        us = {k: 1e6 / v for k, v in rate.items()}
        native = [x for r in results if r["robots"] == robots and "rates" in r for x in r["native_rates"]]
        if not native:
            continue
        us["native"] = 1e6 / statistics.median(native)
        for physics, bare, prefix in (("MJX", "mjx", ""), ("native", "native", "native-")):
            if not {bare, f"{prefix}loop-nosa", f"{prefix}loop"} <= set(us):
                continue
            total = us[f"{prefix}loop"]
            parts = [(f"{physics} step (bare)", us[bare]),
                     ("networks + ankle rule + verdicts" + (" + host call" if prefix else ""),
                      us[f"{prefix}loop-nosa"] - us[bare]), ("SA", us[f"{prefix}loop"] - us[f"{prefix}loop-nosa"])]
            text = ", ".join(f"{name} {v:.1f} ({100 * v / total:.0f}%)" for name, v in parts)
            fast = f"; MJX f64 1/4 alone {us['mjx-fast']:.1f}" if "mjx-fast" in us and not prefix else ""
            lines.append(f"- {robots} robot{'s' if robots > 1 else ''}, {physics} loop: {total:.1f} µs per "
                         f"robot-step (wall, all cores) = {text}{fast}; bare native (2 threads) {us['native']:.1f}.")
    return lines


def table(results: list[dict]) -> list[str]:
    """The markdown table, one row a worker (its error where it failed)."""
    rows = ["| robots | configuration | devices | steps/s (median) | spread | x native | native steps/s "
            "| first call s | compile s | steady call s | cores used | peak RSS MiB | notes |",
            "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in results:
        label = KIND[r["kind"]].label
        if "error" in r:
            rows.append(f"| {r['robots']} | {label} | | {r['error']} | | | | | | | | | |")
            continue
        rows.append(f"| {r['robots']} | {label} | {r['devices']} | {statistics.median(r['rates']):,.0f} | "
                    f"{spread(r['rates'])} | {ratio(r):.2f}x | {statistics.median(r['native_rates']):,.0f} | "
                    f"{r['first_call_s']:.1f} | {r['first_call_s'] - r['call_s']:.1f} | {r['call_s']:.2f} | "
                    f"{r['cores_used']:.2f} | {r['rss_peak_mib']:,.0f} | {note(r)} |")
    return rows


TARGETS = (("native-loop", 64, 0.7), ("native-loop", 12, 0.5))  # (kind, robots, least x native)


def target_verdict(results: list[dict]) -> list[str]:
    """The issue's targets in this window: the native loop against bare native; the MJX loop against bare MJX.

    The window is the worst case (every robot annealing its first targets, Δc = 0.0005); the targets are set
    "as in the default job", which ``benchmarks/job.py`` measures.
    """
    ok = {(r["kind"], r["robots"]): r for r in results if "rates" in r}
    lines = []
    for kind, robots, least in TARGETS:
        r = ok.get((kind, robots))
        got = "not measured" if r is None else f"{ratio(r):.2f}x" + (" — met" if ratio(r) >= least else " — **NOT met**")
        lines.append(f"- in this window (the worst case; the default job: `benchmarks/job.py`): {KIND[kind].label} "
                     f"at {robots} robots against the target of {least:g}x bare native: {got}")
    for robots in sorted({n for _, n in ok}):
        if ("loop", robots) in ok and ("mjx", robots) in ok:
            v = statistics.median(ok[("loop", robots)]["rates"]) / statistics.median(ok[("mjx", robots)]["rates"])
            lines.append(f"- in this window: MJX loop at {robots} robots against the target of 0.8x bare MJX: {v:.2f}x"
                         + (" — met" if v >= 0.8 else " — **NOT met**"))
    return lines


def render(results: list[dict], command: str, plan: Plan, quick: bool, load: tuple) -> str:
    """The benchmark's section: the table, the target, where the time goes, and how it was measured."""
    ok = [r for r in results if "rates" in r]
    cores = os.cpu_count()
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else cores
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    import jax
    import mujoco
    import numpy as np

    return "\n".join([
        START,
        "## Online loop throughput" + (" (quick smoke run, not a measurement)" if quick else ""),
        "",
        "Physics steps per second (robots x control cycles / wall time) of the online loop "
        "(`env.make(config.controller).run`: eight 44-20-1 networks, SA while the error is above Δe, "
        "the ankle rule, one physics step per cycle: `mjx.step`, or natively one call per cycle for the "
        "whole batch, the FFI custom call of `physics.make_native` stepping it in C) built from `OnlineConfig(chains=R, physics=..., tilt_deg=0, "
        "added_mass=0, "
        f"delta_c={CONFIG_KW['delta_c']:g})` (clean robots on the frontal motion; every other setting the "
        "default), and the same robots and chunk as bare MJX, against native MuJoCo stepping the same model "
        f"with the same number of robots on {NATIVE_THREADS} threads (`mujoco.rollout.Rollout`, open loop: "
        "the set-point ramp of the motion without networks).",
        "",
        *table(results),
        "",
        *target_verdict(results),
        "",
        "Where the time goes (µs per robot-step, from the differences between the rows; the stages "
        "run one after another inside each cycle):",
        "",
        *where_time_goes(results),
        "",
        f"- machine: {cpu_model()}, {cores} cores ({usable} usable), shared; load average "
        f"(1, 5, 15 min) before / after the run: {load[0]} / {load[1]}, 1-min load at the workers' starts "
        f"{load[2]:.1f}-{load[3]:.1f}; jax {jax.__version__} ({jax.default_backend()}), "
        f"numpy {np.__version__}, mujoco {mujoco.__version__}, mujoco-mjx {_version('mujoco-mjx')}, "
        f"Python {platform.python_version()}",
        f"- date: {now}; code: {code_version()}; command: `{command}`",
        f"- method: one subprocess per row (timeout {plan.timeout_s:g} s each; killed as deadlocked after "
        f"{IDLE_S} s without CPU time) with the library's device set-up "
        "(`devices.use_cpu_cores()`: one single-threaded XLA CPU device per core; robots sharded over them "
        "in blocks of 64, the bare-MJX rows the same way); "
        f"{plan.cycles} cycles per compiled call; median of {plan.repeats} repeats of >= {plan.repeat_s:g} s; "
        "each repeat is followed by a native repeat of the same robots x cycles in the same process, and "
        f"'x native' divides by the median of those (the native column; each native repeat runs the chunk's "
        f"rollout back to back for >= {NATIVE_REPEAT_S:g} s); spread = half the min-max "
        "range over the median. The loop rows carry their robots on from call to call (they move "
        "through the motion; a robot that falls is frozen but costs the same under `vmap`); the bare "
        "rows restart every call from `qpos0` with the same controls as native.",
        "- first call s: the first `run` (compile + one call of the chunk); compile s: first call - steady "
        "call; steady call s: one later call; "
        "cores used: process CPU time / wall time over the repeats. Setup s (model transfer, `init`, its "
        "compile): " + ", ".join(f"{KIND[r['kind']].name} x {r['robots']}: {r['setup_s']:.1f}" for r in ok) + ".",
        f"- peak RSS: `ru_maxrss` of each subprocess; of it, {ok[0]['rss_import_mib']:,.0f} MiB is the "
        "interpreter with jax, mujoco and mjx_biped imported." if ok else "- peak RSS: no row ran.",
        "- MJX f64 1/4: `jax_enable_x64` in its own process and a copy of the model with "
        "`opt.iterations = 1`, `opt.ls_iterations = 4` (native keeps the shipped 4/8); the notes give "
        "its distance from native after the chunk, next to the f32 4/8 row's.",
        END,
    ])


def _version(dist: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "?"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python benchmarks/online.py",
        description="Online loop throughput (physics steps/s over all robots) of mjx_biped's controller loop at "
                    f"{', '.join(map(str, ROBOTS))} robots, with bare MJX and the loop without SA for the "
                    "breakdown, side by side with native MuJoCo on 2 threads. Prints a markdown table.")
    p.add_argument("--write", metavar="FILE",
                   help=f"replace the section between {START} and {END} in FILE (created if missing)")
    p.add_argument("--quick", action="store_true",
                   help=f"smoke run: {', '.join(map(str, QUICK_ROBOTS))} robots, {QUICK.repeats} repeats of "
                        f"{QUICK.repeat_s:g} s")
    p.add_argument("--only", metavar="KINDS", help="comma-separated configurations to run, of " + ",".join(KIND)
                   + " (default: all but loop-nosa-buf1)")
    p.add_argument("--robots", metavar="N,N", help="comma-separated robot counts (default: "
                   + ",".join(map(str, ROBOTS)) + ")")
    p.add_argument("--worker", nargs=2, metavar=("KIND", "ROBOTS"), help=argparse.SUPPRESS)
    return p.parse_args(argv)


def load_average() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    plan = QUICK if args.quick else FULL
    if args.worker is not None:
        from mjx_biped.engine import devices

        devices.use_cpu_cores(whole_loops=True)  # as the online CLI
        print(json.dumps(worker(KIND[args.worker[0]], int(args.worker[1]), plan)))
        return 0
    kinds = [KIND[k] for k in args.only.split(",")] if args.only else [k for k in KINDS if k.default]
    command = shlex.join(["python", *(sys.argv if argv is None else ["benchmarks/online.py", *argv])])
    t = time.perf_counter()
    load_before = load_average()
    results, loads = [], []
    counts = [int(n) for n in args.robots.split(",")] if args.robots else QUICK_ROBOTS if args.quick else ROBOTS
    for robots in counts:
        for kind in (k for k in kinds if k.min_robots <= robots <= k.max_robots):
            log(f"{kind.name} x {robots}: starting a worker (load average {load_average()})")
            loads.append(os.getloadavg()[0])
            results.append(run_worker(kind, robots, args.quick, plan))
    section = render(results, command, plan, args.quick, (load_before, load_average(), min(loads), max(loads)))
    return publish(section, args.write, START, END, log, t)


if __name__ == "__main__":
    sys.exit(main())
