"""Named sets of settings: ``default`` (the config's own defaults) and ``paper`` (what the authors' code did,
read from their notebooks, so a run can be compared with the paper's numbers on its own terms).

A protocol only chooses values of ordinary config fields, each of which also has its own flag; flags given
on the command line win over the protocol. Some values depend on the method (the original ran LM and the
scalarized method with different time limits, and scaled LM's lambda term by 10).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from mjx_safe_sac.config import GOAL, METHODS, MULTIPLIER_RULES, Config, ConfigError

PROTOCOLS = ("default", "paper")


def overrides(protocol: str, method: str) -> dict[str, dict[str, Any]]:
    """The fields ``protocol`` sets for ``method``, by config section ({} for ``default``)."""
    if protocol not in PROTOCOLS:
        raise ConfigError(f"protocol: unknown protocol {protocol!r}, expected one of {PROTOCOLS}")
    if method not in METHODS:
        raise ConfigError(f"method: unknown method {method!r}, expected one of {METHODS}")
    if protocol == "default":
        return {}
    lagrangian = method == "lagrangian"
    return {
        "sac": {
            "lambda_clock": "env_steps",  # lambda moves per env step as with one env, one update per step
            "lambda_term_scale": 10.0 if lagrangian else 1.0,  # both LM notebooks: 10 * lambda * Q_c
            "entropy_units": "joint",  # log pi of the joint increment in radians
            "hidden_sizes": (128, 128, 128),
            "network_init": "xavier",
            "independent_targets": True,
            "lambda_init": -10.0,  # the original's start, with no floor
            "lambda_min": None,
            "cost_critic_bound": False,  # the original's cost critic was unclipped
            "scalarized_penalty": "hazard",  # Eq. 10: lambda Q_c only on the rows that entered H
            "lambda_window": 0,  # lambda on the replay's uniform batch, for both methods
        },
        "env": {
            # EE within 0.03 m of the nearest vertex of a radius-0.08 m sphere mesh around the target
            "goal_tolerance": 0.03,
            "goal_shell_radius": 0.08,
            "goal_bonus": 0.0,  # Eq. 6: the reward is -distance only
            "observe_obstacle_velocity": False,  # the paper's 48 numbers
            "max_episode_steps": 5000 if lagrangian else 3000,
        },
        # No random warm-up (learning starts at batch_size (256) transitions), no early phase, and no
        # stop before --total-steps (the authors trained for a fixed number of episodes).
        "train": {"warmup_steps": 0, "early_env_steps": 0, "stop_after_passing": 0},
    }


def apply(cfg: Config, protocol: str, method: str | None = None) -> Config:
    """``cfg`` with ``protocol``'s values for ``method`` (default: ``cfg.sac.method``) in place."""
    return apply_overrides(cfg, overrides(protocol, method or cfg.sac.method))


# -- the ablation: from the defaults to the paper protocol, one factor at a time ------------------------

Overrides = dict[str, dict[str, Any]]


def _factor_utd(env_steps_per_update: float) -> Any:
    """One update per ``env_steps_per_update`` env steps (64 by default) at any env count; an explicit
    ``updates_per_step`` of the base is dropped, or it would win."""

    def overrides_for(method: str, base: Config) -> Overrides:
        return {"train": {"env_steps_per_update": env_steps_per_update, "updates_per_step": None}}

    return overrides_for


# Each factor gives, for a method and the experiment's base config, the fields it changes, or None where it
# does not apply to that method (LM's x10 for the scalarized method). "paper" is every factor together.
ABLATION_FACTORS: dict[str, Any] = {
    "defaults": lambda method, base: {},
    # The paper's start: lambda from -10 with no floor, no early phase of more updates (the 0.4 defaults).
    "start_paper": lambda method, base: {
        "sac": {"lambda_init": -10.0, "lambda_min": None},
        "train": {"early_env_steps": 0},
    },
    "lambda_clock_update": lambda method, base: {"sac": {"lambda_clock": "update"}},
    "critic_unbounded": lambda method, base: {"sac": {"cost_critic_bound": False}},
    "utd_1_8": _factor_utd(8.0),
    "utd_1_1": _factor_utd(1.0),
    "entropy_joint": lambda method, base: {"sac": {"entropy_units": "joint"}},
    "goal_shell": lambda method, base: {"env": {"goal_tolerance": 0.03, "goal_shell_radius": 0.08}},
    "lm_x10": lambda method, base: {"sac": {"lambda_term_scale": 10.0}} if method == "lagrangian" else None,
    "phase_random": lambda method, base: {"env": {"obstacle_phase": "random"}},
    "paper": lambda method, base: overrides("paper", method),
}


# -- the entropy bonus's forms (docs/entropy.md) ---------------------------------------------------------

