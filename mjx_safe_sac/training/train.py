"""The compiled training loop: one ``iteration(train_state) -> (train_state, metrics, episodes)`` under jit.

One iteration, top to bottom:
  1. collect: a ``lax.scan`` of ``vector_steps_per_iteration`` vectorized env steps with the stochastic policy
     (uniform random actions until ``warmup_steps`` env steps have been taken);
  2. insert the iteration's transitions into the device replay buffer (a ring);
  3. a ``lax.scan`` of ``updates_per_iteration`` gradient updates on uniform samples of the buffer
     (skipped until the buffer holds ``max(warmup_steps, batch_size)`` transitions; during an early phase,
     ``early_env_steps``, the early phase's own number: a second program, which the host loop picks);
  4. reduce the iteration's metrics on the device.
The whole training state is one pytree, so it can be checkpointed whole and vmapped over seeds.
The host loop around it (``loop.run_loop``, for train.py and for an experiment's seeds) picks the
phase's program, logs, evaluates and checkpoints.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import PartitionSpec

from mjx_safe_sac.agents.losses import (
    AgentState,
    device_mean,
    device_sum,
    init_agent,
    make_update,
    policy_noise,
    softplus_beta,
)
from mjx_safe_sac.agents.networks import make_networks, sample_action
from mjx_safe_sac.config import Config
from mjx_safe_sac.envs import env as env_lib
from mjx_safe_sac.envs import task
from mjx_safe_sac.training import relabel, replay

TOTAL_KEYS = ("episodes", "violations", "collisions", "goals")
UPDATE_METRIC_KEYS = (
    "critic_loss",
    "q_mean",
    "cost_critic_loss",
    "qc_mean",
    "actor_loss",
    "entropy",
    "alpha",
    "lambda_loss",
)
EPISODE_KEYS = ("episode_return", "episode_length", "episode_violations", "collided", "reached_goal")


def per_link_keys(name: str) -> tuple[str, ...]:
    """The metric names of a per-link quantity: ``name_link0`` .. ``name_link5`` (points of L in order:
    the five link bodies' centres of mass, then the flange)."""
    return tuple(f"{name}_link{i}" for i in range(task.NUM_LINK_POINTS))


def per_link_metrics(name: str, values: jax.Array) -> dict[str, jax.Array]:
    """A (6,) per-link quantity as six scalar metrics (the logs and TensorBoard take scalars)."""
    return dict(zip(per_link_keys(name), values))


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
    "log_alpha",
    "alpha_opt",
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


# One compiled iteration: (train_state) -> (train_state, metrics, episodes).
Iteration = Callable[[TrainState], tuple[TrainState, dict, dict]]


class Trainer(NamedTuple):
    init: Callable[[jax.Array], TrainState]
    iteration: Iteration
    env: env_lib.SafeReachEnv
    # None on one device. Split over devices: a TrainState of NamedShardings, for jit's out_shardings and
    # for placing a restored checkpoint (buffer, env states and keys have a leading device axis).
    state_sharding: Any = None
    # The early phase's iteration (train.early_env_steps > 0): the same, with its own number of updates
    # and lambda clock (Config.early_phase). None without an early phase.
    early_iteration: Iteration | None = None


DEVICE_AXIS = "devices"


def device_mesh(num_devices: int) -> jax.sharding.Mesh:
    """A 1-D mesh of the first ``num_devices`` devices; a ValueError names the shortfall."""
    import numpy as np

    available = jax.devices()
    if num_devices > len(available):
        hint = (
            f" (on CPU, XLA_FLAGS=--xla_force_host_platform_device_count={num_devices} makes that many host "
            "devices)"
            if available[0].platform == "cpu"
            else ""
        )
        raise ValueError(f"{num_devices} devices asked for, {len(available)} available{hint}")
    return jax.sharding.Mesh(np.asarray(available[:num_devices]), (DEVICE_AXIS,))


def make_trainer(cfg: Config) -> Trainer:
    """Build the pure ``init(key)`` and ``iteration(state)`` functions (not yet jitted: the caller jits
    them, or vmaps them over seeds first, with ``xla_flags.iteration_compiler_options``).

    With ``train.devices`` > 1 the run is data parallel under ``shard_map``: each device steps its
    ``num_envs / devices`` envs, writes its own replay shard, samples ``batch_size / devices`` per update,
    and the update averages gradients over devices (losses.make_update), so the agent stays replicated.
    Episode counts and other metrics are summed over devices. ``devices`` = 1 is the plain program.
    With ``train.early_env_steps`` > 0 there is a second iteration, ``early_iteration``, which differs only
    in its number of updates and lambda's clock; the caller runs it while ``TrainConfig.in_early_phase``."""
    env = env_lib.SafeReachEnv(cfg.env)
    sac, train_cfg = cfg.sac, cfg.train
    n_envs, n_steps = train_cfg.num_envs, train_cfg.vector_steps_per_iteration
    n_devices = train_cfg.devices
    axis = DEVICE_AXIS if n_devices > 1 else None
    local_envs, local_capacity = n_envs // n_devices, train_cfg.buffer_size // n_devices
    local_batch = sac.batch_size // n_devices
    cost_rows = sac.cost_batch_rows(local_batch)  # 0: uniform batches
    relabel_rows = sac.relabel_batch_rows(local_batch)  # 0: no counterfactual obstacle phases
    # Each device's shard holds its own envs' transitions, so its share of the window is the newest of those.
    lambda_window = -(-sac.lambda_window_size // n_devices)  # 0: lambda steps on the batch's uniform rows
    # The rows given other obstacle phases: the last uniform ones, just before any cost rows.
    relabelled = slice(local_batch - cost_rows - relabel_rows, local_batch - cost_rows)
    # A path's period to draw phases from; random motion has none (relabel.encounters instead).
    path = (
        relabel.obstacle_path(cfg.env)
        if relabel_rows and cfg.env.obstacle_motion != "random_bounce"
        else None
    )
    obs_size, action_size = env.observation_size, env.action_size
    nets = make_networks(action_size, sac.hidden_sizes, sac.log_std_min, sac.log_std_max)  # the actor's
    per_link = sac.per_link_lambda
    learning_starts = max(train_cfg.warmup_steps, sac.batch_size)
    noisy = cfg.env.cost_noise != "none"
    # The episode records: the true counts, and with cost noise the observed (noisy) violation count too.
    episode_keys = EPISODE_KEYS + ((env_lib.OBSERVED_VIOLATIONS,) if noisy else ())

    total = functools.partial(device_sum, axis_name=axis)  # over devices (identity on one)
    mean = functools.partial(device_mean, axis_name=axis)

    def init(key: jax.Array) -> TrainState:
        k_agent, k_env, k_next = jax.random.split(key, 3)
        # The envs start as the one-device run's do, whatever the device count.
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, n_envs))
        buffer = replay.init_buffer(local_capacity, obs_size, action_size, sac.cost_shape)
        if axis is not None:  # a leading device axis on what each device keeps for itself
            env_state = jax.tree.map(lambda x: x.reshape((n_devices, local_envs) + x.shape[1:]), env_state)
            buffer = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_devices,) + x.shape), buffer)
            k_next = jax.random.split(k_next, n_devices)
        return TrainState(
            agent=init_agent(sac, obs_size, action_size, k_agent),
            buffer=buffer,
            env_state=env_state,
            key=k_next,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            totals={k: jnp.zeros((), jnp.float32) for k in TOTAL_KEYS},
        )

    def collect_step(
        carry: tuple[env_lib.State, jax.Array], key: jax.Array, actor_params: Any
    ) -> tuple[tuple[env_lib.State, jax.Array], tuple[replay.Transition, dict, jax.Array, jax.Array | None]]:
        env_state, env_steps = carry
        k_policy, k_random = jax.random.split(key)
        policy_action, _ = sample_action(nets.actor, actor_params, env_state.obs, k_policy)
        random_action = jax.random.uniform(k_random, policy_action.shape, minval=-1.0, maxval=1.0)
        action = jnp.where(env_steps < train_cfg.warmup_steps, random_action, policy_action)  # (N, 6)
        next_state = jax.vmap(env.step)(env_state, action)
        # Per link: each point of L's own indicator, from the observation the step scored (its any is the
        # env's cost; Config rules out cost noise here, so these are the true costs).
        link_costs = task.link_costs(cfg.env, next_state.info["final_obs"]) if per_link else None
        transition = replay.Transition(
            obs=env_state.obs,
            action=action,
            reward=next_state.reward,
            # the noisy cost under cost_noise (what is learned from), or the per-link costs (N, 6)
            cost=link_costs if per_link else env_lib.learner_cost(next_state),
            next_obs=next_state.info["final_obs"],
            terminal=next_state.info["terminated"].astype(jnp.float32),
        )
        episode = {"done": next_state.done, **{k: next_state.metrics[k] for k in episode_keys}}
        # The true cost as well: the violation counts never see the noise.
        return (next_state, env_steps + n_envs), (transition, episode, next_state.cost, link_costs)

    def run_updates(
        agent: AgentState, buffer: replay.ReplayBuffer, key: jax.Array, n_updates: int, update: Callable
    ) -> tuple[AgentState, dict]:
        def update_keys(key: jax.Array) -> dict[str, jax.Array]:
            keys = dict(zip(("sample", "update"), jax.random.split(key), strict=True))
            if relabel_rows:  # its own key, split off only then, so runs without it draw as they did
                keys["sample"], keys["relabel"] = jax.random.split(keys["sample"])
            if lambda_window:  # likewise
                keys["update"], keys["lambda"] = jax.random.split(keys["update"])
            return keys

        # Every update's draws before the scan, each from the key the update would draw it from (vmapped,
        # so the same numbers): XLA:CPU runs each draw as a loop with a cost per call (docs/performance.md).
        # The cost-balanced and relabelled rows draw inside, on their own keys.
        keys = jax.vmap(update_keys)(jax.random.split(key, n_updates))
        drawn = {
            "key": keys,
            "noise": jax.vmap(lambda k: policy_noise(k, local_batch, action_size))(keys["update"]),
        }
        if not cost_rows:
            drawn["slots"] = jax.vmap(lambda k: replay.sample_indices(buffer, k, local_batch))(keys["sample"])
        if lambda_window:
            lambda_rows = sac.lambda_batch_rows(local_batch)
            recent = lambda k: replay.recent_indices(buffer, k, lambda_rows, lambda_window)  # noqa: E731
            drawn["lambda_slots"] = jax.vmap(recent)(keys["lambda"])

        def one_update(agent: AgentState, drawn: dict) -> tuple[AgentState, dict]:
            keys = drawn["key"]
            if cost_rows:
                batch = replay.sample_cost_balanced(
                    buffer, keys["sample"], local_batch, cost_rows, sac.cost_batch_candidates
                )
            else:
                batch = replay.gather(buffer, drawn["slots"])
            if relabel_rows:
                batch = relabel.relabel_rows(
                    cfg, path, batch, keys["relabel"], relabelled.start, relabelled.stop
                )
            lambda_batch = replay.gather(buffer, drawn["lambda_slots"]) if lambda_window else None
            return update(agent, batch, keys["update"], lambda_batch, noise=drawn["noise"])

        return jax.lax.scan(one_update, agent, drawn)

    def local_iteration(ts: TrainState, n_updates: int, update: Callable) -> tuple[TrainState, dict, dict]:
        """One iteration on one device's share (all of it on one device)."""
        key, k_collect, k_update = jax.random.split(ts.key, 3)

        # 1. Collect: transitions and episode records have leaves (n_steps, n_envs, ...).
        (env_state, env_steps), (transitions, episodes, true_costs, link_costs) = jax.lax.scan(
            lambda carry, k: collect_step(carry, k, ts.agent.actor_params),
            (ts.env_state, ts.env_steps),
            jax.random.split(k_collect, n_steps),
        )

        # 2. Insert, flattening (steps, envs) into one batch of n_steps * local_envs.
        flat = jax.tree.map(lambda x: x.reshape((n_steps * local_envs,) + x.shape[2:]), transitions)
        buffer = replay.insert(ts.buffer, flat)

        # 3. Updates, once the buffer holds enough to learn from.
        def skip(agent: AgentState, buffer: replay.ReplayBuffer, key: jax.Array) -> tuple[AgentState, dict]:
            return agent, {k: jnp.zeros((n_updates,), jnp.float32) for k in UPDATE_METRIC_KEYS}

        if n_updates > 0:
            # Every shard holds the same count; pmin makes that one value for all devices' lax.cond.
            filled = buffer.size if axis is None else jax.lax.pmin(buffer.size, axis)
            ready = filled * n_devices >= learning_starts
            updates = functools.partial(run_updates, n_updates=n_updates, update=update)
            agent, update_metrics = jax.lax.cond(ready, updates, skip, ts.agent, buffer, k_update)
        else:
            ready = jnp.zeros((), bool)
            agent, update_metrics = skip(ts.agent, buffer, k_update)

        # 4. Metrics of this iteration, reduced on the device.
        done = episodes["done"]
        n_done = total(jnp.sum(done))
        per_episode = lambda x: total(jnp.sum(x * done)) / jnp.maximum(n_done, 1.0)  # noqa: E731
        collisions = total(jnp.sum(episodes["collided"] * done))
        goals = total(jnp.sum(episodes["reached_goal"] * done))
        violation_steps = total(jnp.sum(true_costs))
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
            "avg_reward_per_step": mean(jnp.mean(transitions.reward)),
            "violation_steps": violation_steps,
            "collisions": collisions,
            "goals": goals,
            "violation_free_episodes": total(jnp.sum(done * (episodes["episode_violations"] == 0))),
            # The steps whose cost the learner was told was 1 (only with cost noise: else violation_steps).
            **({"observed_violation_steps": total(jnp.sum(transitions.cost))} if noisy else {}),
            "cum_episodes": totals["episodes"],
            "cum_violations": totals["violations"],
            "cum_collisions": totals["collisions"],
            "cum_goals": totals["goals"],
            # Per link: the largest lambda_i here (a scalar for the progress line and the plots), each below.
            "lagrange_multiplier": jnp.max(agent.lagrange_multiplier),
            "softplus_lambda": jnp.max(softplus_beta(agent.lagrange_multiplier, sac.softplus_beta)),
            "learning": ready.astype(jnp.float32),
            **{k: jnp.mean(v) for k, v in update_metrics.items()},
        }
        if per_link:
            lam = agent.lagrange_multiplier
            metrics.update(per_link_metrics("violation_steps", total(jnp.sum(link_costs, axis=(0, 1)))))
            metrics.update(per_link_metrics("lagrange_multiplier", lam))
            metrics.update(per_link_metrics("softplus_lambda", softplus_beta(lam, sac.softplus_beta)))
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

    # Split over devices: what each device keeps for itself (buffer, envs, key) has a leading device
    # axis, sharded; the agent, counters and totals are replicated.
    own_fields = ("buffer", "env_state", "key")
    replicated, sharded = PartitionSpec(), PartitionSpec(axis)
    specs = TrainState(
        agent=replicated, buffer=sharded, env_state=sharded, key=sharded, env_steps=replicated,
        iteration=replicated, totals=replicated,
    )  # fmt: skip
    mesh = device_mesh(n_devices) if axis is not None else None

    def shard_iteration(local: Iteration) -> Iteration:
        """``local`` (one device's iteration) run on every device of the mesh under shard_map."""

        def per_device(ts: TrainState) -> tuple[TrainState, dict, dict]:
            # shard_map hands each device a leading axis of 1 on its own fields: drop it, and put it back.
            ts = ts.replace(**{f: jax.tree.map(lambda x: x[0], getattr(ts, f)) for f in own_fields})
            ts, metrics, episodes = local(ts)
            ts = ts.replace(**{f: jax.tree.map(lambda x: x[None], getattr(ts, f)) for f in own_fields})
            # Episode records (n_steps, local_envs) per device join on the env axis, in global env order, on
            # every device: the host logs them, and in a multi-process run a process sees only its own devices.
            episodes = jax.tree.map(lambda x: jax.lax.all_gather(x, axis, axis=1, tiled=True), episodes)
            return ts, metrics, episodes

        # The replication checker is off: MJX's zero-size arrays lose their device-varying type inside its
        # step (the agent, counters, metrics and episodes are replicated by construction: pmean'd gradients,
        # psum'd counts, gathered records).
        return jax.shard_map(
            per_device,
            mesh=mesh,
            in_specs=(specs,),
            out_specs=(specs, replicated, replicated),
            check_vma=False,
        )

    def build_iteration(phase: Config) -> Iteration:
        """One iteration with ``phase``'s number of updates, lambda clock and learner (``main_sac``: the
        late alpha, where set, after the early phase; the early phase's config has none); the rest is
        ``cfg``'s."""
        n_updates = phase.train.updates_per_iteration
        # lambda's clock: the env steps one lambda step stands for (Config.lambda_clock_scale).
        update = make_update(
            phase.main_sac,
            action_size,
            phase.log_prob_offset,
            axis,
            phase.lambda_clock_scale,
            phase.target_entropy,
        )
        local = functools.partial(local_iteration, n_updates=n_updates, update=update)
        if axis is None:
            return local
        return shard_iteration(local)

    sharding = None
    if mesh is not None:
        sharding = jax.tree.map(
            lambda spec: jax.sharding.NamedSharding(mesh, spec),
            specs,
            is_leaf=lambda x: isinstance(x, PartitionSpec),
        )
    early = cfg.early_phase()
    return Trainer(
        init=init,
        iteration=build_iteration(cfg),
        env=env,
        state_sharding=sharding,
        early_iteration=build_iteration(early) if early else None,
    )


def completed_episodes(episodes: dict, env_steps_before: int, num_envs: int) -> list[dict[str, float]]:
    """Host-side: the iteration's finished episodes as rows, in the order they ended.

    ``episodes`` holds numpy arrays (n_steps, n_envs); ``env_steps_before`` is the env-step count at the
    start of the iteration, so a row's ``env_steps`` is the count when its episode ended. A row has every
    record ``episodes`` holds besides ``done`` (EPISODE_KEYS, and the observed violations with cost noise).
    """
    import numpy as np

    done = np.asarray(episodes["done"]) > 0
    rows = []
    for t, e in zip(*np.nonzero(done)):
        row = {"env_steps": int(env_steps_before + (t + 1) * num_envs), "env": int(e)}
        for k in episodes:
            if k != "done":
                row[k] = float(episodes[k][t, e])
        rows.append(row)
    return rows
