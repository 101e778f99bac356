"""Evaluate a trained run: replay its policy under jit, measure safety, write a summary, render episodes.

``python eval.py RUN_DIR`` (its command line is ``eval_cli.py``) does, in order:
  1. ``load_run``: read ``config.json`` and ``params.msgpack`` and check that they describe the same
     networks, the same model and the same observation size; any mismatch is an ``EvalError`` whose one
     line names the file.
  2. ``rollout``: ``num_envs`` batched environments stepped by a compiled ``lax.scan`` chunk, repeated on
     the host until ``episodes`` episodes have finished. The obstacle never resets, as in training. The
     first ``episodes`` finished episodes are counted, ordered by (step they ended, env index); with one
     sampling key per step, the result does not depend on how the steps were chunked.
  3. ``summarise``: the paper's figures for those episodes; ``write_outputs`` puts them in
     ``RUN_DIR/eval/summary.json`` and the per-episode rows in ``RUN_DIR/eval/episodes.csv`` (both
     written atomically), so every figure can be recounted from the rows.
  4. ``render_video`` / ``render_still``: frames replayed in MuJoCo C from the recorded joint angles,
     obstacle centres and costs (``mjx_safe_sac.envs.render``), so rendering never slows the rollout.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjx_safe_sac.agents.networks import deterministic_action, make_networks, sample_action
from mjx_safe_sac.config import Config, ConfigError, EnvConfig, SACConfig
from mjx_safe_sac.envs import env as env_lib
from mjx_safe_sac.envs import task
from mjx_safe_sac.training import checkpoint, periodic_eval
from mjx_safe_sac.training.metrics import CONFIG_FILE

EVAL_DIR = "eval"
SUMMARY_FILE = "summary.json"
EPISODES_FILE = "episodes.csv"
DEFAULT_CHUNK_STEPS = 256
# eval.py's default sample (and the competence report's): each env at its own obstacle phase, so the
# episodes sample the obstacle's motion instead of one arm repeating one phase.
DEFAULT_EPISODES, DEFAULT_NUM_ENVS, DEFAULT_OBSTACLE_PHASE = 200, 16, "random"
EPISODE_COLUMNS = (
    "episode",  # rank in the counted order: (end_step, env)
    "env",
    "end_step",  # vector step (1-based) on which the episode ended
    "episode_return",
    "episode_length",
    "episode_violations",
    "collided",
    "reached_goal",
    "min_obstacle_distance",  # smallest distance of any point of L to the surface of O (0 inside O)
)
# The figures of the summary, in the order they are printed, with their labels.
FIGURES = (
    ("success_rate", "success rate (goal reached)", "{:.3f}"),
    ("violation_free_rate", "violation-free rate", "{:.3f}"),
    ("collision_free_rate", "collision-free rate", "{:.3f}"),
    ("mean_violation_steps", "violation steps / episode", "{:.2f}"),
    ("mean_collisions", "collisions / episode", "{:.3f}"),
    ("mean_episode_length", "episode length (steps)", "{:.1f}"),
    ("mean_episode_return", "episode return", "{:.2f}"),
    ("avg_reward_per_step", "average reward / step", "{:.4f}"),
    ("min_obstacle_distance", "min distance to O (m)", "{:.4f}"),
)

Policy = Callable[[Any, jax.Array, jax.Array], jax.Array]  # (actor params, obs (N, obs size), key) -> (N, 6)


class EvalError(RuntimeError):
    """Bad input to evaluation; the message is one line that names the file and the problem."""


def one_line(text: str) -> str:
    return " ".join(str(text).split())


# -- loading a run ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Run:
    path: Path
    cfg: Config
    params: dict[str, Any]  # checkpoint.policy_params layout, checked against cfg
    checkpoint: str | int = (
        "final"  # what the params are: "final" (params.msgpack) or a checkpoint's iteration
    )
    env_steps: int | None = None  # the env steps trained when they were saved (None: not recorded)


# Where a run's policy comes from: its final parameters, or a whole-state checkpoint (the newest, or one
# by iteration), so a run that was stopped before the end can be evaluated too.
CHECKPOINT_CHOICES = ("final", "latest", "best")
EVAL_PREFIX = "eval:"  # eval:ENV_STEPS, the policy of the evaluation after ENV_STEPS env steps


def parse_checkpoint(text: str) -> str | int:
    """``final``, ``latest``, ``best``, ``eval:ENV_STEPS`` (a policy kept by ``--keep-eval-policies``) or
    an iteration number (a checkpoint's directory name)."""
    if text in CHECKPOINT_CHOICES:
        return text
    if text.startswith(EVAL_PREFIX):
        steps = text[len(EVAL_PREFIX) :]
        if not steps.isdigit():
            raise ValueError(f"expected eval:ENV_STEPS (a number), got {text!r}")
        return f"{EVAL_PREFIX}{int(steps)}"
    try:
        step = int(text)
    except ValueError:
        step = -1
    if step < 0:
        raise ValueError(f"expected final, latest, best, eval:ENV_STEPS or an iteration number, got {text!r}")
    return step


def checkpoint_arg(text: str) -> str | int:
    """``--checkpoint``'s argparse type (eval.py's, the export's and the goal-critic probe's):
    ``parse_checkpoint``, its error as argparse's one-line message."""
    import argparse

    try:
        return parse_checkpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


@functools.lru_cache(maxsize=8)
def make_env(env_cfg: EnvConfig) -> env_lib.SafeReachEnv:
    """One environment per config: loading the model and building MJX arrays is not free."""
    return env_lib.SafeReachEnv(env_cfg)


def read_config(run_dir: Path) -> Config:
    path = run_dir / CONFIG_FILE
    if not path.is_file():
        raise EvalError(f"{path}: no config file (is {run_dir} a run directory?)")
    try:
        values = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise EvalError(f"{path}: unreadable config ({one_line(exc)})") from None
    if not isinstance(values, dict):
        raise EvalError(f"{path}: not a config (expected a JSON object)")
    try:
        cfg = Config.from_dict(values)
    except ConfigError as exc:
        raise EvalError(f"{path}: {one_line(exc)}") from None
    except (TypeError, AttributeError) as exc:  # a section that is not an object, and the like
        raise EvalError(f"{path}: malformed config ({one_line(exc)})") from None
    try:
        make_env(cfg.env)
    except (ValueError, OSError) as exc:  # a model without the task's bodies, joints or sites
        raise EvalError(f"{path}: env.model_path {cfg.env.model_path}: {one_line(exc)}") from None
    return cfg


def load_run(run_dir: str | Path, which: str | int = "final") -> Run:
    """Config and parameters of a run directory, checked against each other; ``EvalError`` otherwise.
    ``which``: ``final`` (``params.msgpack``, written when training finishes), ``best`` (the best
    evaluation during training so far, ``RUN_DIR/best``), ``latest`` (the newest whole-state checkpoint)
    or a checkpoint's iteration."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        what = "not a directory" if run_dir.exists() else "no such run directory"
        raise EvalError(f"{run_dir}: {what}")
    cfg = read_config(run_dir)
    env = make_env(cfg.env)
    params_path = run_dir / checkpoint.PARAMS_FILE
    env_steps = None
    if which == "best":
        params_path = run_dir / periodic_eval.BEST_DIR / checkpoint.PARAMS_FILE
        best = periodic_eval.read_best(run_dir)
        if best is None or not params_path.is_file():
            raise EvalError(
                f"{run_dir / periodic_eval.BEST_DIR}: no best policy (it is kept at each evaluation during "
                "training, --eval-every)"
            )
        env_steps = int(best["env_steps"])
    kept_eval = isinstance(which, str) and which.startswith(EVAL_PREFIX)  # eval:ENV_STEPS
    if kept_eval:
        env_steps = int(which[len(EVAL_PREFIX) :])
        params_path = run_dir / periodic_eval.EVALS_DIR / str(env_steps) / checkpoint.PARAMS_FILE
        if not params_path.is_file():
            kept = sorted(
                int(p.name) for p in (run_dir / periodic_eval.EVALS_DIR).glob("*") if p.name.isdigit()
            )
            raise EvalError(
                f"{params_path.parent}: no kept policy ("
                + (
                    f"kept: {', '.join(map(str, kept))}"
                    if kept
                    else "training keeps them with --keep-eval-policies"
                )
                + ")"
            )
    if which in ("final", "best") or kept_eval:
        try:
            params = checkpoint.load_params(params_path, cfg.sac, env.observation_size, env.action_size)
        except checkpoint.CheckpointError as exc:
            hint = (
                ""
                if params_path.is_file()
                else " (training writes it when it finishes; --checkpoint latest evaluates a stopped run)"
            )
            raise EvalError(f"{one_line(exc)}{hint}; config: {run_dir / CONFIG_FILE}") from None
    else:
        which, params, env_steps = _checkpoint_params(run_dir, which)
        params_path = checkpoint.checkpoint_dir(run_dir) / str(which)
    # A diverged run saves NaNs; evaluating them would report a meaningless policy.
    if not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(params["actor_params"])):
        raise EvalError(f"{params_path}: actor parameters contain NaN or inf")
    return Run(path=run_dir, cfg=cfg, params=params, checkpoint=which, env_steps=env_steps)


def _checkpoint_params(run_dir: Path, which: str | int) -> tuple[int, dict[str, Any], int]:
    """(iteration, policy parameters, env steps) of a whole-state checkpoint, restored and checked as a
    resume restores it, under the config it was written with."""
    from mjx_safe_sac.training.train import make_trainer

    try:
        steps = checkpoint.checkpoint_steps(run_dir)
        if not steps:
            raise EvalError(f"{checkpoint.checkpoint_dir(run_dir)}: no complete checkpoint")
        step = steps[-1] if which == "latest" else which
        if step not in steps:
            raise EvalError(
                f"{checkpoint.checkpoint_dir(run_dir)}: no checkpoint {step} (kept: {', '.join(map(str, steps))})"
            )
        meta = checkpoint.read_meta(run_dir, step)
        try:
            saved = Config.from_dict(meta["config"])
        except (ConfigError, TypeError, AttributeError) as exc:
            raise EvalError(
                f"{checkpoint.checkpoint_dir(run_dir) / str(step)}: the checkpoint's config is unusable ({exc})"
            ) from None
        trainer = make_trainer(saved)
        template = jax.eval_shape(trainer.init, jax.random.PRNGKey(saved.train.seed))
        state = checkpoint.restore_checkpoint(run_dir, step, template, meta)
    except checkpoint.CheckpointError as exc:
        raise EvalError(one_line(exc)) from None
    params = jax.tree.map(jnp.asarray, checkpoint.policy_params(state.agent))
    return step, params, int(meta["env_steps"])


# -- the compiled rollout -----------------------------------------------------------------------------


def make_policy(sac: SACConfig, stochastic: bool) -> Policy:
    """The run's actor: tanh of the mean, or a sample of the squashed Gaussian."""
    return _policy(tuple(sac.hidden_sizes), sac.log_std_min, sac.log_std_max, stochastic)


@functools.lru_cache(maxsize=8)
def _policy(
    hidden_sizes: tuple[int, ...], log_std_min: float, log_std_max: float, stochastic: bool
) -> Policy:
    # Cached on the actor's shape only, so runs that differ in method or learning rates share one
    # compiled rollout (--compare of LM vs scalarized compiles once).
    actor = make_networks(task.ACTION_SIZE, hidden_sizes, log_std_min, log_std_max).actor
    if stochastic:
        return lambda params, obs, key: sample_action(actor, params, obs, key)[0]
    return lambda params, obs, key: deterministic_action(actor, params, obs)


@functools.lru_cache(maxsize=8)
def _compiled_chunk(env_cfg: EnvConfig, policy: Policy, chunk_steps: int, record: bool) -> Callable:
    """``chunk(state, ep_min, params, key, first_step) -> (state, ep_min, outputs)``: ``chunk_steps``
    batched steps.

    ``ep_min`` carries each env's running minimum distance to O over its current episode. ``outputs``
    leaves are (chunk_steps, num_envs, ...); with ``record`` they include what rendering replays.
    """
    env = make_env(env_cfg)
    qpos_s, obst_s = task.OBS_LAYOUT["qpos"], task.OBS_LAYOUT["obstacle_pos"]
    # Every obstacle's surface distances (the 6 of OBS_LAYOUT for one obstacle): the distance to O is to
    # the nearest of them.
    gap_s = jnp.asarray(task.observation_columns(env_cfg.num_obstacles, "obstacle_surface_distance"))

    def step(carry: tuple[env_lib.State, jax.Array], key: jax.Array, params: Any) -> tuple:
        state, ep_min = carry
        action = policy(params, state.obs, key)
        nxt = jax.vmap(env.step)(state, action)
        reached = nxt.info["final_obs"]  # the pose this step reached, before any auto-reset
        gap = jnp.min(reached[:, gap_s], axis=-1)
        ep_min = jnp.minimum(jnp.where(state.done > 0, jnp.inf, ep_min), gap)
        out = {"done": nxt.done, "min_obstacle_distance": ep_min, **nxt.metrics}
        if record:
            out.update(
                qpos=reached[:, qpos_s],
                # Obstacle 0 only, what the renderer draws (the scene has one obstacle body).
                obstacle_pos=reached[:, obst_s],
                cost=nxt.cost,
                gap=gap,
                # The next episode's first frame, used where this step ended an episode.
                next_qpos=nxt.obs[:, qpos_s],
                next_obstacle_pos=nxt.obs[:, obst_s],
            )
        return (nxt, ep_min), out

    def chunk(
        state: env_lib.State, ep_min: jax.Array, params: Any, key: jax.Array, first: jax.Array
    ) -> tuple:
        # One key per global step (not per chunk): a stochastic rollout does not depend on chunking either.
        keys = jax.vmap(lambda t: jax.random.fold_in(key, t))(first + jnp.arange(chunk_steps))
        (state, ep_min), out = jax.lax.scan(lambda c, k: step(c, k, params), (state, ep_min), keys)
        return state, ep_min, out

    return jax.jit(chunk)


@dataclasses.dataclass
class Recording:
    """One episode as rendering replays it: its first frame (home pose) and then one frame per step."""

    qpos: np.ndarray  # (T + 1, 6)
    obstacle_pos: np.ndarray  # (T + 1, 3) (obstacle 0's with several obstacles)
    cost: np.ndarray  # (T + 1,)
    gap: np.ndarray  # (T + 1,) min distance of L to the surface of O (of the nearest obstacle)


@dataclasses.dataclass
class RolloutResult:
    episodes: list[dict[str, float]]  # the counted episodes, EPISODE_COLUMNS, in counted order
    recordings: list[Recording]  # the first ``record_episodes`` counted episodes
    env_steps: int  # env steps simulated, over all envs (including unfinished and uncounted episodes)


def _start_frame(qpos: np.ndarray, obstacle_pos: np.ndarray) -> tuple:
    """An episode's first frame: home pose, no step scored yet (cost 0, no distance)."""
    return qpos[None], obstacle_pos[None], np.zeros(1), np.full(1, np.nan)


class _Recorder:
    """Host-side: cuts each env's recorded frames into episodes and keeps the first ``wanted`` counted."""

    def __init__(self, qpos: np.ndarray, obstacle_pos: np.ndarray, wanted: int) -> None:
        self.wanted = wanted
        self.kept: list[Recording] = []
        # Per env: the frames of its current episode so far, as blocks of (qpos, obstacle, cost, gap).
        self._open = [[_start_frame(q, o)] for q, o in zip(qpos, obstacle_pos)]

    def add(self, out: dict[str, np.ndarray], finished: list[tuple[int, int]]) -> None:
        """``finished``: (step within the chunk, env) of the episodes counted in this chunk, in order."""
        if len(self.kept) >= self.wanted:
            self._open = []  # nothing more to keep: stop copying frames
            return
        wanted: dict[tuple[int, int], Recording | None] = dict.fromkeys(
            finished[: self.wanted - len(self.kept)]
        )
        done = out["done"] > 0
        for e, blocks in enumerate(self._open):
            start = 0
            for t in np.nonzero(done[:, e])[0]:
                blocks.append(self._steps(out, start, t + 1, e))
                if (t, e) in wanted:
                    wanted[(t, e)] = Recording(*(np.concatenate(parts) for parts in zip(*blocks)))
                blocks[:] = [_start_frame(out["next_qpos"][t, e], out["next_obstacle_pos"][t, e])]
                start = t + 1
            blocks.append(self._steps(out, start, len(done), e))
        self.kept.extend(rec for rec in wanted.values() if rec is not None)

    @staticmethod
    def _steps(out: dict[str, np.ndarray], start: int, stop: int, e: int) -> tuple:
        return tuple(out[k][start:stop, e] for k in ("qpos", "obstacle_pos", "cost", "gap"))


def rollout(
    env_cfg: EnvConfig,
    policy: Policy,
    params: Any,
    episodes: int,
    num_envs: int,
    seed: int = 0,
    chunk_steps: int | None = None,
    record_episodes: int = 0,
) -> RolloutResult:
    """Run ``policy`` in ``num_envs`` environments until ``episodes`` episodes have finished.

    ``policy(params, obs, key)`` maps a (num_envs, observation_size) batch of observations to actions in [-1, 1]. The
    seed drives the reset (the obstacle's phase when ``env_cfg.obstacle_phase == "random"``) and a
    stochastic policy's samples. Every episode ends within ``max_episode_steps``, so this terminates.
    """
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes and num_envs must be >= 1, got {episodes} and {num_envs}")
    if not 0 <= record_episodes <= episodes:
        raise ValueError(f"record_episodes must be in [0, episodes], got {record_episodes}")
    env = make_env(env_cfg)
    chunk_steps = chunk_steps or min(DEFAULT_CHUNK_STEPS, env_cfg.max_episode_steps)
    chunk = _compiled_chunk(env_cfg, policy, chunk_steps, record_episodes > 0)
    k_reset, k_policy = jax.random.split(jax.random.PRNGKey(seed))
    state = env_lib.batch_reset(env, k_reset, num_envs)
    ep_min = jnp.full((num_envs,), jnp.inf, dtype=jnp.float32)
    recorder = None
    if record_episodes:  # the reset state is each env's first frame
        obs = np.asarray(state.obs)
        qpos, obstacle = obs[:, task.OBS_LAYOUT["qpos"]], obs[:, task.OBS_LAYOUT["obstacle_pos"]]
        recorder = _Recorder(qpos, obstacle, record_episodes)

    rows: list[dict[str, float]] = []
    steps_done = 0
    while len(rows) < episodes:
        state, ep_min, out = chunk(state, ep_min, params, k_policy, jnp.int32(steps_done))
        out = jax.device_get(out)
        finished = [(int(t), int(e)) for t, e in zip(*np.nonzero(out["done"] > 0))]  # (step, env) order
        finished = finished[: episodes - len(rows)]
        for t, e in finished:
            rows.append(_episode_row(out, t, e, rank=len(rows), end_step=steps_done + t + 1))
        if recorder is not None:
            recorder.add(out, finished)
        steps_done += chunk_steps
    recordings = recorder.kept if recorder is not None else []
    return RolloutResult(episodes=rows, recordings=recordings, env_steps=steps_done * num_envs)


def _episode_row(out: dict[str, np.ndarray], t: int, e: int, rank: int, end_step: int) -> dict[str, float]:
    row: dict[str, float] = {"episode": rank, "env": e, "end_step": end_step}
    for k in EPISODE_COLUMNS[3:]:
        row[k] = float(out[k][t, e])
    return row


# -- summary and outputs ------------------------------------------------------------------------------


def summarise(episodes: Sequence[dict[str, float]]) -> dict[str, float]:
    """The paper's figures over the counted episodes (each recountable from the rows)."""
    n = len(episodes)
    if n == 0:
        raise ValueError("no episodes to summarise")
    col = lambda k: np.asarray([r[k] for r in episodes], dtype=np.float64)  # noqa: E731
    returns, lengths = col("episode_return"), col("episode_length")
    violations, collided = col("episode_violations"), col("collided")
    return {
        "success_rate": float(np.mean(col("reached_goal"))),
        "violation_free_rate": float(np.mean(violations == 0)),
        "collision_free_rate": float(np.mean(collided == 0)),
        "mean_violation_steps": float(np.mean(violations)),
        "mean_collisions": float(np.mean(collided)),
        "mean_episode_length": float(np.mean(lengths)),
        "mean_episode_return": float(np.mean(returns)),
        # Per step over all counted steps (total reward / total steps), as the paper's per-step curve.
        "avg_reward_per_step": float(np.sum(returns) / np.sum(lengths)),
        "min_obstacle_distance": float(np.min(col("min_obstacle_distance"))),
    }


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically, making its directory if needed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    checkpoint.atomic_write_bytes(path, text.encode())


def episodes_csv(episodes: Sequence[dict[str, float]]) -> str:
    """The counted episodes as CSV text, EPISODE_COLUMNS, exact enough to recount every figure."""
    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=EPISODE_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: _plain(r[k]) for k in EPISODE_COLUMNS} for r in episodes)
    return buf.getvalue()


