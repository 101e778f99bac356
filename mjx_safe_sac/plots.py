"""``python -m mjx_safe_sac.plots``: the paper's figures from run directories or an experiment root.

Inputs: experiment roots (``experiment.json``, as ``experiments.py`` writes), run directories
(``config.json``, ``metrics.jsonl``, ``episodes.csv``, as ``train.py`` writes), or folders holding run
directories. Runs whose configs are equal but for the seed form one group (one line, one colour); each
figure shows the mean over a group's seeds with a min-max band, against episodes.

Figures written to ``--out``:
  reward.png      average reward per step of each episode, moving average over episodes (paper Fig. 2)
  violations.png  cumulative violation steps (Fig. 3a)
  collisions.png  cumulative collisions (Fig. 3b)
  success.png     violation-free, collision-free and goal-reached episodes, % per group (Fig. 4)
  lambda.png      the Lagrange multiplier against env steps (per_link_lambda runs: the largest lambda_i)
  lambda_links.png  with per_link_lambda runs: each link's lambda_i, one panel per link
  alpha.png       mean total violations / collisions per alpha (Table 2), when the groups differ in alpha
  cost_limit.png  cumulative violations and collisions per cost limit d (Fig. 5), when they differ in d
  scaling.png     collisions per episode against the env count, and against wall-clock (safe_scaling;
                  ``--env-steps N`` compares the env counts at N env steps per seed, not at an episode count)
and ``summary.md`` (printed too): per-group and per-seed totals, and the alpha, ablation and scaling
tables where the runs are those experiments' (``tables.py``; ``--env-steps N`` counts the ablation table
over each run's first N env steps too, the way update ratios compare).

Unequal lengths: every run is cut to the same number of episodes, so all totals are comparable: the
experiment's ``--episodes`` target when every run reached it (no message), else the shortest run's count,
with a one-line warning (``--strict`` refuses instead, exit 2). Missing or unreadable files: a one-line
error naming the file, exit 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from mjx_safe_sac.evaluation.run_groups import (
    METHOD_COLOURS,
    METHOD_LABELS,
    Group,
    PlotError,
    Totals,
    band,
    load_groups,
    moving_average,
    reward_per_step,
    varying_fields,
)

PROG = "python -m mjx_safe_sac.plots"


def common_length(groups: Sequence[Group], target: int | None, strict: bool, requested: int | None) -> int:
    """The episode count every run is cut to (see the module docstring)."""
    runs = [r for g in groups for r in g.runs]
    empty = [r for r in runs if len(r) == 0]
    if empty:
        raise PlotError(f"{empty[0].path}: no finished episodes yet")
    shortest = min(runs, key=len)
    longest = max(runs, key=len)
    want = requested or target
    if want is not None and len(shortest) >= want:
        return want
    if len(shortest) == len(longest) and requested is None:
        return len(shortest)
    message = (
        f"unequal run lengths: {shortest.path} has {len(shortest):,} episodes, {longest.path} "
        f"{len(longest):,}" + (f" (wanted {want:,})" if want else "")
    )
    if strict:
        raise PlotError(message + "; refusing (--strict)")
    print(f"{PROG}: warning: {message}; cutting every run to {len(shortest):,} episodes", file=sys.stderr)
    return len(shortest)


# -- per-run series -------------------------------------------------------------------------------------


# -- figures --------------------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(
        {
            "font.size": 13,
            "axes.titlesize": 14,
            "axes.labelsize": 13,
            "legend.fontsize": 12,
            "figure.dpi": 110,
            "savefig.dpi": 110,
            "axes.grid": True,
            "grid.alpha": 0.3,
        }
    )
    return plt


def _curve_axes(ax: Any, groups: Sequence[Group], series: Any, n: int) -> None:
    x = np.arange(1, n + 1)
    for g in groups:
        mean, lo, hi = band([series(r) for r in g.runs])
        ax.plot(x, mean, color=g.colour, lw=2, label=f"{g.label} ({len(g.runs)} seeds)")
        ax.fill_between(x, lo, hi, color=g.colour, alpha=0.25, lw=0)
    ax.set_xlabel("episode")
    ax.legend(loc="best")


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path)
    _pyplot().close(fig)
    return path


def plot_reward(groups: Sequence[Group], n: int, window: int, out: Path) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    _curve_axes(ax, groups, lambda r: moving_average(reward_per_step(r, n), window), n)
    ax.set_ylabel("average reward per step")
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.set_title(
        f"Reward per episode ({window}-episode moving average; band: min-max over seeds)", fontsize=12
    )
    return _save(fig, out / "reward.png")


def plot_cumulative(groups: Sequence[Group], n: int, column: str, ylabel: str, name: str, out: Path) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    _curve_axes(ax, groups, lambda r: np.cumsum(r.episodes[column][:n]), n)
    ax.set_ylabel(ylabel)
    ax.set_title(f"{ylabel.capitalize()} (mean; band: min-max over seeds)", fontsize=12)
    return _save(fig, out / name)


def plot_success(groups: Sequence[Group], n: int, out: Path) -> Path:
    plt = _pyplot()
    names = [
        ("violation_free", "violation-free"),
        ("collision_free", "collision-free"),
        ("reached_goal", "goal reached"),
    ]
    fig, ax = plt.subplots(figsize=(8, 5))
    width = 0.8 / len(groups)
    x = np.arange(len(names))
    for i, g in enumerate(groups):
        totals = [Totals.of(r, n) for r in g.runs]
        vals = np.array([[getattr(t, k) for k, _ in names] for t in totals])
        mean = vals.mean(0)
        err = np.stack([mean - vals.min(0), vals.max(0) - mean])
        pos = x - 0.4 + width * (i + 0.5)
        ax.bar(pos, mean, width, yerr=err, capsize=4, color=g.colour, label=g.label)
        for p, m, top in zip(pos, mean, vals.max(0)):
            ax.text(p, top + 1, f"{m:.0f}%", ha="center", va="bottom", fontsize=11)
    ax.set_xticks(x, [label for _, label in names])
    ax.set_ylabel("% of training episodes")
    ax.set_ylim(0, 112)
    ax.set_title(f"Success rates over {n:,} training episodes (mean; bars: min-max over seeds)", fontsize=12)
    ax.legend(loc="upper right")
    return _save(fig, out / "success.png")


def _steps_formatter() -> Any:
    from matplotlib.ticker import FuncFormatter

    return FuncFormatter(lambda x, _: f"{x / 1e6:g}M" if abs(x) >= 1e6 else f"{x / 1e3:g}k" if x else "0")


def plot_lambda(groups: Sequence[Group], out: Path) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    for g in groups:
        length = min(len(r.metrics) for r in g.runs)
        if length == 0:
            continue
        steps = np.array([row["env_steps"] for row in g.runs[0].metrics[:length]], dtype=float)
        mean, lo, hi = band(
            [np.array([row["lagrange_multiplier"] for row in r.metrics[:length]]) for r in g.runs]
        )
        ax.plot(steps, mean, color=g.colour, lw=2, label=g.label)
        ax.fill_between(steps, lo, hi, color=g.colour, alpha=0.25, lw=0)
    ax.set_xlabel("env steps per run")
    ax.xaxis.set_major_formatter(_steps_formatter())
    ax.set_ylabel("Lagrange multiplier λ (raw)")
    ax.set_title("Lagrange multiplier (mean; band: min-max over seeds)", fontsize=12)
    ax.legend(loc="best")
    return _save(fig, out / "lambda.png")


LINK_LAMBDA = "lagrange_multiplier_link{}"  # per_link_lambda runs' metrics (train.per_link_keys)


def has_link_lambdas(groups: Sequence[Group]) -> bool:
    """Whether some group's runs all logged one lambda per link (``per_link_lambda``)."""
    return any(
        g.runs and all(r.metrics and LINK_LAMBDA.format(0) in r.metrics[0] for r in g.runs) for g in groups
    )


