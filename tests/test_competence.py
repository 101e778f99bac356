"""The competence report's per-window trace against a hand computation."""

from __future__ import annotations

import pytest

from mjx_safe_sac.evaluation.competence import windows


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
