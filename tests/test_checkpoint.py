"""Whole-state checkpoints: exact round trip, keep-last-K, partial writes ignored, corruption caught; the
log-file truncation a resume does; which config changes a resume accepts; the non-finite check."""

import asyncio
import gc
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac.config import Config, ConfigError, SACConfig, TrainConfig, check_resumable
from mjx_safe_sac.envs import task
from mjx_safe_sac.training import checkpoint, metrics
from mjx_safe_sac.training.train import make_trainer, nonfinite_quantities, tree_is_finite

CFG = Config(
    sac=SACConfig(hidden_sizes=(16, 16), batch_size=32),
    train=TrainConfig(num_envs=4, steps_per_iteration=16, updates_per_step=0.25, buffer_size=2048),
)


@pytest.fixture(scope="module")
def template():
    """The state's structure, shapes and dtypes, traced but never compiled (cheap)."""
    return jax.eval_shape(make_trainer(CFG).init, jax.random.PRNGKey(0))


def random_state(template, seed: int, iteration: int):
    """A state with random bits in every leaf, so a round trip that loses or mixes up any leaf shows."""
    rng = np.random.default_rng(seed)

    def fill(x):
        if x.dtype == np.bool_:
            return jnp.asarray(rng.random(x.shape) < 0.5)
        if np.issubdtype(x.dtype, np.integer):
            return jnp.asarray(rng.integers(0, 1000, x.shape), dtype=x.dtype)
        return jnp.asarray(rng.standard_normal(x.shape), dtype=x.dtype)

    state = jax.tree.map(fill, template)
    return state.replace(iteration=jnp.int32(iteration), env_steps=jnp.int32(64 * iteration))


def assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def save(run_dir, state, keep=3):
    manager = checkpoint.open_manager(run_dir, keep=keep)
    step = checkpoint.save_checkpoint(manager, state, CFG.to_dict())
    manager.close()
    return step


def restore(run_dir, step, template):
    return checkpoint.restore_checkpoint(run_dir, step, template, checkpoint.read_meta(run_dir, step))


def test_round_trip_is_exact_for_every_leaf(tmp_path, template):
    state = random_state(template, 0, iteration=7)
    empty = [x.shape for x in jax.tree.leaves(template) if np.size(x) == 0]
    assert empty, "MJX data has zero-size fields; the checkpoint must restore them too"
    assert save(tmp_path, state) == 7
    assert checkpoint.checkpoint_steps(tmp_path) == [7]
    meta = checkpoint.read_meta(tmp_path, 7)
    assert meta["iteration"] == 7 and meta["env_steps"] == 448
    assert Config.from_dict(meta["config"]) == CFG
    restored = restore(tmp_path, 7, template)
    assert jax.tree.structure(restored) == jax.tree.structure(template)
    assert_same(state, restored)
    # The obstacles and the replay buffer are in it, not just the networks.
    assert restored.env_state.info["obstacle_pos"].shape == (4, 3)
    assert restored.buffer.data.obs.shape == (2048, task.env_observation_size(CFG.env)) == (2048, 51)


def test_keeps_the_newest_k(tmp_path, template):
    manager = checkpoint.open_manager(tmp_path, keep=2)
    for it in (5, 10, 15, 20):
        checkpoint.save_checkpoint(manager, random_state(template, it, it), CFG.to_dict())
    manager.close()
    assert checkpoint.checkpoint_steps(tmp_path) == [15, 20]


def test_a_partial_write_is_not_a_checkpoint(tmp_path, template):
    state = random_state(template, 1, iteration=5)
    save(tmp_path, state)
    # What a kill during the save of iteration 10 leaves: orbax's tmp dir with part of the files.
    partial = checkpoint.checkpoint_dir(tmp_path) / f"10{checkpoint.TMP_SUFFIX}"
    shutil.copytree(checkpoint.checkpoint_dir(tmp_path) / "5", partial)
    for f in sorted(partial.rglob("*"))[::2]:
        if f.is_file():
            f.unlink()
    assert checkpoint.checkpoint_steps(tmp_path) == [5]
    assert_same(state, restore(tmp_path, 5, template))
    # The resumed run writes iteration 10 again, over the leftover.
    again = random_state(template, 6, iteration=10)
    assert save(tmp_path, again) == 10
    assert checkpoint.checkpoint_steps(tmp_path) == [5, 10] and not partial.exists()
    assert_same(again, restore(tmp_path, 10, template))


def largest_data_file(run_dir, step):
    files = [f for f in (checkpoint.checkpoint_dir(run_dir) / str(step) / "state").rglob("*") if f.is_file()]
    return max(files, key=lambda f: f.stat().st_size)


