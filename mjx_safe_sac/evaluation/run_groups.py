"""Runs read back for analysis: run directories (``train.py``'s or an experiment's) read into ``Run``s,
grouped by config (seed and ``NON_CONFIG_FIELDS`` aside) into ``Group``s, cut to a common length, and
counted (``Totals``), with the paper's reference numbers. ``plots`` draws them and ``tables`` tabulates
them."""

from __future__ import annotations

import csv
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mjx_safe_sac.config import RESUMABLE_FIELDS
from mjx_safe_sac.training.metrics import (
    CONFIG_FILE,
    EPISODE_COLUMNS,
    EPISODES_FILE,
    EXPERIMENT_FILE,
    METRICS_FILE,
)

METHOD_LABELS = {"lagrangian": "LM (lagrangian)", "scalarized": "scalarized + LM"}
METHOD_COLOURS = {"lagrangian": "tab:blue", "scalarized": "tab:orange"}  # the paper's colours
FIELD_LABELS = {"sac.alpha": "α", "sac.cost_limit": "d", "sac.method": "method"}
# The paper's Section 5: its means over seeds.
PAPER_TABLE2 = {
    0.05: (14_813, 169),
    0.1: (15_189, 215),
    0.2: (21_314, 682),
    0.3: (15_845, 256),
    0.4: (24_864, 590),
}
PAPER_COMPARE = {"lagrangian": (48_000, 3_100), "scalarized": (17_000, 170)}  # violations, collisions


class PlotError(ValueError):
    """Bad plot input: a one-line message."""


@dataclasses.dataclass
class Run:
    path: Path
    config: dict[str, Any]
    episodes: dict[str, np.ndarray]  # EPISODE_COLUMNS, one entry per finished episode, in order
    metrics: list[dict[str, Any]]

    @property
    def seed(self) -> int:
        return int(self.config["train"]["seed"])

    def __len__(self) -> int:
        return len(self.episodes["episode_return"])


# A group label listing the differing fields longer than this is replaced by its configuration's name.
MAX_FIELD_LABEL = 60


@dataclasses.dataclass
class Group:
    label: str
    runs: list[Run]
    key: dict[str, Any]  # the flattened config without the seed and stop fields
    colour: str = "tab:gray"


# -- reading --------------------------------------------------------------------------------------------


