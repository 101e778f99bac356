"""``--lambda-window N``: lambda steps on the newest N transitions of the replay. The sampler draws only
from them (across the ring's wrap), the update steps lambda on the batch it is given and nothing else, bad
values are refused, and the real trainer runs with it."""

import json

import costly_start
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.agents.losses import init_agent, make_update
from mjx_safe_sac.config import ConfigError, SACConfig
from mjx_safe_sac.training import replay

OBS, ACT = 8, 6


def numbered(n: int, start: int = 0) -> replay.Transition:
    """n transitions whose obs[:, 0] counts them from ``start`` (the order they were written in)."""
    obs = np.zeros((n, OBS), np.float32)
    obs[:, 0] = np.arange(start, start + n)
    return replay.Transition(
        obs=jnp.asarray(obs),
        action=jnp.zeros((n, ACT)),
        reward=jnp.zeros(n),
        cost=jnp.zeros(n),
        next_obs=jnp.asarray(obs),
        terminal=jnp.zeros(n),
    )


@pytest.mark.parametrize(
    "written, window, newest",
    [
        (300, 50, range(250, 300)),  # part-filled: the last 50 written
        (30, 50, range(0, 30)),  # fewer than the window: all of them
        (1000 + 70, 100, range(970, 1070)),  # wrapped (capacity 1,000): slots 970-999 and 0-69
    ],
)
def test_recent_rows_are_the_newest_written(written, window, newest):
    buffer = replay.init_buffer(1000, OBS, ACT)
    for start in range(0, written, 10):
        buffer = replay.insert(buffer, numbered(10, start))
    sample = jax.jit(replay.sample_recent, static_argnums=(2, 3))
    seen = set()
    for i in range(50):
        rows = np.asarray(sample(buffer, jax.random.PRNGKey(i), 64, window).obs[:, 0]).astype(int)
        seen.update(rows.tolist())
    assert seen == set(newest)  # every newest row drawn, nothing older


def test_lambda_steps_on_the_given_batch_only():
    """A hot training batch with a cold lambda batch: lambda falls exactly as on the cold batch alone, and
    the networks learn from the hot batch exactly as without a lambda batch."""
    cfg = SACConfig(hidden_sizes=(16, 16), batch_size=32, lambda_update_every=1)
    agent = init_agent(cfg, OBS, ACT, jax.random.PRNGKey(0))
    update = jax.jit(make_update(cfg, ACT))
    key = jax.random.PRNGKey(1)
    batch = numbered(32)._replace(obs=jax.random.normal(jax.random.PRNGKey(2), (32, OBS)))
    hot, cold = batch._replace(cost=jnp.ones(32)), batch._replace(cost=jnp.zeros(32))
    mixed, _ = update(agent, hot, key, cold)
    only_cold, _ = update(agent, cold, key)
    only_hot, _ = update(agent, hot, key)
    assert float(mixed.lagrange_multiplier) == float(only_cold.lagrange_multiplier)
    assert (
        float(mixed.lagrange_multiplier)
        < float(agent.lagrange_multiplier)
        < float(only_hot.lagrange_multiplier)
    )
    for a, b in zip(jax.tree.leaves(mixed.actor_params), jax.tree.leaves(only_hot.actor_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_negative_window_is_refused():
    with pytest.raises(ConfigError, match="lambda_window"):
        SACConfig(lambda_window=-1)


def test_the_trainer_steps_lambda_on_the_window():
    """Through the real trainer, costs from the first step: lambda rises with a window as without one, but
    on other rows (the same seed ends at another lambda), and every leaf stays finite."""
    runs = {}
    for window in (0, 64):
        sac = SACConfig(hidden_sizes=(16, 16), batch_size=64, lambda_init=0.0, lambda_window=window)
        _, state, metrics = costly_start.run(sac)
        assert float(metrics["learning"]) == 1.0
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.agent))
        runs[window] = float(state.agent.lagrange_multiplier)
    assert runs[0] > 0.0 and runs[64] > 0.0
    assert runs[0] != runs[64]


def test_each_method_has_its_own_default_window():
    """Unset, the window is the method's; a given one wins, 0 included; the paper protocol pins 0 for both;
    a config.json from before the field existed reads 0 (it ran on the whole replay), one written since
    keeps its unset value and so its method's window."""
    from mjx_safe_sac import protocols
    from mjx_safe_sac.config import LAMBDA_WINDOWS, Config

    assert SACConfig().lambda_window is None
    assert SACConfig(method="scalarized").lambda_window_size == LAMBDA_WINDOWS["scalarized"] == 0
    assert SACConfig(method="lagrangian").lambda_window_size == LAMBDA_WINDOWS["lagrangian"] > 0
    assert SACConfig(method="lagrangian", lambda_window=0).lambda_window_size == 0
    assert SACConfig(method="scalarized", lambda_window=512).lambda_window_size == 512
    for method in ("scalarized", "lagrangian"):
        paper = protocols.apply(Config(sac=SACConfig(method=method)), "paper")
        assert paper.sac.lambda_window_size == 0
    lm = Config(sac=SACConfig(method="lagrangian"))
    assert (
        Config.from_dict(json.loads(json.dumps(lm.to_dict()))).sac.lambda_window_size
        == LAMBDA_WINDOWS["lagrangian"]
    )
    old = lm.to_dict()
    del old["sac"]["lambda_window"]
    assert Config.from_dict(old).sac.lambda_window_size == 0