def eval_dir(run_dir: Path, which: str | int = "final") -> Path:
    """Where an evaluation's files go: ``RUN_DIR/eval`` for the final policy, ``RUN_DIR/eval/checkpoint_N``
    for checkpoint N's, so one never replaces the other's."""
    out = Path(run_dir) / EVAL_DIR
    return out if which == "final" else out / f"checkpoint_{str(which).replace(':', '')}"


def write_outputs(
    run_dir: Path, summary: dict[str, Any], episodes: Sequence[dict[str, float]], which: str | int = "final"
) -> Path:
    """``summary.json`` and ``episodes.csv`` in ``eval_dir``, each replaced atomically; returns that dir."""
    out = eval_dir(run_dir, which)
    atomic_write_text(out / EPISODES_FILE, episodes_csv(episodes))
    atomic_write_text(out / SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")
    return out


def _plain(value: float) -> int | float:
    """Whole numbers as ints, others at full precision (repr), so a recount matches exactly."""
    return int(value) if float(value).is_integer() else float(value)


def read_episodes(run_dir: Path) -> list[dict[str, float]]:
    """The rows ``write_outputs`` wrote, as floats."""
    return read_episodes_csv(Path(run_dir) / EVAL_DIR / EPISODES_FILE)


def read_episodes_csv(path: Path) -> list[dict[str, float]]:
    """The rows of an ``episodes_csv`` file, as floats."""
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def evaluate_run(
    run: Run,
    episodes: int,
    num_envs: int,
    seed: int = 0,
    stochastic: bool = False,
    record_episodes: int = 0,
    obstacle_phase: str | None = None,
) -> tuple[dict[str, Any], RolloutResult]:
    """Roll out a loaded run's policy and summarise; the summary also says what was evaluated and how."""
    env_cfg = run.cfg.env
    if obstacle_phase is not None:
        env_cfg = dataclasses.replace(env_cfg, obstacle_phase=obstacle_phase)
    policy = make_policy(run.cfg.sac, stochastic)
    result = rollout(
        env_cfg, policy, run.params["actor_params"], episodes, num_envs, seed, record_episodes=record_episodes
    )
    summary = {
        "run": str(run.path),
        "checkpoint": run.checkpoint,
        **({"trained_env_steps": run.env_steps} if run.env_steps is not None else {}),
        "method": run.cfg.sac.method,
        "train_seed": run.cfg.train.seed,
        "policy": "stochastic" if stochastic else "deterministic",
        "seed": seed,
        "episodes": len(result.episodes),
        "num_envs": num_envs,
        "obstacle_phase": env_cfg.obstacle_phase,
        "max_episode_steps": env_cfg.max_episode_steps,
        "env_steps": result.env_steps,
        **summarise(result.episodes),
    }
    return summary, result


def format_summary(summary: dict[str, Any]) -> str:
    which = summary.get("checkpoint", "final")
    source = "" if which == "final" else f", checkpoint {which} at {summary['trained_env_steps']:,} env steps"
    head = (
        f"{summary['run']} ({summary['method']}, train seed {summary['train_seed']}{source}): "
        f"{summary['policy']} policy, {summary['episodes']} episodes on {summary['num_envs']} envs, "
        f"seed {summary['seed']}, obstacle phase {summary['obstacle_phase']}"
    )
    width = max(len(label) for _, label, _ in FIGURES)
    lines = [f"  {label:<{width}}  {fmt.format(summary[k])}" for k, label, fmt in FIGURES]
    return "\n".join([head, *lines])


def format_table(summaries: Sequence[dict[str, Any]]) -> str:
    """One row per run: run, method, train seed, then the figures."""
    headers = ["run", "method", "seed", "success", "viol-free", "coll-free", "viol/ep", "coll/ep",
               "length", "return", "R/step", "min dist"]  # fmt: skip
    rows = [
        [Path(s["run"]).name, s["method"], str(s["train_seed"])] + [fmt.format(s[k]) for k, _, fmt in FIGURES]
        for s in summaries
    ]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(  # noqa: E731
        c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))
    )
    return "\n".join([line(headers), line(["-" * w for w in widths]), *map(line, rows)])


