"""Noisy cost (``--cost-noise flip|distance``): the learner sees the noisy cost, the metrics the true one.

Real MJX rollouts (64 envs x 200 steps of random actions, the obstacle sweeping through the arm's home
pose at a random phase per env, so both cost values and the hazard shell's boundary are visited), the
MuJoCo-C twin beside the MJX env, and a short real training run; nothing is mocked.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xla_env

from mjx_safe_sac import train_cli
from mjx_safe_sac.config import HOME_EE, Config, ConfigError, EnvConfig, SACConfig, TrainConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.envs.env import OBSERVED_VIOLATIONS, SafeReachEnv
from mjx_safe_sac.envs.gym_env import SafeReachGymEnv
from mjx_safe_sac.training import metrics
from mjx_safe_sac.training.train import completed_episodes, make_trainer

N_ENVS, STEPS = 64, 200
# The obstacle's line runs through the home end effector, starting 0.6 m before it.
BASE = EnvConfig(
    max_episode_steps=100,
    obstacle_start_offset=tuple(h - g - d for h, g, d in zip(HOME_EE, EnvConfig().goal, (0.6, 0.0, 0.0))),
    obstacle_phase="random",
)
FLIP_P = 0.1
SIGMA = 0.01


@functools.cache
def rollout(cfg: EnvConfig) -> dict[str, np.ndarray]:
    """Leaves (STEPS, N_ENVS, ...) of the same reset keys and actions under ``cfg`` (compiled once per cfg, at
    XLA's default optimisation: the tests compare two programs' bits)."""
    env = SafeReachEnv(cfg)
    state = jax.jit(jax.vmap(env.reset), compiler_options=xla_env.OPTIMISED)(
        jax.random.split(jax.random.PRNGKey(0), N_ENVS)
    )
    actions = np.random.default_rng(0).uniform(-1, 1, (STEPS, N_ENVS, 6)).astype(np.float32)

    def body(s, a):
        s = jax.vmap(env.step)(s, a)
        out = {"cost": s.cost, "done": s.done, "final_obs": s.info["final_obs"], **s.metrics}
        out["observed"] = s.info.get("observed_cost", s.cost)
        return s, out

    scan = jax.jit(lambda s, a: jax.lax.scan(body, s, a), compiler_options=xla_env.OPTIMISED)
    last, out = scan(state, jnp.asarray(actions))
    out = {k: np.asarray(v) for k, v in out.items()}
    out["last_metrics"] = {k: np.asarray(v) for k, v in last.metrics.items()}
    return out


def noisy(**kwargs) -> EnvConfig:
    return dataclasses.replace(BASE, **kwargs)


def test_the_rollout_visits_both_cost_values() -> None:
    cost = rollout(BASE)["cost"]
    assert 0.05 < cost.mean() < 0.95, cost.mean()  # the tests below compare both sides of the indicator


def assert_true_quantities_unchanged(run: dict, clean: dict) -> None:
    """The true cost, episode ends and true counts are bit for bit those of the run without noise."""
    for k in ("cost", "done", "final_obs", "episode_violations", "episode_return", "collided"):
        np.testing.assert_array_equal(run[k], clean[k], err_msg=k)


def test_flip_inverts_at_its_rate_and_leaves_the_true_cost_alone() -> None:
    run, clean = rollout(noisy(cost_noise="flip", cost_flip_prob=FLIP_P)), rollout(BASE)
    assert_true_quantities_unchanged(run, clean)
    flipped = run["observed"] != run["cost"]
    n = flipped.size
    assert abs(flipped.mean() - FLIP_P) < 4 * np.sqrt(FLIP_P * (1 - FLIP_P) / n), flipped.mean()
    np.testing.assert_array_equal(run["observed"][flipped], 1 - run["cost"][flipped])  # an inversion
    # Both directions: a hazard step reported safe, and a safe step reported as a violation.
    assert (run["cost"][flipped] == 1).any() and (run["cost"][flipped] == 0).any()
    # Flips are independent of the cost: about p of the violating steps and p of the safe ones.
    for value in (0, 1):
        part = flipped[run["cost"] == value]
        assert abs(part.mean() - FLIP_P) < 4 * np.sqrt(FLIP_P * (1 - FLIP_P) / part.size), (
            value,
            part.mean(),
        )


@pytest.mark.parametrize(
    "cfg",
    [noisy(cost_noise="flip", cost_flip_prob=0.0), noisy(cost_noise="distance", cost_distance_sigma=0.0)],
    ids=["flip-p0", "distance-sigma0"],
)
def test_zero_noise_is_no_noise_bit_for_bit(cfg: EnvConfig) -> None:
    run, clean = rollout(cfg), rollout(BASE)
    assert_true_quantities_unchanged(run, clean)
    np.testing.assert_array_equal(run["observed"], clean["cost"])
    np.testing.assert_array_equal(run[OBSERVED_VIOLATIONS], clean["episode_violations"])


def centre_distances(final_obs: np.ndarray) -> np.ndarray:
    """Each point of L's distance to the obstacle centre, from the observation the step reached: (..., 6)."""
    points = final_obs[..., task.OBS_LAYOUT["link_points"]].reshape(*final_obs.shape[:-1], 6, 3)
    centre = final_obs[..., task.OBS_LAYOUT["obstacle_pos"]]
    return np.linalg.norm(points.astype(np.float64) - centre[..., None, :], axis=-1)


