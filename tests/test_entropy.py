"""The entropy bonus's units and SAC's automatic temperature (docs/entropy.md).

The mechanism behind the hovering policy: the critic target adds -gamma alpha l(a'|s') per non-terminal
step. In action units l = log pi, and a high-entropy policy has E[log pi] < 0, so each step that does not
end the episode earns a bonus, and near the goal (reward -|ee - goal| > -alpha H) staying is worth more
than arriving. In the default uniform units l = log pi - log u = log(pi / u), E[l] = KL(pi || u) >= 0, so
the bonus is never positive and arriving always pays.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.agents.losses import init_agent, make_losses, make_update, temperature
from mjx_safe_sac.agents.networks import make_networks, sample_action
from mjx_safe_sac.config import Config, ConfigError, EnvConfig, SACConfig
from mjx_safe_sac.envs import env as env_lib
from mjx_safe_sac.training.replay import Transition

ACT = 6


@pytest.fixture(scope="module")
def env() -> env_lib.SafeReachEnv:
    return env_lib.SafeReachEnv()


def test_offsets_are_the_uniform_and_joint_densities() -> None:
    uniform, action = Config(), Config(sac=SACConfig(entropy_units="action"))
    joint = Config(sac=SACConfig(entropy_units="joint"))
    assert uniform.sac.entropy_units == "uniform"  # the default
    assert uniform.log_prob_offset == pytest.approx(6 * math.log(2.0))
    assert action.log_prob_offset == 0.0
    assert joint.log_prob_offset == pytest.approx(-6 * math.log(uniform.env.action_scale))
    assert uniform.target_entropy == -6.0
    with pytest.raises(ConfigError, match="entropy_units"):
        SACConfig(entropy_units="nats")
    with pytest.raises(ConfigError, match="alpha"):
        SACConfig(alpha_auto=True, alpha=0.0)


def test_uniform_units_give_a_nonnegative_kl(env: env_lib.SafeReachEnv) -> None:
    """E[log pi + 6 log 2] is KL(pi || uniform) >= 0, for a fresh actor and one pushed to the widest
    spread the clip allows; in action units the same policies' log pi is well below 0 (a bonus)."""
    cfg = Config()
    nets = make_networks(ACT, cfg.sac.hidden_sizes)
    params = nets.actor.init(jax.random.PRNGKey(0), jnp.zeros((1, env.observation_size)))
    obs = jnp.broadcast_to(env.reset(jax.random.PRNGKey(1)).obs, (20_000, env.observation_size))
    _, log_prob = sample_action(nets.actor, params, obs, jax.random.PRNGKey(2))
    kl = float(jnp.mean(log_prob)) + cfg.log_prob_offset
    assert kl >= -0.02  # Monte Carlo noise only
    assert float(jnp.mean(log_prob)) < -1.0  # the same policy's per-step bonus in action units


