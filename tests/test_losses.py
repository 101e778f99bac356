"""Each loss against a plain numpy computation of SPEC section 2's formula, on hand-made batches."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.agents.losses import (
    AgentState,
    init_agent,
    make_losses,
    make_optimizers,
    make_update,
    softplus_beta,
)
from mjx_safe_sac.agents.networks import make_networks
from mjx_safe_sac.config import SACConfig
from mjx_safe_sac.training.replay import Transition

OBS, ACT, B = 48, 6, 32
# Unbounded, so the hand computations are the paper's losses; the bound (the default) is checked on its own.
CFG = SACConfig(
    hidden_sizes=(16, 16), alpha=0.2, gamma=0.9, cost_limit=0.1, lambda_init=0.7, cost_critic_bound=False
)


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


@pytest.mark.parametrize(
    "method, penalty", [("scalarized", "hazard"), ("scalarized", "all"), ("lagrangian", "hazard")]
)
def test_actor_loss_matches_numpy(setup, method, penalty):
    agent, batch, nb = setup
    assert 0 < nb.cost.mean() < 1  # both kinds of row, so the two penalties give different losses
    cfg = dataclasses.replace(CFG, method=method, scalarized_penalty=penalty)
    key = jax.random.PRNGKey(7)
    loss = actor_loss(cfg, agent, batch, key)
    reward_term, cost_term = actor_terms(agent, nb, key)
    if method == "scalarized" and penalty == "all":  # lambda Q_c on every row, the reward term off in H
        expected = np.mean((1 - nb.cost) * reward_term + cost_term)
    elif method == "scalarized":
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


@pytest.fixture(scope="module")
def update_cfg():
    """CFG's update, compiled once for the tests below (lambda_update_every = 2)."""
    return jax.jit(make_update(CFG, ACT))


def leaves_equal(a, b) -> bool:
    return all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )


def test_lambda_steps_every_second_update(setup, update_cfg):
    agent, batch, _ = setup
    hot = batch._replace(cost=jnp.ones((B,)))
    history = [agent]
    for i in range(4):
        agent, _ = update_cfg(agent, hot, jax.random.PRNGKey(i))
        history.append(agent)
    lams = [float(a.lagrange_multiplier) for a in history]
    assert lams[1] == lams[0] and lams[2] > lams[1] and lams[3] == lams[2] and lams[4] > lams[3]
    # The multiplier's optimizer state (Adam moments and step count) moves with it, not on the skipped
    # updates: a skipped step that still advanced Adam would change the size of the next real one.
    for i in (1, 3):
        assert leaves_equal(history[i].lambda_opt, history[i - 1].lambda_opt), f"update {i} skipped lambda"
    for i in (2, 4):
        assert not leaves_equal(history[i].lambda_opt, history[i - 1].lambda_opt), f"update {i} stepped"
    assert int(agent.update_count) == 4


def test_update_moves_targets_by_tau(setup, update_cfg):
    agent, batch, _ = setup
    new, metrics = update_cfg(agent, batch, jax.random.PRNGKey(3))
    for online, target in (("critic_params", "critic_target"), ("cost_critic_params", "cost_critic_target")):
        expected = jax.tree.map(
            lambda o, t: CFG.tau * o + (1 - CFG.tau) * t, getattr(new, online), getattr(agent, target)
        )
        # The online networks did move, so a target left alone or copied whole would not match.
        assert not leaves_equal(getattr(new, online), getattr(agent, online)), online
        for got, want in zip(jax.tree.leaves(getattr(new, target)), jax.tree.leaves(expected), strict=True):
            np.testing.assert_allclose(
                np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-7, err_msg=target
            )
    assert all(np.isfinite(float(v)) for v in metrics.values())


# A config whose update order shows in the numbers: a large learning rate moves the critics far in one
# step, lambda steps on every update with a signal that reads the cost critic.
ORDER_CFG = dataclasses.replace(
    CFG, learning_rate=1e-2, lambda_learning_rate=0.05, lambda_update_every=1, lambda_signal="qc"
)


