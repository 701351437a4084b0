"""The native physics backend (``robot/native.py``, ``tasks/online/physics.py``): MuJoCo's own stepping,
one observer for both engines, exact resume, bad input, agreement with MJX, 256 robots without a hang.

The loop tests use test_balance's configuration (6 robots, chunks of 50 cycles) so that each
backend's loop compiles once for the whole suite.
"""

import dataclasses
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx, rollout
from test_balance import CHUNK, CONFIG

from mjx_biped.cli import online as online_cli
from mjx_biped.robot import model, native, native_ffi, perturbation
from mjx_biped.tasks.online import env, physics, task, training

NATIVE = dataclasses.replace(CONFIG, physics="native")
pytestmark = pytest.mark.timeout(900)


def test_stepper_follows_mj_step(mj_model):
    """Rollout's steps with the carried warm start are MuJoCo's own steps (a solver tolerance apart), for every
    perturbation: clean, tilted and loaded robots in one batch, each against ``mj_step`` on its own model and data.

    (The pool's ``MjData`` are made for the nominal model: a perturbed model of another structure, as the
    loaded one once was with the sphere as an extra geom, steps wrong without any error from ``rollout``.)
    """
    stepper = native.Stepper(mj_model, threads=2)
    tilt = np.array([0.0, perturbation.PAPER_TILT, 0.0])
    mass = np.array([0.0, 0.0, perturbation.PAPER_ADDED_MASS])
    state, warm, _ = stepper.initial(tilt, mass)
    refs = [(m, mujoco.MjData(m)) for m in stepper.models(tilt, mass)]
    ctrl = np.zeros((3, mj_model.nu))
    ctrl[:, 0] = 0.05  # a set-point away from the pose, so the robots move
    for m, d in refs:
        mujoco.mj_forward(m, d)
        d.ctrl[:] = ctrl[0]
    for _ in range(200):
        state, warm, sensordata, ok = stepper.step(tilt, mass, state, warm, ctrl)
        for m, d in refs:
            mujoco.mj_step(m, d)
    assert ok.all()
    ref = np.empty((3, stepper.nstate))
    for i, (m, d) in enumerate(refs):
        mujoco.mj_getState(m, d, ref[i], native.FULLPHYSICS)
        np.testing.assert_allclose(warm[i], d.qacc_warmstart, atol=1e-6)
        np.testing.assert_allclose(sensordata[i], d.sensordata, atol=1e-6)
    np.testing.assert_allclose(state, ref, atol=1e-9)
    assert np.abs(state[:, 1:1 + mj_model.nq] - mj_model.qpos0).max() > 1e-3  # they moved
    assert np.abs(state[2] - state[0]).max() > 1e-4  # and the load changed how


def test_loaded_model_is_the_compiled_sphere(mj_model):
    """The native loaded model: the nominal structure, with what MuJoCo's compiler makes of the MJCF plus the sphere."""
    spec = mujoco.MjSpec.from_file(str(model.MODEL_PATH))
    spec.body(model.LOADED_BODY).add_geom(
        type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[model.SPHERE_RADIUS, 0, 0],
        pos=mj_model.site(model.LOAD_SITE).pos, mass=perturbation.PAPER_ADDED_MASS, contype=0, conaffinity=0)
    compiled = spec.compile()
    loaded = perturbation.native(mj_model, 0.0, perturbation.PAPER_ADDED_MASS)
    assert loaded.ngeom == mj_model.ngeom and compiled.ngeom == mj_model.ngeom + 1
    for field in ("body_mass", "body_ipos", "body_iquat", "body_inertia", "body_subtreemass", "body_invweight0",
                  "dof_invweight0", "dof_M0", "actuator_acc0"):
        np.testing.assert_allclose(getattr(loaded, field), getattr(compiled, field), rtol=1e-12, atol=1e-12,
                                   err_msg=field)
    assert loaded.stat.meaninertia == compiled.stat.meaninertia
    assert np.abs(loaded.body_invweight0 - mj_model.body_invweight0).max() > 1.0  # recomputed, not nominal
    # MJX's overrides (masses only) give the same mass fields; it keeps the nominal invweight0 (perturbation.py).
    mx = perturbation.Overrides.of(mj_model).apply(mjx.put_model(mj_model, impl="jax"),
                                                   perturbation.make(0.0, perturbation.PAPER_ADDED_MASS))
    for field in ("body_mass", "body_ipos", "body_inertia", "body_subtreemass"):
        np.testing.assert_allclose(getattr(mx, field), getattr(loaded, field), rtol=1e-6, atol=1e-6, err_msg=field)


