"""The Brax adapter: its rollouts are our env's, step for step, and Brax's own SAC trains on it.

Skipped without the optional extra (``pip install -e ".[brax]"``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("brax")

from mjx_safe_sac.config import EnvConfig  # noqa: E402
from mjx_safe_sac.envs import brax_env  # noqa: E402
from mjx_safe_sac.envs import env as safe_env  # noqa: E402

NUM_ENVS, STEPS = 8, 120


@pytest.fixture(scope="module")
def rollouts():
    # Short episodes, and the obstacle starting on the arm's home pose and moving off it, so the rollout
    # crosses collisions (terminal resets), then truncations.
    home_ee, goal = np.array([-0.513, 0.626, 0.237]), np.array(EnvConfig().goal)
    cfg = dataclasses.replace(
        EnvConfig(), max_episode_steps=40, obstacle_start_offset=tuple(float(v) for v in home_ee - goal)
    )
    ours = safe_env.SafeReachEnv(cfg)
    brax = brax_env.wrap_for_training(brax_env.SafeReachBraxEnv(cfg))
    keys = jax.random.split(jax.random.PRNGKey(3), NUM_ENVS)
    actions = jax.random.uniform(jax.random.PRNGKey(4), (STEPS, NUM_ENVS, 6), minval=-1.0, maxval=1.0)

    def unroll(step, state):
        def body(s, a):
            s = step(s, a)
            return s, s

        return jax.lax.scan(body, state, actions)[1]

    ours_traj = jax.jit(lambda k: unroll(jax.vmap(ours.step), jax.vmap(ours.reset)(k)))(keys)
    brax_traj = jax.jit(lambda k: unroll(brax.step, brax.reset(k)))(keys)
    return ours_traj, brax_traj


def test_rollouts_equal_ours(rollouts):
    ours, brax = rollouts
    np.testing.assert_array_equal(brax.obs, ours.obs)
    np.testing.assert_array_equal(brax.reward, ours.reward)
    np.testing.assert_array_equal(brax.done, ours.done)
    np.testing.assert_array_equal(brax.metrics["cost"], ours.cost)
    np.testing.assert_array_equal(brax.metrics["collided"], ours.metrics["collided"])
    np.testing.assert_array_equal(brax.pipeline_state.qpos, ours.data.qpos)
    np.testing.assert_array_equal(brax.info["truncation"], ours.info["truncated"].astype(np.float32))
    np.testing.assert_array_equal(brax.info["steps"], ours.metrics["episode_length"])
    np.testing.assert_array_equal(brax.info["task"]["obstacle_pos"], ours.info["obstacle_pos"])


def test_rollout_exercises_resets(rollouts):
    ours, _ = rollouts
    # Otherwise the equality above would say nothing about the auto-reset path.
    assert float(ours.info["truncated"].sum()) > 0
    assert float(ours.done.sum()) > float(ours.info["truncated"].sum())
    assert float(ours.cost.sum()) > 0


def test_wrapper_rejects_unsupported_options():
    env = brax_env.SafeReachBraxEnv()
    with pytest.raises(ValueError, match="action_repeat"):
        brax_env.wrap_for_training(env, action_repeat=2)
    with pytest.raises(ValueError, match="randomization"):
        brax_env.wrap_for_training(env, randomization_fn=lambda sys: (sys, None))


def test_brax_sac_trains_on_it():
    from brax.training.agents.sac import train as brax_sac

    progress = []
    _, params, metrics = brax_sac.train(
        environment=brax_env.SafeReachBraxEnv(),
        num_timesteps=2048,
        episode_length=50,
        wrap_env_fn=brax_env.wrap_for_training,
        num_envs=16,
        num_eval_envs=4,
        batch_size=32,
        min_replay_size=256,
        max_replay_size=4096,
        num_evals=2,
        progress_fn=lambda step, m: progress.append((step, m)),
        seed=0,
    )
    assert progress[-1][0] >= 2048
    assert np.isfinite(float(metrics["eval/episode_reward"]))
    # Our cost reaches Brax's evaluator as an episode metric.
    assert "eval/episode_cost" in metrics
    leaves = jax.tree.leaves(params)
    assert leaves and all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