def hand_ordered_update(agent, batch, key, actor_sees_new_critics=True, lambda_sees_new_cost_critic=True):
    """One update written out step by step from the losses, in the paper's code's order: critic, cost
    critic, targets, then the actor against the critics just updated and lambda against the cost critic
    just updated. The two flags (traced booleans, so one compile serves every order) switch the actor
    or lambda to the networks from before the update."""
    cfg = ORDER_CFG
    fns = make_losses(cfg, make_networks(ACT, cfg.hidden_sizes))
    opts = make_optimizers(cfg)

    def step(opt, fn, params, opt_state, *args):
        grads, _ = jax.grad(fn, has_aux=True)(params, *args)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    k_critic, k_cost, k_actor = jax.random.split(key, 3)
    critic, critic_opt = step(
        opts.network, fns["critic"], agent.critic_params, agent.critic_opt,
        agent.critic_target, agent.actor_params, batch, k_critic,
    )  # fmt: skip
    cost, cost_opt = step(
        opts.network, fns["cost_critic"], agent.cost_critic_params, agent.cost_critic_opt,
        agent.cost_critic_target, agent.actor_params, batch, k_cost,
    )  # fmt: skip
    soft = lambda new, old: jax.tree.map(lambda n, o: cfg.tau * n + (1 - cfg.tau) * o, new, old)  # noqa: E731
    pick = lambda flag, new, old: jax.tree.map(lambda n, o: jnp.where(flag, n, o), new, old)  # noqa: E731
    actor_critic = pick(actor_sees_new_critics, critic, agent.critic_params)
    actor_cost = pick(actor_sees_new_critics, cost, agent.cost_critic_params)
    actor, actor_opt = step(
        opts.network, fns["actor"], agent.actor_params, agent.actor_opt,
        actor_critic, actor_cost, agent.lagrange_multiplier, batch, k_actor,
    )  # fmt: skip
    lambda_cost = pick(lambda_sees_new_cost_critic, cost, agent.cost_critic_params)
    multiplier, lambda_opt = step(
        opts.multiplier, fns["lambda"], agent.lagrange_multiplier, agent.lambda_opt, lambda_cost, batch
    )
    return agent.replace(
        actor_params=actor,
        critic_params=critic,
        critic_target=soft(critic, agent.critic_target),
        cost_critic_params=cost,
        cost_critic_target=soft(cost, agent.cost_critic_target),
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        cost_critic_opt=cost_opt,
        lagrange_multiplier=multiplier,
        lambda_opt=lambda_opt,
        update_count=agent.update_count + 1,
    )


def max_difference(a, b) -> float:
    return max(
        float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def test_update_order_matches_a_hand_ordered_update(setup):
    agent, batch, _ = setup
    update = jax.jit(make_update(ORDER_CFG, ACT))
    # A few updates first, so Adam's moments are warm: its very first step is lr * sign(grad), which
    # hides most of what the gradient was computed from.
    for i in range(3):
        agent, _ = update(agent, batch, jax.random.PRNGKey(10 + i))
    key = jax.random.PRNGKey(20)
    got, _ = update(agent, batch, key)
    by_hand = jax.jit(hand_ordered_update)
    want = by_hand(agent, batch, key, True, True)
    for field in AgentState.__dataclass_fields__:
        assert max_difference(getattr(got, field), getattr(want, field)) < 1e-6, field
    # The two orders that the comparison must tell apart really differ by far more than its tolerance.
    stale_actor = by_hand(agent, batch, key, False, True)
    assert max_difference(got.actor_params, stale_actor.actor_params) > 1e-4
    stale_lambda = by_hand(agent, batch, key, True, False)
    assert abs(float(got.lagrange_multiplier) - float(stale_lambda.lagrange_multiplier)) > 1e-5


def test_losses_on_given_noise_equal_their_own_draw(setup):
    """The update draws the three losses' policy noise in one vmapped call; each row must be what the
    loss draws from its own key, and each loss's gradient and metrics on that row must equal the loss's on
    the key to float32 rounding (the two are compiled as different programs)."""
    agent, batch, _ = setup
    fns = make_losses(CFG, make_networks(ACT, CFG.hidden_sizes))
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    noise = jax.jit(jax.vmap(lambda k: jax.random.normal(k, (B, ACT))))(keys)
    for k, row in zip(keys, noise, strict=True):
        np.testing.assert_array_equal(np.asarray(row), np.asarray(jax.random.normal(k, (B, ACT))))
    k_critic, k_cost, k_actor = keys
    critic_args = (agent.critic_params, agent.critic_target, agent.actor_params, batch, k_critic, CFG.alpha)
    cost_args = (agent.cost_critic_params, agent.cost_critic_target, agent.actor_params, batch, k_cost)
    actor_args = (
        agent.actor_params, agent.critic_params, agent.cost_critic_params, agent.lagrange_multiplier,
        batch, k_actor, CFG.alpha,
    )  # fmt: skip
    for name, args, row in (
        ("critic", critic_args, 0),
        ("cost_critic", cost_args, 1),
        ("actor", actor_args, 2),
    ):
        by_key = jax.jit(jax.grad(fns[name], has_aux=True))(*args)
        by_noise = jax.jit(jax.grad(fns[name], has_aux=True))(*args, noise[row])
        for got, want in zip(jax.tree.leaves(by_noise), jax.tree.leaves(by_key), strict=True):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6, err_msg=name)


