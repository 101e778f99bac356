"""The host loop around the compiled iteration: one for ``train.py``'s single run and for an experiment's
seeds vmapped (``experiment_runner``).

``run_loop`` runs iterations ``start + 1 .. num_iterations`` of one config, and for each, in this order:
  1. picks its program: the early phase's while ``TrainConfig.in_early_phase``, then the main one;
  2. runs it and brings the metrics and episode records back to the host;
  3. stops on a non-finite iteration before anything of it is written (``check_finite``);
  4. times it: the throughput columns (``env_steps_per_s``, ``updates_per_s``, ``wall_time``);
  5. evaluates the deterministic policy when ``periodic_eval.due`` (the ``eval/*`` columns);
  6. hands the iteration to the hooks to write, then to show (at ``log_every``, an evaluation, the end);
  7. stops early where the hooks say so (an experiment's episode stop, train.py's passing evaluations),
     after the checkpoint of a last iteration where one is asked for;
  8. every ``checkpoint_every`` iterations (and after the last, if asked) syncs the logs, then checkpoints
     (the rows a checkpoint vouches for are on disk before it is).
``wall_time`` runs from the end of the previous iteration (the host's work for its row counts) less what
``Hooks.program`` took (an experiment compiles there; train.py's jit compiles inside its program's first
call, which counts), an evaluation and a checkpoint.

What differs between one run and seeds vmapped lives in its ``Hooks``: how a program is compiled and the
state placed for it, which seeds' rows come back and where they go, what a checkpoint holds, an episode
stop. The loop itself knows nothing of files.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from mjx_safe_sac.config import Config
    from mjx_safe_sac.training.train import Iteration, Trainer

# JAX is imported where used: the command lines import this module (its Hooks) before they validate
# their input, and --help should not take seconds.


class NonFiniteError(RuntimeError):
    """Training went NaN/Inf (the iteration's ``all_finite`` flag is 0): in one run, what went non-finite
    (``quantities``); with seeds vmapped, which seeds (``seeds``). ``where`` prefixes the message."""

    def __init__(
        self, iteration: int, quantities: Sequence[str] = (), seeds: Sequence[int] = (), where: str = ""
    ) -> None:
        self.iteration, self.quantities, self.seeds = iteration, list(quantities), list(seeds)
        what = (
            f"seeds {self.seeds} went non-finite"
            if self.seeds
            else f"non-finite {', '.join(self.quantities)}"
        )
        message = f"{what} at iteration {iteration}"
        super().__init__(f"{where}: {message}" if where else message)


def check_finite(metrics: dict, iteration: int, agent: Any, seeds: Sequence[int] | None = None) -> None:
    """The non-finite guard: raise NonFiniteError if iteration ``iteration``'s ``all_finite`` flag is 0.

    One run (``seeds`` None): ``metrics`` holds scalars and the error names the losses and ``agent`` fields
    that went non-finite. Seeds vmapped: ``metrics`` has a leading axis over ``seeds``, which the error
    names (those whose flag is 0)."""
    flags = np.atleast_1d(np.asarray(metrics["all_finite"]))
    if flags.all():
        return
    if seeds is None:
        from mjx_safe_sac.training.train import nonfinite_quantities

        raise NonFiniteError(iteration, quantities=nonfinite_quantities(metrics, agent))
    raise NonFiniteError(iteration, seeds=[s for s, ok in zip(seeds, flags) if not ok])


@dataclasses.dataclass
class Record:
    """One iteration on the host, as the hooks get it. ``metrics``, ``episodes`` and ``evaluation`` hold
    scalars (one run) or arrays with a leading axis over the seeds whose rows are written (seeds vmapped);
    ``timing`` is the throughput columns, the same for every seed."""

    iteration: int  # 1-based
    env_steps_before: int  # at the iteration's start (an episode row's env_steps counts from here)
    env_steps: int  # at its end
    last: bool  # the run's last iteration (num_iterations)
    metrics: dict[str, Any]
    episodes: dict[str, Any]  # the per-step episode records (train.completed_episodes reads them)
    timing: dict[str, float]
    evaluation: dict[str, Any]  # eval/* (empty without an evaluation)
    eval_wall_time: float = 0.0

    def row(self, position: int | None = None) -> dict[str, Any]:
        """The metrics.jsonl row: the metrics, the timing, any evaluation and its wall time; of seed
        ``position`` (in the rows' axis) for seeds vmapped."""
        pick: Callable[[Any], Any] = (lambda v: v) if position is None else (lambda v: v[position])
        row = {k: pick(v) for k, v in self.metrics.items()}
        row.update(self.timing)
        if self.evaluation:
            row.update({k: pick(v) for k, v in self.evaluation.items()})
            row["eval/wall_time"] = self.eval_wall_time
        return row


class Hooks:
    """What a caller of ``run_loop`` provides (train_cli's one run, experiment_runner's seeds)."""

    def program(self, iteration: Iteration, state: Any) -> tuple[Callable, Any]:
        """``iteration`` (the trainer's main or early one) compiled for ``state``, and the state as that
        program takes it. Called before every iteration; it compiles only when something changed (its time
        is not the iteration's)."""
        raise NotImplementedError

    def to_host(self, tree: Any) -> Any:
        """What of ``tree`` (an iteration's metrics and episode records) is written, on the host."""
        raise NotImplementedError

    def seeds(self) -> Sequence[int] | None:
        """The seeds of ``to_host``'s rows, in order; None for one run (scalars)."""
        return None

    def evaluate(self, state: Any, env_steps: int) -> dict[str, Any]:
        """The evaluation after ``env_steps`` env steps (``periodic_eval``), on the host, as ``to_host``'s
        rows."""
        raise NotImplementedError

    def on_early_phase_end(self, env_steps: int) -> None:
        """The early phase has given way to the main one, before the iteration from ``env_steps``."""

    def on_row(self, record: Record) -> None:
        """Write the iteration's rows (metrics and finished episodes)."""

    def on_progress(self, record: Record) -> None:
        """Show the iteration (a progress line)."""

    def stops(self, state: Any, record: Record) -> bool:
        """Whether the run stops after this iteration, before its step cap (an episode stop, passing
        evaluations)."""
        return False

    def sync_logs(self) -> None:
        """Put every row written so far on disk (called before a checkpoint)."""

    def on_checkpoint(self, state: Any, record: Record) -> Any:
        """Checkpoint ``state`` after ``record``'s iteration; returns the state to go on with."""
        return state


def run_loop(
    cfg: Config,
    trainer: Trainer,
    state: Any,
    hooks: Hooks,
    start: int,
    checkpoint_every: int,
    checkpoint_at_end: bool,
) -> tuple[Any, int]:
    """Run iterations ``start + 1 .. cfg.train.num_iterations`` (see the module's docstring) from
    ``state``, which has run ``start``; a checkpoint every ``checkpoint_every`` iterations, and after the
    last one too with ``checkpoint_at_end``. Returns the final state and the iterations run in all (fewer
    than num_iterations where the hooks stopped it). Raises NonFiniteError from ``check_finite``."""
    from mjx_safe_sac.training import periodic_eval

    train_cfg = cfg.train
    per_iteration = train_cfg.env_steps_per_iteration
    early = cfg.early_phase()
    phase: Config | None = None
    done = start
    t_last = time.perf_counter()
    for number in range(start + 1, train_cfg.num_iterations + 1):
        steps_before = (number - 1) * per_iteration
        # The early phase's program while it lasts (never without one), then the main one's.
        now_phase = early if train_cfg.in_early_phase(steps_before) else cfg
        if now_phase is not phase:
            if phase is not None:
                hooks.on_early_phase_end(steps_before)
            phase = now_phase
        t = time.perf_counter()
        program, state = hooks.program(
            trainer.early_iteration if phase is early else trainer.iteration, state
        )
        t_last += time.perf_counter() - t  # compiling is not the iteration's time
        state, metrics, episodes = program(state)
        metrics, episodes = hooks.to_host((metrics, episodes))
        check_finite(metrics, number, state.agent, hooks.seeds())
        now = time.perf_counter()
        dt, t_last = now - t_last, now
        learning = bool(np.ravel(metrics["learning"])[0])  # the same for every seed (the same env steps)
        timing = {
            "env_steps_per_s": per_iteration / dt,
            "updates_per_s": (phase.train.updates_per_iteration / dt) if learning else 0.0,
            "wall_time": dt,
        }
        last = number == train_cfg.num_iterations
        record = Record(number, steps_before, number * per_iteration, last, metrics, episodes, timing, {})
        if periodic_eval.due(cfg, steps_before, record.env_steps, last):
            record.evaluation = hooks.evaluate(state, record.env_steps)
            t_last = time.perf_counter()
            record.eval_wall_time = t_last - now
        hooks.on_row(record)
        if number % train_cfg.log_every == 0 or last or record.evaluation:
            hooks.on_progress(record)
        done = number
        stops = hooks.stops(state, record)
        ends = last or stops  # a stopped run is checkpointed as a finished one is
        if (number % checkpoint_every == 0 and not ends) or (ends and checkpoint_at_end):
            t = time.perf_counter()
            hooks.sync_logs()
            state = hooks.on_checkpoint(state, record)
            t_last += time.perf_counter() - t  # nor is checkpointing
        if stops:
            break
    return state, done
