"""Experiments as data: each experiment a list of configurations times seeds (``EXPERIMENTS``), expanded
into a ``Plan`` of run directories (``expand``) that ``experiment_runner.run_plan`` trains.
``python -m mjx_safe_sac.experiments`` (``experiments.py``) is the command line over it."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mjx_safe_sac import protocols
from mjx_safe_sac.config import METHODS, Config, ConfigError
from mjx_safe_sac.training.metrics import CONFIG_FILE, EXPERIMENT_FILE


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A named sweep over one config field (of ``section``), optionally crossed with the methods."""

    name: str
    description: str
    field: str  # the field that differs between configurations
    values: tuple[Any, ...]
    values_flag: str  # the option that overrides ``values``
    value_type: type
    paper_episodes: int  # episodes per run in the paper (or the minimum): the default stop
    section: str = "sac"  # the config section ``field`` is in
    per_method: bool = False  # run every value for each of ``--methods`` (default: both)
    # Named sets of overrides instead of one field's values: each value is a name, and its function gives
    # the fields it sets for (method, base config), or None where it does not apply to that method.
    variants: dict[str, Any] | None = None
    # Env fields the configurations set themselves: no pass-through flag, so a flag cannot blur them.
    fixed_fields: frozenset[str] = frozenset()
    evaluates: bool = False  # evaluate the trained runs afterwards (generalisation)

    def group_name(self, method: str, value: Any) -> str:
        if self.field == "method":
            return str(value)
        if self.variants is not None:
            return f"{method}-{value}"
        short = {"alpha": "alpha", "cost_limit": "d", "num_envs": "envs"}[self.field]
        return f"{method}-{short}{value:g}"


EXPERIMENTS = {
    e.name: e
    for e in (
        Experiment(
            "compare",
            "Both methods under identical hyperparameters (paper Figs. 2-4).",
            "method",
            METHODS,
            "methods",
            str,
            10_000,
        ),
        Experiment(
            "alpha_sweep",
            "Entropy temperature alpha (paper Table 2; the paper ran 6,000 episodes per seed).",
            "alpha",
            (0.05, 0.1, 0.2, 0.3, 0.4),
            "alphas",
            float,
            6_000,
        ),
        Experiment(
            "cost_limit_sweep",
            "Cost limit d (paper Fig. 5).",
            "cost_limit",
            (0.1, 0.01, 0.001, 0.0001),
            "cost_limits",
            float,
            10_000,
        ),
        Experiment(
            "safe_scaling",
            "Both methods at several env counts: training-time safety and wall-clock as envs rise.",
            "num_envs",
            (16, 64, 256, 1024, 4096),
            "env_counts",
            int,
            5_000,
            section="train",
            per_method=True,
        ),
        Experiment(
            "ablation",
            "Both methods, from the defaults to the paper protocol one factor at a time, and all together.",
            "factor",
            tuple(protocols.ABLATION_FACTORS),
            "factors",
            str,
            3_000,
            section="",
            per_method=True,
            variants=protocols.ABLATION_FACTORS,
        ),
        Experiment(
            "entropy",
            "The entropy bonus's forms: relative to the uniform policy (the default), in action units, in "
            "joint units (the paper's code), and SAC's learnt temperature (docs/entropy.md).",
            "entropy",
            tuple(protocols.ENTROPY_VARIANTS),
            "forms",
            str,
            10_000,
            section="",
            per_method=True,
            variants=protocols.ENTROPY_VARIANTS,
        ),
        Experiment(
            "multipliers",
            "The multiplier rules (gradient, PID, augmented Lagrangian) under one actor objective (--method).",
            "multiplier",
            tuple(protocols.MULTIPLIER_VARIANTS),
            "rules",
            str,
            10_000,
            section="",
            variants=protocols.MULTIPLIER_VARIANTS,
        ),
        Experiment(
            "per_link",
            "One Lagrange multiplier for the arm against one per point of L (the paper's future work).",
            "per_link_lambda",
            tuple(protocols.LAMBDA_FORMS),
            "forms",
            str,
            10_000,
            section="",
            variants=protocols.LAMBDA_FORMS,
        ),
        Experiment(
            "generalisation",
            "Train on the paper's task and on random obstacle motion (random_motion), then evaluate every "
            "trained policy on every task variant, held-out motions included.",
            "task",
            protocols.DEFAULT_TRAINING_TASKS,
            "train_tasks",
            str,
            10_000,
            section="",
            variants=protocols.TRAINING_TASKS,
            fixed_fields=frozenset(
                {
                    "obstacle_motion",
                    "num_obstacles",
                    "obstacle_speed_range",
                    "obstacle_aim_prob",
                    "obstacle_aim_radius",
                    "obstacle_phase",
                    "obstacle_start_clearance",
                    "observe_obstacle_velocity",
                    "obstacle_low",
                    "obstacle_high",
                }
            ),
            evaluates=True,
        ),
    )
}

