"""Safe *and* competent, per seed: the report behind the competence targets (docs/entropy.md).

``python -m mjx_safe_sac.evaluation.competence ROOT_OR_RUN ... --out DIR`` reads every run directory given
(or found one level under an experiment root), and for each:
  - evaluates its final policy as ``eval.py`` does by default (deterministic, 200 episodes over 16 envs at
    random obstacle phases), writing ``RUN/eval/`` as eval.py would;
  - counts its training from its own files: collisions and violation steps over the first 10,000 episodes
    (``episodes.csv``), the violation steps per env step over the last 10% of its env steps and the final
    lambda (``metrics.jsonl``), and from the evaluations during training whether competence held once
    reached (the first evaluation at >= 95% goal reached, and the lowest goal rate after it); beside them
    the violation rate and lambda per 100,000 env steps, and the late training episodes with a violation
    step (what the final violation rate is made of).
It writes ``DIR/competence.json`` (every figure, and where it was measured) and ``DIR/summary.md`` (one
row per seed, and the median per configuration).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mjx_safe_sac.evaluation import evaluate
from mjx_safe_sac.training.metrics import (
    CONFIG_FILE,
    EPISODES_FILE,
    read_episodes,
    read_metrics,
)

EPISODE_WINDOW = 10_000  # the paper's episodes per seed: training safety is counted over these
FINAL_FRACTION = 0.1  # "at the end": the last 10% of a run's env steps
REACHED, HELD = 0.95, 0.90  # the periodic evaluation's competence mark, and the floor it must hold after
WINDOW_ENV_STEPS = 100_000  # the width of the per-window trace of lambda and the violation rate
# eval.py's defaults, so a report's final figures are what `python eval.py RUN` prints.
EVAL = {
    "episodes": evaluate.DEFAULT_EPISODES,
    "num_envs": evaluate.DEFAULT_NUM_ENVS,
    "seed": 0,
    "obstacle_phase": evaluate.DEFAULT_OBSTACLE_PHASE,
}


def run_dirs(paths: Sequence[Path]) -> list[Path]:
    """The run directories (config.json and episodes.csv) among ``paths``, and those one or two levels
    under them (an experiment root holds CONFIG/seedS), in sorted order. A run's own ``eval/`` (eval.py
    writes an episodes.csv there) is not a run."""

    def is_run(path: Path) -> bool:
        return (path / CONFIG_FILE).is_file() and (path / EPISODES_FILE).is_file()

    found: list[Path] = []
    for path in paths:
        if is_run(path):
            found.append(path)
            continue
        below = [p.parent for p in (*path.glob("*/" + EPISODES_FILE), *path.glob("*/*/" + EPISODES_FILE))]
        found += sorted(p for p in below if is_run(p))
    return found


def windows(rows: Sequence[dict[str, Any]], width: int = WINDOW_ENV_STEPS) -> list[dict[str, float]]:
    """The run in windows of ``width`` env steps: each window's violation steps per env step and lambda at
    its last row (how the multiplier answers the cost it sees; docs/results/multiplier_integral)."""
    out: dict[int, list[float]] = {}
    previous = 0
    for r in rows:
        steps = int(r["env_steps"])
        window = out.setdefault((steps - 1) // width, [0.0, 0.0, 0.0])
        window[0] += float(r["violation_steps"])
        window[1] += steps - previous
        window[2] = float(r["lagrange_multiplier"])
        previous = steps
    return [
        {"env_steps": (k + 1) * width, "violation_rate": v / n, "lambda": lam}
        for k, (v, n, lam) in sorted(out.items())
    ]


def late_violations(episodes: Sequence[dict[str, Any]], after_env_steps: float) -> dict[str, Any]:
    """The training episodes that ended after ``after_env_steps`` and had a violation step: how many, their
    violation steps (median and most), and how many of them reached the goal or collided (what the final
    violation rate is made of)."""
    late = [r for r in episodes if r["env_steps"] > after_env_steps]
    hit = [r for r in late if r["episode_violations"] > 0]
    steps = sorted(int(r["episode_violations"]) for r in hit)
    return {
        "episodes": len(late),
        "with_violations": len(hit),
        "violation_steps_median": float(np.median(steps)) if steps else None,
        "violation_steps_max": steps[-1] if steps else None,
        "reached_goal": sum(1 for r in hit if r["reached_goal"] > 0),
        "collided": sum(1 for r in hit if r["collided"] > 0),
    }


def training_figures(run_dir: Path) -> dict[str, Any]:
    """What the run's own files say about its training (no rollout)."""
    episodes = read_episodes(run_dir)
    rows = read_metrics(run_dir)
    first = episodes[:EPISODE_WINDOW]
    collisions = [r for r in first if r["collided"] > 0]
    total_steps = int(rows[-1]["env_steps"]) if rows else 0
    late = [r for r in rows if r["env_steps"] > (1 - FINAL_FRACTION) * total_steps]
    late_steps = len(late) * int(rows[0]["env_steps"]) if rows else 0  # each row is one iteration's steps
    evals = [
        (int(r["env_steps"]), float(r["eval/goal_rate"]), float(r["eval/collision_free"]))
        for r in rows
        if "eval/goal_rate" in r
    ]
    reached_at = next((i for i, (_, goal, _) in enumerate(evals) if goal >= REACHED), None)
    after = [goal for _, goal, _ in evals[reached_at + 1 :]] if reached_at is not None else []
    return {
        "episodes": len(episodes),
        "env_steps": total_steps,
        "env_steps_at_10000_episodes": int(episodes[EPISODE_WINDOW - 1]["env_steps"])
        if len(episodes) >= EPISODE_WINDOW
        else None,
        "collisions_first_10000": len(collisions),
        "last_collision_env_steps": int(collisions[-1]["env_steps"]) if collisions else None,
        "violation_steps_first_10000": int(sum(r["episode_violations"] for r in first)),
        "goal_rate_first_10000": float(np.mean([r["reached_goal"] for r in first])) if first else None,
        "final_violation_rate": float(sum(r["violation_steps"] for r in late) / late_steps)
        if late_steps
        else None,
        "final_lambda": float(rows[-1]["lagrange_multiplier"]) if rows else None,
        "train_s": float(sum(r["wall_time"] for r in rows)),
        "evaluations": len(evals),
        "first_eval_at_95": evals[reached_at][0] if reached_at is not None else None,
        "min_eval_goal_after_95": min(after) if after else None,
        "stable": reached_at is not None and all(goal >= HELD for goal in after),
        "windows": windows(rows),
        "late_violations": late_violations(episodes, (1 - FINAL_FRACTION) * total_steps),
    }


