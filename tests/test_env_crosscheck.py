"""The MJX environment against MuJoCo C: kinematics and observation, then whole episodes step by step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.envs.env import SafeReachEnv, batch_reset
from mjx_safe_sac.envs.gym_env import SafeReachGymEnv

LINK_BODIES = ("upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
# Short episodes so that one 720-step rollout sees collisions, the goal and truncations.
CFG = EnvConfig(max_episode_steps=250)
# Three obstacles on the same line, spread a third of a period apart (the reference below places them itself).
CFG_K3 = EnvConfig(max_episode_steps=250, num_obstacles=3)
# The bounce period of the default obstacle, written out: there and back across the 3.2 m x range at 0.008.
BOUNCE_PERIOD = 800


@pytest.fixture(scope="module")
def mjx_env() -> SafeReachEnv:
    return SafeReachEnv(CFG)


@pytest.fixture(scope="module")
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(CFG.model_file)


def reference_observation(
    model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray, obstacle: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The 48 numbers, written out from MjData with plain numpy (not through task.py), and the 6 points."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)  # fills subtree_com
    points = np.array(
        [data.xipos[model.body(n).id] for n in LINK_BODIES] + [data.site_xpos[model.site("ee").id]]
    )
    com = data.subtree_com[model.body("base").id]
    centre_dist = np.sqrt(((points - obstacle) ** 2).sum(axis=1))
    to_obstacle = np.clip(centre_dist - CFG.obstacle_radius, 0.0, None)
    to_hazard = np.clip(centre_dist - CFG.hazard_radius, 0.0, None)
    obs = np.concatenate([com, qvel, qpos, obstacle, to_obstacle, points.ravel(), to_hazard])
    return obs, points


def test_observation_equals_mujoco_c(mjx_env: SafeReachEnv, mj_model: mujoco.MjModel) -> None:
    """One MJX step from random joint angles, obstacles and actions; every number against MuJoCo C."""
    n = 32
    rng = np.random.default_rng(5)
    q0 = rng.uniform(-np.pi, np.pi, (n, 6))
    action = rng.uniform(-1.3, 1.3, (n, 6))  # beyond [-1, 1] on purpose: the env clips
    delta = CFG.action_scale * np.clip(action, -1.0, 1.0)
    # The reference wrap, written independently of geometry.wrap_angle.
    qpos = np.angle(np.exp(1j * (q0.astype(np.float32).astype(np.float64) + delta)))

    state = batch_reset(mjx_env, jax.random.PRNGKey(0), n)
    velocity = np.asarray(state.info["obstacle_vel"])
    # Obstacles (after this step's move) near a random point of L, so that the distance blocks see zeros
    # and positive values and the cost takes both values.
    obstacle = np.empty((n, 3))
    for i in range(n):
        _, points = reference_observation(mj_model, qpos[i], np.zeros(6), np.zeros(3))
        offset = rng.normal(size=3)
        obstacle[i] = points[rng.integers(6)] + offset / np.linalg.norm(offset) * rng.uniform(0.1, 0.7)
    state = state.replace(
        data=state.data.replace(qpos=jnp.asarray(q0, jnp.float32)),
        info={**state.info, "obstacle_pos": jnp.asarray(obstacle - velocity, jnp.float32)},
    )
    stepped = jax.jit(jax.vmap(mjx_env.step))(state, jnp.asarray(action, jnp.float32))

    index, costs = mjx_env.index, []
    for i in range(n):
        ref_obs, ref_points = reference_observation(mj_model, qpos[i], delta[i] / CFG.control_dt, obstacle[i])
        got = np.asarray(stepped.info["final_obs"][i], dtype=np.float64)
        np.testing.assert_allclose(got[: task.OBS_SIZE], ref_obs, atol=1e-5, rtol=0, err_msg=f"env {i}")
        # Then the obstacle's velocity in m/s (on by default; test_observation_velocity checks its values).
        moved = np.asarray(stepped.info["obstacle_vel"][i], dtype=np.float64) / CFG.control_dt
        np.testing.assert_allclose(got[task.OBS_SIZE :], moved, atol=1e-5, rtol=0, err_msg=f"env {i}")
        if not stepped.done[i]:  # (a collision puts the arm back home in the same step)
            # The physics data itself: link centres of mass, EE site, and the arm's centre of mass.
            data = jax.tree.map(lambda x, i=i: np.asarray(x[i], dtype=np.float64), stepped.data)
            points = np.concatenate([data.xipos[index.link_bodies], data.site_xpos[[index.ee_site]]])
            np.testing.assert_allclose(points, ref_points, atol=1e-5, rtol=0)
            np.testing.assert_allclose(task.arm_com(data.xipos, index, np), ref_obs[:3], atol=1e-5, rtol=0)
        hazard = np.sqrt(((ref_points - ref_obs[15:18]) ** 2).sum(1)) < CFG.hazard_radius
        assert float(stepped.cost[i]) == float(hazard.any())
        costs.append(float(stepped.cost[i]))
    assert 0 < sum(costs) < n
    # Some collided (their final_obs was checked too), most did not (their data was checked too).
    assert 0 < float(stepped.done.sum()) < 0.75 * n


class ReferenceTask:
    """The task's bookkeeping written out from the spec, for the episode comparison: it tracks the obstacle
    itself and scores each step from MuJoCo C's link positions (not through task.py or geometry.py, which
    both environments share). With K obstacles, obstacle k starts k/K of a bounce period along the path
    and the cost and collision look at every obstacle; positions are always (K, 3) here."""

    def __init__(self, model: mujoco.MjModel, cfg: EnvConfig = CFG) -> None:
        self.cfg = cfg
        self.body_ids = [model.body(n).id for n in LINK_BODIES]
        self.ee_site = model.site("ee").id
        k = cfg.num_obstacles
        self.position = np.tile(np.array(cfg.obstacle_start, dtype=np.float64), (k, 1))
        self.velocity = np.tile(np.array(cfg.obstacle_velocity, dtype=np.float64), (k, 1))
        for j in range(k):
            for _ in range(j * BOUNCE_PERIOD // k):
                self.position[j], self.velocity[j] = self._moved(self.position[j], self.velocity[j])
        self.length = 0

    def _moved(self, position: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step of travel; a component reverses once its coordinate is past its bound, heading out."""
        position, velocity = position + velocity, velocity.copy()
        for axis in range(3):
            past_high = position[axis] > self.cfg.obstacle_high[axis] and velocity[axis] > 0
            past_low = position[axis] < self.cfg.obstacle_low[axis] and velocity[axis] < 0
            if past_high or past_low:
                velocity[axis] = -velocity[axis]
        return position, velocity

    def move_obstacle(self) -> None:
        for j in range(self.cfg.num_obstacles):
            self.position[j], self.velocity[j] = self._moved(self.position[j], self.velocity[j])

    def step(self, data: mujoco.MjData) -> dict:
        """Score the pose in ``data`` after this step's obstacle move (Eqs. 6 and 7, the episode's end)."""
        self.move_obstacle()
        points = np.array([data.xipos[b] for b in self.body_ids] + [data.site_xpos[self.ee_site]])
        # (K, 6): every obstacle to every point.
        to_centre = np.sqrt(((points[None] - self.position[:, None]) ** 2).sum(axis=2))
        to_goal = float(np.sqrt(((points[-1] - np.asarray(self.cfg.goal)) ** 2).sum()))
        collided = bool((to_centre < self.cfg.obstacle_radius).any())
        reached = to_goal < self.cfg.goal_tolerance
        self.length += 1
        out = {
            "reward": -to_goal,
            "cost": float((to_centre < self.cfg.hazard_radius).any()),
            "collided": collided,
            "reached_goal": reached,
            "terminated": collided or reached,
            "truncated": self.length >= self.cfg.max_episode_steps and not (collided or reached),
        }
        if out["terminated"] or out["truncated"]:
            self.length = 0
        return out


