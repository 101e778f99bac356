"""Markdown tables of runs' totals: the per-group summary, the paper's Table 2 (alpha), the ablation and
the safe-scaling table. ``plots.main`` writes them to summary.md; they read the groups ``plots`` loads."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from mjx_safe_sac.config import SACConfig
from mjx_safe_sac.evaluation.run_groups import (
    METHOD_LABELS,
    PAPER_COMPARE,
    PAPER_TABLE2,
    Group,
    Totals,
    varying_fields,
)
from mjx_safe_sac.protocols import ABLATION_FACTORS


def mean_range(values: Sequence[float], fmt: str = ",.0f") -> str:
    """Values over seeds as "mean [min, max]"."""
    v = np.asarray(values, dtype=float)
    return f"{v.mean():{fmt}} [{v.min():{fmt}}, {v.max():{fmt}}]"


# -- the paper's tables ---------------------------------------------------------------------------------------------


def summary_markdown(
    groups: Sequence[Group], n: int, target: int | None = None, env_steps: int | None = None
) -> str:
    """Per-group and per-seed totals over the first n episodes, plus the paper's references, and the
    table of the experiment the groups are (``target``: its episode target, for the scaling table's cuts;
    ``env_steps``: the scaling or ablation table at that many env steps per seed instead)."""
    varying = varying_fields(groups)
    lines = [
        f"Totals over the first {n:,} training episodes of each run (mean over seeds, [min, max] over seeds).",
        "",
        "| configuration | seeds | violation steps | collisions | goals | violation-free % | collision-free % "
        "| reward/step (last 10%) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for g in groups:
        t = [Totals.of(r, n) for r in g.runs]

        def cell(field: str, fmt: str = ",.0f", t: list[Totals] = t) -> str:
            return mean_range([getattr(x, field) for x in t], fmt)

        lines.append(
            f"| {g.label} | {len(g.runs)} | {cell('violations')} | {cell('collisions')} | {cell('goals')} "
            f"| {cell('violation_free', '.1f')} | {cell('collision_free', '.1f')} | {cell('reward_per_step', '.3f')} |"
        )
    lines += ["", "Per seed:", "", "| configuration | seed | violation steps | collisions | goals | violation-free % "
              "| collision-free % | reward/step (last 10%) | run |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for g in groups:
        for r in sorted(g.runs, key=lambda r: r.seed):
            t = Totals.of(r, n)
            lines.append(
                f"| {g.label} | {r.seed} | {t.violations:,.0f} | {t.collisions:,.0f} | {t.goals:,.0f} "
                f"| {t.violation_free:.1f} | {t.collision_free:.1f} | {t.reward_per_step:.3f} | {r.path} |"
            )
    if varying == ["sac.method"]:
        lines += ["", "Paper (its Section 5, 10,000 episodes): violation steps / collisions: "
                  + "; ".join(f"{METHOD_LABELS[m]} ≈ {v:,} / {c:,}" for m, (v, c) in PAPER_COMPARE.items())
                  + "; reward per step ≈ -0.66 (LM), -0.62 (scalarized)."]  # fmt: skip
    if varying == ["sac.alpha"]:
        lines += ["", alpha_markdown(groups, n)]
    if varying in (["sac.multiplier"], ["sac.per_link_lambda"]):
        lines += ["", multiplier_markdown(groups, n)]
    ablation = ablation_markdown(groups, n, env_steps)
    if ablation:
        lines += ["", ablation]
    if is_scaling(groups):
        lines += ["", scaling_markdown(groups, target, env_steps)]
    return "\n".join(lines) + "\n"


def final_lambda(run: Any) -> float:
    """The multiplier at the run's last logged row (per-link runs: their largest lambda_i)."""
    return float(run.metrics[-1]["lagrange_multiplier"]) if run.metrics else float("nan")


