"""lambda on the env-step clock: its Adam rate per lambda step is the one-env rate times the env steps one
update stands for, so lambda crosses 0 after about as many env steps at 1, 16 and 64 envs; on the old
per-update clock a 64-env run is still far below 0 by then."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.agents.losses import init_agent, make_update
from mjx_safe_sac.config import Config, ConfigError, EnvConfig, SACConfig, TrainConfig
from mjx_safe_sac.training.replay import Transition
from mjx_safe_sac.training.train import make_trainer

OBS, ACT = 48, 6


def config(num_envs: int, clock: str, **train) -> Config:
    # The paper's start, which is what the clock decides (lambda from -10 with no floor, no early phase; 0.5
    # starts at 100), the default 10,000 warm-up steps, which give the buffer its first costs, and small
    # networks and batch so that one env's 30k updates stay quick. The paper's observation: with the
    # obstacle's velocity (0.10's default) these tiny runs' lambdas crossed 0 at 27,648 / 38,912 / 72,704
    # env steps at 1 / 16 / 64 envs, as their policies' cost rates fell at different times.
    return Config(
        env=EnvConfig(observe_obstacle_velocity=False),
        sac=SACConfig(
            lambda_clock=clock, hidden_sizes=(16, 16), batch_size=128, lambda_init=-10.0, lambda_min=None
        ),
        train=TrainConfig(num_envs=num_envs, buffer_size=100_000, early_env_steps=0, **train),
    )


@pytest.mark.parametrize(
    ("num_envs", "updates_per_step", "clock", "rate"),
    [
        (64, 1.0, "env_steps", 0.064),
        (1, 1.0, "env_steps", 0.001),
        (16, 4.0, "env_steps", 0.004),  # 4 updates per vector step: each stands for 4 env steps
        (64, 0.5, "env_steps", 0.128),
        (64, 1.0, "update", 0.001),
    ],
)
def test_rate_per_lambda_step(num_envs, updates_per_step, clock, rate) -> None:
    cfg = config(num_envs, clock, updates_per_step=updates_per_step)
    assert cfg.lambda_learning_rate_per_step == pytest.approx(rate)


def test_first_adam_step_moves_lambda_by_the_scaled_rate() -> None:
    """Adam's first step is lr * sign(gradient): lambda moves by exactly the config's rate times the clock
    scale the trainer passes (1 and 64: the update clock, and 64 envs with one update per vector step)."""
    sac = SACConfig(lambda_update_every=1, hidden_sizes=(8,), batch_size=4)
    agent = init_agent(sac, OBS, ACT, jax.random.PRNGKey(0))
    batch = Transition(
        obs=jnp.zeros((4, OBS)), action=jnp.zeros((4, ACT)), reward=jnp.zeros(4), cost=jnp.ones(4),
        next_obs=jnp.zeros((4, OBS)), terminal=jnp.zeros(4),
    )  # fmt: skip
    for scale, rate in ((1.0, 0.001), (64.0, 0.064)):
        new, _ = jax.jit(make_update(sac, ACT, lambda_clock_scale=scale))(agent, batch, jax.random.PRNGKey(1))
        # every sample costs 1 > d, so lambda rises
        assert float(new.lagrange_multiplier - agent.lagrange_multiplier) == pytest.approx(rate, rel=1e-3)


def test_lambda_min_is_a_floor() -> None:
    """No cost in the batch pushes lambda down; with a floor it stops there, without one it goes below."""
    batch = Transition(
        obs=jnp.zeros((4, OBS)), action=jnp.zeros((4, ACT)), reward=jnp.zeros(4), cost=jnp.zeros(4),
        next_obs=jnp.zeros((4, OBS)), terminal=jnp.zeros(4),
    )  # fmt: skip
    for floor in (None, 0.0):
        sac = SACConfig(
            lambda_update_every=1, hidden_sizes=(8,), batch_size=4, lambda_init=0.0, lambda_min=floor
        )
        agent = init_agent(sac, OBS, ACT, jax.random.PRNGKey(0))
        update = jax.jit(make_update(sac, ACT, lambda_clock_scale=100.0))  # Adam at 0.001 x 100
        for i in range(3):
            agent, _ = update(agent, batch, jax.random.PRNGKey(i))
        lam = float(agent.lagrange_multiplier)
        assert lam == 0.0 if floor == 0.0 else lam == pytest.approx(-0.3, rel=1e-3)
    with pytest.raises(ConfigError, match="lambda_min"):
        SACConfig(lambda_init=-10.0)  # below the default floor of 0: the paper's start needs no floor
    assert SACConfig(lambda_init=-10.0, lambda_min=None).lambda_min is None


def test_the_floor_can_be_unset_from_the_command_line() -> None:
    """``--lambda-min none`` is no floor (the paper's), any number a floor, and a bad value one line."""
    from mjx_safe_sac.cli_options import OneLineParser, add_config_options, config_from_args

    parser = OneLineParser()
    add_config_options(parser)
    parse = lambda *argv: config_from_args(parser.parse_args(list(argv))).sac  # noqa: E731
    assert parse().lambda_min == 0.0 and parse().lambda_init == 100.0
    paper_start = parse("--lambda-init", "-10", "--lambda-min", "none")
    assert (paper_start.lambda_init, paper_start.lambda_min) == (-10.0, None)
    assert parse("--lambda-min", "-5", "--lambda-init", "-1").lambda_min == -5.0
    with pytest.raises(SystemExit):
        parser.parse_args(["--lambda-min", "zero"])


def test_a_config_from_before_the_early_phase_reads_as_it_ran() -> None:
    """0.4's config.json has no early_env_steps: its run had no early phase, and resumes without one."""
    values = Config().to_dict()
    del values["train"]["early_env_steps"]
    assert Config.from_dict(values).train.early_env_steps == 0
    assert Config.from_dict(Config().to_dict()).train.early_env_steps == TrainConfig().early_env_steps > 0


def test_old_config_reads_as_the_update_clock() -> None:
    values = Config().to_dict()
    del values["sac"]["lambda_clock"]  # a config.json from before the field existed
    assert Config.from_dict(values).sac.lambda_clock == "update"
    assert Config.from_dict(Config().to_dict()).sac.lambda_clock == "env_steps"
    with pytest.raises(ConfigError, match="lambda_clock"):
        SACConfig(lambda_clock="wall")


def first_crossing(cfg: Config, cap: int) -> int | None:
    """Env steps done when lambda is first >= 0 (checked after each iteration), or None by ``cap``."""
    trainer = make_trainer(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(cfg.train.seed))
    iteration = jax.jit(trainer.iteration, donate_argnums=0)
    while int(state.env_steps) < cap:
        state, _, _ = iteration(state)
        if float(state.agent.lagrange_multiplier) >= 0:
            return int(state.env_steps)
    return None


@pytest.fixture(scope="module")
def crossings() -> dict[int, int | None]:
    return {n: first_crossing(config(n, "env_steps"), cap=120_000) for n in (1, 16, 64)}


def test_lambda_crosses_zero_after_as_many_env_steps_at_any_env_count(crossings) -> None:
    steps = np.array([crossings[n] or np.inf for n in (1, 16, 64)], dtype=float)
    assert np.all(np.isfinite(steps)), crossings
    assert steps.max() / steps.min() <= 2.0, crossings


def test_per_update_clock_lags_at_64_envs(crossings) -> None:
    """The old clock: at 64 envs lambda moves 64x less per env step, so it is still below 0 at 3x the
    env steps the env-step clock needed."""
    cap = 3 * crossings[64]
    assert first_crossing(config(64, "update"), cap=cap) is None
