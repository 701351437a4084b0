"""Semantics of the SA engine: Metropolis, proposals, batching, chunking, determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mjx_biped.engine import sa
from mjx_biped.engine.schedule import make_schedule, temperature
from mjx_biped.tasks.offline import objective

P = 6


def quadratic(params, task):
    return jnp.sum((params - task) ** 2)


def linear(params, task):
    return jnp.sum(params)


def settings_for(n_settings=1, t0=1.0, delta_t=1.0, temp_var=1, delta_epoch=0, limits_v=(-0.5, 0.5),
                 task=0.0, energy_target=-1.0):
    s = sa.Settings(schedule=make_schedule(t0, delta_t, temp_var, delta_epoch),
                    limits_v=jnp.asarray(limits_v, jnp.float32), target_energy=jnp.float32(energy_target),
                    task=jnp.float32(task))
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n_settings,) + x.shape), s)


def start(runner, settings, n_chains, seed=0):
    s = settings.limits_v.shape[0]
    keys = sa.chain_keys(seed, s, n_chains)
    return runner.init(keys, jnp.ones((s, n_chains, P)), settings)


@pytest.fixture(scope="module")
def quad_runner():
    return sa.make_runner(sa.make_kernel(sa.Config(P, k=20), quadratic))


def test_metropolis_table():
    u = jnp.array([0.0, 0.99, 0.5, 0.5, 0.36, 0.37, 0.0, 0.0, 0.0])
    d = jnp.array([-1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1e-6, jnp.nan, -jnp.inf])
    t = jnp.array([1.0, 1.0, 0.0, 1e9, 1.0, 1.0, 0.0, 1.0, 0.0])
    # better / equal always; T=0 never worse; exp(-1) = 0.3679 splits 0.36 | 0.37; NaN rejects.
    np.testing.assert_array_equal(np.asarray(sa.metropolis(u, d, t)),
                                  [True, True, False, True, True, False, False, False, True])


@pytest.mark.parametrize("delta,t", [(0.1, 0.1), (0.1, 0.05), (0.3, 1.0)])
def test_worse_moves_accepted_at_the_metropolis_rate(delta, t):
    """Every move of ``linear`` raises the energy by exactly ``delta``: acceptance → exp(−delta/T)."""
    runner = sa.make_runner(sa.make_kernel(sa.Config(P, k=50), linear))
    settings = settings_for(t0=t, limits_v=(delta, delta))
    state, info = runner.run(start(runner, settings, 64), settings, n_epochs=10)
    n = int(np.sum(info.worse))
    assert n == 10 * 50 * 64
    rate = np.sum(info.worse_accepted) / n
    p = np.exp(-delta / t)
    assert abs(rate - p) < 5 * np.sqrt(p * (1 - p) / n)


def test_greedy_never_accepts_worse_and_energy_never_rises(quad_runner):
    settings = settings_for(t0=0.0)
    state, info = quad_runner.run(start(quad_runner, settings, 8), settings, n_epochs=20)
    assert int(np.sum(info.worse)) > 0 and int(np.sum(info.worse_accepted)) == 0
    e = np.asarray(info.energy)[:, 0]
    assert np.all(np.diff(e, axis=0) <= 0)
    np.testing.assert_array_equal(np.asarray(state.energy), np.asarray(state.best_energy))


def test_state_energy_and_best_are_consistent(quad_runner):
    settings = settings_for(t0=5.0)
    state, info = quad_runner.run(start(quad_runner, settings, 8), settings, n_epochs=20)
    recomputed = jax.vmap(jax.vmap(quadratic, (0, None)))(state.params, jnp.zeros(1))
    np.testing.assert_allclose(np.asarray(state.energy), np.asarray(recomputed), rtol=1e-5)
    best = jax.vmap(jax.vmap(quadratic, (0, None)))(state.best_params, jnp.zeros(1))
    np.testing.assert_allclose(np.asarray(state.best_energy), np.asarray(best), rtol=1e-5)
    assert np.all(np.asarray(state.best_energy) <= np.min(np.asarray(info.energy), axis=0) + 1e-7)
    assert int(state.accepted.sum()) == int(info.accepted.sum())
    assert np.all(np.asarray(state.epoch) == 20)


def test_the_best_is_the_lowest_point_an_epoch_passed_through_to_the_bit():
    """An epoch keeps no copy of its best (``sa.best_after`` replays its moves): its best parameters are those
    a chain that copies them after every proposal keeps, bit for bit."""
    config = sa.Config(P, k=40)
    kernel = sa.make_kernel(config, quadratic)
    settings = jax.tree.map(lambda x: x[0], settings_for(t0=1.0, task=0.2))

    @jax.jit
    def both(state):
        t = temperature(state.epoch, settings.schedule) * state.t_scale
        draw = sa.draws(config, jax.random.fold_in(state.key, state.epoch), settings.limits_v, config.k)

        def copying(c, d):
            p, e, best_p, best_e = c
            e_new = jax.vmap(lambda i, s: quadratic(sa.add_at(p, i, s), settings.task))(d[0][None], d[1][None])[0]
            take = sa.metropolis(d[2], e_new - e, t)
            p, e = sa.add_at(p, d[0], jnp.where(take, d[1], 0.0)), jnp.where(take, e_new, e)
            return (p, e, jnp.where(e < best_e, p, best_p), jnp.minimum(e, best_e)), None

        start = (state.params, quadratic(state.params, settings.task), state.best_params, state.best_energy)
        return kernel.step(state, settings)[0], jax.lax.scan(copying, start, draw)[0]

    state = kernel.init(jax.random.key(5), jnp.ones(P), settings)
    moved_away = 0
    for _ in range(12):
        new, (params, e, best_p, best_e) = both(state)
        for a, b in ((new.params, params), (new.energy, e), (new.best_params, best_p), (new.best_energy, best_e)):
            np.testing.assert_array_equal(a, b)
        moved_away += bool(new.best_energy < new.energy) and not np.array_equal(new.best_params, state.best_params)
        state = new
    assert moved_away >= 2  # epochs whose best lies inside them, neither at their end nor before them


def test_one_proposal_moves_one_parameter_within_limits_v():
    runner = sa.make_runner(sa.make_kernel(sa.Config(P, k=1), quadratic))
    settings = settings_for(t0=1e9, limits_v=(0.1, 0.2))
    s0 = start(runner, settings, 16)
    s1, _ = runner.run(s0, settings, n_epochs=1)
    step = np.asarray(s1.params - s0.params)[0]
    assert np.all(np.sum(step != 0, axis=-1) == 1)
    moved = step[step != 0]
    assert np.all((moved >= 0.1 - 1e-6) & (moved <= 0.2 + 1e-6))


def test_add_at_adds_as_a_scatter_does_and_one_index_needs_no_scatter():
    x = jnp.linspace(-1.0, 1.0, 7368, dtype=jnp.float32)
    for idx, step in ((jnp.array([5]), jnp.array([0.0123], jnp.float32)), (jnp.array(7367), jnp.float32(-0.3)),
                      (jnp.array([1, 9, 4]), jnp.array([0.1, -0.2, 0.3], jnp.float32))):
        np.testing.assert_array_equal(sa.add_at(x, idx, step), x.at[idx].add(step))
    one = jax.jit(sa.add_at).lower(x, jnp.array([5]), jnp.array([0.5], jnp.float32)).as_text()
    assert "scatter" not in one and "dynamic_update_slice" in one


def test_block_proposal_moves_k_distinct_parameters():
    runner = sa.make_runner(sa.make_kernel(sa.Config(P, k=1, proposal_size=4), quadratic))
    settings = settings_for(t0=1e9, limits_v=(0.1, 0.2))
    s0 = start(runner, settings, 16)
    s1, _ = runner.run(s0, settings, n_epochs=1)
    assert np.all(np.sum(np.asarray(s1.params - s0.params)[0] != 0, axis=-1) == 4)


def test_chunking_does_not_change_the_result(quad_runner):
    settings = settings_for(t0=2.0, delta_t=0.9, temp_var=3, delta_epoch=20)
    s0 = start(quad_runner, settings, 8)
    whole, _ = quad_runner.run(s0, settings, n_epochs=50)
    chunked = s0
    for _ in range(5):
        chunked, _ = quad_runner.run(chunked, settings, n_epochs=10)
    for a, b in zip(jax.tree.leaves(jax.tree.map(np.asarray, sa_data(whole))),
                    jax.tree.leaves(jax.tree.map(np.asarray, sa_data(chunked)))):
        np.testing.assert_array_equal(a, b)


def test_blocks_and_devices_do_not_change_the_result():
    """8 chains: one vmap of all, or blocks of 2 per device, give identical chains."""
    kernel = sa.make_kernel(sa.Config(P, k=20), quadratic)
    settings = settings_for(t0=1.0)
    whole = sa.make_runner(kernel, chain_block=64)
    blocked = sa.make_runner(kernel, chain_block=2)
    a, info_a = whole.run(start(whole, settings, 8), settings, n_epochs=10)
    b, info_b = blocked.run(start(blocked, settings, 8), settings, n_epochs=10)
    for x, y in zip(jax.tree.leaves((sa_data(a), info_a)), jax.tree.leaves((sa_data(b), info_b))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert info_b.energy.shape == (10, 1, 8)


def test_blocks_do_not_change_the_offline_task(task_fns):
    """The real energy (rank-1 MLP + FK): blocks of 2 chains per device equal one vmap of all."""
    from mjx_biped.tasks.offline import training

    cfg = training.RunConfig(chains=8, k=10)
    problem = objective.make(cfg.task)
    kernel = sa.make_kernel(cfg.engine, problem.energy, problem.incremental)
    settings = cfg.settings()
    results = []
    for block in (2, 64):
        runner = sa.make_runner(kernel, chain_block=block)
        results.append(runner.run(training.init_state(cfg, runner, settings), settings, n_epochs=3))
    for x, y in zip(jax.tree.leaves((sa_data(results[0][0]), results[0][1])),
                    jax.tree.leaves((sa_data(results[1][0]), results[1][1]))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def sa_data(state):
    return state._replace(key=jax.random.key_data(state.key))


def test_deterministic_by_seed_chains_differ_and_prefix_chains_match(quad_runner):
    settings = settings_for(t0=1.0)
    a, _ = quad_runner.run(start(quad_runner, settings, 8, seed=3), settings, n_epochs=10)
    b, _ = quad_runner.run(start(quad_runner, settings, 8, seed=3), settings, n_epochs=10)
    c, _ = quad_runner.run(start(quad_runner, settings, 8, seed=4), settings, n_epochs=10)
    np.testing.assert_array_equal(np.asarray(a.params), np.asarray(b.params))
    assert not np.array_equal(np.asarray(a.params), np.asarray(c.params))
    p = np.asarray(a.params)[0]
    assert len({tuple(row) for row in p}) == 8  # independent chains differ
    small, _ = quad_runner.run(start(quad_runner, settings, 2, seed=3), settings, n_epochs=10)
    np.testing.assert_array_equal(np.asarray(small.params)[0], p[:2])


def test_settings_axis_runs_different_hyperparameters_side_by_side(quad_runner):
    """Settings × chains in one program equal each setting run on its own."""
    s2 = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), settings_for(t0=0.0), settings_for(t0=3.0))
    both, _ = quad_runner.run(start(quad_runner, s2, 4), s2, n_epochs=10)
    for i in range(2):
        alone = jax.tree.map(lambda x: x[i:i + 1], s2)
        keys = sa.chain_keys(0, 2, 4)[i:i + 1]
        one, _ = quad_runner.run(quad_runner.init(keys, jnp.ones((1, 4, P)), alone), alone, n_epochs=10)
        np.testing.assert_allclose(np.asarray(one.params)[0], np.asarray(both.params)[i], rtol=1e-6, atol=1e-6)


def test_converged_epoch_marks_the_first_epoch_under_target(quad_runner):
    settings = settings_for(t0=0.0, energy_target=3.0)
    state, info = quad_runner.run(start(quad_runner, settings, 8), settings, n_epochs=30)
    best = np.asarray(info.best_energy)[:, 0]  # [E, C]
    for c in range(8):
        hits = np.nonzero(best[:, c] <= 3.0)[0]
        want = hits[0] + 1 if len(hits) else -1
        assert int(state.converged_epoch[0, c]) == want


def test_temperature_for_acceptance_solves_on_the_sample():
    d = np.random.default_rng(0).exponential(0.01, (2, 500)) - 0.003  # some better, most worse
    t = sa.temperature_for_acceptance(d, np.array([0.8, 0.3]))
    for s, goal in enumerate((0.8, 0.3)):
        pos = d[s][d[s] > 0]
        assert abs(np.mean(np.exp(-pos / t[s])) - goal) < 1e-5
    assert t[0] > t[1] > 0
    # The closed form -mean(dE+)/ln(target) accepts more than the target (Jensen); bisection does not.
    pos = d[0][d[0] > 0]
    assert np.mean(np.exp(-pos / (-pos.mean() / np.log(0.8)))) > 0.8 + 1e-3
    np.testing.assert_array_equal(sa.temperature_for_acceptance(-np.ones((1, 5)), 0.5), [0.0])
    with pytest.raises(ValueError):
        sa.temperature_for_acceptance(d, 1.0)


@pytest.fixture(scope="module")
def offline_runner():
    """The offline task's engine at 32 chains, K = 100 (targets share its compilations)."""
    from mjx_biped.tasks.offline import training

    return training.make_engine(training.RunConfig(chains=32, k=100))[0]


