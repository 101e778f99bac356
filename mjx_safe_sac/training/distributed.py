"""Several processes (hosts) in one training run, with ``jax.distributed``.

Every process runs the same program over one global device mesh (``train.device_mesh`` takes the first
``devices`` of ``jax.devices()``, which then lists every process's devices): each steps the envs and keeps
the replay shards of its own devices, and the update's all-reduces cross processes (on CPU through gloo).
The agent, counters and metrics are replicated, so every process can read them; process 0 alone writes
the run directory (config, logs, checkpoints, params). A checkpoint gathers the sharded state onto every
host first, so process 0 holds all of it; a resume has every process read the checkpoint and keep its
own devices' part. The run directory must be on a file system that every process can read (one machine,
or a shared disk).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


class DistributedError(ValueError):
    """Flags that cannot start or join a multi-process run."""


def check_flags(coordinator: str | None, num_processes: int | None, process_id: int | None) -> bool:
    """Validate the three flags together; True when they ask for a multi-process run."""
    given = [v is not None for v in (coordinator, num_processes, process_id)]
    if not any(given):
        return False
    if not all(given):
        raise DistributedError("--coordinator, --num-processes and --process-id go together: give all three")
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedError(f"--coordinator: expected HOST:PORT, got {coordinator!r}")
    if num_processes < 1:
        raise DistributedError(f"--num-processes: must be >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise DistributedError(f"--process-id: must be in [0, {num_processes}), got {process_id}")
    return True


def initialize(coordinator: str, num_processes: int, process_id: int, timeout_s: int = 120) -> None:
    """Join the run; before any other JAX computation. XLA:CPU has no cross-process collectives of its
    own: gloo provides them (the setting concerns only the CPU backend; a GPU run's collectives are NCCL's)."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator,
        num_processes=num_processes,
        process_id=process_id,
        initialization_timeout=timeout_s,
    )


def is_main_process() -> bool:
    """Process 0 (the only process of a single-process run): the one that writes the run directory."""
    return jax.process_index() == 0


def multi_process() -> bool:
    return jax.process_count() > 1


def host_copy(tree: Any) -> Any:
    """The whole of ``tree`` as numpy arrays on this host: sharded arrays whose shards live on other
    processes are gathered (a collective: every process must call this at the same point)."""
    if not multi_process():
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x: Any) -> Any:
        if not isinstance(x, jax.Array) or x.is_fully_addressable or x.is_fully_replicated:
            return np.asarray(jax.device_get(x))
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree.map(one, tree)


def place(tree: Any, sharding: Any) -> Any:
    """Host arrays (the same on every process) onto their global ``sharding``; each process makes only its
    own devices' shards."""
    if not multi_process():
        return jax.device_put(tree, sharding)

    def one(x: Any, s: jax.sharding.Sharding) -> jax.Array:
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, s, lambda index: x[index])

    # ``sharding`` may be a prefix of ``tree`` (one sharding for a whole subtree), as for device_put.
    is_sharding = lambda x: isinstance(x, jax.sharding.Sharding)  # noqa: E731
    return jax.tree.map(
        lambda s, sub: jax.tree.map(lambda x: one(x, s), sub), sharding, tree, is_leaf=is_sharding
    )
