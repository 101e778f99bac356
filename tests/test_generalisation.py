"""generalisation.py: the observation adapter against the task's own observation, the variants' envs, and
the command that evaluates any finished runs on them."""

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest
from tiny_runs import tiny_flags

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac import protocols
from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.evaluation import generalisation
from mjx_safe_sac.evaluation.generalisation import FAR_CENTRE, adapt_observation
from mjx_safe_sac.train_cli import main as train_main

# The paper's observation: the adapter's blocks (the velocity's are tested in test_observation_velocity).
CFG = EnvConfig(observe_obstacle_velocity=False)
RNG = np.random.default_rng(0)
POINTS = RNG.uniform(-0.5, 0.8, (task.NUM_LINK_POINTS, 3))
COM, QPOS, QVEL = RNG.normal(size=3), RNG.normal(size=6), RNG.normal(size=6)
# Three obstacles, listed so that the env's order is not the nearest-first order: 2 nearest, then 0, 1.
CENTRES = np.array([[0.9, 0.9, 0.9], [1.5, -1.5, 1.5], POINTS[3] + [0.25, 0.0, 0.0]])


def obs_of(centres: np.ndarray) -> np.ndarray:
    """The task's observation with these obstacle centres (one obstacle: a (3,) state, as the env holds)."""
    pos = centres[0] if len(centres) == 1 else centres
    return np.asarray(task.step_quantities(CFG, POINTS, COM, QPOS, QVEL, pos, np).obs, dtype=np.float32)


def adapt(obs: np.ndarray, k_env: int, k_policy: int) -> np.ndarray:
    return np.asarray(adapt_observation(obs, k_env, k_policy, CFG.obstacle_radius, CFG.hazard_radius))


def test_three_to_one_is_the_nearest_obstacles_observation():
    got = adapt(obs_of(CENTRES), 3, 1)
    assert got.shape == (task.OBS_SIZE,)
    np.testing.assert_allclose(got, obs_of(CENTRES[[2]]), rtol=0, atol=1e-6)


def test_three_to_two_is_the_two_nearest_nearest_first():
    np.testing.assert_allclose(adapt(obs_of(CENTRES), 3, 2), obs_of(CENTRES[[2, 0]]), rtol=0, atol=1e-6)


def test_one_to_two_pads_with_the_far_obstacle():
    got = adapt(obs_of(CENTRES[[1]]), 1, 2)
    assert got.shape == (task.observation_size(2),)
    # As if the env had a second obstacle at the far centre: its distances from the same link points.
    want = obs_of(np.array([CENTRES[1], FAR_CENTRE]))
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)
    block = got[task.OBS_SIZE :]
    far = np.linalg.norm(POINTS - np.asarray(FAR_CENTRE), axis=-1)
    np.testing.assert_allclose(block[:3], FAR_CENTRE)
    np.testing.assert_allclose(block[3:9], far - CFG.obstacle_radius, rtol=1e-6)
    np.testing.assert_allclose(block[9:15], far - CFG.hazard_radius, rtol=1e-6)
    assert block[3:].min() > 10  # farther than any obstacle in the box can be


def test_two_to_three_sorts_then_pads():
    got = adapt(obs_of(CENTRES[[0, 2]]), 2, 3)
    np.testing.assert_allclose(
        got, obs_of(np.array([CENTRES[2], CENTRES[0], FAR_CENTRE])), rtol=1e-6, atol=1e-5
    )


def test_equal_counts_pass_through():
    obs = obs_of(CENTRES[[0, 2]])
    assert adapt_observation(obs, 2, 2, 0.2, 0.35) is obs


def test_batched_under_jit_matches_row_by_row():
    obs = np.stack([obs_of(CENTRES), obs_of(CENTRES[[1, 0, 2]]), obs_of(CENTRES[[0, 1, 2]] * 0.5)])
    fn = jax.jit(lambda o: adapt_observation(o, 3, 2, CFG.obstacle_radius, CFG.hazard_radius))
    got = np.asarray(fn(obs))
    for i in range(len(obs)):
        np.testing.assert_allclose(got[i], adapt(obs[i], 3, 2), rtol=0, atol=0)


def test_wrong_size_is_an_error():
    with pytest.raises(ValueError, match="observation of size 48"):
        adapt_observation(np.zeros(48, np.float32), 2, 1, 0.2, 0.35)


def test_variant_envs_reset_the_task_fields_and_keep_the_rest():
    trained = EnvConfig(
        obstacle_motion="random_bounce", num_obstacles=2, cost_noise="flip", max_episode_steps=77
    )
    assert generalisation.variant_env(trained, "paper") == EnvConfig(max_episode_steps=77)
    fast = generalisation.variant_env(trained, "random_bounce_fast")
    assert (fast.obstacle_motion, fast.obstacle_speed_range, fast.num_obstacles) == (
        "random_bounce",
        (0.004, 0.016),
        1,
    )
    assert fast.cost_noise == "none" and fast.max_episode_steps == 77
    for name in generalisation.EVAL_VARIANTS:  # every variant is a valid env
        env = generalisation.variant_env(EnvConfig(), name)
        assert dataclasses.replace(env) == env
    assert generalisation.variant_env(EnvConfig(), "position").control == "position"


def test_a_goal_box_training_task_is_evaluated_in_the_default_box():
    trained = EnvConfig(**protocols.RANDOM_MOTION_GOAL, observe_obstacle_velocity=True)
    assert (
        trained.obstacle_high[0] - trained.obstacle_low[0]
        < EnvConfig().obstacle_high[0] - EnvConfig().obstacle_low[0]
    )
    for name in ("paper", "random_bounce", "random_bounce_faster"):
        env = generalisation.variant_env(trained, name)
        assert (env.obstacle_low, env.obstacle_high) == (EnvConfig().obstacle_low, EnvConfig().obstacle_high)
        assert env.observe_obstacle_velocity


