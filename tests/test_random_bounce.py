"""The ``random_bounce`` obstacle motion: its random directions and speeds, what a wall hit does, the
obstacle's bounds over a long run, the MJX env against its MuJoCo-C twin on it, and its bad settings.

Everything runs through the real functions (task.next_draws, geometry.random_bounce, the MJX env, the
Gymnasium twin); nothing is mocked.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from twin_steps import assert_twin_step, mjx_trajectory

from mjx_safe_sac import train_cli
from mjx_safe_sac.config import ConfigError, EnvConfig
from mjx_safe_sac.envs import geometry, task
from mjx_safe_sac.envs.env import SafeReachEnv
from mjx_safe_sac.envs.gym_env import SafeReachGymEnv

LO, HI = 0.02, 0.06
RANDOM = EnvConfig(obstacle_motion="random_bounce", obstacle_speed_range=(LO, HI), max_episode_steps=50)
LOW, HIGH = np.asarray(RANDOM.obstacle_low), np.asarray(RANDOM.obstacle_high)


@pytest.fixture(scope="module")
def env() -> SafeReachEnv:
    return SafeReachEnv(RANDOM)


def test_drawn_directions_are_uniform_on_the_sphere() -> None:
    """8,192 draws: unit length; every component symmetric about 0 and, as on a uniform sphere
    (Archimedes), uniform on [-1, 1] (a normalised cube would crowd the diagonals and fail this)."""
    n = 8192
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    _, draws = jax.jit(jax.vmap(lambda k: task.next_draws(RANDOM, k)))(keys)
    d = np.asarray(draws.direction, dtype=np.float64)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    sd_mean = np.sqrt(1 / (3 * n))  # a component's variance on the sphere is 1/3
    assert np.all(np.abs(d.mean(axis=0)) < 5 * sd_mean), d.mean(axis=0)
    for axis in range(3):
        counts, _ = np.histogram(d[:, axis], bins=4, range=(-1, 1))
        # Each quarter of [-1, 1] holds n/4 draws, within 5 binomial standard deviations.
        assert np.all(np.abs(counts - n / 4) < 5 * np.sqrt(n * 0.25 * 0.75)), (axis, counts)
    speed = np.asarray(draws.speed)
    assert speed.min() >= LO - 1e-7 and speed.max() <= HI + 1e-7  # float32 bounds
    assert speed.min() < LO + 0.01 * (HI - LO) and speed.max() > HI - 0.01 * (HI - LO)  # the whole range


def test_each_env_starts_on_its_own_direction_and_speed(env: SafeReachEnv) -> None:
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 256))
    vel = np.asarray(states.info["obstacle_vel"], dtype=np.float64)
    speed = np.linalg.norm(vel, axis=1)
    assert np.all((speed >= LO - 1e-7) & (speed <= HI + 1e-7))
    assert len(np.unique(np.round(vel / speed[:, None], 4), axis=0)) == 256  # no two envs alike
    np.testing.assert_array_equal(
        np.asarray(states.info["obstacle_pos"]), np.tile(np.float32(RANDOM.obstacle_start), (256, 1))
    )


def test_a_wall_hit_redraws_a_direction_that_points_back_inside() -> None:
    """At x = high, moving +x, with a drawn direction pointing out on every axis: the new velocity is the
    drawn one with x turned inward and y, z kept; off the walls the velocity is kept, whatever was drawn."""
    direction = np.array([0.6, 0.0, 0.8])
    pos, vel = geometry.random_bounce(
        np.array([1.59, 0.0, 0.8]), np.array([0.02, 0.0, 0.0]), LOW, HIGH, direction, 0.05, np
    )
    np.testing.assert_allclose(pos, [1.61, 0.0, 0.8])
    np.testing.assert_allclose(vel, [-0.03, 0.0, 0.04])
    # At a corner (x high, y low) both components are turned inward.
    _, vel = geometry.random_bounce(
        np.array([1.59, -1.59, 0.8]),
        np.array([0.02, -0.02, 0.0]),
        LOW,
        HIGH,
        np.array([0.6, -0.8, 0.0]),
        1.0,
        np,
    )
    np.testing.assert_allclose(vel, [-0.6, 0.8, 0.0])
    _, vel = geometry.random_bounce(
        np.array([0.0, 0.0, 0.8]), np.array([0.02, 0.0, 0.0]), LOW, HIGH, direction, 0.05, np
    )
    np.testing.assert_array_equal(vel, [0.02, 0.0, 0.0])


def obstacle_alone(env: SafeReachEnv, keys: jax.Array, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions, velocities) after 1..steps moves of each env's obstacle, the arm left out."""

    def one(key: jax.Array) -> tuple[jax.Array, jax.Array]:
        pos, vel, stream = env._initial_obstacle(key)

        def body(pvk, _):
            pvk = env._move_with_key(*pvk)
            return pvk, pvk[:2]

        _, (p, v) = jax.lax.scan(body, (pos, vel, stream), None, length=steps)
        return p, v

    p, v = jax.jit(jax.vmap(one))(keys)
    return np.asarray(p, dtype=np.float64), np.asarray(v, dtype=np.float64)


