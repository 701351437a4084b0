"""The one batch runner: a batch of chains (or robots) sharded over the local devices, in blocks.

A per-block function ``block_fn(state, inputs, n) -> (state, outputs)`` runs
``n`` steps (``n`` static) of a batch whose state leaves carry the batch axis at
``axis``; its outputs carry it at ``axis + 1`` (a leading time axis from
``lax.scan``).  ``make_batch`` shards that axis over the devices with
``jax.shard_map`` (the most devices that divide the batch, so a prime count runs
on one; with several processes, ``engine.distributed``, one global mesh over
every process's devices, all of them, and the outputs come back whole to every
process; inside ``distributed.alone`` this process's devices only) and, where a
device's share is a multiple of ``block`` and larger, runs it in blocks of
``block`` one after another (``lax.map``), each block through all ``n`` steps,
so its working set stays in cache.  The layouts in use:

- the offline engine: state ``[S, C, ...]`` (settings × chains), ``axis=1``,
  settings ``[S]`` replicated (``inputs_axis=None``);
- the online loop: robots ``[R, ...]``, ``axis=0``, per-robot settings
  ``[R, ...]`` (``inputs_axis=0``, sharded and blocked with the robots);
- the baselines: chains ``[C, ...]``, ``axis=0``, hyperparameters replicated.

Neither the device count nor the blocking changes a member's program: both only
move data.  Its bits can change where a device's batch width does (XLA vectorises
a batch of one, or a wider block, differently: README, "Devices").
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_biped.engine import distributed

AXIS = "batch"  # the mesh axis the batch is sharded over

BlockFn = Callable[[Any, Any, int], tuple[Any, Any]]


def batch_devices() -> list:
    """The devices a batch is sharded over: the local ones, or with several processes every process's."""
    return jax.devices() if distributed.process_count() > 1 else jax.local_devices()


def device_count_for(n: int, devices=None) -> int:
    """How many devices share a batch of ``n``: the most that divide it evenly (with several processes,
    all of them: ``distributed.check_divides`` refuses a batch they do not divide)."""
    count = len(batch_devices() if devices is None else devices)
    if distributed.process_count() > 1:
        return count
    return max(d for d in range(1, count + 1) if n % d == 0)


