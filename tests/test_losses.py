"""Each loss against a plain numpy computation of SPEC section 2's formula, on hand-made batches."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.config import SACConfig
from mjx_safe_sac.losses import init_agent, make_losses, make_update, softplus_beta
from mjx_safe_sac.networks import make_networks
from mjx_safe_sac.replay import Transition

OBS, ACT, B = 48, 6, 32
CFG = SACConfig(hidden_sizes=(16, 16), alpha=0.2, gamma=0.9, cost_limit=0.1, lambda_init=0.7)


def mlp_np(params: dict, x: np.ndarray) -> np.ndarray:
    """A flax MLP forward pass written out in numpy: Dense layers with relu between them."""
    layers = params["params"] if "params" in params else params
    (mlp,) = layers.values() if len(layers) == 1 else (layers,)
    names = sorted(mlp, key=lambda n: int(n.split("_")[1]))
    for i, name in enumerate(names):
        x = x @ np.asarray(mlp[name]["kernel"], np.float64) + np.asarray(mlp[name]["bias"], np.float64)
        if i < len(names) - 1:
            x = np.maximum(x, 0.0)
    return x


def actor_np(params, obs, eps):
    out = mlp_np(params, obs)
    mean, log_std = out[:, :ACT], np.clip(out[:, ACT:], CFG.log_std_min, CFG.log_std_max)
    u = mean + np.exp(log_std) * eps
    gauss = -0.5 * eps**2 - 0.5 * np.log(2 * np.pi) - log_std
    log_prob = np.sum(gauss - np.log(1 - np.tanh(u) ** 2), axis=-1)
    return np.tanh(u), log_prob


def twin_q_np(params, obs, act):
    x = np.concatenate([obs, act], -1)
    qs = [mlp_np({"p": params["params"][f"MLP_{i}"]}, x)[:, 0] for i in range(2)]
    return np.stack(qs)


def cost_q_np(params, obs, act):
    return mlp_np(params, np.concatenate([obs, act], -1))[:, 0]


@pytest.fixture(scope="module")
def setup():
    agent = init_agent(CFG, OBS, ACT, jax.random.PRNGKey(1))
    # Targets differ from online networks, as they do after a few updates.
    agent = agent.replace(
        critic_target=jax.tree.map(lambda p: p * 0.9 + 0.01, agent.critic_params),
        cost_critic_target=jax.tree.map(lambda p: p * 1.1 - 0.01, agent.cost_critic_params),
    )
    rng = np.random.default_rng(0)
    batch = Transition(
        obs=rng.normal(size=(B, OBS)).astype(np.float32),
        action=rng.uniform(-1, 1, size=(B, ACT)).astype(np.float32),
        reward=rng.normal(size=B).astype(np.float32),
        cost=(rng.uniform(size=B) < 0.4).astype(np.float32),
        next_obs=rng.normal(size=(B, OBS)).astype(np.float32),
        terminal=(rng.uniform(size=B) < 0.2).astype(np.float32),
    )
    return agent, jax.tree.map(jnp.asarray, batch), jax.tree.map(np.float64, batch)


def eps_for(key):
    return np.asarray(jax.random.normal(key, (B, ACT)), np.float64)


def p64(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def test_critic_loss_matches_numpy(setup):
    agent, batch, nb = setup
    nets = make_networks(ACT, CFG.hidden_sizes)
    key = jax.random.PRNGKey(5)
    loss, _ = make_losses(CFG, nets)["critic"](
        agent.critic_params, agent.critic_target, agent.actor_params, batch, key
    )
    a2, logp2 = actor_np(p64(agent.actor_params), nb.next_obs, eps_for(key))
    next_q = twin_q_np(p64(agent.critic_target), nb.next_obs, a2).min(0)
    y = nb.reward + CFG.gamma * (1 - nb.terminal) * (next_q - CFG.alpha * logp2)
    q = twin_q_np(p64(agent.critic_params), nb.obs, nb.action)
    expected = np.mean((q[0] - y) ** 2) + np.mean((q[1] - y) ** 2)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-4)


def test_cost_critic_loss_matches_numpy(setup):
    agent, batch, nb = setup
    nets = make_networks(ACT, CFG.hidden_sizes)
    key = jax.random.PRNGKey(6)
    loss, _ = make_losses(CFG, nets)["cost_critic"](
        agent.cost_critic_params, agent.cost_critic_target, agent.actor_params, batch, key
    )
    a2, _ = actor_np(p64(agent.actor_params), nb.next_obs, eps_for(key))
    y = nb.cost + CFG.gamma * (1 - nb.terminal) * cost_q_np(p64(agent.cost_critic_target), nb.next_obs, a2)
    qc = cost_q_np(p64(agent.cost_critic_params), nb.obs, nb.action)
    np.testing.assert_allclose(float(loss), np.mean((qc - y) ** 2), rtol=1e-4)


def actor_terms(agent, nb, key):
    a, logp = actor_np(p64(agent.actor_params), nb.obs, eps_for(key))
    q = twin_q_np(p64(agent.critic_params), nb.obs, a).min(0)
    qc = cost_q_np(p64(agent.cost_critic_params), nb.obs, a)
    return CFG.alpha * logp - q, float(agent.lagrange_multiplier) * qc


def actor_loss(cfg, agent, batch, key) -> float:
    fn = make_losses(cfg, make_networks(ACT, cfg.hidden_sizes))["actor"]
    loss, _ = fn(
        agent.actor_params,
        agent.critic_params,
        agent.cost_critic_params,
        agent.lagrange_multiplier,
        batch,
        key,
    )
    return float(loss)


@pytest.mark.parametrize("method", ["scalarized", "lagrangian"])
def test_actor_loss_matches_numpy(setup, method):
    agent, batch, nb = setup
    cfg = dataclasses.replace(CFG, method=method)
    key = jax.random.PRNGKey(7)
    loss = actor_loss(cfg, agent, batch, key)
    reward_term, cost_term = actor_terms(agent, nb, key)
    if method == "scalarized":
        expected = np.mean((1 - nb.cost) * reward_term + nb.cost * cost_term)
    else:
        expected = np.mean(reward_term + cost_term)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-4, atol=1e-5)


def test_scalarized_limits(setup):
    """c = 0 everywhere: plain SAC's actor loss. c = 1 everywhere: lambda * Q_c alone."""
    agent, batch, nb = setup
    key = jax.random.PRNGKey(8)
    reward_term, cost_term = actor_terms(agent, nb, key)
    for c, expected in ((0.0, np.mean(reward_term)), (1.0, np.mean(cost_term))):
        b = batch._replace(cost=jnp.full((B,), c))
        loss = actor_loss(CFG, agent, b, key)
        np.testing.assert_allclose(float(loss), expected, rtol=1e-4, atol=1e-5)
    # And the x10 option of the original baseline scales only the lambda term.
    b = batch._replace(cost=jnp.ones((B,)))
    loss = actor_loss(dataclasses.replace(CFG, lambda_term_scale=10.0), agent, b, key)
    np.testing.assert_allclose(float(loss), 10 * np.mean(cost_term), rtol=1e-4)


