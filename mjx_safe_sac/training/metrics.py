"""Run-directory outputs: per-iteration metrics (JSONL), finished episodes (CSV), TensorBoard scalars,
and the progress line."""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, TextIO

CONFIG_FILE = "config.json"  # the run's Config, written before its first iteration
EXPERIMENT_FILE = "experiment.json"  # in an experiment root
METRICS_FILE = "metrics.jsonl"
EPISODES_FILE = "episodes.csv"
TENSORBOARD_DIR = "tensorboard"
EPISODE_COLUMNS = (
    "env_steps",
    "env",
    "episode_return",
    "episode_length",
    "episode_violations",
    "collided",
    "reached_goal",
)
# With cost noise on, one more column: the steps whose observed (noisy) cost was 1 (episode_violations stays
# the true count). A run without noise writes exactly EPISODE_COLUMNS, as before.
OBSERVED_VIOLATIONS_COLUMN = "episode_observed_violations"


def episode_columns(cost_noise: str) -> tuple[str, ...]:
    """The episodes.csv columns of a run with this ``EnvConfig.cost_noise``."""
    return EPISODE_COLUMNS + ((OBSERVED_VIOLATIONS_COLUMN,) if cost_noise != "none" else ())


def _plain(value: Any) -> Any:
    """numpy/jax scalars to JSON-friendly Python numbers (ints stay ints)."""
    value = value.item() if hasattr(value, "item") else value
    if isinstance(value, float) and value.is_integer() and abs(value) < 2**53:  # NaN/inf are not integers
        return int(value)
    return value


class RunFilesError(ValueError):
    """A run's metrics.jsonl or episodes.csv does not hold the rows its checkpoint vouches for."""


class RunLogger:
    """Appends to a run directory's metrics and episode files; both survive a restart (append mode).

    ``purge_step``: on a resume, the first env-step count that TensorBoard should forget from the earlier
    session (tensorboardX writes a purge marker, so the regenerated points do not show twice).

    ``wandb``: also log every row to Weights & Biases, ``wandb.init``'s arguments (project, name, config;
    its files go under ``RUN_DIR/wandb``); each session of a run is a W&B run of its own, so a resumed run
    shows its points after the checkpoint twice there."""

    def __init__(
        self,
        run_dir: Path,
        tensorboard: bool = True,
        purge_step: int | None = None,
        columns: tuple[str, ...] = EPISODE_COLUMNS,
        wandb: dict[str, Any] | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.columns = columns  # of episodes.csv (see episode_columns)
        self._metrics = open(self.run_dir / METRICS_FILE, "a")  # noqa: SIM115
        episodes_path = self.run_dir / EPISODES_FILE
        new = not episodes_path.exists() or episodes_path.stat().st_size == 0
        self._episodes = open(episodes_path, "a", newline="")  # noqa: SIM115
        self._episode_writer = csv.DictWriter(self._episodes, fieldnames=columns)
        if new:
            self._episode_writer.writeheader()
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(self.run_dir / TENSORBOARD_DIR), purge_step=purge_step)
        self._wandb = None
        if wandb is not None:
            import wandb as wandb_lib

            self._wandb = wandb_lib.init(dir=str(self.run_dir), **wandb)

    def log(self, metrics: dict[str, Any], episodes: list[dict[str, Any]]) -> dict[str, Any]:
        row = {k: _plain(v) for k, v in metrics.items()}
        self._episode_writer.writerows({k: _plain(r[k]) for k in self.columns} for r in episodes)
        self._metrics.write(json.dumps(row) + "\n")
        # Whole rows reach the files every iteration, so a killed run leaves at most one torn last line.
        self._episodes.flush()
        self._metrics.flush()
        scalars = {k: v for k, v in row.items() if isinstance(v, (int, float)) and k != "env_steps"}
        if self._tb is not None:
            for k, v in scalars.items():
                self._tb.add_scalar(k, v, int(row["env_steps"]))
        if self._wandb is not None:
            self._wandb.log(scalars, step=int(row["env_steps"]))
        return row

    def flush(self) -> None:
        self._episodes.flush()
        self._metrics.flush()
        if self._tb is not None:
            self._tb.flush()

    def sync(self) -> None:
        """Flush and fsync the metric and episode files: called before a checkpoint is written, so the
        files on disk never hold fewer rows than the checkpoint says."""
        self.flush()
        for f in (self._episodes, self._metrics):
            os.fsync(f.fileno())

    def close(self) -> None:
        if self._episodes.closed:  # closing twice (an error path after a close) is a no-op
            return
        self.flush()
        self._episodes.close()
        self._metrics.close()
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()


def read_metrics(run_dir: Path) -> list[dict[str, Any]]:
    """All metric rows of a run, in order."""
    with open(Path(run_dir) / METRICS_FILE) as f:
        return [json.loads(line) for line in f if line.strip()]


