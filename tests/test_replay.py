"""The device ring buffer: wrap-around keeps the newest `capacity` transitions, sampling stays in the
filled part."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac.training import replay

OBS, ACT = 4, 2


def batch(start: int, n: int) -> replay.Transition:
    ids = jnp.arange(start, start + n, dtype=jnp.float32)
    return replay.Transition(
        obs=jnp.repeat(ids[:, None], OBS, 1),
        action=jnp.repeat(ids[:, None], ACT, 1),
        reward=ids,
        cost=ids % 2,
        next_obs=jnp.repeat(ids[:, None] + 0.5, OBS, 1),
        terminal=jnp.zeros(n),
    )


def test_wraparound_keeps_newest():
    capacity, n = 10, 4
    insert = jax.jit(replay.insert)
    buf = replay.init_buffer(capacity, OBS, ACT)
    inserted = 0
    for _ in range(7):  # 28 transitions into 10 slots, wrapping at non-multiples
        buf = insert(buf, batch(inserted, n))
        inserted += n
    assert int(buf.size) == capacity
    assert int(buf.cursor) == inserted % capacity
    held = sorted(np.asarray(buf.data.reward).tolist())
    assert held == list(range(inserted - capacity, inserted))
    # Rows stay intact across the wrap: every field of a slot belongs to the same transition.
    ids = np.asarray(buf.data.reward)
    np.testing.assert_array_equal(np.asarray(buf.data.obs), np.repeat(ids[:, None], OBS, 1))
    np.testing.assert_array_equal(np.asarray(buf.data.next_obs)[:, 0], ids + 0.5)


def test_sampling_never_returns_unfilled_slots():
    buf = replay.init_buffer(1000, OBS, ACT)
    # Fill slots with ids 1..37; unfilled slots hold zeros (reward 0), which must never come back.
    buf = replay.insert(buf, batch(1, 37))
    sample = jax.jit(replay.sample, static_argnums=2)
    seen = set()
    for i in range(20):
        got = sample(buf, jax.random.PRNGKey(i), 256)
        rewards = np.asarray(got.reward)
        assert rewards.min() >= 1 and rewards.max() <= 37
        seen.update(rewards.tolist())
    assert len(seen) == 37  # uniform over all filled slots


def test_insert_larger_than_capacity_is_refused():
    buf = replay.init_buffer(3, OBS, ACT)
    with pytest.raises(ValueError, match="capacity 3"):
        replay.insert(buf, batch(0, 4))


def test_slots_drawn_ahead_are_the_slots_each_sample_draws():
    """The trainer draws every update's slots before its scan of updates, vmapped over the updates' keys:
    each row must be the slots that update's own sample (or recent sample) reads."""
    buf = replay.insert(replay.init_buffer(50, OBS, ACT), batch(1, 37))
    keys = jax.random.split(jax.random.PRNGKey(4), 5)
    uniform = jax.vmap(lambda k: replay.sample_indices(buf, k, 16))(keys)
    recent = jax.vmap(lambda k: replay.recent_indices(buf, k, 16, 8))(keys)
    for k, slots, newest in zip(keys, uniform, recent, strict=True):
        own = replay.sample(buf, k, 16)
        np.testing.assert_array_equal(np.asarray(replay.gather(buf, slots).reward), np.asarray(own.reward))
        own_recent = replay.sample_recent(buf, k, 16, 8)
        got = np.asarray(replay.gather(buf, newest).reward)
        np.testing.assert_array_equal(got, np.asarray(own_recent.reward))
        assert got.min() >= 30  # the newest 8 of ids 1..37