def test_cost_critic_bound_clips_target_and_actor_qc(setup):
    """cost_critic_bound: the cost critic's TD target and the actor's Q_c clipped to [0, 1/(1-gamma)] (10
    here), against numpy, on networks scaled until their Q_c falls outside that range on both sides."""
    agent, batch, nb = setup
    big = lambda p: p * 5.0  # noqa: E731  (x125 through the three layers)
    agent = agent.replace(
        cost_critic_params=jax.tree.map(big, agent.cost_critic_params),
        cost_critic_target=jax.tree.map(big, agent.cost_critic_target),
    )
    bound = dataclasses.replace(CFG, cost_critic_bound=True)
    qc_max = 1.0 / (1.0 - CFG.gamma)
    nets = make_networks(ACT, CFG.hidden_sizes)
    key = jax.random.PRNGKey(6)
    a2, _ = actor_np(p64(agent.actor_params), nb.next_obs, eps_for(key))
    y = nb.cost + CFG.gamma * (1 - nb.terminal) * cost_q_np(p64(agent.cost_critic_target), nb.next_obs, a2)
    assert y.min() < 0 and y.max() > qc_max, (y.min(), y.max())  # the clip has work on both sides
    qc = cost_q_np(p64(agent.cost_critic_params), nb.obs, nb.action)
    for cfg, target in ((bound, np.clip(y, 0, qc_max)), (CFG, y)):
        loss, _ = make_losses(cfg, nets)["cost_critic"](
            agent.cost_critic_params, agent.cost_critic_target, agent.actor_params, batch, key
        )
        np.testing.assert_allclose(float(loss), np.mean((qc - target) ** 2), rtol=1e-4)

    key = jax.random.PRNGKey(7)
    a, logp = actor_np(p64(agent.actor_params), nb.obs, eps_for(key))
    q = twin_q_np(p64(agent.critic_params), nb.obs, a).min(0)
    qc_actor = cost_q_np(p64(agent.cost_critic_params), nb.obs, a)
    assert qc_actor.min() < 0 and qc_actor.max() > qc_max
    lam = float(agent.lagrange_multiplier)
    for method in ("scalarized", "lagrangian"):
        for cfg, qc_used in ((bound, np.clip(qc_actor, 0, qc_max)), (CFG, qc_actor)):
            cfg = dataclasses.replace(cfg, method=method)
            reward_term, cost_term = CFG.alpha * logp - q, lam * qc_used
            if method == "scalarized":
                expected = np.mean((1 - nb.cost) * reward_term + nb.cost * cost_term)
            else:
                expected = np.mean(reward_term + cost_term)
            np.testing.assert_allclose(actor_loss(cfg, agent, batch, key), expected, rtol=1e-4, atol=1e-4)
    # All in hazard, every Q_c clipped: the cost term gives the actor no gradient, unclipped it does.
    hazard = batch._replace(cost=jnp.ones((B,)))
    # The scaled critic shifted down by its output bias, so every Q_c is below 0 but still varies with
    # the action (a constant Q_c would give no gradient either way).
    layers = agent.cost_critic_params["params"]["MLP_0"]
    last = max(layers, key=lambda name: int(name.split("_")[1]))
    shifted = {**layers, last: {**layers[last], "bias": layers[last]["bias"] - (qc_actor.max() + 1.0)}}
    low = agent.replace(cost_critic_params={"params": {"MLP_0": shifted}})
    assert cost_q_np(p64(low.cost_critic_params), nb.obs, a).max() < 0  # every Q_c below the range

    def largest_grad(cfg: SACConfig) -> float:
        fn = make_losses(cfg, nets)["actor"]
        grads = jax.grad(lambda ap: fn(ap, low.critic_params, low.cost_critic_params, low.lagrange_multiplier,
                                       hazard, key)[0])(low.actor_params)  # fmt: skip
        return max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(grads))

    assert largest_grad(bound) == 0.0 and largest_grad(CFG) > 1e-3
