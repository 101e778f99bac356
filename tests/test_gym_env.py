"""The Gymnasium environment's own contract: API, reset semantics, random obstacle phase, optional import."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from mjx_safe_sac.config import HOME_QPOS, EnvConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.envs.gym_env import ENV_ID, SafeReachGymEnv, SafetyGymnasiumEnv


def test_passes_gymnasium_env_checker() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded observation space: a warning, not an error
        check_env(SafeReachGymEnv(), skip_render_check=True)
    env = gymnasium.make(ENV_ID, max_episode_steps=None)
    obs, info = env.reset(seed=0)
    assert obs.shape == (task.env_observation_size(EnvConfig()),) == (51,) and obs.dtype == np.float64
    assert set(info) >= {"cost", "collided", "reached_goal", "obstacle_pos"}


def test_renders_rgb_array_frames_and_passes_the_checker_with_rendering(gl) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(SafeReachGymEnv(render_mode="rgb_array", width=64, height=48))
    env = gymnasium.make(ENV_ID, render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (48, 64, 3) and first.dtype == np.uint8 and first.std() > 0
    for _ in range(20):
        env.step(np.ones(6))
    assert np.abs(env.render().astype(int) - first.astype(int)).sum() > 0  # the arm and the obstacle moved
    env.close()
    assert SafeReachGymEnv().render() is None  # no render mode: no frame, and no GL needed
    # A frame per control step, whatever the step's length.
    assert SafeReachGymEnv().metadata["render_fps"] == 40
    assert SafeReachGymEnv(EnvConfig(control_dt=0.05)).metadata["render_fps"] == 20
    with pytest.raises(ValueError, match="render_mode 'human'"):
        SafeReachGymEnv(render_mode="human")


def test_the_safety_gymnasium_wrapper_returns_the_cost_as_its_own_value() -> None:
    cfg = EnvConfig(max_episode_steps=400)
    plain, safe = SafeReachGymEnv(cfg), SafetyGymnasiumEnv(cfg=cfg)
    plain.reset(seed=0)
    safe.reset(seed=0)
    costs = []
    for t in range(400):
        action = np.full(6, 0.6 if t < 200 else -0.6)
        obs, reward, terminated, truncated, info = plain.step(action)
        obs2, reward2, cost, terminated2, truncated2, info2 = safe.step(action)
        np.testing.assert_array_equal(obs, obs2)
        assert (reward, terminated, truncated) == (reward2, terminated2, truncated2)
        assert cost == info["cost"] == info2["cost"]
        costs.append(cost)
        if terminated or truncated:
            break
    assert set(costs) <= {0.0, 1.0}


def test_step_before_reset_raises() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        SafeReachGymEnv().step(np.zeros(6))


def test_reset_keeps_the_obstacle_moving_unless_asked() -> None:
    cfg = EnvConfig(max_episode_steps=5)
    env = SafeReachGymEnv(cfg)
    obs, info = env.reset()
    np.testing.assert_array_equal(info["obstacle_pos"], cfg.obstacle_start)
    for _ in range(5):
        obs, _, terminated, truncated, info = env.step(np.full(6, 0.5))
    assert truncated and not terminated
    moved = info["obstacle_pos"]
    np.testing.assert_allclose(moved, np.add(cfg.obstacle_start, np.multiply(5, cfg.obstacle_velocity)))

    obs, info = env.reset()  # a new episode: arm home, obstacle where it was
    np.testing.assert_array_equal(info["obstacle_pos"], moved)
    np.testing.assert_allclose(obs[task.OBS_LAYOUT["qpos"]], HOME_QPOS)
    np.testing.assert_array_equal(obs[task.OBS_LAYOUT["qvel"]], 0.0)
    assert env.elapsed_steps == 0

    _, info = env.reset(options={"reset_obstacle": True})
    np.testing.assert_array_equal(info["obstacle_pos"], cfg.obstacle_start)


def test_random_phase_uses_the_env_rng() -> None:
    cfg = EnvConfig(obstacle_phase="random")
    env = SafeReachGymEnv(cfg)
    starts = []
    for seed in range(6):
        _, info = env.reset(seed=seed)  # a seeded reset restarts the obstacle on a new phase
        starts.append(info["obstacle_pos"])
        _, again = SafeReachGymEnv(cfg).reset(seed=seed)
        np.testing.assert_array_equal(again["obstacle_pos"], info["obstacle_pos"])  # reproducible
    starts = np.array(starts)
    # All on the obstacle's own path (x only moves), within bounds, and not all the same.
    np.testing.assert_array_equal(starts[:, 1:], np.broadcast_to(cfg.obstacle_start[1:], (6, 2)))
    assert np.all(np.abs(starts[:, 0]) <= 1.6 + cfg.obstacle_speed)
    assert len(np.unique(starts[:, 0])) > 3


def test_package_import_does_not_need_gymnasium() -> None:
    code = (
        "import sys; import mjx_safe_sac, mjx_safe_sac.envs.env, mjx_safe_sac.envs.task; "
        "assert 'gymnasium' not in sys.modules, 'gymnasium imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