@pytest.mark.parametrize("signal", ["cost", "qc"])
def test_lambda_loss_matches_numpy(setup, signal):
    agent, batch, nb = setup
    cfg = dataclasses.replace(CFG, lambda_signal=signal)
    nets = make_networks(ACT, cfg.hidden_sizes)
    loss, _ = make_losses(cfg, nets)["lambda"](agent.lagrange_multiplier, agent.cost_critic_params, batch)
    lam = float(agent.lagrange_multiplier)
    sp = np.log1p(np.exp(cfg.softplus_beta * lam)) / cfg.softplus_beta
    c = nb.cost if signal == "cost" else cost_q_np(p64(agent.cost_critic_params), nb.obs, nb.action)
    np.testing.assert_allclose(float(loss), -sp * np.sum(c - cfg.cost_limit), rtol=1e-4)
    np.testing.assert_allclose(float(softplus_beta(jnp.float32(lam), cfg.softplus_beta)), sp, rtol=1e-5)


def test_lambda_rises_above_limit_and_falls_below(setup):
    agent, batch, _ = setup
    cfg = dataclasses.replace(CFG, lambda_update_every=1)
    update = jax.jit(make_update(cfg, ACT))
    lam0 = float(agent.lagrange_multiplier)
    hot, _ = update(agent, batch._replace(cost=jnp.ones((B,))), jax.random.PRNGKey(0))
    cold, _ = update(agent, batch._replace(cost=jnp.zeros((B,))), jax.random.PRNGKey(0))
    assert float(hot.lagrange_multiplier) > lam0 > float(cold.lagrange_multiplier)


def test_lambda_steps_every_second_update(setup):
    agent, batch, _ = setup
    update = jax.jit(make_update(CFG, ACT))  # lambda_update_every = 2
    hot = batch._replace(cost=jnp.ones((B,)))
    lams = [float(agent.lagrange_multiplier)]
    for i in range(4):
        agent, _ = update(agent, hot, jax.random.PRNGKey(i))
        lams.append(float(agent.lagrange_multiplier))
    assert lams[1] == lams[0] and lams[2] > lams[1] and lams[3] == lams[2] and lams[4] > lams[3]
    assert int(agent.update_count) == 4


def test_update_moves_targets_by_tau(setup):
    agent, batch, _ = setup
    new, metrics = jax.jit(make_update(CFG, ACT))(agent, batch, jax.random.PRNGKey(3))
    expected = jax.tree.map(
        lambda online, target: CFG.tau * online + (1 - CFG.tau) * target,
        new.critic_params,
        agent.critic_target,
    )
    for got, want in zip(jax.tree.leaves(new.critic_target), jax.tree.leaves(expected)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-7)
    assert all(np.isfinite(float(v)) for v in metrics.values())
