"""train.py's stop once its evaluations pass (``--stop-after-passing``): when it stops, what it leaves, how
a resume treats a stopped run; experiments and the paper protocol never stop."""

import json
import shutil

import pytest
from tiny_runs import tiny_flags

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac import protocols
from mjx_safe_sac.config import Config, TrainConfig
from mjx_safe_sac.experiments import build_parser, plan_from_args
from mjx_safe_sac.train_cli import main
from mjx_safe_sac.training import periodic_eval
from mjx_safe_sac.training.metrics import read_metrics

# A goal region the arm starts inside: every episode reaches the goal at its first step, so every
# evaluation passes (the obstacle starts clear of the arm at every phase the evaluations draw).
EASY = tiny_flags(
    1024, "--goal-tolerance", "10", "--early-env-steps", "0", "--eval-every", "128", "--eval-batch", "4",
    "--no-tensorboard", "--quiet",
)  # fmt: skip


def evaluation(goals: float, collision_free: float, length: float = 40.0) -> dict:
    return {"eval/goal_rate": goals, "eval/collision_free": collision_free, "eval/episode_length": length}


def test_the_streak_is_the_last_run_of_passing_evaluations() -> None:
    rows = [
        evaluation(1, 1),
        {"iteration": 2},
        evaluation(0.94, 1),
        evaluation(0.95, 1),
        {},
        evaluation(1, 1),
    ]
    assert periodic_eval.passing_streak(rows, 100) == 2  # 0.94 broke the first run; rows without one don't
    assert periodic_eval.passing_streak([*rows, evaluation(1, 31 / 32)], 100) == 0  # one collision
    assert periodic_eval.passing_streak([*rows, evaluation(1, 1, 100.5)], 100) == 0  # waiting too long
    assert periodic_eval.passing_streak([*rows, evaluation(1, 1, 100)], 100) == 3
    assert periodic_eval.passing_streak([], 100) == 0
    train = TrainConfig()
    assert (train.stop_after_passing, train.stop_episode_length, train.eval_every) == (3, 100, 20_000)
    assert train.stops_on_evaluations
    assert not TrainConfig(eval_every=0).stops_on_evaluations  # no evaluations, nothing to stop on
    assert not TrainConfig(stop_after_passing=0).stops_on_evaluations


@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    out = tmp_path_factory.mktemp("stop") / "run"
    assert main([*EASY, "--stop-after-passing", "2", "--out", str(out)]) == 0
    return out


def test_a_run_stops_at_its_second_passing_evaluation(stopped) -> None:
    rows = read_metrics(stopped)
    evaluations = [r for r in rows if "eval/goal_rate" in r]
    assert [r["env_steps"] for r in evaluations] == [128, 256]
    assert all(periodic_eval.passes(r, 100) for r in evaluations)
    assert rows[-1]["env_steps"] == 256 and [r["iteration"] for r in rows] == [1, 2, 3, 4]
    # Stopped as a finished run ends: a checkpoint of its last iteration and the final parameters.
    assert sorted(p.name for p in (stopped / "checkpoints").iterdir()) == ["4"]
    assert (stopped / "params.msgpack").is_file()
    config = json.loads((stopped / "config.json").read_text())["train"]
    assert config["stop_after_passing"] == 2 and config["total_steps"] == 1024  # what was asked


def test_a_stopped_run_resumes_only_with_the_stop_off(stopped, tmp_path, capfd) -> None:
    run = tmp_path / "run"
    shutil.copytree(stopped, run)
    files = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    capfd.readouterr()
    assert main(["--resume", str(run)]) == 0
    out = capfd.readouterr().out
    assert "stopped at 256 env steps" in out and "nothing to do" in out
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == files  # untouched
    assert main(["--resume", str(run), "--stop-after-passing", "0", "--quiet"]) == 0
    rows = read_metrics(run)
    assert [r["iteration"] for r in rows] == list(range(1, 17))
    assert [r["env_steps"] for r in rows if "eval/goal_rate" in r] == list(range(128, 1025, 128))
    assert json.loads((run / "config.json").read_text())["train"]["stop_after_passing"] == 0


def test_experiments_the_paper_protocol_and_old_runs_never_stop(tmp_path) -> None:
    for method in ("scalarized", "lagrangian"):
        assert protocols.apply(Config(), "paper", method).train.stop_after_passing == 0
    # A config.json from before the stop existed ran to its total_steps.
    assert Config.from_dict({"train": {"num_envs": 64}}).train.stop_after_passing == 0
    assert Config.from_dict({"train": {"num_envs": 64}}, legacy=False).train.stop_after_passing == 3
    for extra, every in (((), 100_000), (("--eval-every", "512"), 512)):
        args = build_parser().parse_args(["compare", "--seeds", "1", "--out", str(tmp_path / "e"), *extra])
        for group in plan_from_args(args).groups:
            assert group.config.train.stop_after_passing == 0
            assert group.config.train.eval_every == every
    for flag in ("--stop-after-passing", "--stop-episode-length"):  # its seeds run to --episodes
        with pytest.raises(SystemExit):
            build_parser().parse_args(["compare", flag, "3"])
