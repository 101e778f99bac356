"""How the Lagrange multiplier moves: each rule a small state and a pure update, chosen by ``multiplier``.

- ``gradient`` (the default, the paper's): Adam on lambda's loss ``-softplus_beta(lambda) sum_batch(c - d)``
  (``losses.make_update``; its state is the Adam state). lambda starts at ``lambda_init`` (100 by default;
  the paper protocol's -10) and enters the actor loss raw, clipped to ``lambda_min`` (0 by default, None in
  the paper protocol): below 0 it would reward cost.
- ``pid``: the PID Lagrangian (Stooke, Achiam & Abbeel 2020, "Responsive Safety in Reinforcement Learning
  by PID Lagrangian Methods"), on the sampled batch's cost rate ``J = mean_batch(c)`` (or ``mean Q_c`` with
  ``lambda_signal = "qc"``), once per lambda step:

      e      = J - d
      I      = max(0, I + k_i e)                         integral, never negative
      e_p    = a_p e_p + (1 - a_p) e                     smoothed error, the P term's input
      J_d    = a_d J_d + (1 - a_d) J                     smoothed cost, the D term's input
      D      = max(0, J_d - J_d[delay steps ago])        only a rising cost pushes lambda up
      lambda = clip(k_p e_p + I + k_d D, 0, lambda_max)

  lambda starts at ``pid_integral_init`` (0 by default), the integral's start, and never rewards cost. The
  gains are in these units (a cost rate in [0, 1] against d = 0.001, and lambda weighting Q_c, a discounted
  cost of up to 1 / (1 - gamma) = 100); they are untuned.
- ``augmented``: the augmented Lagrangian (method of multipliers; Nocedal & Wright 2006, eq. 17.65, the form
  lasgroup/safe-learning's penalizers use) for the constraint ``J <= d``. Its penalised objective adds
  ``psi(g) = -lambda g + c g^2 / 2`` for ``g = d - J`` while ``lambda - c g > 0``, else ``-lambda^2 / (2c)``;
  its gradient in J is ``max(0, lambda + c (J - d))`` times J's, which is the multiplier the step below
  gives the actor. Once per lambda step:

      lambda = max(0, lambda + c (J - d))                the multiplier step, never negative
      c      = min(c * growth, c_max)                    the penalty grows, so the step lengthens

  lambda starts at 0. With c fixed this is projected gradient ascent on lambda with step c; what the
  penalty adds is a step that grows over training. Untuned, like the PID gains.

On the env-step clock (``lambda_clock = "env_steps"``, the default) one lambda step stands for
``clock_scale = env_steps_per_update`` env steps (64 by default), as the paper's one-env code took one per
env step: the accumulating parts take that many times their step (the PID integral, ``k_i`` times
``clock_scale``; the augmented step, ``c`` times ``clock_scale``, and c's growth ``growth ** clock_scale``),
so lambda moves as far per env step at any env count, as the gradient rule's Adam rate is scaled. The PID's
proportional and derivative terms and its smoothing are per lambda step, unscaled.

With ``per_link_lambda`` lambda is a vector (6,), one per point of L, and every rule's state has that shape
(``shape`` below; the PID history is (pid_delay, 6)): the rules are elementwise, so each link's multiplier
takes exactly the scalar rule's step on its own signal J_i.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mjx_safe_sac.config import SACConfig


class PIDState(struct.PyTreeNode):
    integral: jax.Array  # shape: () or (6,) per link
    smoothed_error: jax.Array  # shape, e_p
    smoothed_cost: jax.Array  # shape, J_d
    history: jax.Array  # (pid_delay, *shape) the last pid_delay values of J_d, oldest first


def pid_init(cfg: SACConfig, shape: tuple[int, ...] = ()) -> PIDState:
    """The PID state for a lambda of ``shape`` (SACConfig.cost_shape): the integral at
    ``pid_integral_init``, the smoothed error and cost and their history at 0."""
    zero = jnp.zeros(shape, jnp.float32)
    integral = jnp.full(shape, cfg.pid_integral_init, jnp.float32)
    return PIDState(integral, zero, zero, jnp.zeros((cfg.pid_delay, *shape), jnp.float32))


def pid_initial_multiplier(cfg: SACConfig, shape: tuple[int, ...] = ()) -> jax.Array:
    """lambda before the first step: pid_init's integral, clipped as every step clips lambda."""
    return jnp.clip(pid_init(cfg, shape).integral, 0.0, cfg.pid_lambda_max)


def pid_step(
    cfg: SACConfig, state: PIDState, cost_rate: jax.Array, clock_scale: float = 1.0
) -> tuple[jax.Array, PIDState]:
    """One PID step on the batch's cost rate (of lambda's shape); returns (lambda, new state).
    ``clock_scale``: the env steps one lambda step stands for on the env-step clock (the integral moves
    ``clock_scale`` times as far; ``Config.lambda_clock_scale``), 1 on the update clock."""
    error = cost_rate - cfg.cost_limit
    integral = jnp.maximum(0.0, state.integral + clock_scale * cfg.pid_ki * error)
    smoothed_error = cfg.pid_smoothing * state.smoothed_error + (1.0 - cfg.pid_smoothing) * error
    smoothed_cost = cfg.pid_smoothing * state.smoothed_cost + (1.0 - cfg.pid_smoothing) * cost_rate
    derivative = jnp.maximum(0.0, smoothed_cost - state.history[0])
    raw = cfg.pid_kp * smoothed_error + integral + cfg.pid_kd * derivative
    multiplier = jnp.clip(raw, 0.0, cfg.pid_lambda_max)
    history = jnp.concatenate([state.history[1:], smoothed_cost[None]])
    return multiplier, PIDState(integral, smoothed_error, smoothed_cost, history)


class AugmentedState(struct.PyTreeNode):
    penalty: jax.Array  # c, of lambda's shape (its growth is the same for every link, kept per link anyway
    # so each link's rule state is the scalar rule's)


def augmented_init(cfg: SACConfig, shape: tuple[int, ...] = ()) -> AugmentedState:
    """The augmented Lagrangian's state for a lambda of ``shape`` (SACConfig.cost_shape)."""
    return AugmentedState(jnp.full(shape, cfg.augmented_penalty, jnp.float32))


def augmented_step(
    cfg: SACConfig,
    multiplier: jax.Array,
    state: AugmentedState,
    cost_rate: jax.Array,
    clock_scale: float = 1.0,
) -> tuple[jax.Array, AugmentedState]:
    """One multiplier step of the augmented Lagrangian on the batch's cost rate; returns (lambda, state).
    ``clock_scale`` as in pid_step: the step is ``clock_scale`` times as long, and c grows by
    ``growth ** clock_scale``, as over that many one-env-step lambda steps."""
    new_multiplier = jnp.maximum(0.0, multiplier + clock_scale * state.penalty * (cost_rate - cfg.cost_limit))
    growth = cfg.augmented_penalty_growth**clock_scale
    penalty = jnp.minimum(state.penalty * growth, cfg.augmented_penalty_max)
    return new_multiplier, AugmentedState(penalty)