def _flatten(config: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for section, fields in config.items():
        for name, value in fields.items():
            out[f"{section}.{name}"] = tuple(value) if isinstance(value, list) else value
    return out


# Fields that say how long or how a run was run, not what it learned with: equal-config grouping ignores them
# (the seed aside, those a resume may change: they never change what an iteration computes).
NON_CONFIG_FIELDS = {"train.seed", *(f"train.{name}" for name in RESUMABLE_FIELDS)}


def read_run(path: Path) -> Run:
    """One run directory; a missing or unreadable file is a PlotError naming it."""
    for name in (CONFIG_FILE, EPISODES_FILE, METRICS_FILE):
        if not (path / name).is_file():
            raise PlotError(f"{path}: missing {name} (not a finished or started run directory?)")
    try:
        config = json.loads((path / CONFIG_FILE).read_text())
        config["train"]["seed"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise PlotError(
            f"{path / CONFIG_FILE}: unreadable run config ({type(exc).__name__}: {exc})"
        ) from None
    return Run(path, config, _read_episodes(path / EPISODES_FILE), _read_metrics(path / METRICS_FILE))


def _read_episodes(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in EPISODE_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise PlotError(f"{path}: missing column {missing[0]!r}")
        rows = list(reader)
    values: list[list[float]] = []
    for i, row in enumerate(rows):
        try:
            values.append([float(row[c]) for c in EPISODE_COLUMNS])
        except (TypeError, ValueError):
            if i == len(rows) - 1:  # a run still writing: its last line may be cut
                break
            raise PlotError(f"{path}: unreadable row {i + 2}") from None
    table = np.asarray(values, dtype=np.float64).reshape(-1, len(EPISODE_COLUMNS))
    return {c: table[:, j] for j, c in enumerate(EPISODE_COLUMNS)}


def _read_metrics(path: Path) -> list[dict[str, Any]]:
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    rows = []
    for i, line in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # a run still writing
                break
            raise PlotError(f"{path}: unreadable line {i + 1}") from None
    return rows


def find_runs(path: Path) -> tuple[list[Path], int | None, dict[Path, str], str | None]:
    """The run directories an input names, the experiment's episode target if it is a root, the
    configuration name of each run such a root lists, and the config field the experiment varies."""
    if not path.exists():
        raise PlotError(f"{path}: no such file or directory")
    if not path.is_dir():
        raise PlotError(f"{path}: not a directory")
    if (path / EXPERIMENT_FILE).is_file():
        try:
            record = json.loads((path / EXPERIMENT_FILE).read_text())
            names = {path / r: str(c["name"]) for c in record["configurations"] for r in c["runs"]}
            target = record.get("stop", {}).get("episodes")
            field = record.get("field") or None
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
            raise PlotError(f"{path / EXPERIMENT_FILE}: unreadable ({type(exc).__name__}: {exc})") from None
        return list(names), target, names, field
    if (path / CONFIG_FILE).is_file():
        return [path], None, {}, None
    runs = sorted(p.parent for p in path.rglob(CONFIG_FILE))
    if not runs:
        raise PlotError(f"{path}: no run directories ({CONFIG_FILE}) found")
    return runs, None, {}, None


def load_groups(inputs: Sequence[Path]) -> tuple[list[Group], int | None]:
    """Read every run, group them by config (seed aside), and label the groups by what differs."""
    paths: list[Path] = []
    targets = set()
    names: dict[Path, str] = {}
    fields: list[str] = []  # what the experiment roots among the inputs vary
    for p in inputs:
        found, target, found_names, field = find_runs(Path(p))
        paths += [r for r in found if r not in paths]
        targets.add(target)
        names.update(found_names)
        if field is not None and field not in fields:
            fields.append(field)
    runs = [read_run(p) for p in paths]
    groups: list[Group] = []
    for run in runs:
        key = {k: v for k, v in _flatten(run.config).items() if k not in NON_CONFIG_FIELDS}
        for g in groups:
            if g.key == key:
                g.runs.append(run)
                break
        else:
            groups.append(Group(label="", runs=[run], key=key))
    for g in groups:
        seeds = [r.seed for r in g.runs]
        if len(set(seeds)) != len(seeds):
            raise PlotError(f"{g.runs[0].path}: seed {seeds[0]} appears twice among runs with this config")
    _label(groups, fields)
    for g in groups:
        # Named variants (the ablation's factors, the multiplier rules) differ in many fields at once:
        # their configuration's name reads better than the list of every field that differs.
        group_names = {names.get(r.path) for r in g.runs}
        if len(g.label) > MAX_FIELD_LABEL and len(group_names) == 1 and None not in group_names:
            g.label = group_names.pop()
    target = targets.pop() if len(targets) == 1 else None
    return groups, target


def varying_fields(groups: Sequence[Group]) -> list[str]:
    keys = sorted({k for g in groups for k in g.key})
    return [k for k in keys if len({repr(g.key.get(k)) for g in groups}) > 1]


def _label(groups: list[Group], experiment_fields: Sequence[str] = ()) -> None:
    # Where nothing differs (one configuration, e.g. an alpha sweep of one value), the field its
    # experiment varies still says what the runs are: "α = 0.3", not the method alone.
    varying = varying_fields(groups) or [f for f in experiment_fields if all(f in g.key for g in groups)]
    for g in groups:
        parts = []
        for k in varying:
            value = g.key.get(k)
            if k == "sac.method":
                parts.append(METHOD_LABELS.get(value, str(value)))
            else:
                shown = f"{value:g}" if isinstance(value, float) else str(value)
                parts.append(f"{FIELD_LABELS.get(k, k.split('.')[-1])} = {shown}")
        g.label = ", ".join(parts) or METHOD_LABELS.get(g.key.get("sac.method"), "run")
    if varying == ["sac.method"] or not varying:
        for g in groups:
            g.colour = METHOD_COLOURS.get(g.key.get("sac.method"), "tab:gray")
    else:
        # Order by the varying value so colours read as a scale (e.g. small d to large d).
        groups.sort(key=lambda g: tuple(_sort_key(g.key.get(k)) for k in varying))
        import matplotlib

        cmap = matplotlib.colormaps["viridis"]
        for i, g in enumerate(groups):
            g.colour = cmap(0.9 * i / max(len(groups) - 1, 1))


def _sort_key(value: Any) -> tuple[int, Any]:
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    return (0, value) if number else (1, str(value))


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` episodes; the first points average what there is so far."""
    c = np.cumsum(np.insert(np.asarray(x, dtype=np.float64), 0, 0.0))
    end = np.arange(1, len(x) + 1)
    n = np.minimum(end, window)
    return (c[end] - c[end - n]) / n


def reward_per_step(run: Run, n: int) -> np.ndarray:
    e = run.episodes
    return e["episode_return"][:n] / np.maximum(e["episode_length"][:n], 1.0)


def band(values: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    stack = np.stack(values)
    return stack.mean(0), stack.min(0), stack.max(0)


@dataclasses.dataclass
class Totals:
    """What a run did in its first n episodes."""

    episodes: int
    violations: float
    collisions: float
    goals: float
    violation_free: float  # % of episodes
    collision_free: float
    reached_goal: float
    reward_per_step: float  # mean of the last 10% of episodes
    final_violation_rate: float  # violation steps per env step over the last 10% of episodes

    @classmethod
    def of(cls, run: Run, n: int) -> Totals:
        e = {k: v[:n] for k, v in run.episodes.items()}
        tail = max(n // 10, 1)
        return cls(
            episodes=n,
            violations=float(e["episode_violations"].sum()),
            collisions=float(e["collided"].sum()),
            goals=float(e["reached_goal"].sum()),
            violation_free=100.0 * float(np.mean(e["episode_violations"] == 0)),
            collision_free=100.0 * float(np.mean(e["collided"] == 0)),
            reached_goal=100.0 * float(np.mean(e["reached_goal"] > 0)),
            reward_per_step=float(np.mean(reward_per_step(run, n)[-tail:])),
            final_violation_rate=float(
                e["episode_violations"][-tail:].sum() / max(e["episode_length"][-tail:].sum(), 1)
            ),
        )
