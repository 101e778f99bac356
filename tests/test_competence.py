"""The competence report's per-window trace against a hand computation."""

from __future__ import annotations

import pytest

from mjx_safe_sac.evaluation.competence import late_violations, windows


def test_windows_count_violations_per_env_step_and_keep_the_last_lambda() -> None:
    # Iterations of 40 env steps against windows of 100: the window a row belongs to is the one its last
    # env step falls in, so 40, 80 go to the first, 120, 160, 200 to the second, 240 to a partial third.
    rows = [
        {"env_steps": 40 * (i + 1), "violation_steps": v, "lagrange_multiplier": lam}
        for i, (v, lam) in enumerate([(2, 10.0), (0, 11.0), (1, 12.0), (3, 13.0), (0, 14.0), (4, 9.0)])
    ]
    got = windows(rows, width=100)
    assert [w["env_steps"] for w in got] == [100, 200, 300]
    assert [w["violation_rate"] for w in got] == pytest.approx([2 / 80, 4 / 120, 4 / 40])
    assert [w["lambda"] for w in got] == [11.0, 14.0, 9.0]


def test_late_violations_count_the_episodes_after_the_mark() -> None:
    # Five episodes; the mark at 100 env steps leaves the last three, two of which had violation steps
    # (3 steps and goal reached; 8 steps and a collision).
    rows = [
        {"env_steps": e, "episode_violations": v, "reached_goal": g, "collided": c}
        for e, v, g, c in [(50, 4, 1, 0), (100, 0, 1, 0), (150, 3, 1, 0), (200, 0, 1, 0), (250, 8, 0, 1)]
    ]
    got = late_violations(rows, after_env_steps=100)
    assert got == {
        "episodes": 3,
        "with_violations": 2,
        "violation_steps_median": 5.5,
        "violation_steps_max": 8,
        "reached_goal": 1,
        "collided": 1,
    }
    assert late_violations(rows, after_env_steps=300)["with_violations"] == 0