@pytest.mark.parametrize("target", [0.8, 0.2])
def test_auto_t0_accepts_the_target_share_of_worse_moves_at_the_start(offline_runner, target):
    """On the offline task, the first epoch at the automatic T0 accepts ``target`` of its worse moves (± 5 points)."""
    from mjx_biped.tasks.offline import training

    cfg = training.RunConfig(chains=32, k=100, t0_acceptance=target)
    runner = offline_runner
    settings, state = training.start(cfg, runner)
    assert float(settings.schedule.t0[0]) == float(settings.schedule.t_reheat[0]) > 0
    _, info = runner.run(state, settings, n_epochs=1)
    worse = int(np.sum(info.worse))
    rate = np.sum(info.worse_accepted) / worse
    assert worse > 500 and abs(rate - target) < 0.05, (rate, worse)


def reference_chain(params, key, settings, k, b, n_epochs):
    """Algorithm 2 as a plain loop, in rounds of ``b`` proposals from the same state (the first accepted taken)."""
    t, task, params = float(settings.schedule.t0[0]), settings.task[0], jnp.asarray(params)
    e, accepted = quadratic(params, task), 0
    for epoch in range(n_epochs):
        idx, steps, u = sa.draws(sa.Config(P, k=k), jax.random.fold_in(key, epoch), settings.limits_v[0], k)
        for r in range(0, k, b):
            for j in range(r, r + b):
                new = params.at[idx[j]].add(steps[j])
                if sa.metropolis(u[j], quadratic(new, task) - e, t):
                    params, e, accepted = new, quadratic(new, task), accepted + 1
                    break
    return np.asarray(params), accepted