# Options the experiment sets itself, so they are not passed through to the config; train.py's whole-state
# checkpoint options, which experiments do not use (each run saves its final params.msgpack); and --devices:
# experiments spread the seeds over the devices instead of splitting one run.
# The stop on passing evaluations: a configuration's seeds run to --episodes (their figures count over
# those), as one program.
OWN_FIELDS = {
    "seed",
    "total_steps",
    "checkpoint_every",
    "keep_checkpoints",
    "devices",
    "stop_after_passing",
    "stop_episode_length",
}
# The experiments' evaluations: their records, from before train.py's finer default, were taken at this.
EXPERIMENT_EVAL_EVERY = 100_000


@dataclasses.dataclass(frozen=True)
class Group:
    """One configuration: all its seeds train together as one compiled program."""

    name: str
    value: Any
    config: Config  # train.seed and train.total_steps as the plan sets them; the seed is the first one
    seeds: tuple[int, ...]

    def seed_config(self, seed: int, total_steps: int | None = None) -> Config:
        train = dataclasses.replace(
            self.config.train, seed=seed, total_steps=total_steps or self.config.train.total_steps
        )
        return dataclasses.replace(self.config, train=train)

    def run_dir(self, root: Path, seed: int) -> Path:
        return root / self.name / f"seed{seed}"


@dataclasses.dataclass(frozen=True)
class Plan:
    experiment: Experiment
    root: Path
    groups: tuple[Group, ...]
    episodes: int | None  # each seed stops once it has finished this many episodes
    total_steps: int  # env steps per seed at most (the largest configuration's cap)

    def run_dirs(self) -> list[Path]:
        return [g.run_dir(self.root, s) for g in self.groups for s in g.seeds]


class PlanError(ValueError):
    """Bad experiment input; the message starts with the option it is about."""


# -- expansion ------------------------------------------------------------------------------------------


def episodes_step_bound(episodes: int, num_envs: int, max_episode_steps: int) -> int:
    """Env steps per seed after which ``episodes`` episodes have certainly finished: every env ends an
    episode at least every ``max_episode_steps`` steps (the time limit)."""
    return math.ceil(episodes / num_envs) * max_episode_steps * num_envs


def expand(
    experiment: Experiment,
    base: Config,
    root: Path,
    seeds: Sequence[int],
    values: Sequence[Any] | None = None,
    episodes: int | None = None,
    total_steps: int | None = None,
    methods: Sequence[str] | None = None,
    base_for_method: Callable[[str], Config] | None = None,
) -> Plan:
    """The runs of an experiment. ``base`` carries every option but the swept field, seed and stop;
    ``methods`` (default: both) applies to experiments that run every value for each method;
    ``base_for_method``, if given, gives each method's base instead (a protocol's per-method settings)."""
    values = tuple(values) if values else experiment.values
    if len(set(values)) != len(values):
        raise PlanError(f"--{experiment.values_flag.replace('_', '-')}: repeated value in {list(values)}")
    if episodes is None and total_steps is None:
        episodes = experiment.paper_episodes
    methods = tuple(methods) if methods else METHODS
    if len(set(methods)) != len(methods):
        raise PlanError(f"--methods: repeated method in {list(methods)}")
    groups = []
    for method in methods if experiment.per_method else (base.sac.method,):
        for value in values:
            try:
                run_method = value if experiment.field == "method" else method
                own_base = base_for_method(run_method) if base_for_method else base
                if experiment.variants is not None:
                    changes = experiment.variants[value](run_method, own_base)
                    if changes is None:  # the factor does not apply to this method
                        continue
                    cfg = protocols.apply_overrides(own_base, changes)
                else:
                    part = dataclasses.replace(
                        getattr(own_base, experiment.section), **{experiment.field: value}
                    )
                    cfg = dataclasses.replace(own_base, **{experiment.section: part})
                cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, method=run_method))
                # Each configuration's cap: its own env count decides how long N episodes can take.
                cap = total_steps or episodes_step_bound(
                    episodes, cfg.train.num_envs, cfg.env.max_episode_steps
                )
                train = dataclasses.replace(cfg.train, seed=seeds[0], total_steps=cap, stop_after_passing=0)
                cfg = dataclasses.replace(cfg, train=train)
            except ConfigError as exc:
                _, _, rest = str(exc).partition(": ")
                raise PlanError(f"--{experiment.values_flag.replace('_', '-')}: {value!r}: {rest}") from None
            name = experiment.group_name(run_method, value)
            groups.append(Group(name=name, value=value, config=cfg, seeds=tuple(seeds)))
    cap = max(g.config.train.total_steps for g in groups)
    return Plan(experiment, Path(root), tuple(groups), episodes, cap)


