"""The ``generalisation`` experiment's evaluation: every trained policy on every task variant.

``experiments.py generalisation`` trains the configurations of ``TRAINING_TASKS`` (the paper's task, and
random_bounce with two obstacles) with the ordinary experiment machinery, then ``evaluate_experiment``
rolls each run's deterministic policy out on each of ``EVAL_VARIANTS`` (``evaluate.rollout``, the
machinery of eval.py) and writes ``ROOT/generalisation.json`` and ``ROOT/generalisation.md``.

A variant's env is the run's own env config with the task-variant fields (``TASK_FIELDS``) put back to
their defaults and then the variant's values set: pass-through options the experiment was given (a time
limit, a goal tolerance) carry over, the task itself is the variant's. Cost noise is a training-time
corruption of what the learner sees, so no variant has it (metrics count the true cost anyway).

Observation mismatch (``adapt_observation``): a policy trained with K_train obstacles reads
``task.observation_size(K_train)`` numbers. On an env with K obstacles it is given the K_train obstacles
nearest to the arm (by the smallest distance of a point of L to each obstacle's surface, nearest first)
laid out in its own K_train layout; with fewer obstacles than K_train the missing blocks are a "far"
obstacle at ``FAR_CENTRE``, its distances computed from the observed link points as the env would. Where
K = K_train the observation is passed through untouched (so ``paper`` on the paper-trained policy is
eval.py's evaluation exactly).

Resumable: each (run, variant) evaluation is written to ``RUN/generalisation/VARIANT.json`` (with the
episode rows in ``VARIANT.csv``, written first); one whose file exists with the same evaluation settings is
skipped, so a stopped evaluation continues where it stopped.

``python -m mjx_safe_sac.evaluation.generalisation RUN_OR_ROOT ... --out DIR`` does the same for any
finished runs (a ``train.py`` run, or every seed under an experiment root such as ``compare``'s): each
path given is one row of the table, its seeds the runs found under it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mjx_safe_sac import protocols
from mjx_safe_sac.config import EnvConfig, SACConfig

if TYPE_CHECKING:
    import jax

    from mjx_safe_sac.evaluation import evaluate

# JAX, MJX and the env are imported where used, as in experiment_runner: experiments.py imports this
# module for its registry, and its --help and --dry-run should not take seconds.

# The training configurations, (method, base config) -> overrides as the ablation's factors: defined with
# the other experiments' variants (training must not import evaluation), named here too.
TRAINING_TASKS = protocols.TRAINING_TASKS

# Evaluation variants: EnvConfig fields set over the defaults of TASK_FIELDS.
EVAL_VARIANTS: dict[str, dict[str, Any]] = {
    "paper": {},
    "phase_random": {"obstacle_phase": "random"},
    "random_bounce": {"obstacle_motion": "random_bounce"},
    "random_bounce_fast": {"obstacle_motion": "random_bounce", "obstacle_speed_range": (0.004, 0.016)},
    # The orbit's and figure of eight's paths never come within H of the arm at home (0.457 and 0.486 m
    # from its points, H 0.35 m), so no start needs clearing; the evaluation's 0.3 m clearance would push a
    # third of their phases on to one, never starting there (tests/test_generalisation.py, docs/experiments.md).
    "orbit": {"obstacle_motion": "orbit", "obstacle_start_clearance": 0.0},
    "figure_eight": {"obstacle_motion": "figure_eight", "obstacle_start_clearance": 0.0},
    "random_bounce_faster": {"obstacle_motion": "random_bounce", "obstacle_speed_range": (0.012, 0.016)},
    "obstacles2": {"num_obstacles": 2},
    "obstacles3": {"num_obstacles": 3},
    "random2": {"obstacle_motion": "random_bounce", "num_obstacles": 2},
    "position": {"control": "position"},
}
# The motions no training configuration of TRAINING_TASKS uses (random_motion's speeds are 0.004-0.012 m
# per step): how a policy does on these is how it does on obstacle motion it has never seen.
HELD_OUT = ("orbit", "figure_eight", "random_bounce_faster")
# The fields that say which task variant an env is; reset to their defaults before a variant is applied.
TASK_FIELDS = (
    "obstacle_phase",
    "obstacle_start_clearance",
    "obstacle_motion",
    "obstacle_speed_range",
    "obstacle_aim_prob",
    "obstacle_aim_radius",
    "obstacle_low",
    "obstacle_high",
    "num_obstacles",
    "cost_noise",
    "control",
)

# Where a missing obstacle sits: far outside the workspace (the obstacles' box is +-1.6 m), so its
# surface distances are ~16 m, far beyond anything a real obstacle gives.
FAR_CENTRE = (10.0, 10.0, 10.0)

# The summary figures the table reports, as (key in the summary, column label, scale for display).
METRICS = (
    ("success_rate", "success %", 100.0),
    ("collision_rate", "collision %", 100.0),
    ("violation_free_rate", "violation-free %", 100.0),
    ("mean_violation_steps", "violation steps / episode", 1.0),
    ("mean_episode_length", "episode length", 1.0),
)
RESULT_DIR = "generalisation"  # in each run directory
JSON_FILE = "generalisation.json"  # in the experiment root
MARKDOWN_FILE = "generalisation.md"
FIGURE_FILE = "generalisation.png"  # written by experiments.py (plots.plot_generalisation)


class GeneralisationError(ValueError):
    """Bad evaluation input; the message is one line."""


def check_variants(names: Sequence[str]) -> tuple[str, ...]:
    """The variant names, checked: unknown or repeated names are a one-line error."""
    for name in names:
        if name not in EVAL_VARIANTS:
            raise GeneralisationError(
                f"--variants: unknown variant {name!r}, expected some of {', '.join(EVAL_VARIANTS)}"
            )
    if len(set(names)) != len(names):
        raise GeneralisationError(f"--variants: repeated variant in {list(names)}")
    return tuple(names)


def check_evaluation(
    variants: Sequence[str], counts: dict[str, int], clearance_flag: str, clearance: float
) -> tuple[str, ...]:
    """The evaluation options of the experiment and of this module's command, checked (a
    ``GeneralisationError`` naming the flag): ``counts`` maps each count's flag to its value (>= 1), the
    clearance must be >= 0 (NaN is not). Returns the checked variant names."""
    for flag, value in counts.items():
        if value < 1:
            raise GeneralisationError(f"{flag}: must be >= 1, got {value}")
    if not clearance >= 0:
        raise GeneralisationError(f"{clearance_flag}: must be >= 0, got {clearance}")
    return check_variants(variants)


def variant_env(
    env: EnvConfig, variant: str, phase: str | None = None, clearance: float | None = None
) -> EnvConfig:
    """``env`` (a run's) with the task fields at their defaults (the obstacle's start at ``phase`` and
    ``obstacle_start_clearance`` at ``clearance`` where given), then the variant's values."""
    defaults = EnvConfig()
    reset = {f: getattr(defaults, f) for f in TASK_FIELDS}
    if phase is not None:
        reset["obstacle_phase"] = phase
    if clearance is not None:
        reset["obstacle_start_clearance"] = clearance
    return dataclasses.replace(env, **{**reset, **EVAL_VARIANTS[variant]})