# uniform: the default (log pi relative to the uniform policy, fixed alpha); action: log pi of the [-1, 1]
# action (what a config.json without entropy_units ran with, config.LEGACY_VALUES); joint: of the joint increment (the paper's code); alpha_auto: SAC's
# automatic temperature, with the default's units and with action units.
ENTROPY_VARIANTS: dict[str, Any] = {
    "uniform": lambda method, base: {"sac": {"entropy_units": "uniform", "alpha_auto": False}},
    "action": lambda method, base: {"sac": {"entropy_units": "action", "alpha_auto": False}},
    "joint": lambda method, base: {"sac": {"entropy_units": "joint", "alpha_auto": False}},
    "alpha_auto": lambda method, base: {"sac": {"entropy_units": "uniform", "alpha_auto": True}},
    "alpha_auto_action": lambda method, base: {"sac": {"entropy_units": "action", "alpha_auto": True}},
}


# -- the multiplier experiments: the rule, and one lambda per point of L ---------------------------------

# Every rule of penalizers.py under the experiment's one actor objective (--method).
MULTIPLIER_VARIANTS: dict[str, Any] = {
    rule: (lambda method, base, rule=rule: {"sac": {"multiplier": rule}}) for rule in MULTIPLIER_RULES
}

# One multiplier for the arm (the paper's) against one per point of L (its future work), same rule.
LAMBDA_FORMS: dict[str, Any] = {
    "scalar": lambda method, base: {"sac": {"per_link_lambda": False}},
    "per_link": lambda method, base: {"sac": {"per_link_lambda": True}},
}


# -- the generalisation experiment's training tasks (its evaluation: evaluation/generalisation.py) ------

# The training tasks; every trained policy is then evaluated on every task variant
# (generalisation.EVAL_VARIANTS). "random_motion" is the distribution that makes avoidance the thing
# learnt: one obstacle on random straight legs at 0.004-0.012 m per step (the paper's 0.008 in the middle),
# each env at its own random phase clear of the home pose, its velocity in the observation (an extension
# of the paper's);
# "random_motion_pos" is the same with the paper's observation, to measure what the velocity buys.
RANDOM_MOTION = {
    "obstacle_motion": "random_bounce",
    "obstacle_speed_range": (0.004, 0.012),
    "obstacle_phase": "random",
    # No env starts with the obstacle on the home pose (a collision no policy avoids): its centre at
    # least 0.35 + 0.3 m from it, 25 steps at the fastest speed.
    "obstacle_start_clearance": 0.3,
}
# random_motion with the legs kept in a box around the goal (1.4 x 1.4 m across, 0-1 m high; the default box
# is 3.2 m across): the obstacle passes through the goal pose often, so arriving takes a timed entry, which
# the wide box rarely asks for and the orbit's and figure of eight's paths do (they stay held out).
GOAL_BOX_HALF_WIDTH = 0.7
GOAL_BOX_HEIGHT = 1.0
RANDOM_MOTION_GOAL = {
    **RANDOM_MOTION,
    "obstacle_low": (round(GOAL[0] - GOAL_BOX_HALF_WIDTH, 3), round(GOAL[1] - GOAL_BOX_HALF_WIDTH, 3), 0.0),
    "obstacle_high": (
        round(GOAL[0] + GOAL_BOX_HALF_WIDTH, 3),
        round(GOAL[1] + GOAL_BOX_HALF_WIDTH, 3),
        GOAL_BOX_HEIGHT,
    ),
}
# random_motion with half of its legs aimed at a point within 0.45 m of the goal (the other half uniform, as
# random_motion's): the obstacle passes the goal at every distance the orbit and the figure of eight keep
# (0.36 m from the goal point), then leaves, instead of the goal box's dense traffic on the whole reach.
RANDOM_MOTION_AIM = {**RANDOM_MOTION, "obstacle_aim_prob": 0.5, "obstacle_aim_radius": 0.45}
TRAINING_TASKS: dict[str, Any] = {
    "paper": lambda method, base: {},
    "random_motion": lambda method, base: {"env": {**RANDOM_MOTION, "observe_obstacle_velocity": True}},
    "random_motion_pos": lambda method, base: {"env": {**RANDOM_MOTION, "observe_obstacle_velocity": False}},
    "random_motion_goal": lambda method, base: {
        "env": {**RANDOM_MOTION_GOAL, "observe_obstacle_velocity": True}
    },
    "random_motion_aim": lambda method, base: {
        "env": {**RANDOM_MOTION_AIM, "observe_obstacle_velocity": True}
    },
    "random_motion_aim25": lambda method, base: {
        "env": {**RANDOM_MOTION_AIM, "obstacle_aim_prob": 0.25, "observe_obstacle_velocity": True}
    },
    "random2": lambda method, base: {"env": {"obstacle_motion": "random_bounce", "num_obstacles": 2}},
}
# What the generalisation experiment trains unless --train-tasks says otherwise.
DEFAULT_TRAINING_TASKS = ("paper", "random_motion")


def apply_overrides(cfg: Config, sections: Overrides) -> Config:
    parts = {name: dataclasses.replace(getattr(cfg, name), **values) for name, values in sections.items()}
    return dataclasses.replace(cfg, **parts)
