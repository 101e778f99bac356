"""Safe SAC as pure functions: critic, cost-critic, actor, temperature and Lagrange-multiplier losses, and
one update.

Targets (SPEC section 2), with a' ~ pi(s') and l = log pi + o the log-density the losses take
(o = ``log_prob_offset``: action_size log 2 in the default "uniform" units, so E[l] = KL(pi || uniform) >= 0):
    y_r = r + gamma (1 - done) (min_i Qbar_r,i(s', a') - alpha l(a'|s'))
    y_c = c + gamma (1 - done) Qbar_c(s', a')
Actor objective:
    lagrangian:  E[alpha l(a|s) - min_i Q_r,i(s, a) + lambda Q_c(s, a)]
    scalarized:  E[(1 - c)(alpha l(a|s) - min_i Q_r,i(s, a)) + c lambda Q_c(s, a)]   (paper Eq. 10)
    where c is the cost stored with the sampled transition. With ``scalarized_penalty="all"`` the cost term
    is on every row: E[(1 - c)(alpha l - min_i Q_r,i) + lambda Q_c], LM's objective without the reward term
    inside H.
Temperature (``alpha_auto`` only): minimise E[alpha (-log pi - H_target)] over log alpha, with log pi in
action units, so alpha falls while the policy's entropy is above H_target and rises below it.
Lambda objective (Eq. 11 with the code's signal): minimise -softplus_beta(lambda) * sum_batch(c - d)
(or Q_c(s, a) - d with lambda_signal="qc"), so lambda rises while the batch's cost exceeds d.
Lambda enters the actor loss raw. It starts at ``lambda_init`` (100 by default) and is clipped to
``lambda_min`` (0 by default) after each step; the paper protocol starts it at -10 with no floor.

Per link (``per_link_lambda``, SPEC section 4's coupled CMDP): c_i is point i of L inside H, Q_c has a head
per link trained on its own c_i with the same target (y_c,i = c_i + gamma (1 - done) Qbar_c,i(s', a'); the
loss is the mean over heads of each head's squared error), lambda is a vector and each lambda_i moves on its
own c_i - d (or Q_c,i - d). The actor's cost term is sum_i lambda_i Q_c,i:
    lagrangian:  E[alpha l - min_i Q_r,i + sum_i lambda_i Q_c,i]
    scalarized:  E[(1 - max_i c_i)(alpha l - min_i Q_r,i) + sum_i c_i lambda_i Q_c,i]
so the reward term is dropped exactly when the scalar c = max_i c_i is 1, as in Eq. 10, and each link in H
adds its own penalty. With all c_i equal, equal heads and lambda_i = lambda / 6 both are the scalar forms.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from mjx_safe_sac.agents import penalizers
from mjx_safe_sac.agents.batch import Transition
from mjx_safe_sac.agents.networks import Networks, make_networks, noisy_action, sample_action
from mjx_safe_sac.config import SACConfig

Params = Any


@struct.dataclass
class AgentState:
    actor_params: Params
    critic_params: Params
    critic_target: Params
    cost_critic_params: Params
    cost_critic_target: Params
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    cost_critic_opt: optax.OptState
    lagrange_multiplier: jax.Array  # () raw lambda, or (6,) per link; softplus_beta(lambda) is non-negative
    # The multiplier rule's state: lambda's Adam state (gradient), the PID's or the augmented rule's. The
    # name is the first rule's; it stays, because checkpoints store the state under its fields' names.
    lambda_opt: Any
    log_alpha: jax.Array  # () the entropy temperature's log; learnt only under alpha_auto
    alpha_opt: optax.OptState
    update_count: jax.Array  # () int32, updates done so far


def softplus_beta(x: jax.Array, beta: float) -> jax.Array:
    """torch.nn.Softplus(beta): (1/beta) log(1 + exp(beta x))."""
    return jax.nn.softplus(beta * x) / beta


class Optimizers(struct.PyTreeNode):
    network: optax.GradientTransformation = struct.field(pytree_node=False)  # the critics'
    actor: optax.GradientTransformation = struct.field(pytree_node=False)  # the actor's and alpha's
    multiplier: optax.GradientTransformation = struct.field(pytree_node=False)


def make_optimizers(cfg: SACConfig, lambda_learning_rate: float | None = None) -> Optimizers:
    """Adam for the critics, and for the actor and the temperature at ``actor_learning_rate`` where given;
    for lambda, Adam at ``lambda_learning_rate`` (default: the config's; make_update passes it scaled by
    lambda's clock)."""
    lambda_lr = cfg.lambda_learning_rate if lambda_learning_rate is None else lambda_learning_rate
    actor_lr = cfg.learning_rate if cfg.actor_learning_rate is None else cfg.actor_learning_rate
    return Optimizers(
        network=optax.adam(cfg.learning_rate),
        actor=optax.adam(actor_lr),
        # torch's Adam(weight_decay=wd) adds wd * lambda to the gradient before the moments.
        multiplier=optax.chain(optax.add_decayed_weights(cfg.lambda_weight_decay), optax.adam(lambda_lr)),
    )


def networks(cfg: SACConfig, action_size: int) -> Networks:
    """The config's networks (the cost critic with SACConfig.num_costs heads)."""
    return make_networks(
        action_size, cfg.hidden_sizes, cfg.log_std_min, cfg.log_std_max, cfg.network_init, cfg.num_costs
    )


def init_agent(cfg: SACConfig, obs_size: int, action_size: int, key: jax.Array) -> AgentState:
    nets = networks(cfg, action_size)
    opts = make_optimizers(cfg)
    k_actor, k_critic, k_cost = jax.random.split(key, 3)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    action = jnp.zeros((1, action_size), jnp.float32)
    actor_params = nets.actor.init(k_actor, obs)
    critic_params = nets.critic.init(k_critic, obs, action)
    cost_critic_params = nets.cost_critic.init(k_cost, obs, action)
    critic_target, cost_critic_target = critic_params, cost_critic_params
    if cfg.independent_targets:  # drawn on their own, as the original did (keys apart from the ones above)
        k_target, k_cost_target = jax.random.split(jax.random.fold_in(key, 1))
        critic_target = nets.critic.init(k_target, obs, action)
        cost_critic_target = nets.cost_critic.init(k_cost_target, obs, action)
    shape = cfg.cost_shape  # () or one lambda per link
    multiplier = jnp.full(shape, cfg.lambda_init, jnp.float32)
    multiplier_state = opts.multiplier.init(multiplier)
    if cfg.multiplier == "pid":  # the rule's own state takes the optimizer's place
        multiplier, multiplier_state = (
            penalizers.pid_initial_multiplier(cfg, shape),
            penalizers.pid_init(cfg, shape),
        )
    elif cfg.multiplier == "augmented":
        multiplier, multiplier_state = jnp.zeros(shape, jnp.float32), penalizers.augmented_init(cfg, shape)
    # alpha = 0 (no entropy term) is allowed when fixed; its log is then a placeholder, never read.
    log_alpha = jnp.asarray(math.log(cfg.alpha) if cfg.alpha > 0 else 0.0, jnp.float32)
    return AgentState(
        actor_params=actor_params,
        critic_params=critic_params,
        critic_target=critic_target,
        cost_critic_params=cost_critic_params,
        cost_critic_target=cost_critic_target,
        actor_opt=opts.actor.init(actor_params),
        critic_opt=opts.network.init(critic_params),
        cost_critic_opt=opts.network.init(cost_critic_params),
        lagrange_multiplier=multiplier,
        lambda_opt=multiplier_state,
        log_alpha=log_alpha,
        alpha_opt=opts.actor.init(log_alpha),
        update_count=jnp.zeros((), jnp.int32),
    )


def temperature(cfg: SACConfig, agent: AgentState) -> jax.Array:
    """The entropy temperature the losses use: learnt under ``alpha_auto``, else ``cfg.alpha``."""
    return jnp.exp(agent.log_alpha) if cfg.alpha_auto else jnp.asarray(cfg.alpha, jnp.float32)


def make_losses(
    cfg: SACConfig, nets: Networks, log_prob_offset: float = 0.0, target_entropy: float = -6.0
) -> dict[str, Callable[..., tuple[jax.Array, dict]]]:
    """The five losses as pure functions of (params being optimised, fixed inputs, batch, key). The three
    that sample actions also take ``noise`` (their last argument): the standard-normal draw of ``key`` that
    they would otherwise make themselves, as ``policy_noise`` draws it for the update.
    ``log_prob_offset`` is added to every log pi the critic and actor losses use (``Config.log_prob_offset``:
    0 in action units); the reported entropy, and the temperature loss's, stay in action units.
    ``target_entropy``: the entropy the temperature loss holds the policy at (``Config.target_entropy``)."""
    qc_max = 1.0 / (1.0 - cfg.gamma)  # the value of a cost of 1 at every step (cost_critic_bound)

    def policy_sample(actor_params: Params, obs: jax.Array, key: jax.Array, noise: jax.Array | None):
        if noise is None:
            return sample_action(nets.actor, actor_params, obs, key)
        return noisy_action(nets.actor, actor_params, obs, noise)

    def critic_loss(
        critic_params: Params,
        critic_target: Params,
        actor_params: Params,
        batch: Transition,
        key: jax.Array,
        alpha: jax.Array | None = None,
        noise: jax.Array | None = None,
    ) -> tuple[jax.Array, dict]:
        alpha = cfg.alpha if alpha is None else alpha  # the update passes the temperature() it uses
        next_action, next_log_prob = policy_sample(actor_params, batch.next_obs, key, noise)
        next_q = jnp.min(nets.critic.apply(critic_target, batch.next_obs, next_action), axis=0)
        next_log_prob = next_log_prob + log_prob_offset
        target = batch.reward + cfg.gamma * (1.0 - batch.terminal) * (next_q - alpha * next_log_prob)
        q = nets.critic.apply(critic_params, batch.obs, batch.action)  # (2, B)
        loss = jnp.sum(jnp.mean((q - jax.lax.stop_gradient(target)) ** 2, axis=-1))
        return loss, {"critic_loss": loss, "q_mean": jnp.mean(q)}

    def cost_critic_loss(
        cost_params: Params,
        cost_target: Params,
        actor_params: Params,
        batch: Transition,
        key: jax.Array,
        noise: jax.Array | None = None,
    ) -> tuple[jax.Array, dict]:
        next_action, _ = policy_sample(actor_params, batch.next_obs, key, noise)
        next_qc = nets.cost_critic.apply(cost_target, batch.next_obs, next_action)  # (B,) or (B, 6)
        not_done = 1.0 - batch.terminal
        if cfg.per_link_lambda:
            not_done = not_done[:, None]
        target = batch.cost + cfg.gamma * not_done * next_qc
        if cfg.cost_critic_bound:
            target = jnp.clip(target, 0.0, qc_max)
        qc = nets.cost_critic.apply(cost_params, batch.obs, batch.action)
        # Per link: the mean over heads of each head's mean squared error (under Adam a sum would step the
        # same; the mean keeps the loss comparable with the scalar critic's).
        loss = jnp.mean((qc - jax.lax.stop_gradient(target)) ** 2)
        return loss, {"cost_critic_loss": loss, "qc_mean": jnp.mean(qc)}

    def actor_loss(
        actor_params: Params,
        critic_params: Params,
        cost_params: Params,
        multiplier: jax.Array,
        batch: Transition,
        key: jax.Array,
        alpha: jax.Array | None = None,
        noise: jax.Array | None = None,
    ) -> tuple[jax.Array, dict]:
        alpha = cfg.alpha if alpha is None else alpha
        action, log_prob = policy_sample(actor_params, batch.obs, key, noise)
        q = jnp.min(nets.critic.apply(critic_params, batch.obs, action), axis=0)
        qc = nets.cost_critic.apply(cost_params, batch.obs, action)
        if cfg.cost_critic_bound:  # no gradient towards values a 0/1 cost cannot have
            qc = jnp.clip(qc, 0.0, qc_max)
        reward_term = alpha * (log_prob + log_prob_offset) - q
        cost_term = cfg.lambda_term_scale * multiplier * qc  # (B,), or (B, 6) per link
        # The scalarized rows that carry the cost term: those inside H (Eq. 10), or every row.
        penalised = 1.0 if cfg.scalarized_penalty == "all" else batch.cost
        if cfg.per_link_lambda:  # the module docstring's per-link forms
            if cfg.method == "scalarized":
                in_hazard = jnp.max(batch.cost, axis=-1)  # the scalar cost: any point of L inside H
                per_sample = (1.0 - in_hazard) * reward_term + jnp.sum(penalised * cost_term, axis=-1)
            else:
                per_sample = reward_term + jnp.sum(cost_term, axis=-1)
        elif cfg.method == "scalarized":
            per_sample = (1.0 - batch.cost) * reward_term + penalised * cost_term
        else:
            per_sample = reward_term + cost_term
        loss = jnp.mean(per_sample)
        # log_prob goes out for the temperature loss (no gradient flows back through it there).
        return loss, {"actor_loss": loss, "entropy": -jnp.mean(log_prob), "log_prob": log_prob}

    def alpha_loss(log_alpha: jax.Array, log_prob: jax.Array) -> tuple[jax.Array, dict]:
        gap = jax.lax.stop_gradient(-log_prob - target_entropy)  # entropy above its target: alpha falls
        loss = jnp.mean(jnp.exp(log_alpha) * gap)
        return loss, {"alpha_loss": loss}

    def lambda_loss(multiplier: jax.Array, cost_params: Params, batch: Transition) -> tuple[jax.Array, dict]:
        if cfg.lambda_signal == "cost":
            signal = batch.cost
        else:
            signal = nets.cost_critic.apply(cost_params, batch.obs, batch.action)
        # Summed over the batch, per link when lambda is a vector: each lambda_i's gradient is the scalar
        # loss's on its own signal.
        violation = jax.lax.stop_gradient(jnp.sum(signal - cfg.cost_limit, axis=0))
        loss = jnp.sum(-softplus_beta(multiplier, cfg.softplus_beta) * violation)
        return loss, {"lambda_loss": loss}

    return {
        "critic": critic_loss,
        "cost_critic": cost_critic_loss,
        "actor": actor_loss,
        "alpha": alpha_loss,
        "lambda": lambda_loss,
    }


def _all_reduce(tree: Any, reduce: Callable[[jax.Array, str], jax.Array], axis_name: str) -> Any:
    """One collective for the whole tree: its float32 leaves travel as one flat vector. Across processes
    each collective is a network round trip, so a network's gradient in one costs one trip, not one per
    layer; the sums are the same, element by element."""
    leaves = jax.tree.leaves(tree)
    if len(leaves) < 2 or any(jnp.asarray(x).dtype != jnp.float32 for x in leaves):
        return reduce(tree, axis_name)
    flat, unravel = ravel_pytree(tree)
    return unravel(reduce(flat, axis_name))


def device_mean(tree: Any, axis_name: str | None) -> Any:
    """The mean over the devices of a data-parallel run (``axis_name``), or ``tree`` on one device."""
    return tree if axis_name is None else _all_reduce(tree, jax.lax.pmean, axis_name)


def device_sum(tree: Any, axis_name: str | None) -> Any:
    """The sum over the devices of a data-parallel run (``axis_name``), or ``tree`` on one device."""
    return tree if axis_name is None else _all_reduce(tree, jax.lax.psum, axis_name)


def policy_noise(key: jax.Array, batch_size: int, action_size: int) -> jax.Array:
    """The standard-normal noise of one update's three sampled actions (critic target, cost-critic target,
    actor), (3, batch_size, action_size): row i is what loss i would draw from the i-th of
    ``jax.random.split(key, 3)``. One vmapped draw, because XLA:CPU runs each draw as a loop with a cost
    per call, and a draw inside a loss gets recomputed inside the fusions that read it."""
    keys = jax.random.split(key, 3)
    return jax.vmap(lambda k: jax.random.normal(k, (batch_size, action_size)))(keys)


def make_update(
    cfg: SACConfig,
    action_size: int,
    log_prob_offset: float = 0.0,
    axis_name: str | None = None,
    lambda_clock_scale: float = 1.0,
    target_entropy: float = -6.0,
) -> Callable[[AgentState, Transition, jax.Array], tuple]:
    """One update: critic step, cost-critic step, soft target update, actor step, a temperature step
    (``alpha_auto`` only), and a lambda step on every ``lambda_update_every``-th update. Returns
    ``update(agent, batch, key, lambda_batch=None, noise=None) -> (agent, metrics)``; lambda steps on
    ``lambda_batch`` where one is given, else on ``batch``'s uniform rows; ``noise`` is
    ``policy_noise(key, ...)``, drawn here where not given. ``log_prob_offset``, ``target_entropy``: see
    make_losses.

    ``lambda_clock_scale``: the env steps one lambda step stands for (``Config.lambda_clock_scale``; the
    trainer passes it, 1 is the update clock). Every rule scales what it accumulates by it: the gradient
    rule's Adam rate is ``lambda_learning_rate * lambda_clock_scale``, the PID integral and the augmented
    step as in ``penalizers``.

    ``axis_name``: run data-parallel over that mapped axis (``shard_map``), each device with an equal share
    of the batch. The network gradients are averaged over the devices (their losses are batch means, so the
    average is the whole batch's gradient), lambda's is summed (its loss sums over the batch), and the
    metrics are averaged; every device then takes the same step, so the parameters stay identical."""
    nets = networks(cfg, action_size)
    opts = make_optimizers(cfg, cfg.lambda_learning_rate * lambda_clock_scale)
    losses = make_losses(cfg, nets, log_prob_offset, target_entropy)

    mean = functools.partial(device_mean, axis_name=axis_name)
    total = functools.partial(device_sum, axis_name=axis_name)

    def step(opt: optax.GradientTransformation, params: Params, opt_state: Any, grads: Params):
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    def update(
        agent: AgentState,
        batch: Transition,
        key: jax.Array,
        lambda_batch: Transition | None = None,
        noise: jax.Array | None = None,
    ) -> tuple[AgentState, dict]:
        k_critic, k_cost, k_actor = jax.random.split(key, 3)
        if noise is None:  # the same numbers the trainer draws ahead of its scan of updates
            noise = policy_noise(key, batch.reward.shape[0], action_size)
        alpha = temperature(cfg, agent)

        grads, critic_metrics = jax.grad(losses["critic"], has_aux=True)(
            agent.critic_params, agent.critic_target, agent.actor_params, batch, k_critic, alpha, noise[0]
        )
        grads = mean(grads)
        critic_params, critic_opt = step(opts.network, agent.critic_params, agent.critic_opt, grads)

        grads, cost_metrics = jax.grad(losses["cost_critic"], has_aux=True)(
            agent.cost_critic_params, agent.cost_critic_target, agent.actor_params, batch, k_cost, noise[1]
        )
        grads = mean(grads)
        cost_params, cost_opt = step(opts.network, agent.cost_critic_params, agent.cost_critic_opt, grads)

        critic_target = optax.incremental_update(critic_params, agent.critic_target, cfg.tau)
        cost_target = optax.incremental_update(cost_params, agent.cost_critic_target, cfg.tau)

        grads, actor_metrics = jax.grad(losses["actor"], has_aux=True)(
            agent.actor_params,
            critic_params,
            cost_params,
            agent.lagrange_multiplier,
            batch,
            k_actor,
            alpha,
            noise[2],
        )
        grads = mean(grads)
        actor_params, actor_opt = step(opts.actor, agent.actor_params, agent.actor_opt, grads)

        # The temperature, on the actor step's own samples (their log pi, without gradient to the actor).
        log_prob = actor_metrics.pop("log_prob")
        log_alpha, alpha_opt = agent.log_alpha, agent.alpha_opt
        if cfg.alpha_auto:
            grad, _ = jax.grad(losses["alpha"], has_aux=True)(agent.log_alpha, log_prob)
            log_alpha, alpha_opt = step(opts.actor, agent.log_alpha, agent.alpha_opt, mean(grad))
        actor_metrics["alpha"] = alpha

        # Lambda sees the real uniform rows only: a cost-balanced batch's last rows are drawn for their cost
        # (replay.sample_cost_balanced), and relabelled rows hold phases the policy never met (relabel.py);
        # either would skew the cost rate lambda steps on.
        # A separate lambda_batch (the newest transitions, SACConfig.lambda_window) replaces them.
        if lambda_batch is None:
            uniform_rows = cfg.lambda_batch_rows(batch.reward.shape[0])
            lambda_batch = jax.tree.map(lambda x: x[:uniform_rows], batch)
        if cfg.multiplier in ("pid", "augmented"):  # no gradient: the loss is reported only
            _, lambda_metrics = losses["lambda"](agent.lagrange_multiplier, cost_params, lambda_batch)
            signal = (
                lambda_batch.cost
                if cfg.lambda_signal == "cost"
                else nets.cost_critic.apply(cost_params, lambda_batch.obs, lambda_batch.action)
            )
            cost_rate = mean(jnp.mean(signal, axis=0))  # the whole batch's, over devices; per link if so
            if cfg.multiplier == "pid":
                stepped_multiplier, stepped_multiplier_state = penalizers.pid_step(
                    cfg, agent.lambda_opt, cost_rate, lambda_clock_scale
                )
            else:
                stepped_multiplier, stepped_multiplier_state = penalizers.augmented_step(
                    cfg, agent.lagrange_multiplier, agent.lambda_opt, cost_rate, lambda_clock_scale
                )
        else:
            grad, lambda_metrics = jax.grad(losses["lambda"], has_aux=True)(
                agent.lagrange_multiplier, cost_params, lambda_batch
            )
            grad = total(grad)
            stepped_multiplier, stepped_multiplier_state = step(
                opts.multiplier, agent.lagrange_multiplier, agent.lambda_opt, grad
            )
        if cfg.lambda_min is not None:  # projected gradient step: lambda stays at or above its floor
            stepped_multiplier = jnp.maximum(stepped_multiplier, cfg.lambda_min)
        count = agent.update_count + 1
        lambda_due = count % cfg.lambda_update_every == 0
        multiplier, multiplier_state = jax.tree.map(
            lambda new, old: jnp.where(lambda_due, new, old),
            (stepped_multiplier, stepped_multiplier_state),
            (agent.lagrange_multiplier, agent.lambda_opt),
        )

        agent = AgentState(
            actor_params=actor_params,
            critic_params=critic_params,
            critic_target=critic_target,
            cost_critic_params=cost_params,
            cost_critic_target=cost_target,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            cost_critic_opt=cost_opt,
            lagrange_multiplier=multiplier,
            lambda_opt=multiplier_state,
            log_alpha=log_alpha,
            alpha_opt=alpha_opt,
            update_count=count,
        )
        # lambda's loss is a batch sum like its gradient; the other losses are means.
        metrics = {**mean({**critic_metrics, **cost_metrics, **actor_metrics}), **total(lambda_metrics)}
        return agent, metrics

    return update