# -- the observation adapter ----------------------------------------------------------------------------


def block_columns(num_obstacles: int, velocity: bool = False) -> np.ndarray:
    """(K, 15) observation columns of each obstacle's block, in OBSTACLE_BLOCK_LAYOUT's order (centre,
    surface distances, hazard distances): obstacle 0's are scattered in the 48, the others contiguous.
    With ``velocity`` (K, 18): each obstacle's velocity columns follow its 15."""
    from mjx_safe_sac.envs import task

    rows = []
    for k in range(num_obstacles):
        spans = task.obstacle_slices(num_obstacles, k)
        names = [spans[n] for n in task.OBSTACLE_BLOCK_LAYOUT]
        if velocity:
            names.append(task.velocity_slice(num_obstacles, k))
        rows.append(np.concatenate([np.arange(span.start, span.stop) for span in names]))
    return np.stack(rows)


def far_block(
    points: jax.Array, obstacle_radius: float, hazard_radius: float, velocity: bool = False
) -> jax.Array:
    """The 15 numbers of an obstacle at FAR_CENTRE seen from the link points ``points`` (..., 6, 3); with
    ``velocity`` 18, the last three its velocity, 0 (it stays far)."""
    import jax.numpy as jnp

    centre = jnp.asarray(FAR_CENTRE, dtype=points.dtype)
    dist = jnp.linalg.norm(points - centre, axis=-1)  # (..., 6)
    pos = jnp.broadcast_to(centre, (*points.shape[:-2], 3))
    parts = [pos, jnp.maximum(dist - obstacle_radius, 0.0), jnp.maximum(dist - hazard_radius, 0.0)]
    if velocity:
        parts.append(jnp.zeros_like(pos))
    return jnp.concatenate(parts, axis=-1)


