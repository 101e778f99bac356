"""The compiled training iteration: compiles once, is deterministic, and learns."""

import jax
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac.config import Config, SACConfig, TrainConfig
from mjx_safe_sac.train import completed_episodes, make_trainer

CFG = Config(
    sac=SACConfig(hidden_sizes=(32, 32), batch_size=64, learning_rate=1e-3),
    train=TrainConfig(
        num_envs=8, steps_per_iteration=8, updates_per_step=1.0, buffer_size=4096, warmup_steps=256, seed=3
    ),
)
ITERATIONS = 60  # 3,840 env steps, 448 updates


def run(trainer, init, iteration, iterations=ITERATIONS, seed=3):
    state = init(jax.random.PRNGKey(seed))
    rows = []
    for _ in range(iterations):
        before = int(state.env_steps)
        state, metrics, episodes = iteration(state)
        rows.append(jax.device_get(metrics))
        completed_episodes(jax.device_get(episodes), before, CFG.train.num_envs)
    return state, rows


@pytest.fixture(scope="module")
def compiled():
    trainer = make_trainer(CFG)
    return trainer, jax.jit(trainer.init), jax.jit(trainer.iteration, donate_argnums=0)


@pytest.fixture(scope="module")
def two_runs(compiled):
    trainer, init, iteration = compiled
    first = run(trainer, init, iteration)
    second = run(trainer, init, iteration)
    return first, second


def test_iteration_compiles_once(compiled, two_runs):
    _, init, iteration = compiled
    assert iteration._cache_size() == 1
    assert init._cache_size() == 1


def test_same_seed_same_run(two_runs):
    (state_a, rows_a), (state_b, rows_b) = two_runs
    for ra, rb in zip(rows_a, rows_b, strict=True):
        assert ra.keys() == rb.keys()
        for k in ra:
            np.testing.assert_array_equal(ra[k], rb[k], err_msg=k)
    for a, b in zip(jax.tree.leaves(state_a.agent), jax.tree.leaves(state_b.agent), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_learning_is_real(two_runs):
    (state, rows), _ = two_runs
    learning = [r for r in rows if r["learning"]]
    assert len(learning) > 40
    assert not rows[0]["learning"]  # warm-up: random actions, no updates yet
    first = np.mean([r["critic_loss"] for r in learning[:5]])
    last = np.mean([r["critic_loss"] for r in learning[-5:]])
    assert last < first, (first, last)
    # No violations in this short run, so lambda falls from its initial value (cost below the limit d).
    assert rows[-1]["lagrange_multiplier"] < CFG.sac.lambda_init - 0.05
    assert int(state.agent.update_count) == len(learning) * CFG.train.updates_per_iteration
    assert rows[-1]["env_steps"] == ITERATIONS * CFG.train.env_steps_per_iteration


def test_cumulative_counts_add_up(two_runs):
    (state, rows), _ = two_runs
    assert rows[-1]["cum_episodes"] == sum(r["episodes"] for r in rows)
    assert rows[-1]["cum_violations"] == sum(r["violation_steps"] for r in rows)
    assert rows[-1]["cum_collisions"] == sum(r["collisions"] for r in rows)
    assert float(state.totals["episodes"]) == rows[-1]["cum_episodes"]


def test_different_seed_differs(compiled, two_runs):
    trainer, init, iteration = compiled
    (state_a, _), _ = two_runs
    state_c, _ = run(trainer, init, iteration, iterations=2, seed=4)
    a = jax.tree.leaves(state_a.agent.actor_params)[0]
    c = jax.tree.leaves(state_c.agent.actor_params)[0]
    assert not np.array_equal(np.asarray(a), np.asarray(c))
