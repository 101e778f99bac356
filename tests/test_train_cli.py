"""train.py: a tiny real run writes every output; bad input is a one-line error, exit 2, nothing written."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac import checkpoint
from mjx_safe_sac.config import Config
from mjx_safe_sac.metrics import read_episodes, read_metrics
from mjx_safe_sac.train_cli import main

ROOT = Path(__file__).resolve().parent.parent
TINY = [
    "--num-envs", "4", "--total-steps", "2048", "--steps-per-iteration", "16", "--updates-per-step", "0.25",
    "--buffer-size", "2048", "--warmup-steps", "256", "--batch-size", "32", "--hidden-sizes", "16", "16",
    "--max-episode-steps", "200", "--quiet",
]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "tiny"
    assert main([*TINY, "--out", str(out)]) == 0
    return out


def test_run_writes_everything(tiny_run):
    cfg = Config.from_dict(json.loads((tiny_run / "config.json").read_text()))
    assert cfg.train.num_envs == 4 and cfg.sac.hidden_sizes == (16, 16)
    rows = read_metrics(tiny_run)
    assert len(rows) == cfg.train.num_iterations == 32
    assert [r["iteration"] for r in rows] == list(range(1, 33))
    for key in ("env_steps", "episodes", "episode_return", "avg_reward_per_step", "violation_steps",
                "collisions", "goals", "cum_violations", "cum_collisions", "lagrange_multiplier",
                "critic_loss", "actor_loss", "env_steps_per_s", "updates_per_s"):  # fmt: skip
        assert key in rows[-1], key
    episodes = read_episodes(tiny_run)
    # 2048 steps over 4 envs with a 200-step limit: at least 4 * 2 finished episodes.
    assert len(episodes) >= 8 and len(episodes) == rows[-1]["cum_episodes"]
    assert all(e["episode_length"] <= 200 for e in episodes)
    assert sum(e["episode_violations"] for e in episodes) <= rows[-1]["cum_violations"]
    assert any(p.name.startswith("events") for p in (tiny_run / "tensorboard").iterdir())
    params = checkpoint.load_params(tiny_run / "params.msgpack", cfg.sac, 48, 6)
    assert set(params) == {"actor_params", "critic_params", "cost_critic_params", "lagrange_multiplier"}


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
