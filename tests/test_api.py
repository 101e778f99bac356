"""The Python API and evaluating a stopped run: ``train.py`` killed mid-way, then ``load_policy`` and
``eval.py --checkpoint`` on the checkpoints it left; ``mjx_safe_sac.train`` and ``load_policy`` on a
finished run, against the actor's own forward pass."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_runs import tiny_flags

import mjx_safe_sac
from mjx_safe_sac.agents.networks import deterministic_action, make_networks
from mjx_safe_sac.config import Config, EnvConfig, SACConfig, TrainConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.evaluation.evaluate import EvalError
from mjx_safe_sac.training import checkpoint

ROOT = Path(__file__).resolve().parent.parent
# Iterations of 64 env steps, a checkpoint every 3; 10^6 env steps, so it is always killed.
ENDLESS = tiny_flags(
    1_000_000, "--checkpoint-every", "3", "--keep-checkpoints", "2", "--eval-every", "0", "--no-tensorboard",
    "--quiet",
)  # fmt: skip


def complete_checkpoints(run: Path) -> list[int]:
    d = run / checkpoint.CHECKPOINT_DIR
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


@pytest.fixture(scope="module")
def killed(tmp_path_factory) -> Path:
    """A run SIGKILLed once it has two complete checkpoints: no params.msgpack, checkpoints only."""
    run = tmp_path_factory.mktemp("killed") / "run"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), *ENDLESS, "--out", str(run)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline and len(complete_checkpoints(run)) < 2:
        time.sleep(0.05)
    alive = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert alive and len(complete_checkpoints(run)) >= 2, "the run ended or hung before two checkpoints"
    assert not (run / checkpoint.PARAMS_FILE).exists()
    return run


def eval_py(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "eval.py"), *args], capture_output=True, text=True, timeout=600
    )


def test_a_killed_run_loads_at_its_newest_checkpoint(killed):
    steps = complete_checkpoints(killed)
    policy = mjx_safe_sac.load_policy(killed, checkpoint="latest")
    assert policy.run.checkpoint == steps[-1] and policy.run.env_steps == steps[-1] * 64
    obs_size = task.env_observation_size(policy.run.cfg.env)
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, 3, obs_size))
    action = policy(obs)
    assert action.shape == (5, 3, 6) and bool(jnp.all(jnp.abs(action) <= 1.0))
    # The same numbers as the actor restored from that checkpoint by hand, through its own forward pass.
    cfg = Config.from_dict(json.loads((killed / "config.json").read_text()))
    actor = make_networks(6, cfg.sac.hidden_sizes, cfg.sac.log_std_min, cfg.sac.log_std_max).actor
    want = deterministic_action(actor, policy.run.params["actor_params"], obs.reshape(15, obs_size))
    np.testing.assert_allclose(np.asarray(action).reshape(15, 6), np.asarray(want), rtol=1e-6, atol=1e-6)
    # An older kept checkpoint is another policy (training moved it).
    older = mjx_safe_sac.load_policy(killed, checkpoint=steps[0])
    assert older.run.checkpoint == steps[0]
    assert not np.allclose(np.asarray(older(obs)), np.asarray(action))


def test_a_killed_run_evaluates_from_the_command_line(killed):
    step = complete_checkpoints(killed)[-1]
    result = eval_py(str(killed), "--checkpoint", "latest", "--episodes", "4", "--num-envs", "2")
    assert result.returncode == 0, result.stderr
    assert f"checkpoint {step} at {step * 64:,} env steps" in result.stdout
    summary = json.loads((killed / "eval" / f"checkpoint_{step}" / "summary.json").read_text())
    assert summary["checkpoint"] == step and summary["episodes"] == 4
    assert not (killed / "eval" / "summary.json").exists()  # the final policy's place stays free
    # Without --checkpoint there is no final policy to evaluate, and the error says what to do.
    result = eval_py(str(killed), "--episodes", "4")
    assert result.returncode == 2 and "--checkpoint latest" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "which, message",
    [
        ("123456", "no checkpoint 123456 (kept: "),
        ("newest", "expected final, latest, best, eval:ENV_STEPS or an iteration"),
        ("best", "no best policy"),  # a run without evaluations during training
    ],
)
def test_a_checkpoint_that_is_not_there_is_a_one_line_error(killed, which, message):
    result = eval_py(str(killed), "--checkpoint", which, "--episodes", "4")
    assert result.returncode == 2 and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    if which.isdigit():
        with pytest.raises(EvalError, match="no checkpoint 123456"):
            mjx_safe_sac.load_policy(killed, checkpoint=int(which))


def test_train_from_python_then_load_its_policy(tmp_path):
    cfg = Config(
        env=EnvConfig(max_episode_steps=200),
        sac=SACConfig(hidden_sizes=(16, 16), batch_size=32),
        train=TrainConfig(
            num_envs=4, total_steps=1024, steps_per_iteration=16, updates_per_step=0.25, buffer_size=2048,
            warmup_steps=256, eval_every=256, eval_batch=4, early_env_steps=0,
        ),
    )  # fmt: skip
    run = mjx_safe_sac.train(cfg, out=tmp_path / "api", tensorboard=False, quiet=True)
    assert run.path == tmp_path / "api" and (run.path / "params.msgpack").is_file()
    assert run.cfg == cfg and run.checkpoint == "final"
    policy = mjx_safe_sac.load_policy(run.path)
    obs = jax.random.normal(jax.random.PRNGKey(1), (8, task.env_observation_size(cfg.env)))
    actor = make_networks(6, (16, 16)).actor
    np.testing.assert_allclose(
        np.asarray(policy(obs)), np.asarray(deterministic_action(actor, run.params["actor_params"], obs)),
        rtol=1e-6, atol=1e-6,
    )  # fmt: skip
    sampled = mjx_safe_sac.load_policy(run.path, stochastic=True)
    with pytest.raises(ValueError, match="needs a key"):
        sampled(obs)
    assert sampled(obs, jax.random.PRNGKey(2)).shape == (8, 6)
    # The best evaluation during training is kept: the highest-scoring of the run's evaluations, the latest
    # of equals, with its own parameters.
    rows = [json.loads(line) for line in (run.path / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "eval/goal_rate" in r]
    assert [r["env_steps"] for r in evals] == [256, 512, 768, 1024]
    scores = [(r["eval/collision_free"], r["eval/goal_rate"], r["eval/violation_free"]) for r in evals]
    want = max(range(len(evals)), key=lambda i: (scores[i], i))
    best = mjx_safe_sac.load_policy(run.path, checkpoint="best")
    assert best.run.checkpoint == "best" and best.run.env_steps == evals[want]["env_steps"]
    record = json.loads((run.path / "best" / "evaluation.json").read_text())
    assert record["eval/goal_rate"] == evals[want]["eval/goal_rate"]
    if want == len(evals) - 1:  # the last evaluation is of the final parameters
        np.testing.assert_array_equal(np.asarray(best(obs)), np.asarray(policy(obs)))


def test_export_matches_the_jax_policy(killed, tmp_path):
    """ONNX (run by onnxruntime) and the numpy reference against the JAX policy on 1,000 observations."""
    onnxruntime = pytest.importorskip("onnxruntime")
    from mjx_safe_sac import export

    onnx_path, npz_path = tmp_path / "policy.onnx", tmp_path / "policy.npz"
    assert (
        export.main([str(killed), "--checkpoint", "latest", "--onnx", str(onnx_path), "--npz", str(npz_path)])
        == 0
    )
    policy = mjx_safe_sac.load_policy(killed, checkpoint="latest")
    # Observations on the scale the env gives (angles, positions, distances) and beyond it.
    shape = (1000, task.env_observation_size(policy.run.cfg.env))
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(3), shape) * 2.0, np.float32)
    want = np.asarray(policy(obs))
    session = onnxruntime.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    (got,) = session.run(["action"], {"obs": obs})
    assert got.shape == (1000, 6)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    arrays = dict(np.load(npz_path))
    np.testing.assert_allclose(export.numpy_policy(arrays, obs), want, rtol=0, atol=1e-5)
    # Neither output is trivially equal to the other: the policy is not saturated everywhere.
    assert 0.05 < float(np.mean(np.abs(want) < 0.99))


def test_export_needs_an_output(killed, capsys):
    from mjx_safe_sac import export

    with pytest.raises(SystemExit) as exc:
        export.main([str(killed), "--checkpoint", "latest"])
    assert exc.value.code == 2 and "--onnx PATH and/or --npz PATH" in capsys.readouterr().err
    assert export.main([str(killed), "--checkpoint", "latest", "--npz", "/nonexistent/dir/p.npz"]) == 2
