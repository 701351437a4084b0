"""The persistent compilation cache: a second process loads the program the first compiled, with equal results."""

import json
import os
import subprocess
import sys

import pytest

from mjx_biped.engine import compilation

# A program that takes over MIN_COMPILE_SECONDS to compile: a scan of many small steps.
SCRIPT = """
import json
from mjx_biped.engine import compilation
compilation.use_cache()
import jax, jax.numpy as jnp
import numpy as np
hits = []
jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
def body(x, _):
    for i in range(60):
        x = jnp.sin(x * (1 + i)) + jnp.cos(x) @ jnp.ones((16, 16)) / 16
    return x, x.sum()
f = jax.jit(lambda x: jax.lax.scan(body, x, None, length=8))
out = f(jnp.linspace(0, 1, 256).reshape(16, 16))[1]
# To the host without a second program (iterating a jax.Array compiles an unstack, which a loaded machine can take
# past MIN_COMPILE_SECONDS to compile, and so write, in one process and not the other).
print(json.dumps({"hits": len(hits), "out": np.asarray(out).tolist(),
                   "dir": jax.config.jax_compilation_cache_dir}))
"""


def run(env: dict) -> dict:
    e = {k: v for k, v in os.environ.items() if k not in (compilation.OFF, "JAX_COMPILATION_CACHE_DIR")}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env={**e, **env}, capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def entries(path) -> list:
    return sorted(p.name for p in path.iterdir()) if path.exists() else []


@pytest.mark.timeout(600)
def test_a_second_process_loads_the_cached_program_and_computes_the_same(tmp_path):
    env = {"MJX_BIPED_CACHE": str(tmp_path)}
    first = run(env)
    assert first["dir"] == str(tmp_path / "xla")
    written = entries(tmp_path / "xla")
    assert written, "the first process wrote no program"
    second = run(env)
    assert second["out"] == first["out"]
    assert entries(tmp_path / "xla") == written  # loaded, not compiled and written again
    assert first["hits"] == 0 and second["hits"] >= 1


@pytest.mark.timeout(300)
def test_the_cache_is_off_on_request_and_a_cache_of_the_users_wins(tmp_path):
    off = run({"MJX_BIPED_CACHE": str(tmp_path / "ours"), compilation.OFF: "0"})
    assert off["dir"] is None and not entries(tmp_path / "ours" / "xla")
    theirs = run({"MJX_BIPED_CACHE": str(tmp_path / "ours"), "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "theirs")})
    assert theirs["dir"] == str(tmp_path / "theirs")
    assert entries(tmp_path / "theirs") and not entries(tmp_path / "ours" / "xla")
