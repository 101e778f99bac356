"""Counterfactual obstacle phases (``--obstacle-relabel-fraction``): relabelling a real transition with the
phase it had reproduces it; other phases match a brute-force recomputation; only the chosen rows change;
lambda steps on the real rows; bad settings are refused; the trainer runs with it."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.agents.losses import init_agent, make_update
from mjx_safe_sac.config import HOME_EE, Config, ConfigError, EnvConfig, SACConfig, TrainConfig
from mjx_safe_sac.envs import env as env_lib
from mjx_safe_sac.envs import task
from mjx_safe_sac.training import relabel, replay
from mjx_safe_sac.training.train import make_trainer

# The obstacle starts 0.5 m behind the home flange (-x) and moves +x at 0.02 m/step through the arm: the
# flange is inside O around steps 15-35, so the steps hold costs, collisions and resets. A period of the
# bounce is 2 x 3.2 m / 0.02 = 320 steps.
START = (HOME_EE[0] - 0.5, HOME_EE[1], HOME_EE[2])
ENV = EnvConfig(
    obstacle_speed=0.02,
    obstacle_start_offset=tuple(s - g for s, g in zip(START, EnvConfig().goal)),
    max_episode_steps=50,
    observe_obstacle_velocity=False,  # relabelled phases of a path carry no velocity
)
N_ENVS, N_STEPS = 4, 60


@pytest.fixture(scope="module")
def rollout():
    """Real lock-step transitions, (N_STEPS, N_ENVS, ...) leaves, as the trainer stores them."""
    env = env_lib.SafeReachEnv(ENV)
    state = env_lib.batch_reset(env, jax.random.PRNGKey(0), N_ENVS)

    @jax.jit
    def step(state, key):
        action = jax.random.uniform(key, (N_ENVS, 6), minval=-1.0, maxval=1.0)
        nxt = jax.vmap(env.step)(state, action)
        transition = replay.Transition(
            obs=state.obs,
            action=action,
            reward=nxt.reward,
            cost=nxt.cost,
            next_obs=nxt.info["final_obs"],
            terminal=nxt.info["terminated"].astype(jnp.float32),
        )
        return nxt, transition

    rows = []
    for key in jax.random.split(jax.random.PRNGKey(1), N_STEPS):
        state, transition = step(state, key)
        rows.append(transition)
    transitions = jax.tree.map(lambda *x: jnp.stack(x), *rows)
    return relabel.obstacle_path(ENV), transitions


def test_the_path_is_the_envs_obstacle(rollout):
    path, transitions = rollout
    assert path.shape == (task.obstacle_phase_steps(ENV) + 1, 3) == (321, 3)
    centres = transitions.obs[:, 0, task.OBS_LAYOUT["obstacle_pos"]]  # vector step t: t steps moved
    np.testing.assert_array_equal(np.asarray(centres), np.asarray(path[:N_STEPS]))


def test_the_true_phase_reproduces_each_transition(rollout):
    path, transitions = rollout
    cfg = Config(env=ENV)
    assert float(transitions.cost.sum()) > 10 and float(transitions.terminal.sum()) >= N_ENVS  # real events
    for t in range(N_STEPS):
        real = jax.tree.map(lambda x, t=t: x[t], transitions)
        again = relabel.relabel_at(cfg, path, real, jnp.full((N_ENVS,), t))
        np.testing.assert_allclose(np.asarray(again.obs), np.asarray(real.obs), atol=1e-6)
        np.testing.assert_allclose(np.asarray(again.next_obs), np.asarray(real.next_obs), atol=1e-6)
        for name in ("cost", "terminal", "action", "reward"):
            np.testing.assert_array_equal(np.asarray(getattr(again, name)), np.asarray(getattr(real, name)))


def brute_force(cfg: EnvConfig, next_obs: np.ndarray, centre: np.ndarray) -> tuple[float, bool]:
    """Cost and collision of one next observation with the obstacle at ``centre``, point by point."""
    points = [next_obs[24 + 3 * i : 27 + 3 * i] for i in range(6)]
    dists = [math.dist(p, centre) for p in points]
    return float(any(d < cfg.hazard_radius for d in dists)), any(d < cfg.obstacle_radius for d in dists)


def test_other_phases_against_brute_force(rollout):
    path, transitions = rollout
    cfg = Config(env=ENV)
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), transitions)
    n = flat.reward.shape[0]
    phase = jax.random.randint(jax.random.PRNGKey(2), (n,), 0, path.shape[0] - 1)
    out = jax.tree.map(np.asarray, relabel.relabel_at(cfg, path, flat, phase))
    real = jax.tree.map(np.asarray, flat)
    path, phase = np.asarray(path), np.asarray(phase)
    arm = np.r_[0:15, 24:42]  # everything but the obstacle block: untouched
    np.testing.assert_array_equal(out.obs[:, arm], real.obs[:, arm])
    np.testing.assert_array_equal(out.next_obs[:, arm], real.next_obs[:, arm])
    np.testing.assert_array_equal(out.obs[:, 15:18], path[phase])
    np.testing.assert_array_equal(out.next_obs[:, 15:18], path[phase + 1])
    changed = 0
    for i in range(n):
        cost, collided = brute_force(ENV, real.next_obs[i], path[phase[i] + 1])
        flange = real.next_obs[i, 39:42]
        reached = abs(math.dist(flange, ENV.goal) - ENV.goal_shell_radius) < ENV.goal_tolerance
        assert out.cost[i] == cost and out.terminal[i] == float(collided or reached), i
        for j in range(6):
            d = math.dist(real.next_obs[i, 24 + 3 * j : 27 + 3 * j], path[phase[i] + 1])
            assert out.next_obs[i, 18 + j] == pytest.approx(max(d - ENV.obstacle_radius, 0.0), abs=1e-6)
            assert out.next_obs[i, 42 + j] == pytest.approx(max(d - ENV.hazard_radius, 0.0), abs=1e-6)
        changed += out.cost[i] != real.cost[i]
    assert changed > 0  # the new phases did move costs


def test_ghost_collisions_cost_but_do_not_end(rollout):
    """With obstacle_relabel_collision_terminal off, a relabelled collision keeps its cost and loses its
    terminal; goal endings and every other number are as with the env's rule."""
    path, transitions = rollout
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), transitions)
    phase = jax.random.randint(jax.random.PRNGKey(3), (flat.reward.shape[0],), 0, path.shape[0] - 1)
    ends = relabel.relabel_at(Config(env=ENV), path, flat, phase)
    ghost_sac = SACConfig(obstacle_relabel_collision_terminal=False)
    ghost = relabel.relabel_at(Config(env=ENV, sac=ghost_sac), path, flat, phase)
    real = jax.tree.map(np.asarray, flat)
    reached = np.array(
        [abs(math.dist(real.next_obs[i, 39:42], ENV.goal) - ENV.goal_shell_radius) < ENV.goal_tolerance
         for i in range(len(phase))]
    )  # fmt: skip
    collided = np.array(
        [
            brute_force(ENV, real.next_obs[i], np.asarray(path)[int(phase[i]) + 1])[1]
            for i in range(len(phase))
        ]
    )
    assert (collided & ~reached).sum() > 0  # some rows are collisions only: the case that differs
    np.testing.assert_array_equal(np.asarray(ghost.terminal), reached.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(ends.terminal), (collided | reached).astype(np.float32))
    for name in ("obs", "next_obs", "cost"):
        np.testing.assert_array_equal(np.asarray(getattr(ghost, name)), np.asarray(getattr(ends, name)))
    assert float(np.asarray(ghost.cost)[collided].min()) == 1.0  # a collision is inside H: it costs