def test_flipped_bytes_are_caught_by_the_checksums(tmp_path, template):
    save(tmp_path, random_state(template, 2, iteration=5))
    path = largest_data_file(tmp_path, 5)
    data = bytearray(path.read_bytes())
    i = len(data) // 2
    data[i : i + 8] = bytes(b ^ 0xFF for b in data[i : i + 8])
    path.write_bytes(bytes(data))
    with pytest.raises(checkpoint.CheckpointError, match="checkpoint") as exc:
        restore(tmp_path, 5, template)
    assert str(tmp_path / "checkpoints" / "5") in str(exc.value) and "\n" not in str(exc.value)


def test_wrong_shapes_name_the_array(tmp_path, template):
    save(tmp_path, random_state(template, 3, iteration=5))
    bigger = Config(sac=SACConfig(hidden_sizes=(32, 32), batch_size=32), train=CFG.train)
    other = jax.eval_shape(make_trainer(bigger).init, jax.random.PRNGKey(0))
    with pytest.raises(
        checkpoint.CheckpointError,
        match=r"Dense_0.bias is float32\[16\] in the checkpoint, the config needs float32\[32\]",
    ):
        restore(tmp_path, 5, other)


def test_missing_metadata_is_an_error(tmp_path, template):
    save(tmp_path, random_state(template, 4, iteration=5))
    (checkpoint.checkpoint_dir(tmp_path) / "5" / "meta" / "metadata").write_text("{not json")
    with pytest.raises(checkpoint.CheckpointError, match="unreadable checkpoint metadata"):
        checkpoint.read_meta(tmp_path, 5)


# -- a failed write is reported once ---------------------------------------------------------------------


def asyncio_reports(records) -> list[str]:
    return [r.getMessage().splitlines()[0] for r in records if r.name == "asyncio"]


async def fail_unretrieved() -> None:
    """Start a task that fails and is never awaited, as orbax's other writes are after the first error."""

    async def write() -> None:
        raise OSError(28, "No space left on device")

    asyncio.ensure_future(write())
    for _ in range(3):
        await asyncio.sleep(0)


def run_in_a_new_loop(coro) -> None:
    loop = asyncio.new_event_loop()
    try:
        loop.run_until_complete(coro)
    finally:
        loop.close()


def test_leftover_asyncio_errors_are_dropped_only_after_a_failed_call(caplog):
    """On a full disk orbax's concurrent writes fail together; it raises the first error and leaves the
    others in tasks nobody retrieves, which asyncio reports ("Task exception was never retrieved", with a
    traceback) when they are collected, at exit in a real run: lines after our one-line error (the
    flaky tests/test_resume.py::test_disk_full). A checkpoint call drops exactly those, and only once it
    has failed: a call that succeeded, or a loop made after the call, still reports as asyncio does."""
    with pytest.raises(checkpoint.CheckpointError), checkpoint._orbax_call():
        run_in_a_new_loop(fail_unretrieved())
        raise checkpoint.CheckpointError("the write failed")
    gc.collect()
    assert asyncio_reports(caplog.records) == []

    with checkpoint._orbax_call():
        run_in_a_new_loop(fail_unretrieved())
    gc.collect()
    assert asyncio_reports(caplog.records) == ["Task exception was never retrieved"]

    run_in_a_new_loop(fail_unretrieved())  # no checkpoint call: asyncio's own handler, as always
    gc.collect()
    assert asyncio_reports(caplog.records) == ["Task exception was never retrieved"] * 2


# -- the log files a resume cuts back -------------------------------------------------------------------


def write_run_files(run_dir, iterations, torn=True):
    rows = [json.dumps({"iteration": i, "env_steps": 64 * i}) + "\n" for i in range(1, iterations + 1)]
    (run_dir / metrics.METRICS_FILE).write_text("".join(rows) + ('{"iteration": 9' if torn else ""))
    header = ",".join(metrics.EPISODE_COLUMNS) + "\r\n"
    episodes = "".join(f"{s},0,-1.0,10,0,0,0\r\n" for s in (64, 128, 128, 320))
    (run_dir / metrics.EPISODES_FILE).write_bytes((header + episodes + "384,1,-2.").encode())


