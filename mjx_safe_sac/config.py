"""Configuration: every number of the task and the learner, with the paper's values as defaults.

All range checks live here (``validate``), so a bad value fails before anything is compiled or written.
Configs are frozen dataclasses: hashable, so a compiled function can close over them.
"""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction
from pathlib import Path
from typing import Any

# The models ship inside the package (``mjx_safe_sac/models`` links to the project's ``models/`` in a
# checkout and is a real folder in a wheel), so they are found wherever the package is installed.
PACKAGE_DIR = Path(__file__).resolve().parent
MODEL_DIR = PACKAGE_DIR / "models" / "ur5"
SCENE_XML = MODEL_DIR / "scene.xml"
# Stored relative to the package, so a run directory's config.json works from any checkout or install.
DEFAULT_MODEL = "models/ur5/scene.xml"

# "start": every env at the paper's start; "random": a random phase per env.
OBSTACLE_PHASES = ("start", "random")
# "bounce": a straight line reflected off the bounds (the paper's); "orbit": a horizontal circle of
# orbit_radius around the point obstacle_start_offset[2] above the goal, at obstacle_speed; "random_bounce":
# straight lines between the bounds, each with a direction drawn uniformly on the unit sphere (at the start
# and at every wall hit, then turned to point back inside) and a speed from obstacle_speed_range;
# "figure_eight": two circles of orbit_radius touching at the orbit's centre, at obstacle_speed.
OBSTACLE_MOTIONS = ("bounce", "orbit", "random_bounce", "figure_eight")
# What the learner is told the cost is (the metrics always count the true cost): "none", the true indicator;
# "flip", the indicator inverted with probability cost_flip_prob each step; "distance", the indicator of a
# noisy distance (each point's distance to the obstacle centre plus N(0, cost_distance_sigma^2)) < hazard_radius.
COST_NOISES = ("none", "flip", "distance")
# How an action moves the arm (mjx_safe_sac/envs/actuation.py): "kinematic", qpos <- wrap(qpos + delta) and forward
# kinematics (the paper's); "position", per-joint position servos track a target moved by delta, through
# `substeps` physics steps with gravity, joint damping and UR5's torque limits.
CONTROLS = ("kinematic", "position")
# UR5 (CB3) joint torque limits, Nm: 150 for the size-3 base, shoulder and elbow joints, 28 for the size-1
# wrists (UR's technical specifications; ROS ur_description config/ur5/joint_limits.yaml has the same).
UR5_TORQUE_LIMIT = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)

# Joint angles whose end-effector (UR tool flange) is at (-0.513, 0.626, 0.237) m, where the paper's home
# pose put it: solved once with damped least-squares IK on models/ur5 (elbow up, tool pointing down).
HOME_QPOS = (-1.01957215, -0.74457471, 0.92140712, -1.86004667, -1.57065991, 0.0)
HOME_EE = (-0.513, 0.626, 0.237)
GOAL = (-0.110, -0.595, 0.298)


# An automatic iteration (steps_per_iteration None) is about this many env steps (16 vector steps at 64 envs).
ITERATION_ENV_STEPS = 1024
# ... and at most this many times longer, where the update ratio needs it for a whole number of updates.
MAX_AUTO_ITERATION_FACTOR = 64


class ConfigError(ValueError):
    """A configuration value is out of range; the message names the field."""


def field(default: Any, help: str) -> Any:
    """A config field: its default and its explanation, which is also its flag's ``--help`` text
    (``metadata["help"]``, read by cli_options), written beside it as CleanRL and tyro do."""
    return dataclasses.field(default=default, metadata={"help": help})


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"{name}: {msg}")


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_number(obj: Any, name: str, *, positive: bool = False, nonneg: bool = False) -> float:
    value = getattr(obj, name)
    _check(_finite(value), name, f"must be a finite number, got {value!r}")
    if positive:
        _check(value > 0, name, f"must be > 0, got {value!r}")
    if nonneg:
        _check(value >= 0, name, f"must be >= 0, got {value!r}")
    return value


def _check_int(obj: Any, name: str, minimum: int) -> int:
    value = getattr(obj, name)
    _check(isinstance(value, int) and not isinstance(value, bool), name, f"must be an integer, got {value!r}")
    _check(value >= minimum, name, f"must be >= {minimum}, got {value!r}")
    return value


def _check_vector(obj: Any, name: str, size: int) -> tuple[float, ...]:
    value = getattr(obj, name)
    _check(
        isinstance(value, (tuple, list)) and len(value) == size and all(_finite(v) for v in value),
        name,
        f"must be {size} finite numbers, got {value!r}",
    )
    return tuple(float(v) for v in value)


def _check_choice(obj: Any, name: str, choices: tuple[str, ...], what: str) -> None:
    value = getattr(obj, name)
    _check(value in choices, name, f"unknown {what} {value!r}, expected one of {choices}")