def test_per_link_costs(rollout):
    path, transitions = rollout
    cfg = Config(env=ENV, sac=SACConfig(per_link_lambda=True))
    real = jax.tree.map(lambda x: x[20], transitions)
    out = relabel.relabel_at(cfg, path, real, jnp.full((N_ENVS,), 20))
    np.testing.assert_array_equal(np.asarray(out.cost), np.asarray(task.link_costs(ENV, real.next_obs)))
    assert out.cost.shape == (N_ENVS, 6) and float(out.cost.sum()) > 0


def test_only_the_chosen_rows_change_and_phases_are_uniform(rollout):
    _, transitions = rollout
    cfg = Config(env=ENV)
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), transitions)  # 240 rows
    # A path whose x is its phase number, so each relabelled row says which phase it drew.
    steps = np.arange(321, dtype=np.float32)
    path = jnp.asarray(np.stack([steps, np.zeros_like(steps), np.zeros_like(steps)], axis=1))
    relabel_rows = jax.jit(relabel.relabel_rows, static_argnums=(0, 4, 5))
    seen = []
    for i in range(20):
        out = relabel_rows(cfg, path, flat, jax.random.PRNGKey(i), 100, 200)
        for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(flat)):
            np.testing.assert_array_equal(np.asarray(a)[:100], np.asarray(b)[:100])
            np.testing.assert_array_equal(np.asarray(a)[200:], np.asarray(b)[200:])
        phase = np.asarray(out.obs[100:200, 15])
        np.testing.assert_array_equal(np.asarray(out.next_obs[100:200, 15]), phase + 1)
        seen.append(phase)
    seen = np.concatenate(seen)  # 2,000 draws over the 320 phases 0..319: ~6 each
    assert seen.min() == 0 and seen.max() == 319 and len(np.unique(seen)) > 300
    assert np.abs(np.mean(seen) - 159.5) < 10


