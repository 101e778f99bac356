"""``python train.py``: train safe SAC on the UR5 task and write a run directory.

The run directory holds ``config.json`` (the resolved config), ``metrics.jsonl`` (one row per iteration),
``episodes.csv`` (one row per finished episode), ``tensorboard/`` and ``params.msgpack`` (final parameters).
Bad input gets a one-line error naming the flag and exit code 2, before anything is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

from mjx_safe_sac.config import (
    LAMBDA_SIGNALS,
    METHODS,
    OBSTACLE_PHASES,
    Config,
    ConfigError,
    EnvConfig,
    SACConfig,
    TrainConfig,
)

CONFIG_FILE = "config.json"

HELP = {
    # train
    "num_envs": "parallel environments (one vmapped batch)",
    "total_steps": "environment steps to train for, over all envs",
    "steps_per_iteration": "vector env steps per compiled iteration",
    "updates_per_step": "gradient updates per vector env step (x steps-per-iteration must be whole)",
    "buffer_size": "replay buffer capacity (transitions)",
    "warmup_steps": "env steps of uniform random actions before the policy acts and learning starts",
    "seed": "PRNG seed (same seed and config: identical run)",
    "log_every": "iterations between progress lines",
    # sac
    "method": f"actor objective: one of {', '.join(METHODS)}",
    "gamma": "discount",
    "alpha": "entropy temperature (fixed)",
    "cost_limit": "cost limit d",
    "lambda_init": "initial Lagrange multiplier (raw, before softplus)",
    "lambda_learning_rate": "Adam learning rate of the multiplier",
    "lambda_weight_decay": "L2 weight decay of the multiplier's Adam",
    "lambda_update_every": "a multiplier step every this many updates",
    "lambda_signal": f"multiplier signal: one of {', '.join(LAMBDA_SIGNALS)} (sampled c - d, or Q_c - d)",
    "lambda_term_scale": "scale of the lambda term in the actor loss (the original LM code used 10)",
    "softplus_beta": "beta of softplus applied to lambda in its loss",
    "learning_rate": "Adam learning rate of actor and critics",
    "tau": "soft target update rate",
    "hidden_sizes": "hidden layer widths of every network",
    "batch_size": "minibatch size",
    "log_std_min": "lower clip of the policy's log std",
    "log_std_max": "upper clip of the policy's log std",
    # env
    "model_path": "MJCF scene of the arm, goal and obstacle",
    "control_dt": "seconds per step (sets qvel = delta / control_dt)",
    "action_scale": "largest joint-angle increment per step (rad)",
    "obstacle_radius": "radius of the obstacle sphere O (m)",
    "hazard_radius": "radius of the hazard shell H (m), > obstacle radius",
    "obstacle_speed": "obstacle speed (m per step)",
    "obstacle_direction": "obstacle direction of travel (x y z)",
    "obstacle_start_offset": "obstacle start relative to the goal (x y z)",
    "obstacle_low": "lower bounds the obstacle centre bounces off (x y z)",
    "obstacle_high": "upper bounds the obstacle centre bounces off (x y z)",
    "obstacle_phase": f"obstacle start: one of {', '.join(OBSTACLE_PHASES)}",
    "goal": "goal point (x y z)",
    "goal_tolerance": "EE distance to the goal that counts as reached (m)",
    "home_qpos": "home joint angles (6)",
    "max_episode_steps": "time limit (a truncation, not a terminal)",
}

SECTIONS = (("train", TrainConfig), ("sac", SACConfig), ("env", EnvConfig))


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


class OneLineParser(argparse.ArgumentParser):
    """argparse, but errors are a single line (no usage block) with exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _add_field(group: argparse._ArgumentGroup, field: dataclasses.Field, default: Any) -> None:
    shown = " ".join(str(v) for v in default) if isinstance(default, tuple) else default
    kwargs: dict[str, Any] = {
        "dest": field.name,
        "default": None,
        "help": f"{HELP[field.name]} (default: {shown})",
    }
    if isinstance(default, tuple):
        kwargs["type"] = type(default[0])
        kwargs["nargs"] = "+" if field.name == "hidden_sizes" else len(default)
        kwargs["metavar"] = {"hidden_sizes": "N", "home_qpos": "Q"}.get(field.name, ("X", "Y", "Z"))
    else:
        kwargs["type"] = type(default)
    group.add_argument(flag(field.name), **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="train.py",
        description="Train safe SAC (scalarized or Lagrangian) on the UR5 moving-obstacle reaching task.",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="run directory (default: runs/METHOD-seedSEED-TIME)"
    )
    parser.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard scalars")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    for section, cls in SECTIONS:
        group = parser.add_argument_group(f"{section} options")
        for field in dataclasses.fields(cls):
            default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
            _add_field(group, field, default)
    return parser


