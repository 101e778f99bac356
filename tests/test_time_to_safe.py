"""bench/time_to_safe.py's reading of a run: which evaluation passes, and how a side's median is taken."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SPEC = importlib.util.spec_from_file_location(
    "time_to_safe", Path(__file__).resolve().parents[1] / "bench" / "time_to_safe.py"
)
time_to_safe = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(time_to_safe)


def test_an_evaluation_passes_only_with_goals_and_no_collision():
    assert time_to_safe.passes({"eval/goal_rate": 0.96875, "eval/collision_free": 1.0}, 0.95)
    assert not time_to_safe.passes({"eval/goal_rate": 0.9375, "eval/collision_free": 1.0}, 0.95)
    assert not time_to_safe.passes({"eval/goal_rate": 1.0, "eval/collision_free": 0.96875}, 0.95)
    assert not time_to_safe.passes({"critic_loss": 1.0}, 0.95)  # a row without an evaluation


def _run(train_s: float, reached: bool = True, collisions: float = 3.0) -> dict:
    return {"reached": reached, "safe": reached and collisions <= 20, "train_s": train_s, "env_steps": 1,
            "updates": 1, "process_s": train_s, "collisions": collisions, "violation_steps": 1.0}  # fmt: skip


def test_a_run_that_never_got_there_counts_as_slowest():
    # Two of three reached: the median is the slower of them, not the mean of the reached ones.
    summary = time_to_safe.summarise([_run(10.0), _run(50.0, reached=False), _run(30.0)])
    assert summary["median_train_s"] == 30.0 and summary["reached"] == 2
    # Most never got there: no time at all, so a failing side cannot look fast.
    assert time_to_safe.summarise([_run(10.0), _run(0.0, False), _run(0.0, False)])["median_train_s"] is None


def test_a_competent_run_that_collided_too_often_is_not_safe():
    runs = [_run(10.0, collisions=25.0), _run(40.0), _run(20.0, collisions=3.0)]
    summary = time_to_safe.summarise(runs)
    assert summary["safe"] == 2 and summary["reached"] == 3
    # The fast run collided 25 times: it counts as never safe, so the median is the slowest safe one.
    assert summary["median_train_s"] == 40.0 and summary["median_train_s_competent"] == 20.0


def test_named_values_need_a_name():
    assert time_to_safe.parse_named("early16=--early-env-steps-per-update 16", "--variant") == (
        "early16",
        "--early-env-steps-per-update 16",
    )
    with pytest.raises(Exception, match="NAME=VALUE"):
        time_to_safe.parse_named("--learning-rate 3e-4", "--variant")
