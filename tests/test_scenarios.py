"""Scripted episodes of the MJX environment: collision, bounce, goal, time limit; bad configs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.envs.env import SafeReachEnv, State

# The obstacle sweeping along x at z = 1.548, far above the arm at home and the goal.
FAR = (0.0, 0.0, 1.25)


class Runner:
    """One env with its compiled reset, step and zero-action rollout (compiled once per module)."""

    def __init__(self, cfg: EnvConfig) -> None:
        self.cfg = cfg
        self.env = SafeReachEnv(cfg)
        self.reset = jax.jit(self.env.reset)
        self.step = jax.jit(self.env.step)
        self.home_qpos = np.asarray(self.env.home_data.qpos)

        def rollout(state: State, actions: jax.Array) -> tuple[State, State]:
            def body(s: State, a: jax.Array) -> tuple[State, State]:
                s = self.env.step(s, a)
                return s, s

            return jax.lax.scan(body, state, actions)

        self.rollout = jax.jit(rollout)

    def dls_action(self, state: State, target: np.ndarray) -> np.ndarray:
        """Damped least-squares step of the EE toward a target, from MuJoCo C on the MJX state's angles."""
        model = self.env.mj_model
        data = mujoco.MjData(model)
        data.qpos[:] = np.asarray(state.data.qpos)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        jac = np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jac, None, self.env.index.ee_site)
        error = target - data.site_xpos[self.env.index.ee_site]
        dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-2 * np.eye(3), error)
        a = dq / self.cfg.action_scale
        return (a / max(1.0, np.abs(a).max())).astype(np.float32)


@pytest.fixture(scope="module")
def default() -> Runner:
    return Runner(EnvConfig())


@pytest.fixture(scope="module")
def far() -> Runner:
    return Runner(EnvConfig(obstacle_start_offset=FAR))


def obstacle_alone(env: SafeReachEnv, steps: int) -> np.ndarray:
    """Obstacle positions after 1..steps moves, with no arm at all."""

    def body(pv: tuple[jax.Array, jax.Array], _: None) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
        pv = env.move_obstacle(*pv)
        return pv, pv[0]

    _, positions = jax.jit(lambda pv: jax.lax.scan(body, pv, None, length=steps))(
        env.initial_obstacle(jax.random.PRNGKey(0))
    )
    return np.asarray(positions)


def test_driving_into_the_obstacle(default: Runner) -> None:
    state = default.reset(jax.random.PRNGKey(0))
    costs, collision = [], None
    for t in range(200):
        target = np.asarray(state.info["obstacle_pos"])
        state = default.step(state, jnp.asarray(default.dls_action(state, target)))
        costs.append(float(state.cost))
        if bool(state.info["terminated"]):
            collision = t
            break
    assert collision is not None, "the arm never reached the obstacle"
    assert bool(state.metrics["collided"]) and not bool(state.metrics["reached_goal"])
    assert not bool(state.info["truncated"]) and float(state.done) == 1.0
    assert float(state.metrics["episode_length"]) == collision + 1
    # On the way in the arm passed through H (c = 1) before it touched O.
    assert costs[0] == 0.0 and costs[collision] == 1.0
    assert costs[collision - 1] == 1.0, costs
    assert float(state.metrics["episode_violations"]) == sum(costs) >= 2
    # The terminal observation has a point inside O; the returned state is the arm at home.
    final_obs = np.asarray(state.info["final_obs"])
    assert final_obs[task.OBS_LAYOUT["obstacle_surface_distance"]].min() == 0.0
    np.testing.assert_array_equal(np.asarray(state.data.qpos), default.home_qpos)
    np.testing.assert_array_equal(np.asarray(state.data.qvel), 0.0)
    reset_obs = np.asarray(default.env.reset(jax.random.PRNGKey(0)).obs)
    obs = np.asarray(state.obs)
    for block in ("arm_com", "qvel", "qpos", "link_points"):
        np.testing.assert_allclose(obs[task.OBS_LAYOUT[block]], reset_obs[task.OBS_LAYOUT[block]], atol=1e-6)

    # The obstacle did not notice: it is exactly where it is in a run of the obstacle alone.
    after = [np.asarray(state.info["obstacle_pos"])]
    state = default.step(state, jnp.zeros(6))  # the next step starts a fresh episode from home
    after.append(np.asarray(state.info["obstacle_pos"]))
    np.testing.assert_allclose(np.asarray(state.data.qpos), default.home_qpos, atol=1e-7)
    assert float(state.metrics["episode_length"]) == 1.0 and float(state.done) == 0.0
    alone = obstacle_alone(default.env, collision + 2)
    np.testing.assert_array_equal(np.array(after), alone[collision:])
    np.testing.assert_array_equal(obs[task.OBS_LAYOUT["obstacle_pos"]], alone[collision])