def test_lambda_steps_on_the_real_rows_only():
    """With a quarter of the batch relabelled, lambda moves exactly as on the first three quarters alone."""
    obs_size = 8
    base = SACConfig(hidden_sizes=(16, 16), lambda_update_every=1, lambda_init=0.5, cost_limit=0.1)
    relabelled = dataclasses.replace(base, obstacle_relabel_fraction=0.25)
    rng = np.random.default_rng(0)
    n = 32
    batch = replay.Transition(
        obs=rng.normal(size=(n, obs_size)).astype(np.float32),
        action=rng.uniform(-1, 1, size=(n, 6)).astype(np.float32),
        reward=rng.normal(size=n).astype(np.float32),
        cost=np.r_[np.zeros(20), np.ones(4), np.ones(8)].astype(np.float32),
        next_obs=rng.normal(size=(n, obs_size)).astype(np.float32),
        terminal=np.zeros(n, np.float32),
    )
    batch = jax.tree.map(jnp.asarray, batch)
    key = jax.random.PRNGKey(3)
    agent = init_agent(base, obs_size, 6, jax.random.PRNGKey(1))
    after, _ = make_update(relabelled, 6)(agent, batch, key)
    after_real, _ = make_update(base, 6)(agent, jax.tree.map(lambda x: x[:24], batch), key)
    np.testing.assert_allclose(after.lagrange_multiplier, after_real.lagrange_multiplier, rtol=1e-6)
    assert float(after.lagrange_multiplier) > float(agent.lagrange_multiplier)  # 4/24 > d


# The paper's observation, so that each case below is refused for its own reason.
PAPER_OBS = {"observe_obstacle_velocity": False}


@pytest.mark.parametrize(
    "env, sac",
    [
        ({}, {"obstacle_relabel_fraction": 1.0}),
        ({}, {"obstacle_relabel_fraction": -0.1}),
        ({}, {"obstacle_relabel_fraction": 0.5, "cost_batch_fraction": 0.5}),
        ({}, {"obstacle_relabel_fraction": 0.5}),  # the default observes a velocity; a path has none
        (
            {"obstacle_motion": "random_bounce"},
            {"obstacle_relabel_fraction": 0.5, "obstacle_relabel_radius": 0},
        ),
        ({"num_obstacles": 2, **PAPER_OBS}, {"obstacle_relabel_fraction": 0.5}),
        ({"cost_noise": "flip", **PAPER_OBS}, {"obstacle_relabel_fraction": 0.5}),
        ({}, {"obstacle_relabel_fraction": 0.5, "obstacle_relabel_collision_terminal": 1}),
    ],
)
def test_bad_relabel_settings_are_refused(env, sac):
    with pytest.raises(ConfigError, match="obstacle_relabel"):
        Config(env=EnvConfig(**env), sac=SACConfig(**sac))


def test_the_trainer_learns_from_relabelled_batches():
    """The real trainer with half of every batch relabelled: it learns, stays finite, and takes other steps
    than the same seed with real batches only."""
    train = TrainConfig(num_envs=8, steps_per_iteration=8, updates_per_step=1.0, buffer_size=4096,
                        warmup_steps=128, early_env_steps=0)  # fmt: skip
    agents = {}
    for fraction in (0.0, 0.5):
        sac = SACConfig(hidden_sizes=(16, 16), batch_size=64, obstacle_relabel_fraction=fraction)
        trainer = make_trainer(Config(env=ENV, sac=sac, train=train))
        state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
        iteration = jax.jit(trainer.iteration)
        for _ in range(4):
            state, metrics, _ = iteration(state)
        assert float(metrics["learning"]) == 1.0
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.agent))
        agents[fraction] = state.agent
    a, b = (np.asarray(ravel_pytree(agents[f].critic_params)[0]) for f in (0.0, 0.5))
    assert np.abs(a - b).max() > 1e-7


