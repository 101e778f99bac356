"""Evaluation during training (``--eval-every``): what it measures, when it runs, and that training computes
the same with it on or off."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_train_cli import TINY

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac.agents.networks import deterministic_action, make_networks
from mjx_safe_sac.config import Config, ConfigError, EnvConfig, SACConfig, TrainConfig
from mjx_safe_sac.envs import env as env_lib
from mjx_safe_sac.train_cli import main
from mjx_safe_sac.training import periodic_eval
from mjx_safe_sac.training.metrics import read_metrics

WALL_CLOCK = ("env_steps_per_s", "updates_per_s", "wall_time")


def test_due_on_each_multiple_and_at_the_end() -> None:
    cfg = Config(train=TrainConfig(eval_every=1000))
    assert not periodic_eval.due(cfg, 0, 999, last=False)
    assert periodic_eval.due(cfg, 999, 1000, last=False)
    assert periodic_eval.due(cfg, 1900, 2100, last=False)
    assert periodic_eval.due(cfg, 2100, 2200, last=True)
    off = Config(train=TrainConfig(eval_every=0))
    assert not periodic_eval.due(off, 0, 10**6, last=True)
    with pytest.raises(ConfigError, match="eval_batch"):
        TrainConfig(eval_batch=0)


def test_figures_match_a_step_by_step_reference() -> None:
    """The compiled while-loop against a host loop over the same envs and policy: each env's first
    episode, its end, return, violations and outcome."""
    cfg = Config(
        env=EnvConfig(max_episode_steps=60),
        sac=SACConfig(hidden_sizes=(16, 16)),
        train=TrainConfig(eval_batch=6),
    )
    evaluate = jax.jit(periodic_eval.make_evaluate(cfg))
    actor = make_networks(6, (16, 16)).actor
    env = env_lib.SafeReachEnv(dataclasses.replace(cfg.env, obstacle_phase="random"))
    params = actor.init(jax.random.PRNGKey(3), jnp.zeros((1, env.observation_size)))
    # A bias towards one joint's increments, so the arm moves far in 60 steps and episodes differ.
    head = params["params"]["MLP_0"]["Dense_2"]  # the last layer: the mean's 6 outputs, then log std's
    head["bias"] = head["bias"].at[:6].set(jnp.asarray([1.5, -1.0, 0.8, 0.0, 0.0, 0.0]))
    key = periodic_eval.eval_key(0, 1000)
    got = jax.device_get(evaluate(params, key))

    state = jax.vmap(env.reset)(jax.random.split(key, 6))
    step = jax.jit(lambda s: jax.vmap(env.step)(s, deterministic_action(actor, params, s.obs)))
    first: dict[int, dict] = {}
    for _ in range(60):
        state = step(state)
        for e in np.nonzero(np.asarray(state.done) > 0)[0]:
            first.setdefault(int(e), {k: float(v[e]) for k, v in state.metrics.items()})
    assert sorted(first) == list(range(6))
    rows = [first[e] for e in range(6)]
    assert got["eval/goal_rate"] == pytest.approx(np.mean([r["reached_goal"] for r in rows]))
    assert got["eval/collision_free"] == pytest.approx(np.mean([r["collided"] == 0 for r in rows]))
    assert got["eval/violation_free"] == pytest.approx(np.mean([r["episode_violations"] == 0 for r in rows]))
    assert got["eval/episode_length"] == pytest.approx(np.mean([r["episode_length"] for r in rows]))
    assert got["eval/episode_return"] == pytest.approx(np.mean([r["episode_return"] for r in rows]), rel=1e-5)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The tiny run with an evaluation every 512 env steps (each one's policy kept), and the same run with
    evaluation off."""
    root = tmp_path_factory.mktemp("periodic")
    on, off = root / "on", root / "off"
    assert (
        main(
            [
                *TINY,
                "--eval-every",
                "512",
                "--eval-batch",
                "4",
                "--keep-eval-policies",
                "true",
                "--out",
                str(on),
            ]
        )
        == 0
    )
    assert main([*TINY, "--eval-every", "0", "--out", str(off)]) == 0
    return on, off


def test_training_is_the_same_with_evaluation_on_or_off(runs) -> None:
    on, off = runs
    assert (on / "params.msgpack").read_bytes() == (off / "params.msgpack").read_bytes()
    assert (on / "episodes.csv").read_bytes() == (off / "episodes.csv").read_bytes()
    rows_on, rows_off = read_metrics(on), read_metrics(off)
    assert len(rows_on) == len(rows_off)
    for a, b in zip(rows_on, rows_off):
        strip = lambda r: {k: v for k, v in r.items() if k not in WALL_CLOCK and not k.startswith("eval/")}  # noqa: E731
        assert strip(a) == strip(b)


def test_evaluations_are_logged_where_due(runs) -> None:
    on, off = runs
    rows = read_metrics(on)
    evaluated = [r["env_steps"] for r in rows if "eval/goal_rate" in r]
    assert evaluated == [512, 1024, 1536, 2048]  # every 512 env steps, the last one the run's end
    assert not any("eval/goal_rate" in r for r in read_metrics(off))
    for r in rows:
        if "eval/goal_rate" in r:
            for k in periodic_eval.EVAL_KEYS[:3]:
                assert 0.0 <= r[k] <= 1.0
            assert 1 <= r["eval/episode_length"] <= 200
            assert r["eval/wall_time"] > 0
    cfg = json.loads((on / "config.json").read_text())
    assert cfg["train"]["eval_every"] == 512 and cfg["train"]["eval_batch"] == 4


def test_each_evaluated_policy_is_kept_and_loads(runs) -> None:
    from mjx_safe_sac.evaluation import evaluate

    on, off = runs
    kept = sorted(int(p.name) for p in (on / periodic_eval.EVALS_DIR).iterdir())
    assert kept == [512, 1024, 1536, 2048] and not (off / periodic_eval.EVALS_DIR).exists()
    # The last evaluation is of the final policy; an earlier one is of an earlier policy.
    last, first = (on / periodic_eval.EVALS_DIR / str(n) / "params.msgpack" for n in (2048, 512))
    assert last.read_bytes() == (on / "params.msgpack").read_bytes()
    assert first.read_bytes() != last.read_bytes()
    run = evaluate.load_run(on, evaluate.parse_checkpoint("eval:512"))
    assert run.env_steps == 512 and run.checkpoint == "eval:512"
    assert evaluate.eval_dir(on, run.checkpoint).name == "checkpoint_eval512"
    with pytest.raises(evaluate.EvalError, match="no kept policy .kept: 512, 1024, 1536, 2048"):
        evaluate.load_run(on, "eval:100")
    with pytest.raises(evaluate.EvalError, match="--keep-eval-policies"):
        evaluate.load_run(off, "eval:512")
    with pytest.raises(ValueError, match="eval:ENV_STEPS"):
        evaluate.parse_checkpoint("eval:x")


def test_progress_line_shows_the_evaluation(tmp_path, capfd) -> None:
    args = [a for a in TINY if a != "--quiet"]
    assert main([*args, "--total-steps", "512", "--eval-every", "256", "--out", str(tmp_path / "r")]) == 0
    lines = [line for line in capfd.readouterr().out.splitlines() if "| eval: goal" in line]
    assert len(lines) == 2 and "coll-free" in lines[0] and "viol-free" in lines[0]
