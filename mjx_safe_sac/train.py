"""The compiled training loop: one ``iteration(train_state) -> (train_state, metrics, episodes)`` under jit.

One iteration, top to bottom:
  1. collect: a ``lax.scan`` of ``vector_steps_per_iteration`` vectorized env steps with the stochastic policy
     (uniform random actions until ``warmup_steps`` env steps have been taken);
  2. insert the iteration's transitions into the device replay buffer (a ring);
  3. a ``lax.scan`` of ``updates_per_iteration`` gradient updates on uniform samples of the buffer
     (skipped until the buffer holds ``max(warmup_steps, batch_size)`` transitions);
  4. reduce the iteration's metrics on the device.
The whole training state is one pytree, so it can be checkpointed whole and vmapped over seeds.
The Python loop around it (in the CLI) only logs and saves.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from mjx_safe_sac import env as env_lib
from mjx_safe_sac import replay
from mjx_safe_sac.config import Config
from mjx_safe_sac.losses import AgentState, init_agent, make_update, softplus_beta
from mjx_safe_sac.networks import make_networks, sample_action

TOTAL_KEYS = ("episodes", "violations", "collisions", "goals")
UPDATE_METRIC_KEYS = (
    "critic_loss",
    "q_mean",
    "cost_critic_loss",
    "qc_mean",
    "actor_loss",
    "entropy",
    "lambda_loss",
)
EPISODE_KEYS = ("episode_return", "episode_length", "episode_violations", "collided", "reached_goal")
# The agent's fields the non-finite guard checks (the int update counter cannot go non-finite).
FINITE_FIELDS = (
    "actor_params",
    "critic_params",
    "critic_target",
    "cost_critic_params",
    "cost_critic_target",
    "lagrange_multiplier",
    "actor_opt",
    "critic_opt",
    "cost_critic_opt",
    "lambda_opt",
)


@struct.dataclass
class TrainState:
    agent: AgentState
    buffer: replay.ReplayBuffer
    env_state: env_lib.State  # leaves (num_envs, ...)
    key: jax.Array
    env_steps: jax.Array  # () int32, env steps over all envs so far
    iteration: jax.Array  # () int32, iterations done
    totals: dict[str, jax.Array]  # cumulative episode counts, see TOTAL_KEYS (float32)


def tree_is_finite(tree: Any, xp: Any = jnp) -> Any:
    """True when every floating-point leaf of ``tree`` is free of NaN and Inf (``xp``: jnp or numpy)."""
    flags = [xp.all(xp.isfinite(x)) for x in jax.tree.leaves(tree) if xp.issubdtype(x.dtype, xp.floating)]
    return xp.all(xp.stack(flags)) if flags else xp.asarray(True)


def nonfinite_quantities(metrics: dict, agent: AgentState) -> list[str]:
    """Host-side, after the ``all_finite`` flag came back 0: name what went non-finite, losses first."""
    import numpy as np

    bad = [k for k in (*UPDATE_METRIC_KEYS, "lagrange_multiplier") if not np.isfinite(metrics[k])]
    host = jax.device_get(agent)
    return bad + [
        f for f in FINITE_FIELDS if f != "lagrange_multiplier" and not tree_is_finite(getattr(host, f), np)
    ]


class Trainer(NamedTuple):
    init: Callable[[jax.Array], TrainState]
    iteration: Callable[[TrainState], tuple[TrainState, dict, dict]]
    env: env_lib.SafeReachEnv


def make_trainer(cfg: Config) -> Trainer:
    """Build the pure ``init(key)`` and ``iteration(state)`` functions (not yet jitted: the caller jits
    them, or vmaps them over seeds first)."""
    env = env_lib.SafeReachEnv(cfg.env)
    sac, tc = cfg.sac, cfg.train
    n_envs, n_steps, n_updates = tc.num_envs, tc.vector_steps_per_iteration, tc.updates_per_iteration
    obs_size, action_size = env.observation_size, env.action_size
    nets = make_networks(action_size, sac.hidden_sizes, sac.log_std_min, sac.log_std_max)
    # lambda's rate per lambda step, from its rate per env step (the env-step clock, Config docs).
    update = make_update(sac, action_size, cfg.lambda_learning_rate_per_step, cfg.log_prob_offset)
    learning_starts = max(tc.warmup_steps, sac.batch_size)

    def init(key: jax.Array) -> TrainState:
        k_agent, k_env, k_next = jax.random.split(key, 3)
        return TrainState(
            agent=init_agent(sac, obs_size, action_size, k_agent),
            buffer=replay.init_buffer(tc.buffer_size, obs_size, action_size),
            env_state=jax.vmap(env.reset)(jax.random.split(k_env, n_envs)),
            key=k_next,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            totals={k: jnp.zeros((), jnp.float32) for k in TOTAL_KEYS},
        )

    def collect_step(
        carry: tuple[env_lib.State, jax.Array], key: jax.Array, actor_params: Any
    ) -> tuple[tuple[env_lib.State, jax.Array], tuple[replay.Transition, dict]]:
        env_state, env_steps = carry
        k_policy, k_random = jax.random.split(key)
        policy_action, _ = sample_action(nets.actor, actor_params, env_state.obs, k_policy)
        random_action = jax.random.uniform(k_random, policy_action.shape, minval=-1.0, maxval=1.0)
        action = jnp.where(env_steps < tc.warmup_steps, random_action, policy_action)  # (N, 6)
        next_state = jax.vmap(env.step)(env_state, action)
        transition = replay.Transition(
            obs=env_state.obs,
            action=action,
            reward=next_state.reward,
            cost=next_state.cost,
            next_obs=next_state.info["final_obs"],
            terminal=next_state.info["terminated"].astype(jnp.float32),
        )
        episode = {"done": next_state.done, **{k: next_state.metrics[k] for k in EPISODE_KEYS}}
        return (next_state, env_steps + n_envs), (transition, episode)

    def run_updates(
        agent: AgentState, buffer: replay.ReplayBuffer, key: jax.Array
    ) -> tuple[AgentState, dict]:
        def one_update(agent: AgentState, key: jax.Array) -> tuple[AgentState, dict]:
            k_sample, k_update = jax.random.split(key)
            batch = replay.sample(buffer, k_sample, sac.batch_size)
            return update(agent, batch, k_update)

        return jax.lax.scan(one_update, agent, jax.random.split(key, n_updates))

    def iteration(ts: TrainState) -> tuple[TrainState, dict, dict]:
        key, k_collect, k_update = jax.random.split(ts.key, 3)

        # 1. Collect: transitions and episode records have leaves (n_steps, n_envs, ...).
        (env_state, env_steps), (transitions, episodes) = jax.lax.scan(
            lambda carry, k: collect_step(carry, k, ts.agent.actor_params),
            (ts.env_state, ts.env_steps),
            jax.random.split(k_collect, n_steps),
        )

        # 2. Insert, flattening (steps, envs) into one batch of n_steps * n_envs.
        flat = jax.tree.map(lambda x: x.reshape((n_steps * n_envs,) + x.shape[2:]), transitions)
        buffer = replay.insert(ts.buffer, flat)

        # 3. Updates, once the buffer holds enough to learn from.
        def skip(agent: AgentState, buffer: replay.ReplayBuffer, key: jax.Array) -> tuple[AgentState, dict]:
            return agent, {k: jnp.zeros((n_updates,), jnp.float32) for k in UPDATE_METRIC_KEYS}

        if n_updates > 0:
            ready = buffer.size >= learning_starts
            agent, update_metrics = jax.lax.cond(ready, run_updates, skip, ts.agent, buffer, k_update)
        else:
            ready = jnp.zeros((), bool)
            agent, update_metrics = skip(ts.agent, buffer, k_update)

        # 4. Metrics of this iteration, reduced on the device.
        done = episodes["done"]
        n_done = jnp.sum(done)
        per_episode = lambda x: jnp.sum(x * done) / jnp.maximum(n_done, 1.0)  # noqa: E731
        collisions = jnp.sum(episodes["collided"] * done)
        goals = jnp.sum(episodes["reached_goal"] * done)
        violation_steps = jnp.sum(transitions.cost)
        totals = {
            "episodes": ts.totals["episodes"] + n_done,
            "violations": ts.totals["violations"] + violation_steps,
            "collisions": ts.totals["collisions"] + collisions,
            "goals": ts.totals["goals"] + goals,
        }
        metrics = {
            "iteration": ts.iteration + 1,
            "env_steps": env_steps,
            "updates": agent.update_count,
            "episodes": n_done,
            "episode_return": per_episode(episodes["episode_return"]),
            "episode_length": per_episode(episodes["episode_length"]),
            "avg_reward_per_step": jnp.mean(transitions.reward),
            "violation_steps": violation_steps,
            "collisions": collisions,
            "goals": goals,
            "violation_free_episodes": jnp.sum(done * (episodes["episode_violations"] == 0)),
            "cum_episodes": totals["episodes"],
            "cum_violations": totals["violations"],
            "cum_collisions": totals["collisions"],
            "cum_goals": totals["goals"],
            "lagrange_multiplier": agent.lagrange_multiplier,
            "softplus_lambda": softplus_beta(agent.lagrange_multiplier, sac.softplus_beta),
            "learning": ready.astype(jnp.float32),
            **{k: jnp.mean(v) for k, v in update_metrics.items()},
        }
        # One cheap flag for the host's non-finite guard: losses, lambda, every parameter and optimizer
        # state. The host names the culprit only when it is 0 (see nonfinite_quantities).
        metrics["all_finite"] = jnp.logical_and(
            tree_is_finite([metrics[k] for k in UPDATE_METRIC_KEYS]),
            tree_is_finite([getattr(agent, f) for f in FINITE_FIELDS]),
        ).astype(jnp.float32)
        new_state = TrainState(
            agent=agent,
            buffer=buffer,
            env_state=env_state,
            key=key,
            env_steps=env_steps,
            iteration=ts.iteration + 1,
            totals=totals,
        )
        return new_state, metrics, episodes

    return Trainer(init=init, iteration=iteration, env=env)


def completed_episodes(episodes: dict, env_steps_before: int, num_envs: int) -> list[dict[str, float]]:
    """Host-side: the iteration's finished episodes as rows, in the order they ended.

    ``episodes`` holds numpy arrays (n_steps, n_envs); ``env_steps_before`` is the env-step count at the
    start of the iteration, so a row's ``env_steps`` is the count when its episode ended.
    """
    import numpy as np

    done = np.asarray(episodes["done"]) > 0
    rows = []
    for t, e in zip(*np.nonzero(done)):
        row = {"env_steps": int(env_steps_before + (t + 1) * num_envs), "env": int(e)}
        for k in EPISODE_KEYS:
            row[k] = float(episodes[k][t, e])
        rows.append(row)
    return rows
