"""The temperature schedule: cooling every TempVar epochs, reheat every DeltaEpoch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_biped.engine.schedule import make_schedule, temperature


def test_paper_schedule_against_a_hand_table():
    s = make_schedule(1000.0, 0.85, 5, 100)
    table = {0: 1000.0, 4: 1000.0, 5: 850.0, 9: 850.0, 10: 722.5, 99: 1000 * 0.85 ** 19,
             100: 1000.0, 104: 1000.0, 105: 850.0, 250: 1000 * 0.85 ** 10}
    for epoch, t in table.items():
        assert float(temperature(jnp.int32(epoch), s)) == pytest.approx(t, rel=1e-5), epoch


def test_reheat_to_a_configured_temperature_and_never():
    s = make_schedule(100.0, 0.5, 1, 4, t_reheat=10.0)
    got = [float(temperature(e, s)) for e in range(10)]
    np.testing.assert_allclose(got, [100, 50, 25, 12.5, 10, 5, 2.5, 1.25, 10, 5], rtol=1e-6)
    never = make_schedule(100.0, 0.5, 1, 0)
    assert float(temperature(40, never)) == pytest.approx(100 * 0.5 ** 40, rel=1e-5)


def test_greedy_is_zero_and_schedule_vmaps_over_settings():
    s = jax.tree.map(lambda *x: jnp.stack(x), make_schedule(0.0), make_schedule(1000.0, 0.9, 2, 10))
    t = jax.vmap(temperature, in_axes=(None, 0))(jnp.int32(3), s)
    np.testing.assert_allclose(np.asarray(t), [0.0, 900.0], rtol=1e-6)