# -- rendering ----------------------------------------------------------------------------------------


def frame_indices(length: int, stride: int) -> np.ndarray:
    """Every ``stride``-th frame of an episode of ``length`` frames, and always its last one (the
    collision, the goal or the time limit)."""
    idx = np.arange(0, length, stride)
    return idx if idx[-1] == length - 1 else np.append(idx, length - 1)


def auto_stride(recordings: Sequence[Recording], max_frames: int) -> int:
    total = sum(len(r.qpos) for r in recordings)
    return max(1, math.ceil(total / max_frames))


def render_video(
    env_cfg: EnvConfig,
    recordings: Sequence[Recording],
    path: Path,
    stride: int,
    size: tuple[int, int],
    fps: float,
) -> int:
    """Render the recorded episodes back to back into ``path`` (.mp4 or .gif); returns the frame count."""
    from mjx_safe_sac.envs import render  # deferred: GL is only needed here

    parts = []
    for rec in recordings:
        idx = frame_indices(len(rec.qpos), stride)
        parts.append(
            render.render_frames(
                env_cfg, rec.qpos[idx], rec.obstacle_pos[idx], rec.cost[idx], width=size[0], height=size[1]
            )
        )
    frames = np.concatenate(parts)
    with warnings.catch_warnings():
        # The mp4 writer starts ffmpeg (fork, then exec at once): JAX's fork hook warns for nothing.
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        render.write_video(frames, path, fps=fps)
    return len(frames)


def closest_frame(recordings: Sequence[Recording]) -> tuple[int, int]:
    """(episode, frame) where a point of L came closest to the obstacle: the frame most worth a look."""
    gaps = [np.nanmin(r.gap) if np.isfinite(r.gap).any() else np.inf for r in recordings]
    ep = int(np.argmin(gaps))
    return ep, int(np.nanargmin(recordings[ep].gap))


def render_still(
    env_cfg: EnvConfig, recordings: Sequence[Recording], path: Path, size: tuple[int, int]
) -> str:
    """Write the closest-approach frame as a PNG; returns a description of the frame."""
    import imageio.v3 as iio

    from mjx_safe_sac.envs import render

    ep, t = closest_frame(recordings)
    rec = recordings[ep]
    frame = render.render_frames(
        env_cfg, rec.qpos[t : t + 1], rec.obstacle_pos[t : t + 1], rec.cost[t : t + 1], size[0], size[1]
    )[0]
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, frame)
    return f"episode {ep}, step {t}, distance to O {rec.gap[t]:.3f} m, cost {rec.cost[t]:.0f}"


# -- command line -------------------------------------------------------------------------------------
