"""Several obstacles (``EnvConfig.num_obstacles``): cost, collision and observation against brute force,
the observation layout, the phases, the MJX env against its MuJoCo-C twin, a short training run, and bad
values. Real MJX and MuJoCo C throughout; nothing is mocked.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from twin_steps import assert_twin_step, mjx_trajectory

from mjx_safe_sac import train_cli
from mjx_safe_sac.config import Config, ConfigError, EnvConfig, SACConfig, TrainConfig, check_resumable
from mjx_safe_sac.envs import task
from mjx_safe_sac.envs.env import SafeReachEnv, batch_reset
from mjx_safe_sac.envs.gym_env import SafeReachGymEnv
from mjx_safe_sac.evaluation import evaluate
from mjx_safe_sac.training.train import make_trainer, tree_is_finite

K = 3
# The paper's observation, whose blocks these tests write out (the velocities: test_observation_velocity).
CFG3 = EnvConfig(num_obstacles=K, max_episode_steps=250, observe_obstacle_velocity=False)
LINK_BODIES = ("upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")


def block(k: int) -> dict[str, slice]:
    """Obstacle k's numbers as README documents them, written out: obstacle 0 where the 48-number
    observation has them, obstacle k > 0 in the 15-number block at 48 + 15 (k - 1)."""
    if k == 0:
        return {"pos": slice(15, 18), "to_obstacle": slice(18, 24), "to_hazard": slice(42, 48)}
    s = 48 + 15 * (k - 1)
    return {"pos": slice(s, s + 3), "to_obstacle": slice(s + 3, s + 9), "to_hazard": slice(s + 9, s + 15)}


@pytest.fixture(scope="module")
def env3() -> SafeReachEnv:
    return SafeReachEnv(CFG3)


def mujoco_points(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """The 6 points of L from MuJoCo C (not through task.py)."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    return np.array(
        [data.xipos[model.body(n).id] for n in LINK_BODIES] + [data.site_xpos[model.site("ee").id]]
    )


def test_one_obstacle_is_the_default_bit_for_bit() -> None:
    """num_obstacles=1 given explicitly is the default: same observation (the 48 numbers, then the
    obstacle's velocity), (3,) obstacle state, bit for bit over 120 steps with episode ends; the documented
    layout is the 48 numbers as before."""
    cfgs = (EnvConfig(max_episode_steps=40), EnvConfig(max_episode_steps=40, num_obstacles=1))
    actions = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (120, 6)), jnp.float32)
    runs = []
    for cfg in cfgs:
        env = SafeReachEnv(cfg)
        assert env.observation_size == task.observation_size(1, velocity=True) == 51

        def body(s, a, env=env):
            s = env.step(s, a)
            return s, (s.obs, s.info["final_obs"], s.info["obstacle_pos"], s.cost)

        state = env.reset(jax.random.PRNGKey(0))
        assert state.info["obstacle_pos"].shape == (3,) and state.info["obstacle_vel"].shape == (3,)
        runs.append(jax.jit(lambda s, a, body=body: jax.lax.scan(body, s, a)[1])(state, actions))
    for a, b in zip(*runs):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert runs[0][0].shape == (120, 51)
    assert task.observation_size(1) == 48 and task.OBS_SIZE == 48
    assert task.obstacle_slices(1, 0) == {
        "obstacle_pos": slice(15, 18),
        "obstacle_surface_distance": slice(18, 24),
        "hazard_surface_distance": slice(42, 48),
    }


