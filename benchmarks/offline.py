"""Offline SA throughput: our engine against a plain NumPy loop of the same algorithm.

Measures proposals evaluated per second, over all chains, of Algorithm 2 on the
default offline task (paper settings: the 840-parameter 20-20-20 MLP, 50
postures, K = 100, one weight per proposal), built with the library API
(``training.make_engine`` / ``init_state`` / ``runner.run``), at 1, 8, 64 and
256 chains.  The baseline is a straightforward single-chain NumPy loop of the
same algorithm written here (float64, a NumPy MLP and a NumPy forward
kinematics built from the MjModel's arrays); before anything is timed it is
asserted to compute the same energy as ``objective.make(objective.Task())``.

Each chain count runs in its own subprocess (peak RSS is that process's
``ru_maxrss``), which reports the first ``runner.run`` call (compile + one run),
the steady call time, and the median over repeats of the steady state.  The
machine is noisy, so each engine repeat is followed by a NumPy repeat in the
same process, and a row's ratio is against the NumPy repeats interleaved with it.

    python benchmarks/objective.py                       # print the table
    python benchmarks/objective.py --write BENCHMARKS.md # also replace its section there
    python benchmarks/objective.py --quick               # smoke run (1 and 8 chains)
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from typing import NamedTuple

import jax
import mujoco
import numpy as np

from mjx_biped.engine import devices
from mjx_biped.robot import model
from mjx_biped.tasks.offline import objective, training

from common import code_version, cpu_model, peak_rss_mib, publish, spread

CHAINS = (1, 8, 64, 256)
# Also measured: 64 chains on JAX's default CPU set-up (one device, multi-threaded).
ONE_DEVICE_CHAINS = 64
QUICK_CHAINS = (1, 8)
K = 100
PROPOSALS_PER_CALL = 20_000  # sizes E: epochs per compiled ``runner.run`` call
START, END = "<!-- offline-bench:start -->", "<!-- offline-bench:end -->"


class Plan(NamedTuple):
    """How long to measure: ``repeats`` repeats of about ``repeat_s`` seconds each."""

    repeats: int
    repeat_s: float


FULL, QUICK = Plan(repeats=5, repeat_s=1.0), Plan(repeats=3, repeat_s=0.3)


class Target(NamedTuple):
    """A figure the issue holds the engine to: ``figures()[chains][key] >= goal``."""

    label: str
    chains: int
    key: str  # "numpy" (ratio to NumPy) or "one" (scaling vs 1 chain)
    goal: float


TARGETS = (Target(label="x NumPy at 64 chains", chains=64, key="numpy", goal=300.0),
           Target(label="x 1 chain at 64 chains", chains=64, key="one", goal=32.0))


def log(msg: str) -> None:
    print(f"[offline-bench] {msg}", file=sys.stderr, flush=True)


# --- The NumPy baseline: MLP, forward kinematics, energy, SA loop -------------------------------

def mlp_forward(sizes: tuple[int, ...], theta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """tanh hidden layers, linear output; ``theta`` laid out as ``mlp.MLP``: per layer W row-major, b."""
    at = 0
    for layer, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        w, bias = theta[at:at + a * b].reshape(a, b), theta[at + a * b:at + (a + 1) * b]
        at += (a + 1) * b
        x = x @ w + bias
        if layer < len(sizes) - 2:
            x = np.tanh(x)
    return x


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """MuJoCo's (w, x, y, z) unit quaternion as a 3x3 rotation."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def skew(axis: np.ndarray) -> np.ndarray:
    x, y, z = axis / np.linalg.norm(axis)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def hinge_rotation(k: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rodrigues: ``[m, 3, 3]`` rotations by angles ``q [m]`` about the axis whose skew matrix is ``k``."""
    s, c = np.sin(q)[:, None, None], np.cos(q)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


class Body(NamedTuple):
    """One body of the tree, read from the MjModel."""

    parent: int
    rot: np.ndarray  # [3, 3] body_quat
    pos: np.ndarray  # [3] body_pos
    hinges: tuple[tuple[int, np.ndarray], ...]  # (slot in the 20-vector, skew(jnt_axis))
    ipos: np.ndarray  # [3] body_ipos
    mass: float  # body_mass / total mass


class Tree(NamedTuple):
    """What the forward kinematics needs: the bodies (index = body id) and the sole frame."""

    bodies: tuple[Body, ...]
    foot: int
    sole_rot: np.ndarray  # [3, 3] site_quat of the sole site
    sole_pos: np.ndarray  # [3] site_pos


def tree_of(m: mujoco.MjModel, support: str) -> Tree:
    """Reads the tree from ``m`` with the semantics of ``mjx_biped.robot.kinematics`` (hinges only move)."""
    b = model.index(m)
    slot_of_joint = {int(j): s for s, j in enumerate(b.dof_joint) if j >= 0}
    hinge = mujoco.mjtJoint.mjJNT_HINGE
    mass = m.body_mass / m.body_subtreemass[b.root_body]
    bodies = [Body(parent=-1, rot=np.eye(3), pos=np.zeros(3), hinges=(), ipos=np.zeros(3), mass=0.0)]
    for body in range(1, m.nbody):
        joints = range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body])
        if any(m.jnt_type[j] == hinge and np.any(m.jnt_pos[j] != 0) for j in joints):
            raise ValueError(f"body {body}: this FK needs hinge anchors at the body origin")
        hinges = tuple((slot_of_joint[j], skew(m.jnt_axis[j])) for j in joints if m.jnt_type[j] == hinge)
        bodies.append(Body(parent=int(m.body_parentid[body]), rot=quat_to_mat(m.body_quat[body]),
                           pos=m.body_pos[body].copy(), hinges=hinges, ipos=m.body_ipos[body].copy(),
                           mass=float(mass[body])))
    i = model.FEET.index(support)
    sole = b.sole_site[i]
    return Tree(bodies=tuple(bodies), foot=int(b.foot_body[i]), sole_rot=quat_to_mat(m.site_quat[sole]),
                sole_pos=m.site_pos[sole].copy())


def com_in_sole(tree: Tree, postures: np.ndarray) -> np.ndarray:
    """Whole-body COM ``[m, 3]`` of ``postures [m, 20]`` in the support-sole frame."""
    n = postures.shape[0]
    rot, pos = [np.broadcast_to(np.eye(3), (n, 3, 3))], [np.zeros((n, 3))]
    com = np.zeros((n, 3))
    for body in tree.bodies[1:]:
        r_parent, p_parent = rot[body.parent], pos[body.parent]
        r = r_parent @ body.rot
        for slot, k in body.hinges:
            r = r @ hinge_rotation(k, postures[:, slot])
        p = p_parent + np.einsum("nij,j->ni", r_parent, body.pos)
        rot.append(r)
        pos.append(p)
        com += body.mass * (p + np.einsum("nij,j->ni", r, body.ipos))
    r_sole = rot[tree.foot] @ tree.sole_rot
    p_sole = pos[tree.foot] + np.einsum("nij,j->ni", rot[tree.foot], tree.sole_pos)
    return np.einsum("nji,nj->ni", r_sole, com - p_sole)


def numpy_energy(tree: Tree, task: objective.Task, alpha: float, beta: float):
    """Eq. 3 in NumPy: ``alpha * error_equal + beta * error_cm`` as ``mjx_biped.tasks.offline.objective``."""
    x = task.postures().astype(np.float64)
    sizes = task.mlp.sizes

    def energy(theta: np.ndarray) -> float:
        out = mlp_forward(sizes, theta, x)
        com = com_in_sole(tree, out)
        e_equal = np.sqrt(np.sum((x - out) ** 2)) / x.size
        e_cm = np.mean(np.sqrt(com[:, 0] ** 2 + com[:, 1] ** 2))
        return float(alpha * e_equal + beta * e_cm)

    return energy


def temperature(epoch: int, cfg: training.RunConfig) -> float:
    """``mjx_biped.engine.schedule.temperature`` for the run's (non-greedy) schedule, in Python floats."""
    delta_epoch = cfg.delta_epoch or math.inf
    start = cfg.t0 if epoch < delta_epoch or cfg.t_reheat is None else cfg.t_reheat
    return start * cfg.delta_t ** ((epoch % delta_epoch) // cfg.temp_var)


class NumpyChain(NamedTuple):
    theta: np.ndarray
    energy: float
    best_theta: np.ndarray
    best_energy: float
    proposals: int  # proposals run so far (epoch = proposals // K)


def numpy_init(energy, cfg: training.RunConfig, n_params: int, rng: np.random.Generator) -> NumpyChain:
    theta = rng.uniform(*cfg.limits_w, n_params)
    e = energy(theta)
    return NumpyChain(theta=theta, energy=e, best_theta=theta.copy(), best_energy=e, proposals=0)


def numpy_anneal(energy, chain: NumpyChain, n: int, cfg: training.RunConfig,
                 rng: np.random.Generator) -> NumpyChain:
    """``n`` proposals of Algorithm 2: one parameter + U(LimitsV), full energy, Metropolis."""
    theta, e, best_theta, best_e = chain.theta.copy(), chain.energy, chain.best_theta, chain.best_energy
    for p in range(chain.proposals, chain.proposals + n):
        t = temperature(p // cfg.k, cfg)
        i = rng.integers(theta.size)
        old = theta[i]
        theta[i] = old + rng.uniform(*cfg.limits_v)
        e_new = energy(theta)
        delta = e_new - e
        if delta <= 0 or (t > 0 and rng.random() < math.exp(-delta / t)):
            e = e_new
            if e < best_e:
                best_theta, best_e = theta.copy(), e
        else:
            theta[i] = old
    return NumpyChain(theta=theta, energy=e, best_theta=best_theta, best_energy=best_e, proposals=chain.proposals + n)


# --- One chain count, in its own process ---------------------------------------------------------

def check_same_energy(energy, task: objective.Task, cfg: training.RunConfig, n: int = 4) -> float:
    """Asserts the NumPy energy equals the JAX one (rtol 1e-4) on random parameters; returns max rel. err."""
    jax_energy = jax.jit(objective.make(task).energy)
    weights = objective.make_weights(cfg.alpha, cfg.beta, cfg.limits_w)
    thetas = np.random.default_rng(1).uniform(*cfg.limits_w, (n, task.mlp.n_params)).astype(np.float32)
    ours = np.array([energy(t.astype(np.float64)) for t in thetas])
    theirs = np.array([float(jax_energy(t, weights)) for t in thetas])
    np.testing.assert_allclose(ours, theirs, rtol=1e-4, err_msg="NumPy and JAX energies differ")
    return float(np.max(np.abs(ours / theirs - 1)))


def tracked_energy_error(energy, state, n: int = 4) -> float:
    """Max relative gap between the engine's carried energies and a fresh NumPy evaluation."""
    params, carried = np.asarray(state.params[0, :n], np.float64), np.asarray(state.energy[0, :n])
    return float(max(abs(energy(p) / e - 1) for p, e in zip(params, carried)))


def timed(fn, *args):
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t


def worker(chains: int, plan: Plan) -> dict:
    """Measures our engine at ``chains`` chains and the NumPy loop, interleaved."""
    rss_import = peak_rss_mib()
    cfg = training.RunConfig(chains=chains, k=K)
    task = objective.Task()
    energy = numpy_energy(tree_of(model.load(), task.support), task, cfg.alpha, cfg.beta)
    check_error = check_same_energy(energy, task, cfg)

    t = time.perf_counter()
    runner, _ = training.make_engine(cfg)
    settings = cfg.settings()
    state = jax.block_until_ready(training.init_state(cfg, runner, settings))
    setup_s = time.perf_counter() - t
    n_epochs = max(1, math.ceil(PROPOSALS_PER_CALL / (K * chains)))
    run = lambda s: runner.run(s, settings, n_epochs=n_epochs)[0]
    log(f"chains {chains}: compiling (E = {n_epochs} epochs per call)")
    state, first_call_s = timed(run, state)
    state, call_s = timed(run, state)
    calls = max(1, round(plan.repeat_s / call_s))

    rng = np.random.default_rng(chains)
    chain = numpy_init(energy, cfg, task.mlp.n_params, rng)
    t = time.perf_counter()
    chain = numpy_anneal(energy, chain, 20, cfg, rng)
    numpy_n = max(20, round(plan.repeat_s * 20 / (time.perf_counter() - t)))

    engine_rates, numpy_rates = [], []
    cpu_s, wall_s = {"engine": 0.0, "numpy": 0.0}, {"engine": 0.0, "numpy": 0.0}
    for r in range(plan.repeats):
        t, cpu = time.perf_counter(), time.process_time()
        for _ in range(calls):
            state = run(state)
        jax.block_until_ready(state)
        wall = time.perf_counter() - t
        cpu_s["engine"] += time.process_time() - cpu
        wall_s["engine"] += wall
        engine_rates.append(calls * n_epochs * K * chains / wall)
        t, cpu = time.perf_counter(), time.process_time()
        chain = numpy_anneal(energy, chain, numpy_n, cfg, rng)
        wall = time.perf_counter() - t
        cpu_s["numpy"] += time.process_time() - cpu
        wall_s["numpy"] += wall
        numpy_rates.append(numpy_n / wall)
        log(f"chains {chains}: repeat {r + 1}/{plan.repeats}: {engine_rates[-1]:,.0f} proposals/s, "
            f"NumPy {numpy_rates[-1]:,.0f}")
    return dict(chains=chains, devices=jax.device_count(), epochs_per_call=n_epochs, calls_per_repeat=calls, setup_s=setup_s,
                first_call_s=first_call_s, call_s=call_s, engine_rates=engine_rates, numpy_rates=numpy_rates,
                cores_used={k: cpu_s[k] / wall_s[k] for k in cpu_s},
                numpy_proposals_per_repeat=numpy_n, check_error=check_error,
                tracked_error=tracked_energy_error(energy, state), rss_import_mib=rss_import,
                rss_peak_mib=peak_rss_mib())


def run_worker(chains: int, quick: bool, one_device: bool = False) -> dict:
    """Measures in a fresh process: the library's device set-up, or JAX's default single CPU device."""
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", str(chains)] + (["--quick"] if quick else [])
    env = {**os.environ, "XLA_FLAGS": f"{devices.DEVICE_FLAG}=1"} if one_device else None
    out = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True, env=env).stdout
    return json.loads(out.strip().splitlines()[-1])


# --- Report --------------------------------------------------------------------------------------


def _figure(r: dict, fig: dict[int, dict[str, float]]) -> dict[str, float]:
    rate = statistics.median(r["engine_rates"])
    return dict(rate=rate, numpy=rate / statistics.median(r["numpy_rates"]),
                one=rate / fig[1]["rate"] if 1 in fig else math.nan)


def figures(results: list[dict]) -> dict[int, dict[str, float]]:
    """Per chain count (library device set-up): median rate, ratio to its NumPy repeats, scaling vs 1 chain."""
    main = [r for r in results if r["devices"] == results[0]["devices"] or r["chains"] != ONE_DEVICE_CHAINS]
    fig = {1: _figure(next(r for r in main if r["chains"] == 1), {})} if any(r["chains"] == 1 for r in main) else {}
    return {r["chains"]: _figure(r, fig) for r in main}


def target_lines(fig: dict[int, dict[str, float]]) -> list[str]:
    lines = []
    for t in TARGETS:
        got = fig.get(t.chains, {}).get(t.key, math.nan)
        verdict = ("not measured" if math.isnan(got)
                   else f"{got:,.1f}x, " + ("met" if got >= t.goal else "**NOT met**"))
        lines.append(f"- target >= {t.goal:g}{t.label}: {verdict}")
    return lines


def render(results: list[dict], command: str, plan: Plan, quick: bool) -> str:
    fig = figures(results)
    numpy_all = [x for r in results for x in r["numpy_rates"]]
    numpy_cores = statistics.median(r["cores_used"]["numpy"] for r in results)
    rows = ["| chains | devices | proposals/s (median) | spread | x NumPy 1 chain | x 1 chain | first call s "
            "| steady call s (E epochs) | cores used | peak RSS MiB |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        f = fig[r["chains"]] if r["devices"] == results[0]["devices"] else _figure(r, fig)
        one = "" if math.isnan(f["one"]) else f"{f['one']:.1f}x"
        rows.append(f"| {r['chains']} | {r['devices']} | {f['rate']:,.0f} | {spread(r['engine_rates'])} | {f['numpy']:,.0f}x | "
                    f"{one} | {r['first_call_s']:.1f} | {r['call_s']:.3f} ({r['epochs_per_call']}) | "
                    f"{r['cores_used']['engine']:.2f} | {r['rss_peak_mib']:,.0f} |")
    rows.append(f"| NumPy, 1 chain | | {statistics.median(numpy_all):,.0f} | {spread(numpy_all)} | 1x | | | | {numpy_cores:.2f} | |")
    cores = os.cpu_count()
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else cores
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    setup = ", ".join(f"{r['chains']}: {r['setup_s']:.1f}" for r in results)
    return "\n".join([
        START,
        "## Offline SA throughput" + (" (quick smoke run, not a measurement)" if quick else ""),
        "",
        "Proposals evaluated per second over all chains: Algorithm 2 on the default offline task "
        f"(840-parameter 20-20-20 MLP, 50 postures, K = {K}, one weight per proposal), "
        "`training.make_engine` + `runner.run` (float32), against a straightforward NumPy single-chain loop "
        "of the same algorithm and energy (float64; asserted equal to the JAX energy, rtol 1e-4).",
        "",
        *rows,
        "",
        *target_lines(fig),
        "",
        f"- machine: {cpu_model()}, {cores} cores ({usable} usable); jax {jax.__version__} "
        f"({jax.default_backend()}), numpy {np.__version__}, "
        f"mujoco {mujoco.__version__}, Python {platform.python_version()}",
        f"- date: {now}; code: {code_version()}; command: `{command}`",
        f"- method: one subprocess per chain count; median of {plan.repeats} repeats of ~{plan.repeat_s:g} s; "
        "each engine repeat is followed by a NumPy repeat in the same process, and 'x NumPy' divides "
        "by the median of those interleaved NumPy repeats (the NumPy row pools all of them); "
        "spread = half the min-max range over the median.",
        "- devices: the library's set-up (`devices.use_cpu_cores()`, which the CLI calls: one "
        "single-threaded XLA CPU device per core, chains sharded over them in blocks of 32); the last "
        f"row is {ONE_DEVICE_CHAINS} chains on JAX's default CPU set-up (one multi-threaded device) for comparison.",
        "- first call s: wall time of the first `runner.run` (compile + one call); steady call s: "
        f"one later call of E epochs; cores used: process CPU time / wall time over the repeats. Setup (make_engine + init_state, its compile included) s: {setup}.",
        f"- peak RSS: `ru_maxrss` of each subprocess; of it, {results[0]['rss_import_mib']:,.0f} MiB is "
        "the interpreter with jax, mujoco and mjx_biped imported.",
        "- energy checks: NumPy vs JAX on random parameters, max relative error "
        f"{max(r['check_error'] for r in results):.1e}; the engine's carried energy vs a fresh "
        f"evaluation of its parameters after the run, max relative error "
        f"{max(r['tracked_error'] for r in results):.1e}.",
        END,
    ])


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python benchmarks/objective.py",
        description="Offline SA throughput (proposals/s over all chains) of mjx_biped's engine at "
                    f"{', '.join(map(str, CHAINS))} chains, side by side with a NumPy single-chain loop "
                    "of the same algorithm and energy. Prints a markdown table.")
    p.add_argument("--write", metavar="FILE",
                   help=f"replace the section between {START} and {END} in FILE (created if missing)")
    p.add_argument("--quick", action="store_true",
                   help=f"smoke run: {', '.join(map(str, QUICK_CHAINS))} chains, "
                        f"{QUICK.repeats} repeats of {QUICK.repeat_s:g} s")
    p.add_argument("--worker", type=int, metavar="CHAINS", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    plan = QUICK if args.quick else FULL
    if args.worker is not None:
        devices.use_cpu_cores()
        print(json.dumps(worker(args.worker, plan)))
        return 0
    command = shlex.join(["python", *(sys.argv if argv is None else ["benchmarks/objective.py", *argv])])
    t = time.perf_counter()
    results = []
    for chains in QUICK_CHAINS if args.quick else CHAINS:
        log(f"chains {chains}: starting a worker")
        results.append(run_worker(chains, args.quick))
    if not args.quick:
        log(f"chains {ONE_DEVICE_CHAINS}: starting a worker on one XLA device")
        results.append(run_worker(ONE_DEVICE_CHAINS, args.quick, one_device=True))
    section = render(results, command, plan, args.quick)
    return publish(section, args.write, START, END, log, t)


if __name__ == "__main__":
    sys.exit(main())
