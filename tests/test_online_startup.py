"""What an online run does before its loop: the batch it allocates is the one its memory check measured, built
in as few programs as the same bits allow, kept by the persistent compilation cache, and a native run never loads
MJX."""

import os
import subprocess
import sys

import jax
import numpy as np

from mjx_biped.engine import compilation
from mjx_biped.engine.keys import chain_keys
from mjx_biped.robot import model
from mjx_biped.tasks.online import env, training

CONFIG = training.OnlineConfig(physics="native", chains=2, hidden=(8,), k=10)


def _leaves(tree):
    return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
            for x in jax.tree.leaves(tree)]


def test_the_batch_settings_and_keys_are_the_op_by_op_ones_to_the_bit():
    for got, want in ((training.batch_settings(CONFIG), CONFIG.settings()),
                      (training.robot_keys(CONFIG.seed, 6), chain_keys(CONFIG.seed, 1, 6)[0])):
        got, want = _leaves(got), _leaves(want)
        assert len(got) == len(want)
        for a, b in zip(got, want):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_the_memory_check_measures_the_batch_that_is_allocated():
    online = env.make(CONFIG.controller)
    settings = training.batch_settings(CONFIG)
    robots = training.init_robots(CONFIG, online, settings)
    shapes = training.abstract_batch(CONFIG, online)
    spec = lambda tree: [(x.shape, x.dtype) for x in jax.tree.leaves(tree)]
    assert spec(shapes) == spec((robots, settings))
    assert training.robot_bytes(CONFIG, online) * 6 == sum(x.nbytes for x in _leaves((robots, settings)))
    # The initial physics states made on the host (``Physics.initial``) are those ``Env.init`` calls back for.
    called_back = jax.jit(jax.vmap(env.Env.of(CONFIG.controller, model.load()).init))(
        training.robot_keys(CONFIG.seed, 6), settings)
    assert [a.tobytes() for a in _leaves(robots)] == [b.tobytes() for b in _leaves(called_back)]


def test_a_native_runs_init_is_a_program_the_compilation_cache_keeps(tmp_path):
    """A native batch's initial states are made on the host, so ``online.init``'s program holds no callback,
    and a run writes it to the persistent compilation cache (JAX keeps no program with a callback): the next
    run loads it (~2.5 s of compile at the default job's size)."""
    code = ("from mjx_biped.engine import compilation; compilation.use_cache()\n"
            "from mjx_biped.tasks.online import env, training\n"
            f"config = training.{CONFIG!r}\n"
            "online = env.make(config.controller)\n"
            "training.init_robots(config, online, training.batch_settings(config))\n")
    environ = {k: v for k, v in os.environ.items() if k not in (compilation.OFF, "JAX_COMPILATION_CACHE_DIR")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**environ, "MJX_BIPED_CACHE": str(tmp_path)})
    assert out.returncode == 0, out.stderr[-3000:]
    assert any(p.name.startswith("jit_init-") for p in (tmp_path / "xla").iterdir())


def test_a_native_run_never_imports_mjx():
    code = ("import sys\n"
            "from mjx_biped.cli import online\n"
            "from mjx_biped.tasks.online import env, physics, training\n"
            "env.make(training.OnlineConfig(physics='native', hidden=(4,)).controller)\n"
            "assert 'mujoco.mjx' not in sys.modules, 'mjx imported'\n"
            "physics.make('mjx')\n"
            "assert 'mujoco.mjx' in sys.modules\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