def parse_seeds(text: Sequence[str]) -> tuple[int, ...]:
    """``--seeds 5`` is seeds 0-4; ``--seeds 0 3 7`` or ``--seeds 0,3,7`` is that list; ``--seeds 7,`` is
    seed 7 alone."""
    items = [p for t in text for p in t.split(",")]
    listed = len(items) > 1 or any("," in t for t in text)
    items = [p for p in items if p.strip()]
    try:
        numbers = [int(p) for p in items]
    except ValueError:
        raise PlanError(f"--seeds: expected integers, got {' '.join(text)!r}") from None
    if not numbers:
        raise PlanError("--seeds: no seed given")
    if not listed:
        if numbers[0] < 1:
            raise PlanError(f"--seeds: a seed count must be >= 1, got {numbers[0]}")
        return tuple(range(numbers[0]))
    if any(n < 0 for n in numbers):
        raise PlanError(f"--seeds: seeds must be >= 0, got {numbers}")
    if len(set(numbers)) != len(numbers):
        raise PlanError(f"--seeds: repeated seed in {numbers}")
    return tuple(numbers)


def check_root(plan: Plan) -> None:
    """Refuse to overwrite an experiment or a run, or to start where nothing can be written."""
    root = plan.root
    if root.exists() and not root.is_dir():
        raise PlanError(f"--out {root}: exists and is not a directory")
    if (root / EXPERIMENT_FILE).exists():
        raise PlanError(f"--out {root}: already holds an experiment ({EXPERIMENT_FILE}); choose another")
    for run_dir in plan.run_dirs():
        if (run_dir / CONFIG_FILE).exists():
            raise PlanError(f"--out {root}: {run_dir} already holds a run ({CONFIG_FILE})")
    existing = root
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise PlanError(f"--out {root}: cannot write under {existing}")


def describe(plan: Plan) -> str:
    """The expansion, as --dry-run prints it."""
    train_cfg = plan.groups[0].config.train
    stop = f"{plan.episodes:,} episodes per seed, at most " if plan.episodes else ""
    lines = [
        f"experiment {plan.experiment.name}: {len(plan.groups)} configurations x {len(plan.groups[0].seeds)} "
        f"seeds = {len(plan.run_dirs())} runs under {plan.root}",
        f"stop: {stop}{plan.total_steps:,} env steps per seed ({train_cfg.num_iterations:,} iterations of "
        f"{train_cfg.env_steps_per_iteration} env steps and {train_cfg.updates_per_iteration} updates, {train_cfg.num_envs} envs)"
        if not plan.experiment.per_method
        else f"stop: {stop}the env steps shown per configuration",
    ]
    for g in plan.groups:
        extra = f", {g.config.train.total_steps:,} env steps at most" if plan.experiment.per_method else ""
        lines.append(
            f"  {g.name}: {plan.experiment.field}={g.value!r}, seeds {list(g.seeds)} (one program){extra}"
        )
        lines += [f"    {g.run_dir(plan.root, s)}" for s in g.seeds]
    return "\n".join(lines)