@pytest.mark.parametrize("b,t0", [(1, 0.3), (4, 0.3), (4, 0.0)])
def test_speculative_rounds_equal_a_plain_loop(b, t0):
    """B = 1 is the sequential chain; B = 4 takes the first accepted of each round (at T = 0: the first improvement)."""
    runner = sa.make_runner(sa.make_kernel(sa.Config(P, k=8, speculative=b), quadratic))
    settings = settings_for(t0=t0, limits_v=(-1.0, 1.0), task=0.7)  # few moves from 1 improve
    s0 = start(runner, settings, 4)
    state, _ = runner.run(s0, settings, n_epochs=3)
    for c in range(4):
        params, accepted = reference_chain(s0.params[0, c], s0.key[0, c], settings, 8, b, 3)
        np.testing.assert_allclose(np.asarray(state.params)[0, c], params, rtol=1e-6, atol=1e-6)
        assert int(state.accepted[0, c]) == accepted
    assert 0 < int(state.accepted.sum()) < 3 * 8 * 4 // b  # some rounds accept, not all


def test_adaptive_scale_settles_where_acceptance_is_the_target():
    """Every move of ``linear`` costs ΔE = v_scale · 0.1: acceptance exp(−ΔE / T) = a* at v_scale = −T ln a* / 0.1."""
    target, t = 0.5, 0.1
    runner = sa.make_runner(sa.make_kernel(sa.Config(P, k=50, adapt_acceptance=target), linear))
    settings = settings_for(t0=t, limits_v=(0.1, 0.1))
    state, info = runner.run(start(runner, settings, 16), settings, n_epochs=60)
    want = -t * np.log(target) / 0.1
    assert abs(np.log(np.median(np.asarray(state.v_scale)) / want)) < 0.15
    assert abs(np.mean(np.asarray(info.accepted)[-20:]) / 50 - target) < 0.05


