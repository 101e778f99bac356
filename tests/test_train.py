"""The compiled training iteration: compiles once, is deterministic, learns, and stores what it saw.

The environment is made eventful on purpose: the obstacle sweeps through the arm's home pose (each env
at its own phase) and episodes are cut at 64 steps, so one short run has collisions, hazard violations
and truncations to count and to find in the replay buffer.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac.agents.networks import make_networks
from mjx_safe_sac.config import HOME_EE, Config, EnvConfig, SACConfig, TrainConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.training.train import completed_episodes, make_trainer

MAX_STEPS = 64
CFG = Config(
    sac=SACConfig(hidden_sizes=(32, 32), batch_size=64, learning_rate=1e-3),
    train=TrainConfig(
        num_envs=8, steps_per_iteration=8, updates_per_step=1.0, buffer_size=4096, warmup_steps=256, seed=3
    ),
    env=EnvConfig(
        max_episode_steps=MAX_STEPS,
        # From the goal to the home end effector: the obstacle's path runs through the home pose.
        obstacle_start_offset=tuple(h - g for h, g in zip(HOME_EE, EnvConfig().goal)),
        obstacle_phase="random",
    ),
)
ITERATIONS = 60  # 3,840 env steps (all still in the 4,096-slot buffer), 456 updates
N = CFG.train.num_envs


def run(init, iteration, iterations=ITERATIONS, seed=3):
    """``iterations`` iterations from ``init(seed)``: the final state, the metric rows, the finished
    episodes as ``completed_episodes`` rows, and the number of ``done`` flags the iterations returned."""
    state = init(jax.random.PRNGKey(seed))
    rows, finished, dones = [], [], 0
    for _ in range(iterations):
        before = int(state.env_steps)
        state, metrics, episodes = iteration(state)
        episodes = jax.device_get(episodes)
        rows.append(jax.device_get(metrics))
        finished += completed_episodes(episodes, before, N)
        dones += int(np.sum(episodes["done"]))
    return state, rows, finished, dones


@pytest.fixture(scope="module")
def compiled():
    trainer = make_trainer(CFG)
    return trainer, jax.jit(trainer.init), jax.jit(trainer.iteration, donate_argnums=0)


@pytest.fixture(scope="module")
def two_runs(compiled):
    _, init, iteration = compiled
    return run(init, iteration), run(init, iteration)


def test_iteration_compiles_once(compiled, two_runs):
    _, init, iteration = compiled
    assert iteration._cache_size() == 1
    assert init._cache_size() == 1


def test_same_seed_same_run(two_runs):
    (state_a, rows_a, *_), (state_b, rows_b, *_) = two_runs
    for ra, rb in zip(rows_a, rows_b, strict=True):
        assert ra.keys() == rb.keys()
        for k in ra:
            np.testing.assert_array_equal(ra[k], rb[k], err_msg=k)
    for a, b in zip(jax.tree.leaves(state_a), jax.tree.leaves(state_b), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_different_seed_differs(compiled):
    """Seeds 3 and 4, each after the same two iterations (still warm-up): different networks, obstacle
    phases and random actions."""
    _, init, iteration = compiled
    first, second = (jax.device_get(init(jax.random.PRNGKey(s))) for s in (3, 4))
    for part in ("actor_params", "critic_params", "cost_critic_params"):
        a, b = jax.tree.leaves(getattr(first.agent, part)), jax.tree.leaves(getattr(second.agent, part))
        assert not all(np.array_equal(x, y) for x, y in zip(a, b, strict=True)), part
    assert not np.array_equal(first.env_state.info["obstacle_pos"], second.env_state.info["obstacle_pos"])
    (a, *_), (b, *_) = (run(init, iteration, iterations=2, seed=s) for s in (3, 4))
    assert int(a.buffer.size) == int(b.buffer.size) == 2 * CFG.train.env_steps_per_iteration
    actions_a, actions_b = np.asarray(a.buffer.data.action), np.asarray(b.buffer.data.action)
    assert not np.any(np.all(actions_a[: int(a.buffer.size)] == actions_b[: int(b.buffer.size)], axis=-1))


@pytest.fixture(scope="module")
def evaluation(compiled):
    """A fixed evaluation: 128 steps of 8 envs from the same reset, the mean reward per step of the
    deterministic policy (tanh of the mean) or, with ``uniform``, of uniform random actions."""
    trainer, _, _ = compiled
    env = trainer.env
    actor = make_networks(env.action_size, CFG.sac.hidden_sizes).actor

    @jax.jit
    def mean_reward(actor_params, uniform):
        key_reset, key_actions = jax.random.split(jax.random.PRNGKey(123))
        state = jax.vmap(env.reset)(jax.random.split(key_reset, 8))

        def step(state, key):
            mean, _ = actor.apply(actor_params, state.obs)
            noise = jax.random.uniform(key, mean.shape, minval=-1.0, maxval=1.0)
            state = jax.vmap(env.step)(state, jnp.where(uniform, noise, jnp.tanh(mean)))
            return state, state.reward

        _, rewards = jax.lax.scan(step, state, jax.random.split(key_actions, 128))
        return jnp.mean(rewards)

    return lambda params, uniform=False: float(mean_reward(params, uniform))


def test_learning_is_real(compiled, two_runs, evaluation):
    """After 456 updates the deterministic policy collects clearly more reward on a fixed evaluation
    than uniform random actions and than the same actor before training, in the median of seeds 3-5 (one
    tiny run can stall: seed 3 does with the default observation, seeds 4 and 5 learn)."""
    _, init, iteration = compiled
    (state, rows, *_), _ = two_runs
    learning = [r for r in rows if r["learning"]]
    # Updates start in the iteration whose insert brings the buffer to the 256 warm-up steps: the 4th.
    assert len(learning) == ITERATIONS - 3 and [r["learning"] for r in rows[:4]] == [0, 0, 0, 1]
    assert int(state.agent.update_count) == len(learning) * CFG.train.updates_per_iteration
    assert rows[-1]["env_steps"] == ITERATIONS * CFG.train.env_steps_per_iteration

    gains = []
    for seed in (3, 4, 5):
        trained = state if seed == 3 else run(init, iteration, seed=seed)[0]
        untrained = jax.device_get(init(jax.random.PRNGKey(seed)).agent.actor_params)
        learned = evaluation(trained.agent.actor_params)
        gains.append(learned - max(evaluation(untrained), evaluation(untrained, uniform=True)))
    assert np.median(gains) > 0.1, gains
    # Violations keep the batch cost above the limit d, so lambda has risen from its initial value.
    assert rows[-1]["lagrange_multiplier"] > CFG.sac.lambda_init + 0.05


def test_cumulative_counts_match_a_recount(two_runs):
    """The totals, recounted from what the run left behind: the finished episodes' rows, the ``done``
    flags, the transitions in the replay buffer and the episodes still running at the end."""
    (state, rows, finished, dones), _ = two_runs
    last = rows[-1]
    assert len(finished) == dones == last["cum_episodes"] == float(state.totals["episodes"])
    assert last["cum_collisions"] == sum(e["collided"] for e in finished) > 0
    assert last["cum_goals"] == sum(e["reached_goal"] for e in finished)

    buffer = jax.device_get(state.buffer)
    stored = int(buffer.size)
    assert stored == ITERATIONS * CFG.train.env_steps_per_iteration  # every transition is still there
    assert last["cum_violations"] == np.sum(buffer.data.cost[:stored]) > 0
    # The same violations split by episode: the finished ones, and the running totals of the unfinished.
    running = state.env_state.metrics["episode_violations"] * (1 - state.env_state.done)
    assert last["cum_violations"] == sum(e["episode_violations"] for e in finished) + float(np.sum(running))
    terminal = [e for e in finished if e["collided"] or e["reached_goal"]]
    assert np.sum(buffer.data.terminal[:stored]) == len(terminal)


def test_buffer_bootstraps_through_truncations_only(two_runs):
    """Walk each env's transitions through the buffer (rows are stored step by step, env by env) and
    recount its episodes from the observations alone: the stored ``next_obs`` is where the step went,
    before the reset; ``terminal`` is 1 after a collision or the goal and 0 after the time limit, so the
    critics bootstrap through truncations only."""
    (state, *_), _ = two_runs
    data = jax.device_get(state.buffer.data)
    stored = int(state.buffer.size)
    cfg, layout = CFG.env, task.OBS_LAYOUT
    home = np.asarray(cfg.home_qpos, np.float32)
    kinds = {"continue": 0, "collision": 0, "goal": 0, "truncation": 0}
    for env in range(N):
        length = 0
        for i in range(env, stored - N, N):
            obs, nxt, after = data.obs[i], data.next_obs[i], data.obs[i + N]
            # next_obs holds the joint angles this step's action led to, not the pose of a reset.
            delta = cfg.action_scale * np.clip(data.action[i], -1.0, 1.0)
            turned = np.angle(np.exp(1j * (nxt[layout["qpos"]] - obs[layout["qpos"]])))  # mod 2 pi
            np.testing.assert_allclose(turned, delta, atol=2e-5, err_msg=f"row {i}")
            points = nxt[layout["link_points"]].reshape(-1, 3)
            centre_dist = np.linalg.norm(points - nxt[layout["obstacle_pos"]], axis=-1)
            collided = bool(np.any(centre_dist < cfg.obstacle_radius))
            goal = bool(np.linalg.norm(points[-1] - np.asarray(cfg.goal)) < cfg.goal_tolerance)
            length += 1
            ended = collided or goal or length == MAX_STEPS
            assert data.terminal[i] == float(collided or goal), f"row {i}"
            if ended:
                # The env went home; the stored next_obs is still the pose before the reset.
                np.testing.assert_allclose(after[layout["qpos"]], home, atol=1e-6)
                assert np.all(after[layout["qvel"]] == 0)
                assert not np.array_equal(nxt, after), f"row {i}"
                kind = "collision" if collided else "goal" if goal else "truncation"
                length = 0
            else:
                np.testing.assert_array_equal(nxt, after, err_msg=f"row {i}")
                kind = "continue"
            kinds[kind] += 1
    assert kinds["collision"] > 0 and kinds["truncation"] > 0 and kinds["continue"] > 1000, kinds
