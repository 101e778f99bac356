"""plots.py on synthetic run directories: every figure written, the tables, and clear messages on bad input."""

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image

from mjx_safe_sac import plots
from mjx_safe_sac.config import Config, SACConfig
from mjx_safe_sac.training.metrics import EPISODE_COLUMNS


def make_run(path: Path, seed: int, episodes: int, rng: np.random.Generator, **sac: object) -> Path:
    """A run directory in train.py's format, with made-up but plausible numbers."""
    path.mkdir(parents=True)
    cfg = Config(sac=SACConfig(**sac))
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=seed))
    (path / "config.json").write_text(json.dumps(cfg.to_dict()))
    collide_p = 0.2 if cfg.sac.method == "lagrangian" else 0.05
    with open(path / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=EPISODE_COLUMNS)
        w.writeheader()
        for i in range(episodes):
            length = int(rng.integers(20, 200))
            w.writerow({
                "env_steps": 64 * (i + 1), "env": i % 4, "episode_return": -rng.uniform(0.3, 1.0) * length,
                "episode_length": length, "episode_violations": int(rng.integers(0, 5)) * (rng.random() < 0.3),
                "collided": int(rng.random() < collide_p), "reached_goal": int(rng.random() < 0.5),
            })  # fmt: skip
    with open(path / "metrics.jsonl", "w") as f:
        for i in range(20):
            f.write(
                json.dumps({"env_steps": 1024 * (i + 1), "lagrange_multiplier": -10 + 0.1 * i + seed}) + "\n"
            )
    return path


def make_experiment(
    root: Path, name: str, groups: dict[str, dict], seeds: int, episodes: int, target=None, field=None
):
    rng = np.random.default_rng(0)
    configurations = []
    for group, sac in groups.items():
        runs = [f"{group}/seed{s}" for s in range(seeds)]
        for s, rel in enumerate(runs):
            make_run(root / rel, s, episodes + s, rng, **sac)
        configurations.append({"name": group, "runs": runs})
    record = {"experiment": name, "stop": {"episodes": target}, "configurations": configurations}
    if field is not None:  # experiments.py writes the config field the experiment varies
        record["field"] = field
    (root / "experiment.json").write_text(json.dumps(record))
    return root


def check_png(path: Path) -> None:
    assert path.stat().st_size > 10_000, path
    pixels = image.imread(path)
    assert pixels.shape[0] >= 400 and pixels.shape[1] >= 600, pixels.shape
    assert pixels[..., :3].std() > 0.05  # not blank


