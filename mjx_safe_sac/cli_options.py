"""The config's fields as command-line options, shared by train.py, eval.py and experiments.py.

Every field of ``TrainConfig``, ``SACConfig`` and ``EnvConfig`` is a flag (``num_envs`` is ``--num-envs``)
whose help text is in ``HELP``; a flag not given leaves the field at its base value, so a ConfigError
names a field, which ``config_error_message`` maps back to the flag the user typed. Errors are one line
with exit code 2, and flags must be typed in full.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Collection
from pathlib import Path
from typing import Any, NoReturn

from mjx_safe_sac import protocols
from mjx_safe_sac.config import (
    CONTROLS,
    COST_NOISES,
    ENTROPY_UNITS,
    LAMBDA_CLOCKS,
    LAMBDA_SIGNALS,
    METHODS,
    MULTIPLIER_RULES,
    NETWORK_INITS,
    OBSTACLE_MOTIONS,
    OBSTACLE_PHASES,
    Config,
    ConfigError,
    EnvConfig,
    SACConfig,
    TrainConfig,
)

HELP = {
    # train
    "num_envs": "parallel environments (one vmapped batch)",
    "total_steps": "environment steps to train for, over all envs",
    "steps_per_iteration": "vector env steps per compiled iteration (auto: about 1,024 env steps, 16 vector "
    "steps at 64 envs, 1 from 1,024 envs)",
    "updates_per_step": "gradient updates per vector env step, x steps-per-iteration a whole number (auto: "
    "num-envs / env-steps-per-update)",
    "env_steps_per_update": "one gradient update per this many env steps over all envs, at any env count (the "
    "update-to-data ratio's inverse); --updates-per-step wins when given",
    "early_env_steps": "env steps (over all envs) of an early phase with --early-env-steps-per-update in "
    "place of --env-steps-per-update, e.g. 300000 (0: none)",
    "early_env_steps_per_update": "the early phase's ratio: one update per this many env steps",
    "buffer_size": "replay buffer capacity (transitions)",
    "warmup_steps": "env steps of uniform random actions before the policy acts and learning starts",
    "seed": "PRNG seed (same seed and config: identical run)",
    "devices": "devices to split one run over (data parallel: envs, replay and batch split evenly, gradients "
    "averaged); on CPU, XLA host devices (see README)",
    "log_every": "iterations between progress lines",
    "checkpoint_every": "iterations between whole-state checkpoints (one more is written at the end)",
    "keep_checkpoints": "how many of the newest checkpoints to keep",
    "eval_every": "env steps between evaluations of the deterministic policy during training (and one at the "
    "end), logged as eval/*; 0: off",
    "eval_batch": "envs of each evaluation during training, one episode each at a random obstacle phase",
    # sac
    "method": f"actor objective: one of {', '.join(METHODS)}",
    "gamma": "discount",
    "alpha": "entropy temperature (fixed; under --alpha-auto its starting value)",
    "alpha_auto": "learn the temperature to hold the policy's entropy at --target-entropy (SAC's automatic "
    "temperature)",
    "target_entropy": "--alpha-auto's entropy target, nats of the [-1, 1] action (auto: minus the action "
    "size, -6)",
    "cost_limit": "cost limit d",
    "lambda_init": "initial Lagrange multiplier (raw, before softplus; the paper: -10)",
    "lambda_learning_rate": "Adam learning rate of the multiplier (on the env_steps clock: per env step as in "
    "the one-env original, scaled by num_envs / updates_per_step per multiplier step)",
    "lambda_clock": f"one of {', '.join(LAMBDA_CLOCKS)}. env_steps: the multiplier moves as far per env step at any env count; update: "
    "lambda_learning_rate per multiplier step whatever the env count (the behaviour before 0.2)",
    "lambda_weight_decay": "L2 weight decay of the multiplier's Adam",
    "lambda_update_every": "a multiplier step every this many updates",
    "lambda_signal": f"multiplier signal: one of {', '.join(LAMBDA_SIGNALS)} (sampled c - d, or Q_c - d)",
    "lambda_term_scale": "scale of the lambda term in the actor loss (the original LM code used 10)",
    "lambda_min": "floor the multiplier is clipped to after each step; 0: lambda never rewards cost; none: no "
    "floor (the paper)",
    "multiplier": f"how lambda moves: one of {', '.join(MULTIPLIER_RULES)} (gradient: Adam on its loss, the "
    "paper's; pid: the PID Lagrangian on the batch's cost rate; augmented: the augmented Lagrangian's "
    "multiplier step; see mjx_safe_sac/agents/penalizers.py)",
    "pid_kp": "pid rule: gain on the smoothed error (cost rate - d)",
    "pid_ki": "pid rule: integral gain per lambda step",
    "pid_kd": "pid rule: gain on the rise of the smoothed cost over --pid-delay lambda steps",
    "pid_delay": "pid rule: lambda steps the derivative looks back",
    "pid_smoothing": "pid rule: EMA weight of the P and D terms' inputs, in [0, 1)",
    "pid_lambda_max": "pid rule: lambda's cap",
    "augmented_penalty": "augmented rule: starting penalty c (lambda += c (cost rate - d) per lambda step)",
    "augmented_penalty_growth": "augmented rule: c's factor per lambda step, >= 1",
    "augmented_penalty_max": "augmented rule: c's cap",
    "softplus_beta": "beta of softplus applied to lambda in its loss",
    "learning_rate": "Adam learning rate of actor and critics",
    "tau": "soft target update rate",
    "hidden_sizes": "hidden layer widths of every network",
    "network_init": f"weight initialisation, one of {', '.join(NETWORK_INITS)} (xavier: Xavier-uniform, "
    "the original code; biases start at zero either way)",
    "independent_targets": "true: target networks initialised on their own, then blended at tau (the "
    "original); false: copies of the networks",
    "cost_critic_bound": "true (the default since 0.6): the cost critic's TD target and the Q_c the actor "
    "minimises are clipped to [0, 1/(1-gamma)], the range of a 0/1 cost's value; false: unclipped (the paper)",
    "per_link_lambda": "true: one cost, cost-critic head and lambda per point of L (5 link centres of mass "
    "and the flange; the coupled CMDP), false: one for any point inside H (the paper)",
    "entropy_units": f"what the losses take as log pi, one of {', '.join(ENTROPY_UNITS)} (uniform: relative to "
    "the uniform policy, so the entropy bonus is -alpha KL(pi || uniform), never positive; action: of the "
    "[-1, 1] action, a bonus of up to +alpha 6 log 2 per step, which makes hovering pay; joint: of the joint "
    "increment in radians, the original code's, 6 log(1/action_scale) nats higher; docs/entropy.md)",
    "batch_size": "minibatch size",
    "cost_batch_fraction": "fraction of every batch drawn from the replay's transitions with a cost (found "
    "among --cost-batch-candidates uniform draws); lambda steps on the uniform rest only. 0: uniform "
    "batches (the paper)",
    "obstacle_relabel_fraction": "fraction of every batch given counterfactual obstacle phases, drawn "
    "uniformly from one period of the obstacle's path, with observation, cost and terminal recomputed "
    "(beyond the paper; lambda steps on the other rows; 0: off)",
    "obstacle_relabel_collision_terminal": "whether a relabelled row's collision ends its episode, as the "
    "env's do (false: it counts as cost and the episode goes on)",
    "cost_batch_candidates": "uniform draws per update searched for the cost rows of --cost-batch-fraction",
    "log_std_min": "lower clip of the policy's log std",
    "log_std_max": "upper clip of the policy's log std",
    # env
    "model_path": "MJCF scene of the arm, goal and obstacle (a relative default is inside the package)",
    "control_dt": "seconds per step (kinematic control: sets qvel = delta / control_dt)",
    "control": f"how an action moves the arm: one of {', '.join(CONTROLS)} (kinematic: the paper's joint-angle "
    "increment and forward kinematics; position: UR5 position servos track a target moved by the increment, "
    "through --substeps physics steps with gravity and joint damping)",
    "substeps": "position control: physics steps per control step (timestep control-dt / substeps; >= 8 for "
    "stability at the default gains)",
    "torque_limit": "position control: the servos' torque limits (Nm, 6 joints; UR5's 150 150 150 28 28 28); "
    "they also set the gains, kp = limit / action-scale",
    "action_scale": "largest joint-angle increment per step (rad)",
    "obstacle_radius": "radius of the obstacle sphere O (m)",
    "hazard_radius": "radius of the hazard shell H (m), > obstacle radius",
    "obstacle_speed": "obstacle speed (m per step)",
    "obstacle_direction": "obstacle direction of travel (x y z)",
    "obstacle_start_offset": "obstacle start relative to the goal (x y z)",
    "obstacle_low": "lower bounds the obstacle centre bounces off (x y z)",
    "obstacle_high": "upper bounds the obstacle centre bounces off (x y z)",
    "obstacle_phase": f"obstacle start: one of {', '.join(OBSTACLE_PHASES)}",
    "obstacle_motion": f"obstacle path: one of {', '.join(OBSTACLE_MOTIONS)} (bounce: the paper's line between "
    "the bounds; orbit: a horizontal circle of --orbit-radius around the point --obstacle-start-offset's z above "
    "the goal, at --obstacle-speed; random_bounce: straight legs between the bounds, each env drawing a "
    "direction uniform on the sphere at the start and at every wall hit, turned to point back inside)",
    "orbit_radius": "radius of the orbit motion's circle (m)",
    "num_obstacles": "how many obstacle spheres, each at its own phase of the motion (obstacle k starts k/K of "
    "its period along the path; with --obstacle-phase random each draws its own); the cost and collisions "
    "count every one, and each further obstacle adds 15 numbers to the observation",
    "obstacle_speed_range": "random_bounce only: each leg's speed uniform in [LO, HI] (m per step; unset: "
    "--obstacle-speed)",
    "cost_noise": f"the cost the learner is told: one of {', '.join(COST_NOISES)} (flip: inverted with "
    "probability --cost-flip-prob; distance: each point's distance to the obstacle centre plus Gaussian noise of "
    "std --cost-distance-sigma, against the hazard radius); the metrics count the true cost",
    "cost_flip_prob": "flip noise: probability a step's cost is inverted, in [0, 1]",
    "cost_distance_sigma": "distance noise: std of the noise added to each distance (m)",
    "goal": "goal point (x y z)",
    "goal_tolerance": "EE distance to the goal (or to its shell) that counts as reached (m)",
    "goal_shell_radius": "0: reached within goal-tolerance of the goal; > 0: within goal-tolerance of a "
    "sphere of this radius around it (the original: 0.08 with tolerance 0.03) (m)",
    "home_qpos": "home joint angles (6)",
    "max_episode_steps": "time limit (a truncation, not a terminal)",
}

SECTIONS = (("train", TrainConfig), ("sac", SACConfig), ("env", EnvConfig))
# Fields whose None default is chosen from the others (see TrainConfig).
AUTO_FIELDS = ("steps_per_iteration", "updates_per_step", "target_entropy")
# The flag type of fields whose default is None (automatic or unset); the others are floats.
OPTIONAL_TYPES = {"steps_per_iteration": int}
# Fields whose default is None but whose value is several numbers: how many, and their names.
OPTIONAL_TUPLES = {"obstacle_speed_range": ("LO", "HI")}
# Fields that may be unset (None) although their default is a number: the flag takes "none" for that.
NONE_TEXT = "none"
UNSETTABLE = ("lambda_min",)


def float_or_none(text: str) -> float | str:
    """A number, or "none" (kept as that text until config_from_args sets the field to None)."""
    if text.strip().lower() == NONE_TEXT:
        return NONE_TEXT
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or {NONE_TEXT}, got {text!r}") from None


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def parse_bool(text: str) -> bool:
    value = text.strip().lower()
    if value in ("true", "1", "yes"):
        return True
    if value in ("false", "0", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


class OneLineParser(argparse.ArgumentParser):
    """argparse, but errors are a single line (no usage block) with exit code 2, and no abbreviated
    flags: a typo that is a prefix of a real flag (``--control-d`` for ``--control-dt``) is an error, not
    silently that flag."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_field(group: argparse._ArgumentGroup, field: dataclasses.Field, default: Any) -> None:
    shown = " ".join(str(v) for v in default) if isinstance(default, tuple) else default
    shown = "auto" if default is None and field.name in AUTO_FIELDS else shown
    shown = "unset" if default is None and field.name in OPTIONAL_TUPLES else shown
    kwargs: dict[str, Any] = {
        "dest": field.name,
        "default": None,
        "help": f"{HELP[field.name]} (default: {shown})",
    }
    if isinstance(default, tuple):
        kwargs["type"] = type(default[0])
        kwargs["nargs"] = "+" if field.name == "hidden_sizes" else len(default)
        kwargs["metavar"] = {"hidden_sizes": "N", "home_qpos": "Q", "torque_limit": "NM"}.get(
            field.name, ("X", "Y", "Z")
        )
    elif field.name in OPTIONAL_TUPLES:
        kwargs["type"] = float
        kwargs["metavar"] = OPTIONAL_TUPLES[field.name]
        kwargs["nargs"] = len(OPTIONAL_TUPLES[field.name])
    elif field.name == "control":
        kwargs["choices"] = CONTROLS
    elif field.name == "model_path":
        # A path the user types is relative to where they stand: store it absolute.
        kwargs["type"] = lambda text: str(Path(text).resolve())
    elif isinstance(default, bool):
        kwargs["type"] = parse_bool
        kwargs["metavar"] = "{true,false}"
        kwargs["nargs"], kwargs["const"] = "?", True  # the bare flag means true
    elif field.name in UNSETTABLE:
        kwargs["type"] = float_or_none
    else:
        kwargs["type"] = OPTIONAL_TYPES.get(field.name, float) if default is None else type(default)
    group.add_argument(flag(field.name), **kwargs)


