"""The obstacles' velocity in the observation (``observe_obstacle_velocity``, an extension of the paper's
observation) and the ``figure_eight`` motion: the path against its geometry, the MJX env against the
MuJoCo-C twin on both, the observation's layout, the generalisation adapter with velocities, bad settings."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from twin_steps import assert_twin_step, mjx_trajectory

from mjx_safe_sac.config import Config, ConfigError, EnvConfig, SACConfig
from mjx_safe_sac.envs import geometry, task
from mjx_safe_sac.envs.env import SafeReachEnv
from mjx_safe_sac.envs.gym_env import SafeReachGymEnv
from mjx_safe_sac.evaluation.generalisation import FAR_CENTRE, adapt_observation

EIGHT = EnvConfig(obstacle_motion="figure_eight", max_episode_steps=200)


def eight_track(cfg: EnvConfig, steps: int) -> np.ndarray:
    pos = np.asarray(cfg.obstacle_start, dtype=np.float64)
    vel = task.path_velocity(cfg, pos, np)
    track = [pos]
    for _ in range(steps):
        pos, vel = task.move_obstacle(cfg, pos, vel, None, None, np)
        track.append(pos)
    return np.asarray(track)


def test_the_figure_eight_keeps_to_its_two_circles_at_constant_speed() -> None:
    period = task.obstacle_phase_steps(EIGHT)
    assert period == int(np.ceil(4 * np.pi * EIGHT.orbit_radius / EIGHT.obstacle_speed))  # 472 steps
    track = eight_track(EIGHT, 3 * period)
    offset = track - np.asarray(EIGHT.orbit_centre)
    r = EIGHT.orbit_radius
    east = np.linalg.norm(offset - [r, 0, 0], axis=1)
    west = np.linalg.norm(offset + [r, 0, 0], axis=1)
    # Every position on the circle of its own side; the plane is the orbit's.
    on_side = np.where(offset[:, 0] >= 0, east, west)
    np.testing.assert_allclose(on_side, r, atol=1e-9)
    np.testing.assert_allclose(offset[:, 2], 0.0, atol=1e-12)
    # Constant speed, within the chord's rounding of the mirrored steps at the crossing.
    speed = np.linalg.norm(np.diff(track, axis=0), axis=1)
    np.testing.assert_allclose(speed, EIGHT.obstacle_speed, rtol=1e-3)
    # Both circles, each whole: the far points of both, and about half the time on each side.
    assert offset[:, 0].max() == pytest.approx(2 * r, abs=1e-4)
    assert offset[:, 0].min() == pytest.approx(-2 * r, abs=1e-4)
    assert 0.45 < np.mean(offset[:, 0] >= 0) < 0.55
    # One period brings it back to the crossing (within one step, the period being rounded up).
    assert np.linalg.norm(track[period] - track[0]) <= EIGHT.obstacle_speed * 1.01
    # The start's velocity is the path's, not obstacle_direction's (+x): -y through the crossing.
    vel0 = task.path_velocity(EIGHT, np.asarray(EIGHT.obstacle_start), np)
    assert vel0[1] < -0.99 * EIGHT.obstacle_speed and abs(vel0[0]) < 0.05 * EIGHT.obstacle_speed


def test_the_figure_eight_matches_between_numpy_and_jax() -> None:
    centre = np.asarray(EIGHT.orbit_centre)
    pos = np.asarray(EIGHT.orbit_centre, dtype=np.float32)
    p_np, p_jx = pos.astype(np.float64), jax.numpy.asarray(pos)
    step = jax.jit(lambda p: geometry.figure_eight(p, centre, 0.3, EIGHT.orbit_angle_per_step)[0])
    for _ in range(600):
        p_np, _ = geometry.figure_eight(p_np, centre, 0.3, EIGHT.orbit_angle_per_step, np)
        p_jx = step(p_jx)
    np.testing.assert_allclose(np.asarray(p_jx), p_np, atol=1e-4)


WIDE = dataclasses.replace(EIGHT, hazard_radius=0.8, observe_obstacle_velocity=True)


@pytest.mark.parametrize(
    "cfg",
    [
        WIDE,
        dataclasses.replace(
            WIDE, obstacle_motion="random_bounce", obstacle_speed_range=(0.004, 0.012), hazard_radius=1.2
        ),
        dataclasses.replace(WIDE, obstacle_motion="random_bounce", num_obstacles=2, hazard_radius=1.2),
    ],
    ids=["figure_eight", "random_bounce", "random_bounce_2"],
)
def test_the_mjx_env_and_its_twin_agree_with_velocities(cfg: EnvConfig) -> None:
    """300 steps of the same random actions, velocity observation on: obstacle, observation (its velocity
    tail included), reward, cost and episode ends agree (float32 MJX against the float64 twin)."""
    env = SafeReachEnv(cfg)
    gym_env = SafeReachGymEnv(cfg)
    obs, _ = gym_env.reset(seed=0)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert obs.shape == (env.observation_size,) == (task.env_observation_size(cfg),)
    np.testing.assert_allclose(np.asarray(state.obs), obs, atol=1e-4)  # float32 distances of ~2 m
    actions = np.random.default_rng(0).uniform(-1, 1, (300, 6)).astype(np.float32)
    states = mjx_trajectory(env, state, actions)
    costs = 0.0
    for t, action in enumerate(actions):
        step = gym_env.step(action)
        info = assert_twin_step(states, t, step, velocity=cfg.obstacle_motion == "random_bounce")
        costs += info["cost"]
        if step[2] or step[3]:
            gym_env.reset()
    assert 0 < costs < 300
    # The tail is each obstacle's velocity, in m/s, where velocity_slice says.
    k = cfg.num_obstacles
    vel = np.asarray(states.info["obstacle_vel"]).reshape(300, k, 3)
    for j in range(k):
        got = np.asarray(states.info["final_obs"])[:, task.velocity_slice(k, j)]
        np.testing.assert_allclose(got, vel[:, j] / cfg.control_dt, rtol=1e-6)


def test_the_observation_grows_by_three_per_obstacle_at_its_end() -> None:
    assert task.observation_size(1) == 48 and task.observation_size(1, velocity=True) == 51
    assert task.observation_size(2, velocity=True) == 48 + 15 + 6
    assert task.velocity_slice(2, 1) == slice(66, 69)
    with pytest.raises(ValueError, match="out of range"):
        task.velocity_slice(2, 2)
    plain = SafeReachEnv(EnvConfig(observe_obstacle_velocity=False)).reset(jax.random.PRNGKey(0)).obs
    cfg = EnvConfig()  # the velocity is observed by default
    assert cfg.observe_obstacle_velocity
    state = SafeReachEnv(cfg).reset(jax.random.PRNGKey(0))
    # The paper's 48 numbers keep their columns; the bounce's velocity (m/s) follows.
    np.testing.assert_array_equal(np.asarray(state.obs[:48]), np.asarray(plain))
    np.testing.assert_allclose(np.asarray(state.obs[48:]), np.asarray(cfg.obstacle_velocity) / cfg.control_dt)
    with pytest.raises(ValueError, match="needs the obstacles' velocity"):
        p = np.zeros((task.NUM_LINK_POINTS, 3))
        task.step_quantities(cfg, p, np.zeros(3), np.zeros(6), np.zeros(6), np.ones(3), np)


def test_the_adapter_moves_each_velocity_with_its_obstacle() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.8, (task.NUM_LINK_POINTS, 3))
    com, qpos, qvel = rng.normal(size=3), rng.normal(size=6), rng.normal(size=6)
    centres = np.array([[1.2, 1.2, 1.2], points[2] + [0.3, 0.0, 0.0]])  # obstacle 1 is the nearer
    vels = np.array([[0.01, 0.0, 0.0], [0.0, -0.006, 0.002]])

    def obs_of(k: int, c: np.ndarray, v: np.ndarray) -> np.ndarray:
        cfg = EnvConfig(num_obstacles=k, observe_obstacle_velocity=True)
        pos, vel = (c[0], v[0]) if k == 1 else (c, v)
        return np.asarray(task.step_quantities(cfg, points, com, qpos, qvel, pos, np, vel).obs, np.float32)

    got = np.asarray(adapt_observation(obs_of(2, centres, vels), 2, 1, 0.2, 0.35, velocity=True))
    np.testing.assert_allclose(got, obs_of(1, centres[[1]], vels[[1]]), atol=1e-6)
    padded = np.asarray(adapt_observation(obs_of(1, centres[[0]], vels[[0]]), 1, 2, 0.2, 0.35, True))
    want = obs_of(2, np.array([centres[0], FAR_CENTRE]), np.array([vels[0], np.zeros(3)]))
    np.testing.assert_allclose(padded, want, rtol=1e-6, atol=1e-5)


def test_bad_settings_name_their_field() -> None:
    with pytest.raises(ConfigError, match="^observe_obstacle_velocity: "):
        EnvConfig(observe_obstacle_velocity="yes")
    with pytest.raises(ConfigError, match="^obstacle_speed: "):
        EnvConfig(obstacle_motion="figure_eight", obstacle_speed=0.0)
    with pytest.raises(ConfigError, match="^obstacle_relabel_fraction: .*observe_obstacle_velocity"):
        Config(env=EnvConfig(observe_obstacle_velocity=True), sac=SACConfig(obstacle_relabel_fraction=0.25))