def recount(run: Path, n: int) -> dict[str, float]:
    """A run's totals over its first n episodes, straight from its episodes.csv."""
    with open(run / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))[:n]
    assert len(rows) == n
    violations = [float(r["episode_violations"]) for r in rows]
    collided = [float(r["collided"]) for r in rows]
    per_step = [float(r["episode_return"]) / float(r["episode_length"]) for r in rows]
    tail = per_step[-max(n // 10, 1) :]
    return {
        "violations": sum(violations),
        "collisions": sum(collided),
        "goals": sum(float(r["reached_goal"]) for r in rows),
        "violation_free": 100 * sum(v == 0 for v in violations) / n,
        "collision_free": 100 * sum(c == 0 for c in collided) / n,
        "reward_per_step": sum(tail) / len(tail),
    }


COLUMNS = ("violations", "collisions", "goals", "violation_free", "collision_free", "reward_per_step")
DECIMALS = (0, 0, 0, 1, 1, 3)  # as the summary prints them


def table_rows(markdown: str, label: str) -> list[list[str]]:
    """The cells of every markdown table row whose first cell is ``label``."""
    lines = [line.strip() for line in markdown.splitlines() if line.startswith("|")]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    return [r for r in rows if r[0] == label]


def numbers(cell: str) -> list[float]:
    """``"1,234 [1,200, 1,300]"`` -> [1234.0, 1200.0, 1300.0]."""
    return [
        float(x) for x in cell.replace("[", " ").replace("]", " ").replace(", ", " ").replace(",", "").split()
    ]


def assert_printed(cell: str, values: list[float], decimals: int) -> None:
    """The cell shows these values, each rounded to ``decimals`` places."""
    shown = numbers(cell)
    assert len(shown) == len(values), cell
    for got, want in zip(shown, values):
        assert abs(got - want) <= 0.5 * 10**-decimals + 1e-9, (cell, values)


def test_compare_figures_and_summary(tmp_path, capsys):
    root = make_experiment(
        tmp_path / "cmp", "compare", {"scalarized": {}, "lagrangian": {"method": "lagrangian"}}, 3, 300, 300
    )
    assert plots.main([str(root)]) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err  # runs of 300-302 episodes, target 300: cut quietly
    out = root / "figures"
    for name in ("reward.png", "violations.png", "collisions.png", "success.png", "lambda.png"):
        check_png(out / name)
    assert not (out / "alpha.png").exists() and not (out / "cost_limit.png").exists()
    summary = (out / "summary.md").read_text()
    assert summary in captured.out
    assert "first 300 training episodes" in summary
    assert (
        summary.count("| scalarized + LM |") == 4 and summary.count("| LM (lagrangian) |") == 4
    )  # 1 + 3 seeds
    assert "48,000" in summary  # the paper's reference beside ours
    # Our cells, recounted from the synthetic episodes (the first 300 of each run).
    for group, label in (("scalarized", "scalarized + LM"), ("lagrangian", "LM (lagrangian)")):
        per_seed = {s: recount(root / group / f"seed{s}", 300) for s in range(3)}
        (overall,) = [r for r in table_rows(summary, label) if len(r) == 8]
        assert overall[1] == "3"
        for cell, column, decimals in zip(overall[2:], COLUMNS, DECIMALS):
            values = [v[column] for v in per_seed.values()]
            assert_printed(cell, [np.mean(values), min(values), max(values)], decimals)
        seed_rows = [r for r in table_rows(summary, label) if len(r) == 9]
        assert [int(r[1]) for r in seed_rows] == [0, 1, 2]
        for row in seed_rows:
            assert row[8] == str(root / group / f"seed{row[1]}")
            for cell, column, decimals in zip(row[2:8], COLUMNS, DECIMALS):
                assert_printed(cell, [per_seed[int(row[1])][column]], decimals)


def test_alpha_table(tmp_path, capsys):
    groups = {f"alpha{a:g}": {"alpha": a} for a in (0.05, 0.1, 0.2, 0.3, 0.4)}
    root = make_experiment(tmp_path / "alpha", "alpha_sweep", groups, 2, 100, 100)
    out = tmp_path / "fig"
    assert plots.main([str(root), "--out", str(out)]) == 0
    check_png(out / "alpha.png")
    text = capsys.readouterr().out
    assert "| | α = 0.05 | α = 0.1 | α = 0.2 | α = 0.3 | α = 0.4 |" in text
    assert "| violations, paper (6,000 ep) | 14,813 | 15,189 | 21,314 | 15,845 | 24,864 |" in text
    # Our rows of Table 2: mean over the seeds of each alpha, recounted from the first 100 episodes.
    header = table_rows(text, "")[0]
    assert header[1:] == [f"α = {a:g}" for a in (0.05, 0.1, 0.2, 0.3, 0.4)]
    for column, label in (
        ("violations", "violations, ours (100 ep)"),
        ("collisions", "collisions, ours (100 ep)"),
    ):
        (row,) = table_rows(text, label)
        for cell, alpha in zip(row[1:], (0.05, 0.1, 0.2, 0.3, 0.4), strict=True):
            runs = [root / f"alpha{alpha:g}" / f"seed{s}" for s in range(2)]
            assert_printed(cell, [np.mean([recount(r, 100)[column] for r in runs])], 1)


def test_one_value_sweep_is_labelled_by_its_field(tmp_path):
    """An alpha sweep of one value (run on its own) reads "α = 0.3", from the field its experiment.json
    names; a record without one (and plain run folders) falls back to the method."""
    root = make_experiment(
        tmp_path / "a", "alpha_sweep", {"alpha0.3": {"alpha": 0.3}}, 2, 60, None, "sac.alpha"
    )
    (group,) = plots.load_groups([root])[0]
    assert group.label == "α = 0.3" and len(group.runs) == 2
    assert plots.main([str(root)]) == 0
    assert "| α = 0.3 | 2 |" in (root / "figures" / "summary.md").read_text()
    old = make_experiment(tmp_path / "b", "alpha_sweep", {"alpha0.3": {"alpha": 0.3}}, 2, 60)
    assert [g.label for g in plots.load_groups([old])[0]] == ["scalarized + LM"]
    assert [g.label for g in plots.load_groups([root / "alpha0.3" / "seed0"])[0]] == ["scalarized + LM"]


def test_cost_limit_curves(tmp_path):
    groups = {f"d{d:g}": {"cost_limit": d} for d in (0.1, 0.01, 0.001, 0.0001)}
    root = make_experiment(tmp_path / "d", "cost_limit_sweep", groups, 2, 80, None)
    assert plots.main([str(root)]) == 0
    check_png(root / "figures" / "cost_limit.png")
    labels = [g.label for g in plots.load_groups([root])[0]]
    assert labels == ["d = 0.0001", "d = 0.001", "d = 0.01", "d = 0.1"]  # ordered along the colour scale


def test_per_link_lambda_panels(tmp_path):
    """Runs with per_link_lambda get lambda_links.png beside lambda.png; runs without it do not."""
    groups = {"scalar": {}, "per_link": {"per_link_lambda": True}}
    root = make_experiment(tmp_path / "pl", "compare", groups, 2, 80, None)
    for seed in range(2):  # what train.py logs for such a run: one lambda per link
        path = root / "per_link" / f"seed{seed}" / "metrics.jsonl"
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        for j, row in enumerate(rows):
            row.update({f"lagrange_multiplier_link{i}": -10 + 0.05 * i * j + seed for i in range(6)})
        path.write_text("".join(json.dumps(row) + "\n" for row in rows))
    assert plots.main([str(root)]) == 0
    check_png(root / "figures" / "lambda_links.png")
    assert plots.main([str(root / "scalar"), "--out", str(tmp_path / "scalar_figs")]) == 0
    assert not (tmp_path / "scalar_figs" / "lambda_links.png").exists()


def test_plain_run_dirs_are_grouped_by_config(tmp_path):
    rng = np.random.default_rng(1)
    runs = [
        make_run(tmp_path / f"r{i}", i % 2, 50, rng, method=("scalarized", "lagrangian")[i // 2])
        for i in range(4)
    ]
    groups, target = plots.load_groups(runs)
    assert target is None
    assert sorted((g.label, len(g.runs)) for g in groups) == [("LM (lagrangian)", 2), ("scalarized + LM", 2)]
    # A folder holding run directories works too.
    assert len(plots.load_groups([tmp_path])[0]) == 2


def test_runs_differing_only_in_how_they_were_run_form_one_group(tmp_path):
    """Runs of one configuration from two experiments, with other step caps, logging and checkpoint
    cadence (a sweep's row drawn from the compare's runs), are one group; a learning setting splits them."""
    rng = np.random.default_rng(2)
    runs = [make_run(tmp_path / f"r{i}", i, 50, rng) for i in range(3)]
    for i, run in enumerate(runs[1:], start=1):
        cfg = json.loads((run / "config.json").read_text())
        cfg["train"] |= {"total_steps": 10**6 * i, "log_every": 7 * i, "checkpoint_every": 100 * i,
                         "keep_checkpoints": 1 + i}  # fmt: skip
        (run / "config.json").write_text(json.dumps(cfg))
    groups, _ = plots.load_groups(runs)
    assert [len(g.runs) for g in groups] == [3]
    cfg = json.loads((runs[2] / "config.json").read_text())
    cfg["sac"]["batch_size"] = 128
    (runs[2] / "config.json").write_text(json.dumps(cfg))
    assert sorted(len(g.runs) for g in plots.load_groups(runs)[0]) == [1, 2]


def test_unequal_lengths_cut_with_a_warning_or_refused(tmp_path, capsys):
    rng = np.random.default_rng(2)
    make_run(tmp_path / "a", 0, 120, rng)
    make_run(tmp_path / "b", 1, 90, rng)
    out = tmp_path / "fig"
    assert plots.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "warning: unequal run lengths" in err and "90 episodes" in err, err
    assert "first 90 training episodes" in (out / "summary.md").read_text()
    with pytest.raises(SystemExit) as exc:
        plots.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out), "--strict"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--strict" in err and "Traceback" not in err


def make_scaling_run(path: Path, num_envs: int, seed: int, episodes: int, rng: np.random.Generator) -> Path:
    """make_run at an env count, its metrics with per-iteration violation steps (1,024 env steps each)."""
    make_run(path, seed, episodes, rng)
    cfg = Config.from_dict(json.loads((path / "config.json").read_text()))
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_envs=num_envs))
    (path / "config.json").write_text(json.dumps(cfg.to_dict()))
    with open(path / "metrics.jsonl", "w") as f:
        for i in range(20):
            row = {
                "env_steps": 1024 * (i + 1),
                "lagrange_multiplier": 1.0,
                "violation_steps": int(rng.integers(0, 9)),
            }
            f.write(json.dumps(row) + "\n")
    return path


def test_scaling_at_equal_env_steps(tmp_path, capsys):
    """--env-steps N: each run's episodes finished by N env steps and its per-step violation count up to N,
    recounted here from the files; a run that stopped before N is counted to its end, with a warning."""
    rng = np.random.default_rng(5)
    runs = {
        (16, 0): make_scaling_run(tmp_path / "e16s0", 16, 0, 150, rng),
        (16, 1): make_scaling_run(tmp_path / "e16s1", 16, 1, 90, rng),  # 5,760 env steps of episodes
        (64, 0): make_scaling_run(tmp_path / "e64s0", 64, 0, 300, rng),
    }
    with open(runs[(16, 1)] / "metrics.jsonl") as f:  # this seed stopped at 6,144 env steps
        rows = f.readlines()[:6]
    (runs[(16, 1)] / "metrics.jsonl").write_text("".join(rows))
    cap = 8_000
    out = tmp_path / "fig"
    assert plots.main([*(str(r) for r in runs.values()), "--out", str(out), "--env-steps", str(cap)]) == 0
    err = capsys.readouterr().err
    assert "e16s1 stopped at 6,144 env steps, before --env-steps 8,000: counted to its end" in err, err
    check_png(out / "scaling.png")
    summary = (out / "summary.md").read_text()
    assert "over the same 8,000 env steps per seed" in summary
    for envs in (16, 64):
        want = {"episodes": [], "collisions": [], "violations": []}
        for (n, _), run in runs.items():
            if n != envs:
                continue
            with open(run / "episodes.csv", newline="") as f:
                done = [r for r in csv.DictReader(f) if float(r["env_steps"]) <= cap]
            metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
            want["episodes"].append(len(done))
            want["collisions"].append(sum(float(r["collided"]) for r in done))
            want["violations"].append(sum(m["violation_steps"] for m in metrics if m["env_steps"] <= cap))
        (row,) = [r for r in table_rows(summary, "scalarized + LM") if r[1] == f"{envs:,}" and len(r) == 12]
        for column, key in ((3, "episodes"), (5, "collisions"), (8, "violations")):
            v = want[key]
            assert_printed(row[column], [float(np.median(v)), min(v), max(v)], 0)
        per_episode = np.median([c / e for c, e in zip(want["collisions"], want["episodes"])])
        assert_printed(row[6], [per_episode], 4)
    assert min(want["episodes"]) < 300  # the cut fell inside the 64-env run: it counted fewer episodes
    assert "--env-steps" in _fails([str(runs[(16, 0)]), "--env-steps", "0"], capsys)
    assert "safe_scaling" in _fails([str(runs[(16, 0)]), str(runs[(16, 1)]), "--env-steps", "100"], capsys)


def test_scaling_table_cut_at_the_requested_episodes(tmp_path, capsys):
    """--episodes N cuts the scaling table too: each env count's runs counted over their first N episodes
    (not the shortest run's count), recounted here from the files."""
    rng = np.random.default_rng(7)
    runs = {
        16: make_scaling_run(tmp_path / "e16", 16, 0, 150, rng),
        64: make_scaling_run(tmp_path / "e64", 64, 0, 300, rng),
    }
    cut = 120  # below both runs' lengths
    out = tmp_path / "fig"
    assert plots.main([*(str(r) for r in runs.values()), "--out", str(out), "--episodes", str(cut)]) == 0
    summary = (out / "summary.md").read_text()
    for envs, run in runs.items():
        with open(run / "episodes.csv", newline="") as f:
            first = list(csv.DictReader(f))[:cut]
        (row,) = [r for r in table_rows(summary, "scalarized + LM") if r[1] == f"{envs:,}" and len(r) == 12]
        assert row[3] == f"{cut:,}"
        collisions = sum(float(r["collided"]) for r in first)
        assert numbers(row[5]) and set(numbers(row[5])) == {collisions}, row[5]


def test_ablation_at_equal_env_steps(tmp_path, capsys):
    """--env-steps N on an ablation (update ratios compare at equal env steps): each factor's collisions over
    the episodes finished by N and its violation steps counted per step up to N, recounted from the files."""
    rng = np.random.default_rng(11)
    root = tmp_path / "ablation"
    runs = {}
    for method in ("scalarized", "lagrangian"):
        for factor, per_update in (("defaults", 64.0), ("utd_1_8", 8.0)):
            for seed in range(2):
                path = make_scaling_run(
                    root / f"{method}-{factor}" / f"seed{seed}", 64, seed, 250 + 40 * seed, rng
                )
                cfg = Config.from_dict(json.loads((path / "config.json").read_text()))
                cfg = dataclasses.replace(
                    cfg,
                    sac=dataclasses.replace(cfg.sac, method=method),
                    train=dataclasses.replace(cfg.train, env_steps_per_update=per_update),
                )
                (path / "config.json").write_text(json.dumps(cfg.to_dict()))
                runs.setdefault((method, factor), []).append(path)
    cap = 9_000
    out = tmp_path / "fig"
    assert plots.main([str(root), "--out", str(out), "--env-steps", str(cap)]) == 0
    summary = (out / "summary.md").read_text()
    assert f"Ablation, first {cap:,} env steps per seed" in summary, summary
    for factor in ("defaults", "utd_1_8"):
        (row,) = table_rows(summary, factor)
        means, counts = {}, {}
        for column, method in ((1, "scalarized"), (3, "lagrangian")):
            collisions, violations, finished = [], [], []
            for run in runs[(method, factor)]:
                with open(run / "episodes.csv", newline="") as f:
                    done = [r for r in csv.DictReader(f) if float(r["env_steps"]) <= cap]
                metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
                collisions.append(sum(float(r["collided"]) for r in done))
                violations.append(sum(m["violation_steps"] for m in metrics if m["env_steps"] <= cap))
                finished.append(len(done))
            assert_printed(row[column], [np.mean(collisions), min(collisions), max(collisions)], 0)
            assert_printed(row[column + 1], [np.mean(violations), min(violations), max(violations)], 0)
            means[method] = np.mean(collisions)
            counts[method] = [np.mean(finished), min(finished), max(finished)]
            assert max(finished) < 250  # the cut fell inside every run: fewer episodes than it has
        assert_printed(row[5], [means["lagrangian"] / means["scalarized"]], 2)
        scalarized_count, lm_count = row[7].split(" / ")
        assert_printed(scalarized_count, counts["scalarized"], 0)
        assert_printed(lm_count, counts["lagrangian"], 0)
    plain = make_run(tmp_path / "plain", 0, 50, rng)
    with pytest.raises(SystemExit):  # not an ablation, nor a scaling experiment
        plots.main([str(plain), "--out", str(out), "--env-steps", "100"])
    assert "or an ablation" in capsys.readouterr().err


def _fails(args: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        plots.main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_missing_inputs_are_one_line_errors(tmp_path, capsys):
    assert "no such file or directory" in _fails([str(tmp_path / "nope")], capsys)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no run directories" in _fails([str(empty)], capsys)
    rng = np.random.default_rng(3)
    run = make_run(tmp_path / "run", 0, 30, rng)
    (run / "episodes.csv").unlink()
    assert "missing episodes.csv" in _fails([str(run)], capsys)
    # An experiment whose run directory was never written.
    root = make_experiment(tmp_path / "exp", "compare", {"scalarized": {}}, 2, 30)
    for p in (root / "scalarized" / "seed1").iterdir():
        p.unlink()
    (root / "scalarized" / "seed1").rmdir()
    assert "seed1: missing config.json" in _fails([str(root)], capsys)
    assert "--window" in _fails([str(run), "--window", "0"], capsys)


def test_run_still_writing_and_corrupt_files(tmp_path, capsys):
    rng = np.random.default_rng(4)
    run = make_run(tmp_path / "run", 0, 30, rng)
    with open(run / "episodes.csv", "a") as f:
        f.write("1984,0,-3.5")  # a row cut by a run still writing: dropped
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"env_steps": 2')
    assert plots.main([str(run), "--out", str(tmp_path / "fig")]) == 0
    assert "first 30 training episodes" in capsys.readouterr().out
    (run / "config.json").write_text("{not json")
    assert "unreadable run config" in _fails([str(run)], capsys)


def test_moving_average():
    x = np.arange(10, dtype=float)
    got = plots.moving_average(x, 3)
    want = [np.mean(x[max(0, i - 2) : i + 1]) for i in range(10)]
    np.testing.assert_allclose(got, want)