def blocks(x: jax.Array, n: int, axis: int) -> jax.Array:
    """Splits ``axis`` (size B) into ``n`` blocks, block axis first: ``[..., B, ...]`` → ``[n, ..., B / n, ...]``."""
    x = x.reshape(*x.shape[:axis], n, x.shape[axis] // n, *x.shape[axis + 1:])
    return jnp.moveaxis(x, axis, 0)


def unblocks(x: jax.Array, axis: int) -> jax.Array:
    """Inverse of ``blocks`` for a leaf whose batch axis is ``axis`` once the block axis is gone."""
    x = jnp.moveaxis(x, 0, axis)
    return x.reshape(*x.shape[:axis], x.shape[axis] * x.shape[axis + 1], *x.shape[axis + 2:])


def _size(tree, axis: int) -> int:
    return jax.tree.leaves(tree)[0].shape[axis]


class Batch(NamedTuple):
    """``run(state, inputs, n) -> (state, outputs)``, ``n`` static; ``place(state, inputs)``: both
    put on the devices as ``run`` expects them (``run`` does it too; a placed input costs it nothing);
    ``prepare(state, inputs, n)``: compiles ``run``'s program for arrays of these shapes (``jax.ShapeDtypeStruct``
    leaves will do), so that a later ``run`` of them compiles nothing (on a thread: while the state is made)."""

    run: Callable[[Any, Any, int], tuple[Any, Any]]
    place: Callable[[Any, Any], tuple[Any, Any]]
    prepare: Callable[[Any, Any, int], None]


def make_batch(block_fn: BlockFn, axis: int = 0, inputs_axis: int | None = None, block: int | None = None,
               max_devices: int | None = None, check_vma: bool = True) -> Batch:
    """``block_fn`` over the whole batch, sharded over the local devices and run in blocks.

    Args:
      block_fn: ``(state, inputs, n) -> (state, outputs)`` for one block of the batch.
      axis: the batch axis of the state's leaves (outputs: ``axis + 1``).
      inputs_axis: the batch axis of the inputs' leaves; None: every block sees all the inputs.
      block: members per block (None: one block per device).
      max_devices: use at most this many local devices (evosax's CMA_ES hangs on two).
      check_vma: ``jax.shard_map``'s check; off where a leaf no member changes
        comes out (nothing here communicates across devices).

    One compilation per ``n`` and mesh; the inputs are placed as the program
    expects them, so a call never recompiles for their placement.  The devices
    are looked up at each call (``batch_devices``), so one batch runs inside and
    outside ``distributed.alone``.
    """
    out_axis = axis + 1

    def run_local(state, inputs, n):
        size = _size(state, axis)
        count = size // block if block is not None and size > block and size % block == 0 else 1
        if count == 1:
            return block_fn(state, inputs, n)
        split = lambda tree, a: jax.tree.map(lambda x: blocks(x, count, a), tree)
        if inputs_axis is None:
            out = jax.lax.map(lambda st: block_fn(st, inputs, n), split(state, axis))
        else:
            out = jax.lax.map(lambda a: block_fn(*a, n), (split(state, axis), split(inputs, inputs_axis)))
        state, outputs = out
        return jax.tree.map(lambda x: unblocks(x, axis), state), jax.tree.map(lambda x: unblocks(x, out_axis), outputs)

    def spec(a: int | None) -> jax.sharding.PartitionSpec:
        return jax.sharding.PartitionSpec() if a is None else jax.sharding.PartitionSpec(*[None] * a, AXIS)

    @functools.cache
    def mesh_for(devices: tuple) -> jax.sharding.Mesh:
        return jax.sharding.Mesh(np.array(devices), (AXIS,))

    def mesh_of(state) -> jax.sharding.Mesh:
        devices = batch_devices()[:max_devices]
        return mesh_for(tuple(devices[:device_count_for(_size(state, axis), devices)]))

    @functools.cache
    def compiled(n: int, mesh: jax.sharding.Mesh):
        return jax.jit(jax.shard_map(functools.partial(run_local, n=n), mesh=mesh, check_vma=check_vma,
                                     in_specs=(spec(axis), spec(inputs_axis)), out_specs=(spec(axis), spec(out_axis))))

    placed = {}  # the last inputs placed, by mesh: (inputs, placed inputs)

    def place(state, inputs):
        mesh = mesh_of(state)
        put = distributed.place if distributed.process_count() > 1 else jax.device_put
        # The same inputs chunk after chunk (a run's settings) are placed once: onto a mesh over several
        # processes a placement costs ~1.5 ms a leaf (BENCHMARKS.md, "Several processes").
        last = placed.get(mesh)
        if last is None or last[0] is not inputs:
            placed[mesh] = last = (inputs, put(inputs, jax.sharding.NamedSharding(mesh, spec(inputs_axis))))
        return put(state, jax.sharding.NamedSharding(mesh, spec(axis))), last[1]

    def run(state, inputs, n: int):
        # Placing the inputs as the program expects them keeps one compilation per shape.
        fn = compiled(int(n), mesh_of(state))
        state, outputs = fn(*place(state, inputs))
        # Several processes: the state stays spread over them; the outputs come back whole (one all-gather).
        return state, distributed.host(outputs) if distributed.process_count() > 1 else outputs

    def prepare(state, inputs, n: int) -> None:
        mesh = mesh_of(state)
        shaped = lambda tree, a: jax.tree.map(lambda x: jax.ShapeDtypeStruct(
            x.shape, x.dtype, sharding=jax.sharding.NamedSharding(mesh, spec(a))), tree)
        compiled(int(n), mesh).lower(shaped(state, axis), shaped(inputs, inputs_axis)).compile()

    return Batch(run=run, place=place, prepare=prepare)