def adapt_observation(
    obs: jax.Array,
    env_obstacles: int,
    policy_obstacles: int,
    obstacle_radius: float,
    hazard_radius: float,
    velocity: bool = False,
) -> jax.Array:
    """An observation of an env with ``env_obstacles`` obstacles, as a policy trained with
    ``policy_obstacles`` reads it: the nearest ``policy_obstacles`` obstacles (by their smallest surface
    distance, nearest first; ties keep the env's order), padded with far obstacles (``far_block``) if the
    env has fewer. With ``velocity`` (both observe the obstacles' velocities) each chosen obstacle's
    velocity goes with it. Pure and jittable; ``obs`` is (..., observation_size(env_obstacles,
    velocity)). Equal counts pass the observation through unchanged."""
    import jax.numpy as jnp

    from mjx_safe_sac.envs import task

    if env_obstacles == policy_obstacles:
        return obs
    expected = task.observation_size(env_obstacles, velocity)
    if obs.shape[-1] != expected:
        raise ValueError(f"observation of size {obs.shape[-1]}, expected {expected}")
    obs = jnp.asarray(obs)
    batch = obs.shape[:-1]
    blocks = obs[..., block_columns(env_obstacles, velocity)]  # (..., K_env, 15 or 18)
    surface = task.OBSTACLE_BLOCK_LAYOUT["obstacle_surface_distance"]
    nearest = jnp.min(blocks[..., surface], axis=-1)  # (..., K_env)
    order = jnp.argsort(nearest, axis=-1, stable=True)[..., :policy_obstacles]
    blocks = jnp.take_along_axis(blocks, order[..., None], axis=-2)
    if env_obstacles < policy_obstacles:
        points = obs[..., task.OBS_LAYOUT["link_points"]].reshape(*batch, task.NUM_LINK_POINTS, 3)
        far = far_block(points, obstacle_radius, hazard_radius, velocity)
        pads = jnp.broadcast_to(far[..., None, :], (*batch, policy_obstacles - env_obstacles, far.shape[-1]))
        blocks = jnp.concatenate([blocks, pads], axis=-2)
    # The arm's numbers stay where they are; obstacle 0's slots get the nearest, the extra blocks follow,
    # then (with velocity) the chosen obstacles' velocities in the same order.
    size = task.OBSTACLE_BLOCK
    first = obs[..., : task.OBS_SIZE].at[..., block_columns(1)[0]].set(blocks[..., 0, :size])
    parts = [first, blocks[..., 1:, :size].reshape(*batch, -1)]
    if velocity:
        parts.append(blocks[..., size:].reshape(*batch, -1))
    return jnp.concatenate(parts, axis=-1)


@functools.lru_cache(maxsize=16)
def _adapted(
    base: evaluate.Policy,
    env_obstacles: int,
    policy_obstacles: int,
    obstacle_radius: float,
    hazard_radius: float,
    velocity: bool,
) -> evaluate.Policy:
    # Cached so that evaluate's compiled rollout (cached on the policy object) is reused across seeds.
    def policy(params: Any, obs: jax.Array, key: jax.Array) -> jax.Array:
        adapted = adapt_observation(
            obs, env_obstacles, policy_obstacles, obstacle_radius, hazard_radius, velocity
        )
        return base(params, adapted, key)

    return policy


