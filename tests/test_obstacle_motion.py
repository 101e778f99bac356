"""The ``orbit`` obstacle motion: the incremental rotation against the circle's closed form, the MJX env
against the MuJoCo-C twin on it, its random phases, and its bad settings."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from twin_steps import assert_twin_step, mjx_trajectory

from mjx_safe_sac.config import ConfigError, EnvConfig
from mjx_safe_sac.envs import geometry, task
from mjx_safe_sac.envs.env import SafeReachEnv
from mjx_safe_sac.envs.gym_env import SafeReachGymEnv

ORBIT = EnvConfig(obstacle_motion="orbit", orbit_radius=0.3, max_episode_steps=200)


def closed_form(cfg: EnvConfig, k: np.ndarray) -> np.ndarray:
    """Where the circle puts the centre after k steps, from the angle alone (no accumulation)."""
    angle = k * cfg.orbit_angle_per_step
    cx, cy, cz = cfg.orbit_centre
    return np.stack(
        [
            cx + cfg.orbit_radius * np.cos(angle),
            cy + cfg.orbit_radius * np.sin(angle),
            np.full_like(angle, cz),
        ],
        axis=-1,
    )


def test_the_rotation_stays_on_the_circle_and_matches_its_closed_form() -> None:
    period = task.obstacle_phase_steps(ORBIT)
    assert period == int(np.ceil(2 * np.pi * 0.3 / ORBIT.obstacle_speed))  # 236 steps at 0.008 m/step
    pos, vel = np.asarray(ORBIT.obstacle_start, dtype=np.float64), np.zeros(3)
    track = []
    for _ in range(3 * period):
        pos, vel = geometry.orbit(pos, np.asarray(ORBIT.orbit_centre), ORBIT.orbit_angle_per_step, np)
        track.append(pos)
    track = np.asarray(track)
    np.testing.assert_allclose(track, closed_form(ORBIT, np.arange(1, 3 * period + 1)), atol=1e-9)
    radius = np.linalg.norm(track[:, :2] - np.asarray(ORBIT.orbit_centre)[:2], axis=1)
    np.testing.assert_allclose(radius, 0.3, atol=1e-12)
    assert np.linalg.norm(vel) == pytest.approx(2 * 0.3 * np.sin(ORBIT.orbit_angle_per_step / 2), rel=1e-9)


WIDE = dataclasses.replace(ORBIT, hazard_radius=0.8)


@pytest.fixture(scope="module")
def mjx_env() -> SafeReachEnv:
    return SafeReachEnv(WIDE)


def test_the_mjx_env_and_its_mujoco_c_twin_agree_on_an_orbit(mjx_env: SafeReachEnv) -> None:
    """300 steps of the same random actions: obstacle, observation, reward, cost and episode ends agree,
    and the obstacle follows the circle's closed form (float32 in MJX, float64 in the twin). The hazard
    shell is widened so that the circle's passes over the arm make cost."""
    gym_env = SafeReachGymEnv(WIDE)
    obs, _ = gym_env.reset(seed=0)
    state = jax.jit(mjx_env.reset)(jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(state.obs), obs, atol=1e-5)
    actions = np.random.default_rng(0).uniform(-1, 1, (300, 6)).astype(np.float32)
    states = mjx_trajectory(mjx_env, state, actions)
    costs = 0.0
    for t, action in enumerate(actions):
        step = gym_env.step(action)
        _, _, terminated, truncated, info = step
        np.testing.assert_allclose(info["obstacle_pos"], closed_form(WIDE, np.asarray(t + 1)), atol=1e-9)
        assert_twin_step(states, t, step, velocity=False)
        costs += info["cost"]
        if terminated or truncated:
            gym_env.reset()
    assert 0 < costs < 300  # cost on some steps, not all: both sides of the indicator were compared


def test_random_phases_start_on_the_circle() -> None:
    cfg = dataclasses.replace(ORBIT, obstacle_phase="random")
    env = SafeReachEnv(cfg)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 64))
    pos = np.asarray(states.info["obstacle_pos"])
    centre = np.asarray(cfg.orbit_centre)
    np.testing.assert_allclose(np.linalg.norm(pos[:, :2] - centre[:2], axis=1), 0.3, atol=1e-5)
    np.testing.assert_allclose(pos[:, 2], centre[2], atol=1e-6)
    angles = np.arctan2(pos[:, 1] - centre[1], pos[:, 0] - centre[0])
    assert np.ptp(angles) > np.pi  # spread round the circle, not all at the start


def test_bounce_stays_the_default_and_ignores_the_orbit_settings() -> None:
    cfg = EnvConfig()
    assert cfg.obstacle_motion == "bounce"
    assert EnvConfig(orbit_radius=0.9).obstacle_start == cfg.obstacle_start
    pos, vel = np.asarray(cfg.obstacle_start), np.asarray(cfg.obstacle_velocity)
    low, high = np.asarray(cfg.obstacle_low), np.asarray(cfg.obstacle_high)
    for _ in range(500):  # long enough to pass a wall: the reflecting bounce, step for step
        want = geometry.bounce(pos, vel, low, high, np)
        pos, vel = task.move_obstacle(cfg, pos, vel, low, high, np)
        np.testing.assert_array_equal(pos, want[0])
        np.testing.assert_array_equal(vel, want[1])
    assert vel[0] < 0  # it did bounce off x = 1.6


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"obstacle_motion": "zigzag"}, "obstacle_motion"), ({"orbit_radius": 0.0}, "orbit_radius"),
     ({"obstacle_motion": "orbit", "obstacle_speed": 0.0}, "obstacle_speed")],
)  # fmt: skip
def test_bad_motion_settings_name_their_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"^{field}: "):
        EnvConfig(**kwargs)