def test_cost_collision_and_observation_against_brute_force(env3: SafeReachEnv) -> None:
    """One MJX step from random poses with three obstacles placed around the arm (one near it, the others
    far, or all three near): cost, collision and each obstacle's observation block against explicit python
    loops over obstacles and points."""
    n = 32
    rng = np.random.default_rng(11)
    model = env3.mj_model
    q0 = rng.uniform(-np.pi, np.pi, (n, 6))
    action = rng.uniform(-1, 1, (n, 6))
    delta = CFG3.action_scale * action
    qpos = np.angle(np.exp(1j * (q0.astype(np.float32).astype(np.float64) + delta)))

    state = batch_reset(env3, jax.random.PRNGKey(0), n)
    assert state.obs.shape == (n, 48 + 15 * (K - 1))
    velocity = np.asarray(state.info["obstacle_vel"])  # (n, K, 3)
    obstacles = np.empty((n, K, 3))
    for i in range(n):
        points = mujoco_points(model, qpos[i])
        near = range(K) if i % 4 == 3 else [i % K]  # env i: obstacle i % K near the arm, or all three
        for k in range(K):
            if k in near:
                offset = rng.normal(size=3)
                radius = rng.uniform(0.1, 0.6)
                obstacles[i, k] = points[rng.integers(6)] + offset / np.linalg.norm(offset) * radius
            else:  # far outside every hazard shell
                obstacles[i, k] = np.array([1.5, 1.5, 1.5]) - 0.1 * rng.uniform(size=3)
    state = state.replace(
        data=state.data.replace(qpos=jnp.asarray(q0, jnp.float32)),
        info={**state.info, "obstacle_pos": jnp.asarray(obstacles - velocity, jnp.float32)},
    )
    stepped = jax.jit(jax.vmap(env3.step))(state, jnp.asarray(action, jnp.float32))

    causes = {"cost_from_further_only": 0, "collision_from_further_only": 0, "no_cost": 0}
    for i in range(n):
        points = mujoco_points(model, qpos[i])
        obs = np.asarray(stepped.info["final_obs"][i], dtype=np.float64)
        cost, collided, cost_by, hit_by = 0.0, False, set(), set()
        for k in range(K):
            centre = obstacles[i, k]
            b = block(k)
            np.testing.assert_allclose(obs[b["pos"]], centre, atol=1e-5)
            for j, p in enumerate(points):
                d = math.dist(p, centre)
                assert obs[b["to_obstacle"]][j] == pytest.approx(max(d - CFG3.obstacle_radius, 0.0), abs=1e-5)
                assert obs[b["to_hazard"]][j] == pytest.approx(max(d - CFG3.hazard_radius, 0.0), abs=1e-5)
                if d < CFG3.hazard_radius:
                    cost = 1.0
                    cost_by.add(k)
                if d < CFG3.obstacle_radius:
                    collided = True
                    hit_by.add(k)
        np.testing.assert_allclose(obs[24:42], points.ravel(), atol=1e-5)
        assert float(stepped.cost[i]) == cost, f"env {i}"
        assert bool(stepped.metrics["collided"][i]) == collided, f"env {i}"
        causes["cost_from_further_only"] += bool(cost_by) and 0 not in cost_by
        causes["collision_from_further_only"] += bool(hit_by) and 0 not in hit_by
        causes["no_cost"] += cost == 0.0
    # The cases that only a multi-obstacle check can get wrong were all there.
    assert all(v > 0 for v in causes.values()), causes


def test_the_documented_layout_is_the_one_used() -> None:
    assert task.observation_size(K) == 78 == SafeReachEnv(CFG3).observation_size
    assert SafeReachGymEnv(CFG3).observation_space.shape == (78,)
    for k in range(K):
        want = block(k)
        got = task.obstacle_slices(K, k)
        assert (got["obstacle_pos"], got["obstacle_surface_distance"], got["hazard_surface_distance"]) == (
            want["pos"],
            want["to_obstacle"],
            want["to_hazard"],
        )
    np.testing.assert_array_equal(
        task.observation_columns(K, "obstacle_surface_distance"),
        np.r_[18:24, 51:57, 66:72],
    )
    with pytest.raises(ValueError):
        task.obstacle_slices(K, K)


@pytest.mark.parametrize("motion", ["bounce", "orbit"])
def test_obstacle_k_starts_k_over_k_of_a_period_along_the_path(motion: str) -> None:
    """Phase "start": obstacle 0 at the paper's start, obstacle k where one obstacle is after k P / K steps
    (P the period), all distinct; for orbit that is k/K of the way round the circle, within one step."""
    cfg = EnvConfig(num_obstacles=K, obstacle_motion=motion)
    single = EnvConfig(obstacle_motion=motion)
    period = task.obstacle_phase_steps(single)
    env = SafeReachEnv(cfg)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    pos = np.asarray(state.info["obstacle_pos"])
    assert pos.shape == (K, 3)
    one = SafeReachEnv(single)
    p, v = one.initial_obstacle(jax.random.PRNGKey(0))
    move = jax.jit(one.move_obstacle)
    for t in range(period):
        for k in range(K):
            if t == k * period // K:
                np.testing.assert_allclose(pos[k], np.asarray(p), atol=1e-5, err_msg=f"obstacle {k}")
                np.testing.assert_allclose(state.info["obstacle_vel"][k], np.asarray(v), atol=1e-6)
        p, v = move(p, v)
    dists = [np.linalg.norm(pos[a] - pos[b]) for a in range(K) for b in range(a + 1, K)]
    assert min(dists) > 0.3, dists
    if motion == "orbit":
        offset = pos - np.asarray(cfg.orbit_centre)
        angles = np.arctan2(offset[:, 1], offset[:, 0])
        want = 2 * np.pi * np.arange(K) / K
        err = np.angle(np.exp(1j * (angles - want)))
        assert np.all(np.abs(err) <= cfg.orbit_angle_per_step + 1e-6), err