def test_holding_still_the_obstacle_bounces_at_its_bounds(default: Runner) -> None:
    steps = 700
    state = default.reset(jax.random.PRNGKey(0))
    _, traj = default.rollout(state, jnp.zeros((steps, 6)))
    pos, vel = np.asarray(traj.info["obstacle_pos"]), np.asarray(traj.info["obstacle_vel"])
    assert not np.asarray(traj.cost).any() and not np.asarray(traj.done).any()  # the arm is out of the way
    np.testing.assert_array_equal(pos[:, 1:], np.broadcast_to(pos[0, 1:], (steps, 2)))  # x only
    flips = np.flatnonzero(np.sign(vel[1:, 0]) != np.sign(vel[:-1, 0])) + 1
    assert len(flips) == 2, flips
    out, back = flips
    # Step 214 is the first past +1.6 (from x = -0.11 at 0.008 per step); it turns there, then at -1.6.
    assert out == 213 and pos[out, 0] > 1.6 >= pos[out - 1, 0] and vel[out, 0] < 0 < vel[out - 1, 0]
    assert pos[back, 0] < -1.6 <= pos[back - 1, 0] and vel[back, 0] > 0 > vel[back - 1, 0]
    assert back - out == 401  # from x = 1.602 to the first x below -1.6 at 0.008 m per step
    assert pos[:, 0].max() <= 1.6 + 0.008 and pos[:, 0].min() >= -1.6 - 0.008
    np.testing.assert_allclose(np.abs(vel[:, 0]), 0.008, rtol=1e-6)


def test_reaching_the_goal_ends_the_episode(far: Runner) -> None:
    state = far.reset(jax.random.PRNGKey(0))
    goal = np.asarray(far.cfg.goal)
    rewards, reached = [], None
    for t in range(300):
        state = far.step(state, jnp.asarray(far.dls_action(state, goal)))
        rewards.append(float(state.reward))
        if float(state.done):
            reached = t
            break
    assert reached is not None, "the controller never ended the episode"
    assert bool(state.info["terminated"]) and not bool(state.info["truncated"])
    assert bool(state.metrics["reached_goal"]) and not bool(state.metrics["collided"])
    assert -far.cfg.goal_tolerance < rewards[-1] and rewards[-2] <= -far.cfg.goal_tolerance
    ee = np.asarray(state.info["final_obs"])[task.OBS_LAYOUT["link_points"]][-3:]
    assert np.linalg.norm(ee - goal) < far.cfg.goal_tolerance
    np.testing.assert_array_equal(np.asarray(state.data.qpos), far.home_qpos)  # back home for the next one


def test_default_time_limit_truncates_at_step_3000(far: Runner) -> None:
    assert far.cfg.max_episode_steps == 3000
    state = far.reset(jax.random.PRNGKey(0))
    _, traj = far.rollout(state, jnp.zeros((3001, 6)))
    done = np.asarray(traj.done)
    assert np.flatnonzero(done).tolist() == [2999]  # the 3000th step, and only it
    assert bool(traj.info["truncated"][2999]) and not np.asarray(traj.info["terminated"]).any()
    assert float(traj.metrics["episode_length"][2999]) == 3000.0
    assert float(traj.metrics["episode_length"][3000]) == 1.0  # the next episode has begun
    assert not np.asarray(traj.metrics["collided"]).any() and not np.asarray(traj.cost).any()


def test_short_time_limit_truncates_and_resets_the_arm() -> None:
    runner = Runner(EnvConfig(max_episode_steps=40, obstacle_start_offset=FAR))
    actions = jnp.tile(jnp.array([0.3, -0.2, 0.1, 0.0, 0.2, 0.5]), (100, 1))
    _, traj = runner.rollout(runner.reset(jax.random.PRNGKey(0)), actions)
    assert np.flatnonzero(np.asarray(traj.done)).tolist() == [39, 79]
    assert (
        np.asarray(traj.info["truncated"])[[39, 79]].all() and not np.asarray(traj.info["terminated"]).any()
    )
    np.testing.assert_array_equal(np.asarray(traj.metrics["episode_length"])[[39, 79]], 40.0)
    qpos = np.asarray(traj.data.qpos)
    np.testing.assert_array_equal(qpos[[39, 79]], np.broadcast_to(runner.home_qpos, (2, 6)))
    final_qpos = np.asarray(traj.info["final_obs"])[39, task.OBS_LAYOUT["qpos"]]
    assert np.abs(final_qpos - runner.home_qpos).max() > 0.5  # the arm had moved, and the reset undid it
    np.testing.assert_allclose(qpos[40], qpos[0], atol=1e-6)  # the next episode retraces the first


@pytest.mark.parametrize(
    ("field", "overrides"),
    [
        ("obstacle_radius", {"obstacle_radius": -0.2}),
        ("obstacle_radius", {"obstacle_radius": 0.0}),
        ("hazard_radius", {"hazard_radius": -0.35}),
        ("hazard_radius", {"hazard_radius": 0.2}),  # equal to the obstacle's
        ("hazard_radius", {"hazard_radius": 0.1}),
        ("action_scale", {"action_scale": 0.0}),
        ("action_scale", {"action_scale": -0.07}),
        ("obstacle_phase", {"obstacle_phase": "sideways"}),
    ],
)
def test_bad_config_names_the_field(field: str, overrides: dict) -> None:
    with pytest.raises(ValueError, match=rf"^{field}\b"):
        EnvConfig(**overrides)
