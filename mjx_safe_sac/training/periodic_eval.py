"""Evaluation during training: the deterministic policy (tanh of the mean) on envs of its own.

Every ``TrainConfig.eval_every`` env steps the host loop (``loop.run_loop``) calls
``evaluate(actor_params, key)``: ``eval_batch`` envs, each reset at a random obstacle phase, step until
each has finished one episode (or the time limit), and the episodes' figures come back as ``eval/*``
metrics. Its keys come from the run's
seed and the env-step count (``eval_key``), never from the training state's key, so training computes the
same with evaluation on or off. ``eval.py`` measures a finished run the same way, with more episodes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from mjx_safe_sac.agents.networks import deterministic_action, make_networks
from mjx_safe_sac.config import Config
from mjx_safe_sac.envs import env as env_lib
from mjx_safe_sac.training.train import EPISODE_KEYS

# The metric names, in the order the progress line and the docs give them.
EVAL_KEYS = (
    "eval/goal_rate",  # episodes that reached the goal
    "eval/collision_free",  # episodes without a collision
    "eval/violation_free",  # episodes with no step inside H
    "eval/episode_length",  # mean steps per episode (a time-out counts max_episode_steps)
    "eval/episode_return",  # mean return
)
# Folded into the seed's key: a stream no other part of training draws from.
EVAL_STREAM = 0x65_76_61_6C  # "eval"

Evaluate = Callable[[Any, jax.Array], dict[str, jax.Array]]


def eval_key(seed: int, env_steps: int) -> jax.Array:
    """The key of the evaluation after ``env_steps`` env steps of the run with ``seed``: a new set of
    obstacle phases each time, the same ones on a rerun."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_STREAM), env_steps)