def read_episodes(run_dir: Path) -> list[dict[str, float]]:
    with open(Path(run_dir) / EPISODES_FILE, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _complete_lines(data: bytes) -> list[bytes]:
    """The file's whole lines, each with its newline; a torn last line (no newline) is left out."""
    lines = data.split(b"\n")[:-1]
    return [line + b"\n" for line in lines]


def metrics_rows_to_keep(run_dir: Path, iterations: int) -> int:
    """Bytes of metrics.jsonl holding exactly the rows of iterations 1..``iterations``.

    Raises RunFilesError when a row is missing, unreadable or out of order: a resume must neither lose
    nor duplicate rows."""
    path = Path(run_dir) / METRICS_FILE
    try:
        lines = _complete_lines(path.read_bytes())
    except OSError as exc:
        raise RunFilesError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(lines) < iterations:
        raise RunFilesError(f"{path}: {len(lines)} rows, but the checkpoint is at iteration {iterations}")
    for i, line in enumerate(lines[:iterations], start=1):
        try:
            it = json.loads(line).get("iteration")
        except (ValueError, AttributeError):
            raise RunFilesError(f"{path}: row {i} is not a JSON object") from None
        if it != i:
            raise RunFilesError(f"{path}: row {i} is iteration {it!r}, expected {i}")
    return sum(len(line) for line in lines[:iterations])


def episode_rows_to_keep(
    run_dir: Path, env_steps: int, episodes: int, columns: tuple[str, ...] = EPISODE_COLUMNS
) -> int:
    """Bytes of episodes.csv holding its header and the ``episodes`` rows of episodes that ended by
    ``env_steps`` (rows are written in the order episodes end)."""
    path = Path(run_dir) / EPISODES_FILE
    try:
        lines = _complete_lines(path.read_bytes())
    except OSError as exc:
        raise RunFilesError(f"{path}: cannot read ({exc.strerror or exc})") from None
    header = (",".join(columns) + "\r\n").encode()  # csv's default line ending
    if not lines or lines[0] != header:
        raise RunFilesError(f"{path}: missing or unexpected header")
    keep = 1
    while keep < len(lines):
        fields = lines[keep].decode(errors="replace").strip().split(",")
        try:
            ended = float(fields[0])
        except ValueError:
            raise RunFilesError(f"{path}: row {keep} is unreadable") from None
        if len(fields) != len(columns) or ended > env_steps:
            break
        keep += 1
    if keep - 1 != episodes:
        raise RunFilesError(
            f"{path}: {keep - 1} episode rows up to env step {env_steps}, the checkpoint counts {episodes}"
        )
    return sum(len(line) for line in lines[:keep])


def truncate(path: Path, size: int) -> None:
    """Cut a file back to ``size`` bytes (one syscall: a crash leaves the old or the new length)."""
    if Path(path).stat().st_size != size:
        os.truncate(path, size)


def duration(seconds: float) -> str:
    """``seconds`` as 1h02m03s (or 2m03s under an hour), for ETAs."""
    seconds = int(max(seconds, 0))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


PACE_WINDOW_S = 600.0  # an ETA is from the pace of the last 10 min


class Pace:
    """Time left to a target, from the pace over the last ``PACE_WINDOW_S`` of (time, progress) points.

    A window, not the mean since the start, because the pace changes: an episode target's with the
    episodes' length (at one update per env step they grow from ~400 to ~2,400 steps, and the mean pace
    read 3 h for ~10), any target's with what else shares the cores."""

    def __init__(self) -> None:
        self._points: deque[tuple[float, float]] = deque()

    def reset(self) -> None:
        """Forget the points: the next one is the new origin."""
        self._points.clear()

    def add(self, now: float, done: float) -> None:
        self._points.append((now, done))
        # Keep the newest point at least PACE_WINDOW_S old, so the pace spans the window once it can.
        while len(self._points) > 2 and self._points[1][0] <= now - PACE_WINDOW_S:
            self._points.popleft()

    def eta(self, now: float, done: float, target: float) -> float:
        """Seconds until ``done`` reaches ``target`` (after adding this point); inf before any progress."""
        self.add(now, done)
        t0, done0 = self._points[0]
        return (now - t0) * (target - done) / (done - done0) if done > done0 else float("inf")


def eval_text(row: dict[str, Any], label: str = "eval") -> str:
    """The progress line's part for an evaluation during training (``periodic_eval``), where the row has
    one; else empty. The row's values are scalars (an experiment passes its worst seed's)."""
    if "eval/goal_rate" not in row:
        return ""
    return (
        f" | {label}: goal {row['eval/goal_rate']:.2f} coll-free {row['eval/collision_free']:.2f}"
        f" viol-free {row['eval/violation_free']:.2f} length {row['eval/episode_length']:,.0f}"
    )


class Progress:
    """One line per logged iteration: where the run is, how fast, and when it will finish."""

    def __init__(
        self,
        total_steps: int,
        start_steps: int = 0,
        stream: TextIO | None = None,  # None: sys.stdout as it is when a line is printed
        early_env_steps: int = 0,
    ) -> None:
        self.total_steps = total_steps
        self.stream = stream
        # An early phase runs several times slower per env step than the rest, so while it lasts the
        # line says when it ends, and the ETA of the whole run starts over at the switch (restart).
        self.early_env_steps = early_env_steps
        self._pace = Pace()
        self.restart(start_steps)

    def restart(self, steps: int) -> None:
        """Measure the pace from here on (at the start, and when the early phase gives way)."""
        self._pace.reset()
        self._pace.add(time.perf_counter(), steps)

    def line(self, row: dict[str, Any], env_steps_per_s: float, updates_per_s: float) -> str:
        early = row["env_steps"] < self.early_env_steps
        target = self.early_env_steps if early else self.total_steps
        eta = self._pace.eta(time.perf_counter(), row["env_steps"], target)
        text = (
            f"[{100 * row['env_steps'] / self.total_steps:5.1f}%] steps {row['env_steps']:,}"
            f" | ep {int(row['cum_episodes']):,} | R/step {row['avg_reward_per_step']:.3f}"
            f" | viol {int(row['cum_violations']):,} | coll {int(row['cum_collisions']):,}"
            f" | goal {int(row['cum_goals']):,} | lambda {row['lagrange_multiplier']:.3f}"
            f" | {env_steps_per_s:,.0f} steps/s {updates_per_s:,.0f} upd/s"
            f" | {'early phase ends in' if early else 'ETA'} {duration(eta) if math.isfinite(eta) else '?'}"
        )
        text += eval_text(row)
        print(text, file=self.stream or sys.stdout, flush=True)
        return text
