"""Per-link multipliers (``per_link_lambda``, SPEC section 4's coupled CMDP): the link costs, the six-head
cost critic, the per-link actor and lambda losses against the scalar ones, each multiplier rule's vector
step against the scalar rule per component, the config checks, and a short run in which the links that sit
in the hazard raise their lambda while the one that never does not."""

from __future__ import annotations

import dataclasses

import costly_start
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac import config as config_lib
from mjx_safe_sac.agents import penalizers
from mjx_safe_sac.agents.losses import init_agent, make_losses, make_update, networks
from mjx_safe_sac.agents.networks import sample_action
from mjx_safe_sac.config import HOME_EE, Config, ConfigError, EnvConfig, SACConfig, TrainConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.training.replay import Transition, init_buffer

OBS, ACT, B, K = 48, 6, 32, 6
SCALAR = SACConfig(hidden_sizes=(16, 16), alpha=0.2, gamma=0.9, cost_limit=0.1, lambda_init=0.7)
PER_LINK = dataclasses.replace(SCALAR, per_link_lambda=True)


def test_the_link_count_is_the_tasks_points() -> None:
    # The five link bodies' centres of mass and the flange.
    assert config_lib.NUM_LINK_POINTS == len(task.LINK_BODIES) + 1 == K
    assert SACConfig().cost_shape == () and PER_LINK.cost_shape == (K,) and PER_LINK.num_costs == K


# -- the link costs ----------------------------------------------------------------------------------------


