"""Runs that survive: ``train.py`` killed with SIGKILL between checkpoints and during a checkpoint write,
then resumed, ends with exactly the files of the same run left alone; the non-finite guard stops a run
that diverges for real and keeps the last good checkpoint; bad input of every kind is a one-line error
with a non-zero exit that leaves earlier results as they were."""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac.config import Config
from mjx_safe_sac.train_cli import WALL_CLOCK_COLUMNS, main
from mjx_safe_sac.training import checkpoint
from mjx_safe_sac.training.metrics import read_metrics
from mjx_safe_sac.training.train import make_trainer, tree_is_finite

ROOT = Path(__file__).resolve().parent.parent
TRAIN = ROOT / "train.py"
# 64 iterations of 64 env steps (4 updates each once the 256-step warm-up is over); checkpoints at
# 5, 10, ..., 60 and at the end (64), the newest 3 kept.
TINY = [
    "--num-envs", "4", "--total-steps", "4096", "--steps-per-iteration", "16", "--updates-per-step", "0.25",
    "--buffer-size", "2048", "--warmup-steps", "256", "--batch-size", "32", "--hidden-sizes", "16", "16",
    "--max-episode-steps", "200", "--checkpoint-every", "5", "--keep-checkpoints", "3",
]  # fmt: skip
LAST = 64


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """Environment of the train.py subprocesses: a persistent compilation cache they share, so each one
    loads the compiled iteration instead of compiling it again (the same executable: same numbers)."""
    cache = tmp_path_factory.getbasetemp() / "jax-cache"
    return {
        **os.environ,
        "JAX_COMPILATION_CACHE_DIR": str(cache),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    }


def train(*args, env) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(TRAIN), *map(str, args)]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)


def start(*args, env, log: Path) -> subprocess.Popen:
    with open(log, "a") as err:
        return subprocess.Popen(
            [sys.executable, str(TRAIN), *map(str, args)], env=env, stdout=subprocess.DEVNULL, stderr=err
        )


def steps_done(run: Path) -> list[int]:
    """Complete checkpoints: orbax renames a finished one from its tmp name to the bare step number."""
    d = run / checkpoint.CHECKPOINT_DIR
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def partial_saves(run: Path) -> list[str]:
    d = run / checkpoint.CHECKPOINT_DIR
    return [p.name for p in d.iterdir() if p.name.endswith(checkpoint.TMP_SUFFIX)] if d.is_dir() else []


def rows(run: Path) -> int:
    path = run / "metrics.jsonl"
    return path.read_bytes().count(b"\n") if path.exists() else 0