def _check_bool(obj: Any, name: str) -> None:
    value = getattr(obj, name)
    _check(isinstance(value, bool), name, f"must be true or false, got {value!r}")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The task of SPEC section 1. Distances in metres, angles in radians, one step = one control period."""

    model_path: str = field(
        DEFAULT_MODEL, "MJCF scene of the arm, goal and obstacle (a relative default is inside the package)"
    )
    # The paper gives no control period.
    control_dt: float = field(0.025, "seconds per step (kinematic control: sets qvel = delta / control_dt)")
    control: str = field(
        "kinematic",
        f"how an action moves the arm: one of {', '.join(CONTROLS)} (kinematic: the paper's joint-angle "
        "increment and forward kinematics; position: UR5 position servos track a target moved by the "
        "increment, through --substeps physics steps with gravity and joint damping)",
    )
    substeps: int = field(
        10,
        "position control: physics steps per control step (timestep control-dt / substeps; >= 8 for "
        "stability at the default gains)",
    )
    # The gains are computed in actuation.position_gains.
    torque_limit: tuple[float, ...] = field(
        UR5_TORQUE_LIMIT,
        "position control: the servos' torque limits (Nm, 6 joints; UR5's 150 150 150 28 28 28); they also "
        "set the gains, kp = limit / action-scale",
    )
    action_scale: float = field(0.0698132, "largest joint-angle increment per step (rad)")  # 4 degrees
    obstacle_radius: float = field(0.2, "radius of the obstacle sphere O (m)")
    hazard_radius: float = field(0.35, "radius of the hazard shell H (m), > obstacle radius")  # centred on O
    obstacle_speed: float = field(0.008, "obstacle speed (m per step)")
    obstacle_direction: tuple[float, float, float] = field(
        (1.0, 0.0, 0.0), "obstacle direction of travel (x y z)"
    )
    obstacle_start_offset: tuple[float, float, float] = field(
        (0.0, 0.0, 0.2), "obstacle start relative to the goal (x y z)"
    )
    obstacle_low: tuple[float, float, float] = field(
        (-1.6, -1.6, 0.0), "lower bounds the obstacle centre bounces off (x y z)"
    )
    obstacle_high: tuple[float, float, float] = field(
        (1.6, 1.6, 1.6), "upper bounds the obstacle centre bounces off (x y z)"
    )
    obstacle_phase: str = field("start", f"obstacle start: one of {', '.join(OBSTACLE_PHASES)}")
    # A random phase, or an obstacle still at the arm when an episode ends there, can put it on the home
    # pose: the next episode would open with a collision no policy can avoid.
    obstacle_start_clearance: float = field(
        0.0,
        "at every episode's start (the first reset, and each auto-reset of the arm), move each obstacle on "
        "along its path until its centre is at least hazard-radius + this from every point of L at the home "
        "pose (at most one period more; m; 0: off)",
    )
    obstacle_motion: str = field(
        "bounce",
        f"obstacle path: one of {', '.join(OBSTACLE_MOTIONS)} (bounce: the paper's line between the bounds; "
        "orbit: a horizontal circle of --orbit-radius around the point --obstacle-start-offset's z above the "
        "goal, at --obstacle-speed; random_bounce: straight legs between the bounds, each env drawing a "
        "direction uniform on the sphere at the start and at every wall hit, turned to point back inside; "
        "figure_eight: two horizontal circles of --orbit-radius touching at the orbit's centre, at "
        "--obstacle-speed)",
    )
    # The orbit's period is 2 pi orbit_radius / obstacle_speed steps, figure_eight's twice that.
    orbit_radius: float = field(0.3, "radius of the orbit motion's circle, and of figure_eight's two (m)")
    # 1 is the paper's task, with its state and 48-number observation; the phases: task.phase_offsets.
    num_obstacles: int = field(
        1,
        "how many obstacle spheres, each at its own phase of the motion (obstacle k starts k/K of its period "
        "along the path; with --obstacle-phase random each draws its own); the cost and collisions count "
        "every one, and each further obstacle adds 15 numbers to the observation",
    )
    # An extension (the paper's observation has the obstacle's position and distances only). Where the
    # obstacle goes next is not in one frame of those, on the paper's back-and-forth line too (the same
    # position going either way); without it the deterministic policy stalls near the goal now and then
    # during training (docs/results/obstacle_velocity). --protocol paper turns it off.
    observe_obstacle_velocity: bool = field(
        True,
        "append each obstacle's velocity (m/s, 3 numbers per obstacle) to the end of the observation: an "
        "extension, not the paper's observation (false: the paper's 48 numbers)",
    )
    obstacle_speed_range: tuple[float, float] | None = field(
        None, "random_bounce only: each leg's speed uniform in [LO, HI] (m per step; unset: --obstacle-speed)"
    )
    # An extension for the generalisation experiment: the orbit's and figure of eight's paths keep the
    # obstacle near the goal, where arriving takes a timed entry; uniform legs in the 3.2 m box rarely pass
    # there (docs/results/generalisation_aim).
    obstacle_aim_prob: float = field(
        0.0,
        "random_bounce only: the probability that a leg drawn at a wall hit heads for a random point within "
        "--obstacle-aim-radius of the goal instead of a uniform direction, in [0, 1] (0: uniform legs)",
    )
    obstacle_aim_radius: float = field(
        0.45,
        "random_bounce with --obstacle-aim-prob: the radius of the ball around the goal an aimed leg heads for (m)",
    )
    cost_noise: str = field(
        "none",
        f"the cost the learner is told: one of {', '.join(COST_NOISES)} (flip: inverted with probability "
        "--cost-flip-prob; distance: each point's distance to the obstacle centre plus Gaussian noise of std "
        "--cost-distance-sigma, against the hazard radius); the metrics count the true cost",
    )
    cost_flip_prob: float = field(0.05, "flip noise: probability a step's cost is inverted, in [0, 1]")
    cost_distance_sigma: float = field(0.02, "distance noise: std of the noise added to each distance (m)")
    goal: tuple[float, float, float] = field(GOAL, "goal point (x y z)")
    goal_tolerance: float = field(
        0.05, "EE distance to the goal (or to its shell) that counts as reached (m)"
    )
    # The original code's goal is a mesh of that radius, reached at ~0.11 m coming in.
    goal_shell_radius: float = field(
        0.0,
        "0: reached within goal-tolerance of the goal; > 0: within goal-tolerance of a sphere of this radius "
        "around it (the original: 0.08 with tolerance 0.03) (m)",
    )
    # Beyond the paper (Eq. 6 is -distance only). Near the goal the critic cannot tell an action that
    # arrives from one that waits a step, so the mean action may wait there; a bonus on arrival makes each
    # step of delay cost B (1 - gamma) more. B = 50 did not stop the waits and cost scalarized safety, so
    # it is off (docs/results/goal_critic).
    goal_bonus: float = field(
        0.0, "reward added on the step that reaches the goal (0: the paper's reward, -distance only)"
    )
    home_qpos: tuple[float, ...] = field(HOME_QPOS, "home joint angles (6)")
    max_episode_steps: int = field(3000, "time limit (a truncation, not a terminal)")

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        _check(Path(self.model_file).is_file(), "model_path", f"no such file: {self.model_file}")
        _check_number(self, "control_dt", positive=True)
        _check_choice(self, "control", CONTROLS, "control")
        _check_int(self, "substeps", 1)
        limits = _check_vector(self, "torque_limit", 6)
        _check(all(t > 0 for t in limits), "torque_limit", f"must all be > 0, got {limits}")
        _check_number(self, "action_scale", positive=True)
        _check_number(self, "obstacle_radius", positive=True)
        _check_number(self, "hazard_radius", positive=True)
        _check(
            self.hazard_radius > self.obstacle_radius,
            "hazard_radius",
            f"must be larger than obstacle_radius ({self.hazard_radius} <= {self.obstacle_radius})",
        )
        _check_number(self, "obstacle_speed", nonneg=True)
        direction = _check_vector(self, "obstacle_direction", 3)
        _check(any(v != 0 for v in direction), "obstacle_direction", "must not be the zero vector")
        _check_vector(self, "obstacle_start_offset", 3)
        low = _check_vector(self, "obstacle_low", 3)
        high = _check_vector(self, "obstacle_high", 3)
        _check(all(lo < hi for lo, hi in zip(low, high)), "obstacle_high", f"must exceed obstacle_low {low}")
        start = tuple(g + o for g, o in zip(self.goal, self.obstacle_start_offset))
        _check(
            all(lo <= s <= hi for lo, s, hi in zip(low, start, high)),
            "obstacle_start_offset",
            f"puts the obstacle start {start} outside its bounds",
        )
        _check_choice(self, "obstacle_phase", OBSTACLE_PHASES, "phase mode")
        _check_number(self, "obstacle_start_clearance", nonneg=True)
        _check_choice(self, "obstacle_motion", OBSTACLE_MOTIONS, "motion")
        _check_number(self, "orbit_radius", positive=True)
        _check_int(self, "num_obstacles", 1)
        _check_bool(self, "observe_obstacle_velocity")
        if self.obstacle_motion in ("orbit", "figure_eight"):
            _check(
                self.obstacle_speed > 0,
                "obstacle_speed",
                f"must be > 0 for the {self.obstacle_motion} motion",
            )
        if self.obstacle_speed_range is not None:
            lo, hi = _check_vector(self, "obstacle_speed_range", 2)
            _check(lo >= 0, "obstacle_speed_range", f"must be >= 0, got {lo:g} {hi:g}")
            _check(lo <= hi, "obstacle_speed_range", f"LO must not exceed HI, got {lo:g} {hi:g}")
            _check(
                self.obstacle_motion == "random_bounce",
                "obstacle_speed_range",
                f"applies only to the random_bounce motion, not {self.obstacle_motion!r}",
            )
        aim = _check_number(self, "obstacle_aim_prob")
        _check(0 <= aim <= 1, "obstacle_aim_prob", f"must be in [0, 1], got {aim!r}")
        _check_number(self, "obstacle_aim_radius", nonneg=True)
        if aim > 0:
            _check(
                self.obstacle_motion == "random_bounce",
                "obstacle_aim_prob",
                f"applies only to the random_bounce motion, not {self.obstacle_motion!r}",
            )
        _check_choice(self, "cost_noise", COST_NOISES, "cost noise")
        p = _check_number(self, "cost_flip_prob")
        _check(0 <= p <= 1, "cost_flip_prob", f"must be in [0, 1], got {p!r}")
        _check_number(self, "cost_distance_sigma", nonneg=True)
        _check_vector(self, "goal", 3)
        _check_number(self, "goal_tolerance", positive=True)
        _check_number(self, "goal_shell_radius", nonneg=True)
        _check_number(self, "goal_bonus", nonneg=True)
        _check_vector(self, "home_qpos", 6)
        _check_int(self, "max_episode_steps", 1)

    @property
    def model_file(self) -> str:
        """The model's file: ``model_path`` itself if absolute, else under the package's directory (where
        ``models/ur5/`` is shipped)."""
        path = Path(self.model_path)
        return str(path if path.is_absolute() else PACKAGE_DIR / path)

    @property
    def physics_dt(self) -> float:
        """The physics timestep under position control: ``control_dt / substeps``."""
        return self.control_dt / self.substeps

    @property
    def obstacle_start(self) -> tuple[float, float, float]:
        if self.obstacle_motion == "orbit":  # on the circle, in the +x direction from its centre
            x, y, z = self.orbit_centre
            return (x + self.orbit_radius, y, z)
        if self.obstacle_motion == "figure_eight":  # at the crossing
            return self.orbit_centre
        return tuple(g + o for g, o in zip(self.goal, self.obstacle_start_offset))

    @property
    def orbit_centre(self) -> tuple[float, float, float]:
        return (self.goal[0], self.goal[1], self.goal[2] + self.obstacle_start_offset[2])

    @property
    def orbit_angle_per_step(self) -> float:
        return self.obstacle_speed / self.orbit_radius

    @property
    def obstacle_speed_bounds(self) -> tuple[float, float]:
        """The random_bounce speeds' interval: ``obstacle_speed_range``, or ``obstacle_speed`` alone."""
        if self.obstacle_speed_range is None:
            return (self.obstacle_speed, self.obstacle_speed)
        lo, hi = self.obstacle_speed_range
        return (float(lo), float(hi))

    @property
    def obstacle_velocity(self) -> tuple[float, float, float]:
        norm = math.sqrt(sum(v * v for v in self.obstacle_direction))
        return tuple(self.obstacle_speed * v / norm for v in self.obstacle_direction)


