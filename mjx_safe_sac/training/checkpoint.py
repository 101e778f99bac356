"""Saving and loading: the final policy and critics (``params.msgpack``) and whole-state checkpoints.

A checkpoint (``RUN_DIR/checkpoints/<iteration>/``, written with orbax) holds the WHOLE training state:
every network, target and optimizer state, lambda and its optimizer, the replay buffer with its cursor and
size, every environment's state (obstacles included), the PRNG key, the counters and the cumulative totals.
Next to it, ``meta`` holds the config and the counts the run's log files must agree with on resume.
Orbax writes each checkpoint into ``<iteration>.orbax-checkpoint-tmp`` and renames it when complete, so a
crash mid-write leaves the previous checkpoints as they were.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import sys
import tempfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from mjx_safe_sac.agents.losses import AgentState, init_agent
from mjx_safe_sac.config import SACConfig

PARAMS_FILE = "params.msgpack"
CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_FORMAT = 1
TMP_SUFFIX = ".orbax-checkpoint-tmp"  # orbax's name for a checkpoint still being written


class CheckpointError(RuntimeError):
    """A parameter or checkpoint file is missing, unreadable, or does not match the config."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same directory, fsync, then rename over ``path``: a crash leaves
    either the old file or the new one, never a partial one."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def policy_params(agent: AgentState) -> dict[str, Any]:
    """The parts of an agent that evaluation and analysis need."""
    return {
        "actor_params": agent.actor_params,
        "critic_params": agent.critic_params,
        "cost_critic_params": agent.cost_critic_params,
        "lagrange_multiplier": agent.lagrange_multiplier,
    }


def save_params(path: Path, agent: AgentState) -> None:
    tree = jax.tree.map(np.asarray, policy_params(agent))
    atomic_write_bytes(Path(path), serialization.to_bytes(tree))