# -- random motion: encounters near the arm -------------------------------------------------------------

MOTION = dataclasses.replace(
    ENV, obstacle_motion="random_bounce", obstacle_speed_range=(0.004, 0.012), observe_obstacle_velocity=True
)


@pytest.fixture(scope="module")
def motion_rows():
    """Real transitions of the random-motion env (velocity observed), flattened: (rows, ...) leaves."""
    env = env_lib.SafeReachEnv(MOTION)
    state = env_lib.batch_reset(env, jax.random.PRNGKey(0), N_ENVS)
    step = jax.jit(jax.vmap(env.step))
    rows = []
    for key in jax.random.split(jax.random.PRNGKey(1), 40):
        action = jax.random.uniform(key, (N_ENVS, 6), minval=-1.0, maxval=1.0)
        nxt = step(state, action)
        rows.append(replay.Transition(obs=state.obs, action=action, reward=nxt.reward, cost=nxt.cost,
                                      next_obs=nxt.info["final_obs"],
                                      terminal=nxt.info["terminated"].astype(jnp.float32)))  # fmt: skip
        state = nxt
    return jax.tree.map(lambda *x: jnp.concatenate(x), *rows)  # 160 rows


def test_encounters_are_near_the_arm_and_match_the_task_by_brute_force(motion_rows):
    """Every relabelled row: its obstacle within the radius of one of its own points of L, a leg's speed,
    moved one step by its velocity; observation, cost and terminal as task.step_quantities gives them."""
    cfg = Config(env=MOTION)
    flat = motion_rows
    n = flat.obs.shape[0]
    out = jax.jit(relabel.relabel_rows, static_argnums=(0, 4, 5))(
        cfg, None, flat, jax.random.PRNGKey(5), 0, n
    )
    out = jax.tree.map(np.asarray, out)
    v_cols = task.velocity_slice(1, 0)
    layout = task.OBS_LAYOUT
    costs = []
    for i in range(n):
        centre = out.obs[i, layout["obstacle_pos"]]
        velocity = out.obs[i, v_cols] * MOTION.control_dt
        np.testing.assert_allclose(out.next_obs[i, v_cols], out.obs[i, v_cols])
        np.testing.assert_allclose(out.next_obs[i, layout["obstacle_pos"]], centre + velocity, atol=1e-6)
        assert 0.004 - 1e-6 <= np.linalg.norm(velocity) <= 0.012 + 1e-6
        points = np.asarray(flat.obs[i, layout["link_points"]]).reshape(6, 3)
        assert np.min(np.linalg.norm(points - centre, axis=1)) <= 0.6 + 1e-5
        # Brute force: the task's own quantities from the next observation's arm and the moved obstacle.
        nxt = np.asarray(flat.next_obs[i])
        q = task.step_quantities(MOTION, nxt[layout["link_points"]].reshape(6, 3).astype(np.float64),
                                 nxt[layout["arm_com"]], nxt[layout["qpos"]], nxt[layout["qvel"]],
                                 centre + velocity, np, velocity)  # fmt: skip
        np.testing.assert_allclose(out.next_obs[i], q.obs, atol=1e-5)
        assert out.cost[i] == q.cost
        assert out.terminal[i] == float(q.collided or q.reached_goal)
        # The arm's numbers are the real row's.
        np.testing.assert_array_equal(out.obs[i, :15], np.asarray(flat.obs[i, :15]))
        np.testing.assert_array_equal(out.action[i], np.asarray(flat.action[i]))
        costs.append(q.cost)
    # Encounters: many rows cost, some collide (the real rows near the arm almost never do).
    assert (
        0.2 < np.mean(costs) < 0.95 and out.terminal.sum() > 0 and float(np.asarray(flat.cost).mean()) < 0.2
    )


def test_the_trainer_runs_random_motion_with_encounters():
    train = TrainConfig(num_envs=8, steps_per_iteration=8, updates_per_step=1.0, buffer_size=4096,
                        warmup_steps=128, early_env_steps=0)  # fmt: skip
    sac = SACConfig(hidden_sizes=(16, 16), batch_size=64, obstacle_relabel_fraction=0.25)
    trainer = make_trainer(Config(env=MOTION, sac=sac, train=train))
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    iteration = jax.jit(trainer.iteration)
    for _ in range(4):
        state, metrics, _ = iteration(state)
    assert float(metrics["learning"]) == 1.0 and bool(metrics["all_finite"])