def fitted_values(
    entropy_units: str, env: env_lib.SafeReachEnv, iterations: int = 300
) -> tuple[float, float]:
    """Q-iteration with the real critic loss on two transitions of the task: a hovering one (0.10 m from
    the goal, reward -0.10, not terminal, back to itself) and an arriving one (reward -0.05, terminal),
    under a fresh, high-entropy actor. Returns the fitted (Q_hover, Q_arrive)."""
    cfg = Config(sac=SACConfig(entropy_units=entropy_units))
    nets = make_networks(ACT, cfg.sac.hidden_sizes)
    agent = init_agent(cfg.sac, env.observation_size, ACT, jax.random.PRNGKey(0))
    critic_loss = make_losses(cfg.sac, nets, cfg.log_prob_offset)["critic"]
    hover = env.reset(jax.random.PRNGKey(3)).obs
    arrive = jax.vmap(env.step)(
        jax.tree.map(lambda x: x[None], env.reset(jax.random.PRNGKey(4))), jnp.ones((1, ACT))
    ).obs[0]
    n = 64  # each transition 32 times, so the target's sampled next actions average out
    obs = jnp.concatenate(
        [jnp.broadcast_to(hover, (n // 2, hover.size)), jnp.broadcast_to(arrive, (n // 2, hover.size))]
    )
    batch = Transition(
        obs=obs,
        action=jnp.zeros((n, ACT)),
        reward=jnp.concatenate([jnp.full(n // 2, -0.10), jnp.full(n // 2, -0.05)]),
        cost=jnp.zeros(n),
        next_obs=obs,
        terminal=jnp.concatenate([jnp.zeros(n // 2), jnp.ones(n // 2)]),
    )
    opt = optax.adam(1e-3)

    def step(carry, key):
        params, opt_state = carry
        # The target is the critic itself (Q-iteration): the fixed point is the one the target net tracks.
        grads, _ = jax.grad(critic_loss, has_aux=True)(params, params, agent.actor_params, batch, key)
        updates, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), None

    keys = jax.random.split(jax.random.PRNGKey(5), iterations)
    (params, _), _ = jax.jit(lambda c: jax.lax.scan(step, c, keys))(
        (agent.critic_params, opt.init(agent.critic_params))
    )
    q = jnp.min(nets.critic.apply(params, obs, batch.action), axis=0)
    return float(jnp.mean(q[: n // 2])), float(jnp.mean(q[n // 2 :]))


def test_hovering_is_not_worth_more_than_arriving_on_the_defaults(env: env_lib.SafeReachEnv) -> None:
    # Two similar observations share one network, so the fitted values carry some of each other's: the
    # checks leave room for that, and the gaps they check are ten times wider.
    hover, arrive = fitted_values("uniform", env)
    assert arrive == pytest.approx(-0.05, abs=0.25)
    assert hover < -1.0 < arrive  # arriving pays (hovering forever at 0.1 m is worth -10 and less)
    # The defaults before 0.7, action units and the paper's observation: the same critic values hovering
    # above arriving (and above 0, though every reward is negative), which is why their deterministic policy
    # stopped short of the goal. (How far the fit gets towards the bonus's fixed point, ~+8.5, within its
    # iterations depends on the inputs; with today's observation it reaches +0.6, still above arriving.)
    paper_obs = env_lib.SafeReachEnv(EnvConfig(observe_obstacle_velocity=False))
    hover_action, arrive_action = fitted_values("action", paper_obs)
    assert arrive_action == pytest.approx(-0.05, abs=0.25)
    assert hover_action > 1.0 > arrive_action


def test_temperature_loss_by_hand_and_its_direction(env: env_lib.SafeReachEnv) -> None:
    """The temperature's gradient is alpha * mean(-log pi - H_target) (so alpha falls while the entropy is
    above its target); under alpha_auto alpha moves, fixed it does not, and its value reaches the losses."""
    sac = SACConfig(alpha_auto=True, hidden_sizes=(16, 16))
    losses = make_losses(sac, make_networks(ACT, sac.hidden_sizes), target_entropy=-6.0)
    log_prob = jnp.asarray([-3.0, -1.0, 2.0])
    log_alpha = jnp.log(0.05)
    grad, _ = jax.grad(losses["alpha"], has_aux=True)(log_alpha, log_prob)
    assert float(grad) == pytest.approx(0.05 * np.mean(-np.asarray(log_prob) + 6.0), rel=1e-5)

    agent = init_agent(sac, env.observation_size, ACT, jax.random.PRNGKey(0))
    assert float(temperature(sac, agent)) == pytest.approx(0.05)
    obs = jnp.broadcast_to(env.reset(jax.random.PRNGKey(1)).obs, (32, env.observation_size))
    batch = Transition(
        obs=obs, action=jnp.zeros((32, ACT)), reward=jnp.zeros(32), cost=jnp.zeros(32), next_obs=obs,
        terminal=jnp.zeros(32),
    )  # fmt: skip
    update = jax.jit(make_update(sac, ACT, target_entropy=-6.0))
    learnt, metrics = agent, None
    for i in range(20):
        learnt, metrics = update(learnt, batch, jax.random.PRNGKey(i))
    assert float(metrics["entropy"]) > -6.0  # a fresh actor is far above the target ...
    assert float(temperature(sac, learnt)) < 0.05  # ... so alpha fell
    fixed_cfg = dataclasses.replace(sac, alpha_auto=False)
    fixed, _ = jax.jit(make_update(fixed_cfg, ACT))(
        init_agent(fixed_cfg, env.observation_size, ACT, jax.random.PRNGKey(0)), batch, jax.random.PRNGKey(0)
    )
    assert float(temperature(fixed_cfg, fixed)) == pytest.approx(0.05)
    assert float(fixed.log_alpha) == pytest.approx(math.log(0.05))