def config_from_args(args: argparse.Namespace) -> Config:
    """Build and validate the config; a ConfigError names the field, which maps back to its flag."""
    parts = {}
    for section, cls in SECTIONS:
        values = {}
        for field in dataclasses.fields(cls):
            value = getattr(args, field.name)
            if value is not None:
                values[field.name] = tuple(value) if isinstance(value, list) else value
        parts[section] = cls(**values)
    return Config(**parts)


def fail(message: str) -> NoReturn:
    print(f"train.py: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def config_error_message(exc: ConfigError) -> str:
    field, _, rest = str(exc).partition(": ")
    return f"{flag(field)}: {rest}" if field in HELP else str(exc)


def prepare_run_dir(out: Path) -> None:
    """Refuse to write into a directory that already holds a run: earlier results are never overwritten."""
    if out.exists() and not out.is_dir():
        fail(f"--out {out}: exists and is not a directory")
    if (out / CONFIG_FILE).exists():
        fail(f"--out {out}: already holds a run (config.json); choose another directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        fail(f"--out {out}: cannot write there ({exc.strerror or exc})")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        fail(config_error_message(exc))
    out = args.out or Path("runs") / f"{cfg.sac.method}-seed{cfg.train.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    prepare_run_dir(out)
    return run(cfg, out, tensorboard=not args.no_tensorboard, quiet=args.quiet)


def run(cfg: Config, out: Path, tensorboard: bool = True, quiet: bool = False) -> int:
    """Train from scratch into ``out`` (which must exist). JAX is imported only here, after validation."""
    import jax
    import numpy as np

    from mjx_safe_sac import checkpoint
    from mjx_safe_sac.metrics import Progress, RunLogger
    from mjx_safe_sac.train import completed_episodes, make_trainer

    checkpoint.atomic_write_bytes(out / CONFIG_FILE, json.dumps(cfg.to_dict(), indent=2).encode())
    tc = cfg.train
    trainer = make_trainer(cfg)
    init = jax.jit(trainer.init)
    # Donating the state lets XLA update the replay buffer in place instead of copying it each iteration.
    iteration = jax.jit(trainer.iteration, donate_argnums=0)

    if not quiet:
        print(
            f"training {cfg.sac.method} on {tc.num_envs} envs for {tc.total_steps:,} env steps "
            f"({tc.num_iterations} iterations of {tc.env_steps_per_iteration} steps and "
            f"{tc.updates_per_iteration} updates); compiling...",
            flush=True,
        )
    state = init(jax.random.PRNGKey(tc.seed))
    logger = RunLogger(out, tensorboard=tensorboard)
    progress = Progress(tc.total_steps)
    try:
        t_last = time.perf_counter()
        for i in range(tc.num_iterations):
            steps_before = int(state.env_steps)
            state, metrics, episodes = iteration(state)
            metrics, episodes = jax.device_get((metrics, episodes))
            now = time.perf_counter()
            dt, t_last = now - t_last, now
            row = dict(metrics)
            row["env_steps_per_s"] = tc.env_steps_per_iteration / dt
            row["updates_per_s"] = (tc.updates_per_iteration / dt) if row["learning"] else 0.0
            row["wall_time"] = dt
            row = logger.log(row, completed_episodes(episodes, steps_before, tc.num_envs))
            if not quiet and ((i + 1) % tc.log_every == 0 or i + 1 == tc.num_iterations):
                progress.line(row, row["env_steps_per_s"], row["updates_per_s"])
        checkpoint.save_params(out / checkpoint.PARAMS_FILE, state.agent)
    finally:
        logger.close()
    if not quiet:
        print(f"done: {out}", flush=True)
    del np
    return 0