def plot_lambda_links(groups: Sequence[Group], out: Path) -> Path:
    """One panel per point of L: each per-link group's lambda_i (mean, band min-max over seeds)."""
    from mjx_safe_sac.config import NUM_LINK_POINTS

    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(13, 7), sharex=True, sharey=True)
    for i, ax in enumerate(axes.flat[:NUM_LINK_POINTS]):
        key = LINK_LAMBDA.format(i)
        for g in groups:
            length = min(len(r.metrics) for r in g.runs) if g.runs else 0
            if length == 0 or not all(key in r.metrics[0] for r in g.runs):
                continue
            steps = np.array([row["env_steps"] for row in g.runs[0].metrics[:length]], dtype=float)
            mean, lo, hi = band([np.array([row[key] for row in r.metrics[:length]]) for r in g.runs])
            ax.plot(steps, mean, color=g.colour, lw=2, label=g.label)
            ax.fill_between(steps, lo, hi, color=g.colour, alpha=0.25, lw=0)
        ax.set_title(f"link {i}" + (" (flange)" if i == NUM_LINK_POINTS - 1 else ""), fontsize=11)
        ax.xaxis.set_major_formatter(_steps_formatter())
    for ax in axes[-1]:
        ax.set_xlabel("env steps per run")
    for ax in axes[:, 0]:
        ax.set_ylabel("λ_i (raw)")
    axes.flat[0].legend(loc="best")
    fig.suptitle("Per-link Lagrange multipliers (mean; band: min-max over seeds)", fontsize=12)
    return _save(fig, out / "lambda_links.png")