def rosenbrock(params, task):
    return jnp.sum(100.0 * (params[1:] - params[:-1] ** 2) ** 2 + (1.0 - params[:-1]) ** 2) + 0.0 * task


def test_descend_keeps_the_lowest_point_and_lbfgs_polish_goes_lower_than_adam():
    """``descend`` returns the lowest point it saw (Adam at a large rate overshoots: the last is not the best);
    L-BFGS after the polish's Adam steps reaches Rosenbrock's minimum (1, …, 1), Adam alone does not."""
    square = lambda p: jnp.sum(p ** 2)  # Adam at rate 1 from 1 lands on ~0 at its first step, then leaves it
    p, e = sa.descend(square, jnp.ones(P), 10, optax.adam(1.0))
    opt, last = optax.adam(1.0), jnp.ones(P)
    moments = opt.init(last)
    for _ in range(10):
        updates, moments = opt.update(jax.grad(square)(last), moments)
        last = last + updates
    assert float(e) < 1e-9 and np.all(np.abs(np.asarray(p)) < 1e-4) and float(square(last)) > 0.1
    f = lambda p: rosenbrock(p, 0.0)
    settings = settings_for(task=0.0)
    state = start(sa.make_runner(sa.make_kernel(sa.Config(P, k=4), rosenbrock)), settings, 2)
    far = jnp.broadcast_to(jnp.linspace(-1.0, 0.5, P), state.best_params.shape)  # Rosenbrock's minimum is 1
    state = state._replace(best_params=far, best_energy=jax.vmap(jax.vmap(f))(far))
    adam_only = sa.make_polish(rosenbrock, 100, 0.01)(state, settings)
    both = sa.make_polish(rosenbrock, 100, 0.01, lbfgs_steps=100)(state, settings)
    assert np.all(np.asarray(both.best_energy) < 1e-6) and np.all(np.asarray(adam_only.best_energy) > 1e-3)
    np.testing.assert_allclose(np.asarray(both.best_params), 1.0, atol=1e-2)
    np.testing.assert_array_equal(np.asarray(both.params), np.asarray(both.best_params))  # the chains moved there
