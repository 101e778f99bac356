"""An early phase of more updates (``--early-env-steps``): its iterations are those of a run at the early
ratio throughout (updates and lambda's clock), the rest have the main ratio's updates; a stop inside the
early phase resumes across the switch to the uninterrupted run; an experiment runs it as train.py does."""

import json
from pathlib import Path

import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac.config import Config, ConfigError, SACConfig, TrainConfig
from mjx_safe_sac.experiments import main as experiments_main
from mjx_safe_sac.train_cli import WALL_CLOCK_COLUMNS
from mjx_safe_sac.train_cli import main as train_main

# 16 iterations of 64 env steps; learning from the 2nd. The first 8 are the early phase: 32 updates each
# (one per 2 env steps), then 8 (one per 8).
BASE = [
    "--num-envs", "8", "--steps-per-iteration", "8", "--buffer-size", "4096", "--warmup-steps", "128",
    "--batch-size", "32", "--hidden-sizes", "16", "16", "--max-episode-steps", "40", "--total-steps", "1024",
]  # fmt: skip
EARLY = ["--env-steps-per-update", "8", "--early-env-steps", "512", "--early-env-steps-per-update", "2"]
RUN = ["--no-tensorboard", "--quiet"]
EARLY_ITERATIONS, EARLY_UPDATES, MAIN_UPDATES = 8, 32, 8


def _rows(run: Path) -> list[dict]:
    """The training rows; evaluations aside (a run stopped short evaluates at its stop, which the
    uninterrupted run passes without one)."""
    return [
        {
            k: v
            for k, v in json.loads(line).items()
            if k not in WALL_CLOCK_COLUMNS and not k.startswith("eval/")
        }
        for line in (run / "metrics.jsonl").open()
    ]


def _same_run(a: Path, b: Path) -> None:
    assert _rows(a) == _rows(b)
    assert (a / "episodes.csv").read_text() == (b / "episodes.csv").read_text()
    assert (a / "params.msgpack").read_bytes() == (b / "params.msgpack").read_bytes()


@pytest.fixture(scope="module")
def early_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("early") / "run"
    assert train_main([*BASE, *EARLY, *RUN, "--out", str(out)]) == 0
    return out


def test_the_phase_is_a_loop_of_its_own_on_the_same_iterations():
    tc = TrainConfig(num_envs=64, early_env_steps=300_000)
    early = Config(train=tc).early_phase()
    assert (early.train.updates_per_iteration, tc.updates_per_iteration) == (256, 16)
    assert early.train.env_steps_per_iteration == tc.env_steps_per_iteration == 1024
    # lambda's clock follows each phase's ratio, so lambda moves as far per env step in both.
    assert (early.lambda_clock_scale, Config(train=tc).lambda_clock_scale) == (4.0, 64.0)
    assert tc.in_early_phase(299_008) and not tc.in_early_phase(300_032)
    # The default (0.15): one update per 4 env steps for the first 230,400, then one per 64.
    default = Config().early_phase()
    assert default.train.updates_per_iteration == 256 and TrainConfig().early_env_steps == 230_400
    assert Config(train=TrainConfig(early_env_steps=0)).early_phase() is None
    # A phase with no more updates than the main loop is none: one update per env step throughout.
    per_step = TrainConfig(env_steps_per_update=1.0)
    assert Config(train=per_step).early_phase() is None and not per_step.in_early_phase(0)
    with pytest.raises(ConfigError, match="early_env_steps"):
        TrainConfig(early_env_steps=-1)
    with pytest.raises(ConfigError, match="early_env_steps_per_update"):
        TrainConfig(early_env_steps=1024, early_env_steps_per_update=0.0)


def test_updates_follow_the_phase(early_run):
    rows = _rows(early_run)
    assert len(rows) == 16 and rows[0]["updates"] == 0  # learning starts in iteration 2
    added = np.diff([0] + [r["updates"] for r in rows])
    assert list(added) == [0] + [EARLY_UPDATES] * (EARLY_ITERATIONS - 1) + [MAIN_UPDATES] * 8


def test_the_early_phase_is_the_run_at_the_early_ratio(early_run, tmp_path):
    """Its first 8 iterations equal, bit for bit, a run at one update per 2 env steps throughout (so its
    lambda steps on that ratio's clock); the iterations after them do not."""
    plain = tmp_path / "plain"
    argv = [*BASE, "--env-steps-per-update", "2", "--early-env-steps", "0", *RUN, "--out", str(plain)]
    assert train_main(argv) == 0
    early, throughout = _rows(early_run), _rows(plain)
    assert early[:EARLY_ITERATIONS] == throughout[:EARLY_ITERATIONS]
    assert early[EARLY_ITERATIONS]["updates"] < throughout[EARLY_ITERATIONS]["updates"]
    assert early[-1]["lagrange_multiplier"] != throughout[-1]["lagrange_multiplier"]


def test_a_stop_in_the_early_phase_resumes_across_the_switch(early_run, tmp_path):
    part = tmp_path / "part"
    assert train_main([*BASE[:-2], "--total-steps", "384", *EARLY, *RUN, "--out", str(part)]) == 0
    assert train_main(["--resume", str(part), "--total-steps", "1024", *RUN]) == 0
    _same_run(part, early_run)