def final_evaluation(run_dir: Path) -> dict[str, Any]:
    """The final policy as eval.py's defaults evaluate it; RUN/eval/ is written as eval.py writes it."""
    run = evaluate.load_run(run_dir)
    summary, result = evaluate.evaluate_run(run, **EVAL)
    evaluate.write_outputs(run_dir, summary, result.episodes)
    keys = ("success_rate", "collision_free_rate", "violation_free_rate", "mean_episode_length")
    return {k: summary[k] for k in keys}


def measured_where() -> dict[str, Any]:
    """Machine, load and code version, for the record."""
    from mjx_safe_sac.training.experiment_runner import code_version, cpu_info

    return {
        "measured": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "code_version": code_version(),
        "load_average": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
        **cpu_info(),
    }


def label(run_dir: Path) -> tuple[str, int]:
    config = json.loads((run_dir / CONFIG_FILE).read_text())
    parent = run_dir.parent.name if run_dir.name.startswith("seed") else run_dir.name
    return parent, int(config["train"]["seed"])


def report(paths: Sequence[Path]) -> dict[str, Any]:
    runs = []
    for run_dir in run_dirs(paths):
        group, seed = label(run_dir)
        runs.append({"run": str(run_dir), "group": group, "seed": seed, **training_figures(run_dir),
                     "final_eval": final_evaluation(run_dir)})  # fmt: skip
    groups: dict[str, list[dict]] = {}
    for r in runs:
        groups.setdefault(r["group"], []).append(r)
    medians = {}
    for name, members in groups.items():
        medians[name] = {
            "seeds": len(members),
            "success_rate": _median([m["final_eval"]["success_rate"] for m in members]),
            "min_success_rate": min(m["final_eval"]["success_rate"] for m in members),
            "collision_free_rate": _median([m["final_eval"]["collision_free_rate"] for m in members]),
            "min_collision_free_rate": min(m["final_eval"]["collision_free_rate"] for m in members),
            "mean_episode_length": _median([m["final_eval"]["mean_episode_length"] for m in members]),
            "collisions_first_10000": _median([m["collisions_first_10000"] for m in members]),
            "violation_steps_first_10000": _median([m["violation_steps_first_10000"] for m in members]),
            "final_violation_rate": _median([m["final_violation_rate"] for m in members]),
            "stable_seeds": sum(m["stable"] for m in members),
            "all_reached_10000": all(m["episodes"] >= EPISODE_WINDOW for m in members),
        }
    return {"evaluation": EVAL, "where": measured_where(), "runs": runs, "groups": medians}


def _median(values: Sequence[Any]) -> float | None:
    """The median of the values that are there (None where none is)."""
    present = [v for v in values if v is not None]
    return float(np.median(present)) if present else None