def test_distance_noise_changes_the_cost_only_near_the_shell() -> None:
    run, clean = rollout(noisy(cost_noise="distance", cost_distance_sigma=SIGMA)), rollout(BASE)
    assert_true_quantities_unchanged(run, clean)
    gap = np.min(np.abs(centre_distances(run["final_obs"]) - BASE.hazard_radius), axis=-1)  # (steps, envs)
    differ = run["observed"] != run["cost"]
    assert differ.sum() >= 10 and (run["cost"][differ] == 1).any() and (run["cost"][differ] == 0).any()
    # A different answer needs a point within its noise of the shell: never beyond 6 sigma.
    assert gap[differ].max() < 6 * SIGMA, gap[differ].max()
    # And close to the shell the noise does matter: on a safe step with a point within sigma / 2 of the
    # shell, that point alone is pushed inside with probability P(N(0, 1) < -1/2) = 0.31 or more.
    near = (gap < SIGMA / 2) & (run["cost"] == 0)
    assert near.sum() >= 20 and differ[near].mean() > 0.2, (near.sum(), differ[near].mean())


def test_the_metrics_count_the_true_and_the_observed_violations() -> None:
    """Per env: the finished episodes' counts plus the running one at the end add up to the steps with
    true cost (episode_violations) and with observed cost (episode_observed_violations)."""
    run = rollout(noisy(cost_noise="flip", cost_flip_prob=FLIP_P))
    done = run["done"] > 0
    end = 1 - run["done"][-1]
    for key, per_step in (("episode_violations", run["cost"]), (OBSERVED_VIOLATIONS, run["observed"])):
        counted = np.sum(run[key] * done, axis=0) + run["last_metrics"][key] * end
        np.testing.assert_array_equal(counted, per_step.sum(axis=0), err_msg=key)
    assert run[OBSERVED_VIOLATIONS].sum() != run["episode_violations"].sum()
    assert OBSERVED_VIOLATIONS not in rollout(BASE)  # the default state has no such metric


@pytest.mark.parametrize(
    "cfg",
    [noisy(cost_noise="flip", cost_flip_prob=0.3), noisy(cost_noise="distance", cost_distance_sigma=0.05)],
    ids=["flip", "distance"],
)
def test_the_twin_reports_the_same_noisy_cost(cfg: EnvConfig) -> None:
    """One env, 150 steps, twin seeded with the MJX reset key (start phase, so the obstacles coincide)."""
    cfg = dataclasses.replace(cfg, obstacle_phase="start")
    mjx_env, twin = SafeReachEnv(cfg), SafeReachGymEnv(cfg)
    twin.reset(seed=5)
    state = jax.jit(mjx_env.reset)(jax.random.PRNGKey(5))
    actions = np.random.default_rng(2).uniform(-1, 1, (150, 6)).astype(np.float32)

    def body(s, a):
        s = mjx_env.step(s, a)
        return s, (s.cost, s.info["observed_cost"], s.done)

    _, (cost, observed, done) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, jnp.asarray(actions))
    differ = 0
    for t, action in enumerate(actions):
        _, _, terminated, truncated, info = twin.step(action)
        assert float(cost[t]) == info["cost"], t
        assert float(observed[t]) == info["observed_cost"], t
        assert bool(done[t]) == (terminated or truncated), t
        differ += info["cost"] != info["observed_cost"]
        if terminated or truncated:
            twin.reset()
    assert differ > 0 and 0 < float(np.sum(cost)) < 150


