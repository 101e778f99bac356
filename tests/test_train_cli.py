"""train.py: a tiny real run writes every output; bad input is a one-line error, exit 2, nothing written."""

import json
import struct
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac.config import GOAL, HOME_EE, Config
from mjx_safe_sac.envs import task
from mjx_safe_sac.train_cli import main
from mjx_safe_sac.training import checkpoint
from mjx_safe_sac.training.metrics import read_episodes, read_metrics
from mjx_safe_sac.training.train import make_trainer

ROOT = Path(__file__).resolve().parent.parent
# 32 iterations of 64 env steps, 4 updates each from the 4th (the 256-step warm-up is stored by then), no
# early phase (its updates are tests/test_early_phase.py's).
# The obstacle's path runs through the arm's home pose, so the run has collisions and violations to count.
TINY = [
    "--num-envs", "4", "--total-steps", "2048", "--steps-per-iteration", "16", "--updates-per-step", "0.25",
    "--buffer-size", "2048", "--warmup-steps", "256", "--batch-size", "32", "--hidden-sizes", "16", "16",
    "--max-episode-steps", "200", "--obstacle-start-offset", *(f"{h - g:.3f}" for h, g in zip(HOME_EE, GOAL)),
    "--early-env-steps", "0", "--quiet",
]  # fmt: skip
STEPS_PER_ITERATION, UPDATES_PER_ITERATION, FIRST_LEARNING = 64, 4, 4


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "tiny"
    assert main([*TINY, "--out", str(out)]) == 0
    return out


def tensorboard_scalars(run) -> dict[str, dict[int, float]]:
    """Every scalar in the run's TensorBoard event files: {tag: {step: value}}. The files are TFRecords
    (length, its CRC, an Event protobuf, its CRC), read here with tensorboardX's own protobuf classes."""
    from tensorboardX.proto import event_pb2

    scalars: dict[str, dict[int, float]] = {}
    for path in sorted((run / "tensorboard").iterdir()):
        data, at = path.read_bytes(), 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at : at + 8])
            event = event_pb2.Event.FromString(data[at + 12 : at + 12 + length])
            at += 12 + length + 4
            for value in event.summary.value:
                scalars.setdefault(value.tag, {})[event.step] = value.simple_value
    return scalars


def test_run_writes_everything(tiny_run):
    """Every output, and its values recounted: metric rows against the episode rows that ended in each
    iteration, totals against the final checkpoint, parameters and TensorBoard against the rows."""
    cfg = Config.from_dict(json.loads((tiny_run / "config.json").read_text()))
    assert cfg.train.num_envs == 4 and cfg.sac.hidden_sizes == (16, 16)
    rows = read_metrics(tiny_run)
    episodes = read_episodes(tiny_run)
    assert len(rows) == cfg.train.num_iterations == 32
    assert all(e["episode_length"] <= 200 for e in episodes)
    assert sum(e["collided"] for e in episodes) > 0 and sum(e["episode_violations"] for e in episodes) > 0
    totals = {"episodes": 0, "collisions": 0, "goals": 0}
    for i, row in enumerate(rows, start=1):
        assert row["iteration"] == i and row["env_steps"] == STEPS_PER_ITERATION * i
        ended = [
            e for e in episodes if STEPS_PER_ITERATION * (i - 1) < e["env_steps"] <= STEPS_PER_ITERATION * i
        ]
        assert row["episodes"] == len(ended), i
        assert row["collisions"] == sum(e["collided"] for e in ended), i
        assert row["goals"] == sum(e["reached_goal"] for e in ended), i
        assert row["violation_free_episodes"] == sum(e["episode_violations"] == 0 for e in ended), i
        mean = lambda k, ended=ended: sum(e[k] for e in ended) / max(len(ended), 1)  # noqa: E731
        assert row["episode_return"] == pytest.approx(mean("episode_return"), rel=1e-5, abs=1e-5), i
        assert row["episode_length"] == pytest.approx(mean("episode_length"), rel=1e-6), i
        totals = {k: totals[k] + row[k] for k in totals}
        assert [row[f"cum_{k}"] for k in totals] == list(totals.values()), i
        assert -3.0 <= row["avg_reward_per_step"] < 0 and row["env_steps_per_s"] > 0
        learning = i >= FIRST_LEARNING
        assert row["learning"] == learning and row["updates"] == UPDATES_PER_ITERATION * max(0, i - 3), i
        losses = [row[k] for k in ("critic_loss", "cost_critic_loss", "actor_loss", "lambda_loss")]
        assert all(v != 0 for v in losses) if learning else losses == [0, 0, 0, 0], i
        assert (row["updates_per_s"] > 0) == learning, i
    assert rows[-1]["cum_episodes"] == len(episodes)
    assert rows[-1]["cum_violations"] == sum(r["violation_steps"] for r in rows)

    # The final checkpoint (iteration 32) holds the same totals, and the violations of the episodes still
    # running make up the difference between the finished episodes' violations and the total.
    template = jax.eval_shape(make_trainer(cfg).init, jax.random.PRNGKey(cfg.train.seed))
    final = checkpoint.restore_checkpoint(tiny_run, 32, template, checkpoint.read_meta(tiny_run, 32))
    assert {k: float(v) for k, v in final.totals.items()} == {
        "episodes": rows[-1]["cum_episodes"],
        "violations": rows[-1]["cum_violations"],
        "collisions": rows[-1]["cum_collisions"],
        "goals": rows[-1]["cum_goals"],
    }
    running = final.env_state.metrics["episode_violations"] * (1 - final.env_state.done)
    finished = sum(e["episode_violations"] for e in episodes)
    assert rows[-1]["cum_violations"] == finished + float(running.sum())

    params = checkpoint.load_params(
        tiny_run / "params.msgpack", cfg.sac, task.env_observation_size(cfg.env), 6
    )
    assert set(params) == {"actor_params", "critic_params", "cost_critic_params", "lagrange_multiplier"}
    assert float(params["lagrange_multiplier"]) == rows[-1]["lagrange_multiplier"]
    for got, want in zip(jax.tree.leaves(params), jax.tree.leaves(checkpoint.policy_params(final.agent))):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))

    scalars = tensorboard_scalars(tiny_run)
    for key in ("episodes", "cum_violations", "critic_loss", "lagrange_multiplier", "env_steps_per_s"):
        assert scalars[key] == pytest.approx({r["env_steps"]: r[key] for r in rows}, rel=1e-6), key


