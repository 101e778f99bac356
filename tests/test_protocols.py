"""The ``paper`` protocol and the settings it is made of: per-method values, flags winning over it,
entropy in joint units against a hand computation, the original's goal shell, Xavier initialisation and
independently drawn targets."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac import experiments, protocols
from mjx_safe_sac.agents.losses import init_agent, make_losses
from mjx_safe_sac.agents.networks import MLP, make_networks, sample_action
from mjx_safe_sac.config import Config, ConfigError, EnvConfig, SACConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.train_cli import build_parser, config_from_args
from mjx_safe_sac.train_cli import main as train_main
from mjx_safe_sac.training.replay import Transition

OBS, ACT = 48, 6


def cli_config(*argv: str) -> Config:
    return config_from_args(build_parser().parse_args(list(argv)))


def test_paper_protocol_per_method_and_flags_win() -> None:
    scalarized = cli_config("--protocol", "paper")
    lagrangian = cli_config("--protocol", "paper", "--method", "lagrangian")
    for cfg in (scalarized, lagrangian):
        assert cfg.sac.lambda_clock == "env_steps" and cfg.sac.entropy_units == "joint"
        assert cfg.sac.hidden_sizes == (128, 128, 128) and cfg.sac.network_init == "xavier"
        assert cfg.sac.independent_targets and cfg.train.warmup_steps == 0
        # The original's start: lambda from -10 with no floor, and no early phase of more updates.
        assert (cfg.sac.lambda_init, cfg.sac.lambda_min, cfg.train.early_env_steps) == (-10.0, None, 0)
        assert (cfg.env.goal_tolerance, cfg.env.goal_shell_radius) == (0.03, 0.08)
        assert cfg.sac.cost_critic_bound is False  # the original's cost critic was unclipped (default: true)
        assert cfg.sac.scalarized_penalty == "hazard"  # Eq. 10 as written, whatever the default
    assert (scalarized.env.max_episode_steps, scalarized.sac.lambda_term_scale) == (3000, 1.0)
    assert (lagrangian.env.max_episode_steps, lagrangian.sac.lambda_term_scale) == (5000, 10.0)
    # A flag given on the command line wins over the protocol; the default protocol is the defaults.
    assert cli_config("--protocol", "paper", "--hidden-sizes", "64").sac.hidden_sizes == (64,)
    assert cli_config("--protocol", "default") == cli_config() == Config()
    with pytest.raises(ConfigError, match="protocol"):
        protocols.overrides("papr", "scalarized")


def test_experiment_protocol_is_applied_per_method(tmp_path: Path) -> None:
    args = experiments.build_parser().parse_args(
        ["compare", "--protocol", "paper", "--seeds", "1", "--out", str(tmp_path / "x")]
    )
    plan = experiments.plan_from_args(args)
    by_name = {g.name: g.config for g in plan.groups}
    assert by_name["lagrangian"].env.max_episode_steps == 5000
    assert by_name["lagrangian"].sac.lambda_term_scale == 10.0
    assert by_name["scalarized"].env.max_episode_steps == 3000
    assert by_name["scalarized"].sac.lambda_term_scale == 1.0
    assert all(c.sac.entropy_units == "joint" for c in by_name.values())


def test_protocol_is_refused_on_resume(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        train_main(["--resume", str(tmp_path), "--protocol", "paper"])
    assert exc.value.code == 2 and "--protocol" in capsys.readouterr().err


def test_joint_units_offset() -> None:
    cfg = Config(sac=SACConfig(entropy_units="joint"))
    assert cfg.log_prob_offset == pytest.approx(6 * math.log(1 / 0.0698132))  # ~15.97 nats
    assert cfg.log_prob_offset == pytest.approx(15.97, abs=0.01)
    assert Config(sac=SACConfig(entropy_units="action")).log_prob_offset == 0.0


@pytest.mark.parametrize("method", ["scalarized", "lagrangian"])
def test_entropy_units_shift_the_losses_by_hand(method: str) -> None:
    """With the same sample, the offset k lowers the critic target by gamma alpha k where not terminal,
    and raises the actor loss by alpha k on the samples whose reward term counts (all, or those with c=0)."""
    sac = SACConfig(method=method, hidden_sizes=(16,), alpha=0.2)
    agent = init_agent(sac, OBS, ACT, jax.random.PRNGKey(0))
    nets = make_networks(ACT, sac.hidden_sizes)
    rng = np.random.default_rng(0)
    batch = Transition(
        obs=jnp.asarray(rng.normal(size=(32, OBS)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, size=(32, ACT)), jnp.float32),
        reward=jnp.asarray(rng.normal(size=32), jnp.float32),
        cost=jnp.asarray(rng.integers(0, 2, size=32), jnp.float32),
        next_obs=jnp.asarray(rng.normal(size=(32, OBS)), jnp.float32),
        terminal=jnp.asarray(rng.integers(0, 2, size=32), jnp.float32),
    )
    k = 15.97
    plain, shifted = make_losses(sac, nets, 0.0), make_losses(sac, nets, k)
    key = jax.random.PRNGKey(3)
    critic_args = (agent.critic_params, agent.critic_target, agent.actor_params, batch, key)
    q = np.asarray(nets.critic.apply(agent.critic_params, batch.obs, batch.action))  # (2, B)
    loss0, _ = plain["critic"](*critic_args)
    loss1, _ = shifted["critic"](*critic_args)
    # The target by hand (same key, so the same a'), then shifted by the predicted amount.
    shift = -sac.gamma * (1 - np.asarray(batch.terminal)) * sac.alpha * k  # (B,)
    next_action, next_log_prob = sample_action(nets.actor, agent.actor_params, batch.next_obs, key)
    next_q = np.min(np.asarray(nets.critic.apply(agent.critic_target, batch.next_obs, next_action)), axis=0)
    y0 = np.asarray(batch.reward) + sac.gamma * (1 - np.asarray(batch.terminal)) * (
        next_q - sac.alpha * np.asarray(next_log_prob)
    )
    assert float(loss0) == pytest.approx(np.sum(np.mean((q - y0) ** 2, axis=-1)), rel=1e-5)
    assert float(loss1) == pytest.approx(np.sum(np.mean((q - y0 - shift) ** 2, axis=-1)), rel=1e-5)

    actor_args = (
        agent.actor_params,
        agent.critic_params,
        agent.cost_critic_params,
        jnp.asarray(2.0),
        batch,
        key,
    )
    a0, m0 = plain["actor"](*actor_args)
    a1, m1 = shifted["actor"](*actor_args)
    weight = 1 - np.asarray(batch.cost) if method == "scalarized" else np.ones(32)
    assert float(a1 - a0) == pytest.approx(sac.alpha * k * weight.mean(), rel=1e-4)
    assert float(m1["entropy"]) == pytest.approx(float(m0["entropy"]))  # reported in action units


def quantities(cfg: EnvConfig, ee_offset: float) -> task.StepQuantities:
    """Step quantities with the EE ``ee_offset`` metres from the goal (along x) and the obstacle far away."""
    points = np.tile(np.asarray(cfg.goal) + [ee_offset, 0.0, 0.0], (6, 1))
    far = np.asarray([1.5, 1.5, 1.5])
    return task.step_quantities(cfg, points, np.zeros(3), np.zeros(6), np.zeros(6), far, np, np.zeros(3))


def test_goal_shell_of_the_original() -> None:
    paper = EnvConfig(goal_tolerance=0.03, goal_shell_radius=0.08)
    reached = {d: bool(quantities(paper, d).reached_goal) for d in (0.0, 0.04, 0.06, 0.10, 0.109, 0.12)}
    assert reached == {0.0: False, 0.04: False, 0.06: True, 0.10: True, 0.109: True, 0.12: False}
    ours = EnvConfig()  # a ball of 0.05 m
    assert [bool(quantities(ours, d).reached_goal) for d in (0.0, 0.049, 0.051)] == [True, True, False]
    with pytest.raises(ConfigError, match="goal_shell_radius"):
        EnvConfig(goal_shell_radius=-0.1)


def test_xavier_init_and_independent_targets() -> None:
    sac = SACConfig(network_init="xavier", independent_targets=True, hidden_sizes=(128, 128, 128))
    agent = init_agent(sac, OBS, ACT, jax.random.PRNGKey(0))
    layers = agent.actor_params["params"]["MLP_0"]
    fans = [(OBS, 128), (128, 128), (128, 128), (128, 2 * ACT)]
    for i, (fan_in, fan_out) in enumerate(fans):
        w, b = np.asarray(layers[f"Dense_{i}"]["kernel"]), np.asarray(layers[f"Dense_{i}"]["bias"])
        bound = math.sqrt(6 / (fan_in + fan_out))
        assert w.shape == (fan_in, fan_out) and np.abs(w).max() <= bound and np.abs(w).max() > 0.95 * bound
        assert np.var(w) == pytest.approx(bound**2 / 3, rel=0.1)  # uniform(-b, b)
        assert not b.any()
    # Every weight matrix of both targets was drawn on its own (biases are zero in both).
    for net, target in (
        (agent.critic_params, agent.critic_target),
        (agent.cost_critic_params, agent.cost_critic_target),
    ):
        pairs = zip(jax.tree_util.tree_leaves_with_path(net), jax.tree.leaves(target))
        kernels = [bool(jnp.any(a != b)) for (path, a), b in pairs if "kernel" in jax.tree_util.keystr(path)]
        assert kernels and all(kernels)
    # Defaults: flax's own Dense initialisation, targets copied.
    default = init_agent(SACConfig(hidden_sizes=(16,)), OBS, ACT, jax.random.PRNGKey(0))
    assert jax.tree.all(jax.tree.map(jnp.array_equal, default.critic_params, default.critic_target))
    kernel = np.asarray(
        MLP((64,), 1).init(jax.random.PRNGKey(5), jnp.zeros((1, OBS)))["params"]["Dense_0"]["kernel"]
    )
    assert np.var(kernel) == pytest.approx(1 / OBS, rel=0.1)  # flax's lecun-normal: variance 1 / fan_in
    assert np.var(kernel) != pytest.approx(2 / (OBS + 64), rel=0.1)  # not Xavier's 2 / (fan_in + fan_out)
