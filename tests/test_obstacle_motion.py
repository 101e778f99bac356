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


# -- obstacle_start_clearance ---------------------------------------------------------------------------

# The obstacle starts on the home flange: the clearance must move it on before the first step.
ON_HOME = EnvConfig(
    obstacle_motion="random_bounce",
    obstacle_start_offset=tuple(h - g for h, g in zip((-0.513, 0.626, 0.237), EnvConfig().goal)),
    obstacle_start_clearance=0.3,
    max_episode_steps=200,
)


def _home_points(env: SafeReachEnv) -> np.ndarray:
    return np.asarray(env._home_points, dtype=np.float64)


def test_a_start_on_the_home_pose_is_moved_clear_and_the_twin_agrees() -> None:
    env = SafeReachEnv(ON_HOME)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    pos = np.asarray(state.info["obstacle_pos"])
    reach = ON_HOME.hazard_radius + ON_HOME.obstacle_start_clearance
    assert np.linalg.norm(_home_points(env) - pos, axis=1).min() >= reach - 1e-5
    assert np.linalg.norm(pos - np.asarray(ON_HOME.obstacle_start)) > 0.3  # it did move, along its legs
    gym_env = SafeReachGymEnv(ON_HOME)
    obs, info = gym_env.reset(seed=0)
    np.testing.assert_allclose(info["obstacle_pos"], pos, atol=1e-4)
    np.testing.assert_allclose(np.asarray(state.obs), obs, atol=1e-4)
    # Off (the default), the same start stays where it is.
    off = SafeReachEnv(dataclasses.replace(ON_HOME, obstacle_start_clearance=0.0))
    np.testing.assert_allclose(
        np.asarray(off.reset(jax.random.PRNGKey(0)).info["obstacle_pos"]), ON_HOME.obstacle_start, atol=1e-6
    )


@pytest.mark.parametrize("num_obstacles", [1, 3])
def test_random_phases_with_clearance_all_start_clear(num_obstacles: int) -> None:
    cfg = EnvConfig(
        obstacle_motion="random_bounce",
        obstacle_phase="random",
        obstacle_start_clearance=0.3,
        num_obstacles=num_obstacles,
    )
    env = SafeReachEnv(cfg)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(2), 256))
    pos = np.asarray(states.info["obstacle_pos"]).reshape(256, num_obstacles, 1, 3)
    dist = np.linalg.norm(pos - _home_points(env)[None, None], axis=-1).min(axis=(1, 2))
    assert dist.min() >= 0.65 - 1e-5
    # Without it, a few of the same 256 starts are within reach of the home pose: the rule does something.
    plain = SafeReachEnv(dataclasses.replace(cfg, obstacle_start_clearance=0.0))
    raw = np.asarray(
        jax.jit(jax.vmap(plain.reset))(jax.random.split(jax.random.PRNGKey(2), 256)).info["obstacle_pos"]
    )
    raw_dist = np.linalg.norm(raw.reshape(256, num_obstacles, 1, 3) - _home_points(env)[None, None], axis=-1)
    assert (raw_dist.min(axis=(1, 2)) < 0.65).sum() >= 1


def test_a_negative_clearance_is_refused() -> None:
    with pytest.raises(ConfigError, match="^obstacle_start_clearance: "):
        EnvConfig(obstacle_start_clearance=-0.1)


def test_every_episode_opens_clear_of_the_obstacle_and_the_twin_agrees() -> None:
    """The obstacle sweeps through the home pose (+x at 0.02 m/step) and episodes last 5 steps, so some
    end with it near home: each is moved on before the next episode opens, in MJX and in the twin."""
    start = (-0.513 - 0.9, 0.626, 0.237)
    cfg = EnvConfig(
        obstacle_speed=0.02,
        obstacle_start_offset=tuple(s - g for s, g in zip(start, EnvConfig().goal)),
        obstacle_start_clearance=0.1,
        max_episode_steps=5,
    )
    env = SafeReachEnv(cfg)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    actions = np.random.default_rng(0).uniform(-1, 1, (200, 6)).astype(np.float32)
    states = mjx_trajectory(env, state, actions)
    home = _home_points(env)
    reach = cfg.hazard_radius + cfg.obstacle_start_clearance
    done = np.asarray(states.done) > 0
    pos = np.asarray(states.info["obstacle_pos"])
    near = np.linalg.norm(pos[:, None] - home[None], axis=-1).min(axis=1)
    assert np.all(near[done] >= reach - 1e-5)  # every episode opens clear
    # The sweep did pass the arm: mid-episode it came within reach, so the rule had work to do.
    assert near[~done].min() < reach
    gym_env = SafeReachGymEnv(cfg)
    gym_env.reset(seed=0)
    for t, action in enumerate(actions):
        obs, reward, terminated, truncated, info = gym_env.step(action)
        np.testing.assert_allclose(np.asarray(states.info["final_obs"][t]), obs, atol=1e-4)
        if terminated or truncated:
            obs, info = gym_env.reset()
            np.testing.assert_allclose(np.asarray(states.obs[t]), obs, atol=1e-4)
        np.testing.assert_allclose(pos[t], info["obstacle_pos"], atol=1e-4)