def kill_when(proc: subprocess.Popen, condition, timeout: float = 300) -> None:
    """SIGKILL ``proc`` the moment ``condition()`` holds (polled every 2 ms: an iteration here takes
    ~10 ms, a checkpoint write ~150 ms)."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        if condition():
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return
        time.sleep(0.002)
    proc.kill()
    proc.wait()
    pytest.fail("the run ended (or hung) before the moment to kill it came")


def one_line_error(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("train.py: error: "), text
    return lines[0]


def snapshot(run: Path) -> dict[str, str]:
    return {
        str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run.rglob("*"))
        if p.is_file()
    }


# lr 1e30: the first Adam step throws every weight to ~1e30, the next forward pass overflows. Learning
# starts at iteration 4 (256 warm-up steps of 64 per iteration); a checkpoint every 2 leaves one at 2.
DIVERGING = [*TINY, "--learning-rate", "1e30", "--checkpoint-every", "2", "--no-tensorboard", "--quiet"]


@pytest.fixture(scope="module")
def diverging(tmp_path_factory, env):
    """Started before the reference run and alongside it: another learning rate is another program to
    compile, and two compiles share the two cores better than they follow each other."""
    out = tmp_path_factory.mktemp("diverging") / "run"
    log = out.parent / "stderr.txt"
    proc = start(*DIVERGING, "--out", out, env=env, log=log)
    yield proc, out, log
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def reference(tmp_path_factory, env, diverging) -> Path:
    """The run left alone."""
    out = tmp_path_factory.mktemp("reference") / "run"
    result = train(*TINY, "--out", out, "--quiet", env=env)
    assert result.returncode == 0, result.stderr
    assert steps_done(out) == [55, 60, LAST] and not partial_saves(out)
    return out


@pytest.fixture(scope="module")
def template(reference):
    cfg = Config.from_dict(json.loads((reference / "config.json").read_text()))
    return jax.eval_shape(make_trainer(cfg).init, jax.random.PRNGKey(cfg.train.seed))


def restore(run: Path, step: int, template):
    return checkpoint.restore_checkpoint(run, step, template, checkpoint.read_meta(run, step))


def comparable_rows(run: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in WALL_CLOCK_COLUMNS} for r in read_metrics(run)]


def assert_same_run(a: Path, b: Path, template) -> None:
    rows_a, rows_b = comparable_rows(a), comparable_rows(b)
    assert [r["iteration"] for r in rows_b] == list(range(1, LAST + 1))
    for ra, rb in zip(rows_a, rows_b, strict=True):
        assert ra == rb, ra["iteration"]
    assert (a / "episodes.csv").read_bytes() == (b / "episodes.csv").read_bytes()
    assert (a / "params.msgpack").read_bytes() == (b / "params.msgpack").read_bytes()
    # The whole final state too: buffer, env states and obstacles, optimizer states, key, counters.
    for x, y in zip(jax.tree.leaves(restore(a, LAST, template)), jax.tree.leaves(restore(b, LAST, template))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_killed_twice_and_resumed_equals_the_run_left_alone(reference, template, env, tmp_path):
    run, log = tmp_path / "run", tmp_path / "stderr.txt"

    # 1. SIGKILL between checkpoints, with rows already written after the newest one.
    proc = start(*TINY, "--out", run, "--quiet", env=env, log=log)

    def between_checkpoints() -> bool:
        done = steps_done(run)
        return bool(done) and not partial_saves(run) and done[-1] + 2 <= rows(run) <= done[-1] + 3

    kill_when(proc, between_checkpoints)
    newest = steps_done(run)[-1]
    assert rows(run) > newest and not partial_saves(run) and not (run / "params.msgpack").exists()

    # 2. Resume, and SIGKILL while orbax is writing the next checkpoint.
    proc = start("--resume", run, "--quiet", env=env, log=log)
    kill_when(proc, lambda: any(int(name.split(".")[0]) > newest for name in partial_saves(run)))
    assert partial_saves(run), "the kill came after the write had finished"
    kept = steps_done(run)[-1]
    assert int(restore(run, kept, template).iteration) == kept  # the newest complete one still loads

    # 3. Resume to the end.
    result = train("--resume", run, "--quiet", env=env)
    assert result.returncode == 0, result.stderr
    assert not partial_saves(run) and steps_done(run) == [55, 60, LAST]
    assert_same_run(reference, run, template)
    assert "error" not in log.read_text().lower()


def test_resuming_a_finished_run_changes_nothing(reference, env, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    before = snapshot(run)
    result = train("--resume", run, "--quiet", "--no-tensorboard", env=env)
    assert result.returncode == 0, result.stderr
    assert snapshot(run) == before


def test_a_run_that_diverges_stops_and_keeps_its_last_good_checkpoint(diverging, template):
    proc, run, log = diverging
    assert proc.wait(timeout=600) == 3
    err = one_line_error(log.read_text())
    assert "non-finite critic_loss" in err and "actor_params" in err and "at iteration 4:" in err, err
    assert str(run / "checkpoints" / "2") in err
    assert steps_done(run) == [2] and not partial_saves(run)
    assert not (run / "params.msgpack").exists()
    assert rows(run) == 3  # the bad iteration's row is not logged
    good = restore(run, 2, template)
    assert int(good.iteration) == 2 and bool(tree_is_finite(good.agent))


def test_a_poisoned_checkpoint_trips_the_guard_on_resume(reference, template, env, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    # Poison the newest checkpoint's actor through orbax: a well-formed checkpoint of a broken state.
    state = restore(run, LAST, template)
    nan_actor = jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), state.agent.actor_params)
    poisoned = state.replace(agent=state.agent.replace(actor_params=nan_actor))
    shutil.rmtree(checkpoint.checkpoint_dir(run) / str(LAST))
    manager = checkpoint.open_manager(run, keep=3)
    checkpoint.save_checkpoint(manager, poisoned, json.loads((run / "config.json").read_text()))
    manager.close()
    before = snapshot(run)

    result = train("--resume", run, "--total-steps", 4096 + 640, "--quiet", "--no-tensorboard", env=env)
    assert result.returncode == 3
    err = one_line_error(result.stderr)
    assert "actor_params" in err and f"at iteration {LAST + 1}:" in err, err
    after = snapshot(run)
    # Only config.json (the longer run asked for) changed: no checkpoint, row or params came from it.
    assert {k for k in before if before[k] != after.get(k)} == {
        "config.json"
    } and after.keys() == before.keys()
    good = restore(run, 60, template)
    assert bool(tree_is_finite(good.agent))


# -- bad input: one line, non-zero exit, earlier results intact -----------------------------------------

FRESH_BAD = [
    (["--checkpoint-every", "0"], "--checkpoint-every: must be >= 1"),
    (["--keep-checkpoints", "-1"], "--keep-checkpoints: must be >= 1"),
    (["--hidden-sizes", "16", "x"], "--hidden-sizes: invalid int value"),
    (["--total-steps", "1e6"], "--total-steps: invalid int value"),
    (["--obstacle-direction", "0", "0", "0"], "--obstacle-direction: must not be the zero vector"),
    (["--warmup-steps", "-5"], "--warmup-steps: must be >= 0"),
    (["--tau", "2"], "--tau: must be in (0, 1]"),
    (["--no-such-flag", "1"], "unrecognized arguments: --no-such-flag"),
]


@pytest.mark.parametrize("args,expected", FRESH_BAD, ids=[" ".join(a) for a, _ in FRESH_BAD])
def test_bad_flags(tmp_path, capsys, args, expected):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main([*args, "--out", str(out)])
    assert exc.value.code == 2
    assert expected in capsys.readouterr().err.strip().splitlines()[0]
    assert not out.exists()


def _edit_json(path: Path, edit) -> None:
    values = json.loads(path.read_text())
    edit(values)
    path.write_text(json.dumps(values))


def _flip_bytes(path: Path) -> None:
    data = bytearray(path.read_bytes())
    i = len(data) // 2
    data[i : i + 8] = bytes(b ^ 0xFF for b in data[i : i + 8])
    path.write_bytes(bytes(data))


def _largest_state_file(run: Path) -> Path:
    files = [f for f in (checkpoint.checkpoint_dir(run) / str(LAST) / "state").rglob("*") if f.is_file()]
    return max(files, key=lambda f: f.stat().st_size)


ACTOR_KERNEL = "agent.actor_params.params.MLP_0.Dense_0.kernel"

# (id, how to break a copy of the reference run, extra flags, what the one line must say)
RESUME_BAD = [
    ("incompatible --num-envs", None, ["--num-envs", "8"], "--num-envs: cannot change on resume (4 in the"),
    ("incompatible --hidden-sizes", None, ["--hidden-sizes", "32", "32"], "--hidden-sizes: cannot change"),
    ("incompatible --method", None, ["--method", "lagrangian"], "--method: cannot change on resume"),
    ("incompatible --buffer-size", None, ["--buffer-size", "4096"], "--buffer-size: cannot change"),
    ("incompatible --learning-rate", None, ["--learning-rate", "0.001"], "--learning-rate: cannot change"),
    ("--total-steps below progress", None, ["--total-steps", "1000"], "--total-steps: the checkpoint has"),
    ("--keep-checkpoints 0", None, ["--keep-checkpoints", "0"], "--keep-checkpoints: must be >= 1"),
    ("--out with --resume", None, ["--out", "elsewhere"], "--out: cannot be combined with --resume"),
    (
        "config.json edited: num_envs 8",
        lambda r: _edit_json(r / "config.json", lambda v: v["train"].update(num_envs=8)),
        [],
        "--num-envs: cannot change on resume",
    ),
    (
        "config.json edited: gamma 7",
        lambda r: _edit_json(r / "config.json", lambda v: v["sac"].update(gamma=7)),
        [],
        "config.json: gamma: must be in [0, 1)",
    ),
    (
        "config.json unknown field",
        lambda r: _edit_json(r / "config.json", lambda v: v["train"].update(num_env=4)),
        [],
        "config.json: num_env: unknown field for TrainConfig",
    ),
    (
        "config.json not JSON",
        lambda r: (r / "config.json").write_text("{'num_envs': 4"),
        [],
        "config.json: unreadable",
    ),
    (
        "config.json missing",
        lambda r: (r / "config.json").unlink(),
        [],
        "not a run directory (no config.json)",
    ),
    (
        "no checkpoint",
        lambda r: shutil.rmtree(checkpoint.checkpoint_dir(r)),
        [],
        "no complete checkpoint in checkpoints/",
    ),
    (
        "metrics.jsonl lost rows",
        lambda r: (r / "metrics.jsonl").write_text(
            "".join((r / "metrics.jsonl").read_text().splitlines(True)[:10])
        ),
        [],
        "metrics.jsonl: 10 rows, but the checkpoint is at iteration 64",
    ),
    ("episodes.csv missing", lambda r: (r / "episodes.csv").unlink(), [], "episodes.csv: cannot read"),
    (
        "checkpoint metadata corrupt",
        lambda r: (checkpoint.checkpoint_dir(r) / str(LAST) / "meta" / "metadata").write_text("]["),
        [],
        "unreadable checkpoint metadata",
    ),
    (
        "checkpoint array index missing",
        lambda r: (checkpoint.checkpoint_dir(r) / str(LAST) / "state" / "_METADATA").unlink(),
        [],
        "checkpoints/64: unreadable checkpoint (its array index state/_METADATA is missing)",
    ),
    (
        # Where the flipped bytes land decides how it shows: zstd fails to decode them, or they decode to
        # other numbers, which the checksums catch. Which one depends on the data file's layout, which
        # orbax's concurrent writes do not fix.
        "checkpoint data flipped",
        lambda r: _flip_bytes(_largest_state_file(r)),
        [],
        (
            "does not match its checksum: the checkpoint is corrupt",
            "unreadable checkpoint, truncated or corrupt",
        ),
    ),
    (
        "checkpoint array changed",  # the checksum path itself: data that reads, but not as written
        lambda r: _edit_json(
            checkpoint.checkpoint_dir(r) / str(LAST) / "meta" / "metadata",
            lambda v: v["checksums"].update({ACTOR_KERNEL: v["checksums"][ACTOR_KERNEL] ^ 1}),
        ),
        [],
        f"{ACTOR_KERNEL} does not match its checksum: the checkpoint is corrupt",
    ),
]


@pytest.mark.parametrize("name,breaks,flags,expected", RESUME_BAD, ids=[c[0] for c in RESUME_BAD])
def test_bad_resume(reference, tmp_path, capsys, name, breaks, flags, expected):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    if breaks is not None:
        breaks(run)
    before = snapshot(run)
    with pytest.raises(SystemExit) as exc:
        main(["--resume", str(run), "--quiet", *flags])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert any(
        e in one_line_error(err) for e in (expected if isinstance(expected, tuple) else (expected,))
    ), err
    assert snapshot(run) == before
    assert not (tmp_path / "elsewhere").exists()


def test_resume_of_a_missing_directory(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--resume", str(tmp_path / "nope")])
    assert exc.value.code == 2
    assert "no such run directory" in one_line_error(capsys.readouterr().err)


def test_truncated_checkpoint_data(reference, env, tmp_path):
    """In a subprocess: tensorstore's failed reads must not add their own noise to the one line."""
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    data = _largest_state_file(run)
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    before = snapshot(run)
    result = train("--resume", run, env=env)
    assert result.returncode == 2
    assert "checkpoints/64: unreadable checkpoint, truncated or corrupt" in one_line_error(result.stderr)
    assert snapshot(run) == before


