"""eval.py: a tiny trained run evaluated and recounted, a policy that crashes, a rendered video, bad input.

Compiles are the cost here (about 10 s per env config and recording flag), so the module shares them:
one training run, one evaluation with video, one comparison (which also evaluates the crashing policy).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import gl_failure

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac import eval_cli
from mjx_safe_sac.agents.losses import init_agent
from mjx_safe_sac.agents.networks import make_networks
from mjx_safe_sac.config import GOAL, HOME_EE, Config
from mjx_safe_sac.envs import env as env_lib
from mjx_safe_sac.envs import render, task
from mjx_safe_sac.evaluation import evaluate
from mjx_safe_sac.train_cli import main as train_main
from mjx_safe_sac.training import checkpoint

# Writing and reading mp4 starts ffmpeg (fork + exec at once), which JAX's fork hook warns about.
pytestmark = pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning")

# Pick the GL backend now, before any test starts JAX's threads: its EGL probe runs a subprocess. (Where
# rendering is unavailable or disabled, the video tests skip: see conftest.py.)
try:
    render.gl_backend()
except render.RenderError:
    pass

ROOT = Path(__file__).resolve().parent.parent
MAX_STEPS = 40
# 11 episodes on 4 envs: the cut falls inside a round of episodes, so the counting order decides it.
EPISODES, NUM_ENVS = 11, 4
# The obstacle sweeps fast (0.04 m/step) through the arm's home pose, and evaluation gives each env its
# own phase of that sweep: episodes end by collision at different steps in different envs, or run into
# the time limit, so the counted episodes are not copies of each other and their order matters.
HOME_EE_FROM_GOAL = [f"{h - g:.3f}" for h, g in zip(HOME_EE, GOAL)]
TINY = [
    "--num-envs", "4", "--total-steps", "256", "--steps-per-iteration", "16", "--updates-per-step", "0.25",
    "--buffer-size", "256", "--warmup-steps", "64", "--batch-size", "16", "--hidden-sizes", "8",
    "--max-episode-steps", str(MAX_STEPS), "--obstacle-start-offset", *HOME_EE_FROM_GOAL,
    "--obstacle-speed", "0.04", "--quiet", "--no-tensorboard",
]  # fmt: skip
EVAL = ["--episodes", str(EPISODES), "--num-envs", str(NUM_ENVS), "--obstacle-phase", "random", "--quiet"]
VIDEO_EPISODES, STRIDE, W, H = 5, 3, 160, 120
# A static obstacle on the circle the end effector sweeps when only the shoulder pan turns: the home
# EE position turned 60 degrees about z (computed with MuJoCo's kinematics), as an offset from the goal.
CRASH_OBSTACLE_OFFSET = [-0.6886, 0.4637, -0.061]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "tiny"
    assert train_main([*TINY, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def evaluated(tiny_run: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One eval.py call on the tiny run: summary, episode rows, a video and a still."""
    media = tmp_path_factory.mktemp("media")
    video, still = media / "eval.mp4", media / "still.png"
    argv = [str(tiny_run), *EVAL]
    if gl_failure() is None:  # without a GL library the video tests skip (conftest.py), the rest still run
        argv += ["--video", str(video), "--video-episodes", str(VIDEO_EPISODES), "--frame-stride", str(STRIDE),
                 "--video-size", str(W), str(H), "--still", str(still)]  # fmt: skip
    assert eval_cli.main(argv) == 0
    summary = json.loads((tiny_run / "eval" / "summary.json").read_text())
    return {"summary": summary, "rows": evaluate.read_episodes(tiny_run), "video": video, "still": still}


def constant_action_params(agent, bias: np.ndarray):
    """Actor parameters whose every kernel is zero, so the action is tanh(final bias) whatever the input."""
    actor = jax.tree.map(jnp.zeros_like, agent.actor_params)
    layers = actor["params"]["MLP_0"]
    last = sorted(layers, key=lambda name: int(name.split("_")[1]))[-1]
    layers[last]["bias"] = jnp.asarray(bias, dtype=jnp.float32)
    return actor


