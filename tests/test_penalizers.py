"""The multiplier rules: the PID and augmented Lagrangians against hand computations, and wired into
training."""

from __future__ import annotations

import dataclasses

import costly_start
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.agents import penalizers
from mjx_safe_sac.agents.losses import init_agent, make_update
from mjx_safe_sac.config import Config, ConfigError, EnvConfig, SACConfig, TrainConfig
from mjx_safe_sac.training.replay import Transition

PID = SACConfig(multiplier="pid", pid_kp=2.0, pid_ki=0.5, pid_kd=3.0, pid_delay=2, pid_smoothing=0.5,
                pid_lambda_max=1.0, cost_limit=0.1)  # fmt: skip


def by_hand(rates: list[float], clock_scale: float = 1.0, integral: float = 0.0) -> list[float]:
    """The PID equations of penalizers.py, step by step in plain Python, from ``integral``."""
    e_p = j_d = 0.0
    history = [0.0, 0.0]  # pid_delay = 2
    out = []
    for j in rates:
        e = j - 0.1
        integral = max(0.0, integral + clock_scale * 0.5 * e)
        e_p = 0.5 * e_p + 0.5 * e
        j_d = 0.5 * j_d + 0.5 * j
        d = max(0.0, j_d - history[0])
        out.append(min(max(2.0 * e_p + integral + 3.0 * d, 0.0), 1.0))
        history = history[1:] + [j_d]
    return out


def test_pid_steps_match_a_hand_computation() -> None:
    # Rising, then zero cost: the integral winds up and back down (never below 0), the derivative term
    # only acts while the smoothed cost rises, and the cap holds at 1.
    rates = [0.3, 0.5, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.9, 0.9]
    state, got = penalizers.pid_init(PID), []
    for j in rates:
        lam, state = penalizers.pid_step(PID, state, jnp.asarray(j, jnp.float32))
        got.append(float(lam))
    np.testing.assert_allclose(got, by_hand(rates), rtol=1e-6, atol=1e-7)
    assert max(got) == 1.0 and min(got) == 0.0  # the clip at both ends was exercised
    assert float(state.integral) >= 0.0


def test_a_started_integral_starts_lambda_there_and_steps_from_it() -> None:
    # pid_integral_init = 0.7: lambda is 0.7 before any step (init_agent) and the steps are the hand
    # computation's from an integral of 0.7; zero cost then winds lambda down to its clip at 0.
    cfg = dataclasses.replace(PID, pid_integral_init=0.7)
    agent = init_agent(dataclasses.replace(cfg, hidden_sizes=(8,)), 48, 6, jax.random.PRNGKey(0))
    assert float(agent.lagrange_multiplier) == pytest.approx(0.7)
    rates = [0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    state, got = penalizers.pid_init(cfg), []
    for j in rates:
        lam, state = penalizers.pid_step(cfg, state, jnp.asarray(j, jnp.float32))
        got.append(float(lam))
    np.testing.assert_allclose(got, by_hand(rates, integral=0.7), rtol=1e-6, atol=1e-6)
    assert got[-1] == 0.0 and 0.0 <= float(state.integral) < 0.7
    assert by_hand(rates) != by_hand(rates, integral=0.7)  # the start is seen in the steps


def _batch(cost: float) -> Transition:
    n, k = 64, jax.random.split(jax.random.PRNGKey(0), 4)
    return Transition(
        obs=jax.random.normal(k[0], (n, 48)), action=jax.random.uniform(k[1], (n, 6), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (n,)), cost=jnp.where(jnp.arange(n) < cost * n, 1.0, 0.0),
        next_obs=jax.random.normal(k[3], (n, 48)), terminal=jnp.zeros((n,)),
    )  # fmt: skip


def test_the_gradient_rule_is_the_default() -> None:
    assert SACConfig().multiplier == "gradient"
    agent = init_agent(SACConfig(hidden_sizes=(8,)), 48, 6, jax.random.PRNGKey(0))
    assert float(agent.lagrange_multiplier) == 100.0  # lambda_init, Adam's state beside it


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"multiplier": "newton"}, "multiplier"), ({"pid_delay": 0}, "pid_delay"),
     ({"pid_smoothing": 1.0}, "pid_smoothing"), ({"pid_ki": -1.0}, "pid_ki"),
     ({"pid_lambda_max": 0.0}, "pid_lambda_max"), ({"pid_integral_init": -1.0}, "pid_integral_init"), ({"augmented_penalty": 0.0}, "augmented_penalty"),
     ({"augmented_penalty_growth": 0.5}, "augmented_penalty_growth"),
     ({"augmented_penalty_max": -1.0}, "augmented_penalty_max")],
)  # fmt: skip
def test_bad_multiplier_settings_name_their_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"^{field}: "):
        SACConfig(**kwargs)


AUGMENTED = SACConfig(multiplier="augmented", augmented_penalty=2.0, augmented_penalty_growth=1.5,
                      augmented_penalty_max=4.0, cost_limit=0.1)  # fmt: skip


def augmented_by_hand(rates: list[float], clock_scale: float = 1.0) -> list[float]:
    lam, c, out = 0.0, 2.0, []
    for j in rates:
        lam = max(0.0, lam + clock_scale * c * (j - 0.1))
        c = min(c * 1.5**clock_scale, 4.0)
        out.append(lam)
    return out