def multiplier_markdown(groups: Sequence[Group], n: int) -> str:
    """The multipliers and per_link experiments' table: per group, cumulative violation steps and
    collisions over the first n episodes, each against the reference group's (the one at the defaults:
    the gradient rule, one lambda; else the first), the final violation rate and reward, and lambda at the
    end; mean [min, max] over seeds."""
    defaults = SACConfig()
    fields = varying_fields(groups)
    reference = next(
        (g for g in groups if all(g.key.get(f) == getattr(defaults, f.partition(".")[2]) for f in fields)),
        groups[0],
    )
    first = [Totals.of(r, n) for r in reference.runs]
    base_violations = float(np.mean([t.violations for t in first]))
    base_collisions = float(np.mean([t.collisions for t in first]))

    def rel(value: float, base: float) -> str:
        return f"{100.0 * (value / base - 1.0):+.0f}%" if base > 0 else "-"

    rows = [
        f"Multiplier rules, first {n:,} episodes: cumulative totals (mean [min, max] over seeds, and the "
        f"mean's change against {reference.label}); final rates over the last 10% of those episodes.",
        "",
        "| configuration | seeds | violation steps | vs reference | collisions | vs reference "
        "| final violation steps per env step | reward/step (last 10%) | λ at end |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for g in groups:
        t = [Totals.of(r, n) for r in g.runs]
        violations = [x.violations for x in t]
        collisions = [x.collisions for x in t]
        rows.append(
            f"| {g.label} | {len(g.runs)} | {mean_range(violations)} | {rel(np.mean(violations), base_violations)} "
            f"| {mean_range(collisions)} | {rel(np.mean(collisions), base_collisions)} "
            f"| {mean_range([x.final_violation_rate for x in t], '.4f')} "
            f"| {mean_range([x.reward_per_step for x in t], '.3f')} "
            f"| {mean_range([final_lambda(r) for r in g.runs], ',.1f')} |"
        )
    return "\n".join(rows)


def ablation_factor(group: Group) -> tuple[str, str] | None:
    """(method, factor) of an ablation group, read from its directory name ``ROOT/METHOD-FACTOR/seedS``."""
    method, _, factor = group.runs[0].path.parent.name.partition("-")
    if method in METHOD_LABELS and factor in ABLATION_FACTORS and group.key.get("sac.method") == method:
        return method, factor
    return None


def is_ablation(groups: Sequence[Group]) -> bool:
    """Whether every group is an ablation factor's (``ROOT/METHOD-FACTOR/seedS``)."""
    return bool(groups) and all(ablation_factor(g) is not None for g in groups)


def ablation_markdown(groups: Sequence[Group], n: int, env_steps: int | None = None) -> str:
    """The ablation table: per factor, each method's cumulative collisions and violation steps over the
    first n episodes (mean [min, max] over seeds) and LM / scalarized of the means. With ``env_steps``, over
    each run's first that many env steps per seed instead (the episodes finished by then; violation steps
    counted per step), which is how update ratios compare. Empty if the groups are not an ablation's."""
    cells: dict[str, dict[str, list[Totals]]] = {}
    for g in groups:
        found = ablation_factor(g)
        if found is None:
            return ""
        method, factor = found
        counts = [n if env_steps is None else episodes_by(r, env_steps) for r in g.runs]
        cells.setdefault(factor, {})[method] = [totals_at(r, c, env_steps) for r, c in zip(g.runs, counts)]

    def stat(t: list[Totals] | None, field: str) -> tuple[str, float]:
        if not t:
            return "-", float("nan")
        v = [getattr(x, field) for x in t]
        return mean_range(v), float(np.mean(v))

    if env_steps is None:
        over, episodes_column = f"first {n:,} episodes", ""
    else:
        over = f"first {env_steps:,} env steps per seed (violation steps counted per step)"
        episodes_column = " episodes finished (scalarized / LM) |"
    rows = [
        f"Ablation, {over}: cumulative collisions and violation steps, mean [min, max] over seeds.",
        "",
        "| factor | scalarized collisions | scalarized violations | LM collisions | LM violations "
        "| LM / scalarized collisions | LM / scalarized violations |" + episodes_column,
        "| --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if episodes_column else ""),
    ]
    ratio = lambda a, b: f"{a / b:.2f}" if b > 0 and np.isfinite(a) else "-"  # noqa: E731
    for factor in ABLATION_FACTORS:
        if factor not in cells:
            continue
        sc, lm = cells[factor].get("scalarized"), cells[factor].get("lagrangian")
        if sc is None and factor == "lm_x10":
            sc = cells.get("defaults", {}).get("scalarized")  # x10 does not apply to scalarized
        (sc_c, sc_cm), (sc_v, sc_vm) = stat(sc, "collisions"), stat(sc, "violations")
        (lm_c, lm_cm), (lm_v, lm_vm) = stat(lm, "collisions"), stat(lm, "violations")
        row = f"| {factor} | {sc_c} | {sc_v} | {lm_c} | {lm_v} | {ratio(lm_cm, sc_cm)} | {ratio(lm_vm, sc_vm)} |"
        if episodes_column:
            row += f" {stat(sc, 'episodes')[0]} / {stat(lm, 'episodes')[0]} |"
        rows.append(row)
    return "\n".join(rows)


def alpha_markdown(groups: Sequence[Group], n: int) -> str:
    """Table 2: mean violations / collisions per alpha, ours beside the paper's (6,000 episodes)."""
    header = "| | " + " | ".join(f"α = {g.key['sac.alpha']:g}" for g in groups) + " |"
    rows = [header, "| --- |" + " --- |" * len(groups)]
    mean = lambda g, f: np.mean([getattr(Totals.of(r, n), f) for r in g.runs])  # noqa: E731
    rows.append(
        f"| violations, ours ({n:,} ep) | "
        + " | ".join(f"{mean(g, 'violations'):,.1f}" for g in groups)
        + " |"
    )
    rows.append(
        f"| collisions, ours ({n:,} ep) | "
        + " | ".join(f"{mean(g, 'collisions'):,.1f}" for g in groups)
        + " |"
    )
    paper = [PAPER_TABLE2.get(round(g.key["sac.alpha"], 6)) for g in groups]
    rows.append(
        "| violations, paper (6,000 ep) | " + " | ".join(f"{p[0]:,}" if p else "-" for p in paper) + " |"
    )
    rows.append(
        "| collisions, paper (6,000 ep) | " + " | ".join(f"{p[1]:,}" if p else "-" for p in paper) + " |"
    )
    return "\n".join(rows)


# -- safe scaling ---------------------------------------------------------------------------------------


def is_scaling(groups: Sequence[Group]) -> bool:
    """Whether the groups differ in the env count (and at most in the method): a safe_scaling experiment."""
    varying = set(varying_fields(groups))
    return "train.num_envs" in varying and varying <= {"train.num_envs", "sac.method"}


def method_cuts(groups: Sequence[Group], target: int | None) -> dict[str, int]:
    """Each method's episode count to compare its env counts at: the target if all its runs reached it,
    else its shortest run's (a step cap stops the methods at different counts)."""
    cuts: dict[str, int] = {}
    for g in groups:
        method = g.key.get("sac.method", "")
        shortest = min(len(r) for r in g.runs)
        cuts[method] = min(cuts.get(method, shortest), shortest)
    return {m: min(n, target) if target else n for m, n in cuts.items()}


def wall_clock_at(run: Any, env_steps: float) -> float:
    """Seconds of training (the metrics' per-iteration wall time, all seeds of a vmapped group together)
    until the iteration that reached ``env_steps``."""
    steps = np.array([row["env_steps"] for row in run.metrics], dtype=float)
    wall = np.cumsum([row.get("wall_time", 0.0) for row in run.metrics])
    i = min(int(np.searchsorted(steps, env_steps)), len(wall) - 1)
    return float(wall[i]) if len(wall) else float("nan")


def lambda_crossing(run: Any) -> float:
    """The env step at which lambda first reached 0 (NaN if it never did)."""
    return next((float(r["env_steps"]) for r in run.metrics if r["lagrange_multiplier"] >= 0), float("nan"))


def episodes_by(run: Any, env_steps: float) -> int:
    """How many of the run's episodes had finished by ``env_steps`` env steps per seed."""
    return int(np.searchsorted(run.episodes["env_steps"], env_steps, side="right"))


def violations_by(run: Any, env_steps: float) -> float:
    """Violation steps up to ``env_steps``, counted per step (the metrics' rows): episodes still in flight
    included, which an episode cut leaves out."""
    return float(sum(row.get("violation_steps", 0) for row in run.metrics if row["env_steps"] <= env_steps))


def totals_at(run: Any, episodes: int, env_steps: int | None) -> Totals:
    """The run's totals over its first ``episodes`` episodes; with ``env_steps`` (the episodes finished by
    then), its violation steps counted per step up to there instead, episodes in flight included."""
    totals = Totals.of(run, episodes)
    if env_steps is None:
        return totals
    return dataclasses.replace(totals, violations=violations_by(run, env_steps))


def last_env_steps(run: Any) -> float:
    return float(run.metrics[-1]["env_steps"]) if run.metrics else 0.0


def short_runs(groups: Sequence[Group], env_steps: float) -> list[Any]:
    """The runs that stopped (their episode target, or killed) before ``env_steps``."""
    return [r for g in groups for r in g.runs if last_env_steps(r) < env_steps]


def run_cuts(groups: Sequence[Group], group: Group, target: int | None, env_steps: int | None) -> list[int]:
    """How many of each of the group's runs' episodes the scaling table and figure count: its method's
    episode cut, or (with ``env_steps``) those finished by that many env steps per seed."""
    if env_steps is None:
        return [method_cuts(groups, target)[group.key.get("sac.method", "")]] * len(group.runs)
    return [episodes_by(r, env_steps) for r in group.runs]


def scaling_rows(
    groups: Sequence[Group], target: int | None, env_steps: int | None = None
) -> list[dict[str, Any]]:
    """Per configuration (method, env count): medians and ranges over seeds at the method's episode cut, or,
    with ``env_steps``, at that many env steps per seed (each run's episodes finished by then, and its
    violation steps counted per step; a run that stopped before is counted to its end)."""
    rows = []
    for g in sorted(groups, key=lambda g: (g.key.get("sac.method", ""), g.key["train.num_envs"])):
        counts = run_cuts(groups, g, target, env_steps)
        totals = [totals_at(r, n, env_steps) for r, n in zip(g.runs, counts)]
        if env_steps is None:
            ends = [float(r.episodes["env_steps"][n - 1]) for r, n in zip(g.runs, counts)]
        else:
            ends = [min(float(env_steps), last_env_steps(r)) for r in g.runs]
        rows.append(
            {
                "method": g.key.get("sac.method", ""),
                "num_envs": int(g.key["train.num_envs"]),
                "seeds": len(g.runs),
                "episodes": np.array(counts),
                "env_steps": np.array(ends),
                "collisions": np.array([t.collisions for t in totals]),
                "violations": np.array([t.violations for t in totals]),
                "violation_free": np.array([t.violation_free for t in totals]),
                "lambda_crossing": np.array([lambda_crossing(r) for r in g.runs]),
                "wall_clock": np.array([wall_clock_at(r, e) for r, e in zip(g.runs, ends)]),
            }
        )
    return rows


def collisions_per_episode(row: dict[str, Any]) -> np.ndarray:
    """Each seed's collisions per finished episode (NaN for a seed with none finished)."""
    return np.where(row["episodes"] > 0, row["collisions"] / np.maximum(row["episodes"], 1), np.nan)


def scaling_markdown(groups: Sequence[Group], target: int | None, env_steps: int | None = None) -> str:
    """The safe-scaling table: each method at each env count over the same number of episodes, or (with
    ``env_steps``) over the same env steps per seed."""
    rows = scaling_rows(groups, target, env_steps)
    reference = {r["method"]: r for r in rows if r["num_envs"] == 64}

    def rng(v: np.ndarray, f: str = ",.0f") -> str:
        if np.all(np.isnan(v)):
            return "never"
        return f"{np.nanmedian(v):{f}} [{np.nanmin(v):{f}}, {np.nanmax(v):{f}}]" + (
            f" ({int(np.sum(np.isnan(v)))} never)" if np.any(np.isnan(v)) else ""
        )

    if env_steps is None:
        over = "over the same number of training episodes"
        columns = "| episodes | env steps to them |"
    else:
        over = (f"over the same {env_steps:,} env steps per seed (the episodes finished by then; violation steps "
                "counted per step, episodes in flight included)")  # fmt: skip
        columns = "| episodes finished | env steps counted |"
    lines = [
        f"Safe scaling: each method's env counts {over} (median [min, max] over seeds; collisions / episode: "
        "the median seed's; wall-clock: the seeds together, as one vmapped program).",
        "",
        f"| method | envs | seeds {columns} collisions | collisions / episode | vs 64 envs "
        "| violation steps | violation-free % | λ >= 0 at env step | wall-clock s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        per_episode = float(np.nanmedian(collisions_per_episode(r)))
        ref = reference.get(r["method"])
        ratio = float(np.nanmedian(collisions_per_episode(ref))) if ref is not None else float("nan")
        versus = f"{per_episode / ratio:.2f}x" if ratio > 0 else "-"
        episodes = f"{r['episodes'][0]:,}" if env_steps is None else rng(r["episodes"].astype(float))
        lines.append(
            f"| {METHOD_LABELS.get(r['method'], r['method'])} | {r['num_envs']:,} | {r['seeds']} | {episodes} "
            f"| {rng(r['env_steps'])} | {rng(r['collisions'])} | {per_episode:.4f} | {versus} "
            f"| {rng(r['violations'])} | {rng(r['violation_free'], '.1f')} | {rng(r['lambda_crossing'])} "
            f"| {rng(r['wall_clock'], ',.1f')} |"
        )
    return "\n".join(lines)