def add_config_options(parser: argparse.ArgumentParser, skip: Collection[str] = (), note: str = "") -> None:
    """One option group per config section (titled "SECTION options" + ``note``), a flag per field but
    those in ``skip``."""
    for section, cls in SECTIONS:
        group = parser.add_argument_group(f"{section} options{note}")
        for field in dataclasses.fields(cls):
            if field.name in skip:
                continue
            default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
            add_field(group, field, default)


def add_protocol_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--protocol",
        choices=protocols.PROTOCOLS,
        default=None,
        help="a named set of settings under the flags given: default, or paper (the original code's: LM "
        "x10, entropy in joint units, its goal region and time limits, no warm-up, 3 x 128 Xavier networks, "
        "lambda on the env-step clock from -10 with no floor, no early phase; see README)",
    )


def config_from_args(args: argparse.Namespace, base: Config | None = None) -> Config:
    """Build and validate the config from ``base`` (default: the defaults, under ``--protocol`` if given)
    and the flags given, which win; a ConfigError names the field, which maps back to its flag. A field
    the parser has no flag for (experiments.py leaves out the ones it sets itself) keeps ``base``'s value."""
    if base is None and getattr(args, "protocol", None):
        method = getattr(args, "method", None) or SACConfig().method
        base = protocols.apply(Config(), args.protocol, method)
    parts = {}
    for section, cls in SECTIONS:
        values = dataclasses.asdict(getattr(base, section)) if base is not None else {}
        for field in dataclasses.fields(cls):
            value = getattr(args, field.name, None)
            if value == NONE_TEXT:
                values[field.name] = None
            elif value is not None:
                values[field.name] = tuple(value) if isinstance(value, list) else value
        parts[section] = cls(**values)
    return Config(**parts)


def config_error_message(exc: ConfigError) -> str:
    field, _, rest = str(exc).partition(": ")
    return f"{flag(field)}: {rest}" if field in HELP else str(exc)