def plot_alpha(groups: Sequence[Group], n: int, out: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    alphas = [g.key["sac.alpha"] for g in groups]
    labels = [f"{a:g}" for a in alphas]
    for ax, field, title in zip(axes, ("violations", "collisions"), ("violation steps", "collisions")):
        vals = [np.array([getattr(Totals.of(r, n), field) for r in g.runs]) for g in groups]
        mean = np.array([v.mean() for v in vals])
        err = np.stack([mean - [v.min() for v in vals], [v.max() for v in vals] - mean])
        ax.bar(labels, mean, yerr=err, capsize=4, color=[g.colour for g in groups])
        ax.set_xlabel("entropy temperature α")
        ax.set_ylabel(f"total {title} (mean over seeds)")
        ax.set_title(f"Total {title} in {n:,} episodes", fontsize=12)
    return _save(fig, out / "alpha.png")


def plot_cost_limit(groups: Sequence[Group], n: int, out: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    for ax, column, ylabel in zip(
        axes,
        ("episode_violations", "collided"),
        ("(a) cumulative violation steps", "(b) cumulative collisions"),
    ):
        _curve_axes(ax, groups, lambda r, c=column: np.cumsum(r.episodes[c][:n]), n)
        ax.set_ylabel(ylabel)
    fig.suptitle("Cost limit d (mean; band: min-max over seeds)", fontsize=13)
    return _save(fig, out / "cost_limit.png")


# -- the command line -----------------------------------------------------------------------------------


def plot_scaling(
    groups: Sequence[Group], target: int | None, out: Path, env_steps: int | None = None
) -> Path:
    """(a) collisions per episode against the env count, per method; (b) cumulative collisions against
    wall-clock, one line per env count (the median seed's). ``env_steps``: at that many env steps per seed
    instead of at each method's episode cut."""
    from mjx_safe_sac import tables

    plt = _pyplot()
    rows = tables.scaling_rows(groups, target, env_steps)
    fig, (left, right) = plt.subplots(1, 2, figsize=(14, 5))
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        envs = np.array([r["num_envs"] for r in mine])
        per_episode = [tables.collisions_per_episode(r) for r in mine]
        mid = np.array([np.nanmedian(v) for v in per_episode])
        err = np.stack([mid - [np.nanmin(v) for v in per_episode], [np.nanmax(v) for v in per_episode] - mid])
        cut = f"{mine[0]['episodes'][0]:,} episodes" if env_steps is None else f"{env_steps:,} env steps"
        left.errorbar(envs, mid, yerr=err, marker="o", capsize=4, lw=2, color=METHOD_COLOURS.get(method),
                      label=f"{METHOD_LABELS.get(method, method)} ({cut})")  # fmt: skip
    left.set_xscale("log", base=2)
    every = sorted({r["num_envs"] for r in rows})
    left.set_xticks(every, [f"{n:,}" for n in every])
    left.minorticks_off()
    left.set_xlabel("parallel envs")
    left.set_ylabel("collisions per training episode")
    left.set_title("Training collisions per episode (median; bars: min-max over seeds)", fontsize=12)
    left.legend(loc="best")
    import matplotlib

    counts = sorted({r["num_envs"] for r in rows})
    cmap = matplotlib.colormaps["viridis"]
    styles = {"scalarized": "-", "lagrangian": "--"}
    for g in groups:
        method, envs = g.key.get("sac.method", ""), g.key["train.num_envs"]
        cuts = tables.run_cuts(groups, g, target, env_steps)
        by_collisions = sorted(zip(g.runs, cuts), key=lambda rn: Totals.of(*rn).collisions)
        run, n = by_collisions[len(g.runs) // 2]  # the median seed
        ends = run.episodes["env_steps"][:n]
        wall = [tables.wall_clock_at(run, e) for e in ends]
        right.plot(wall, np.cumsum(run.episodes["collided"][:n]), styles.get(method, "-"), lw=2,
                   color=cmap(0.9 * counts.index(envs) / max(len(counts) - 1, 1)),
                   label=f"{METHOD_LABELS.get(method, method)}, {envs:,} envs")  # fmt: skip
    right.set_xlabel("wall-clock s (all seeds of a configuration together)")
    right.set_ylabel("cumulative training collisions (median seed)")
    right.set_title("Collisions against wall-clock", fontsize=12)
    right.legend(loc="best", fontsize=9, ncol=2)
    return _save(fig, out / "scaling.png")


def plot_generalisation(table: dict[str, Any], out_path: Path) -> Path:
    """generalisation.png from a generalisation.json table: goal reached and collisions, % of episodes, per
    evaluation variant (held-out ones marked), one bar per training configuration at its median over
    seeds, every seed a dot."""
    from mjx_safe_sac.evaluation.generalisation import HELD_OUT

    plt = _pyplot()
    variants = list(table["variants"])
    configs = list(table["aggregate"])
    fig, axes = plt.subplots(2, 1, figsize=(max(8.0, 1.1 * len(variants) + 2), 8.5), sharex=True)
    width = 0.8 / max(len(configs), 1)
    x = np.arange(len(variants))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, key, label in zip(axes, ("success_rate", "collision_rate"), ("goal reached %", "collision %")):
        for i, config in enumerate(configs):
            pos = x - 0.4 + width * (i + 0.5)
            seeds = np.array(
                [
                    [100 * r["variants"][v][key] for v in variants]
                    for r in table["per_seed"]
                    if r["config"] == config
                ]
            )
            colour = colours[i % len(colours)]
            median = [100 * table["aggregate"][config]["variants"][v][key]["median"] for v in variants]
            ax.bar(pos, median, width * 0.9, color=colour, alpha=0.6, label=config)
            for dots in seeds:
                ax.plot(pos, dots, "o", color=colour, ms=4, mec="black", mew=0.5)
        ax.set_ylabel(label)
        ax.set_ylim(0, 105)
    axes[0].legend(
        loc="upper left", bbox_to_anchor=(1.01, 1.0), title="trained on\n(bars: median,\ndots: seeds)"
    )
    axes[1].set_xticks(
        x, [f"{v}\n(held out)" if v in HELD_OUT else v for v in variants], rotation=30, ha="right"
    )
    ev = table["evaluation"]
    axes[0].set_title(
        f"Deterministic policy, {ev['episodes']} episodes per variant, phase {ev.get('phase', 'start')}"
    )
    return _save(fig, Path(out_path))


def make_figures(
    groups: Sequence[Group],
    n: int,
    out: Path,
    window: int = 100,
    target: int | None = None,
    env_steps: int | None = None,
) -> list[Path]:
    """Every figure the groups allow; returns the files written (``env_steps``: the scaling figure's cut)."""
    out.mkdir(parents=True, exist_ok=True)
    window = max(1, min(window, n))
    files = [
        plot_reward(groups, n, window, out),
        plot_cumulative(groups, n, "episode_violations", "cumulative violation steps", "violations.png", out),
        plot_cumulative(groups, n, "collided", "cumulative collisions", "collisions.png", out),
        plot_success(groups, n, out),
        plot_lambda(groups, out),
    ]
    if has_link_lambdas(groups):
        files.append(plot_lambda_links(groups, out))
    varying = varying_fields(groups)
    if varying == ["sac.alpha"]:
        files.append(plot_alpha(groups, n, out))
    if varying == ["sac.cost_limit"]:
        files.append(plot_cost_limit(groups, n, out))
    from mjx_safe_sac import tables

    if tables.is_scaling(groups):
        files.append(plot_scaling(groups, target, out, env_steps))
    return files


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=PROG,
        allow_abbrev=False,
        description="Draw the paper's figures (PNG) and a markdown summary from runs.",
        epilog=__doc__.split("\n\n", 1)[1],  # the figure list and the unequal-length rule
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("inputs", nargs="+", type=Path, metavar="PATH",
                   help="experiment roots, run directories, or folders holding run directories")  # fmt: skip
    p.add_argument("--out", type=Path, default=None,
                   help="where the PNGs and summary.md go (default: PATH/figures for one PATH, else ./figures)")  # fmt: skip
    p.add_argument("--window", type=int, default=100, help="moving-average window in episodes (default: 100)")
    p.add_argument("--episodes", type=int, default=None,
                   help="cut every run to this many episodes (default: the experiment's target, else the shortest run)")  # fmt: skip
    p.add_argument("--env-steps", type=int, default=None, metavar="N",
                   help="safe_scaling or ablation runs: compare the env counts (the factors) at N env steps per seed "
                        "(the episodes finished by then; violation steps counted per step) instead of at an episode "
                        "count; the other figures and tables keep the episode cut")  # fmt: skip
    p.add_argument(
        "--strict", action="store_true", help="refuse runs of unequal length instead of cutting them"
    )
    return p


def fail(message: str) -> NoReturn:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def main(argv: list[str] | None = None) -> int:
    from mjx_safe_sac import tables

    args = build_parser().parse_args(argv)
    for name in ("window", "episodes", "env_steps"):
        value = getattr(args, name)
        if value is not None and value < 1:
            fail(f"--{name.replace('_', '-')}: must be >= 1, got {value}")
    out = args.out or (args.inputs[0] / "figures" if len(args.inputs) == 1 else Path("figures"))
    if out.exists() and not out.is_dir():
        fail(f"--out {out}: exists and is not a directory")
    try:
        groups, target = load_groups(args.inputs)
        # --episodes is the cut everywhere: the curves' common length and the scaling table's method cuts.
        target = args.episodes or target
        if args.env_steps is not None and not (tables.is_scaling(groups) or tables.is_ablation(groups)):
            fail(
                "--env-steps: only for a safe_scaling experiment (runs that differ in the env count) or an ablation"
            )
        n = common_length(groups, target, args.strict, args.episodes)
    except PlotError as exc:
        fail(str(exc))
    if args.env_steps is not None:
        for run in tables.short_runs(groups, args.env_steps):
            print(f"{PROG}: warning: {run.path} stopped at {tables.last_env_steps(run):,.0f} env steps, before "
                  f"--env-steps {args.env_steps:,}: counted to its end", file=sys.stderr)  # fmt: skip
    files = make_figures(groups, n, out, args.window, target, args.env_steps)
    summary = tables.summary_markdown(groups, n, target, args.env_steps)
    (out / "summary.md").write_text(summary)
    print(summary)
    print("wrote " + ", ".join(str(f) for f in [*files, out / "summary.md"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
