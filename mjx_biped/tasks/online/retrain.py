"""Algorithm 4's second half: supervised retraining on the stored stable pairs, then driving without SA.

    python -m mjx_biped.retrain runs/online-...            # fit on buffer.npz, then drive the motion
    python -m mjx_biped.retrain runs/online-... --steps 5000 --no-drive

The online run keeps, per robot, the (input, output) pairs whose error was
≤ Δe (``buffer.npz``).  ``fit`` trains the eight joint networks of the same
architecture on the pooled pairs with optax's Adam on mini-batches (mean
squared error) and reports the fit.  ``drive`` then runs the same motion and
perturbation groups with those networks and no annealing (``max_epochs`` = 0)
and reports completed / fell per group, into ``<run>/retrained/``.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjx_biped.runs import formats
from mjx_biped.tasks.offline.training import ConfigError
from mjx_biped.tasks.online import env, task, training


class Fit(NamedTuple):
    """How well the retrained networks reproduce the pairs (radians)."""

    pairs: int
    mse_start: float  # of the initial networks
    mse: float  # after training, on all pairs
    max_abs: float  # largest |output − stored output|


def load_pairs(run_dir: str | pathlib.Path) -> tuple[np.ndarray, np.ndarray]:
    """All kept pairs of a run, pooled over robots: ``x [N, 44]``, ``y [N, 8]``."""
    path = pathlib.Path(run_dir) / "buffer.npz"
    if not path.is_file():
        raise ConfigError(f"{path} not found: retraining needs a finished online run")
    try:
        with np.load(path) as buf:
            formats.check_npz(buf, "buffer", path)
            xs, ys, kept = buf["x"], buf["y"], buf["kept"]
        x = np.concatenate([b[:k] for b, k in zip(xs, kept)])
        y = np.concatenate([b[:k] for b, k in zip(ys, kept)])
    except formats.DAMAGED as err:
        raise ConfigError(f"{path} is not an Algorithm 4 buffer of this version (x, y, kept): "
                          f"{err or type(err).__name__}") from None
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
        raise ConfigError(f"{path} holds pairs of shapes {x.shape} and {y.shape}: not an Algorithm 4 buffer")
    if len(x) == 0:
        raise ConfigError(f"{path} holds no pairs: no target was ever learned in that run")
    return x, y


def fit(controller: task.Controller, x: np.ndarray, y: np.ndarray, key: jax.Array, steps: int = 3000,
        batch: int = 256, learning_rate: float = 1e-3, limits_w=(-0.1, 0.1)) -> tuple[jax.Array, Fit]:
    """Adam on mini-batches of the pairs; returns the flat parameters of the eight networks and the fit."""
    outputs = env.make(controller).outputs
    x, y = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
    key_init, key_batches = jax.random.split(key)
    keys = jax.random.split(key_init, len(task.NET_JOINTS))
    mlp = controller.mlp
    params = jax.vmap(lambda k: mlp.init(k, jnp.asarray(limits_w, jnp.float32)))(keys).reshape(-1)
    mse = lambda p, xb, yb: jnp.mean((outputs(p, xb) - yb) ** 2)
    opt = optax.adam(learning_rate)

    @jax.jit
    def train(params, key):
        def one(carry, k):
            p, s = carry
            idx = jax.random.randint(k, (min(batch, x.shape[0]),), 0, x.shape[0])
            loss, grad = jax.value_and_grad(mse)(p, x[idx], y[idx])
            updates, s = opt.update(grad, s, p)
            return (optax.apply_updates(p, updates), s), loss

        (params, _), _ = jax.lax.scan(one, (params, opt.init(params)), jax.random.split(key, steps))
        return params

    start = float(mse(params, x, y))
    params = train(params, key_batches)
    err = np.abs(np.asarray(outputs(params, x)) - np.asarray(y))
    return params, Fit(pairs=int(x.shape[0]), mse_start=start, mse=float(np.mean(err ** 2)), max_abs=float(err.max()))


def drive(run_dir: str | pathlib.Path, params: jax.Array, progress: bool = True) -> training.Result:
    """Runs the run's motion and groups with fixed networks ``params`` (no SA) into ``<run_dir>/retrained``."""
    config = dataclasses.replace(training.load_config(pathlib.Path(run_dir)), max_epochs=0)
    return training.run(config, pathlib.Path(run_dir) / "retrained", overwrite=True, progress=progress, params=params)