def _from_json_fields(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """A config.json section as ``cls``'s keyword arguments: an unknown field is an error, and every list
    is a tuple again (JSON wrote the tuple fields as lists)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ConfigError(f"{sorted(unknown)[0]}: unknown field for {cls.__name__}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}


# The actor objective: "scalarized", the paper's (Eq. 10); "lagrangian", the LM baseline.
METHODS = ("scalarized", "lagrangian")
# Each method's default --lambda-window. LM, whose λ Q_c is on every row, waited for hundreds of steps at the
# λ of 140-180 that the whole replay's lagging cost rate holds it at; the newest 65,536 transitions (1,024 env
# steps of each of 64 envs) let λ fall once the policy is safe: stable in 5 of 5 seeds (the whole replay: 3),
# every final policy collision-free. Scalarized with that window was less safe than with the whole replay
# (docs/results/obstacle_velocity, "LM with λ on the newest transitions").
LAMBDA_WINDOWS = {"scalarized": 0, "lagrangian": 65_536}
# What lambda steps on: "cost", the sampled c - d (the published code); "qc", Q_c(s, a) - d (the
# paper's text).
LAMBDA_SIGNALS = ("cost", "qc")
SCALARIZED_PENALTIES = ("hazard", "all")
# "env_steps": lambda's learning rate is per env step of the one-env original (see
# Config.lambda_learning_rate_per_step); "update": per lambda step, whatever the env count (before 0.2).
LAMBDA_CLOCKS = ("env_steps", "update")
# What the losses take as log pi (docs/entropy.md): "uniform", log pi of the [-1, 1] action minus the
# uniform policy's log-density (log pi + action_size * log 2), so the entropy bonus -alpha E[log pi - log u]
# is minus alpha times the KL divergence from uniform and never positive; "action", log pi of the [-1, 1]
# action (a per-step bonus of up to +alpha * 6 log 2, which makes hovering near the goal worth more than
# arriving); "joint", of the joint increment it is scaled to (the original code's units: log pi -
# action_size * log(action_scale), ~15.97 nats more at the default scale, a per-step penalty).
ENTROPY_UNITS = ("uniform", "action", "joint")
# How lambda moves (mjx_safe_sac/agents/penalizers.py): "gradient", Adam on its loss (the paper); "pid", the PID
# Lagrangian on the batch's cost rate; "augmented", the augmented Lagrangian's multiplier step.
MULTIPLIER_RULES = ("gradient", "pid", "augmented")
# "default": flax's lecun-normal weights; "xavier": Xavier-uniform weights (the original code). Zero biases.
NETWORK_INITS = ("default", "xavier")
# The points of L (task.LINK_BODIES and the flange), one cost and one lambda each under per_link_lambda;
# task.py uses this count too.
NUM_LINK_POINTS = 6


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """The learner of SPEC section 2 (paper Table 1 values where the paper and its code agree)."""

    method: str = field("scalarized", f"actor objective: one of {', '.join(METHODS)}")
    gamma: float = field(0.99, "discount")  # Table 1 says 0.99999, the published code 0.99
    alpha: float = field(0.05, "entropy temperature (fixed; under --alpha-auto its starting value)")
    # Brax and SB3 learn alpha by default.
    alpha_auto: bool = field(
        False,
        "learn the temperature to hold the policy's entropy at --target-entropy (SAC's automatic "
        "temperature)",
    )
    target_entropy: float | None = field(
        None, "--alpha-auto's entropy target, nats of the [-1, 1] action (auto: minus the action size, -6)"
    )
    # Less exploration noise narrowed the margin the final policy keeps to H, but collided more while the
    # learner was new (docs/results/generalisation_aim), hence a lower alpha after the early phase only. It did
    # not teach the orbit's entry and collided more (docs/results/generalisation_late_alpha): off by default.
    late_alpha: float | None = field(
        None,
        "the entropy temperature once the early phase ends (--early-env-steps); the early phase keeps "
        "alpha; unset: alpha throughout",
    )
    cost_limit: float = field(0.001, "cost limit d")
    # lambda starts where it settles in every run measured (100-300), not at the paper's -10, and never
    # goes below 0, where minimising lambda * Q_c rewards cost (0.5; README, "A safe start").
    lambda_init: float = field(100.0, "initial Lagrange multiplier (raw, before softplus; the paper: -10)")
    lambda_learning_rate: float = field(
        0.001,
        "Adam learning rate of the multiplier (on the env_steps clock: per env step as in the one-env "
        "original, scaled by num_envs / updates_per_step per multiplier step)",
    )
    lambda_clock: str = field(
        "env_steps",
        f"one of {', '.join(LAMBDA_CLOCKS)}. env_steps: the multiplier moves as far per env step at any env "
        "count; update: lambda_learning_rate per multiplier step whatever the env count (the behaviour "
        "before 0.2)",
    )
    # Added to the gradient, as torch's Adam(weight_decay=...).
    lambda_weight_decay: float = field(1e-5, "L2 weight decay of the multiplier's Adam")
    lambda_update_every: int = field(2, "a multiplier step every this many updates")
    lambda_signal: str = field(
        "cost", f"multiplier signal: one of {', '.join(LAMBDA_SIGNALS)} (sampled c - d, or Q_c - d)"
    )
    # The replay holds the last 300,000 env steps, so a uniform batch's cost rate is that of policies up to
    # 300k env steps old: lambda goes on rising after the policy is safe and falls long after it is not.
    # None: the method's (LAMBDA_WINDOWS says why).
    lambda_window: int | None = field(
        None,
        "lambda steps on a batch drawn from the last N transitions written to the replay (the newest "
        "policy's cost rate) instead of the whole replay; 0: the whole replay (the paper); auto: the "
        f"method's ({', '.join(f'{m} {w}' for m, w in LAMBDA_WINDOWS.items())})",
    )
    lambda_term_scale: float = field(
        1.0, "scale of the lambda term in the actor loss (the original LM code used 10)"
    )
    # Eq. 10 puts lambda Q_c only on the rows whose transition entered H; "all" adds it to the safe rows
    # too, so an action that heads for H pays before it gets there (beyond the paper; docs/learner.md).
    scalarized_penalty: str = field(
        "hazard",
        f"scalarized only: the rows whose actor loss carries lambda Q_c, one of "
        f"{', '.join(SCALARIZED_PENALTIES)}. hazard: those with c = 1 (paper Eq. 10); all: every row, the "
        "reward term still dropped where c = 1",
    )
    lambda_min: float | None = field(
        0.0,
        "floor the multiplier is clipped to after each step; 0: lambda never rewards cost; none: no floor "
        "(the paper)",
    )
    multiplier: str = field(
        "gradient",
        f"how lambda moves: one of {', '.join(MULTIPLIER_RULES)} (gradient: Adam on its loss, the paper's; "
        "pid: the PID Lagrangian on the batch's cost rate; augmented: the augmented Lagrangian's multiplier "
        "step; see mjx_safe_sac/agents/penalizers.py)",
    )
    pid_kp: float = field(10.0, "pid rule: gain on the smoothed error (cost rate - d)")
    pid_ki: float = field(1.0, "pid rule: integral gain per lambda step")
    pid_kd: float = field(
        0.0, "pid rule: gain on the rise of the smoothed cost over --pid-delay lambda steps"
    )
    pid_delay: int = field(10, "pid rule: lambda steps the derivative looks back")
    pid_smoothing: float = field(0.95, "pid rule: EMA weight of the P and D terms' inputs, in [0, 1)")
    pid_lambda_max: float = field(1000.0, "pid rule: lambda's cap")
    # With kp = kd = 0 the rule is projected gradient ascent on lambda, and a start here is a safe start as
    # lambda_init is for the gradient rule (docs/results/multiplier_integral).
    pid_integral_init: float = field(
        0.0, "pid rule: the integral's (and so lambda's) starting value, >= 0 (0: lambda starts at 0)"
    )
    augmented_penalty: float = field(
        1.0, "augmented rule: starting penalty c (lambda += c (cost rate - d) per lambda step)"
    )
    augmented_penalty_growth: float = field(1.0001, "augmented rule: c's factor per lambda step, >= 1")
    augmented_penalty_max: float = field(100.0, "augmented rule: c's cap")
    softplus_beta: float = field(0.5, "beta of softplus applied to lambda in its loss")
    # The paper's: 3e-4 (SAC's, Brax's and SB3's default) reached a competent policy sooner but collided more
    # on the way (docs/results/time_to_safe).
    learning_rate: float = field(1e-4, "Adam learning rate of actor and critics")  # the cost critic too
    actor_learning_rate: float | None = field(
        None, "Adam learning rate of the actor and the temperature (none: --learning-rate)"
    )
    tau: float = field(0.005, "soft target update rate")
    hidden_sizes: tuple[int, ...] = field((128, 128), "hidden layer widths of every network")
    network_init: str = field(
        "default",
        f"weight initialisation, one of {', '.join(NETWORK_INITS)} (xavier: Xavier-uniform, the original "
        "code; biases start at zero either way)",
    )
    independent_targets: bool = field(
        False,
        "true: target networks initialised on their own, then blended at tau (the original); false: copies "
        "of the networks",
    )
    # Costs are 0 or 1 per step, so Q_c lies in [0, 1 / (1 - gamma)]. Clipped to it, a critic that
    # extrapolates out of it (measured: Q_c means of -470 and +236 at 64 envs, RESULTS.md) neither
    # bootstraps on it nor gives the actor a gradient towards it.
    cost_critic_bound: bool = field(
        True,
        "true (the default): the cost critic's TD target and the Q_c the actor minimises are "
        "clipped to [0, 1/(1-gamma)], the range of a 0/1 cost's value; false: unclipped (the paper)",
    )
    # "action" in a config.json written without the field (LEGACY_VALUES).
    entropy_units: str = field(
        "uniform",
        f"what the losses take as log pi, one of {', '.join(ENTROPY_UNITS)} (uniform: relative to the "
        "uniform policy, so the entropy bonus is -alpha KL(pi || uniform), never positive; action: of the "
        "[-1, 1] action, a bonus of up to +alpha 6 log 2 per step, which makes hovering pay; joint: of the "
        "joint increment in radians, the original code's, 6 log(1/action_scale) nats higher; "
        "docs/entropy.md)",
    )
    batch_size: int = field(256, "minibatch size")
    # Cost-balanced batches (beyond the paper; uniform draws fill in where too few cost rows are found).
    # Hazard transitions are ~1% of the replay, so a uniform batch of 256 holds ~2.5 of them, and in the
    # scalarized objective only those teach the actor to leave H. Lambda steps on the uniform rows only, so
    # its cost rate stays the replay's.
    cost_batch_fraction: float = field(
        0.0,
        "fraction of every batch drawn from the replay's transitions with a cost (found among "
        "--cost-batch-candidates uniform draws); lambda steps on the uniform rest only. 0: uniform batches "
        "(the paper)",
    )
    cost_batch_candidates: int = field(
        16_384, "uniform draws per update searched for the cost rows of --cost-batch-fraction"
    )
    # Counterfactual obstacle phases (training/relabel.py), taken from the batch's uniform rows. The
    # obstacle never touches the arm, so the arm's part of a transition holds under any phase.
    obstacle_relabel_fraction: float = field(
        0.0,
        "fraction of every batch given counterfactual obstacle phases, drawn uniformly from one period of "
        "the obstacle's path, with observation, cost and terminal recomputed (beyond the paper; lambda steps "
        "on the other rows; 0: off)",
    )
    # Random motion has no path to draw phases from: its relabelled obstacles are put near the arm.
    obstacle_relabel_radius: float = field(
        0.6,
        "random_bounce: a relabelled obstacle's centre is within this distance of a random point of L "
        "(uniform direction and distance), with a leg's random velocity (m)",
    )
    # The env's rule teaches both critics that a collision is an exit: the reward stream (-distance per
    # step) and the cost stream stop. False: the obstacle is a ghost.
    obstacle_relabel_collision_terminal: bool = field(
        True,
        "whether a relabelled row's collision ends its episode, as the env's do (false: it counts as cost "
        "and the episode goes on)",
    )
    log_std_min: float = field(-20.0, "lower clip of the policy's log std")
    log_std_max: float = field(2.0, "upper clip of the policy's log std")
    # The coupled CMDP of SPEC section 4.
    per_link_lambda: bool = field(
        False,
        "true: one cost, cost-critic head and lambda per point of L (5 link centres of mass and the flange; "
        "the coupled CMDP), false: one for any point inside H (the paper)",
    )

    def __post_init__(self) -> None:
        self.validate()

    @property
    def num_costs(self) -> int:
        """Costs per transition, cost-critic heads and multipliers: one, or one per point of L."""
        return NUM_LINK_POINTS if self.per_link_lambda else 1

    def cost_batch_rows(self, batch_size: int) -> int:
        """Rows of a batch of ``batch_size`` (one device's share) drawn from the cost transitions; the
        sampler and the update both take the split from here."""
        return int(round(self.cost_batch_fraction * batch_size))

    def relabel_batch_rows(self, batch_size: int) -> int:
        """Rows of a batch of ``batch_size`` (one device's share) given counterfactual obstacle phases: the
        last uniform rows, just before the cost rows. Lambda steps on the rows before them."""
        return int(round(self.obstacle_relabel_fraction * batch_size))

    @property
    def lambda_window_size(self) -> int:
        """The transitions lambda's batch is drawn from the newest of: ``lambda_window``, or the method's
        (``LAMBDA_WINDOWS``) where it is None; 0: the update's uniform rows of the whole replay."""
        return LAMBDA_WINDOWS[self.method] if self.lambda_window is None else self.lambda_window

    def lambda_batch_rows(self, batch_size: int) -> int:
        """The leading rows of a batch that lambda steps on: uniform draws, not relabelled."""
        return batch_size - self.cost_batch_rows(batch_size) - self.relabel_batch_rows(batch_size)

    @property
    def cost_shape(self) -> tuple[int, ...]:
        """The shape of one transition's cost, of Q_c's output per sample and of lambda: () or (6,)."""
        return (NUM_LINK_POINTS,) if self.per_link_lambda else ()

    def validate(self) -> None:
        _check_choice(self, "method", METHODS, "method")
        _check_choice(self, "lambda_signal", LAMBDA_SIGNALS, "signal")
        _check_choice(self, "scalarized_penalty", SCALARIZED_PENALTIES, "penalty")
        _check_choice(self, "lambda_clock", LAMBDA_CLOCKS, "clock")
        _check_choice(self, "entropy_units", ENTROPY_UNITS, "units")
        _check_choice(self, "multiplier", MULTIPLIER_RULES, "rule")
        self._validate_pid_and_augmented()
        _check_bool(self, "per_link_lambda")
        _check_choice(self, "network_init", NETWORK_INITS, "initialisation")
        for name in ("obstacle_relabel_collision_terminal", "independent_targets", "cost_critic_bound"):
            _check_bool(self, name)
        gamma = _check_number(self, "gamma")
        _check(0 <= gamma < 1, "gamma", f"must be in [0, 1), got {gamma}")
        self._validate_temperature()
        self._validate_lambda()
        self._validate_networks()
        self._validate_batch_composition()
        _check_number(self, "log_std_min")
        _check_number(self, "log_std_max")
        _check(self.log_std_min < self.log_std_max, "log_std_max", "must exceed log_std_min")

    def _validate_pid_and_augmented(self) -> None:
        """The "pid" and "augmented" rules' settings (checked whichever rule is chosen)."""
        for name in ("pid_kp", "pid_ki", "pid_kd"):
            _check_number(self, name, nonneg=True)
        _check_int(self, "pid_delay", 1)
        smoothing = _check_number(self, "pid_smoothing")
        _check(0 <= smoothing < 1, "pid_smoothing", f"must be in [0, 1), got {smoothing}")
        _check_number(self, "pid_lambda_max", positive=True)
        _check_number(self, "pid_integral_init", nonneg=True)
        _check_number(self, "augmented_penalty", positive=True)
        growth = _check_number(self, "augmented_penalty_growth")
        _check(growth >= 1, "augmented_penalty_growth", f"must be >= 1, got {growth}")
        _check_number(self, "augmented_penalty_max", positive=True)

    def _validate_temperature(self) -> None:
        """alpha, fixed or learnt, and the learnt one's entropy target."""
        _check_number(self, "alpha", nonneg=True)
        _check_bool(self, "alpha_auto")
        if self.alpha_auto:
            _check(
                self.alpha > 0, "alpha", f"must be > 0 under alpha_auto (its log is learnt), got {self.alpha}"
            )
        if self.target_entropy is not None:
            _check_number(self, "target_entropy")
        if self.late_alpha is not None:
            _check_number(self, "late_alpha", nonneg=True)
            _check(not self.alpha_auto, "late_alpha", "is a fixed temperature: not with alpha_auto")

    def _validate_lambda(self) -> None:
        """The cost limit and lambda: its start, floor, optimizer and place in the actor loss."""
        _check_number(self, "cost_limit", nonneg=True)
        _check_number(self, "lambda_init")
        _check_number(self, "lambda_learning_rate", positive=True)
        _check_number(self, "lambda_weight_decay", nonneg=True)
        _check_int(self, "lambda_update_every", 1)
        _check_number(self, "lambda_term_scale", positive=True)
        if self.lambda_min is not None:
            _check_number(self, "lambda_min")
            _check(
                self.lambda_init >= self.lambda_min,
                "lambda_min",
                f"must not exceed lambda_init ({self.lambda_min} > {self.lambda_init}; "
                "--lambda-min none for no floor)",
            )
        _check_number(self, "softplus_beta", positive=True)

    def _validate_networks(self) -> None:
        """The networks' shapes and their optimizer's rates."""
        _check_number(self, "learning_rate", positive=True)
        if self.actor_learning_rate is not None:
            _check_number(self, "actor_learning_rate", positive=True)
        tau = _check_number(self, "tau", positive=True)
        _check(tau <= 1, "tau", f"must be in (0, 1], got {tau}")
        sizes = self.hidden_sizes
        _check(
            isinstance(sizes, (tuple, list))
            and len(sizes) > 0
            and all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in sizes),
            "hidden_sizes",
            f"must be one or more positive integers, got {sizes!r}",
        )

    def _validate_batch_composition(self) -> None:
        """The batch and its parts: cost rows, relabelled rows, and the uniform rows lambda steps on."""
        _check_int(self, "batch_size", 1)
        fraction = _check_number(self, "cost_batch_fraction", nonneg=True)
        _check(fraction < 1, "cost_batch_fraction", f"must be in [0, 1), got {fraction}")
        _check_int(self, "cost_batch_candidates", 1)
        if self.lambda_window is not None:
            _check_int(self, "lambda_window", 0)
        rows = self.cost_batch_rows(self.batch_size)
        _check(
            rows < self.batch_size,
            "cost_batch_fraction",
            f"leaves no uniform rows in a batch of {self.batch_size} (lambda steps on those)",
        )
        _check(
            rows <= self.cost_batch_candidates,
            "cost_batch_candidates",
            f"must be at least the {rows} cost rows of a batch, got {self.cost_batch_candidates}",
        )
        _check_number(self, "obstacle_relabel_radius", positive=True)
        relabel = _check_number(self, "obstacle_relabel_fraction", nonneg=True)
        _check(relabel < 1, "obstacle_relabel_fraction", f"must be in [0, 1), got {relabel}")
        _check(
            self.lambda_batch_rows(self.batch_size) > 0,
            "obstacle_relabel_fraction",
            f"with cost_batch_fraction {fraction} leaves no real uniform rows in a batch of "
            f"{self.batch_size} (lambda steps on those)",
        )


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The training loop: how many environments, steps, updates, and where the run goes."""

    num_envs: int = field(64, "parallel environments (one vmapped batch)")
    total_steps: int = field(3_000_000, "environment steps to train for, over all envs")
    # The automatic length keeps the policy acting never far behind the learner, and makes iteration counts
    # (log_every, checkpoint_every) mean the same amount of experience at any env count.
    steps_per_iteration: int | None = field(
        None,
        "vector env steps per compiled iteration (auto: about 1,024 env steps, 16 vector steps at 64 envs, 1 "
        "from 1,024 envs)",
    )
    # The automatic ratio is the same number of updates per env step at any env count (with
    # steps_per_iteration given, the nearest whole number of updates per iteration, at least one).
    updates_per_step: float | None = field(
        None,
        "gradient updates per vector env step, x steps-per-iteration a whole number (auto: num-envs / "
        "env-steps-per-update)",
    )
    # The default is 1 update per vector step at 64 envs.
    env_steps_per_update: float = field(
        64.0,
        "one gradient update per this many env steps over all envs, at any env count (the update-to-data "
        "ratio's inverse); --updates-per-step wins when given",
    )
    # An early phase of more updates: the learner is least trained when the arm first meets the obstacle,
    # which is when most collisions happen (RESULTS.md). 230,400 (0.15; was 307,200): a quarter fewer of
    # its updates, for 7% more collisions over 10 runs to 10,000 episodes and none more in the default
    # run's five seeds (docs/results/defaults_v015, docs/results/default_run_v015).
    early_env_steps: int = field(
        230_400,
        "env steps (over all envs) of an early phase with --early-env-steps-per-update in place of "
        "--env-steps-per-update, e.g. 300000 (0: none)",
    )
    # 4: one per 16 (a quarter of the updates) collided more, at either learning rate
    # (docs/results/time_to_safe).
    early_env_steps_per_update: float = field(
        4.0, "the early phase's ratio: one update per this many env steps"
    )
    buffer_size: int = field(300_000, "replay buffer capacity (transitions)")
    warmup_steps: int = field(
        10_000, "env steps of uniform random actions before the policy acts and learning starts"
    )
    seed: int = field(0, "PRNG seed (same seed and config: identical run)")
    # Each device gets num_envs / devices envs, a replay shard of buffer_size / devices and batch_size /
    # devices samples per update.
    devices: int = field(
        1,
        "devices to split one run over (data parallel: envs, replay and batch split evenly, gradients "
        "averaged); on CPU, XLA host devices (see README)",
    )
    log_every: int = field(1, "iterations between progress lines")
    # A save at the default buffer takes ~2 s against ~0.11 s per iteration, so every 1000 costs < 2%
    # (bench/checkpoint_cost.py).
    checkpoint_every: int = field(
        1000, "iterations between whole-state checkpoints (one more is written at the end)"
    )
    keep_checkpoints: int = field(3, "how many of the newest checkpoints to keep")
    # An evaluation runs on envs of its own, logged to metrics.jsonl, TensorBoard and the progress line; its
    # keys are its own, so training computes the same with it on or off.
    # Every 20,000 env steps: the stop below sees a competent policy within 60,000 env steps of it, and an
    # evaluation costs about 0.1 s against 2-20 s of training between two.
    eval_every: int = field(
        20_000,
        "env steps between evaluations of the deterministic policy during training (and one at the end), "
        "logged as eval/*; 0: off",
    )
    eval_batch: int = field(
        32, "envs of each evaluation during training, one episode each at a random obstacle phase"
    )
    # A dip is gone by the next evaluation; its policy, kept, can be studied after the fact
    # (eval.py --checkpoint eval:N, python -m mjx_safe_sac.evaluation.goal_critic).
    keep_eval_policies: bool = field(
        False,
        "keep the policy and critics of every evaluation during training in RUN/evals/ENV_STEPS/"
        "params.msgpack (about 1 MB each at the default networks)",
    )
    # What a user trains for is a safe, competent policy: 0.11's default run had one from about 500,000 env
    # steps on and trained to 3M (docs/training.md). Three in a row: 96 episodes at random obstacle phases on
    # three policies, as one evaluation can be a good one between dips. An experiment's seeds train to its
    # --episodes instead.
    stop_after_passing: int = field(
        3,
        "stop once this many evaluations in a row had a goal rate >= 0.95, every episode collision-free, in "
        "at most --stop-episode-length steps per episode (0, or --eval-every 0: train for --total-steps)",
    )
    # Arriving, not waiting: the first policies to reach every goal collision-free took 127-476 steps in the
    # default run, waiting near the goal; its final one at 3M env steps takes 37 (docs/training.md).
    stop_episode_length: int = field(
        100, "the longest mean episode length, in steps, of an evaluation that lets a run stop"
    )

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        _check_int(self, "num_envs", 1)
        _check_int(self, "total_steps", 1)
        _check_number(self, "env_steps_per_update", positive=True)
        if self.steps_per_iteration is not None:
            _check_int(self, "steps_per_iteration", 1)
        ratio_field = "env_steps_per_update"
        if self.updates_per_step is not None:
            _check_number(self, "updates_per_step", nonneg=True)
            ratio_field = "updates_per_step"
        updates_per_vector_step = self._updates_per_vector_step()
        if self.steps_per_iteration is not None:
            steps = self.steps_per_iteration
            _check(
                (updates_per_vector_step * steps).denominator == 1,
                ratio_field,
                f"gives {float(updates_per_vector_step):g} updates per vector step, which times steps_per_iteration ({steps}) "
                "must be a whole number of updates",
            )
        else:
            steps = self._auto_steps_per_iteration(updates_per_vector_step)
            _check(
                steps <= MAX_AUTO_ITERATION_FACTOR * max(1, round(ITERATION_ENV_STEPS / self.num_envs)),
                ratio_field,
                f"gives {float(updates_per_vector_step):g} updates per vector step, which needs {steps} vector steps per iteration "
                "for a whole number of updates; choose a rounder value or set steps_per_iteration",
            )
        _check_int(self, "early_env_steps", 0)
        _check_number(self, "early_env_steps_per_update", positive=True)
        _check_int(self, "buffer_size", 1)
        _check(
            self.buffer_size >= self.num_envs * steps,
            "buffer_size",
            f"must hold at least one iteration of transitions ({self.num_envs * steps})",
        )
        _check_int(self, "warmup_steps", 0)
        _check_int(self, "seed", 0)
        devices = _check_int(self, "devices", 1)
        for name in ("num_envs", "buffer_size"):
            value = getattr(self, name)
            _check(value % devices == 0, name, f"must divide evenly over {devices} devices, got {value}")
        _check_int(self, "log_every", 1)
        _check_int(self, "checkpoint_every", 1)
        _check_int(self, "keep_checkpoints", 1)
        _check_int(self, "eval_every", 0)
        _check_int(self, "eval_batch", 1)
        _check_int(self, "stop_after_passing", 0)
        _check_int(self, "stop_episode_length", 1)

    def _updates_per_vector_step(self) -> Fraction:
        # Exact arithmetic (floats are binary fractions), so "a whole number of updates" is decided exactly.
        if self.updates_per_step is not None:
            return Fraction(self.updates_per_step)
        ratio = Fraction(self.num_envs) / Fraction(self.env_steps_per_update)
        if self.steps_per_iteration is None:
            return ratio  # the automatic iteration is sized to make its updates whole
        # A given iteration length: the whole number of updates nearest the ratio's, at least one.
        steps = self.steps_per_iteration
        return Fraction(max(1, round(ratio * steps)), steps)

    def _auto_steps_per_iteration(self, updates_per_vector_step: Fraction) -> int:
        # The smallest multiple of updates_per_vector_step' denominator (so the updates are whole) at or above the vector steps
        # that make ~ITERATION_ENV_STEPS env steps.
        wanted = max(1, round(ITERATION_ENV_STEPS / self.num_envs))
        return -(-wanted // updates_per_vector_step.denominator) * updates_per_vector_step.denominator

    @property
    def vector_steps_per_iteration(self) -> int:
        """``steps_per_iteration``, or the automatic choice when it is None."""
        if self.steps_per_iteration is not None:
            return self.steps_per_iteration
        return self._auto_steps_per_iteration(self._updates_per_vector_step())

    @property
    def updates_per_vector_step(self) -> float:
        """``updates_per_step``, or ``num_envs / env_steps_per_update`` when it is None."""
        return float(self._updates_per_vector_step())

    @property
    def env_steps_per_iteration(self) -> int:
        return self.num_envs * self.vector_steps_per_iteration

    @property
    def updates_per_iteration(self) -> int:
        return int(self._updates_per_vector_step() * self.vector_steps_per_iteration)

    @property
    def num_iterations(self) -> int:
        return -(-self.total_steps // self.env_steps_per_iteration)

    @property
    def stops_on_evaluations(self) -> bool:
        """Whether the run stops once ``stop_after_passing`` evaluations in a row passed (it has some)."""
        return self.stop_after_passing > 0 and self.eval_every > 0

    def early_phase(self) -> TrainConfig | None:
        """The early phase's loop (None without one): ``early_env_steps_per_update`` in place of the ratio,
        on this loop's iterations (the same vector steps, the nearest whole number of updates, at least
        one), so iteration counts and the checkpoints mean the same env steps in both phases. A phase that
        would not have more updates per iteration than the main loop is none: it exists to add updates
        (with one update per env step, say, the run is that ratio throughout)."""
        if self.early_env_steps == 0:
            return None
        early = dataclasses.replace(
            self,
            env_steps_per_update=self.early_env_steps_per_update,
            updates_per_step=None,
            steps_per_iteration=self.vector_steps_per_iteration,
            early_env_steps=0,
        )
        return early if early.updates_per_iteration > self.updates_per_iteration else None

    def in_early_phase(self, env_steps: int) -> bool:
        """Whether the iteration that starts after ``env_steps`` env steps belongs to the early phase."""
        return env_steps < self.early_env_steps and self.early_phase() is not None


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything a run needs; what config.json holds."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        devices = self.train.devices
        _check(
            self.sac.batch_size % devices == 0,
            "batch_size",
            f"must divide evenly over {devices} devices, got {self.sac.batch_size}",
        )
        _check(
            self.sac.batch_size <= self.train.buffer_size,
            "batch_size",
            f"must not exceed buffer_size ({self.sac.batch_size} > {self.train.buffer_size})",
        )
        # The per-link costs are recomputed from the observation (task.link_costs), which knows nothing of
        # the env's noise draws: a noisy per-link cost would need the env to carry six noisy indicators.
        _check(
            not (self.sac.per_link_lambda and self.env.cost_noise != "none"),
            "per_link_lambda",
            f"is not supported with cost_noise {self.env.cost_noise!r} (only with cost_noise 'none')",
        )
        _check(
            self.sac.late_alpha is None or self.train.early_phase() is not None,
            "late_alpha",
            "takes effect when the early phase ends, and this run has none (set --early-env-steps > 0 "
            "with --early-env-steps-per-update below --env-steps-per-update)",
        )
        if self.sac.obstacle_relabel_fraction > 0:
            # Relabelling needs one obstacle block in the observation and stored costs that are the true
            # ones (no noise); a path's phases carry no velocity (random motion's encounters do).
            env = self.env
            path = env.obstacle_motion != "random_bounce"
            for ok, why in (
                (env.num_obstacles == 1, f"num_obstacles {env.num_obstacles}"),
                (
                    not (path and env.observe_obstacle_velocity),
                    f"observe_obstacle_velocity on the {env.obstacle_motion!r} motion (the default: set it "
                    "false, a path's drawn phases carry no velocity)",
                ),
                (env.cost_noise == "none", f"cost_noise {env.cost_noise!r}"),
            ):
                _check(ok, "obstacle_relabel_fraction", f"is not supported with {why}")
            local = self.sac.batch_size // devices
            _check(
                self.sac.lambda_batch_rows(local) > 0,
                "obstacle_relabel_fraction",
                f"leaves no real uniform rows in a device's batch of {local} (lambda steps on those)",
            )

    def early_phase(self) -> Config | None:
        """This config with the early phase's training loop (``TrainConfig.early_phase``); None without one.
        Its ``lambda_clock_scale`` follows the early ratio, so lambda moves as far per env step in both, and
        its learner keeps ``alpha`` (``late_alpha`` is the main phase's: ``main_sac``)."""
        train = self.train.early_phase()
        if train is None:
            return None
        return dataclasses.replace(self, train=train, sac=dataclasses.replace(self.sac, late_alpha=None))

    @property
    def main_sac(self) -> SACConfig:
        """The learner after the early phase: ``sac`` with ``late_alpha`` as its alpha where one is set."""
        if self.sac.late_alpha is None:
            return self.sac
        return dataclasses.replace(self.sac, alpha=self.sac.late_alpha, late_alpha=None)

    @property
    def lambda_clock_scale(self) -> float:
        """The env steps one lambda step stands for on the "env_steps" clock (``num_envs /
        updates_per_vector_step``: ``env_steps_per_update``, 64 by default); 1 on the "update" clock.
        Every multiplier rule scales what it accumulates per lambda step by it (``losses.make_update``)."""
        sac, train = self.sac, self.train
        if sac.lambda_clock == "update" or train.updates_per_vector_step == 0:
            return 1.0
        return train.num_envs / train.updates_per_vector_step

    @property
    def lambda_learning_rate_per_step(self) -> float:
        """The Adam learning rate lambda's optimizer actually uses, per lambda step.

        On the "env_steps" clock, ``lambda_learning_rate`` is what it was in the paper's one-env code, with
        one update per env step: lambda then moved ~lr (Adam) per ``lambda_update_every`` env steps. Here
        one update stands for ``num_envs / updates_per_step`` env steps (``env_steps_per_update``, 64 by
        default), so the rate is scaled by that, and lambda moves as far per env step at any env count or
        update ratio (0.001 x 64 by default). On the "update" clock it is ``lambda_learning_rate`` as given."""
        return self.sac.lambda_learning_rate * self.lambda_clock_scale

    @property
    def log_prob_offset(self) -> float:
        """What the losses add to log pi (the action's log-density): 0 in action units; in uniform units
        minus the uniform policy's log-density on [-1, 1]^6, ``action_size * log 2``; in joint units the
        density of the joint increment ``action_scale * a``, which is ``-action_size * log(action_scale)``
        higher (6 joints)."""
        action_size = len(self.env.home_qpos)
        if self.sac.entropy_units == "action":
            return 0.0
        if self.sac.entropy_units == "uniform":
            return action_size * math.log(2.0)
        return -action_size * math.log(self.env.action_scale)

    @property
    def target_entropy(self) -> float:
        """The entropy (nats, of the [-1, 1] action) alpha_auto holds the policy at."""
        if self.sac.target_entropy is not None:
            return float(self.sac.target_entropy)
        return -float(len(self.env.home_qpos))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], legacy: bool = True) -> Config:
        """The config ``values`` describe (``to_dict``'s layout). A field a written section leaves out
        takes its LEGACY_VALUES value with ``legacy`` (a run's own config.json, read as it ran), else
        today's default (a config file a user wrote)."""
        unknown = set(values) - {"env", "sac", "train"}
        if unknown:
            raise ConfigError(f"{sorted(unknown)[0]}: unknown config section")
        sections = {name: values.get(name, {}) for name in ("env", "sac", "train")}
        for name, legacy_values in LEGACY_VALUES.items() if legacy else ():
            part = sections[name]
            if isinstance(part, dict) and part:  # a written section, not one left to the defaults
                sections[name] = {**legacy_values, **part}
        env, sac, train = sections["env"], sections["sac"], sections["train"]
        return cls(
            env=EnvConfig(**_from_json_fields(EnvConfig, env)),
            sac=SACConfig(**_from_json_fields(SACConfig, sac)),
            train=TrainConfig(**_from_json_fields(TrainConfig, train)),
        )