def test_perturbed_models_and_divergence(mj_model):
    stepper = native.Stepper(mj_model)
    tilted = stepper.model(float(perturbation.make(1.0, 0.0).tilt), 0.0)
    np.testing.assert_allclose(tilted.opt.gravity, perturbation.gravity(jnp.deg2rad(1.0), 9.81), rtol=1e-6)
    loaded = stepper.model(0.0, perturbation.PAPER_ADDED_MASS)
    assert loaded.body_subtreemass[0] - mj_model.body_subtreemass[0] == pytest.approx(4.18879, abs=1e-4)
    assert stepper.model(0.0, perturbation.PAPER_ADDED_MASS) is loaded  # built once
    state, warm, _ = stepper.initial(np.zeros(2), np.zeros(2))
    state[1, 1 + mj_model.nq] = np.nan  # a NaN velocity: MuJoCo resets the robot; the step reports it
    _, _, _, ok = stepper.step(np.zeros(2), np.zeros(2), state, warm, np.zeros((2, mj_model.nu)))
    np.testing.assert_array_equal(ok, [True, False])


def _groups_and_a_diverging_robot(m: mujoco.MjModel, n: int):
    """``n`` robots (clean, tilted, loaded in turn) with set-points off the pose, and their initial physics with
    robot 1's velocity NaN (MuJoCo resets it: its step fails and it keeps its old values)."""
    i = np.arange(n)
    p = perturbation.make(np.where(i % 3 == 1, 1.0, 0.0), np.where(i % 3 == 2, perturbation.PAPER_ADDED_MASS, 0.0))
    ctrl = jnp.zeros((n, m.nu)).at[:, 0].set(jnp.linspace(0.0, 0.1, n)).at[:, 3].set(0.2)
    d0 = jax.jit(jax.vmap(physics.make_native(m, ffi=False).init))(p)
    state = np.asarray(d0.state).copy()
    state[1].view(np.float64)[1 + m.nq + 3] = np.nan
    return p, ctrl, d0._replace(state=jnp.asarray(state))


def _cycles(nat: physics.Physics, p, ctrl, d0, k: int):
    step = jax.vmap(nat.step)
    return jax.jit(lambda d: jax.lax.scan(lambda d, _: step(d, ctrl, p), d, None, length=k))(d0)


