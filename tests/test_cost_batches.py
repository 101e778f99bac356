"""Cost-balanced batches (``--cost-batch-fraction``): the sampler's rows, lambda on the uniform rows only,
bad settings refused, and a real trainer run with them."""

import dataclasses

import costly_start
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.agents.losses import init_agent, make_update
from mjx_safe_sac.config import ConfigError, SACConfig
from mjx_safe_sac.training import replay

OBS, ACT = 8, 6


def ravel(params) -> np.ndarray:
    return np.asarray(ravel_pytree(params)[0])


COST_SLOTS = np.array([3, 170, 171, 402, 555, 777, 901, 998, 1333, 1999])


def buffer_with_costs(size: int = 2000, per_link: bool = False) -> replay.ReplayBuffer:
    """A full buffer whose obs[:, 0] is the slot number and whose cost is 1 at COST_SLOTS only."""
    buffer = replay.init_buffer(size, OBS, ACT, (6,) if per_link else ())
    cost = np.zeros((size, 6) if per_link else size, np.float32)
    if per_link:  # one link each, a different one per slot: any link's cost counts
        cost[COST_SLOTS, np.arange(len(COST_SLOTS)) % 6] = 1.0
    else:
        cost[COST_SLOTS] = 1.0
    obs = np.zeros((size, OBS), np.float32)
    obs[:, 0] = np.arange(size)
    batch = replay.Transition(
        obs=obs,
        action=np.zeros((size, ACT), np.float32),
        reward=np.zeros(size, np.float32),
        cost=cost,
        next_obs=obs,
        terminal=np.zeros(size, np.float32),
    )
    return replay.insert(buffer, jax.tree.map(jnp.asarray, batch))


@pytest.mark.parametrize("per_link", [False, True])
def test_cost_rows_are_cost_transitions_drawn_uniformly(per_link):
    buffer = buffer_with_costs(per_link=per_link)
    sample = jax.jit(replay.sample_cost_balanced, static_argnums=(2, 3, 4))
    counts = np.zeros(len(COST_SLOTS))
    uniform_cost_rows = 0
    for i in range(200):
        batch = sample(buffer, jax.random.PRNGKey(i), 64, 16, 8192)
        slots = np.asarray(batch.obs[:, 0]).astype(int)
        cost = np.asarray(batch.cost).reshape(64, -1).max(-1)
        np.testing.assert_array_equal(cost, np.isin(slots, COST_SLOTS))  # rows are whole transitions
        # 8,192 draws hold ~41 of the 10 cost slots' transitions: the 16 cost rows are all found.
        assert cost[48:].all()
        counts += np.bincount(np.searchsorted(COST_SLOTS, slots[48:]), minlength=len(COST_SLOTS))
        uniform_cost_rows += cost[:48].sum()
    # Each cost transition about equally often (3,200 draws, 320 expected each; 5 sigma is ~90).
    assert counts.min() > 230 and counts.max() < 410, counts
    # The first rows stay uniform: 9,600 rows at a cost rate of 0.5% (48 expected).
    assert 15 < uniform_cost_rows < 95


def test_cost_rows_fall_back_to_uniform_without_costs():
    buffer = replay.init_buffer(500, OBS, ACT)
    obs = np.tile(np.arange(500, dtype=np.float32)[:, None], (1, OBS))
    zeros = np.zeros(500, np.float32)
    data = replay.Transition(obs, np.zeros((500, ACT), np.float32), zeros, zeros, obs, zeros)
    buffer = replay.insert(buffer, jax.tree.map(jnp.asarray, data))
    batch = replay.sample_cost_balanced(buffer, jax.random.PRNGKey(0), 32, 8, 256)
    slots = np.asarray(batch.obs[:, 0])
    assert batch.reward.shape == (32,) and ((slots >= 0) & (slots < 500)).all()
    assert len(np.unique(slots[24:])) == 8  # distinct candidates, not one slot repeated


def test_lambda_steps_on_the_uniform_rows_only():
    """With a quarter of the batch as cost rows, lambda moves exactly as with uniform batches made of the
    first three quarters: the same step from the same uniform rows, whatever the cost rows hold."""
    base = SACConfig(hidden_sizes=(16, 16), lambda_update_every=1, lambda_init=0.5, cost_limit=0.1)
    balanced = dataclasses.replace(base, cost_batch_fraction=0.25)
    rng = np.random.default_rng(0)
    n = 32
    batch = replay.Transition(
        obs=rng.normal(size=(n, OBS)).astype(np.float32),
        action=rng.uniform(-1, 1, size=(n, ACT)).astype(np.float32),
        reward=rng.normal(size=n).astype(np.float32),
        cost=np.r_[np.zeros(20), np.ones(4), np.ones(8)].astype(np.float32),  # 4/24 uniform rows, 8 cost rows
        next_obs=rng.normal(size=(n, OBS)).astype(np.float32),
        terminal=np.zeros(n, np.float32),
    )
    batch = jax.tree.map(jnp.asarray, batch)
    key = jax.random.PRNGKey(3)
    agent = init_agent(base, OBS, ACT, jax.random.PRNGKey(1))
    after_balanced, _ = make_update(balanced, ACT)(agent, batch, key)
    uniform_part = jax.tree.map(lambda x: x[:24], batch)
    after_uniform, _ = make_update(base, ACT)(agent, uniform_part, key)
    np.testing.assert_allclose(
        after_balanced.lagrange_multiplier, after_uniform.lagrange_multiplier, rtol=1e-6
    )
    # ... and lambda rises: the uniform rows' cost rate (4/24) is above d = 0.1.
    assert float(after_balanced.lagrange_multiplier) > float(agent.lagrange_multiplier)
    # The networks did see the whole batch: their step differs from the uniform rows' alone.
    a, b = (ravel(agent.critic_params) for agent in (after_balanced, after_uniform))
    assert np.abs(a - b).max() > 1e-7


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"cost_batch_fraction": 1.0}, "cost_batch_fraction"),
        ({"cost_batch_fraction": -0.1}, "cost_batch_fraction"),
        ({"cost_batch_fraction": 0.5, "cost_batch_candidates": 100}, "cost_batch_candidates"),
        ({"cost_batch_candidates": 0}, "cost_batch_candidates"),
    ],
)
def test_bad_cost_batch_settings_are_refused(changes, field):
    with pytest.raises(ConfigError, match=field):
        SACConfig(**changes)


def test_the_trainer_draws_cost_balanced_batches():
    """Through the real trainer, with a still obstacle beside the home flange (costs from the start): the
    setting reaches the loop (the same seed learns other parameters than with uniform batches), every
    leaf stays finite, and lambda rises on the uniform rows' cost rate as it does with uniform batches."""
    runs = {}
    for fraction in (0.0, 0.25):
        sac = SACConfig(hidden_sizes=(16, 16), batch_size=64, lambda_init=0.0, cost_batch_fraction=fraction,
                        cost_batch_candidates=1024)  # fmt: skip
        _, state, metrics = costly_start.run(sac)
        assert float(metrics["learning"]) == 1.0
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.agent))
        runs[fraction] = state.agent
    assert float(jnp.mean(state.buffer.data.cost[:256] > 0)) > 0.1  # the costs were there
    for agent in runs.values():
        assert float(agent.lagrange_multiplier) > 0.0
    a, b = (ravel(runs[f].actor_params) for f in (0.0, 0.25))
    assert np.abs(a - b).max() > 1e-7