def test_a_long_run_stays_in_its_box_and_every_redraw_points_inward(env: SafeReachEnv) -> None:
    """64 envs x 4,000 steps (about 20 wall hits each): the centre never gets further past a bound than
    one step at the top speed, speeds stay in [LO, HI], and after every change of velocity no component
    points further out of the box."""
    pos, vel = obstacle_alone(env, jax.random.split(jax.random.PRNGKey(2), 64), 4000)
    assert np.all(pos >= LOW - HI - 1e-6) and np.all(pos <= HIGH + HI + 1e-6)
    speed = np.linalg.norm(vel, axis=-1)
    assert np.all((speed >= LO - 1e-6) & (speed <= HI + 1e-6))
    changed = np.any(vel[:, 1:] != vel[:, :-1], axis=-1)  # (envs, steps - 1)
    assert changed.sum(axis=1).min() >= 10  # every env bounced many times
    after_pos, after_vel = pos[:, 1:][changed], vel[:, 1:][changed]
    assert np.all(after_vel[after_pos > HIGH] <= 0) and np.all(after_vel[after_pos < LOW] >= 0)
    # Every wall was hit, and the centres spread over the box (a random walk, not one line).
    assert np.all(pos.min(axis=(0, 1)) < LOW + 0.1) and np.all(pos.max(axis=(0, 1)) > HIGH - 0.1)
    # Successive legs are independent draws: the direction right after a hit is not the reflected old one.
    before_vel = vel[:, :-1][changed]
    reflected = np.where((after_pos > HIGH) | (after_pos < LOW), -before_vel, before_vel)
    assert np.mean(np.all(np.isclose(after_vel, reflected), axis=-1)) < 0.01


def test_the_obstacle_never_resets_and_its_stream_ignores_the_arm(env: SafeReachEnv) -> None:
    """Full env steps (episodes of 50 steps, so many resets) move the obstacle exactly as the obstacle
    alone does from the same keys: episode ends neither restart it nor consume its random numbers."""
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    alone, _ = obstacle_alone(env, keys, 300)
    state = jax.jit(jax.vmap(env.reset))(keys)
    actions = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (300, 8, 6)), dtype=jnp.float32)

    def body(s, a):
        s = jax.vmap(env.step)(s, a)
        return s, (s.info["obstacle_pos"], s.done)

    _, (track, done) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, actions)
    assert np.asarray(done).sum() >= 8 * 5
    np.testing.assert_array_equal(np.swapaxes(np.asarray(track), 0, 1), alone.astype(np.float32))


@pytest.mark.parametrize("aim_prob", [0.0, 0.5], ids=["uniform", "aimed"])
def test_the_mjx_env_and_its_twin_agree_under_random_bounce_and_distance_noise(aim_prob: float) -> None:
    """300 steps of the same random actions, twin seeded with the MJX env's reset key: obstacle position
    and velocity, observation, reward, true and observed cost and episode ends agree. Distance noise rides
    along, so both environments must consume the shared random stream identically; with aimed legs too."""
    cfg = dataclasses.replace(
        RANDOM,
        hazard_radius=0.8,
        cost_noise="distance",
        cost_distance_sigma=0.05,
        max_episode_steps=100,
        obstacle_aim_prob=aim_prob,
    )
    mjx_env = SafeReachEnv(cfg)
    twin = SafeReachGymEnv(cfg)
    obs, _ = twin.reset(seed=7)
    state = jax.jit(mjx_env.reset)(jax.random.PRNGKey(7))
    np.testing.assert_allclose(np.asarray(state.info["obstacle_vel"]), twin.obstacle_vel, atol=1e-7)
    actions = np.random.default_rng(1).uniform(-1, 1, (300, 6)).astype(np.float32)
    states = mjx_trajectory(mjx_env, state, actions)
    assert "observed_cost" in states.info  # so the observed cost is compared too
    redraws, costs, differ = 0, 0.0, 0
    last_vel = twin.obstacle_vel.copy()
    for t, action in enumerate(actions):
        step = twin.step(action)
        _, _, terminated, truncated, info = step
        assert_twin_step(states, t, step)
        redraws += not np.allclose(info["obstacle_vel"], last_vel)
        last_vel = info["obstacle_vel"].copy()
        costs += info["cost"]
        differ += info["cost"] != info["observed_cost"]
        if terminated or truncated:
            twin.reset()
    assert redraws >= 3  # walls were hit, so redrawn directions were compared
    assert 0 < costs < 300 and differ > 0  # both cost values, and some noisy flips, were compared