def test_the_custom_call_steps_as_the_callback_to_the_bit(mj_model):
    """The FFI custom call (``native_step.cc``) and the ``pure_callback`` path (``Stepper.step``): every state,
    warm start, sensordata, qpos and verdict of 40 cycles the same bits, for every group and a robot MuJoCo resets
    (kept as it was, not ok), and ``Stepper`` (mujoco.batch) gives what ``mujoco.rollout`` gave, step for step."""
    if shutil.which(os.environ.get("CXX", "g++")) is None:
        pytest.skip("no C++ compiler: the custom call cannot be built here (the fallback has its own test)")
    assert native_ffi.library() is not None
    p, ctrl, d0 = _groups_and_a_diverging_robot(mj_model, 7)
    (da, oka), (db, okb) = (_cycles(physics.make_native(mj_model, ffi=f), p, ctrl, d0, 40) for f in (True, False))
    for x, y in zip(jax.tree.leaves((da, oka)), jax.tree.leaves((db, okb))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    ok = np.asarray(okb)
    assert not ok[:, 1].any() and np.delete(ok, 1, axis=1).all()
    for x, y in zip(jax.tree.leaves(da), jax.tree.leaves(d0)):  # robot 1 as it was, the others moved
        np.testing.assert_array_equal(np.asarray(x)[1], np.asarray(y)[1])
        assert (np.asarray(x)[0] != np.asarray(y)[0]).any()
    # A robot not active (one the loop keeps frozen) is not stepped: it keeps its values, ok; the others step alike.
    step = jax.jit(jax.vmap(physics.make_native(mj_model).step))
    (skipped, ok_skipped), (stepped, _) = (step(d0, ctrl, p, jnp.arange(7) != i) for i in (0, -1))
    assert np.asarray(ok_skipped)[0]
    for x, y, z in zip(*map(jax.tree.leaves, (skipped, stepped, d0))):
        np.testing.assert_array_equal(np.asarray(x)[0], np.asarray(z)[0])
        np.testing.assert_array_equal(np.asarray(x)[1:], np.asarray(y)[1:])
    stepper, pool = native.Stepper(mj_model, threads=2), rollout.Rollout(nthread=2)
    tilt, mass = np.asarray(p.tilt), np.asarray(p.added_mass)
    state, warm = (np.asarray(x)[[0, 2, 3]].view(np.float64) for x in (d0.state, d0.warmstart))
    c = np.asarray(ctrl, np.float64)[[0, 2, 3]]
    models, datas = stepper.models(tilt[[0, 2, 3]], mass[[0, 2, 3]]), [mujoco.MjData(mj_model) for _ in range(2)]
    for _ in range(40):
        ref, sensordata = pool.rollout(models, datas, state, c[:, None], nstep=1, initial_warmstart=warm)
        new, warm, sd, _ = stepper.step(tilt[[0, 2, 3]], mass[[0, 2, 3]], state, warm, c)
        np.testing.assert_array_equal(new, ref[:, 0])
        np.testing.assert_array_equal(sd, sensordata[:, 0])
        state = new


FALLBACK = """
import jax, numpy as np
from mjx_biped.robot import model, native_ffi, perturbation
from mjx_biped.tasks.online import physics
m = model.load()
nat = physics.make_native(m)
assert native_ffi.library() is None
p = perturbation.make(0.0, 0.0)
d, ok = jax.jit(nat.step)(nat.init(p), jax.numpy.zeros(m.nu), p)
assert bool(ok) and np.asarray(d.state).view(np.float64)[0] == m.opt.timestep
print("ok")
"""


def test_without_a_compiler_the_native_step_falls_back_with_one_line(tmp_path):
    """Where the custom call cannot be built (here: no compiler), one line says so and ``pure_callback`` steps."""
    env_vars = {**os.environ, "PYTHONPATH": str(pathlib.Path(__file__).resolve().parents[1]),
                "CXX": str(tmp_path / "no-such-compiler"), "MJX_BIPED_CACHE": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-c", FALLBACK], capture_output=True, text=True, timeout=240, env=env_vars)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.splitlines()[-1] == "ok"
    notice = [x for x in out.stderr.splitlines() if x.startswith("mjx_biped:")]
    assert len(notice) == 1 and "could not be built" in notice[0] and "pure_callback" in notice[0], out.stderr
    assert not list((tmp_path / "cache").glob("*.so"))


def test_one_observer_reads_both_engines_alike(mj_model):
    """The same physical state observed through MJX's sensordata and native sensordata: the frames."""
    p = perturbation.make(5.0, perturbation.PAPER_ADDED_MASS)
    nat, mj = physics.make("native", mj_model), physics.make("mjx", mj_model)
    observer = env.Observer.of(mj_model)
    d = nat.init(p)
    ctrl = jnp.zeros(mj_model.nu).at[3].set(0.2)
    step = jax.jit(lambda d: nat.step(d, ctrl, p)[0])
    for _ in range(30):
        before = d
        d = step(d)
    # A step's sensors are those of the state it started from (both engines compute them before integrating):
    # MJX's forward of that state, with the joints after the step.
    state = np.asarray(before.state).view(np.float64)
    qpos, qvel = state[1:1 + mj_model.nq], state[1 + mj_model.nq:1 + mj_model.nq + mj_model.nv]
    mxr = perturbation.Overrides.of(mj_model).apply(mjx.put_model(mj_model, impl="jax"), p)
    forward = jax.jit(lambda q, v: mjx.forward(mxr, mjx.make_data(mxr).replace(qpos=q, qvel=v)))
    dm = forward(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))
    a = observer(nat.gravity(p), *nat.sensed(d))
    b = observer(mj.gravity(p), mj.sensed(dm)[0], d.qpos)
    # The touch sensors (and the centre of pressure) come out of one contact solve each, which a
    # single unwarmed float32 solve in MJX does not converge; the agreement test compares their effect.
    for name in ("joints", "torso", "com", "right_sole", "root_height"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=2e-5, err_msg=name)
    assert np.abs(np.asarray(a.torso)).max() > 1e-3  # the robot has moved off its initial pose


@pytest.fixture(scope="module")
def native_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("native") / "full"
    return training.run(NATIVE, path, progress=False)


def test_native_resume_is_bit_exact(tmp_path, native_run):
    assert training.load_config(native_run.run_dir).physics == "native"
    training.run(dataclasses.replace(NATIVE, max_cycles=CHUNK), tmp_path / "r", progress=False)
    resumed = training.run(NATIVE, tmp_path / "r", resume=True, progress=False)
    key_free = lambda r: jax.tree.leaves(r._replace(chain=r.chain._replace(key=None)))
    for a, b in zip(key_free(resumed.robots), key_free(native_run.robots)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    a, b = np.load(tmp_path / "r" / "trajectory.npz"), np.load(native_run.run_dir / "trajectory.npz")
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k])