def test_augmented_steps_match_a_hand_computation() -> None:
    # Cost above the limit pushes lambda up by a lengthening step (c 2, 3, 4, then capped), below it
    # pulls lambda down to its floor at 0 and no further.
    rates = [0.3, 0.5, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.9]
    lam, state, got = jnp.zeros(()), penalizers.augmented_init(AUGMENTED), []
    for j in rates:
        lam, state = penalizers.augmented_step(AUGMENTED, lam, state, jnp.asarray(j, jnp.float32))
        got.append(float(lam))
    np.testing.assert_allclose(got, augmented_by_hand(rates), rtol=1e-6, atol=1e-6)  # float32
    assert min(got) == 0.0 and float(state.penalty) == 4.0  # the floor and the cap were reached


@pytest.mark.parametrize("rule", ["pid", "augmented"])
def test_on_the_env_step_clock_the_accumulating_terms_scale(rule: str) -> None:
    """With clock_scale k the PID integral and the augmented step (and c's growth) move k times as far
    per lambda step; the clock's k is the env steps per update (64 at the defaults, 1 per update)."""
    rates, k = [0.12, 0.3, 0.0, 0.0, 0.2], 0.25  # k < 1 keeps the PID below its cap of 1
    lam, got = jnp.zeros(()), []
    state = penalizers.pid_init(PID) if rule == "pid" else penalizers.augmented_init(AUGMENTED)
    for j in rates:
        rate = jnp.asarray(j, jnp.float32)
        if rule == "pid":
            lam, state = penalizers.pid_step(PID, state, rate, k)
        else:
            lam, state = penalizers.augmented_step(AUGMENTED, lam, state, rate, k)
        got.append(float(lam))
    hand = by_hand if rule == "pid" else augmented_by_hand
    np.testing.assert_allclose(got, hand(rates, k), rtol=1e-5, atol=1e-6)
    assert not np.allclose(got, hand(rates, 1.0))  # the scale changed the steps
    assert Config().lambda_clock_scale == 64.0
    assert Config(train=TrainConfig(num_envs=1024)).lambda_clock_scale == 64.0  # 16 updates per vector step
    assert Config(sac=SACConfig(lambda_clock="update")).lambda_clock_scale == 1.0


@pytest.mark.parametrize("rule", ["pid", "augmented"])
def test_the_update_steps_lambda_on_the_batch_cost_rate(rule: str) -> None:
    """Wired into the update, each rule takes its hand-computed steps on the sampled batch's cost rate;
    lambda starts at 0, not at lambda_init."""
    base, hand = {"pid": (PID, by_hand), "augmented": (AUGMENTED, augmented_by_hand)}[rule]
    cfg = dataclasses.replace(base, hidden_sizes=(16, 16), batch_size=64, lambda_update_every=1)
    agent = init_agent(cfg, 48, 6, jax.random.PRNGKey(1))
    assert float(agent.lagrange_multiplier) == 0.0
    update = jax.jit(make_update(cfg, 6))
    lams = []
    for step, rate in enumerate((0.25, 0.5, 0.0)):
        agent, _ = update(agent, _batch(rate), jax.random.PRNGKey(step))
        lams.append(float(agent.lagrange_multiplier))
    np.testing.assert_allclose(lams, hand([0.25, 0.5, 0.0]), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("rule", ["pid", "augmented"])
def test_a_run_with_each_rule_trains(rule: str) -> None:
    """A few real iterations with each rule: lambda stays at or above 0 and training stays finite."""
    from mjx_safe_sac.training.train import make_trainer

    cfg = Config(
        env=EnvConfig(max_episode_steps=40),
        sac=SACConfig(multiplier=rule, hidden_sizes=(16, 16), batch_size=64),
        train=TrainConfig(num_envs=8, steps_per_iteration=8, updates_per_step=1.0, buffer_size=4096,
                          warmup_steps=128),
    )  # fmt: skip
    trainer = make_trainer(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    iteration = jax.jit(trainer.iteration)
    for _ in range(6):
        state, metrics, _ = iteration(state)
    assert float(metrics["learning"]) == 1.0 and float(metrics["all_finite"]) == 1.0
    assert float(metrics["lagrange_multiplier"]) >= 0.0
    if rule == "pid":
        assert float(metrics["lagrange_multiplier"]) <= cfg.sac.pid_lambda_max


def test_the_trainer_puts_pid_on_the_env_step_clock() -> None:
    """Through the real trainer: with costs from the first step (the obstacle stands still beside the home
    flange) the PID's integral moves 8x as far per lambda step on the env-step clock (8 envs, one update
    per vector step) as on the update clock, so its lambda ends well above."""
    final = {}
    for clock in ("env_steps", "update"):
        sac = SACConfig(
            multiplier="pid", pid_kp=0.0, hidden_sizes=(16, 16), batch_size=64, lambda_clock=clock
        )
        cfg, state, metrics = costly_start.run(sac)
        assert cfg.lambda_clock_scale == (8.0 if clock == "env_steps" else 1.0)
        assert float(metrics["learning"]) == 1.0
        final[clock] = float(metrics["lagrange_multiplier"])
    assert final["update"] > 0.0  # the costs were there, and the integral took them
    assert final["env_steps"] > 4.0 * final["update"], final