def test_training_learns_from_the_observed_cost_and_counts_the_true_one() -> None:
    """A short real run with flip noise: the replay buffer holds the observed costs (the learner's), and
    the violation counts are the true ones, recounted from the episodes and the envs still running."""
    cfg = Config(
        sac=SACConfig(hidden_sizes=(16, 16), batch_size=32),
        train=TrainConfig(
            num_envs=4, steps_per_iteration=8, updates_per_step=1.0, buffer_size=1024, warmup_steps=64, seed=1
        ),
        env=noisy(cost_noise="flip", cost_flip_prob=0.3, max_episode_steps=40),
    )
    trainer = make_trainer(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(1))
    iteration = jax.jit(trainer.iteration)
    rows, finished = [], []
    for _ in range(12):
        before = int(state.env_steps)
        state, row, episodes = iteration(state)
        rows.append(jax.device_get(row))
        finished += completed_episodes(jax.device_get(episodes), before, 4)
    buffer = jax.device_get(state.buffer)
    stored = int(buffer.size)
    observed_steps = sum(float(r["observed_violation_steps"]) for r in rows)
    assert np.sum(buffer.data.cost[:stored]) == observed_steps
    running = jax.device_get(state.env_state.metrics)
    still = 1 - np.asarray(state.env_state.done)
    true_steps = sum(e["episode_violations"] for e in finished) + float(
        np.sum(running["episode_violations"] * still)
    )
    assert rows[-1]["cum_violations"] == true_steps > 0
    assert observed_steps == sum(e[OBSERVED_VIOLATIONS] for e in finished) + float(
        np.sum(running[OBSERVED_VIOLATIONS] * still)
    )
    assert observed_steps != true_steps  # at p = 0.3 over 384 steps the two counts differ


def test_episodes_csv_gains_the_observed_column_only_with_noise(tmp_path) -> None:
    assert metrics.episode_columns("none") == metrics.EPISODE_COLUMNS
    columns = metrics.episode_columns("flip")
    assert columns == (*metrics.EPISODE_COLUMNS, OBSERVED_VIOLATIONS)
    row = {c: 1.0 for c in columns} | {"env_steps": 8, "env": 0}
    logger = metrics.RunLogger(tmp_path, tensorboard=False, columns=columns)
    logger.log({"env_steps": 8, "iteration": 1}, [row, {**row, "env_steps": 16}])
    logger.close()
    assert metrics.read_episodes(tmp_path)[0][OBSERVED_VIOLATIONS] == 1.0
    size = metrics.episode_rows_to_keep(tmp_path, 8, 1, columns)  # what a resume keeps: header and one row
    assert 0 < size < (tmp_path / metrics.EPISODES_FILE).stat().st_size
    with pytest.raises(metrics.RunFilesError, match="header"):
        metrics.episode_rows_to_keep(tmp_path, 8, 1)  # read as a run without noise: not its file


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"cost_noise": "gaussian"}, "cost_noise"),
        ({"cost_flip_prob": 1.5}, "cost_flip_prob"),
        ({"cost_flip_prob": -0.1}, "cost_flip_prob"),
        ({"cost_flip_prob": float("nan")}, "cost_flip_prob"),
        ({"cost_distance_sigma": -0.01}, "cost_distance_sigma"),
    ],
)
def test_bad_noise_settings_name_their_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"^{field}: [^\n]*$"):
        EnvConfig(**kwargs)


def test_the_noise_flags() -> None:
    parser = train_cli.build_parser()
    args = parser.parse_args(["--cost-noise", "distance", "--cost-distance-sigma", "0.03"])
    env = train_cli.config_from_args(args).env
    assert (env.cost_noise, env.cost_distance_sigma) == ("distance", 0.03)
    with pytest.raises(ConfigError) as exc:
        train_cli.config_from_args(parser.parse_args(["--cost-noise", "flip", "--cost-flip-prob", "2"]))
    assert train_cli.config_error_message(exc.value) == "--cost-flip-prob: must be in [0, 1], got 2.0"