def load_params(path: Path, sac: SACConfig, obs_size: int, action_size: int) -> dict[str, Any]:
    """Load ``params.msgpack`` and check every array against the networks the config describes."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no parameter file")
    template = jax.tree.map(
        np.asarray, policy_params(init_agent(sac, obs_size, action_size, jax.random.PRNGKey(0)))
    )
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
    except Exception as exc:  # msgpack raises several unrelated types on corrupt input
        raise CheckpointError(f"{path}: unreadable parameter file ({type(exc).__name__}: {exc})") from None
    try:
        restored = serialization.from_state_dict(template, raw)
    except Exception as exc:
        raise CheckpointError(f"{path}: parameters do not match the config's networks ({exc})") from None
    for (kp, want), got in zip(
        jax.tree_util.tree_leaves_with_path(template), jax.tree_util.tree_leaves(restored)
    ):
        got = np.asarray(got)
        if got.shape != want.shape:
            raise CheckpointError(
                f"{path}: {jax.tree_util.keystr(kp)} has shape {got.shape}, the config needs {want.shape}"
            )
    return jax.tree.map(jnp.asarray, restored)


# -- whole-state checkpoints ----------------------------------------------------------------------------


# The operating system's reason inside a tensorstore message, wherever the message puts it.
_OS_REASON = re.compile(r"\[OS error[^\]]*\]|No space left on device|Read-only file system|Permission denied")


def _one_line(exc: BaseException) -> str:
    """Orbax and tensorstore errors run over many lines (a whole TensorStore spec). Their first line starts
    with what failed and usually ends with why (``... No space left on device``): keep both ends. Some put
    the reason in the middle, before a spec; it is added where the cut would drop it."""
    whole = str(exc).strip()
    text = whole.splitlines()
    first = (text[0] if text else "").split(" See full TensorStore details")[0]
    if len(first) > 300:
        first = f"{first[:140]} ... {first[-140:]}"
    found = _OS_REASON.search(whole)
    reason = found.group(0).strip("[]") if found else ""
    if reason and reason not in first:
        first = f"{first} [{reason}]"
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


def _is_orbax_aftermath(unraisable: Any) -> bool:
    if isinstance(unraisable.exc_value, RuntimeError) and str(unraisable.exc_value) == "Event loop is closed":
        return True
    code = getattr(unraisable.object, "cr_code", None)  # a coroutine that died with the error
    return code is not None and "orbax" in code.co_filename


def _quiet_orbax_aftermath() -> None:
    """After a failed read or write, tensorstore's callbacks still try to reach orbax's closed asyncio
    loop and orbax's coroutines die with the error; Python prints each as an "unraisable" traceback on
    stderr, after the error itself was raised (and reported in one line). Drop exactly those."""
    previous = sys.unraisablehook
    if getattr(previous, "_drops_orbax_aftermath", False):
        return

    def hook(unraisable: Any) -> None:
        if not _is_orbax_aftermath(unraisable):
            previous(unraisable)

    hook._drops_orbax_aftermath = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


class _LoopReports:
    """What the asyncio loops created during one orbax call report to their exception handler.

    A failed write fails many of orbax's concurrent write tasks at once; orbax raises the first error and
    never retrieves the others, so asyncio reports each ("Task exception was never retrieved", with its
    traceback) whenever the task is garbage-collected, which may be at exit, after the error was already
    reported in one line. Reports are held while the call runs; once it has failed they are the same
    failure again and are dropped, once it has succeeded they go to asyncio's default handler as usual.
    """

    def __init__(self) -> None:
        self._held: list[tuple[asyncio.AbstractEventLoop, dict[str, Any]]] = []
        self._failed: bool | None = None  # None while the call runs

    def handle(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        if self._failed is None:
            self._held.append((loop, context))
        elif not self._failed:
            loop.default_exception_handler(context)

    def finish(self, failed: bool) -> None:
        self._failed = failed
        held, self._held = self._held, []
        if not failed:
            for loop, context in held:
                loop.default_exception_handler(context)


class _ReportingPolicy(asyncio.AbstractEventLoopPolicy):
    """The current event loop policy, except that every new loop gets ``handler`` as its exception
    handler (orbax runs each call in loops it creates with ``asyncio.new_event_loop``)."""

    def __init__(self, inner: asyncio.AbstractEventLoopPolicy, handler: Any) -> None:
        self._inner, self._handler = inner, handler

    def new_event_loop(self) -> asyncio.AbstractEventLoop:
        loop = self._inner.new_event_loop()
        loop.set_exception_handler(self._handler)
        return loop

    def get_event_loop(self) -> asyncio.AbstractEventLoop:
        return self._inner.get_event_loop()

    def set_event_loop(self, loop: asyncio.AbstractEventLoop | None) -> None:
        self._inner.set_event_loop(loop)

    def get_child_watcher(self) -> Any:
        return self._inner.get_child_watcher()

    def set_child_watcher(self, watcher: Any) -> None:
        self._inner.set_child_watcher(watcher)


@contextlib.contextmanager
def _orbax_call() -> Iterator[None]:
    """Run one orbax call so that a failure is reported once, by the exception it raises: every asyncio
    loop orbax creates meanwhile (its reads and writes run in such loops, some in background threads) keeps its
    tasks' leftover errors to itself (see _LoopReports). The handler stays with those loops after the
    call, since their tasks may be collected later, at exit in a failed run."""
    reports = _LoopReports()
    previous = asyncio.get_event_loop_policy()
    asyncio.set_event_loop_policy(_ReportingPolicy(previous, reports.handle))
    try:
        yield
    except BaseException:
        reports.finish(failed=True)
        raise
    else:
        reports.finish(failed=False)
    finally:
        asyncio.set_event_loop_policy(previous)


def _entry_name(entry: Any) -> str:
    for attr in ("name", "key", "idx"):  # GetAttrKey, DictKey, SequenceKey
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    raise TypeError(f"unsupported pytree path entry {entry!r}")


def leaf_names(tree: Any) -> list[tuple[str, ...]]:
    """Every leaf's path as a tuple of names (``("agent", "actor_params", "params", ...)``)."""
    return [tuple(_entry_name(e) for e in path) for path, _ in jax.tree_util.tree_leaves_with_path(tree)]