# What a config.json written before a field existed ran with, where that differs from today's default: a
# section missing the field is read with this value, so its run resumes (and is re-evaluated) as it ran.
LEGACY_VALUES: dict[str, dict[str, Any]] = {
    "sac": {
        "lambda_clock": "update",  # files from before the env-step clock existed (0.1)
        "cost_critic_bound": False,  # files from before the bound existed (added during 0.5, off then)
        "entropy_units": "action",  # the default before 0.7
        "lambda_window": 0,  # files from before the field existed (0.8 and earlier)
    },
    "train": {
        "early_env_steps": 0,  # files from before the early phase existed (0.4 and earlier)
        "stop_after_passing": 0,  # files from before the stop existed (0.11 and earlier)
    },
    "env": {"observe_obstacle_velocity": False},  # files from before the field existed (0.8 and earlier)
}


# Fields a resumed run may change: they decide how long it runs and how often it logs and checkpoints, never
# what an iteration computes, so the continued run stays the run its checkpoint came from.
RESUMABLE_FIELDS = (
    "total_steps",
    "log_every",
    "checkpoint_every",
    "keep_checkpoints",
    "eval_every",
    "eval_batch",
    "keep_eval_policies",
    "stop_after_passing",
    "stop_episode_length",
)
# Fields that set the shapes of the saved training state (the rest change what training computes).
# (control too: position control adds the servos, so mjx.Data carries their ctrl and forces.)
SHAPE_FIELDS = (
    "num_envs",
    "buffer_size",
    "hidden_sizes",
    "devices",
    "num_obstacles",
    "control",
    "per_link_lambda",
)


def check_resumable(saved: Config, new: Config, done_env_steps: int) -> None:
    """Refuse a resume whose config differs from the checkpoint's in anything but RESUMABLE_FIELDS, or
    that would stop before the ``done_env_steps`` the checkpoint has already run."""
    for section in ("env", "sac", "train"):
        old_part, new_part = getattr(saved, section), getattr(new, section)
        for f in dataclasses.fields(old_part):
            was, now = getattr(old_part, f.name), getattr(new_part, f.name)
            if f.name in RESUMABLE_FIELDS or was == now:
                continue
            why = (
                "it sets the shapes of the saved training state"
                if f.name in SHAPE_FIELDS
                else "it changes what training computes, so the run would no longer be the checkpointed one"
            )
            raise ConfigError(
                f"{f.name}: cannot change on resume ({was!r} in the checkpoint, now {now!r}): {why}"
            )
    steps_per_iteration = new.train.env_steps_per_iteration
    _check(
        new.train.num_iterations * steps_per_iteration >= done_env_steps,
        "total_steps",
        f"the checkpoint has already run {done_env_steps} env steps; give at least that many to resume",
    )