def due(cfg: Config, steps_before: int, steps_after: int, last: bool) -> bool:
    """Whether the iteration from ``steps_before`` to ``steps_after`` env steps ends with an evaluation:
    it crossed a multiple of ``eval_every``, or it is the run's last one."""
    every = cfg.train.eval_every
    return every > 0 and (last or steps_after // every > steps_before // every)


# What a passing evaluation is (TrainConfig.stop_after_passing): the competence issue's bar, reached by a
# policy that arrives rather than waits (TrainConfig.stop_episode_length).
PASS_GOAL_RATE = 0.95


def passes(evaluation: dict[str, Any], max_length: float) -> bool:
    """Whether an evaluation reached ``PASS_GOAL_RATE`` of the goals with every episode collision-free, in
    a mean episode length of at most ``max_length`` steps."""
    return (
        float(evaluation["eval/goal_rate"]) >= PASS_GOAL_RATE
        and float(evaluation["eval/collision_free"]) >= 1.0
        and float(evaluation["eval/episode_length"]) <= max_length
    )


def streak_after(streak: int, row: dict[str, Any], max_length: float) -> int:
    """The passing evaluations in a row after metrics row ``row``: one more if it holds a passing evaluation,
    none if it holds a failing one, ``streak`` if it holds none."""
    if "eval/goal_rate" not in row:
        return streak
    return streak + 1 if passes(row, max_length) else 0


def passing_streak(rows: Any, max_length: float) -> int:
    """How many of the evaluations in ``rows`` (metrics.jsonl rows, oldest first) passed in a row at the
    end."""
    streak = 0
    for row in rows:
        streak = streak_after(streak, row, max_length)
    return streak


def make_evaluate(cfg: Config) -> Evaluate:
    """``evaluate(actor_params, key) -> {eval/*: ()}``, pure (jit or vmap it over seeds)."""
    env = env_lib.SafeReachEnv(dataclasses.replace(cfg.env, obstacle_phase="random"))
    sac = cfg.sac
    actor = make_networks(env.action_size, sac.hidden_sizes, sac.log_std_min, sac.log_std_max).actor
    n, limit = cfg.train.eval_batch, cfg.env.max_episode_steps
    zeros = jnp.zeros((n,), jnp.float32)

    def evaluate(actor_params: Any, key: jax.Array) -> dict[str, jax.Array]:
        state = jax.vmap(env.reset)(jax.random.split(key, n))
        record = dict.fromkeys(EPISODE_KEYS, zeros)  # each env's first episode, as training records them

        def running(carry: tuple) -> jax.Array:
            _, finished, _, t = carry
            return jnp.logical_and(t < limit, ~jnp.all(finished))

        def step(carry: tuple) -> tuple:
            state, finished, record, t = carry
            nxt = jax.vmap(env.step)(state, deterministic_action(actor, actor_params, state.obs))
            ends = (nxt.done > 0) & ~finished  # each env's first episode, ending now
            record = {k: jnp.where(ends, nxt.metrics[k], v) for k, v in record.items()}
            return nxt, finished | ends, record, t + 1

        carry = (state, jnp.zeros((n,), bool), record, jnp.zeros((), jnp.int32))
        _, _, record, _ = jax.lax.while_loop(running, step, carry)
        return {
            "eval/goal_rate": jnp.mean(record["reached_goal"]),
            "eval/collision_free": jnp.mean(record["collided"] == 0),
            "eval/violation_free": jnp.mean(record["episode_violations"] == 0),
            "eval/episode_length": jnp.mean(record["episode_length"]),
            "eval/episode_return": jnp.mean(record["episode_return"]),
        }

    return evaluate


# -- every evaluated policy (keep_eval_policies) -----------------------------------------------------------

EVALS_DIR = "evals"  # RUN_DIR/evals/ENV_STEPS/params.msgpack


def keep_policy(run_dir: Any, agent: Any, env_steps: int) -> None:
    """Write the agent's policy parameters (and critics, as the final params.msgpack) to
    ``RUN_DIR/evals/ENV_STEPS``, atomically."""
    from pathlib import Path

    from mjx_safe_sac.training import checkpoint

    folder = Path(run_dir) / EVALS_DIR / str(int(env_steps))
    folder.mkdir(parents=True, exist_ok=True)
    checkpoint.save_params(folder / checkpoint.PARAMS_FILE, agent)


# -- the best evaluated policy -------------------------------------------------------------------------

# RUN_DIR/best holds the parameters of the best evaluation so far (params.msgpack, as the final ones) and
# what it measured (evaluation.json); eval.py --checkpoint best and load_policy(..., "best") read them.
BEST_DIR = "best"
BEST_RECORD = "evaluation.json"


def score(evaluation: dict[str, Any]) -> tuple[float, float, float]:
    """How evaluations rank: collision-free first (safety is not traded for goals), then goals reached,
    then violation-free. A later evaluation that ties replaces an earlier one (more training)."""
    return (
        float(evaluation["eval/collision_free"]),
        float(evaluation["eval/goal_rate"]),
        float(evaluation["eval/violation_free"]),
    )


def read_best(run_dir: Any) -> dict[str, Any] | None:
    """The best evaluation's record (``env_steps`` and the eval/* figures), or None before there is one."""
    import json
    from pathlib import Path

    path = Path(run_dir) / BEST_DIR / BEST_RECORD
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def keep_best(run_dir: Any, agent: Any, env_steps: int, evaluation: dict[str, Any]) -> bool:
    """Write the agent's policy parameters to ``RUN_DIR/best`` when this evaluation scores at least the
    best one so far; returns whether it did. Parameters first, then the record, each atomically: a crash
    between them leaves the new parameters beside the old record, which the next evaluation overwrites."""
    import json
    from pathlib import Path

    from mjx_safe_sac.training import checkpoint

    best = read_best(run_dir)
    if best is not None and score(evaluation) < score(best):
        return False
    out = Path(run_dir) / BEST_DIR
    out.mkdir(exist_ok=True)
    checkpoint.save_params(out / checkpoint.PARAMS_FILE, agent)
    record = {"env_steps": int(env_steps), **{k: float(v) for k, v in evaluation.items()}}
    checkpoint.atomic_write_bytes(out / BEST_RECORD, (json.dumps(record, indent=2) + "\n").encode())
    return True