def state_tree(state: Any) -> dict[str, Any]:
    """A training state as nested dicts of named arrays, the form orbax stores.

    Zero-size arrays (MJX's empty fields, e.g. ``act`` of a model without actuators) are left out: orbax
    cannot store them, they hold no data, and the template restores their shapes."""
    out: dict[str, Any] = {}
    for names, leaf in zip(leaf_names(state), jax.tree.leaves(state)):
        if np.size(leaf) == 0:
            continue
        node = out
        for name in names[:-1]:
            node = node.setdefault(name, {})
        node[names[-1]] = leaf
    return out


def _flatten_tree(tree: Any, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    if isinstance(tree, dict):
        flat = {}
        for k, v in tree.items():
            flat.update(_flatten_tree(v, (*prefix, str(k))))
        return flat
    return {prefix: tree}


def checkpoint_dir(run_dir: Path) -> Path:
    """``RUN_DIR/checkpoints``, absolute: orbax refuses relative paths, and ``--out runs/x`` is one."""
    return Path(run_dir).absolute() / CHECKPOINT_DIR


def open_manager(run_dir: Path, keep: int | None = None) -> Any:
    """An orbax CheckpointManager on ``RUN_DIR/checkpoints``: read-only when ``keep`` is None, otherwise
    one that keeps the newest ``keep`` checkpoints and saves synchronously.

    Synchronous on purpose: the training iteration donates its input state, so an async save would read
    buffers that the next iteration overwrites."""
    import orbax.checkpoint as ocp
    from absl import logging as absl_logging

    # Orbax logs routine warnings (a read-only manager) and, on a failure, the traceback of the error it
    # then raises; it is reported here as a one-line CheckpointError instead.
    absl_logging.set_verbosity(absl_logging.FATAL)
    _quiet_orbax_aftermath()
    # A multi-process run: process 0 writes alone, from a host copy of the whole state, and each process
    # reads alone on resume; so orbax's world is this process (no barriers with the others).
    world = ocp.options.MultiprocessingOptions()
    if jax.process_count() > 1:
        me = jax.process_index()
        world = ocp.options.MultiprocessingOptions(
            primary_host=me, active_processes={me}, barrier_sync_key_prefix=f"process{me}"
        )
    options = ocp.CheckpointManagerOptions(
        multiprocessing_options=world,
        max_to_keep=keep,
        enable_async_checkpointing=False,
        create=keep is not None,
        read_only=keep is None,
        # A writer removes what a killed save left behind (``<step>.orbax-checkpoint-tmp``).
        cleanup_tmp_directories=keep is not None,
    )
    try:
        return ocp.CheckpointManager(
            checkpoint_dir(run_dir),
            options=options,
            item_handlers={"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()},
        )
    except Exception as exc:
        raise CheckpointError(
            f"{checkpoint_dir(run_dir)}: cannot open checkpoints ({_one_line(exc)})"
        ) from None


def checkpoint_steps(run_dir: Path) -> list[int]:
    """Iterations of the complete checkpoints in a run directory, oldest first (none: [])."""
    if not checkpoint_dir(run_dir).is_dir():
        return []
    return sorted(open_manager(run_dir).all_steps())


def checksums(tree: dict[str, Any]) -> dict[str, int]:
    """CRC-32 of every array of a ``state_tree``, by dotted name. Orbax stores no checksums of its own,
    and a flipped byte in a data file can restore as silently different numbers."""
    return {".".join(k): zlib.crc32(np.ascontiguousarray(v)) for k, v in _flatten_tree(tree).items()}


def make_meta(host: dict[str, Any], config: dict[str, Any]) -> dict[str, Any]:
    """What a resume checks before it trusts a checkpoint: the config it was written under, the counts of
    rows the run's metrics.jsonl and episodes.csv held when it was written, and the arrays' checksums."""
    # A vmapped state (experiments: a leading seed axis) shares its counters; its episodes are per seed.
    episodes = np.asarray(host["totals"]["episodes"])
    return {
        "format": CHECKPOINT_FORMAT,
        "iteration": int(np.asarray(host["iteration"]).flat[0]),
        "env_steps": int(np.asarray(host["env_steps"]).flat[0]),
        "episodes": int(episodes) if episodes.ndim == 0 else [int(e) for e in episodes],
        "config": config,
        "checksums": checksums(host),
    }


def save_checkpoint(manager: Any, state: Any, config: dict[str, Any]) -> int:
    """Save the whole state as checkpoint ``state.iteration``; returns that step once it is on disk."""
    import orbax.checkpoint as ocp

    host = state_tree(jax.device_get(state))  # a host copy: nothing here reads device buffers later
    meta = make_meta(host, config)
    step = meta["iteration"]
    try:
        with _orbax_call():
            manager.save(
                step,
                args=ocp.args.Composite(state=ocp.args.StandardSave(host), meta=ocp.args.JsonSave(meta)),
                force=True,
            )
            manager.wait_until_finished()
    except Exception as exc:
        raise CheckpointError(
            f"{manager.directory / str(step)}: cannot write checkpoint ({_one_line(exc)})"
        ) from None
    return step


META_KEYS = ("format", "iteration", "env_steps", "episodes", "config", "checksums")


def read_meta(run_dir: Path, step: int) -> dict[str, Any]:
    import orbax.checkpoint as ocp

    where = checkpoint_dir(run_dir) / str(step)
    try:
        with _orbax_call():
            meta = (
                open_manager(run_dir).restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
            )
    except Exception as exc:
        raise CheckpointError(f"{where}: unreadable checkpoint metadata ({_one_line(exc)})") from None
    if not isinstance(meta, dict) or any(k not in meta for k in META_KEYS):
        raise CheckpointError(f"{where}: checkpoint metadata lacks one of {', '.join(META_KEYS)}")
    if meta["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{where}: checkpoint format {meta['format']!r}, this code reads {CHECKPOINT_FORMAT}"
        )
    if meta["iteration"] != step:
        raise CheckpointError(f"{where}: metadata says iteration {meta['iteration']!r}, expected {step}")
    return meta


def _check_stored_arrays(where: Path, stored: dict, wanted: dict) -> None:
    """Every array the template needs is in the checkpoint, with the template's shape and dtype."""
    for names, want in wanted.items():
        have = stored.get(names)
        label = ".".join(names)
        if have is None:
            raise CheckpointError(f"{where}: checkpoint lacks {label}")
        if tuple(have.shape) != tuple(want.shape) or np.dtype(have.dtype) != np.dtype(want.dtype):
            raise CheckpointError(
                f"{where}: {label} is {have.dtype}{list(have.shape)} in the checkpoint, "
                f"the config needs {want.dtype}{list(want.shape)}"
            )


def restore_checkpoint(run_dir: Path, step: int, template: Any, meta: dict[str, Any]) -> Any:
    """Restore checkpoint ``step`` (whose ``read_meta`` is ``meta``) into the structure of ``template``
    (a state, or ``jax.eval_shape`` of one); every array is checked against its stored checksum."""
    import orbax.checkpoint as ocp

    where = checkpoint_dir(run_dir) / str(step)
    manager = open_manager(run_dir)
    wanted = _flatten_tree(state_tree(template))
    try:
        with _orbax_call():
            index = manager.item_metadata(step)["state"]
    except Exception as exc:
        raise CheckpointError(f"{where}: unreadable checkpoint ({_one_line(exc)})") from None
    if index is None:  # orbax reads a missing or unparsable state/_METADATA as "no metadata"
        raise CheckpointError(f"{where}: unreadable checkpoint (its array index state/_METADATA is missing)")
    stored = _flatten_tree(dict(getattr(index, "tree", index)))
    _check_stored_arrays(where, stored, wanted)
    sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), state_tree(template)
    )
    try:
        with _orbax_call():  # a truncated file fails many concurrent reads; orbax raises only the first
            restored = manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target))
            ).state
    except Exception as exc:
        raise CheckpointError(
            f"{where}: unreadable checkpoint, truncated or corrupt ({_one_line(exc)})"
        ) from None
    sums = checksums(jax.device_get(restored))
    for label, crc in sums.items():
        if meta["checksums"].get(label) != crc:
            raise CheckpointError(f"{where}: {label} does not match its checksum: the checkpoint is corrupt")
    values = _flatten_tree(restored)
    leaves = [
        values[names] if np.size(leaf) else jnp.zeros(leaf.shape, leaf.dtype)
        for names, leaf in zip(leaf_names(template), jax.tree.leaves(template))
    ]
    return jax.tree.unflatten(jax.tree.structure(template), leaves)
