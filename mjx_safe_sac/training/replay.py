"""A replay buffer that lives on the device: fixed-capacity arrays, a moving cursor, jittable throughout.

Inserting writes only the new rows at ``(cursor + i) % capacity`` (a scatter), so a full buffer costs the
size of the insert, not of the buffer (Brax's roll-based buffer copies everything on every insert).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

# Defined with the agent, which reads it; replay.Transition is importable too.
from mjx_safe_sac.agents.batch import Transition


@struct.dataclass
class ReplayBuffer:
    data: Transition  # each leaf (capacity, ...)
    cursor: jax.Array  # () int32, the next slot to write
    size: jax.Array  # () int32, filled slots (<= capacity)

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def init_buffer(
    capacity: int, obs_size: int, action_size: int, cost_shape: tuple[int, ...] = ()
) -> ReplayBuffer:
    """An empty buffer; ``cost_shape`` is one transition's cost (SACConfig.cost_shape: () or (6,))."""
    zeros = jnp.zeros
    return ReplayBuffer(
        data=Transition(
            obs=zeros((capacity, obs_size), jnp.float32),
            action=zeros((capacity, action_size), jnp.float32),
            reward=zeros((capacity,), jnp.float32),
            cost=zeros((capacity, *cost_shape), jnp.float32),
            next_obs=zeros((capacity, obs_size), jnp.float32),
            terminal=zeros((capacity,), jnp.float32),
        ),
        cursor=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def insert(buffer: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    """Write a batch of transitions (leading axis n <= capacity), wrapping around the end."""
    n = batch.reward.shape[0]
    if n > buffer.capacity:
        raise ValueError(f"cannot insert {n} transitions into a buffer of capacity {buffer.capacity}")
    slots = (buffer.cursor + jnp.arange(n, dtype=jnp.int32)) % buffer.capacity
    data = jax.tree.map(lambda store, new: store.at[slots].set(new.astype(store.dtype)), buffer.data, batch)
    return ReplayBuffer(
        data=data,
        cursor=(buffer.cursor + n) % buffer.capacity,
        size=jnp.minimum(buffer.size + n, buffer.capacity),
    )


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """Uniform sample (with replacement) over the filled slots only. Needs size > 0."""
    return gather(buffer, sample_indices(buffer, key, batch_size))


def sample_indices(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> jax.Array:
    """The slots ``sample`` reads: (batch_size,) int32, uniform over the filled slots."""
    return jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))


def gather(buffer: ReplayBuffer, idx: jax.Array) -> Transition:
    """The transitions in slots ``idx``."""
    return jax.tree.map(lambda store: store[idx], buffer.data)


def sample_recent(buffer: ReplayBuffer, key: jax.Array, batch_size: int, window: int) -> Transition:
    """Uniform sample (with replacement) over the last ``window`` transitions written (all of them while
    fewer are filled). Needs size > 0."""
    return gather(buffer, recent_indices(buffer, key, batch_size, window))


def recent_indices(buffer: ReplayBuffer, key: jax.Array, batch_size: int, window: int) -> jax.Array:
    """The slots ``sample_recent`` reads: (batch_size,) int32, uniform over the newest ``window``."""
    span = jnp.maximum(jnp.minimum(buffer.size, window), 1)
    back = jax.random.randint(key, (batch_size,), 0, span)  # 0: the newest transition
    return (buffer.cursor - 1 - back) % buffer.capacity


def sample_cost_balanced(
    buffer: ReplayBuffer, key: jax.Array, batch_size: int, cost_rows: int, candidates: int
) -> Transition:
    """A batch whose first ``batch_size - cost_rows`` rows are uniform and whose last ``cost_rows`` rows
    are transitions with a cost (any link's, per link), each a uniform draw among the cost transitions:
    the cost rows of ``candidates`` uniform draws, in random order. Where fewer are found, the rest of those
    rows are other candidates (uniform). Reading ``candidates`` costs is cheap beside an update, and
    nothing has to be indexed at insert, so the buffer is the plain ring."""
    k_uniform, k_candidates, k_order = jax.random.split(key, 3)
    high = jnp.maximum(buffer.size, 1)
    uniform = jax.random.randint(k_uniform, (batch_size - cost_rows,), 0, high)
    drawn = jax.random.randint(k_candidates, (candidates,), 0, high)
    cost = buffer.data.cost[drawn]
    has_cost = (cost.reshape(candidates, -1) > 0).any(axis=-1)
    # Cost candidates first, each group in random order: top_k of (has_cost + u), u ~ U[0, 1).
    _, first = jax.lax.top_k(has_cost + jax.random.uniform(k_order, (candidates,)), cost_rows)
    idx = jnp.concatenate([uniform, drawn[first]])
    return jax.tree.map(lambda store: store[idx], buffer.data)
