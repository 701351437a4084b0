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
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjx_biped import balance, devices, online
from mjx_biped.anneal import _Parser
from mjx_biped.checkpoint import CheckpointError
from mjx_biped.training import ConfigError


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
    buf = np.load(path)
    x = np.concatenate([b[:k] for b, k in zip(buf["x"], buf["kept"])])
    y = np.concatenate([b[:k] for b, k in zip(buf["y"], buf["kept"])])
    if len(x) == 0:
        raise ConfigError(f"{path} holds no pairs: no target was ever learned in that run")
    return x, y


def fit(controller: balance.Controller, x: np.ndarray, y: np.ndarray, key: jax.Array, steps: int = 3000,
        batch: int = 256, learning_rate: float = 1e-3, limits_w=(-0.1, 0.1)) -> tuple[jax.Array, Fit]:
    """Adam on mini-batches of the pairs; returns the flat parameters of the eight networks and the fit."""
    outputs = balance.make(controller).outputs
    x, y = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
    key_init, key_batches = jax.random.split(key)
    keys = jax.random.split(key_init, len(balance.NET_JOINTS))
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
    return params, Fit(int(x.shape[0]), start, float(np.mean(err ** 2)), float(err.max()))


def drive(run_dir: str | pathlib.Path, params: jax.Array, progress: bool = True) -> online.Result:
    """Runs the run's motion and groups with fixed networks ``params`` (no SA) into ``<run_dir>/retrained``."""
    config = dataclasses.replace(online.load_config(pathlib.Path(run_dir)), max_epochs=0)
    return online.run(config, pathlib.Path(run_dir) / "retrained", overwrite=True, progress=progress, params=params)


def main(argv: list[str] | None = None) -> int:
    p = _Parser(prog="python -m mjx_biped.retrain",
                description="Supervised retraining (Algorithm 4) of the eight joint networks on the stable "
                            "(input, output) pairs an online run stored, with optax Adam; then the motion is "
                            "driven by the retrained networks without annealing.")
    p.add_argument("run_dir", type=pathlib.Path, help="a finished `python -m mjx_biped.online` run directory")
    p.add_argument("--steps", type=int, default=3000, help="Adam steps (default 3000)")
    p.add_argument("--batch", type=int, default=256, help="mini-batch size (default 256)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-drive", action="store_true", help="only fit; do not drive the motion")
    p.add_argument("--no-progress", action="store_true")
    ns = p.parse_args(argv)
    devices.use_cpu_cores()
    try:
        if ns.steps < 1 or ns.batch < 1 or not ns.lr > 0:
            raise ConfigError("--steps and --batch must be positive and --lr > 0")
        config = online.load_config(ns.run_dir)
        x, y = load_pairs(ns.run_dir)
        params, result = fit(config.controller, x, y, jax.random.key(ns.seed), ns.steps, ns.batch, ns.lr,
                             config.limits_w)
        print(f"fit on {result.pairs} pairs: MSE {result.mse_start:.3g} -> {result.mse:.3g} rad^2, "
              f"largest error {result.max_abs:.3g} rad")
        if not ns.no_drive:
            print(online.format_table(drive(ns.run_dir, params, progress=not ns.no_progress).table))
    except (ConfigError, CheckpointError) as err:
        print(f"python -m mjx_biped.retrain: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
