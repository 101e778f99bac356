"""One run split over two devices (``--devices 2``): gradients averaged, lambda's signal summed, the agent
replicated, the replay buffer sharded, checkpoints and resume exact, and the same run as two processes. Two XLA host devices need a fresh
process (tests/data_parallel_worker.py and train.py subprocesses); this process keeps its one device."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import xla_env

from mjx_safe_sac import train_cli
from mjx_safe_sac.training import checkpoint

ROOT = Path(__file__).resolve().parent.parent
TWO_DEVICES = xla_env.with_devices(2)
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
    # every network and target steps as a single device does on that batch (to float32 rounding: XLA fuses
    # the program around the one flat all-reduce differently; a wrong mean would be off by O(1e-3)).
    assert worker["same_batch_network_diff"] < 1e-8
    a, b = worker["same_batch_lambda"]
    assert a == pytest.approx(b, abs=1e-6)


def test_lambdas_signal_is_the_whole_batchs_sum(worker) -> None:
    assert worker["split_lambda"] == pytest.approx(worker["whole_batch_lambda"], abs=1e-6)
    assert worker["whole_batch_lambda"] < worker["lambda_before"]  # the sum's direction, not the mean's


def test_a_split_run_keeps_the_agent_replicated_and_the_buffer_sharded(worker) -> None:
    assert worker["agent_replicated"]  # identical parameters and optimizer states on both devices
    assert worker["learning"] == 1.0 and worker["all_finite"] == 1.0
    assert worker["env_steps"] == 6 * 64 and worker["updates"] == 40  # 8 per learning iteration
    assert worker["buffer_shape"] == [2, 2048, 51]  # buffer_size / devices each, of 51-number observations
    assert worker["buffer_sizes"] == [192, 192]  # 6 iterations x 8 steps x 4 local envs each
    assert worker["episodes_shape"] == [8, 8]  # (steps, all envs): both devices' envs, joined
    assert worker["episode_rows"] > 0 and worker["cum_episodes"] == worker["episode_rows"]


def _rows(path: Path) -> list[dict]:
    """The training rows; evaluations aside (a run stopped short evaluates at its stop)."""
    return [
        {k: v for k, v in json.loads(line).items() if k not in TIMING and not k.startswith("eval/")}
        for line in path.open()
    ]


TRAIN = [sys.executable, str(ROOT / "train.py")]


def _train(*args: str, env: dict | None = None) -> None:
    proc = subprocess.run(
        [*TRAIN, *args], env=env or TWO_DEVICES, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr


def _same_run(a: Path, b: Path) -> None:
    assert _rows(a / "metrics.jsonl") == _rows(b / "metrics.jsonl")
    assert (a / "episodes.csv").read_text() == (b / "episodes.csv").read_text()
    assert (a / "params.msgpack").read_bytes() == (b / "params.msgpack").read_bytes()


@pytest.fixture(scope="module")
def whole_run(tmp_path_factory) -> Path:
    """The uninterrupted 2-device run in one process, which the resumed and multi-process runs must equal."""
    out = tmp_path_factory.mktemp("data_parallel") / "whole"
    _train(*TINY, "--total-steps", "1536", "--out", str(out))
    return out


def test_a_split_run_resumes_exactly(whole_run, tmp_path) -> None:
    """Stopped at its checkpoint and resumed, a 2-device run gives the uninterrupted run's rows, episodes
    and parameters (the sharded buffer, envs and keys restored onto their devices)."""
    part = tmp_path / "part"
    _train(*TINY, "--total-steps", "1024", "--out", str(part))
    _train("--resume", str(part), "--total-steps", "1536", "--quiet", "--no-tensorboard")
    _same_run(part, whole_run)
    config = json.loads((whole_run / "config.json").read_text())
    assert config["train"]["devices"] == 2


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _two_processes(*args: str) -> list[str]:
    """``train.py ARGS`` as processes 0 and 1 of one run, one host device each; their stdouts."""
    one_device = xla_env.with_devices(1)
    join = ["--coordinator", f"127.0.0.1:{_free_port()}", "--num-processes", "2"]
    procs = [
        subprocess.Popen(
            [*TRAIN, *args, *join, "--process-id", str(i)],
            env=one_device,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for i in range(2)
    ]
    outputs = [p.communicate(timeout=600) for p in procs]
    for i, (p, (_, err)) in enumerate(zip(procs, outputs)):
        assert p.returncode == 0, f"process {i}: {err[-2000:]}"
    return [out for out, _ in outputs]


def test_two_processes_reproduce_the_two_device_run(whole_run, tmp_path) -> None:
    """Two processes of one device each (jax.distributed, gloo collectives) run the one-process 2-device
    program from its start, checkpointing on the way (TINY: every 4 iterations, the shards gathered onto
    process 0): their run equals it bit for bit, and process 0 alone writes the run directory. One
    two-process sitting: a resume as two processes as well cost a second (~95 s on the 2-core CI machine of
    2026-12-21, half of the 191 s the two sittings took), and is not tested; a split run's resume is, above."""
    out = tmp_path / "run"
    talking = [a for a in TINY if a != "--quiet"]  # so that process 0 reports, and process 1 could
    stdout = _two_processes(*talking, "--total-steps", "1536", "--out", str(out))
    assert "in 2 processes" in stdout[0] and "done" in stdout[0]
    assert "steps" not in stdout[1]  # process 1 reports nothing
    _same_run(out, whole_run)
    assert checkpoint.checkpoint_steps(out)  # written by process 0 from the gathered shards


def test_multi_process_flags_go_together_and_need_an_out(tmp_path, capsys) -> None:
    for extra, message in (
        (["--coordinator", "127.0.0.1:1"], "--coordinator, --num-processes and --process-id go together"),
        (["--coordinator", "nowhere", "--num-processes", "2", "--process-id", "0", "--out", "x"],
         "--coordinator: expected HOST:PORT"),
        (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2", "--out", "x"],
         "--process-id: must be in [0, 2)"),
        (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "0"],
         "--out: a multi-process run needs it"),
    ):  # fmt: skip
        with pytest.raises(SystemExit) as exc:
            train_cli.main([*TINY, *extra])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"train.py: error: {message}") and "\n" not in err, err


def test_more_devices_than_there_are_is_one_line_and_writes_nothing(tmp_path, capsys) -> None:
    import jax

    have = jax.device_count()  # one host device per usable core (xla_flags.py)
    want = 2 ** have.bit_length()  # more than that, and a divisor of TINY's env, buffer and batch sizes
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        train_cli.main([*TINY, "--total-steps", "1024", "--out", str(out), "--devices", str(want)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"train.py: error: --devices: {want} devices asked for, {have} available"), err
    assert "\n" not in err and f"xla_force_host_platform_device_count={want}" in err
    assert not out.exists()