def test_the_default_env_carries_no_key_and_bounces_as_before() -> None:
    """The default (bounce, no noise): no key or observed cost in the state (checkpoints keep their shape),
    and the MJX obstacle follows geometry.bounce in float32 exactly, through a wall."""
    env = SafeReachEnv(EnvConfig())
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert set(state.info) == {"obstacle_pos", "obstacle_vel", "final_obs", "terminated", "truncated"}
    assert "key" in jax.jit(SafeReachEnv(RANDOM).reset)(jax.random.PRNGKey(0)).info
    pos, vel = (np.asarray(state.info[k]) for k in ("obstacle_pos", "obstacle_vel"))
    low, high = LOW.astype(np.float32), HIGH.astype(np.float32)

    def body(s, _):
        s = env.step(s, jnp.zeros(6))
        return s, (s.info["obstacle_pos"], s.info["obstacle_vel"])

    _, (track, vels) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=400))(state)
    for t in range(400):
        pos, vel = geometry.bounce(pos, vel, low, high, np)
        np.testing.assert_array_equal(np.asarray(track[t]), pos)
        np.testing.assert_array_equal(np.asarray(vels[t]), vel)
    assert vel[0] < 0  # it did bounce off x = 1.6


def test_aimed_legs_head_for_the_ball_around_the_goal_and_leave_the_rest_of_the_stream_alone() -> None:
    """64 envs x 4,000 steps with half the legs aimed: about half the legs drawn at a wall hit pass within
    obstacle_aim_radius of the goal (each aimed one does; a uniform one rarely), the obstacle stays in its
    box, every aim point lies in the ball, and the draws of direction, speed, flip and noise equal those of
    a config without the aim (its numbers come from a key of their own)."""
    radius = 0.3
    aimed = dataclasses.replace(RANDOM, obstacle_aim_prob=0.5, obstacle_aim_radius=radius)
    pos, vel = obstacle_alone(SafeReachEnv(aimed), jax.random.split(jax.random.PRNGKey(4), 64), 4000)
    assert np.all(pos >= LOW - HI - 1e-6) and np.all(pos <= HIGH + HI + 1e-6)
    changed = np.any(vel[:, 1:] != vel[:, :-1], axis=-1)
    start, direction = pos[:, 1:][changed], vel[:, 1:][changed]
    direction = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    to_goal = np.asarray(RANDOM.goal) - start
    along = np.sum(to_goal * direction, axis=-1)
    miss = np.linalg.norm(to_goal - along[:, None] * direction, axis=-1)
    passes = (along > 0) & (miss <= radius + 1e-3)
    n = len(passes)
    assert n > 500
    # Half aimed, and a uniform leg passes with a small probability q: a share of 0.5 + q / 2.
    assert 0.5 - 5 * np.sqrt(0.25 / n) < passes.mean() < 0.6, passes.mean()
    keys = jax.random.split(jax.random.PRNGKey(5), 16)
    _, with_aim = jax.vmap(lambda k: task.next_draws(aimed, k))(keys)
    _, without = jax.vmap(lambda k: task.next_draws(RANDOM, k))(keys)
    for name in ("direction", "speed", "flip", "distance_noise"):
        np.testing.assert_array_equal(np.asarray(getattr(with_aim, name)), np.asarray(getattr(without, name)))
    points = np.asarray(with_aim.aim_point, dtype=np.float64)
    assert np.all(np.linalg.norm(points - np.asarray(RANDOM.goal), axis=-1) <= radius + 1e-6)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"obstacle_motion": "random_walk"}, "obstacle_motion"),
        ({"obstacle_motion": "random_bounce", "obstacle_aim_prob": 1.5}, "obstacle_aim_prob"),
        ({"obstacle_aim_prob": 0.5}, "obstacle_aim_prob"),  # bounce would ignore it
        ({"obstacle_motion": "random_bounce", "obstacle_aim_radius": -0.1}, "obstacle_aim_radius"),
        ({"obstacle_motion": "random_bounce", "obstacle_speed_range": (0.05, 0.01)}, "obstacle_speed_range"),
        ({"obstacle_motion": "random_bounce", "obstacle_speed_range": (-0.01, 0.01)}, "obstacle_speed_range"),
        ({"obstacle_motion": "random_bounce", "obstacle_speed_range": (0.01,)}, "obstacle_speed_range"),
        ({"obstacle_speed_range": (0.01, 0.02)}, "obstacle_speed_range"),  # bounce would ignore it
    ],
)
def test_bad_random_bounce_settings_name_their_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"^{field}: [^\n]*$"):
        EnvConfig(**kwargs)


def test_the_speed_range_flag_takes_two_numbers() -> None:
    parser = train_cli.build_parser()
    args = parser.parse_args(["--obstacle-motion", "random_bounce", "--obstacle-speed-range", "0.01", "0.03"])
    assert train_cli.config_from_args(args).env.obstacle_speed_range == (0.01, 0.03)
    args = parser.parse_args(["--obstacle-motion", "random_bounce", "--obstacle-speed-range", "0.03", "0.01"])
    with pytest.raises(ConfigError) as exc:
        train_cli.config_from_args(args)
    assert train_cli.config_error_message(exc.value).startswith(
        "--obstacle-speed-range: LO must not exceed HI"
    )