def test_truncation_keeps_exactly_the_checkpointed_rows(tmp_path):
    write_run_files(tmp_path, 8)
    keep = metrics.metrics_rows_to_keep(tmp_path, 5)
    metrics.truncate(tmp_path / metrics.METRICS_FILE, keep)
    assert [r["iteration"] for r in metrics.read_metrics(tmp_path)] == [1, 2, 3, 4, 5]
    # Checkpoint at 256 env steps, 3 episodes by then: the 320 row and the torn one go.
    keep = metrics.episode_rows_to_keep(tmp_path, 256, 3)
    metrics.truncate(tmp_path / metrics.EPISODES_FILE, keep)
    assert [e["env_steps"] for e in metrics.read_episodes(tmp_path)] == [64, 128, 128]


def test_lost_rows_are_refused(tmp_path):
    write_run_files(tmp_path, 8)
    with pytest.raises(metrics.RunFilesError, match="8 rows, but the checkpoint is at iteration 9"):
        metrics.metrics_rows_to_keep(tmp_path, 9)
    with pytest.raises(
        metrics.RunFilesError, match="3 episode rows up to env step 256, the checkpoint counts 4"
    ):
        metrics.episode_rows_to_keep(tmp_path, 256, 4)


def test_out_of_order_rows_are_refused(tmp_path):
    write_run_files(tmp_path, 4, torn=False)
    lines = (tmp_path / metrics.METRICS_FILE).read_text().splitlines(keepends=True)
    (tmp_path / metrics.METRICS_FILE).write_text("".join([lines[0], lines[2], lines[1], lines[3]]))
    with pytest.raises(metrics.RunFilesError, match="row 2 is iteration 3"):
        metrics.metrics_rows_to_keep(tmp_path, 4)


# -- what a resume may change ---------------------------------------------------------------------------


def with_train(**changes):
    return Config(env=CFG.env, sac=CFG.sac, train=TrainConfig(**{**CFG.train.__dict__, **changes}))


def test_resume_accepts_only_run_length_and_logging_changes():
    check_resumable(
        CFG, with_train(total_steps=10**7, log_every=5, checkpoint_every=7, keep_checkpoints=1), 640
    )
    with pytest.raises(ConfigError, match="num_envs: cannot change on resume.*shapes"):
        check_resumable(CFG, with_train(num_envs=8), 640)
    with pytest.raises(ConfigError, match="seed: cannot change on resume.*computes"):
        check_resumable(CFG, with_train(seed=1), 640)
    lagrangian = Config(
        env=CFG.env, sac=SACConfig(**{**CFG.sac.__dict__, "method": "lagrangian"}), train=CFG.train
    )
    with pytest.raises(ConfigError, match="method: cannot change on resume"):
        check_resumable(CFG, lagrangian, 640)
    with pytest.raises(ConfigError, match="total_steps: the checkpoint has already run 6400 env steps"):
        check_resumable(CFG, with_train(total_steps=640), 6400)


def test_nonfinite_quantities_names_the_culprits(template):
    state = random_state(template, 5, iteration=1)
    assert bool(tree_is_finite(state.agent)) and tree_is_finite(jax.device_get(state.agent), np)
    leaf = state.agent.critic_target["params"]
    poisoned = jax.tree.map(lambda x: x.at[(0,) * x.ndim].set(jnp.inf), leaf)
    agent = state.agent.replace(critic_target={"params": poisoned})
    row = dict.fromkeys(
        ("critic_loss", "q_mean", "cost_critic_loss", "qc_mean", "actor_loss", "entropy", "alpha"), 0.0
    )
    row.update(lambda_loss=float("nan"), lagrange_multiplier=-10.0)
    assert not bool(tree_is_finite(agent))
    assert nonfinite_quantities(row, agent) == ["lambda_loss", "critic_target"]


def test_checkpoint_error_keeps_the_os_reason_from_the_middle_of_a_long_message():
    """tensorstore sometimes puts the OS reason mid-line, before a long spec (CI met one on a full disk):
    the one-line error keeps it although the cut drops the middle."""
    from mjx_safe_sac.training.checkpoint import _one_line

    spec = '{"driver":"zarr","metadata":{"shape":[]}' + ',"x":1' * 80 + "}"
    message = (
        'RESOURCE_EXHAUSTED: Error opening "zarr" driver: Error writing "totals.episodes/.zarray" in OCDBT '
        'database at local file "/tmp/run/checkpoints/5/state/": Error writing local file "/tmp/run/d/x": '
        f"[OS error: No space left on device] [source locations='tensorstore/kvstore/file'] {spec}"
    )
    line = _one_line(ValueError(message))
    assert line.startswith("ValueError: RESOURCE_EXHAUSTED: Error opening") and " ... " in line
    assert "No space left on device" in line and len(line) < 400
    short = _one_line(OSError("cannot write: No space left on device"))
    assert short == "OSError: cannot write: No space left on device"  # nothing added twice
