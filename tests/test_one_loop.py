"""One host loop (``training/loop.py``) drives train.py's run and an experiment's seeds: a 1-seed experiment
of a config writes the rows train.py writes for it (the same columns in the same order, the same episodes,
evaluations at the same iterations) through the early phase's switch and the checkpoints, its numbers equal
to float32 rounding (vmapped, the program is compiled apart); and one non-finite guard names the quantities
of one run or the seeds of several."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac.experiments import main as experiments_main
from mjx_safe_sac.train_cli import WALL_CLOCK_COLUMNS
from mjx_safe_sac.train_cli import main as train_main

# 16 iterations of 64 env steps, learning from the 2nd; the first 8 are the early phase (32 updates each,
# then 8); an evaluation every 256 env steps (and at the end); a checkpoint every 4 iterations.
CONFIG = [
    "--num-envs", "8", "--steps-per-iteration", "8", "--buffer-size", "4096", "--warmup-steps", "128",
    "--batch-size", "32", "--hidden-sizes", "16", "16", "--max-episode-steps", "40", "--total-steps", "1024",
    "--env-steps-per-update", "8", "--early-env-steps", "512", "--early-env-steps-per-update", "2",
    "--eval-every", "256", "--eval-batch", "4", "--checkpoint-every", "4",
]  # fmt: skip


def _rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").open()]


@pytest.fixture(scope="module")
def both(tmp_path_factory) -> tuple[Path, Path]:
    """train.py's run and the 1-seed experiment's run of CONFIG."""
    root = tmp_path_factory.mktemp("one_loop")
    single = root / "train"
    assert train_main([*CONFIG, "--no-tensorboard", "--quiet", "--out", str(single)]) == 0
    argv = ["compare", "--methods", "scalarized", "--seeds", "1", "--episodes", "100000", *CONFIG]
    assert experiments_main([*argv, "--out", str(root / "exp"), "--quiet"]) == 0
    return single, root / "exp" / "scalarized" / "seed0"


def test_an_experiment_seed_writes_the_rows_train_py_writes(both):
    single, seeded = both
    a, b = _rows(single), _rows(seeded)
    assert len(a) == len(b) == 16
    # One row builder: the same columns in the same order, evaluations at the same iterations.
    assert [list(r) for r in a] == [list(r) for r in b]
    evaluated = [r["iteration"] for r in a if "eval/goal_rate" in r]
    assert evaluated == [4, 8, 12, 16]
    early, main = [32 * i for i in range(1, 8)], [224 + 8 * i for i in range(1, 9)]
    assert [r["updates"] for r in a] == [0, *early, *main]  # learning from the 2nd iteration
    for key in a[0]:
        if key in WALL_CLOCK_COLUMNS:
            continue
        x, y = [r.get(key, math.nan) for r in a], [r.get(key, math.nan) for r in b]
        np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-4, err_msg=key)
    # The episodes end at the same steps in the same envs; what they scored, to rounding.
    ea, eb = (f.read_text().splitlines() for f in (single / "episodes.csv", seeded / "episodes.csv"))
    assert ea[0] == eb[0] and len(ea) == len(eb) > 1
    for la, lb in zip(ea[1:], eb[1:]):
        va, vb = np.array(la.split(","), float), np.array(lb.split(","), float)
        np.testing.assert_allclose(va, vb, rtol=1e-3, atol=1e-4)


def test_one_non_finite_guard_names_the_quantities_or_the_seeds():
    import jax

    from mjx_safe_sac.agents.losses import init_agent
    from mjx_safe_sac.config import SACConfig
    from mjx_safe_sac.training.loop import NonFiniteError, check_finite
    from mjx_safe_sac.training.train import UPDATE_METRIC_KEYS

    agent = init_agent(SACConfig(hidden_sizes=(4,)), 48, 6, jax.random.PRNGKey(0))
    good = {k: np.float32(0.0) for k in (*UPDATE_METRIC_KEYS, "lagrange_multiplier")} | {"all_finite": 1.0}
    check_finite(good, 3, agent)  # nothing raised
    bad = good | {"critic_loss": np.float32(np.nan), "all_finite": 0.0}
    agent = agent.replace(actor_params=jax.tree.map(lambda x: x * np.nan, agent.actor_params))
    with pytest.raises(NonFiniteError, match=r"^non-finite critic_loss, actor_params at iteration 3$"):
        check_finite(bad, 3, agent)
    flags = {"all_finite": np.array([1.0, 0.0, 0.0])}
    with pytest.raises(NonFiniteError) as exc:
        check_finite(flags, 7, None, seeds=[0, 3, 5])
    assert str(exc.value) == "seeds [3, 5] went non-finite at iteration 7" and exc.value.seeds == [3, 5]
    again = NonFiniteError(exc.value.iteration, seeds=exc.value.seeds, where="compare scalarized (1/2)")
    assert str(again) == "compare scalarized (1/2): seeds [3, 5] went non-finite at iteration 7"