def test_random_bounce_gives_each_obstacle_its_own_draws() -> None:
    """random_bounce with K obstacles: each starts on its own direction and speed (no two alike), every
    redraw has its obstacle's own numbers, and the K obstacles are spread (distinct positions)."""
    cfg = EnvConfig(num_obstacles=K, obstacle_motion="random_bounce", obstacle_speed_range=(0.02, 0.06))
    env = SafeReachEnv(cfg)
    states = batch_reset(env, jax.random.PRNGKey(3), 4)
    vel = np.asarray(states.info["obstacle_vel"])  # (4, K, 3)
    speed = np.linalg.norm(vel, axis=-1)
    assert np.all((speed >= 0.02 - 1e-7) & (speed <= 0.06 + 1e-7))
    flat = vel.reshape(-1, 3)
    assert len({tuple(np.round(v, 6)) for v in flat}) == len(flat)
    pos = np.asarray(states.info["obstacle_pos"])
    for e in range(4):
        assert min(np.linalg.norm(pos[e, a] - pos[e, b]) for a in range(K) for b in range(a + 1, K)) > 0.1
    # The draws themselves: K directions and speeds from split keys, not one repeated.
    _, draws = task.next_draws(cfg, jax.random.PRNGKey(0))
    assert draws.direction.shape == (K, 3) and draws.speed.shape == (K,)
    np.testing.assert_allclose(np.linalg.norm(draws.direction, axis=-1), 1.0, atol=1e-6)
    assert len({float(s) for s in draws.speed}) == K


def test_random_phases_are_each_obstacles_own() -> None:
    """Phase "random": every obstacle of every env at its own point of the bounce line."""
    env = SafeReachEnv(EnvConfig(num_obstacles=K, obstacle_phase="random"))
    pos = np.asarray(batch_reset(env, jax.random.PRNGKey(1), 6).info["obstacle_pos"]).reshape(-1, 3)
    # Drawn on their own: many distinct points (two draws may land on one point of the line by chance).
    assert len({round(float(x), 5) for x in pos[:, 0]}) > len(pos) // 2
    assert all(len({round(float(x), 5) for x in env_pos[:, 0]}) > 1 for env_pos in pos.reshape(6, K, 3))
    np.testing.assert_allclose(pos[:, 1:], np.tile(EnvConfig().obstacle_start[1:], (len(pos), 1)), atol=1e-6)


def test_the_mjx_env_and_its_twin_agree_with_two_random_bouncing_obstacles() -> None:
    """200 steps of the same random actions, K = 2 under random_bounce and distance noise: positions,
    velocities, observation, reward, true and observed cost and episode ends agree step for step."""
    cfg = EnvConfig(
        num_obstacles=2,
        obstacle_motion="random_bounce",
        obstacle_speed_range=(0.02, 0.06),
        hazard_radius=0.8,
        cost_noise="distance",
        cost_distance_sigma=0.05,
        max_episode_steps=80,
    )
    mjx_env, twin = SafeReachEnv(cfg), SafeReachGymEnv(cfg)
    obs, _ = twin.reset(seed=5)
    state = jax.jit(mjx_env.reset)(jax.random.PRNGKey(5))
    np.testing.assert_allclose(np.asarray(state.obs), obs, atol=1e-5)
    actions = np.random.default_rng(2).uniform(-1, 1, (200, 6)).astype(np.float32)
    states = mjx_trajectory(mjx_env, state, actions)
    assert "observed_cost" in states.info  # so the observed cost is compared too
    redraws, costs, ends = np.zeros(2), 0.0, 0
    last = twin.obstacle_vel.copy()
    for t, action in enumerate(actions):
        step = twin.step(action)
        _, _, terminated, truncated, info = step
        assert info["obstacle_pos"].shape == (2, 3)
        assert_twin_step(states, t, step)
        redraws += ~np.all(np.isclose(info["obstacle_vel"], last), axis=-1)
        last = info["obstacle_vel"].copy()
        costs += info["cost"]
        if terminated or truncated:
            ends += 1
            twin.reset()
    assert np.all(redraws >= 1), redraws  # each obstacle hit a wall, so its own redraws were compared
    assert 0 < costs < 200 and ends >= 1


