"""The goal-critic probe and the goal bonus, on hand-made policies and critics whose answers are known."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac.agents.losses import init_agent
from mjx_safe_sac.config import HOME_EE, Config, EnvConfig, SACConfig
from mjx_safe_sac.envs import env as env_lib
from mjx_safe_sac.envs import task
from mjx_safe_sac.evaluation import evaluate, goal_critic
from mjx_safe_sac.training import checkpoint

HIDDEN = (8, 8)


def constant(params: dict, bias: float | np.ndarray) -> dict:
    """Flax parameters whose every kernel is zero, so each MLP in them outputs its last layer's bias
    (``bias``), whatever the input: the actor's one MLP, or each of the twin critics'."""
    out = jax.tree.map(jnp.zeros_like, params)
    for layers in out["params"].values():
        last = sorted(layers, key=lambda name: int(name.split("_")[1]))[-1]
        layers[last]["bias"] = jnp.broadcast_to(jnp.asarray(bias, jnp.float32), layers[last]["bias"].shape)
    return out


def hand_run(goal_offset: float, q_value: float, log_std: float, goal_bonus: float = 0.0) -> evaluate.Run:
    """A run whose policy's mean is 0 (the arm stays at home) with the given spread, whose critics say
    ``q_value`` for everything, and whose goal is ``goal_offset`` m from the home flange along x."""
    goal = (HOME_EE[0] + goal_offset, HOME_EE[1], HOME_EE[2])
    cfg = Config(
        env=EnvConfig(goal=goal, max_episode_steps=40, goal_bonus=goal_bonus),
        sac=SACConfig(hidden_sizes=HIDDEN),
    )
    agent = init_agent(cfg.sac, task.env_observation_size(cfg.env), 6, jax.random.PRNGKey(0))
    agent = agent.replace(
        actor_params=constant(agent.actor_params, np.r_[np.zeros(6), np.full(6, log_std)]),
        critic_params=constant(agent.critic_params, q_value),
    )
    params = checkpoint.policy_params(agent)
    return evaluate.Run(path=Path("."), cfg=cfg, params=params)


def test_hover_counts_the_steps_near_the_goal_before_arriving() -> None:
    # 5 steps: 0.3 m, then 0.10, 0.08, 0.09 (hovering), then 0.04 (arrives at step 5).
    dist = np.array([0.3, 0.10, 0.08, 0.09, 0.04])
    qpos = np.zeros((5, 6))
    qpos[:, 0] = [0.0, 0.1, 0.1, 0.1, 0.1]  # the pan joint moves once, before the hover
    qpos[:, 5] = [0.0, 0.0, 0.3, 0.6, 0.6]  # wrist 3 turns 0.3 per step while hovering
    gap, std = np.array([0.5, 0.4, 0.3, 0.2, 0.05]), np.array([1.0, 0.2, 0.4, 0.6, 9.0])
    got = goal_critic.hover(dist, qpos, ends=5, arrived=True, near=0.12, hazard_gap=gap, std=std)
    assert got["hazard_gap_at_end"] == 0.05 and got["hover_std"] == pytest.approx(0.4)  # steps 2-4
    assert got["hover_steps"] == 3 and got["arrived"] and got["length"] == 5
    # consecutive hover steps: 1->2, 2->3: arm |dq| 0, wrist |dq| (0.3 / 3, 0.3 / 3) per step
    assert got["arm_dq"] == pytest.approx(0.0) and got["wrist_dq"] == pytest.approx(0.1)


def test_critic_at_arrival_ranks_against_the_share_that_arrives() -> None:
    q = np.array([5.0, 4.0, 3.0, 2.0, 1.0, 0.0, -1.0, -2.0, -3.0, -4.0] * 2)
    reward = np.full(20, -0.02)
    arrives = np.zeros(20, bool)
    arrives[[0, 10]] = True  # the two best (q = 5) arrive
    got = goal_critic.critic_at_arrival(q, reward, arrives)
    assert got["arrive_share"] == 0.1 and got["arrive_share_top"] == 1.0  # top 5% of 20: one candidate
    assert got["arriving"] == 2 and got["terminal_error_mean"] == pytest.approx(5.02)
    assert got["terminal_error_rms"] == pytest.approx(5.02)
    assert got["gap"] == pytest.approx(5.0 - np.mean([4, 3, 2, 1, 0, -1, -2, -3, -4]))


def test_goal_bonus_is_added_on_the_arriving_step_only() -> None:
    near, far = [
        EnvConfig(goal=(HOME_EE[0] + dx, HOME_EE[1], HOME_EE[2]), goal_bonus=7.0) for dx in (0.03, 0.3)
    ]
    for cfg, arrives in ((near, True), (far, False)):
        env, plain = env_lib.SafeReachEnv(cfg), env_lib.SafeReachEnv(EnvConfig(goal=cfg.goal))
        a, b = (e.step(e.reset(jax.random.PRNGKey(0)), jnp.zeros(6)) for e in (env, plain))
        assert bool(a.metrics["reached_goal"]) is arrives
        assert float(a.reward) == pytest.approx(float(b.reward) + (7.0 if arrives else 0.0), abs=1e-6)
        assert float(b.reward) == pytest.approx(
            -np.linalg.norm(np.asarray(HOME_EE) - np.asarray(cfg.goal)), abs=1e-4
        )


def test_a_still_arm_near_the_goal_hovers_to_the_time_limit() -> None:
    # Mean 0: the deterministic arm never moves, 0.08 m from the goal: every one of the 40 steps hovers.
    run = hand_run(goal_offset=0.08, q_value=0.0, log_std=-1.0)
    result = goal_critic.probe(run, envs=2, near=0.12, back=2, candidates=64, steps=40, seed=0)
    for episode in result["episodes"]:
        assert not episode["arrived"] and episode["length"] == 40 and episode["hover_steps"] == 40
        assert episode["arm_dq"] == pytest.approx(0.0, abs=1e-6) and episode["wrist_dq"] == pytest.approx(
            0.0, abs=1e-6
        )


@pytest.mark.parametrize("bonus", [0.0, 5.0])
def test_terminal_error_is_the_critic_minus_the_arriving_reward(bonus: float) -> None:
    # 0.04 m from the goal: the first step arrives for small actions and not for large ones. The critic
    # says 1.5 for everything, so an arriving candidate's error is 1.5 - (bonus - distance), distance < 0.05.
    run = hand_run(goal_offset=0.04, q_value=1.5, log_std=-3.0, goal_bonus=bonus)
    result = goal_critic.probe(run, envs=2, near=0.12, back=1, candidates=256, steps=40, seed=0)
    assert all(e["arrived"] and e["length"] == 1 for e in result["episodes"])
    probes = result["probes"]
    assert len(probes) == 2 and all(0.0 < p["arrive_share"] < 1.0 for p in probes)
    for p in probes:  # every arriving candidate's error in [1.5 - bonus, 1.5 - bonus + 0.05)
        assert 1.5 - bonus <= p["terminal_error_mean"] < 1.5 - bonus + 0.05
        ends = sorted(abs(e) for e in (1.5 - bonus, 1.5 - bonus + 0.05))  # RMS: between the |error|s
        assert ends[0] - 1e-6 <= p["terminal_error_rms"] <= ends[1] + 1e-6
    assert all(p["gap"] == pytest.approx(0.0) for p in probes)  # a constant critic tells nothing apart
    figures = goal_critic.summary(result)
    assert figures["deterministic"]["goal_rate"] == 1.0 and figures["critic"]["states"] == 2
    pooled = [p["terminal_error_mean"] * p["arriving"] for p in probes]  # pooled over both states
    assert figures["critic"]["terminal_error_mean"] == pytest.approx(
        sum(pooled) / sum(p["arriving"] for p in probes)
    )
    assert figures["critic"]["arriving_candidates"] == sum(p["arriving"] for p in probes)


def test_cli_refuses_bad_input_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for argv, message in (
        ([str(tmp_path / "missing")], "no such run directory"),
        ([str(tmp_path), "--envs", "0"], "--envs: must be >= 1"),
        ([str(tmp_path), "--checkpoint", "eval:x"], "expected eval:ENV_STEPS (a number)"),
        ([str(tmp_path)], "no run directory (config.json and episodes.csv)"),
    ):
        with pytest.raises(SystemExit) as exc:
            goal_critic.main(argv)
        err = capsys.readouterr().err
        assert exc.value.code == 2 and message in err and err.count("\n") == 1


def test_cli_writes_its_record_and_table(tmp_path: Path) -> None:
    run = hand_run(goal_offset=0.04, q_value=0.0, log_std=-3.0)
    out = tmp_path / "root" / "seed0"
    out.mkdir(parents=True)
    (out / "config.json").write_text(json.dumps(run.cfg.to_dict()))
    (out / "episodes.csv").write_text("")
    (out / "eval").mkdir()  # eval.py's output in a run: an episodes.csv, and no run
    (out / "eval" / "episodes.csv").write_text("")
    agent = init_agent(run.cfg.sac, task.env_observation_size(run.cfg.env), 6, jax.random.PRNGKey(0))
    agent = agent.replace(actor_params=run.params["actor_params"], critic_params=run.params["critic_params"])
    checkpoint.save_params(out / checkpoint.PARAMS_FILE, agent)
    report = tmp_path / "report"
    argv = [
        str(out.parent),
        "--envs",
        "2",
        "--steps",
        "20",
        "--candidates",
        "32",
        "--back",
        "1",
        "--out",
        str(report),
    ]
    assert goal_critic.main(argv) == 0
    got = json.loads((report / "goal_critic.json").read_text())
    (record,) = got["runs"]
    assert record["run"] == str(out) and record["summary"]["deterministic"]["goal_rate"] == 1.0
    assert len(record["episodes"]) == 2 and got["where"]["cpu_count"] and got["options"]["candidates"] == 32
    assert "--candidates 32" in got["command"] and "--near" not in got["command"]
    assert f"| {out} | 1.000 |" in (report / "summary.md").read_text()
