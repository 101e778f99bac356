"""The automatic iteration size and update ratio: the same number of updates per env step at any env count."""

from __future__ import annotations

import dataclasses
import json
import math
from fractions import Fraction

import pytest

from mjx_safe_sac.config import ITERATION_ENV_STEPS, Config, ConfigError, EnvConfig, SACConfig, TrainConfig


def train(**kwargs) -> TrainConfig:
    kwargs.setdefault("buffer_size", max(300_000, 16 * kwargs.get("num_envs", 64)))
    return TrainConfig(**kwargs)


def test_defaults_at_64_envs_are_the_runs_before_the_automatic_ratio() -> None:
    tc = TrainConfig()
    assert (tc.vector_steps_per_iteration, tc.updates_per_vector_step) == (16, 1.0)
    assert (tc.env_steps_per_iteration, tc.updates_per_iteration) == (1024, 16)


@pytest.mark.parametrize("num_envs", [1, 3, 4, 16, 100, 256, 1024, 1000, 4096])
def test_one_update_per_64_env_steps_at_any_env_count(num_envs: int) -> None:
    tc = train(num_envs=num_envs)
    assert Fraction(tc.updates_per_iteration, tc.env_steps_per_iteration) == Fraction(1, 64)
    # An iteration is about ITERATION_ENV_STEPS env steps: the smallest multiple of 64 / gcd(num_envs, 64)
    # vector steps (what makes num_envs x steps / 64 whole) at or above the ~1,024-env-step length.
    wanted = max(1, round(ITERATION_ENV_STEPS / num_envs))
    step = 64 // math.gcd(num_envs, 64)
    assert tc.vector_steps_per_iteration == -(-wanted // step) * step
    # lambda's rate per lambda step is the same, so it moves as far per env step at any env count.
    assert Config(train=tc).lambda_learning_rate_per_step == pytest.approx(0.064)


def test_the_ratio_is_a_field_and_explicit_values_win() -> None:
    assert train(num_envs=64, env_steps_per_update=8.0).updates_per_iteration == 128
    explicit = train(num_envs=1024, updates_per_step=4.0, steps_per_iteration=2)
    assert (explicit.updates_per_iteration, explicit.env_steps_per_iteration) == (8, 2048)
    # The automatic iteration length follows an explicit updates_per_step to a whole number of updates.
    assert train(num_envs=64, updates_per_step=0.25).vector_steps_per_iteration == 16
    assert train(num_envs=64, updates_per_step=0.125, steps_per_iteration=None).updates_per_iteration == 2


@pytest.mark.parametrize(
    ("num_envs", "steps", "updates"),
    [(2, 16, 1), (4, 5, 1), (64, 3, 3), (100, 16, 25), (96, 1, 2), (8, 8, 1)],
)
def test_a_given_iteration_length_gets_the_nearest_whole_number_of_updates(num_envs, steps, updates) -> None:
    """A tiny run (2 envs, 16 vector steps: 32 env steps, half an update at 1 per 64) still trains: the
    iteration's updates are rounded to the nearest whole number, at least one, and lambda's rate follows
    the ratio actually used."""
    tc = train(num_envs=num_envs, steps_per_iteration=steps)
    assert (tc.vector_steps_per_iteration, tc.updates_per_iteration) == (steps, updates)
    env_steps_per_update = num_envs * steps / updates
    assert Config(train=tc).lambda_learning_rate_per_step == pytest.approx(0.001 * env_steps_per_update)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"env_steps_per_update": 0.0}, "env_steps_per_update"),
        ({"env_steps_per_update": 0.3}, "env_steps_per_update"),  # no whole number of updates in sight
        ({"updates_per_step": 0.3}, "updates_per_step"),
        ({"updates_per_step": -1.0}, "updates_per_step"),
        ({"steps_per_iteration": 0}, "steps_per_iteration"),
    ],
)
def test_bad_ratios_name_their_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"^{field}: "):
        train(**kwargs)


def test_a_config_json_written_before_the_automatic_ratio_reads_as_it_ran() -> None:
    old = json.loads(json.dumps(Config().to_dict()))
    old["train"].update(steps_per_iteration=16, updates_per_step=1.0)
    del old["train"]["env_steps_per_update"]
    cfg = Config.from_dict(old)
    assert (cfg.train.env_steps_per_iteration, cfg.train.updates_per_iteration) == (1024, 16)
    # And the automatic values survive a round trip through config.json as "auto", not frozen numbers,
    # while giving the same iteration.
    again = Config.from_dict(json.loads(json.dumps(Config().to_dict())))
    assert again.train.steps_per_iteration is None and again.train.updates_per_step is None
    assert again == Config()


def test_a_config_json_written_before_the_cost_critic_bound_reads_unbounded() -> None:
    """0.6 bounds the cost critic by default; a run whose config.json predates the field had no bound, and
    must resume (and be re-evaluated) as the run it was, while a written value is kept either way."""
    assert Config().sac.cost_critic_bound is True
    old = json.loads(json.dumps(Config().to_dict()))
    del old["sac"]["cost_critic_bound"]
    assert Config.from_dict(old).sac.cost_critic_bound is False
    for value in (True, False):
        written = json.loads(json.dumps(Config().to_dict()))
        written["sac"]["cost_critic_bound"] = value
        assert Config.from_dict(written).sac.cost_critic_bound is value


def test_replacing_num_envs_rescales_the_automatic_values() -> None:
    tc = dataclasses.replace(TrainConfig(), num_envs=4096, buffer_size=300_000)
    assert (tc.vector_steps_per_iteration, tc.updates_per_iteration) == (1, 64)


def test_every_field_carries_its_help_beside_it() -> None:
    """Each field's explanation is written beside it (``config.field``), and that text is its flag's help."""
    for cls in (EnvConfig, SACConfig, TrainConfig):
        for f in dataclasses.fields(cls):
            text = f.metadata.get("help")
            assert isinstance(text, str) and text.strip(), f"{cls.__name__}.{f.name} has no help text"