def test_link_costs_are_strict_at_the_shell() -> None:
    """A point exactly on H's shell costs 0 (the env's d < R), though its hazard_surface_distance is 0."""
    cfg = EnvConfig(hazard_radius=0.25)  # a power of two over a small integer: exact in float32
    obs = np.zeros(OBS, np.float32)
    obs[task.OBS_LAYOUT["obstacle_pos"]] = (1.0, 2.0, 0.5)
    points = np.tile(np.float32([1.0, 2.0, 0.5]), (K, 1))
    points[0, 0] += 0.25  # on the shell
    points[1, 1] += 0.2499  # just inside
    points[2, 2] += 0.2501  # just outside
    points[3:, 0] += 1.0  # far away
    obs[task.OBS_LAYOUT["link_points"]] = points.reshape(-1)
    got = np.asarray(task.link_costs(cfg, jnp.asarray(obs)))
    np.testing.assert_array_equal(got, [0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(task.link_costs(cfg, obs[None].repeat(3, 0), np), np.tile(got, (3, 1)))


@pytest.mark.parametrize("num_obstacles", [1, 3])
def test_link_costs_make_up_the_env_cost(num_obstacles: int) -> None:
    """On a rollout through the hazard, the env's cost is the ``any`` of the link costs recomputed from each
    step's observation, step for step, and different links are inside at different times (with several
    obstacles, a link counts inside any of them)."""
    from mjx_safe_sac.envs import env as env_lib

    cfg = EnvConfig(
        max_episode_steps=64,
        obstacle_start_offset=tuple(h - g for h, g in zip(HOME_EE, EnvConfig().goal)),
        obstacle_phase="random",
        num_obstacles=num_obstacles,
    )
    env = env_lib.SafeReachEnv(cfg)
    state = env_lib.batch_reset(env, jax.random.PRNGKey(0), 16)

    def step(state, key):
        action = jax.random.uniform(key, (16, ACT), minval=-1, maxval=1)
        state = env_lib.batch_step(env, state, action)
        return state, (state.cost, task.link_costs(cfg, state.info["final_obs"]))

    _, (cost, links) = jax.jit(lambda s, k: jax.lax.scan(step, s, jax.random.split(k, 150)))(
        state, jax.random.PRNGKey(1)
    )
    cost, links = np.asarray(cost), np.asarray(links)
    np.testing.assert_array_equal(links.max(-1), cost)
    assert cost.sum() > 0 and (cost == 0).sum() > 0
    per_link = links.sum((0, 1))
    assert len(set(per_link.tolist())) > 1, per_link  # the links are not all inside together


# -- the losses --------------------------------------------------------------------------------------------


def per_link_from_scalar(scalar_params: dict) -> dict:
    """A six-head cost critic whose every head is the scalar critic's one: the last layer's column tiled."""
    layers = dict(scalar_params["params"]["MLP_0"])
    last = sorted(layers, key=lambda n: int(n.split("_")[1]))[-1]
    layers[last] = {
        "kernel": jnp.tile(layers[last]["kernel"], (1, K)),
        "bias": jnp.tile(layers[last]["bias"], (K,)),
    }
    return {"params": {"MLP_0": layers}}


def head(per_link_params: dict, i: int) -> dict:
    """Head ``i`` of a six-head cost critic as a one-head critic."""
    layers = dict(per_link_params["params"]["MLP_0"])
    last = sorted(layers, key=lambda n: int(n.split("_")[1]))[-1]
    layers[last] = {"kernel": layers[last]["kernel"][:, i : i + 1], "bias": layers[last]["bias"][i : i + 1]}
    return {"params": {"MLP_0": layers}}


@pytest.fixture(scope="module")
def setup():
    """A scalar agent, a per-link agent whose heads all equal the scalar critic, and a batch."""
    agent = init_agent(SCALAR, OBS, ACT, jax.random.PRNGKey(1))
    agent = agent.replace(cost_critic_target=jax.tree.map(lambda p: p * 1.1 - 0.01, agent.cost_critic_params))
    rng = np.random.default_rng(0)
    batch = Transition(
        obs=rng.normal(size=(B, OBS)).astype(np.float32),
        action=rng.uniform(-1, 1, size=(B, ACT)).astype(np.float32),
        reward=rng.normal(size=B).astype(np.float32),
        cost=(rng.uniform(size=B) < 0.4).astype(np.float32),
        next_obs=rng.normal(size=(B, OBS)).astype(np.float32),
        terminal=(rng.uniform(size=B) < 0.2).astype(np.float32),
    )
    batch = jax.tree.map(jnp.asarray, batch)
    # Link costs that differ between links (some never 1, some often), for the tests of the general form.
    link_cost = jnp.asarray(rng.uniform(size=(B, K)) < np.linspace(0.0, 0.8, K), jnp.float32)
    return agent, batch, link_cost


def losses_of(cfg: SACConfig) -> dict:
    return make_losses(cfg, networks(cfg, ACT))


def test_the_cost_critic_has_six_heads(setup) -> None:
    agent, batch, _ = setup
    per = init_agent(PER_LINK, OBS, ACT, jax.random.PRNGKey(1))
    qc = networks(PER_LINK, ACT).cost_critic.apply(per.cost_critic_params, batch.obs, batch.action)
    assert qc.shape == (B, K)
    assert per.lagrange_multiplier.shape == (K,) and np.all(np.asarray(per.lagrange_multiplier) == 0.7)
    # The default's shapes are what they were: one head, a scalar lambda, a (capacity,) cost in replay.
    assert agent.lagrange_multiplier.shape == ()
    assert networks(SCALAR, ACT).cost_critic.apply(
        agent.cost_critic_params, batch.obs, batch.action
    ).shape == (B,)
    assert init_buffer(8, OBS, ACT).data.cost.shape == (8,)
    assert init_buffer(8, OBS, ACT, PER_LINK.cost_shape).data.cost.shape == (8, K)


def test_equal_links_give_the_scalar_cost_critic_loss(setup) -> None:
    """Every c_i = c and every head the scalar critic: the same loss, the same gradient on the shared
    layers, and the scalar head's gradient shared out over the six heads."""
    agent, batch, _ = setup
    key = jax.random.PRNGKey(6)
    params, target = (per_link_from_scalar(p) for p in (agent.cost_critic_params, agent.cost_critic_target))
    tiled = batch._replace(cost=jnp.tile(batch.cost[:, None], (1, K)))
    scalar_fn, per_fn = losses_of(SCALAR)["cost_critic"], losses_of(PER_LINK)["cost_critic"]
    (l_s, _), g_s = jax.value_and_grad(scalar_fn, has_aux=True)(
        agent.cost_critic_params, agent.cost_critic_target, agent.actor_params, batch, key
    )
    (l_p, _), g_p = jax.value_and_grad(per_fn, has_aux=True)(params, target, agent.actor_params, tiled, key)
    np.testing.assert_allclose(float(l_p), float(l_s), rtol=1e-6)
    layers_s, layers_p = g_s["params"]["MLP_0"], g_p["params"]["MLP_0"]
    for name in ("Dense_0", "Dense_1"):
        for leaf in ("kernel", "bias"):
            np.testing.assert_allclose(layers_p[name][leaf], layers_s[name][leaf], rtol=1e-5, atol=1e-7)
    for leaf in ("kernel", "bias"):
        np.testing.assert_allclose(
            np.sum(layers_p["Dense_2"][leaf], axis=-1), np.sum(layers_s["Dense_2"][leaf], axis=-1), rtol=1e-5
        )


def test_each_head_learns_its_own_link_cost(setup) -> None:
    """Different c_i: the per-link loss is the mean over links of the scalar loss of head i on c_i."""
    agent, batch, link_cost = setup
    key = jax.random.PRNGKey(7)
    per = init_agent(PER_LINK, OBS, ACT, jax.random.PRNGKey(2))
    target = jax.tree.map(lambda p: p * 0.9, per.cost_critic_params)
    loss, _ = losses_of(PER_LINK)["cost_critic"](
        per.cost_critic_params, target, agent.actor_params, batch._replace(cost=link_cost), key
    )
    scalar_fn = losses_of(SCALAR)["cost_critic"]
    per_head = [
        float(
            scalar_fn(
                head(per.cost_critic_params, i),
                head(target, i),
                agent.actor_params,
                batch._replace(cost=link_cost[:, i]),
                key,
            )[0]
        )
        for i in range(K)
    ]
    np.testing.assert_allclose(float(loss), np.mean(per_head), rtol=1e-5)


@pytest.mark.parametrize("method", ["scalarized", "lagrangian"])
def test_equal_links_give_the_scalar_actor_loss(setup, method: str) -> None:
    """Every c_i = c, every head the scalar critic and lambda_i = lambda / 6: sum_i lambda_i Q_c,i is
    lambda Q_c, and the loss and the actor's gradient are the scalar ones."""
    agent, batch, _ = setup
    key = jax.random.PRNGKey(8)
    scalar_cfg, per_cfg = (dataclasses.replace(c, method=method) for c in (SCALAR, PER_LINK))
    tiled = batch._replace(cost=jnp.tile(batch.cost[:, None], (1, K)))
    lam = jnp.float32(0.7)

    def run(cfg, cost_params, multiplier, b):
        return jax.value_and_grad(losses_of(cfg)["actor"], has_aux=True)(
            agent.actor_params, agent.critic_params, cost_params, multiplier, b, key
        )

    (l_s, _), g_s = run(scalar_cfg, agent.cost_critic_params, lam, batch)
    (l_p, _), g_p = run(
        per_cfg, per_link_from_scalar(agent.cost_critic_params), jnp.full((K,), lam / K), tiled
    )
    np.testing.assert_allclose(float(l_p), float(l_s), rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree.leaves(g_p), jax.tree.leaves(g_s)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    "method, penalty", [("scalarized", "hazard"), ("scalarized", "all"), ("lagrangian", "hazard")]
)
@pytest.mark.parametrize("bound", [True, False])
def test_the_per_link_actor_loss_by_hand(setup, method: str, penalty: str, bound: bool) -> None:
    """Different c_i and lambda_i: the module docstring's forms, composed here from the networks, with each
    head's Q_c clipped to [0, 1/(1-gamma)] under the cost-critic bound (the default) and unclipped without.
    Under scalarized_penalty "all" every head's term is on every row."""
    agent, batch, link_cost = setup
    key = jax.random.PRNGKey(9)
    cfg = dataclasses.replace(PER_LINK, method=method, cost_critic_bound=bound, scalarized_penalty=penalty)
    per = init_agent(cfg, OBS, ACT, jax.random.PRNGKey(3))
    lam = jnp.linspace(-2.0, 3.0, K)
    b = batch._replace(cost=link_cost)
    loss, _ = losses_of(cfg)["actor"](
        agent.actor_params, agent.critic_params, per.cost_critic_params, lam, b, key
    )
    nets = networks(cfg, ACT)
    action, log_prob = sample_action(nets.actor, agent.actor_params, batch.obs, key)
    q = np.min(np.asarray(nets.critic.apply(agent.critic_params, batch.obs, action)), axis=0)
    qc = np.asarray(nets.cost_critic.apply(per.cost_critic_params, batch.obs, action))  # (B, 6)
    assert qc.min() < 0  # the freshly initialised heads go below 0, so the clip has work
    if bound:
        qc = np.clip(qc, 0.0, 1.0 / (1.0 - cfg.gamma))
    reward_term = cfg.alpha * np.asarray(log_prob) - q
    c, lam = np.asarray(link_cost), np.asarray(lam)
    if method == "scalarized":
        weights = 1.0 if penalty == "all" else c
        expected = np.mean((1 - c.max(-1)) * reward_term + (weights * lam * qc).sum(-1))
    else:
        expected = np.mean(reward_term + (lam * qc).sum(-1))
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("signal", ["cost", "qc"])
def test_each_lambda_gets_the_scalar_gradient_on_its_own_signal(setup, signal: str) -> None:
    agent, batch, link_cost = setup
    scalar_cfg, per_cfg = (dataclasses.replace(c, lambda_signal=signal) for c in (SCALAR, PER_LINK))
    per = init_agent(per_cfg, OBS, ACT, jax.random.PRNGKey(4))
    lam = jnp.linspace(-3.0, 2.0, K)
    b = batch._replace(cost=link_cost)
    grad_p, _ = jax.grad(losses_of(per_cfg)["lambda"], has_aux=True)(lam, per.cost_critic_params, b)
    scalar_fn = jax.grad(losses_of(scalar_cfg)["lambda"], has_aux=True)
    for i in range(K):
        g_i, _ = scalar_fn(lam[i], head(per.cost_critic_params, i), b._replace(cost=link_cost[:, i]))
        np.testing.assert_allclose(float(grad_p[i]), float(g_i), rtol=1e-5, atol=1e-8)
    if (
        signal == "cost"
    ):  # and by hand: -softplus_beta'(lambda_i) sum_batch(c_i - d) = -sigmoid(beta lambda_i) ...
        sig = 1 / (1 + np.exp(-SCALAR.softplus_beta * np.asarray(lam)))
        hand = -sig * np.sum(np.asarray(link_cost) - SCALAR.cost_limit, axis=0)
        np.testing.assert_allclose(np.asarray(grad_p), hand, rtol=1e-5)
    # The link that never costs pushes its lambda down, the one that costs most pushes it up.
    assert signal == "qc" or (float(grad_p[0]) > 0 > float(grad_p[-1]))


# -- the multiplier rules, vector against scalar -------------------------------------------------------------

RULES = {
    "gradient": dataclasses.replace(SCALAR, lambda_update_every=1, batch_size=B),
    "pid": dataclasses.replace(SCALAR, multiplier="pid", pid_kp=2.0, pid_ki=0.5, pid_kd=3.0, pid_delay=2,
                               pid_smoothing=0.5, pid_lambda_max=1.0, lambda_update_every=1),
    "augmented": dataclasses.replace(SCALAR, multiplier="augmented", augmented_penalty=2.0,
                                     augmented_penalty_growth=1.5, augmented_penalty_max=4.0,
                                     lambda_update_every=1),
}  # fmt: skip
# Per link (columns) and per step (rows): cost rates above and below d = 0.1, a link that never costs.
RATES = np.array(
    [[0.0, 0.3, 0.5, 0.05, 1.0, 0.2], [0.0, 0.5, 0.0, 0.1, 1.0, 0.0], [0.0, 0.2, 0.0, 0.6, 0.9, 0.4]],
    np.float32,
)


def _rule_step(rule: str, cfg: SACConfig, lam: jax.Array, state, rate: jax.Array):
    if rule == "pid":
        return penalizers.pid_step(cfg, state, rate)
    return penalizers.augmented_step(cfg, lam, state, rate)


@pytest.mark.parametrize("rule", ["pid", "augmented"])
def test_pid_and_augmented_steps_are_the_scalar_steps_per_link(rule: str) -> None:
    cfg = RULES[rule]
    init = penalizers.pid_init if rule == "pid" else penalizers.augmented_init
    state, states = init(cfg, (K,)), [init(cfg) for _ in range(K)]
    lam, lams = jnp.zeros((K,)), [jnp.zeros(()) for _ in range(K)]
    for rates in RATES:
        lam, state = _rule_step(rule, cfg, lam, state, jnp.asarray(rates))
        for i in range(K):
            lams[i], states[i] = _rule_step(rule, cfg, lams[i], states[i], jnp.asarray(rates[i]))
        np.testing.assert_array_equal(np.asarray(lam), np.asarray(jnp.stack(lams)))
    assert float(lam[0]) == 0.0 < float(lam[4])  # never costs: stays 0; always costs: up


def link_batch(rates: np.ndarray) -> Transition:
    """B transitions whose link i costs 1 in a fraction rates[i] of them."""
    n, k = B, jax.random.split(jax.random.PRNGKey(0), 4)
    cost = jnp.asarray((np.arange(n)[:, None] < rates[None, :] * n).astype(np.float32))
    return Transition(
        obs=jax.random.normal(k[0], (n, OBS)), action=jax.random.uniform(k[1], (n, ACT), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (n,)), cost=cost, next_obs=jax.random.normal(k[3], (n, OBS)),
        terminal=jnp.zeros((n,)),
    )  # fmt: skip


def adam_by_hand(lam: float, batch_sums: list[float], cfg: SACConfig) -> float:
    """lambda after Adam steps (with torch-style weight decay) on -softplus_beta(lambda) * batch_sum, each
    step's gradient -sigmoid(beta lambda) * batch_sum taken at that step's lambda, written out."""
    m = v = 0.0
    for t, s in enumerate(batch_sums, 1):
        g = -s / (1 + np.exp(-cfg.softplus_beta * lam)) + cfg.lambda_weight_decay * lam
        m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
        lam -= cfg.lambda_learning_rate * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-8)
    return lam


@pytest.mark.parametrize("rule", ["gradient", "pid", "augmented"])
def test_each_rule_steps_each_link_as_the_scalar_rule(rule: str) -> None:
    """Inside the update, a per-link lambda after three steps is, link by link, the scalar lambda after the
    same three steps on that link's column of costs (lambda's step sees only the batch's costs)."""
    scalar_cfg = RULES[rule]
    per_cfg = dataclasses.replace(scalar_cfg, per_link_lambda=True)
    per_update, scalar_update = jax.jit(make_update(per_cfg, ACT)), jax.jit(make_update(scalar_cfg, ACT))
    per = init_agent(per_cfg, OBS, ACT, jax.random.PRNGKey(1))
    scalars = [init_agent(scalar_cfg, OBS, ACT, jax.random.PRNGKey(1)) for _ in range(K)]
    for step, rates in enumerate(RATES):
        batch = link_batch(rates)
        per, _ = per_update(per, batch, jax.random.PRNGKey(step))
        for i in range(K):
            scalars[i], _ = scalar_update(
                scalars[i], batch._replace(cost=batch.cost[:, i]), jax.random.PRNGKey(step)
            )
    want = np.array([float(s.lagrange_multiplier) for s in scalars])
    np.testing.assert_allclose(np.asarray(per.lagrange_multiplier), want, rtol=1e-6, atol=1e-7)
    if rule == "gradient":  # and by hand
        for i in range(K):
            sums = [
                float(np.sum(np.asarray(link_batch(r).cost[:, i]) - scalar_cfg.cost_limit)) for r in RATES
            ]
            hand = adam_by_hand(scalar_cfg.lambda_init, sums, scalar_cfg)
            np.testing.assert_allclose(float(per.lagrange_multiplier[i]), hand, rtol=1e-5)
    else:
        assert float(per.lagrange_multiplier[0]) == 0.0 < float(per.lagrange_multiplier[4])


# -- config ----------------------------------------------------------------------------------------------------


def test_per_link_with_cost_noise_is_refused() -> None:
    with pytest.raises(ConfigError, match="^per_link_lambda: "):
        Config(env=EnvConfig(cost_noise="flip", cost_flip_prob=0.1), sac=SACConfig(per_link_lambda=True))
    with pytest.raises(ConfigError, match="^per_link_lambda: "):
        SACConfig(per_link_lambda=1)
    Config(sac=SACConfig(per_link_lambda=True, lambda_signal="qc", multiplier="pid"))  # supported


def test_per_link_cannot_change_on_resume() -> None:
    saved = Config()
    with pytest.raises(ConfigError, match="^per_link_lambda: .*shapes"):
        config_lib.check_resumable(saved, Config(sac=SACConfig(per_link_lambda=True)), 0)
    # A config.json from before the field reads as off.
    values = saved.to_dict()
    del values["sac"]["per_link_lambda"]
    assert Config.from_dict(values) == saved


def test_the_flag() -> None:
    from mjx_safe_sac.train_cli import build_parser, config_from_args

    for argv, want in (([], False), (["--per-link-lambda"], True), (["--per-link-lambda", "false"], False),
                       (["--per-link-lambda", "true"], True)):  # fmt: skip
        assert config_from_args(build_parser().parse_args(argv)).sac.per_link_lambda is want


def test_per_link_params_round_trip(tmp_path) -> None:
    from mjx_safe_sac.training import checkpoint

    agent = init_agent(PER_LINK, OBS, ACT, jax.random.PRNGKey(0))
    checkpoint.save_params(tmp_path / "params.msgpack", agent)
    loaded = checkpoint.load_params(tmp_path / "params.msgpack", PER_LINK, OBS, ACT)
    assert loaded["lagrange_multiplier"].shape == (K,)
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint.load_params(tmp_path / "params.msgpack", SCALAR, OBS, ACT)


# -- a short run ------------------------------------------------------------------------------------------------

# costly_start's still obstacle: the wrist and flange points start every episode inside H, link 0 never.
RUN = Config(
    env=costly_start.ENV,
    sac=SACConfig(hidden_sizes=(32, 32), batch_size=64, per_link_lambda=True),
    train=TrainConfig(
        num_envs=8, steps_per_iteration=8, updates_per_step=1.0, buffer_size=4096, warmup_steps=256
    ),
)


@pytest.fixture(scope="module")
def short_run():
    from mjx_safe_sac.training.train import make_trainer

    trainer = make_trainer(RUN)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    iteration = jax.jit(trainer.iteration)
    rows = []
    for _ in range(40):  # 2,560 env steps, 288 updates, 144 lambda steps
        state, metrics, _ = iteration(state)
        rows.append(jax.device_get(metrics))
    return state, rows


def test_a_per_link_run_raises_only_the_violating_links_lambda(short_run) -> None:
    state, rows = short_run
    last = rows[-1]
    assert last["learning"] == 1.0 and last["all_finite"] == 1.0
    violations = np.array([[r[f"violation_steps_link{i}"] for i in range(K)] for r in rows]).sum(0)
    lam = np.array([last[f"lagrange_multiplier_link{i}"] for i in range(K)])
    np.testing.assert_array_equal(lam, np.asarray(state.agent.lagrange_multiplier))
    assert violations[0] == 0 and violations[5] > 0, violations
    init = RUN.sac.lambda_init
    assert lam[0] <= init, lam  # never in H: its lambda never rose
    assert lam[5] > init + 0.1, lam  # in H at every episode's start: its lambda rose
    # The scalar metrics: any-point counts, and lambda's largest entry.
    total = sum(r["violation_steps"] for r in rows)
    assert violations.max() <= total <= violations.sum()
    assert last["lagrange_multiplier"] == lam.max()
    assert state.buffer.data.cost.shape == (RUN.train.buffer_size, K)


def test_a_per_link_state_checkpoints_whole(short_run, tmp_path) -> None:
    """The (6,) lambda, its rule state, the six-head critic and the (capacity, 6) replay costs come back
    from a whole-state checkpoint exactly."""
    from mjx_safe_sac.training import checkpoint

    state, _ = short_run
    manager = checkpoint.open_manager(tmp_path, keep=1)
    step = checkpoint.save_checkpoint(manager, state, RUN.to_dict())
    manager.close()
    restored = checkpoint.restore_checkpoint(tmp_path, step, state, checkpoint.read_meta(tmp_path, step))
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert restored.buffer.data.cost.shape == (RUN.train.buffer_size, K)
    assert np.asarray(restored.buffer.data.cost).sum() > 0
