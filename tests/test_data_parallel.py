"""One run split over two devices (``--devices 2``): gradients averaged, lambda's signal summed, the agent
replicated, the replay buffer sharded, checkpoints and resume exact. Two XLA host devices need a fresh
process (tests/data_parallel_worker.py and train.py subprocesses); this process keeps its one device."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mjx_safe_sac import train_cli

ROOT = Path(__file__).resolve().parent.parent
TWO_DEVICES = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
TINY = [
    "--num-envs", "8", "--steps-per-iteration", "8", "--updates-per-step", "1", "--buffer-size", "4096",
    "--warmup-steps", "128", "--batch-size", "64", "--hidden-sizes", "32", "32", "--max-episode-steps", "40",
    "--checkpoint-every", "4", "--no-tensorboard", "--quiet", "--devices", "2",
]  # fmt: skip
TIMING = set(train_cli.WALL_CLOCK_COLUMNS)


@pytest.fixture(scope="module")
def worker() -> dict:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "data_parallel_worker.py")],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_worker_had_two_devices(worker) -> None:
    assert worker["devices"] == 2 and worker["agent_shards"] == 2


def test_gradients_are_averaged_over_devices(worker) -> None:
    # Both devices on the same half batch and key: the mean of two equal gradients is that gradient, so
    # every network and target steps exactly as a single device does on that batch.
    assert worker["same_batch_network_diff"] == 0.0
    a, b = worker["same_batch_lambda"]
    assert a == pytest.approx(b, abs=1e-6)


def test_lambdas_signal_is_the_whole_batchs_sum(worker) -> None:
    assert worker["split_lambda"] == pytest.approx(worker["whole_batch_lambda"], abs=1e-6)
    assert worker["whole_batch_lambda"] < worker["lambda_before"]  # the sum's direction, not the mean's


def test_a_split_run_keeps_the_agent_replicated_and_the_buffer_sharded(worker) -> None:
    assert worker["agent_replicated"]  # identical parameters and optimizer states on both devices
    assert worker["learning"] == 1.0 and worker["all_finite"] == 1.0
    assert worker["env_steps"] == 6 * 64 and worker["updates"] == 40  # 8 per learning iteration
    assert worker["buffer_shape"] == [2, 2048, 48]  # buffer_size / devices each
    assert worker["buffer_sizes"] == [192, 192]  # 6 iterations x 8 steps x 4 local envs each
    assert worker["episodes_shape"] == [8, 8]  # (steps, all envs): both devices' envs, joined
    assert worker["episode_rows"] > 0 and worker["cum_episodes"] == worker["episode_rows"]


def _rows(path: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k not in TIMING} for line in path.open()]


def test_a_split_run_resumes_exactly(tmp_path) -> None:
    """Stopped at its checkpoint and resumed, a 2-device run gives the uninterrupted run's rows, episodes
    and parameters (the sharded buffer, envs and keys restored onto their devices)."""
    train = [sys.executable, str(ROOT / "train.py")]

    def run(*args: str) -> None:
        proc = subprocess.run([*train, *args], env=TWO_DEVICES, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr

    run(*TINY, "--total-steps", "1536", "--out", str(tmp_path / "whole"))
    run(*TINY, "--total-steps", "1024", "--out", str(tmp_path / "part"))
    run("--resume", str(tmp_path / "part"), "--total-steps", "1536", "--quiet", "--no-tensorboard")
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert _rows(part / "metrics.jsonl") == _rows(whole / "metrics.jsonl")
    assert (part / "episodes.csv").read_text() == (whole / "episodes.csv").read_text()
    assert (part / "params.msgpack").read_bytes() == (whole / "params.msgpack").read_bytes()
    config = json.loads((whole / "config.json").read_text())
    assert config["train"]["devices"] == 2


def test_more_devices_than_there_are_is_one_line_and_writes_nothing(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        train_cli.main([*TINY, "--total-steps", "1024", "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("train.py: error: --devices: 2 devices asked for, 1 available") and "\n" not in err
    assert "xla_force_host_platform_device_count=2" in err
    assert not out.exists()
