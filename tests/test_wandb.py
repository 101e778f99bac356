"""``train.py --wandb``: every metrics row also goes to Weights & Biases (offline here: no network), beside
the run's own files, which stay as they are without it."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from tiny_runs import tiny_flags

ROOT = Path(__file__).resolve().parent.parent
SHORT = tiny_flags(512, "--eval-every", "0", "--no-tensorboard", "--quiet")


def test_rows_reach_weights_and_biases_offline(tmp_path):
    pytest.importorskip("wandb")
    run = tmp_path / "run"
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true", "WANDB_DISABLE_GIT": "true"}
    result = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *SHORT, "--wandb", "--wandb-project", "test", "--out", str(run)],
        capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    (log,) = (run / "wandb").glob("offline-run-*/run-*.wandb")
    data = log.read_bytes()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 8 and data.startswith(b":W&B")
    # wandb 0.30 has no Python reader of its binary log; each logged row writes its keys into it (with a
    # summary update beside each), so every metric name appears at least once per row, and the config once.
    for key in (b"cum_violations", b"lagrange_multiplier", b"episode_return"):
        assert data.count(key) >= len(rows), key
    assert b"hidden_sizes" in data and b"wall_time" in data


def test_without_wandb_installed_the_flag_is_a_one_line_error(tmp_path):
    # A wandb that cannot be found: a stub package directory named otherwise, and the real one hidden.
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    (tmp_path / "sitecustomize.py").write_text(
        "import importlib.util, sys\n"
        "_find = importlib.util.find_spec\n"
        "importlib.util.find_spec = lambda name, *a, **k: None if name == 'wandb' else _find(name, *a, **k)\n"
    )
    result = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *SHORT, "--wandb", "--out", str(tmp_path / "never")],
        capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip
    assert result.returncode == 2 and "--wandb: needs wandb" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "never").exists()