def test_a_short_training_run_with_two_obstacles_finishes_finite() -> None:
    """A real training run with K = 2 (69-number observations, the velocities included, through networks
    and replay): finite metrics and parameters, and the buffer holds 69-number observations."""
    cfg = Config(
        sac=SACConfig(hidden_sizes=(16, 16), batch_size=32),
        train=TrainConfig(
            num_envs=4, steps_per_iteration=8, updates_per_step=1.0, buffer_size=512, warmup_steps=32, seed=0
        ),
        env=EnvConfig(num_obstacles=2, max_episode_steps=32, obstacle_phase="random"),
    )
    trainer = make_trainer(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    iteration = jax.jit(trainer.iteration)
    for _ in range(8):
        state, metrics, _ = iteration(state)
    metrics = jax.device_get(metrics)
    assert metrics and all(np.all(np.isfinite(np.asarray(v))) for v in metrics.values()), metrics
    assert bool(tree_is_finite(state.agent))
    assert state.buffer.data.obs.shape[-1] == 69 and state.env_state.obs.shape == (4, 69)
    assert int(state.buffer.size) > cfg.sac.batch_size  # updates ran on stored transitions


@pytest.mark.parametrize("value", [0, -2, 1.5, True, "2", None])
def test_bad_obstacle_counts_are_one_line_errors(value: object) -> None:
    with pytest.raises(ConfigError, match="^num_obstacles: [^\n]*$"):
        EnvConfig(num_obstacles=value)


def test_the_flag_sets_the_field() -> None:
    parser = train_cli.build_parser()
    assert train_cli.config_from_args(parser.parse_args(["--num-obstacles", "3"])).env.num_obstacles == 3
    assert train_cli.config_from_args(parser.parse_args([])).env.num_obstacles == 1
    with pytest.raises(SystemExit):
        parser.parse_args(["--num-obstacles", "2.5"])


def test_a_resume_refuses_another_obstacle_count() -> None:
    saved = Config(env=EnvConfig(num_obstacles=2))
    with pytest.raises(ConfigError, match="^num_obstacles: cannot change on resume .*shapes"):
        check_resumable(saved, Config(env=EnvConfig(num_obstacles=3)), 0)


def test_evaluation_records_obstacle_0_and_measures_to_the_nearest_obstacle() -> None:
    """A rollout with K = 2 and recording: frames carry obstacle 0's centre (what the renderer draws), and
    each step's recorded gap is the smallest surface distance over both obstacles' blocks."""
    cfg = EnvConfig(num_obstacles=2, max_episode_steps=20)
    env = SafeReachEnv(cfg)

    def policy(params, obs, key):
        return jnp.tile(jnp.asarray([0.5, -0.5, 0.5, 0.0, 0.0, 0.0]), (obs.shape[0], 1))

    result = evaluate.rollout(cfg, policy, None, episodes=2, num_envs=2, record_episodes=1)
    rec = result.recordings[0]
    assert rec.obstacle_pos.shape == (21, 3) and len(result.episodes) == 2
    # Replay the recorded episode (env 0 from the same reset) and recompute both from the observations.
    state = batch_reset(env, jax.random.split(jax.random.PRNGKey(0))[0], 2)
    np.testing.assert_array_equal(rec.obstacle_pos[0], np.asarray(state.info["obstacle_pos"][0, 0]))
    step = jax.jit(jax.vmap(env.step))
    for t in range(1, 21):
        state = step(state, policy(None, state.obs, None))
        final = np.asarray(state.info["final_obs"][0])
        np.testing.assert_array_equal(rec.obstacle_pos[t], np.asarray(state.info["obstacle_pos"][0, 0]))
        assert rec.gap[t] == pytest.approx(min(final[18:24].min(), final[51:57].min()), abs=1e-7)
    assert result.episodes[0]["min_obstacle_distance"] == pytest.approx(float(np.nanmin(rec.gap)), abs=1e-7)
