"""The Python API: train a run, and load a trained policy to act with.

    import mjx_safe_sac
    from mjx_safe_sac.config import Config, TrainConfig

    run = mjx_safe_sac.train(Config(train=TrainConfig(total_steps=200_000)), out="runs/api")
    policy = mjx_safe_sac.load_policy(run.path)              # or checkpoint="latest" / an iteration
    action = policy(obs)                                     # (..., 51) -> (..., 6), in [-1, 1]

``train`` is ``train.py`` without its command line (the same run directory, the same files); a bad config
is a ``ConfigError`` before anything runs. ``load_policy`` reads what ``eval.py`` reads, with the same
checks.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mjx_safe_sac.config import Config


class TrainingError(RuntimeError):
    """Training stopped with an error (its one-line message was printed); ``code`` is train.py's exit
    code (docs/training.md, "The non-finite guard and exit codes")."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


def train(
    config: Config | None = None, out: str | Path | None = None, tensorboard: bool = True, quiet: bool = False
) -> Any:
    """Train ``config`` (default: the defaults) into ``out`` (default: ``runs/<method>-seed<seed>-<time>``,
    as train.py names it) and return the finished run as ``eval.py`` loads it (``evaluation.evaluate.Run``:
    ``path``, ``cfg``, ``params``)."""
    from mjx_safe_sac import train_cli
    from mjx_safe_sac.evaluation.evaluate import load_run

    cfg = config if config is not None else Config()
    out = Path(
        out or Path("runs") / f"{cfg.sac.method}-seed{cfg.train.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    try:
        train_cli.check_devices(cfg)
        train_cli.prepare_run_dir(out)
        train_cli.run(cfg, out, tensorboard=tensorboard, quiet=quiet)
    except SystemExit as exc:  # train_cli's one-line failure, already printed
        code = exc.code if isinstance(exc.code, int) else 1
        raise TrainingError(f"{out}: training stopped (exit {code}); its message is above", code) from None
    return load_run(out)


def load_policy(
    run_dir: str | Path, checkpoint: str | int = "final", stochastic: bool = False
) -> Callable[..., Any]:
    """The run's policy as a jitted function ``policy(obs, key=None) -> action``: ``obs`` (..., observation
    size: 51 by default) to ``action`` (..., 6) in [-1, 1]; deterministic (tanh of the mean, what eval.py
    measures) unless ``stochastic``, which samples with ``key``. ``checkpoint``: ``final``
    (``params.msgpack``), ``latest`` (the newest whole-state checkpoint: a stopped run too) or a checkpoint's
    iteration. Bad input is an ``evaluation.evaluate.EvalError`` naming the file."""
    import jax
    import jax.numpy as jnp

    from mjx_safe_sac.evaluation.evaluate import load_run, make_policy

    run = load_run(run_dir, checkpoint)
    act = make_policy(run.cfg.sac, stochastic)
    params = run.params["actor_params"]

    @jax.jit
    def apply(obs: jax.Array, key: jax.Array) -> jax.Array:
        flat = obs.reshape((-1, obs.shape[-1]))
        return act(params, flat, key).reshape(obs.shape[:-1] + (-1,))

    def policy(obs: Any, key: jax.Array | None = None) -> jax.Array:
        if stochastic and key is None:
            raise ValueError("a stochastic policy needs a key: policy(obs, key)")
        return apply(jnp.asarray(obs, jnp.float32), jax.random.PRNGKey(0) if key is None else key)

    policy.run = run  # what it was loaded from: path, config, checkpoint, env steps
    return policy
