"""Run by tests/test_data_parallel.py in a fresh process with two XLA host devices (JAX fixes its device
count when it starts, so the test process itself cannot have them). Prints one JSON object of measured
differences and facts; the test asserts on them."""

from __future__ import annotations

import json
import os

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
).strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mjx_safe_sac  # noqa: E402,F401  (sets the XLA flags before JAX starts)
from mjx_safe_sac.agents.losses import init_agent, make_update  # noqa: E402
from mjx_safe_sac.config import Config, EnvConfig, SACConfig, TrainConfig  # noqa: E402
from mjx_safe_sac.training.replay import Transition  # noqa: E402
from mjx_safe_sac.training.train import DEVICE_AXIS, device_mesh, make_trainer  # noqa: E402

# shard_map's specs: the agent and key on every device, a batch split over them.
REPLICATED, SPLIT = jax.sharding.PartitionSpec(), jax.sharding.PartitionSpec(DEVICE_AXIS)
SAC = SACConfig(batch_size=64, hidden_sizes=(32, 32))
OBS, ACT = 48, 6


def max_diff(a, b) -> float:
    return max(
        float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )


def random_batch(key: jax.Array, n: int) -> Transition:
    ks = jax.random.split(key, 6)
    cost = (jax.random.uniform(ks[3], (n,)) < 0.3).astype(jnp.float32)
    return Transition(
        obs=jax.random.normal(ks[0], (n, OBS)),
        action=jax.random.uniform(ks[1], (n, ACT), minval=-1, maxval=1),
        reward=jax.random.normal(ks[2], (n,)),
        cost=cost,
        next_obs=jax.random.normal(ks[4], (n, OBS)),
        terminal=(jax.random.uniform(ks[5], (n,)) < 0.1).astype(jnp.float32),
    )


def one_update_checks() -> dict:
    """One update, data parallel against one device, where the two must agree."""
    agent = init_agent(SAC, OBS, ACT, jax.random.PRNGKey(1))
    agent = agent.replace(update_count=jnp.ones((), jnp.int32))  # the next update takes a lambda step
    key = jax.random.PRNGKey(2)
    half = random_batch(jax.random.PRNGKey(3), 32)
    other = random_batch(jax.random.PRNGKey(4), 32)  # for the lambda check
    single = jax.jit(make_update(SAC, ACT, lambda_clock_scale=10.0))
    parallel = make_update(SAC, ACT, axis_name=DEVICE_AXIS, lambda_clock_scale=10.0)
    mesh = device_mesh(2)

    def sharded(batch_a: Transition, batch_b: Transition):
        # Device i gets batch i (stacked on a leading device axis), both the same key.
        stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), batch_a, batch_b)

        def body(agent, batch, key):
            new, metrics = parallel(agent, jax.tree.map(lambda x: x[0], batch), key)
            return new, metrics

        fn = jax.shard_map(
            body,
            mesh=mesh,
            in_specs=(REPLICATED, SPLIT, REPLICATED),
            out_specs=(REPLICATED, REPLICATED),
            check_vma=False,
        )
        return jax.jit(fn)(agent, stacked, key)

    # Same half-batch and key on both devices: the averaged network gradient is that batch's own, so the
    # networks step exactly as one device does on it.
    same, _ = sharded(half, half)
    alone, _ = single(agent, half, key)
    nets = ("actor_params", "critic_params", "cost_critic_params", "critic_target", "cost_critic_target")
    return {
        "same_batch_network_diff": max(max_diff(getattr(same, f), getattr(alone, f)) for f in nets),
        "same_batch_lambda": [float(same.lagrange_multiplier), float(alone.lagrange_multiplier)],
        **lambda_sum_check(agent, key, other, mesh),
    }


def lambda_sum_check(agent, key: jax.Array, batch: Transition, mesh) -> dict:
    """lambda's gradient over the devices is the whole batch's SUM (its loss sums c - d), not the mean.
    Adam's first step is lr times the gradient's sign, so the sign is made to tell the two apart: with no
    cost in the batch the loss gradient is g = sigmoid(beta lambda) n d > 0 (lambda should fall), and a
    weight decay between g/2 and g (it adds wd * lambda < 0) flips the step's direction for the mean only."""
    batch = batch._replace(cost=jnp.zeros_like(batch.cost))  # 32 transitions per device, 64 in all
    lam = float(agent.lagrange_multiplier)
    grad_sum = float(jax.nn.sigmoid(SAC.softplus_beta * lam)) * 64 * SAC.cost_limit
    cfg = SACConfig(batch_size=64, hidden_sizes=(32, 32), lambda_weight_decay=0.75 * grad_sum / abs(lam))
    parallel = make_update(cfg, ACT, axis_name=DEVICE_AXIS, lambda_clock_scale=10.0)
    fn = jax.shard_map(
        lambda agent, batch, key: parallel(agent, jax.tree.map(lambda x: x[0], batch), key),
        mesh=mesh, in_specs=(REPLICATED, SPLIT, REPLICATED), out_specs=(REPLICATED, REPLICATED),
        check_vma=False,
    )  # fmt: skip
    stacked = jax.tree.map(lambda x: jnp.stack([x, x]), batch)
    split, _ = jax.jit(fn)(agent, stacked, key)
    whole = jax.tree.map(lambda x: jnp.concatenate([x, x]), batch)
    full, _ = jax.jit(make_update(cfg, ACT, lambda_clock_scale=10.0))(agent, whole, key)
    return {"split_lambda": float(split.lagrange_multiplier), "whole_batch_lambda": float(full.lagrange_multiplier),
            "lambda_before": lam}  # fmt: skip


def run_checks() -> dict:
    """A few learning iterations of the whole trainer split over two devices."""
    cfg = Config(
        train=TrainConfig(
            num_envs=8,
            steps_per_iteration=8,
            updates_per_step=1.0,
            buffer_size=4096,
            warmup_steps=128,
            devices=2,
        ),
        sac=SAC,
        env=EnvConfig(max_episode_steps=20),  # episodes end (by truncation) within the run
    )
    trainer = make_trainer(cfg)
    state = jax.jit(trainer.init, out_shardings=trainer.state_sharding)(jax.random.PRNGKey(0))
    iteration = jax.jit(trainer.iteration)
    done, iterations = 0, 6
    for _ in range(iterations):
        state, metrics, episodes = iteration(state)
        done += int(np.sum(np.asarray(episodes["done"])))
    replicated = all(
        all(
            np.array_equal(np.asarray(leaf.addressable_shards[0].data), np.asarray(s.data))
            for s in leaf.addressable_shards
        )
        for leaf in jax.tree.leaves(state.agent)
    )
    return {
        "agent_replicated": replicated,
        "agent_shards": len(jax.tree.leaves(state.agent)[0].addressable_shards),
        "env_steps": int(state.env_steps),
        "updates": int(state.agent.update_count),
        "learning": float(metrics["learning"]),
        "episodes_shape": list(np.asarray(episodes["done"]).shape),
        "episode_rows": done,
        "cum_episodes": float(metrics["cum_episodes"]),
        "buffer_shape": list(state.buffer.data.obs.shape),
        "buffer_sizes": np.asarray(state.buffer.size).tolist(),
        "all_finite": float(metrics["all_finite"]),
    }


if __name__ == "__main__":
    print(json.dumps({"devices": jax.device_count(), **one_update_checks(), **run_checks()}))