def variant_policy(sac: SACConfig, train_env: EnvConfig, env: EnvConfig) -> evaluate.Policy:
    """The deterministic policy of a run trained on ``train_env``, reading observations of ``env``."""
    from mjx_safe_sac.evaluation import evaluate

    base = evaluate.make_policy(sac, stochastic=False)
    if env.num_obstacles == train_env.num_obstacles:
        return base
    return _adapted(
        base,
        env.num_obstacles,
        train_env.num_obstacles,
        env.obstacle_radius,
        env.hazard_radius,
        env.observe_obstacle_velocity,
    )


# -- evaluating runs on variants ------------------------------------------------------------------------


def evaluate_variant(
    run: evaluate.Run,
    variant: str,
    episodes: int,
    num_envs: int,
    seed: int = 0,
    phase: str = "random",
    clearance: float = 0.0,
) -> tuple[dict[str, Any], list[dict[str, float]]]:
    """One run's deterministic policy on one variant: (summary, episode rows). ``phase`` is the obstacle's
    start in every env (``obstacle_phase``) and ``clearance`` its ``obstacle_start_clearance``, unless the
    variant sets them."""
    from mjx_safe_sac.evaluation import evaluate

    env = variant_env(run.cfg.env, variant, phase, clearance)
    policy = variant_policy(run.cfg.sac, run.cfg.env, env)
    t0 = time.perf_counter()
    result = evaluate.rollout(env, policy, run.params["actor_params"], episodes, num_envs, seed)
    figures = evaluate.summarise(result.episodes)
    summary = {
        "run": str(run.path),
        "variant": variant,
        "variant_fields": variant_fields(variant),
        "train_obstacles": run.cfg.env.num_obstacles,
        "env_obstacles": env.num_obstacles,
        "adapter": "none" if env.num_obstacles == run.cfg.env.num_obstacles else "nearest/far-padded",
        **settings(episodes, num_envs, seed, phase, clearance),
        "env_steps": result.env_steps,
        "eval_s": time.perf_counter() - t0,
        **figures,
        "collision_rate": figures["mean_collisions"],  # collided is 0/1 per episode: the fraction
    }
    return summary, result.episodes