def test_an_experiment_runs_the_phases_as_train_py(early_run, tmp_path, capsys):
    root = tmp_path / "exp"
    argv = ["compare", "--methods", "scalarized", "--seeds", "1", "--episodes", "100000"]
    assert experiments_main([*argv, *BASE, *EARLY, "--out", str(root), "--quiet"]) == 0
    seeded = [json.loads(line) for line in (root / "scalarized" / "seed0" / "metrics.jsonl").open()]
    single = _rows(early_run)
    assert [r["updates"] for r in seeded] == [r["updates"] for r in single]
    # vmapped over seeds the same program is compiled apart, so float rounding may differ slightly
    for key in ("lagrange_multiplier", "critic_loss", "cum_violations"):
        np.testing.assert_allclose([r[key] for r in seeded], [r[key] for r in single], rtol=1e-3, atol=1e-4)


def test_progress_says_when_the_early_phase_ends_then_restarts_the_eta(monkeypatch):
    """While the early phase lasts the line gives the time to its end at its own pace (the whole run's ETA
    at that pace would be several times too long); at the switch the run's ETA is measured afresh."""
    import io

    from mjx_safe_sac.training import metrics as metrics_lib

    clock = iter([0.0, 100.0, 200.0, 300.0])
    monkeypatch.setattr(metrics_lib.time, "perf_counter", lambda: next(clock))
    row = {k: 0 for k in ("cum_episodes", "avg_reward_per_step", "cum_violations", "cum_collisions")}
    row |= {"cum_goals": 0, "lagrange_multiplier": 0.0}
    progress = metrics_lib.Progress(10_000, stream=io.StringIO(), early_env_steps=1_000)
    # 250 env steps in 100 s: 750 left of the early phase.
    assert progress.line(row | {"env_steps": 250}, 0.0, 0.0).endswith("early phase ends in 5m00s")
    progress.restart(1_000)  # at 200 s
    # 1,000 env steps in 100 s of the main phase: 8,000 left.
    assert progress.line(row | {"env_steps": 2_000}, 0.0, 0.0).endswith("ETA 13m20s")


def test_an_experiments_progress_says_when_the_early_phase_ends(monkeypatch):
    from mjx_safe_sac.training import experiment_runner

    clock = iter([0.0, 100.0, 200.0, 300.0])
    monkeypatch.setattr(experiment_runner.time, "perf_counter", lambda: next(clock))

    def metrics(steps: int, episodes: int) -> dict:
        keys = ("avg_reward_per_step", "cum_violations", "cum_collisions", "cum_goals", "lagrange_multiplier")
        return {"env_steps": np.array([steps]), "cum_episodes": np.array([episodes])} | {
            k: np.zeros(1) for k in keys
        }

    progress = experiment_runner.GroupProgress("early", 1_000, 10_000, quiet=True, early_env_steps=1_000)
    assert progress.line(metrics(250, 0), (1.0, 1.0)).endswith("early phase ends in 5m00s")
    progress.restart()  # the next line is the main phase's origin (200 s, 1,000 steps: 10% done)
    assert progress.line(metrics(1_000, 0), (1.0, 1.0)).endswith("ETA ?")
    # 10% more in 100 s of the main phase, 80% left.
    assert progress.line(metrics(2_000, 100), (1.0, 1.0)).endswith("ETA 13m20s")


def test_late_alpha_takes_over_when_the_early_phase_ends(early_run, tmp_path):
    """``--late-alpha``: the early phase is the run without it, bit for bit; every later update uses the
    late temperature; a config without an early phase, or under alpha_auto, is an error."""
    late = tmp_path / "late"
    assert train_main([*BASE, *EARLY, "--late-alpha", "0.01", *RUN, "--out", str(late)]) == 0
    rows, plain = _rows(late), _rows(early_run)
    assert rows[:EARLY_ITERATIONS] == plain[:EARLY_ITERATIONS]
    assert [r["alpha"] for r in plain[1:]] == pytest.approx([0.05] * 15)
    assert [r["alpha"] for r in rows[EARLY_ITERATIONS:]] == pytest.approx([0.01] * 8)
    assert rows[-1]["actor_loss"] != plain[-1]["actor_loss"]
    # config.json keeps it, so a run stopped in the early phase resumes across the switch to the same run.
    assert json.loads((late / "config.json").read_text())["sac"]["late_alpha"] == 0.01
    part = tmp_path / "part"
    argv = [*BASE[:-2], "--total-steps", "384", *EARLY, "--late-alpha", "0.01", *RUN, "--out", str(part)]
    assert train_main(argv) == 0
    assert train_main(["--resume", str(part), "--total-steps", "1024", *RUN]) == 0
    _same_run(part, late)
    with pytest.raises(ConfigError, match="late_alpha.*has none"):
        Config(sac=SACConfig(late_alpha=0.01), train=TrainConfig(early_env_steps=0))
    with pytest.raises(ConfigError, match="late_alpha.*alpha_auto"):
        SACConfig(late_alpha=0.01, alpha_auto=True)
    with pytest.raises(ConfigError, match="late_alpha"):
        SACConfig(late_alpha=-0.1)