def test_bad_variant_names():
    with pytest.raises(generalisation.GeneralisationError, match="unknown variant 'nope'"):
        generalisation.check_variants(["paper", "nope"])
    with pytest.raises(generalisation.GeneralisationError, match="repeated"):
        generalisation.check_variants(["paper", "paper"])


def test_the_evaluation_phase_applies_unless_the_variant_sets_it():
    assert generalisation.variant_env(EnvConfig(), "paper", "random").obstacle_phase == "random"
    assert generalisation.variant_env(EnvConfig(), "orbit", "start").obstacle_phase == "start"
    assert generalisation.variant_env(EnvConfig(), "phase_random", "start").obstacle_phase == "random"
    # A run trained with the velocity observation keeps it on every variant: it is the policy's input.
    trained = EnvConfig(
        obstacle_motion="random_bounce", obstacle_phase="random", observe_obstacle_velocity=True
    )
    for name in generalisation.EVAL_VARIANTS:
        assert generalisation.variant_env(trained, name).observe_obstacle_velocity
    assert set(generalisation.HELD_OUT) <= set(generalisation.EVAL_VARIANTS)
    faster = generalisation.variant_env(EnvConfig(), "random_bounce_faster")
    assert faster.obstacle_speed_bounds[0] > 0.012 - 1e-12  # beyond random_motion's 0.004-0.012


@pytest.mark.parametrize("name", ["orbit", "figure_eight"])
def test_the_periodic_held_out_motions_start_at_every_phase(name: str) -> None:
    """Their paths never come within H of the arm at home, so their evaluation clears no start: 2,048
    random-phase resets under the experiment's evaluation settings fill every twelfth of the period
    evenly (the 0.3 m clearance left a third of the orbit's empty and piled 42% of starts on one)."""
    from mjx_safe_sac.envs.env import SafeReachEnv
    from mjx_safe_sac.training.relabel import obstacle_path

    env_cfg = generalisation.variant_env(EnvConfig(), name, "random", 0.3)
    assert env_cfg.obstacle_start_clearance == 0.0
    env = SafeReachEnv(env_cfg)
    home = np.asarray(task.link_points(env.home_data.xipos, env.home_data.site_xpos, env.index, jax.numpy))
    path = np.asarray(obstacle_path(env_cfg))
    assert np.linalg.norm(path[:, None] - home[None], axis=-1).min() > env_cfg.hazard_radius
    n = 2048
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), n))
    pos = np.asarray(states.info["obstacle_pos"])
    nearest = np.argmin(np.linalg.norm(pos[:, None] - path[None], axis=-1), axis=1)
    counts, _ = np.histogram(nearest, bins=12, range=(0, len(path)))
    assert np.all(np.abs(counts - n / 12) < 5 * np.sqrt(n / 12)), counts


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An experiment-like root holding one finished tiny train.py run (seed 3), on today's defaults."""
    root = tmp_path_factory.mktemp("gen") / "root"
    assert train_main([*tiny_flags(512), "--seed", "3", "--out", str(root / "seed3")]) == 0
    return root


def test_the_command_evaluates_finished_runs_on_each_variant(tiny_root: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "table"
    argv = [str(tiny_root), "--out", str(out), "--variants", "paper", "random_bounce", "--episodes", "4",
            "--num-envs", "2"]  # fmt: skip
    assert generalisation.main(argv) == 0
    table = json.loads((out / generalisation.JSON_FILE).read_text())
    assert table["evaluation"]["episodes"] == 4 and table["evaluation"]["num_envs"] == 2
    (row,) = table["per_seed"]
    assert (
        row["config"] == str(tiny_root)
        and row["seed"] == 3
        and set(row["variants"]) == {"paper", "random_bounce"}
    )
    for variant in ("paper", "random_bounce"):
        summary = json.loads((tiny_root / "seed3" / "generalisation" / f"{variant}.json").read_text())
        assert summary["episodes"] == 4
        assert row["variants"][variant]["success_rate"] == pytest.approx(summary["success_rate"])
    assert "**success %**" in (out / generalisation.MARKDOWN_FILE).read_text()
    # Again: every (run, variant) is read back from its file, not evaluated a second time.
    capsys.readouterr()
    assert generalisation.main(argv) == 0
    assert capsys.readouterr().out.count("done earlier") == 2
    # A file written when the variant was defined otherwise is evaluated again.
    path = tiny_root / "seed3" / "generalisation" / "random_bounce.json"
    stale = json.loads(path.read_text())
    stale["variant_fields"] = {"obstacle_motion": "random_bounce", "obstacle_start_clearance": 0.5}
    path.write_text(json.dumps(stale))
    assert generalisation.main(argv) == 0
    assert capsys.readouterr().out.count("done earlier") == 1
    assert json.loads(path.read_text())["variant_fields"] == {"obstacle_motion": "random_bounce"}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["{root}", "--variants", "spiral"], "unknown variant 'spiral'"),
        (["{root}/missing"], "no such run directory"),
        (["{empty}"], "no run directory"),
        (["{root}", "--episodes", "0"], "--episodes: must be >= 1"),
        (["{root}", "--start-clearance", "nan"], "--start-clearance: must be >= 0"),
    ],
)
def test_bad_input_is_one_line(
    tiny_root: Path, tmp_path: Path, capsys, argv: list[str], message: str
) -> None:
    (tmp_path / "empty").mkdir()
    argv = [a.format(root=tiny_root, empty=tmp_path / "empty") for a in argv]
    with pytest.raises(SystemExit) as exc:
        generalisation.main([*argv, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / generalisation.JSON_FILE).exists()
