"""What checkpointing costs at the default config: size on disk, time of one save (and one restore), and
the share of training time it takes at the default ``--checkpoint-every``.

    python bench/checkpoint_cost.py            # default config, trains until the 300,000 buffer is full
    python bench/checkpoint_cost.py --fill 0   # the state as it is right after warm-up (buffer mostly 0)

It trains with the real compiled iteration until the replay buffer is full (a full buffer is the largest
checkpoint and the slowest to write), times the learning iterations, then saves the state several times
with the same code ``train.py`` uses (a synchronous orbax save of a host copy, CRC-32 of every array).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import mjx_safe_sac  # noqa: E402, F401  (sets the XLA flags before jax starts)


def disk_usage(path: Path) -> tuple[int, int]:
    """(bytes the files hold, bytes they take on disk per ``du``)."""
    apparent = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    on_disk = int(subprocess.run(["du", "-sk", str(path)], capture_output=True, text=True).stdout.split()[0])
    return apparent, on_disk * 1024


def main() -> None:
    parser = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    parser.add_argument("--fill", type=int, default=1, help="1: train until the buffer is full (default)")
    parser.add_argument("--saves", type=int, default=3, help="saves to time")
    parser.add_argument("--timed-iterations", type=int, default=30, help="learning iterations to time")
    args = parser.parse_args()

    import jax

    from mjx_safe_sac.config import Config
    from mjx_safe_sac.training import checkpoint
    from mjx_safe_sac.training.train import make_trainer

    cfg = Config()
    train_cfg = cfg.train
    trainer = make_trainer(cfg)
    iteration = jax.jit(trainer.iteration, donate_argnums=0)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(train_cfg.seed))
    t0 = time.perf_counter()
    state, metrics, _ = iteration(state)
    jax.block_until_ready(metrics)
    print(f"compile + first iteration: {time.perf_counter() - t0:.1f} s", flush=True)

    # Fill the buffer (or just get past warm-up), then time learning iterations.
    target = (
        train_cfg.buffer_size if args.fill else train_cfg.warmup_steps + train_cfg.env_steps_per_iteration
    )
    while int(state.buffer.size) < target:
        state, metrics, _ = iteration(state)
    times = []
    for _ in range(args.timed_iterations):
        t = time.perf_counter()
        state, metrics, _ = iteration(state)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t)
    it_s = statistics.median(times)
    print(
        f"buffer {int(state.buffer.size):,}/{train_cfg.buffer_size:,} transitions after {int(state.iteration)} "
        f"iterations; one learning iteration ({train_cfg.env_steps_per_iteration} env steps, "
        f"{train_cfg.updates_per_iteration} updates): {it_s * 1e3:.1f} ms (median of {len(times)})",
        flush=True,
    )

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp)
        manager = checkpoint.open_manager(run_dir, keep=args.saves + 1)
        saves = []
        for _ in range(args.saves):
            # A fresh step each time (the iteration counter is the step), as in training.
            state, metrics, _ = iteration(state)
            jax.block_until_ready(metrics)
            t = time.perf_counter()
            step = checkpoint.save_checkpoint(manager, state, cfg.to_dict())
            saves.append(time.perf_counter() - t)
        manager.close()
        apparent, on_disk = disk_usage(checkpoint.checkpoint_dir(run_dir) / str(step))
        template = jax.eval_shape(trainer.init, jax.random.PRNGKey(train_cfg.seed))
        meta = checkpoint.read_meta(run_dir, step)
        t = time.perf_counter()
        restored = checkpoint.restore_checkpoint(run_dir, step, template, meta)
        jax.block_until_ready(restored)
        restore_s = time.perf_counter() - t

    state_bytes = sum(x.nbytes for x in jax.tree.leaves(state))
    save_s = statistics.median(saves)
    train_between = train_cfg.checkpoint_every * it_s
    print(f"training state in memory: {state_bytes / 2**20:.1f} MiB")
    print(f"checkpoint: {apparent / 2**20:.1f} MiB in its files, {on_disk / 2**20:.1f} MiB on disk (du)")
    print(f"one save: {save_s:.2f} s (median of {len(saves)}: {', '.join(f'{s:.2f}' for s in saves)})")
    print(f"one restore: {restore_s:.2f} s")
    print(
        f"overhead at --checkpoint-every {train_cfg.checkpoint_every} ({train_cfg.checkpoint_every * train_cfg.env_steps_per_iteration:,} "
        f"env steps, {train_between:.1f} s of training): {100 * save_s / (train_between + save_s):.1f}% of wall time"
    )


if __name__ == "__main__":
    main()
