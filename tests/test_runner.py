"""The one batch runner: blocks and devices move data only, for each axis layout in use."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_biped.engine import runner


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_unblocks_inverts_blocks(axis):
    shape = {0: (12, 6, 4), 1: (2, 12, 3), 2: (6, 4, 12)}[axis]
    x = jnp.arange(np.prod(shape)).reshape(shape)
    b = runner.blocks(x, 3, axis)
    assert b.shape[0] == 3 and b.shape[axis + 1] == x.shape[axis] // 3
    np.testing.assert_array_equal(runner.unblocks(b, axis), x)


def _block_fn(state, inputs, n):
    """A member's state moves by its own input: x ← x·a + b, n times; outputs stacked over steps."""
    a, b = inputs

    def step(x, _):
        x = x * a + b
        return x, x.sum(-1)

    return jax.lax.scan(step, state, None, length=n)


@pytest.mark.parametrize("block", [None, 2, 4, 16])
def test_per_member_inputs_any_block_size(block):
    """Robots' layout: state [R, D], inputs [R]; the same as the unbatched program."""
    r = 8
    state = jnp.linspace(0.0, 1.0, r * 3).reshape(r, 3)
    inputs = (jnp.linspace(0.5, 1.0, r)[:, None], jnp.linspace(-1.0, 1.0, r)[:, None])
    out, rec = runner.make_batch(_block_fn, axis=0, inputs_axis=0, block=block).run(state, inputs, 5)
    want, want_rec = _block_fn(state, inputs, 5)
    np.testing.assert_array_equal(out, want)
    np.testing.assert_array_equal(rec, want_rec)
    assert rec.shape == (5, r)


@pytest.mark.parametrize("block", [None, 2])
def test_replicated_inputs_on_the_second_axis(block):
    """The engine's layout: state [S, C, D], inputs [S] seen by every block of chains."""
    state = jnp.linspace(0.0, 1.0, 2 * 8 * 3).reshape(2, 8, 3)
    inputs = (jnp.array([0.5, 0.9])[:, None, None], jnp.array([1.0, -1.0])[:, None, None])
    out, rec = runner.make_batch(_block_fn, axis=1, block=block).run(state, inputs, 4)
    want, want_rec = _block_fn(state, inputs, 4)
    np.testing.assert_array_equal(out, want)
    np.testing.assert_array_equal(rec, want_rec)
    assert rec.shape == (4, 2, 8)


def test_device_count_divides_the_batch():
    devices = list(range(4))
    assert [runner.device_count_for(n, devices) for n in (1, 2, 3, 4, 6, 7, 8)] == [1, 2, 3, 4, 3, 1, 4]