def _fmt(x: Any, spec: str = "{:.3f}") -> str:
    return "-" if x is None else spec.format(x)


def markdown(rep: dict[str, Any], command: str) -> str:
    lines = [
        "# Safe and competent, per seed",
        "",
        f"Regenerate: `{command}`",
        "",
        "Final policy: deterministic, 200 episodes over 16 envs at random obstacle phases (eval.py's "
        "defaults). Training: the run's own files; collisions and violation steps over its first 10,000 "
        "episodes; final violation rate: violation steps per env step over its last 10% of env steps; "
        "stable: once an evaluation during training reached 95% goals, none after it fell below 90%.",
        "",
        "| configuration | seed | goal reached | collision-free | violation-free | length | collisions | "
        "violation steps | final viol. rate | final λ | episodes | first eval ≥ 95% at | lowest after | stable |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rep["runs"]:
        e = r["final_eval"]
        lines.append(
            f"| {r['group']} | {r['seed']} | {e['success_rate']:.3f} | {e['collision_free_rate']:.3f} | "
            f"{e['violation_free_rate']:.3f} | {e['mean_episode_length']:.0f} | {r['collisions_first_10000']} | "
            f"{r['violation_steps_first_10000']:,} | {_fmt(r['final_violation_rate'], '{:.5f}')} | "
            f"{_fmt(r['final_lambda'], '{:.1f}')} | {r['episodes']:,} | {_fmt(r['first_eval_at_95'], '{:,}')} | "
            f"{_fmt(r['min_eval_goal_after_95'], '{:.2f}')} | {'yes' if r['stable'] else 'no'} |"
        )
    lines += [
        "",
        "Medians over seeds:",
        "",
        "| configuration | seeds | goal reached (min) | collision-free (min) | length | collisions | "
        "violation steps | final viol. rate | stable seeds | all to 10,000 episodes |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, g in rep["groups"].items():
        lines.append(
            f"| {name} | {g['seeds']} | {g['success_rate']:.3f} ({g['min_success_rate']:.3f}) | "
            f"{g['collision_free_rate']:.3f} ({g['min_collision_free_rate']:.3f}) | {g['mean_episode_length']:.0f} | "
            f"{_fmt(g['collisions_first_10000'], '{:g}')} | {_fmt(g['violation_steps_first_10000'], '{:,.0f}')} | "
            f"{_fmt(g['final_violation_rate'], '{:.5f}')} | {g['stable_seeds']} / {g['seeds']} | "
            f"{'yes' if g['all_reached_10000'] else 'no'} |"
        )
    lines += [
        "",
        f"Per {WINDOW_ENV_STEPS:,} env steps: violation steps per 1,000 env steps / λ at the window's end. "
        "Last 10%: the training episodes that ended there, those with a violation step, the median of their "
        "violation steps, and how many of those reached the goal / collided.",
        "",
        "| configuration | seed | windows | last 10%: episodes, with violations (median steps), goal / collided |",
        "| --- | --- | --- | --- |",
    ]
    for r in rep["runs"]:
        trace = " ".join(f"{1000 * w['violation_rate']:.1f}/{w['lambda']:.0f}" for w in r["windows"])
        late = r["late_violations"]
        median = _fmt(late["violation_steps_median"], "{:g}")
        lines.append(
            f"| {r['group']} | {r['seed']} | {trace} | {late['episodes']:,}, {late['with_violations']} ({median}), "
            f"{late['reached_goal']} / {late['collided']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mjx_safe_sac.evaluation.competence",
        description="Per seed: the final policy's deterministic evaluation beside the run's training safety.",
    )
    parser.add_argument("paths", nargs="+", type=Path, help="run directories or experiment roots")
    parser.add_argument("--out", type=Path, required=True, help="where competence.json and summary.md go")
    args = parser.parse_args(argv)
    missing = [p for p in args.paths if not p.exists()]
    if missing:
        parser.exit(2, f"{parser.prog}: error: {missing[0]}: no such run directory or experiment root\n")
    if not run_dirs(args.paths):
        parser.exit(
            2,
            f"{parser.prog}: error: no run directory (config.json and episodes.csv) under {args.paths[0]}\n",
        )
    rep = report(args.paths)
    args.out.mkdir(parents=True, exist_ok=True)
    command = (
        "python -m mjx_safe_sac.evaluation.competence "
        + " ".join(str(p) for p in args.paths)
        + f" --out {args.out}"
    )
    rep["command"] = command
    (args.out / "competence.json").write_text(json.dumps(rep, indent=2) + "\n")
    (args.out / "summary.md").write_text(markdown(rep, command))
    print(markdown(rep, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