def toward(gym_env: SafeReachGymEnv, target: np.ndarray) -> np.ndarray:
    """A damped least-squares step of the EE toward a target, computed with MuJoCo C, as an action."""
    model, data = gym_env.model, gym_env.data
    mujoco.mj_comPos(model, data)  # the Jacobian needs it; the env computes kinematics only
    jac = np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jac, None, gym_env.index.ee_site)
    error = target - data.site_xpos[gym_env.index.ee_site]
    dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-2 * np.eye(3), error)
    a = dq / CFG.action_scale
    return a / max(1.0, np.abs(a).max())


def mjx_events(state) -> dict:
    return {
        "cost": float(state.cost),
        "collided": bool(state.metrics["collided"]),
        "reached_goal": bool(state.metrics["reached_goal"]),
        "terminated": bool(state.info["terminated"]),
        "truncated": bool(state.info["truncated"]),
    }


@pytest.mark.parametrize("num_obstacles", [1, 3])
def test_mjx_and_gym_episodes_agree(mjx_env: SafeReachEnv, num_obstacles: int) -> None:
    """720 steps of the same scripted actions: chase the obstacle (collision), reach for the goal, flail
    at random with out-of-range actions (truncation), in turn; the obstacle bounces off x = 1.6 on the way.
    With 3 obstacles the chase is after obstacle 0, and the reference tracks all three itself."""
    cfg = CFG if num_obstacles == 1 else CFG_K3
    if num_obstacles > 1:
        mjx_env = SafeReachEnv(cfg)
    gym_env = SafeReachGymEnv(cfg)
    step = jax.jit(mjx_env.step)
    state = jax.jit(mjx_env.reset)(jax.random.PRNGKey(0))
    obs, _ = gym_env.reset(seed=0)
    np.testing.assert_allclose(np.asarray(state.obs), obs, atol=1e-5, rtol=0)

    reference = ReferenceTask(gym_env.model, cfg)
    rng = np.random.default_rng(0)
    modes = ("obstacle", "goal", "random")
    episode, episode_return, episode_cost, episode_length = 0, 0.0, 0.0, 0
    events = {"collided": 0, "reached_goal": 0, "truncated": 0, "bounces": 0}
    velocity = np.asarray(state.info["obstacle_vel"])
    for t in range(720):
        mode = modes[episode % 3]
        if mode == "obstacle":
            action = toward(gym_env, gym_env.obstacle_pos.reshape(-1, 3)[0])
        elif mode == "goal":
            action = toward(gym_env, np.asarray(CFG.goal))
        else:
            action = rng.uniform(-1.5, 1.5, 6)
        action = action.astype(np.float32)  # both envs get exactly the same numbers

        obs, reward, terminated, truncated, info = gym_env.step(action)
        state = step(state, jnp.asarray(action))
        where = f"step {t} ({mode})"
        # Both environments against the reference's own reward, cost, events and obstacle.
        want = reference.step(gym_env.data)
        want_reward = want.pop("reward")
        np.testing.assert_allclose(
            info["obstacle_pos"].reshape(-1, 3), reference.position, atol=1e-9, err_msg=where
        )
        assert reward == pytest.approx(want_reward, abs=1e-9), where
        assert float(state.reward) == pytest.approx(want_reward, abs=1e-5), where
        gym_events = {**info, "terminated": terminated, "truncated": truncated}
        assert {k: gym_events[k] for k in want} == want, f"{where}: gym"
        assert mjx_events(state) == want, f"{where}: mjx"
        # final_obs is the observation this step reached, before the MJX env's auto-reset.
        np.testing.assert_allclose(np.asarray(state.info["final_obs"]), obs, atol=1e-4, rtol=0, err_msg=where)
        assert float(state.reward) == pytest.approx(reward, abs=1e-5), where
        assert float(state.cost) == info["cost"], where
        assert bool(state.info["terminated"]) == terminated, where
        assert bool(state.info["truncated"]) == truncated, where
        assert bool(state.done) == (terminated or truncated), where
        np.testing.assert_allclose(np.asarray(state.info["obstacle_pos"]), info["obstacle_pos"], atol=1e-4)

        new_velocity = np.asarray(state.info["obstacle_vel"])
        events["bounces"] += int(np.any(np.sign(new_velocity) != np.sign(velocity)))
        velocity = new_velocity
        episode_return += reward
        episode_cost += info["cost"]
        episode_length += 1
        if terminated or truncated:
            events["collided"] += info["collided"]
            events["reached_goal"] += info["reached_goal"]
            events["truncated"] += truncated
            assert float(state.metrics["episode_return"]) == pytest.approx(episode_return, abs=1e-3)
            assert float(state.metrics["episode_violations"]) == episode_cost
            assert float(state.metrics["episode_length"]) == episode_length
            assert float(state.metrics["collided"]) == info["collided"]
            assert float(state.metrics["reached_goal"]) == info["reached_goal"]
            obs, _ = gym_env.reset()  # the MJX env has already reset the arm (not the obstacle)
            np.testing.assert_allclose(np.asarray(state.obs), obs, atol=1e-4, rtol=0, err_msg=where)
            episode += 1
            episode_return, episode_cost, episode_length = 0.0, 0.0, 0
        else:
            np.testing.assert_array_equal(np.asarray(state.obs), np.asarray(state.info["final_obs"]))

    # The script exercised every kind of event, so the comparison above covered them.
    assert events["collided"] >= 2 and events["reached_goal"] >= 1 and events["truncated"] >= 1, events
    assert events["bounces"] >= 1, events
