"""experiments.py: a tiny compare end to end, the vmapped seeds against single runs, bad input, --help."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
import xla_env

import mjx_safe_sac  # noqa: F401
from mjx_safe_sac import plots, protocols, tables
from mjx_safe_sac.config import Config, EnvConfig, SACConfig
from mjx_safe_sac.envs import task
from mjx_safe_sac.evaluation import evaluate
from mjx_safe_sac.experiments import build_parser, main, plan_from_args
from mjx_safe_sac.training import checkpoint, periodic_eval
from mjx_safe_sac.training.experiment_plan import EXPERIMENTS, PlanError, episodes_step_bound, parse_seeds
from mjx_safe_sac.training.experiment_runner import code_version, cpu_info
from mjx_safe_sac.training.metrics import EXPERIMENT_FILE, read_episodes, read_metrics
from mjx_safe_sac.training.train import completed_episodes, make_trainer

ROOT = Path(__file__).resolve().parent.parent
# 4 envs, 100-step time limit: every env ends an episode at least every 100 steps, so 12 episodes per seed
# take at most 1,200 env steps (1,216: whole iterations of 64); it must stop there, before the 2,048 cap.
TINY = [
    "--num-envs", "4", "--total-steps", "2048", "--episodes", "12", "--steps-per-iteration", "16",
    "--updates-per-step", "1", "--buffer-size", "2048", "--warmup-steps", "256", "--batch-size", "32",
    "--hidden-sizes", "16", "16", "--max-episode-steps", "100",
]  # fmt: skip
TIMING_KEYS = {"env_steps_per_s", "updates_per_s", "wall_time"}


@pytest.fixture(scope="module")
def tiny_compare(tmp_path_factory):
    root = tmp_path_factory.mktemp("exp") / "compare"
    assert main(["compare", "--seeds", "2", *TINY, "--out", str(root), "--quiet"]) == 0
    return root


def test_compare_writes_experiment_and_runs(tiny_compare):
    record = json.loads((tiny_compare / EXPERIMENT_FILE).read_text())
    assert record["experiment"] == "compare" and record["status"] == "done"
    assert record["stop"] == {"episodes": 12, "total_steps": 2048}
    assert [c["name"] for c in record["configurations"]] == ["scalarized", "lagrangian"]
    assert record["machine"]["cpu_count"] >= 1 and record["wall_clock_s"] > 0
    assert {k: record["machine"][k] for k in ("cpu_model", "cpu_simd")} == cpu_info()  # this machine's CPU
    assert record["machine"]["code_version"] == code_version()  # the checkout's commit (None outside git)
    for conf in record["configurations"]:
        assert conf["status"] == "done" and conf["reached_episodes"]
        assert conf["wall_clock_s"] >= conf["train_s"] + conf["compile_s"] > 0
        assert all(e >= 12 for e in conf["episodes_per_seed"])
        # Each seed stopped on its own episodes (1,200 env steps at most, rounded up to an iteration).
        assert all(s <= 1216 for s in conf["env_steps_per_seed"])
        assert max(conf["env_steps_per_seed"]) == conf["iterations"] * 64
        assert conf["runs"] == [f"{conf['name']}/seed0", f"{conf['name']}/seed1"]
        for seed, rel in enumerate(conf["runs"]):
            run = tiny_compare / rel
            cfg = Config.from_dict(json.loads((run / "config.json").read_text()))
            assert cfg.train.seed == seed and cfg.sac.method == conf["name"]
            assert cfg.train.total_steps == conf["env_steps_per_seed"][seed]  # what it ran
            rows = read_metrics(run)
            assert len(rows) == cfg.train.num_iterations
            assert rows[-1]["cum_episodes"] == len(read_episodes(run)) == conf["episodes_per_seed"][seed]
            # It left the program at the first iteration at which it had its 12 episodes.
            assert rows[-1]["cum_episodes"] >= 12 and (len(rows) == 1 or rows[-2]["cum_episodes"] < 12)
            assert TIMING_KEYS <= rows[-1].keys()
            params = checkpoint.load_params(
                run / checkpoint.PARAMS_FILE, cfg.sac, task.env_observation_size(cfg.env), 6
            )
            assert set(params) >= {"actor_params", "lagrange_multiplier"}


def single_run(cfg: Config) -> tuple[list[dict], list[dict], object]:
    """The single-run path, as train_cli runs it: make_trainer, jit, donate, one seed."""
    trainer = make_trainer(cfg)
    init = jax.jit(trainer.init)
    iteration = jax.jit(trainer.iteration, donate_argnums=0)
    state = init(jax.random.PRNGKey(cfg.train.seed))
    rows, episodes = [], []
    for _ in range(cfg.train.num_iterations):
        before = int(state.env_steps)
        state, metrics, eps = iteration(state)
        metrics, eps = jax.device_get((metrics, eps))
        rows.append(metrics)
        episodes += completed_episodes(eps, before, cfg.train.num_envs)
    return rows, episodes, state.agent


def test_each_seed_keeps_its_evaluated_policies(tmp_path):
    root = tmp_path / "kept"
    argv = ["compare", "--methods", "scalarized", "--seeds", "2", *TINY, "--eval-every", "512",
            "--eval-batch", "2", "--keep-eval-policies", "true", "--out", str(root), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    for seed in (0, 1):
        run = root / "scalarized" / f"seed{seed}"
        evaluated = [r["env_steps"] for r in read_metrics(run) if "eval/goal_rate" in r]
        kept = sorted(int(p.name) for p in (run / "evals").iterdir())
        assert kept == evaluated and len(kept) >= 2
        # Each kept policy is its own seed's slice of the vmapped state: evaluated again alone, it scores
        # what the run logged for that seed at that evaluation.
        cfg = Config.from_dict(json.loads((run / "config.json").read_text()))
        evaluate_one = jax.jit(periodic_eval.make_evaluate(cfg))
        logged = {r["env_steps"]: r for r in read_metrics(run) if "eval/goal_rate" in r}
        for steps in kept:
            params = checkpoint.load_params(
                run / "evals" / str(steps) / "params.msgpack", cfg.sac, task.env_observation_size(cfg.env), 6
            )
            got = evaluate_one(params["actor_params"], periodic_eval.eval_key(seed, steps))
            for k in ("eval/goal_rate", "eval/episode_length", "eval/episode_return"):
                assert float(got[k]) == pytest.approx(logged[steps][k], rel=1e-4, abs=1e-4), (seed, steps, k)


def test_vmapped_seeds_match_single_runs(tiny_compare):
    """Same seeds one at a time through the single-run path: the same run, to float32 rounding.

    Not bit-identical: the initial states are (experiments.py builds them with the same jitted init), and
    so is every env step until the first gradient update, but XLA:CPU fuses the update differently once it
    has a seed axis (fusion and reduction order depend on the shapes), so parameters drift by a few ulps
    from the first update on. Each op alone (matmul, grads, Adam) is bit-identical under vmap here. This
    run is short enough (16 learning iterations, 256 updates) for the drift to stay within the tolerance;
    RL amplifies it, so a full-size run and its single-run replay part ways after some tens of learning
    iterations (measured: episode counts differ from iteration 30 of 320 at 64 envs).
    """
    for seed in (0, 1):
        run = tiny_compare / "scalarized" / f"seed{seed}"
        cfg = Config.from_dict(json.loads((run / "config.json").read_text()))
        rows, episodes, agent = single_run(cfg)
        logged = read_metrics(run)
        assert len(rows) == len(logged)
        for i, (want, got) in enumerate(zip(rows, logged, strict=True)):
            assert set(got) - TIMING_KEYS == set(want), i
            for k, v in want.items():
                np.testing.assert_allclose(got[k], v, rtol=2e-4, atol=2e-5, err_msg=f"iteration {i + 1} {k}")
        # Discrete outcomes identical: same episodes ending at the same steps with the same outcome.
        logged_eps = read_episodes(run)
        assert len(logged_eps) == len(episodes)
        for want, got in zip(episodes, logged_eps):
            for k in ("env_steps", "env", "episode_length", "episode_violations", "collided", "reached_goal"):
                assert got[k] == want[k], k
            np.testing.assert_allclose(got["episode_return"], want["episode_return"], rtol=1e-4)
        params = checkpoint.load_params(
            run / checkpoint.PARAMS_FILE, cfg.sac, task.env_observation_size(cfg.env), 6
        )
        for a, b in zip(
            jax.tree.leaves(params), jax.tree.leaves(checkpoint.policy_params(agent)), strict=True
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-5)


def test_seeds_sharded_over_two_devices_match_one_device(tiny_compare, tmp_path):
    """Three seeds (an uneven count: padded to four) sharded over two XLA host devices, in a fresh process
    that has them: the same runs as the single-device vmap, to float32 rounding."""
    root = tmp_path / "sharded"
    env = xla_env.with_devices(2)
    cmd = [sys.executable, "-m", "mjx_safe_sac.experiments", "compare", "--methods", "scalarized"]
    proc = subprocess.run(
        [*cmd, "--seeds", "3", *TINY, "--out", str(root), "--quiet"],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    record = json.loads((root / EXPERIMENT_FILE).read_text())
    assert record["machine"]["local_devices"] == 2
    assert (record["configurations"][0]["devices"], record["configurations"][0]["seed_slots"]) == (2, 4)
    assert sorted(p.name for p in (root / "scalarized").iterdir()) == ["seed0", "seed1", "seed2"]
    for seed in (0, 1):
        one, two = tiny_compare / "scalarized" / f"seed{seed}", root / "scalarized" / f"seed{seed}"
        for want, got in zip(read_metrics(one), read_metrics(two), strict=True):
            for k in ("lagrange_multiplier", "critic_loss", "cum_violations", "cum_episodes"):
                np.testing.assert_allclose(got[k], want[k], rtol=2e-4, atol=2e-5, err_msg=k)
        for want, got in zip(read_episodes(one), read_episodes(two), strict=True):
            for k in ("env_steps", "env", "episode_length", "episode_violations", "collided", "reached_goal"):
                assert got[k] == want[k], k


def test_plots_from_the_compare(tiny_compare, tmp_path, capsys):
    out = tmp_path / "figures"
    assert plots.main([str(tiny_compare), "--out", str(out), "--window", "4"]) == 0
    assert "warning" not in capsys.readouterr().err  # every run cut to the target of 12 episodes quietly
    for name in ("reward.png", "violations.png", "collisions.png", "success.png", "lambda.png"):
        assert (out / name).stat().st_size > 10_000, name
    summary = (out / "summary.md").read_text()
    assert (
        "first 12 training episodes" in summary
        and "scalarized + LM" in summary
        and "LM (lagrangian)" in summary
    )


def test_dry_run_prints_runs_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert (
        main(["alpha_sweep", "--seeds", "0,3", "--dry-run", "--out", str(out), "--method", "lagrangian"]) == 0
    )
    text = capsys.readouterr().out
    assert "5 configurations x 2 seeds = 10 runs" in text
    assert "6,000 episodes per seed" in text  # the paper's Table 2 budget is the default
    for alpha in ("0.05", "0.1", "0.2", "0.3", "0.4"):
        assert str(out / f"lagrangian-alpha{alpha}" / "seed3") in text
    assert not out.exists()


def test_safe_scaling_plan_crosses_methods_and_env_counts(tmp_path, capsys):
    out = tmp_path / "scaling"
    argv = ["safe_scaling", "--seeds", "3", "--env-counts", "16", "1024", "--dry-run", "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "4 configurations x 3 seeds = 12 runs" in text
    # Each configuration's cap follows its own env count (5,000 episodes by default).
    for method in ("scalarized", "lagrangian"):
        assert f"{method}-envs16: num_envs=16" in text and f"{method}-envs1024: num_envs=1024" in text
    assert f"{episodes_step_bound(5000, 16, 3000):,} env steps at most" in text
    assert f"{episodes_step_bound(5000, 1024, 3000):,} env steps at most" in text
    assert main([*argv[:-2], "--methods", "lagrangian", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 configurations" in text and "scalarized" not in text
    assert not out.exists()


def test_episode_bound_and_seeds():
    assert episodes_step_bound(10_000, 64, 3000) == 157 * 3000 * 64
    assert parse_seeds(["5"]) == (0, 1, 2, 3, 4)
    assert parse_seeds(["0", "3", "7"]) == parse_seeds(["0,3,7"]) == (0, 3, 7)
    assert parse_seeds(["7,"]) == (7,)
    with pytest.raises(PlanError, match="--seeds"):
        parse_seeds(["1,1"])


BAD = [
    (["compare", "--seeds", "0"], "--seeds"),
    (["compare", "--seeds", "a"], "--seeds"),
    (["compare", "--seeds", "2,2"], "--seeds"),
    (["compare", "--episodes", "0"], "--episodes"),
    (["compare", "--total-steps", "-5"], "--total-steps"),
    (["compare", "--num-envs", "0"], "--num-envs"),
    (["compare", "--batch-size", "400000"], "--batch-size"),
    (["compare", "--methods", "ppo"], "--methods"),
    (["compare", "--methods", "scalarized", "scalarized"], "--methods"),
    (["compare", "--learning-rate", "nan"], "--learning-rate"),
    (["alpha_sweep", "--alphas", "-1"], "--alphas"),
    (["alpha_sweep", "--alpha", "0.1"], "--alpha"),  # no abbreviation of --alphas
    (["compare", "--episode", "3"], "--episode"),
    (["cost_limit_sweep", "--cost-limits", "inf"], "--cost-limits"),
    (["cost_limit_sweep", "--method", "ppo"], "--method"),
    (["safe_scaling", "--env-counts", "0"], "--env-counts"),
    (["safe_scaling", "--method", "lagrangian"], "--method"),  # its methods are --methods
    (["nonsense"], "nonsense"),
    (["generalisation", "--variants", "paper", "nope"], "--variants"),
    (["generalisation", "--variants", "paper", "paper"], "--variants"),
    (["generalisation", "--eval-episodes", "0"], "--eval-episodes"),
    (["generalisation", "--num-obstacles", "2"], "--num-obstacles"),  # the training tasks set it
    (["generalisation", "--evaluate-only"], "--out"),  # --out is an empty directory: no experiment
]


@pytest.mark.parametrize("args,flag", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, args, flag):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main([*args, "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and flag in err, err
    assert not out.exists()


def test_refuses_an_existing_experiment(tmp_path, capsys):
    (tmp_path / EXPERIMENT_FILE).write_text("{}")
    with pytest.raises(SystemExit) as exc:
        main(["compare", "--out", str(tmp_path)])
    assert exc.value.code == 2 and "already holds an experiment" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == [EXPERIMENT_FILE]


def test_help_documents_every_option():
    def help_text(*args: str) -> str:
        cmd = [sys.executable, "-m", "mjx_safe_sac.experiments", *args, "--help"]
        return subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT).stdout

    top = help_text()
    for name in ("compare", "alpha_sweep", "cost_limit_sweep"):
        assert name in top
    text = help_text("compare")
    for option in ("--methods", "--seeds", "--episodes", "--total-steps", "--out", "--dry-run", "--quiet",
                   "--tensorboard", "--num-envs", "--updates-per-step", "--alpha", "--cost-limit",
                   "--hidden-sizes", "--max-episode-steps", "--buffer-size", "--warmup-steps"):  # fmt: skip
        assert option in text, option
    assert "--method " not in text and "--seed " not in text
    sweep = help_text("alpha_sweep")
    assert "--alphas" in sweep and "--method" in sweep and "--alpha " not in sweep
    assert "--cost-limits" in help_text("cost_limit_sweep")


def test_ablation_plan_sets_each_factor(tmp_path):
    args = build_parser().parse_args(["ablation", "--seeds", "1", "--out", str(tmp_path / "a")])
    configs = {g.name: g.config for g in plan_from_args(args).groups}
    base = configs["scalarized-defaults"]
    assert base.sac == SACConfig() and base.env == EnvConfig()  # the defaults, as built from no flags
    assert "scalarized-lm_x10" not in configs  # x10 scales LM's lambda term only
    assert configs["lagrangian-lm_x10"].sac.lambda_term_scale == 10.0
    assert configs["scalarized-lambda_clock_update"].sac.lambda_clock == "update"
    assert base.sac.cost_critic_bound and not configs["lagrangian-critic_unbounded"].sac.cost_critic_bound
    assert configs["scalarized-utd_1_8"].train.updates_per_vector_step == 8.0  # 64 envs: 1 per 8 env steps
    assert configs["scalarized-utd_1_1"].train.updates_per_vector_step == 64.0
    assert configs["lagrangian-entropy_joint"].sac.entropy_units == "joint"
    assert configs["lagrangian-goal_shell"].env.goal_shell_radius == 0.08
    assert configs["scalarized-phase_random"].env.obstacle_phase == "random"
    start = configs["lagrangian-start_paper"]
    assert (start.sac.lambda_init, start.sac.lambda_min, start.train.early_env_steps) == (-10.0, None, 0)
    assert configs["lagrangian-paper"].env.max_episode_steps == 5000
    assert configs["scalarized-paper"].sac.hidden_sizes == (128, 128, 128)


def test_ablation_runs_and_tabulates(tmp_path):
    """A tiny ablation run (two factors, LM, one seed): the plots' ablation table recounted from the run's
    own episode rows, and the groups labelled by their factor (the paper protocol differs in ~10 fields,
    too many to list in a legend)."""
    root = tmp_path / "ablation"
    argv = ["ablation", "--methods", "lagrangian", "--factors", "lm_x10", "paper", "--seeds", "1"]
    assert main([*argv, *TINY, "--out", str(root), "--quiet"]) == 0
    run = root / "lagrangian-lm_x10" / "seed0"
    assert Config.from_dict(json.loads((run / "config.json").read_text())).sac.lambda_term_scale == 10.0
    groups, _ = plots.load_groups([root])
    assert sorted(g.label for g in groups) == ["lagrangian-lm_x10", "lagrangian-paper"]
    table = tables.ablation_markdown(groups, 12)
    episodes = read_episodes(run)[:12]
    collisions = sum(int(r["collided"]) for r in episodes)
    violations = sum(r["episode_violations"] for r in episodes)
    row = next(line for line in table.splitlines() if line.startswith("| lm_x10 |"))
    assert f"| - | - | {collisions:,} [{collisions:,}, {collisions:,}] | {violations:,.0f} [" in row, row


def test_multiplier_and_per_link_plans_set_only_their_field(tmp_path):
    def configs(argv):
        args = build_parser().parse_args([*argv, "--seeds", "1", "--out", str(tmp_path / argv[0])])
        return {g.name: g.config for g in plan_from_args(args).groups}

    rules = configs(["multipliers", "--method", "lagrangian", "--protocol", "paper"])
    assert list(rules) == ["lagrangian-gradient", "lagrangian-pid", "lagrangian-augmented"]
    assert [c.sac.multiplier for c in rules.values()] == ["gradient", "pid", "augmented"]
    paper = protocols.apply(Config(), "paper", "lagrangian")
    for cfg in rules.values():  # the protocol's settings, the rule apart
        assert cfg.env == paper.env and cfg.sac.lambda_term_scale == 10.0
    forms = configs(["per_link"])
    assert [c.sac.per_link_lambda for c in forms.values()] == [False, True]
    assert forms["scalarized-scalar"].sac == SACConfig()
    with pytest.raises(SystemExit):  # the experiment sets the rule itself
        build_parser().parse_args(["multipliers", "--multiplier", "pid"])


def test_multipliers_runs_and_its_table_recounts_the_episodes(tmp_path):
    """A tiny multipliers run (gradient and PID, one seed): the PID run's lambda never goes below 0 (the
    gradient rule's starts at the paper's -10, with no floor), and the table's totals are the runs' own
    episode rows."""
    root = tmp_path / "multipliers"
    argv = [
        "multipliers",
        "--rules",
        "gradient",
        "pid",
        "--seeds",
        "1",
        "--lambda-init",
        "-10",
        "--lambda-min",
        "none",
    ]
    assert main([*argv, *TINY, "--out", str(root), "--quiet"]) == 0
    lambdas = {
        rule: [row["lagrange_multiplier"] for row in read_metrics(root / f"scalarized-{rule}" / "seed0")]
        for rule in ("gradient", "pid")
    }
    assert min(lambdas["pid"]) >= 0.0 and min(lambdas["gradient"]) < -9.0
    groups, _ = plots.load_groups([root])
    table = tables.multiplier_markdown(groups, 12)
    for rule in ("gradient", "pid"):
        episodes = read_episodes(root / f"scalarized-{rule}" / "seed0")[:12]
        violations = sum(r["episode_violations"] for r in episodes)
        row = next(line for line in table.splitlines() if line.startswith(f"| multiplier = {rule} |"))
        assert f"| 1 | {violations:,.0f} [{violations:,.0f}, {violations:,.0f}] | " in row, row
        if rule == "gradient":  # the reference row: +0%, or "-" where it had no violations to compare with
            assert ("| +0% |" if violations else "| - |") in row, row


def test_safe_scaling_runs_and_its_table_recounts_the_episodes(tmp_path):
    """A tiny safe_scaling run (scalarized, 4 and 8 envs, the automatic update ratio): the scaling table
    and figure come out, and the table's collisions are the runs' own episode rows, cut at the method's
    shortest run."""
    root = tmp_path / "scaling"
    # TINY without its env count and iteration shape: those are the experiment's and the automatic ones.
    tiny = [*TINY[2:6], *TINY[10:]]
    argv = ["safe_scaling", "--methods", "scalarized", "--env-counts", "4", "8", "--seeds", "1"]
    assert main([*argv, *tiny, "--out", str(root), "--quiet"]) == 0
    runs = {n: root / f"scalarized-envs{n}" / "seed0" for n in (4, 8)}
    for n, run in runs.items():
        tc = Config.from_dict(json.loads((run / "config.json").read_text())).train
        assert tc.num_envs == n and tc.updates_per_iteration * 64 == tc.env_steps_per_iteration  # 1 per 64
    out = tmp_path / "figures"
    assert plots.main([str(root), "--out", str(out), "--window", "4"]) == 0
    assert (out / "scaling.png").stat().st_size > 10_000
    summary = (out / "summary.md").read_text()
    cut = min(12, *(len(read_episodes(run)) for run in runs.values()))  # the target, all runs reached it
    for n, run in runs.items():
        collisions = sum(int(r["collided"]) for r in read_episodes(run)[:cut])
        row = next(line for line in summary.splitlines() if line.startswith(f"| scalarized + LM | {n} | 1 |"))
        assert f"| {cut:,} |" in row and f"| {collisions} [{collisions}, {collisions}] |" in row, row


def _rows_without_timing(path: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k not in TIMING_KEYS} for line in path.open()]


def test_a_killed_experiment_resumes_to_the_uninterrupted_result(tmp_path, capsys):
    """SIGKILL once the second configuration has checkpointed, then --resume ROOT: the finished first
    configuration is skipped, the second continues from its checkpoint, and every run's rows, episodes and
    parameters equal an uninterrupted experiment's; the checkpoints are gone once it is done."""
    argv = [
        "compare",
        "--methods",
        "scalarized",
        "lagrangian",
        "--seeds",
        "2",
        *TINY,
        "--checkpoint-every",
        "2",
    ]
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert main([*argv, "--out", str(whole), "--quiet"]) == 0
    cmd = [sys.executable, "-m", "mjx_safe_sac.experiments", *argv, "--out", str(part), "--quiet"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoints = part / "lagrangian" / "checkpoints"
    deadline = time.monotonic() + 600
    while not (checkpoints.is_dir() and any(p.name.isdigit() for p in checkpoints.iterdir())):
        assert proc.poll() is None and time.monotonic() < deadline, "the run ended before a checkpoint"
        time.sleep(0.02)
    proc.kill()
    proc.wait()
    record = json.loads((part / EXPERIMENT_FILE).read_text())
    assert [c["status"] for c in record["configurations"]] == ["done", "running"]
    # A seed whose config.json no longer matches what the experiment expands to (in a field train.py's
    # --resume may not change either) is refused, untouched.
    config_file = part / "lagrangian" / "seed1" / "config.json"
    original = config_file.read_text()
    edited = json.loads(original)
    edited["sac"]["alpha"] = 0.3
    config_file.write_text(json.dumps(edited))
    rows_before = (part / "lagrangian" / "seed1" / "metrics.jsonl").read_bytes()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["--resume", str(part), "--quiet"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "config.json: alpha: cannot change on resume (0.3 in the" in err, err
    assert (part / "lagrangian" / "seed1" / "metrics.jsonl").read_bytes() == rows_before
    config_file.write_text(original)
    # The killed sitting's wall-clock, as its checkpoint carries it: the resumed configuration counts it.
    lagrangian_dir = part / "lagrangian"
    killed = checkpoint.read_meta(lagrangian_dir, checkpoint.checkpoint_steps(lagrangian_dir)[-1])
    killed_wall_s = killed["config"]["wall_clock_s"]
    assert main(["--resume", str(part), "--quiet"]) == 0
    record = json.loads((part / EXPERIMENT_FILE).read_text())
    assert record["status"] == "done" and [c["status"] for c in record["configurations"]] == ["done", "done"]
    resumed = record["configurations"][1]
    assert resumed["wall_clock_s"] >= killed_wall_s + resumed["compile_s"] > 0
    assert resumed["wall_clock_s"] >= resumed["train_s"] + resumed["compile_s"]
    assert not checkpoints.exists()
    for method in ("scalarized", "lagrangian"):
        for seed in (0, 1):
            a, b = whole / method / f"seed{seed}", part / method / f"seed{seed}"
            assert _rows_without_timing(a / "metrics.jsonl") == _rows_without_timing(b / "metrics.jsonl")
            assert (a / "episodes.csv").read_text() == (b / "episodes.csv").read_text()
            assert (a / "params.msgpack").read_bytes() == (b / "params.msgpack").read_bytes()
    # A done experiment, or other flags beside --resume, are refused in one line.
    for bad, message in (
        (["--resume", str(part)], "already done"),
        (["--resume", str(part), "--seeds", "3"], "takes only --quiet and --tensorboard"),
        (["--resume", str(tmp_path)], "not an experiment root"),
    ):
        capsys.readouterr()
        with pytest.raises(SystemExit) as exc:
            main(bad)
        err = capsys.readouterr().err.strip()
        assert exc.value.code == 2 and message in err and "\n" not in err, (bad, err)


# A wide goal (0.3 m) makes some random-policy episodes end early at the goal, and which ones differs by
# seed: seed 1 has its 13th episode about 900 env steps before seeds 0 and 2 (the others run to the limit).
# Action units (the default before 0.7): the seeds' episodes then end where the test needs them.
UNEVEN = [
    "compare", "--methods", "scalarized", "--seeds", "3", "--num-envs", "4", "--total-steps", "4096",
    "--episodes", "13", "--steps-per-iteration", "16", "--updates-per-step", "1", "--buffer-size", "4096",
    "--warmup-steps", "256", "--batch-size", "32", "--hidden-sizes", "16", "16", "--max-episode-steps", "200",
    "--goal-tolerance", "0.3", "--checkpoint-every", "4", "--entropy-units", "action",
    "--observe-obstacle-velocity", "false", "--quiet",
]  # fmt: skip


def test_a_finished_seed_leaves_and_a_stop_after_it_resumes_to_the_same_runs(tmp_path, monkeypatch):
    """Each seed stops at its own 13th episode: nothing of it is written after that, and at the next
    checkpoint (every 4 iterations) it leaves the program; an experiment interrupted (Ctrl-C) just after
    the checkpoint at which a seed left resumes to the uninterrupted files."""
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert main([*UNEVEN, "--out", str(whole)]) == 0
    conf = json.loads((whole / EXPERIMENT_FILE).read_text())["configurations"][0]
    steps = conf["env_steps_per_seed"]
    assert steps[1] < min(steps[0], steps[2]), steps  # the premise: seed 1 finishes first,
    assert steps[1] // 64 % 4 != 0, steps  # between checkpoints, so it is computed a while unwritten
    assert conf["reached_episodes"] and conf["iterations"] * 64 == max(steps)
    # The recompile once seed 1 had left counts as compiling, not training.
    assert conf["wall_clock_s"] >= conf["train_s"] + conf["compile_s"] > 0
    for seed in range(3):
        run = whole / "scalarized" / f"seed{seed}"
        rows = read_metrics(run)
        assert len(rows) * 64 == steps[seed] == rows[-1]["env_steps"]
        assert rows[-1]["cum_episodes"] >= 13 > rows[-2]["cum_episodes"]  # it left at its 13th episode
        assert (
            Config.from_dict(json.loads((run / "config.json").read_text())).train.total_steps == steps[seed]
        )

    save = checkpoint.save_checkpoint
    seen: list[dict] = []

    def save_then_stop(manager, state, config):  # a Ctrl-C right after the first checkpoint with a seed gone
        step = save(manager, state, config)
        seen.append(config)
        if config["finished"]:
            raise KeyboardInterrupt
        return step

    monkeypatch.setattr(checkpoint, "save_checkpoint", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        main([*UNEVEN, "--out", str(part)])
    assert seen[-1]["active"] == [0, 2] and list(seen[-1]["finished"]) == ["1"]
    monkeypatch.setattr(checkpoint, "save_checkpoint", save)
    assert main(["--resume", str(part), "--quiet"]) == 0
    resumed = json.loads((part / EXPERIMENT_FILE).read_text())["configurations"][0]
    assert (
        resumed["env_steps_per_seed"] == steps and resumed["episodes_per_seed"] == conf["episodes_per_seed"]
    )
    for seed in range(3):
        a, b = whole / "scalarized" / f"seed{seed}", part / "scalarized" / f"seed{seed}"
        assert _rows_without_timing(a / "metrics.jsonl") == _rows_without_timing(b / "metrics.jsonl")
        assert (a / "episodes.csv").read_text() == (b / "episodes.csv").read_text()
        assert (a / "params.msgpack").read_bytes() == (b / "params.msgpack").read_bytes()


# -- generalisation -------------------------------------------------------------------------------------

# K_train = K_env, 1 -> 2 (nearest), 2 -> 1 (padded); random_motion's velocities go through the adapter too.
GEN_VARIANTS = ["paper", "obstacles2", "random_bounce"]
GEN_EVAL = ["--eval-episodes", "3", "--eval-envs", "2"]
GEN_TASKS = ["paper", "random_motion", "random2"]


@pytest.fixture(scope="module")
def tiny_generalisation(tmp_path_factory):
    root = tmp_path_factory.mktemp("gen") / "generalisation"
    argv = ["generalisation", "--seeds", "1", *TINY, "--variants", *GEN_VARIANTS, *GEN_EVAL,
            "--train-tasks", *GEN_TASKS]  # fmt: skip
    assert main([*argv, "--out", str(root), "--quiet"]) == 0
    return root


def test_generalisation_trains_both_tasks_and_tabulates_every_variant(tiny_generalisation):
    from mjx_safe_sac.evaluation import generalisation

    root = tiny_generalisation
    record = json.loads((root / EXPERIMENT_FILE).read_text())
    confs = record["configurations"]
    assert record["status"] == "done" and [c["value"] for c in confs] == GEN_TASKS
    paper_env, motion_env, random2_env = (
        Config.from_dict(json.loads((root / c["runs"][0] / "config.json").read_text())).env for c in confs
    )
    assert (paper_env.num_obstacles, paper_env.obstacle_motion, paper_env.obstacle_phase) == (
        1,
        "bounce",
        "start",
    )
    assert paper_env.observe_obstacle_velocity  # the default observation
    assert (motion_env.obstacle_motion, motion_env.obstacle_speed_range, motion_env.obstacle_phase) == (
        "random_bounce",
        (0.004, 0.012),
        "random",
    )
    assert motion_env.observe_obstacle_velocity and motion_env.num_obstacles == 1
    assert (random2_env.num_obstacles, random2_env.obstacle_motion) == (2, "random_bounce")
    table = json.loads((root / generalisation.JSON_FILE).read_text())
    assert list(table["variants"]) == GEN_VARIANTS
    assert table["evaluation"] == {
        "policy": "deterministic",
        "episodes": 3,
        "num_envs": 2,
        "seed": 0,
        "phase": "random",
        "start_clearance": 0.3,
    }
    assert list(table["aggregate"]) == GEN_TASKS
    assert [(r["config"], r["seed"]) for r in table["per_seed"]] == [(t, 0) for t in GEN_TASKS]
    for row in table["per_seed"]:
        assert list(row["variants"]) == GEN_VARIANTS
        for figures in row["variants"].values():
            for key in ("success_rate", "collision_rate", "violation_free_rate"):
                assert 0.0 <= figures[key] <= 1.0, (key, figures)
            assert np.isfinite(figures["mean_violation_steps"]) and 1 <= figures["mean_episode_length"] <= 100
    for config, agg in table["aggregate"].items():  # one seed: mean = min = max = that seed's
        row = next(r for r in table["per_seed"] if r["config"] == config)
        for v in GEN_VARIANTS:
            for key, stats in agg["variants"][v].items():
                assert (
                    stats["median"]
                    == stats["mean"]
                    == stats["min"]
                    == stats["max"]
                    == row["variants"][v][key]
                )
    # Each evaluation's own file says which adapter it used; its episode rows recount its figures.
    paper_run, motion_run, random2_run = (root / c["runs"][0] for c in record["configurations"])
    on = lambda run, v: json.loads((run / "generalisation" / f"{v}.json").read_text())  # noqa: E731
    assert on(paper_run, "paper")["adapter"] == "none" and on(random2_run, "obstacles2")["adapter"] == "none"
    adapted = on(paper_run, "obstacles2")
    assert (adapted["train_obstacles"], adapted["env_obstacles"], adapted["adapter"]) == (
        1,
        2,
        "nearest/far-padded",
    )
    assert on(random2_run, "random_bounce")["adapter"] != "none"
    assert on(motion_run, "obstacles2")["adapter"] == "nearest/far-padded"  # 2 -> 1, velocities with them
    s = on(random2_run, "random_bounce")
    rows = evaluate.read_episodes_csv(random2_run / "generalisation" / "random_bounce.csv")
    assert len(rows) == s["episodes"] == 3
    assert s["collision_rate"] == np.mean([r["collided"] for r in rows])
    assert (root / generalisation.FIGURE_FILE).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (root / generalisation.MARKDOWN_FILE).read_text()
    header = "| trained on | seed | " + " | ".join(GEN_VARIANTS) + " |"
    assert md.count(header) == len(generalisation.METRICS)
    for label in ("success %", "collision %", "violation-free %"):
        assert f"**{label}**" in md
    assert md.count("| paper | 1 seeds |") == md.count("| random2 | 0 |") == len(generalisation.METRICS)
    assert md.count("| random_motion | 0 |") == len(generalisation.METRICS)


def test_generalisation_evaluation_resumes_and_runs_alone(tiny_generalisation, capsys):
    """--evaluate-only (and --resume ROOT once training is done) skip the evaluations on disk and do the
    rest: here one more variant."""
    from mjx_safe_sac.evaluation import generalisation

    root = tiny_generalisation
    run = root / "scalarized-paper" / "seed0"
    before = (run / "generalisation" / "paper.json").stat().st_mtime_ns
    capsys.readouterr()
    argv = ["generalisation", "--evaluate-only", "--out", str(root), "--variants", "paper", "random2"]
    assert main([*argv, *GEN_EVAL]) == 0
    out = capsys.readouterr().out
    assert "paper seed 0 on paper" in out and "(done earlier)" in out
    assert out.count("(done earlier)") == len(GEN_TASKS) and "random2 seed 0 on random2" in out
    assert (run / "generalisation" / "paper.json").stat().st_mtime_ns == before
    assert list(json.loads((root / generalisation.JSON_FILE).read_text())["variants"]) == ["paper", "random2"]
    # The experiment's own command again, from experiment.json: training is done, so it only evaluates,
    # and everything is on disk.
    assert main(["--resume", str(root)]) == 0
    out = capsys.readouterr().out
    assert out.count("(done earlier)") == len(GEN_TASKS) * len(GEN_VARIANTS)
    assert list(json.loads((root / generalisation.JSON_FILE).read_text())["variants"]) == GEN_VARIANTS
    # Other evaluation settings are not reused: the file is redone.
    assert main(["generalisation", "--evaluate-only", "--out", str(root), "--variants", "paper", "--quiet",
                 "--eval-episodes", "2", "--eval-envs", "2"]) == 0  # fmt: skip
    assert (run / "generalisation" / "paper.json").stat().st_mtime_ns != before
    assert json.loads((run / "generalisation" / "paper.json").read_text())["episodes"] == 2


def test_generalisation_evaluate_only_refuses_another_experiment(tmp_path, capsys):
    (tmp_path / EXPERIMENT_FILE).write_text(json.dumps({"experiment": "compare", "configurations": []}))
    with pytest.raises(SystemExit) as exc:
        main(["generalisation", "--evaluate-only", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and "not generalisation" in err, err


def test_evidence_script_skips_done_experiments_and_lists_the_rest(tiny_compare, tmp_path):
    """scripts/evidence.sh --dry-run: a finished experiment (the tiny compare, really run) is skipped, the
    two sweeps are expanded at full length with their caps, less the compare's own configuration (alpha
    0.05, d 0.001), and nothing is trained or written."""
    root = tmp_path / "evidence"
    root.mkdir()
    (root / "compare").symlink_to(tiny_compare, target_is_directory=True)
    env = dict(os.environ, PYTHON=sys.executable)
    result = subprocess.run(
        ["bash", str(ROOT / "scripts" / "evidence.sh"), str(root), "--", "--dry-run"],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert f"evidence: {root / 'compare'} is done, skipped" in out
    assert "experiment alpha_sweep: 4 configurations x 5 seeds = 20 runs" in out
    assert "6,000 episodes per seed, at most 20,000,000 env steps per seed" in out
    assert "experiment cost_limit_sweep: 3 configurations x 5 seeds = 15 runs" in out
    assert "10,000 episodes per seed, at most 8,000,000 env steps per seed" in out
    # The value each sweep leaves out is the compare's own (the config default), whatever the defaults are.
    for name in ("alpha_sweep", "cost_limit_sweep"):
        exp = EXPERIMENTS[name]
        own = getattr(SACConfig(), exp.field)
        assert own in exp.values
        for value in exp.values:
            listed = f"  {exp.group_name('scalarized', value)}:" in out
            assert listed == (value != own), (name, value, own)
    assert sorted(p.name for p in root.iterdir()) == ["compare"]
    # What has run so far: the compare's configurations (each one's wall-clock, as its experiment.json has it).
    configs = json.loads((tiny_compare / "experiment.json").read_text())["configurations"]
    seconds = sum(c["wall_clock_s"] for c in configs)
    assert f"evidence: compare: {len(configs)}/{len(configs)} configurations done, {seconds:,.0f} s" in out
    assert "evidence: alpha_sweep: not started" in out and "evidence: cost_limit_sweep: not started" in out
    assert f"evidence: {seconds:,.0f} s ({seconds / 3600:.1f} h) of wall-clock" in out
    # The sweeps vary alpha and d themselves: either among the flags is refused before anything runs.
    for bad in ("--alpha", "--cost-limit=0.01"):
        refused = subprocess.run(
            ["bash", str(ROOT / "scripts" / "evidence.sh"), str(root), "--", bad, "0.1"],
            capture_output=True, text=True, env=env, timeout=60,
        )  # fmt: skip
        assert refused.returncode == 2 and bad in refused.stderr and len(refused.stderr.splitlines()) == 1


def test_progress_eta_counts_only_this_sitting(monkeypatch):
    """A configuration resumed at 40% that trains 10% more in 60 s has 5 min left, not ~0 (the ETA once
    divided the whole run's fraction by this sitting's time)."""
    from mjx_safe_sac.training import experiment_runner

    clock = iter([1000.0, 1060.0])
    monkeypatch.setattr(experiment_runner.time, "perf_counter", lambda: next(clock))

    progress = experiment_runner.GroupProgress("resumed", 1000, 10**9, quiet=True, resumed=True)
    assert progress.line(_progress_metrics([400, 405]), (1.0, 1.0)).endswith("ETA ?")
    assert progress.line(_progress_metrics([500, 505]), (1.0, 1.0)).endswith("ETA 5m00s")


def _progress_metrics(episodes: list[int]) -> dict:
    """What GroupProgress.line reads of one iteration's metrics: these episode counts per seed, the rest 0."""
    keys = ("avg_reward_per_step", "cum_violations", "cum_collisions", "cum_goals", "lagrange_multiplier")
    return {"env_steps": np.array([0]), "cum_episodes": np.array(episodes)} | {
        k: np.zeros(len(episodes)) for k in keys
    }


def test_a_non_finite_seed_stops_the_experiment_and_is_named(tmp_path, capsys):
    """--learning-rate 1e30 throws every weight to ~1e30 at the first update, so both seeds overflow: the
    experiment stops with exit code 1 and names them and the iteration; the rows before it are kept."""
    root = tmp_path / "diverging"
    argv = ["compare", "--methods", "scalarized", "--seeds", "2", *TINY, "--learning-rate", "1e30"]
    assert main([*argv, "--out", str(root), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "seeds [0, 1] went non-finite at iteration" in err and "runs so far are kept" in err, err
    assert read_metrics(root / "scalarized" / "seed0")  # the rows up to the bad iteration


def test_cpu_info_reads_model_and_simd_flags():
    # Two processors listed: the first one's fields count; flags outside SIMD_FLAGS are dropped, in its order.
    text = (
        "processor\t: 0\nmodel name\t: Some CPU 9000\nflags\t\t: fpu avx2 sse4_2 avx fma avx512f\n\n"
        "processor\t: 1\nmodel name\t: Other\nflags\t\t: fpu\n"
    )
    assert cpu_info(text) == {
        "cpu_model": "Some CPU 9000",
        "cpu_simd": ["sse4_2", "avx", "avx2", "fma", "avx512f"],
    }
    # No cpuinfo (macOS, Windows): the platform's name for the processor, no flags.
    no_file = cpu_info("")
    assert no_file["cpu_model"] and no_file["cpu_simd"] == []


def test_progress_eta_follows_the_last_ten_minutes_pace(monkeypatch):
    """Episodes that grow longer slow an episode target's pace: 25% in the first 10 min, then 12.5% per
    10 min, leaves 40 min for the last 50%, where the sitting's mean pace (50% in 30 min) said 30 min."""
    from mjx_safe_sac.training import experiment_runner
    from mjx_safe_sac.training import metrics as metrics_lib

    clock = iter([0.0, 600.0, 1200.0, 1800.0])
    monkeypatch.setattr(experiment_runner.time, "perf_counter", lambda: next(clock))

    assert metrics_lib.PACE_WINDOW_S == 600.0
    progress = experiment_runner.GroupProgress("slowing", 1024, 10**9, quiet=True)  # origin (0 s, 0%)
    # 75% left at 25% per 10 min, then 62.5% left at 12.5% per 10 min (the first point fell out of the window)
    assert progress.line(_progress_metrics([256]), (1.0, 1.0)).endswith("ETA 30m00s")
    assert progress.line(_progress_metrics([384]), (1.0, 1.0)).endswith("ETA 50m00s")
    assert progress.line(_progress_metrics([512]), (1.0, 1.0)).endswith("ETA 40m00s")