def test_trajectory_re_drives_a_robot_exactly_in_mujoco(native_run, mj_model):
    """From any sample of trajectory.npz, MuJoCo itself (mj_setState + the warm start, the next sample's
    set-points as controls) steps every robot, each in its group's model, to the next sample's state bit for
    bit; left to run on its own warm starts it stays within 1e-12 over 20 cycles (the backend's warm start is
    recovered from the Euler update, within ~1e-14 of MuJoCo's own: ``native.py``)."""
    t = np.load(native_run.run_dir / "trajectory.npz")
    assert str(t["physics"]) == "native" and t["motion"].shape[0] == t["qpos"].shape[1]
    assert list(t["joint_names"]) == list(model.JOINT_NAMES) and t["motion"].shape[2] == len(t["dof_names"])
    np.testing.assert_array_equal(t["qpos"][..., :7].astype(np.float32), t["root"])
    stepper, settings = native.Stepper(mj_model), NATIVE.settings()

    def restart(m, i, r):
        d = mujoco.MjData(m)
        mujoco.mj_setState(m, d, np.concatenate([[t["time"][i, r]], t["qpos"][i, r], t["qvel"][i, r]]),
                           native.FULLPHYSICS)
        d.qacc_warmstart[:] = t["warmstart"][i, r]
        return d

    for r in range(t["qpos"].shape[1]):
        m = stepper.model(float(settings.perturbation.tilt[r]), float(settings.perturbation.added_mass[r]))
        free = restart(m, 10, r)
        for i in range(11, 31):
            d = restart(m, i - 1, r)
            for x in (d, free):
                x.ctrl[:] = t["command"][i, r].astype(np.float64)
                mujoco.mj_step(m, x)
            np.testing.assert_array_equal(d.qpos, t["qpos"][i, r], err_msg=f"robot {r}, sample {i}")
            np.testing.assert_array_equal(d.qvel, t["qvel"][i, r], err_msg=f"robot {r}, sample {i}")
            np.testing.assert_allclose(free.qpos, t["qpos"][i, r], rtol=0, atol=1e-12)


def test_a_native_robot_that_diverges_leaves_the_others_alone(native_run):
    on = env.make(NATIVE.controller)
    settings = NATIVE.settings()
    robots = native_run.robots
    state = np.asarray(robots.data.state).copy()
    state[1].view(np.float64)[30] = np.nan  # a velocity of robot 1
    poisoned = robots._replace(data=robots.data._replace(state=jnp.asarray(state)))
    a, _ = on.run(robots, settings, CHUNK)
    b, _ = on.run(poisoned, settings, CHUNK)
    assert int(b.status[1]) == task.Verdict.DIVERGED
    others = np.arange(len(b.status)) != 1
    for x, y in zip(jax.tree.leaves(a.data), jax.tree.leaves(b.data)):
        np.testing.assert_array_equal(np.asarray(x)[others], np.asarray(y)[others])