def test_out_under_a_regular_file(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    with pytest.raises(SystemExit) as exc:
        main(["--out", str(tmp_path / "file" / "run")])
    assert exc.value.code == 2
    assert "cannot write there (Not a directory)" in one_line_error(capsys.readouterr().err)
    assert (tmp_path / "file").read_text() == "x"


def test_out_on_a_read_only_filesystem(tmp_path, capsys, tmpfs):
    ro = tmpfs(tmp_path / "ro", "1m", readonly=True)
    with pytest.raises(SystemExit) as exc:
        main(["--out", str(ro / "run")])
    assert exc.value.code == 2
    assert "cannot write there (Read-only file system)" in one_line_error(capsys.readouterr().err)


def test_resume_on_a_read_only_filesystem(reference, tmp_path, capsys, tmpfs):
    mnt = tmpfs(tmp_path / "mnt", "16m")
    shutil.copytree(reference, mnt / "run")
    before = snapshot(mnt / "run")
    subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
    with pytest.raises(SystemExit) as exc:
        main(["--resume", str(mnt / "run"), "--total-steps", "8192"])
    assert exc.value.code == 2
    assert "cannot write there (Read-only file system)" in one_line_error(capsys.readouterr().err)
    assert snapshot(mnt / "run") == before


def test_disk_full(env, tmp_path, tmpfs):
    """A 96 KiB disk: config.json and the first rows fit, the first checkpoint does not. The error is
    the only line on stderr: orbax's other failed writes must not add asyncio's reports after it."""
    run = tmpfs(tmp_path / "full", "96k") / "run"
    result = train(*TINY, "--out", run, "--quiet", env=env)
    assert result.returncode == 1
    err = one_line_error(result.stderr)
    assert "checkpoints/5: cannot write checkpoint" in err and "No space left on device" in err, err
    assert Config.from_dict(json.loads((run / "config.json").read_text())).train.num_envs == 4
    assert [r["iteration"] for r in read_metrics(run)] == [1, 2, 3, 4, 5]
    assert steps_done(run) == [] and not (run / "params.msgpack").exists()