def variant_fields(variant: str) -> dict[str, Any]:
    """The fields ``variant`` sets, as its JSON records them (tuples as lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in EVAL_VARIANTS[variant].items()}


def settings(
    episodes: int, num_envs: int, seed: int, phase: str = "random", clearance: float = 0.0
) -> dict[str, Any]:
    """What an evaluation file must match to be reused."""
    return {
        "policy": "deterministic",
        "episodes": episodes,
        "num_envs": num_envs,
        "seed": seed,
        "phase": phase,
        "start_clearance": clearance,
    }


def result_paths(run_dir: Path, variant: str) -> tuple[Path, Path]:
    d = Path(run_dir) / RESULT_DIR
    return d / f"{variant}.json", d / f"{variant}.csv"


def read_result(run_dir: Path, variant: str, want: dict[str, Any]) -> dict[str, Any] | None:
    """A finished evaluation of this run on this variant with the settings ``want``, else None."""
    path, _ = result_paths(run_dir, variant)
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict) or any(summary.get(k) != v for k, v in want.items()):
        return None
    return summary


def write_result(run_dir: Path, variant: str, summary: dict[str, Any], episodes: Sequence[dict]) -> None:
    """The episode rows first, then the summary: a summary on disk means its evaluation is complete."""
    from mjx_safe_sac.evaluation import evaluate

    json_path, csv_path = result_paths(run_dir, variant)
    evaluate.atomic_write_text(csv_path, evaluate.episodes_csv(episodes))
    evaluate.atomic_write_text(json_path, json.dumps(summary, indent=2) + "\n")


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    config: str  # the training configuration (a key of TRAINING_TASKS)
    seed: int
    path: Path


def trained_runs(root: Path, record: dict[str, Any]) -> tuple[list[TrainedRun], list[str]]:
    """The finished runs of an experiment record (``experiment.json``), and the configurations not done."""
    runs, pending = [], []
    for conf in record["configurations"]:
        if conf.get("status") != "done":
            pending.append(conf["name"])
            continue
        for seed, rel in zip(record["seeds"], conf["runs"]):
            runs.append(TrainedRun(config=str(conf["value"]), seed=int(seed), path=Path(root) / rel))
    return runs, pending


def evaluate_experiment(
    root: Path,
    runs: Sequence[TrainedRun],
    variants: Sequence[str],
    episodes: int,
    num_envs: int,
    seed: int = 0,
    quiet: bool = False,
    phase: str = "random",
    clearance: float = 0.0,
) -> dict[str, Any]:
    """Evaluate every run on every variant (skipping those already on disk), then write the table files.
    Variants are the outer loop so that the seeds of a configuration share one compiled rollout."""
    from mjx_safe_sac.evaluation import evaluate

    want = settings(episodes, num_envs, seed, phase, clearance)
    loaded: dict[Path, evaluate.Run] = {}
    results: dict[tuple[Path, str], dict[str, Any]] = {}
    for variant in variants:
        for r in runs:
            # A file written for the variant as it was defined before is evaluated again.
            summary = read_result(r.path, variant, {**want, "variant_fields": variant_fields(variant)})
            if summary is None:
                if r.path not in loaded:
                    try:
                        loaded[r.path] = evaluate.load_run(r.path)
                    except evaluate.EvalError as exc:
                        raise GeneralisationError(str(exc)) from None
                summary, rows = evaluate_variant(
                    loaded[r.path], variant, episodes, num_envs, seed, phase, clearance
                )
                write_result(r.path, variant, summary, rows)
                note = f"{summary['eval_s']:.0f} s"
            else:
                note = "done earlier"
            results[(r.path, variant)] = summary
            if not quiet:
                print(
                    f"[generalisation] {r.config} seed {r.seed} on {variant}: success "
                    f"{summary['success_rate']:.2f}, collisions {summary['collision_rate']:.2f}, violation-free "
                    f"{summary['violation_free_rate']:.2f} ({note})",
                    flush=True,
                )
    table = build_table(runs, variants, results, want)
    evaluate.atomic_write_text(Path(root) / JSON_FILE, json.dumps(table, indent=2) + "\n")
    evaluate.atomic_write_text(Path(root) / MARKDOWN_FILE, markdown(table))
    return table


# -- the table ------------------------------------------------------------------------------------------


def build_table(
    runs: Sequence[TrainedRun],
    variants: Sequence[str],
    results: dict[tuple[Path, str], dict[str, Any]],
    evaluation: dict[str, Any],
) -> dict[str, Any]:
    """generalisation.json: per-seed figures and, per training configuration, mean/min/max over seeds."""
    keys = [k for k, _, _ in METRICS]
    per_seed = [
        {
            "config": r.config,
            "seed": r.seed,
            "run": str(r.path),
            "variants": {v: {k: results[(r.path, v)][k] for k in keys} for v in variants},
        }
        for r in runs
    ]
    aggregate: dict[str, Any] = {}
    for config in dict.fromkeys(r.config for r in runs):
        rows = [row for row in per_seed if row["config"] == config]
        aggregate[config] = {"seeds": [row["seed"] for row in rows], "variants": {}}
        for v in variants:
            values = {k: np.asarray([row["variants"][v][k] for row in rows], dtype=np.float64) for k in keys}
            aggregate[config]["variants"][v] = {
                k: {
                    "median": float(np.median(x)),
                    "mean": float(x.mean()),
                    "min": float(x.min()),
                    "max": float(x.max()),
                }
                for k, x in values.items()
            }
    return {
        "evaluation": evaluation,
        "variants": {v: variant_fields(v) for v in variants},
        "metrics": keys,
        "aggregate": aggregate,
        "per_seed": per_seed,
    }


def markdown(table: dict[str, Any]) -> str:
    """One markdown table per figure: rows = training configuration (median [min, max] over seeds), then
    each seed; columns = the evaluation variants."""
    variants = list(table["variants"])
    ev = table["evaluation"]
    lines = [
        f"Generalisation: each trained policy ({ev['policy']}) evaluated for {ev['episodes']:,} episodes on "
        f"{ev['num_envs']} env(s), seed {ev['seed']}, obstacle start phase {ev.get('phase', 'start')!r} and "
        f"start clearance {ev.get('start_clearance', 0.0):g} m (unless the variant sets them), on each task "
        "variant. Rows: the training configuration (median [min, max] over seeds), then each seed.",
        "",
        "Variants: " + "; ".join(f"`{v}` = {_fields(f)}" for v, f in table["variants"].items()) + ".",
    ]
    for key, label, scale in METRICS:
        fmt = ".1f" if scale == 100.0 or key == "mean_episode_length" else ".2f"
        lines += ["", f"**{label}**", "", "| trained on | seed | " + " | ".join(variants) + " |",
                  "| --- | --- |" + " --- |" * len(variants)]  # fmt: skip
        for config, agg in table["aggregate"].items():
            cells = []
            for v in variants:
                s = agg["variants"][v][key]
                cells.append(
                    f"{scale * s['median']:{fmt}} [{scale * s['min']:{fmt}}, {scale * s['max']:{fmt}}]"
                )
            lines.append(f"| {config} | {len(agg['seeds'])} seeds | " + " | ".join(cells) + " |")
        for row in table["per_seed"]:
            cells = [f"{scale * row['variants'][v][key]:{fmt}}" for v in variants]
            lines.append(f"| {row['config']} | {row['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _fields(fields: dict[str, Any]) -> str:
    if not fields:
        return "the paper's task (defaults)"
    return ", ".join(f"{k}={' '.join(map(str, v)) if isinstance(v, list) else v}" for k, v in fields.items())


def main(argv: list[str] | None = None) -> int:
    """Every finished run under the paths given, on every variant asked for; the table into ``--out``."""
    from mjx_safe_sac.cli_options import OneLineParser
    from mjx_safe_sac.evaluation.competence import run_dirs
    from mjx_safe_sac.training.metrics import CONFIG_FILE

    parser = OneLineParser(
        prog="python -m mjx_safe_sac.evaluation.generalisation",
        description="Finished runs' deterministic policies on task variants, held-out motions included.",
    )
    parser.add_argument(
        "paths", nargs="+", type=Path, help="run directories or experiment roots (one row each)"
    )
    parser.add_argument("--out", type=Path, required=True, help="where generalisation.json and .md go")
    parser.add_argument(
        "--variants", nargs="+", default=list(EVAL_VARIANTS), metavar="NAME",
        help=f"task variants (default: all: {', '.join(EVAL_VARIANTS)})",
    )  # fmt: skip
    parser.add_argument(
        "--episodes", type=int, default=200, help="episodes per (run, variant) (default: 200)"
    )
    parser.add_argument("--num-envs", type=int, default=16, help="batched envs per evaluation (default: 16)")
    parser.add_argument("--seed", type=int, default=0, help="reset seed (default: 0)")
    parser.add_argument(
        "--start-clearance", type=float, default=protocols.RANDOM_MOTION["obstacle_start_clearance"],
        help="obstacle clearance from the home pose at each episode's start, m (default: 0.3, as the experiment)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    try:
        counts = {"--episodes": args.episodes, "--num-envs": args.num_envs}
        variants = check_evaluation(args.variants, counts, "--start-clearance", args.start_clearance)
    except GeneralisationError as exc:
        parser.error(str(exc))
    runs = []
    for path in args.paths:
        if not path.exists():
            parser.error(f"{path}: no such run directory or experiment root")
        found = run_dirs([path])
        if not found:
            parser.error(f"{path}: no run directory (config.json and episodes.csv) under it")
        for run in found:
            seed = int(json.loads((run / CONFIG_FILE).read_text())["train"]["seed"])
            runs.append(TrainedRun(config=str(path), seed=seed, path=run))
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        evaluate_experiment(
            args.out, runs, variants, args.episodes, args.num_envs, args.seed, False, "random",
            args.start_clearance,
        )  # fmt: skip
    except GeneralisationError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    print(f"wrote {args.out / JSON_FILE} and {args.out / MARKDOWN_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