def test_cli_rejects_an_unknown_backend(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:  # argparse checks the declared choices
        online_cli.main(["--physics", "gpu", "--run-dir", str(tmp_path / "x")])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--physics" in err and "native" in err
    assert not (tmp_path / "x").exists()


def test_a_run_resumes_only_with_its_backend(native_run, capsys):
    before = {p: p.stat().st_mtime_ns for p in native_run.run_dir.rglob("*")}
    assert online_cli.main(["--run-dir", str(native_run.run_dir), "--resume", "--physics", "mjx"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--physics native" in err
    with pytest.raises(training.ConfigError, match="--physics native"):
        training.run(dataclasses.replace(NATIVE, physics="mjx"), native_run.run_dir, resume=True, progress=False)
    assert {p: p.stat().st_mtime_ns for p in native_run.run_dir.rglob("*")} == before
    # auto is the backend it stands for here, so it resumes (nothing to run: max cycles reached).
    assert online_cli.main(["--run-dir", str(native_run.run_dir), "--resume", "--physics", "auto",
                            "--no-progress"]) == 0


AGREE_CYCLES = 2000


def _drive(config):
    """``AGREE_CYCLES`` cycles of zero networks (outputs 0, never annealed): the set-points follow the motion."""
    on, settings = env.make(config.controller), config.settings()
    robots = training.init_robots(config, on, settings)
    robots = robots._replace(chain=robots.chain._replace(params=jnp.zeros_like(robots.chain.params)))
    recs = []
    for _ in range(AGREE_CYCLES // CHUNK):
        robots, rec = on.run(robots, settings, CHUNK)
        recs.append(jax.tree.map(np.asarray, rec))
    return robots, jax.tree.map(lambda *x: np.concatenate(x), *recs)


def test_native_and_mjx_agree_over_2000_cycles():
    """Same networks, same set-point rule, every perturbation group, 8 s of simulated time.

    Tolerances: MJX runs float32 with Newton 4 iterations / 8 line searches, which never meets the
    solver's tolerance (DESIGN.md §4), against MuJoCo's float64; the two drift apart by rounding and
    the unconverged solves only.  Measured over these 2,000 cycles: root 0.27 mm, joints 0.49 mrad,
    COM 0.10 mm; the bounds are 4x that (1 mm, 2 mrad, 0.5 mm), well under what separates a robot
    that stands from one that falls (the COM's 85 mm margin, a 150 mm drop of the root).
    """
    config = dataclasses.replace(CONFIG, max_epochs=0, delta_c=training.OnlineConfig().delta_c)
    (r_mjx, a), (r_nat, b) = _drive(config), _drive(dataclasses.replace(config, physics="native"))
    np.testing.assert_array_equal(a.status, b.status)  # the same verdicts, in the same cycles
    np.testing.assert_array_equal(r_mjx.finished, r_nat.finished)
    assert (r_mjx.status == task.Verdict.COMPLETED).any()  # the motion did something
    run = (a.status == task.Verdict.RUNNING)[..., None]
    for name, x, y, tol in (("root height", a.root[..., 2:3], b.root[..., 2:3], 1e-3),
                            ("joints", a.joints, b.joints, 2e-3), ("COM", a.com, b.com, 5e-4)):
        err = np.abs(np.where(run, x - y, 0.0)).max()
        assert err <= tol, f"{name}: {err:.2e} > {tol:.0e}"


CHUNKED = """
from mjx_biped.engine import devices
devices.use_cpu_cores(2)
import jax, jax.numpy as jnp, numpy as np
from mjx_biped.engine import runner
from mjx_biped.robot import model, native, perturbation
from mjx_biped.tasks.online import physics
m, n = model.load(), 2 * (physics.chunk_robots(native.Stepper(model.load()).nstate) + 22)  # 2 chunks per device
p = perturbation.make(np.zeros(n), np.where(np.arange(n) % 2, perturbation.PAPER_ADDED_MASS, 0.0))
ctrl = jnp.zeros((n, m.nu)).at[:, 0].set(jnp.linspace(0.0, 0.1, n))
stepper = native.Stepper(m)
for ffi in (False, True):
    nat = physics.make_native(m, ffi=ffi)
    d0 = jax.jit(jax.vmap(nat.init))(p)

    def block(state, inputs, k):
        step = jax.vmap(lambda d, c, pp: nat.step(d, c, pp)[0])
        return jax.lax.scan(lambda d, _: (step(d, *inputs), None), state, None, length=k)[0], jnp.zeros((1, n))

    d = runner.make_batch(block, axis=0, inputs_axis=0, check_vma=False).run(d0, (ctrl, p), 3)[0]
    assert len(jax.local_devices()) == 2
    state, warm = (np.asarray(x).view(np.float64) for x in (d0.state, d0.warmstart))
    tilt, mass = np.asarray(p.tilt), np.asarray(p.added_mass)
    for _ in range(3):
        state, warm, _, _ = stepper.step(tilt, mass, state, warm, np.asarray(ctrl, np.float64))
    np.testing.assert_array_equal(np.asarray(d.state).view(np.float64), state)
print("ok", n)
"""


def test_a_large_batch_on_two_devices_both_ways():
    """Over ``chunk_robots`` robots per device: the ``pure_callback`` path calls back per chunk (a larger operand
    hung both devices, physics.ASYNC_COPY_BYTES) and the custom call takes the device's whole batch; neither
    hangs, and the states are ``Stepper``'s to the bit."""
    env_vars = {**os.environ, "PYTHONPATH": str(pathlib.Path(__file__).resolve().parents[1])}
    env_vars.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-c", CHUNKED], capture_output=True, text=True, timeout=240, env=env_vars)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.splitlines()[-1].startswith("ok ")


def test_256_robots_finish_in_a_subprocess(tmp_path):
    """256 native robots on the CLI's devices: the run ends (MJX at this size once hung, DESIGN.md §4)."""
    cmd = [sys.executable, "-m", "mjx_biped.online", "--chains", "128", "--added-mass", "0",  # 2 groups of 128
           "--max-cycles", "25", "--chunk-cycles", "25", "--record-every", "25", "--run-dir", str(tmp_path / "big"),
           "--no-progress", "--physics", "native"]
    env_vars = {**os.environ, "PYTHONPATH": str(pathlib.Path(__file__).resolve().parents[1])}
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env_vars)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "physics: native" in out.stdout and "25 cycles" in out.stdout
