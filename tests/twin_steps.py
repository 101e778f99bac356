"""Shared by the MJX-vs-twin tests: roll the MJX env over a fixed action sequence, then check the twin's
step against it, one step at a time (the comparisons every variant's cross-check makes)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_safe_sac.envs.env import SafeReachEnv, State


def mjx_trajectory(env: SafeReachEnv, state: State, actions: np.ndarray) -> State:
    """The states after each of ``actions`` (leaves with a leading step axis), as one compiled scan."""

    def body(s: State, a: jax.Array) -> tuple[State, State]:
        s = env.step(s, a)
        return s, s

    return jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, jnp.asarray(actions))[1]


def assert_twin_step(states: State, t: int, twin_step: tuple, velocity: bool = True) -> dict[str, Any]:
    """The twin's ``step`` output equals MJX step ``t``: obstacle (and its velocity), observation, reward,
    true cost, the observed cost when there is one, and the episode's end. Returns the twin's info."""
    obs, reward, terminated, truncated, info = twin_step
    where = f"step {t}"
    np.testing.assert_allclose(
        np.asarray(states.info["obstacle_pos"][t]), info["obstacle_pos"], atol=1e-4, err_msg=where
    )
    if velocity:
        np.testing.assert_allclose(
            np.asarray(states.info["obstacle_vel"][t]), info["obstacle_vel"], atol=1e-6, err_msg=where
        )
    np.testing.assert_allclose(np.asarray(states.info["final_obs"][t]), obs, atol=1e-4, err_msg=where)
    assert float(states.reward[t]) == pytest.approx(reward, abs=1e-5), where
    assert float(states.cost[t]) == info["cost"], where
    if "observed_cost" in states.info:
        assert float(states.info["observed_cost"][t]) == info["observed_cost"], where
    assert bool(states.done[t]) == (terminated or truncated), where
    return info