def test_refuses_to_overwrite_a_run(tiny_run, capsys):
    before = (tiny_run / "metrics.jsonl").read_bytes()
    with pytest.raises(SystemExit) as exc:
        main([*TINY, "--out", str(tiny_run)])
    assert exc.value.code == 2
    assert "already holds a run" in capsys.readouterr().err
    assert (tiny_run / "metrics.jsonl").read_bytes() == before


BAD = [
    (["--num-envs", "0"], "--num-envs"),
    (["--batch-size", "400000"], "--batch-size"),
    (["--method", "ppo"], "--method"),
    (["--learning-rate", "nan"], "--learning-rate"),
    (["--learning-rate", "inf"], "--learning-rate"),
    (["--num-envs", "many"], "--num-envs"),
    (["--gamma", "1.5"], "--gamma"),
    (["--hazard-radius", "0.1"], "--hazard-radius"),
    (["--obstacle-phase", "sideways"], "--obstacle-phase"),
    (["--lambda-signal", "q"], "--lambda-signal"),
    (["--updates-per-step", "0.3"], "--updates-per-step"),
    (["--obstacle-relabel-fraction", "1.5"], "--obstacle-relabel-fraction"),
    (["--obstacle-relabel-fraction", "0.5", "--num-obstacles", "2"], "--obstacle-relabel-fraction"),
]


@pytest.mark.parametrize("args,flag", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, args, flag):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main([*args, "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and flag in err, err
    assert not out.exists()


def test_help_documents_every_flag():
    text = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--help"], capture_output=True, text=True, check=True
    ).stdout
    for flag in ("--num-envs", "--method", "--seed", "--total-steps", "--batch-size", "--learning-rate",
                 "--out", "--gamma", "--alpha", "--cost-limit", "--lambda-init", "--lambda-learning-rate",
                 "--softplus-beta", "--tau", "--buffer-size", "--lambda-term-scale", "--lambda-signal"):  # fmt: skip
        assert flag in text, flag


def test_config_json_is_portable(tiny_run, tmp_path, monkeypatch):
    """The default model is stored relative to the package, so a run dir loads from anywhere."""
    raw = json.loads((tiny_run / "config.json").read_text())
    assert raw["env"]["model_path"] == "models/ur5/scene.xml"
    monkeypatch.chdir(tmp_path)
    cfg = Config.from_dict(raw)
    assert Path(cfg.env.model_file).is_file()


def test_user_model_path_is_stored_absolute(tmp_path, monkeypatch):
    from mjx_safe_sac.train_cli import build_parser, config_from_args

    monkeypatch.chdir(ROOT)
    args = build_parser().parse_args(["--model-path", "models/ur5/scene.xml"])
    assert config_from_args(args).env.model_path == str(ROOT / "models/ur5/scene.xml")
