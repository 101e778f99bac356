"""Actor and critics (flax linen): a tanh-squashed Gaussian policy, twin reward critics, one cost critic
(with one head per link under per_link_lambda)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

KERNEL_INITS = {
    "default": nn.initializers.lecun_normal(),  # flax's own default for Dense
    "xavier": nn.initializers.xavier_uniform(),  # torch's xavier_uniform_, as the original code used
}


class MLP(nn.Module):
    hidden_sizes: Sequence[int]
    out_size: int
    weight_init: str = "default"  # a key of KERNEL_INITS; biases start at zero either way

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel_init = KERNEL_INITS[self.weight_init]
        for size in self.hidden_sizes:
            x = nn.relu(nn.Dense(size, kernel_init=kernel_init)(x))
        return nn.Dense(self.out_size, kernel_init=kernel_init)(x)


class Actor(nn.Module):
    """Gaussian over pre-squash actions: returns (mean, log_std), each (..., action_size)."""

    hidden_sizes: Sequence[int]
    action_size: int
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    weight_init: str = "default"

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden_sizes, 2 * self.action_size, self.weight_init)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class TwinQ(nn.Module):
    """Two independent Q-functions of (obs, action): returns (2, ...)."""

    hidden_sizes: Sequence[int]
    weight_init: str = "default"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return jnp.stack([MLP(self.hidden_sizes, 1, self.weight_init)(x)[..., 0] for _ in range(2)])


class CostQ(nn.Module):
    """Expected discounted cost of (obs, action): returns (...), or (..., heads) with ``heads`` > 1 (one
    network whose last layer has a head per cost, for per_link_lambda)."""

    hidden_sizes: Sequence[int]
    weight_init: str = "default"
    heads: int = 1

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        out = MLP(self.hidden_sizes, self.heads, self.weight_init)(jnp.concatenate([obs, action], axis=-1))
        return out[..., 0] if self.heads == 1 else out


class Networks(NamedTuple):
    actor: Actor
    critic: TwinQ
    cost_critic: CostQ


def make_networks(
    action_size: int,
    hidden_sizes: Sequence[int],
    log_std_min: float = -20.0,
    log_std_max: float = 2.0,
    weight_init: str = "default",
    cost_heads: int = 1,
) -> Networks:
    """The three networks; ``weight_init`` changes how ``.init`` draws weights, not what ``.apply`` does;
    ``cost_heads`` is the cost critic's outputs (SACConfig.num_costs)."""
    sizes = tuple(hidden_sizes)
    return Networks(
        actor=Actor(sizes, action_size, log_std_min, log_std_max, weight_init),
        critic=TwinQ(sizes, weight_init),
        cost_critic=CostQ(sizes, weight_init, cost_heads),
    )


def sample_action(actor: Actor, params: dict, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Reparameterized sample a = tanh(mean + std * eps) and its log-probability under the squashed policy."""
    eps = jax.random.normal(key, (*obs.shape[:-1], actor.action_size), obs.dtype)
    return noisy_action(actor, params, obs, eps)


def noisy_action(actor: Actor, params: dict, obs: jax.Array, eps: jax.Array) -> tuple[jax.Array, jax.Array]:
    """sample_action with its standard-normal noise ``eps`` (..., action_size) given: the same action and
    log-probability as sample_action(key) when eps = jax.random.normal(key, ...)."""
    mean, log_std = actor.apply(params, obs)
    std = jnp.exp(log_std)
    pre_tanh = mean + std * eps
    gaussian_log_prob = -0.5 * (eps**2 + jnp.log(2 * jnp.pi)) - log_std
    # log(1 - tanh(u)^2) in a form that stays finite for large |u|.
    log_det = 2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    log_prob = jnp.sum(gaussian_log_prob - log_det, axis=-1)
    return jnp.tanh(pre_tanh), log_prob


def deterministic_action(actor: Actor, params: dict, obs: jax.Array) -> jax.Array:
    """The evaluation action: tanh of the mean."""
    mean, _ = actor.apply(params, obs)
    return jnp.tanh(mean)