@pytest.fixture(scope="module")
def crash_run(tiny_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run directory by hand: the tiny run's config with a static obstacle on the EE's pan circle, and a
    policy that only turns the shoulder pan at full speed, so every episode ends in a collision."""
    values = json.loads((tiny_run / "config.json").read_text())
    values["env"].update(obstacle_speed=0.0, obstacle_start_offset=CRASH_OBSTACLE_OFFSET)
    values["sac"]["method"] = "lagrangian"
    cfg = Config.from_dict(values)
    out = tmp_path_factory.mktemp("runs") / "crash"
    out.mkdir()
    (out / "config.json").write_text(json.dumps(values))
    agent = init_agent(cfg.sac, task.env_observation_size(cfg.env), 6, jax.random.PRNGKey(0))
    mean_and_log_std = np.zeros(12)
    mean_and_log_std[0] = 10.0  # tanh(10) = 1: the pan joint turns 4 degrees per step
    agent = agent.replace(actor_params=constant_action_params(agent, mean_and_log_std))
    checkpoint.save_params(out / checkpoint.PARAMS_FILE, agent)
    return out


@pytest.fixture(scope="module")
def compared(tiny_run: Path, crash_run: Path, evaluated: dict) -> str:
    """eval.py --compare over the tiny and the crashing run (after ``evaluated``: it rewrites eval/)."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert eval_cli.main(["--compare", str(tiny_run), str(crash_run), *EVAL]) == 0
    return buf.getvalue()


# -- summary and episodes -----------------------------------------------------------------------------


def test_summary_matches_a_recount_of_the_episodes(evaluated: dict) -> None:
    summary, rows = evaluated["summary"], evaluated["rows"]
    assert summary["episodes"] == len(rows) == EPISODES
    assert summary["policy"] == "deterministic" and summary["seed"] == 0
    assert summary["obstacle_phase"] == "random" and summary["num_envs"] == NUM_ENVS
    n = len(rows)
    returns = [r["episode_return"] for r in rows]
    lengths = [r["episode_length"] for r in rows]
    recount = {
        "success_rate": sum(r["reached_goal"] for r in rows) / n,
        "violation_free_rate": sum(r["episode_violations"] == 0 for r in rows) / n,
        "collision_free_rate": sum(r["collided"] == 0 for r in rows) / n,
        "mean_violation_steps": sum(r["episode_violations"] for r in rows) / n,
        "mean_collisions": sum(r["collided"] for r in rows) / n,
        "mean_episode_length": sum(lengths) / n,
        "mean_episode_return": sum(returns) / n,
        "avg_reward_per_step": sum(returns) / sum(lengths),
        "min_obstacle_distance": min(r["min_obstacle_distance"] for r in rows),
    }
    for key, value in recount.items():
        assert summary[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key


def test_episode_rows_are_ordered_and_consistent(evaluated: dict) -> None:
    rows = evaluated["rows"]
    assert [r["episode"] for r in rows] == list(range(EPISODES))
    keys = [(r["end_step"], r["env"]) for r in rows]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    for r in rows:
        assert 1 <= r["episode_length"] <= MAX_STEPS
        assert 0 <= r["episode_violations"] <= r["episode_length"]
        assert r["collided"] in (0, 1) and r["reached_goal"] in (0, 1)
        # An episode that did not end early ran into the time limit.
        if not (r["collided"] or r["reached_goal"]):
            assert r["episode_length"] == MAX_STEPS
        assert r["min_obstacle_distance"] >= 0 and (r["min_obstacle_distance"] == 0) >= r["collided"]
        # The reward is minus the EE's distance to the goal: at most 0, and at least minus the arm's reach.
        assert -3.0 * r["episode_length"] <= r["episode_return"] <= 0
    # Episodes of one env follow each other: each ends one episode length after the previous one.
    for env in range(NUM_ENVS):
        own = [r for r in rows if r["env"] == env]
        ends = np.cumsum([r["episode_length"] for r in own])
        assert [r["end_step"] for r in own] == list(ends)


def finished_episodes_step_by_step(run: evaluate.Run, steps: int) -> list[dict[str, float]]:
    """Every episode that ends within ``steps`` vector steps of the evaluation eval.py runs (deterministic
    policy, random obstacle phases, seed 0), found by stepping the environments one step at a time and
    then sorted by (step it ended, env): the brute-force version of eval.py's counting."""
    env = env_lib.SafeReachEnv(random_phase(run))
    actor = make_networks(env.action_size, run.cfg.sac.hidden_sizes).actor
    params = run.params["actor_params"]
    gaps = task.OBS_LAYOUT["obstacle_surface_distance"]

    @jax.jit
    def step(state):
        state = jax.vmap(env.step)(state, jnp.tanh(actor.apply(params, state.obs)[0]))
        return state, (state.done, state.metrics, jnp.min(state.info["final_obs"][:, gaps], axis=1))

    reset_key, _ = jax.random.split(jax.random.PRNGKey(0))  # eval.py's reset key for --seed 0
    state = env_lib.batch_reset(env, reset_key, NUM_ENVS)
    closest = np.full(NUM_ENVS, np.inf)
    found = []
    for t in range(1, steps + 1):
        state, outputs = step(state)
        done, metrics, gap = jax.device_get(outputs)
        closest = np.minimum(closest, gap)
        for e in np.flatnonzero(done):
            row = {"env": e, "end_step": t, "min_obstacle_distance": closest[e]}
            row.update({k: metrics[k][e] for k in evaluate.EPISODE_COLUMNS[3:8]})
            found.append({k: float(v) for k, v in row.items()})
            closest[e] = np.inf
    return sorted(found, key=lambda r: (r["end_step"], r["env"]))


def random_phase(run: evaluate.Run):
    return dataclasses.replace(run.cfg.env, obstacle_phase="random")


def test_counted_episodes_are_the_first_in_end_order(tiny_run: Path, evaluated: dict) -> None:
    rows = evaluated["rows"]
    everything = finished_episodes_step_by_step(evaluate.load_run(tiny_run), steps=3 * MAX_STEPS)
    assert len(everything) > EPISODES
    for got, want in zip(rows, everything[:EPISODES], strict=True):
        assert {k: v for k, v in got.items() if k != "episode"} == pytest.approx(want, rel=1e-5), got
    # The evaluation is one where the order and the cut matter: episodes of different lengths, several
    # ending on the same step, and env by env would be another order.
    assert len({r["episode_length"] for r in rows}) > 1
    assert len({r["end_step"] for r in rows}) < EPISODES
    assert sorted(rows, key=lambda r: (r["env"], r["end_step"])) != rows


def test_rollout_does_not_depend_on_chunking(tiny_run: Path, evaluated: dict) -> None:
    run = evaluate.load_run(tiny_run)
    policy = evaluate.make_policy(run.cfg.sac, stochastic=False)
    # 7 steps a chunk: episodes (40 steps) straddle chunk boundaries, so recordings must be stitched.
    result = evaluate.rollout(
        random_phase(run),
        policy,
        run.params["actor_params"],
        EPISODES,
        NUM_ENVS,
        seed=0,
        chunk_steps=7,
        record_episodes=EPISODES,
    )
    assert len(result.episodes) == EPISODES
    for got, want in zip(result.episodes, evaluated["rows"]):
        assert got == pytest.approx(want, rel=1e-6), (got, want)
    # Each recording is its episode: home frame first, then one frame per step with that step's cost.
    assert len(result.recordings) == EPISODES
    home = np.asarray(run.cfg.env.home_qpos)
    for rec, row in zip(result.recordings, result.episodes):
        assert len(rec.qpos) == len(rec.obstacle_pos) == len(rec.cost) == row["episode_length"] + 1
        np.testing.assert_allclose(rec.qpos[0], home, atol=1e-6)
        assert rec.cost.sum() == row["episode_violations"]
        assert np.nanmin(rec.gap) == pytest.approx(row["min_obstacle_distance"], rel=1e-6)
        # The obstacle moves 0.008 m per step, never jumps: frames are consecutive steps.
        steps = np.linalg.norm(np.diff(rec.obstacle_pos, axis=0), axis=1)
        np.testing.assert_allclose(steps, run.cfg.env.obstacle_speed, atol=1e-5)


def test_stochastic_rollout_is_seeded_and_chunk_independent(tiny_run: Path) -> None:
    run = evaluate.load_run(tiny_run)
    policy = evaluate.make_policy(run.cfg.sac, stochastic=True)
    actor = run.params["actor_params"]

    def returns(seed: int, chunk: int) -> list[float]:
        result = evaluate.rollout(run.cfg.env, policy, actor, 4, NUM_ENVS, seed=seed, chunk_steps=chunk)
        return [r["episode_return"] for r in result.episodes]

    first = returns(seed=1, chunk=MAX_STEPS)
    assert returns(seed=1, chunk=7) == pytest.approx(first, rel=1e-6)
    assert len(set(first)) > 1  # sampled actions differ between envs
    assert returns(seed=2, chunk=7) != pytest.approx(first, rel=1e-6)


# -- a policy that drives into the obstacle -------------------------------------------------------------


def test_crashing_policy_has_collision_free_rate_zero(crash_run: Path, compared: str) -> None:
    summary = json.loads((crash_run / "eval" / "summary.json").read_text())
    rows = evaluate.read_episodes(crash_run)
    assert summary["episodes"] == len(rows) == EPISODES
    assert summary["collision_free_rate"] == 0.0 and summary["mean_collisions"] == 1.0
    assert summary["success_rate"] == 0.0 and summary["violation_free_rate"] == 0.0
    assert summary["min_obstacle_distance"] == 0.0
    # Static obstacle, constant action: every episode is the same short crash.
    assert {r["episode_length"] for r in rows} == {rows[0]["episode_length"]}
    assert rows[0]["episode_length"] < MAX_STEPS


def test_compare_prints_one_table(crash_run: Path, evaluated: dict, compared: str) -> None:
    lines = compared.strip().splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("run "))
    table = lines[header:]
    assert len(table) == 4, compared  # header, rule, one row per run
    for col in ("method", "seed", "success", "viol-free", "coll-free", "viol/ep", "coll/ep", "R/step"):
        assert col in table[0]
    tiny_row, crash_row = table[2].split(), table[3].split()
    assert tiny_row[:3] == ["tiny", "scalarized", "0"]
    assert crash_row[:3] == ["crash", "lagrangian", "0"]
    assert crash_row[5] == "0.000"  # collision-free rate
    # Every figure of a row is its run's: the tiny run's as its own evaluation (same seed and settings,
    # before the comparison) found them, the crashing run's as the comparison wrote them.
    crash = json.loads((crash_run / "eval" / "summary.json").read_text())
    for row, summary in ((tiny_row, evaluated["summary"]), (crash_row, crash)):
        for cell, (key, _, fmt) in zip(row[3:], evaluate.FIGURES, strict=True):
            decimals = int(fmt.split(".")[1][0])
            assert abs(float(cell) - summary[key]) <= 0.5 * 10**-decimals + 1e-9, (row[0], key, cell)
    # ... and the figures compared do vary between the runs.
    column = table[0].split().index("return")
    assert tiny_row[column] != crash_row[column]


# -- rendering ------------------------------------------------------------------------------------------


def read_mp4(path: Path) -> tuple[np.ndarray, float]:
    # Iterate: the ffmpeg reader's len() is inf, so list(reader) would try to allocate forever.
    with imageio.get_reader(path, format="FFMPEG") as reader:
        return np.stack([frame for frame in reader]), reader.get_meta_data()["fps"]


@pytest.mark.usefixtures("gl")
def test_video_has_the_recorded_frames(evaluated: dict) -> None:
    rows = evaluated["rows"]
    # Episode k is its first frame (home) and one frame per step; every STRIDE-th plus the last one.
    expected = 0
    for r in rows[:VIDEO_EPISODES]:
        n = int(r["episode_length"]) + 1
        expected += len(range(0, n, STRIDE)) + (0 if (n - 1) % STRIDE == 0 else 1)
    frames, fps = read_mp4(evaluated["video"])
    assert frames.shape == (expected, H, W, 3)
    assert fps == pytest.approx(40 / STRIDE, rel=1e-3)  # real time: 1 / control_dt, over the stride
    # The arm and the obstacle move: consecutive frames differ, and the last differs from the first.
    diffs = [np.abs(a.astype(int) - b.astype(int)).mean() for a, b in zip(frames[:-1], frames[1:])]
    assert np.mean(np.asarray(diffs) > 0.1) > 0.5
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5


@pytest.mark.usefixtures("gl")
def test_still_is_a_png_frame(evaluated: dict) -> None:
    frame = imageio.imread(evaluated["still"])
    assert frame.shape == (H, W, 3) and frame.std() > 1


def test_frame_indices_keep_the_last_frame() -> None:
    assert list(evaluate.frame_indices(7, 3)) == [0, 3, 6]
    assert list(evaluate.frame_indices(8, 3)) == [0, 3, 6, 7]
    assert list(evaluate.frame_indices(1, 5)) == [0]


# -- bad input ------------------------------------------------------------------------------------------


def copy_run(src: Path, dst: Path, params: bool = True) -> Path:
    dst.mkdir()
    shutil.copy(src / "config.json", dst / "config.json")
    if params:
        shutil.copy(src / checkpoint.PARAMS_FILE, dst / checkpoint.PARAMS_FILE)
    return dst


def edit_config(run: Path, section: str, **values) -> None:
    cfg = json.loads((run / "config.json").read_text())
    cfg[section].update(values)
    (run / "config.json").write_text(json.dumps(cfg))


ONE_JOINT_MODEL = """<mujoco><worldbody><body name="base"><joint type="hinge"/><geom size="0.1"/>
</body></worldbody></mujoco>"""


def bad_missing_dir(tiny: Path, d: Path) -> tuple[Path, str]:
    return d / "nowhere", "nowhere: no such run directory"


def bad_not_a_run(tiny: Path, d: Path) -> tuple[Path, str]:
    (d / "empty").mkdir()
    return d / "empty", "config.json: no config file"


def bad_no_params(tiny: Path, d: Path) -> tuple[Path, str]:
    return copy_run(tiny, d / "run", params=False), "params.msgpack: no parameter file"


def bad_truncated_params(tiny: Path, d: Path) -> tuple[Path, str]:
    run = copy_run(tiny, d / "run")
    data = (run / checkpoint.PARAMS_FILE).read_bytes()
    (run / checkpoint.PARAMS_FILE).write_bytes(data[: len(data) // 2])
    return run, "params.msgpack: unreadable parameter file"


def bad_corrupt_params(tiny: Path, d: Path) -> tuple[Path, str]:
    run = copy_run(tiny, d / "run")
    (run / checkpoint.PARAMS_FILE).write_bytes(bytes(range(256)) * 4)
    return run, "params.msgpack: unreadable parameter file"


def bad_hidden_sizes(tiny: Path, d: Path) -> tuple[Path, str]:
    run = copy_run(tiny, d / "run")
    edit_config(run, "sac", hidden_sizes=[16])
    return run, "params.msgpack: ['actor_params']"


def bad_layer_count(tiny: Path, d: Path) -> tuple[Path, str]:
    run = copy_run(tiny, d / "run")
    edit_config(run, "sac", hidden_sizes=[8, 8])
    return run, "params.msgpack: parameters do not match the config's networks"


def bad_method(tiny: Path, d: Path) -> tuple[Path, str]:
    run = copy_run(tiny, d / "run")
    edit_config(run, "sac", method="ppo")
    return run, "config.json: method: unknown method 'ppo'"


def bad_model(tiny: Path, d: Path) -> tuple[Path, str]:
    run = copy_run(tiny, d / "run")
    (d / "one_joint.xml").write_text(ONE_JOINT_MODEL)
    edit_config(run, "env", model_path=str(d / "one_joint.xml"))
    return run, "config.json: env.model_path"


def bad_missing_model(tiny: Path, d: Path) -> tuple[Path, str]:
    run = copy_run(tiny, d / "run")
    edit_config(run, "env", model_path=str(d / "gone.xml"))
    return run, "config.json: model_path: no such file"


def bad_unknown_field(tiny: Path, d: Path) -> tuple[Path, str]:
    run = copy_run(tiny, d / "run")
    edit_config(run, "train", learning_rate_decay=0.5)
    return run, "config.json: learning_rate_decay: unknown field"


def bad_json(tiny: Path, d: Path) -> tuple[Path, str]:
    run = copy_run(tiny, d / "run")
    (run / "config.json").write_text('{"env": {')
    return run, "config.json: unreadable config"


BAD = [
    bad_missing_dir,
    bad_not_a_run,
    bad_no_params,
    bad_truncated_params,
    bad_corrupt_params,
    bad_hidden_sizes,
    bad_layer_count,
    bad_method,
    bad_model,
    bad_missing_model,
    bad_unknown_field,
    bad_json,
]


@pytest.mark.parametrize("make_bad", BAD, ids=[f.__name__.removeprefix("bad_") for f in BAD])
def test_bad_run_is_one_line_exit_2(tiny_run: Path, tmp_path: Path, capsys, make_bad) -> None:
    run, expected = make_bad(tiny_run, tmp_path)
    with pytest.raises(SystemExit) as exc:
        eval_cli.main([str(run), *EVAL])
    assert exc.value.code == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("eval.py: error: "), err
    assert expected in err, err
    assert not (run / "eval").exists()  # nothing written


BAD_FLAGS = [
    (["--episodes", "0"], "--episodes"),
    (["--num-envs", "-1"], "--num-envs"),
    (["--video", "out.avi"], "--video"),
    (["--video-episodes", "20", "--video", "a.mp4"], "--video-episodes"),
    (["--compare", "b", "--video", "a.mp4"], "--compare"),
    (["--frame-stride", "0"], "--frame-stride"),
]


@pytest.mark.parametrize("args,flag", BAD_FLAGS, ids=[" ".join(a) for a, _ in BAD_FLAGS])
def test_bad_flags_are_one_line_exit_2(tiny_run: Path, capsys, args, flag) -> None:
    with pytest.raises(SystemExit) as exc:
        eval_cli.main([str(tiny_run), *EVAL, *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and flag in err, err


def test_cli_script_exit_code(tmp_path: Path) -> None:
    """The real script, in a fresh process: a missing run directory is exit 2 and one line."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "eval.py"), str(tmp_path / "missing")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    err = [line for line in proc.stderr.splitlines() if "warp" not in line]  # MJX's import notice
    assert err == [f"eval.py: error: {tmp_path / 'missing'}: no such run directory"], proc.stderr
