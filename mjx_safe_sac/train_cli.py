"""``python train.py``: train safe SAC on the UR5 task and write a run directory.

The run directory holds ``config.json`` (the resolved config), ``metrics.jsonl`` (one row per iteration),
``episodes.csv`` (one row per finished episode), ``tensorboard/``, ``checkpoints/`` (whole-state orbax
checkpoints, the newest ``--keep-checkpoints``) and ``params.msgpack`` (final parameters).

``python train.py --resume RUN_DIR`` continues a run from its newest checkpoint: its log files are cut back
to the checkpoint's iteration and the rows after it are written again, exactly as the uninterrupted run
wrote them. Only the flags in config.RESUMABLE_FIELDS may change on resume (``--total-steps`` extends).

``--coordinator HOST:PORT --num-processes P --process-id I`` makes this process one of a multi-process run
(``distributed.py``): every process runs the same command; process 0 alone prints and writes.

Exit codes: 2 bad input or unusable run files (a one-line error naming the flag or file, before anything
is written), 3 training went non-finite (nothing saved from the bad state), 1 a write failed mid-run,
130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

from mjx_safe_sac import xla_flags
from mjx_safe_sac.cli_options import (
    OneLineParser,
    add_config_options,
    add_protocol_option,
    config_error_message,
    config_file_base,
    config_from_args,
    flag,
)
from mjx_safe_sac.config import RESUMABLE_FIELDS, Config, ConfigError, TrainConfig, check_resumable
from mjx_safe_sac.training.loop import Hooks, Record
from mjx_safe_sac.training.metrics import CONFIG_FILE

EXIT_WRITE_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_NONFINITE = 3
EXIT_INTERRUPTED = 130
# The metrics.jsonl columns that differ between two runs of the same config (the machine's time).
WALL_CLOCK_COLUMNS = ("env_steps_per_s", "updates_per_s", "wall_time", "eval/wall_time")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="train.py",
        description="Train safe SAC (scalarized or Lagrangian) on the UR5 moving-obstacle reaching task.",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="run directory (default: runs/METHOD-seedSEED-TIME)"
    )
    parser.add_argument(
        "--resume",
        type=Path,
        default=None,
        metavar="RUN_DIR",
        help="continue the run in RUN_DIR from its newest checkpoint (flags given with it may change only "
        f"{', '.join(flag(f) for f in RESUMABLE_FIELDS)})",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="start from the config in FILE (JSON or YAML, config.json's layout; a run's own config.json "
        "reproduces it); flags given win; a field the file leaves out takes its default",
    )
    add_protocol_option(parser)
    add_process_options(parser)
    parser.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard scalars")
    parser.add_argument(
        "--wandb",
        action="store_true",
        help="also log every metrics row to Weights & Biases (pip install -e '.[wandb]'; WANDB_MODE=offline "
        "keeps it on disk, under RUN/wandb)",
    )
    parser.add_argument(
        "--wandb-project", default="mjx_safe_sac", help="the W&B project (default: %(default)s)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    add_config_options(parser)
    return parser


def add_process_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "multi-process options (one run over several processes or hosts; all three together, see README)"
    )
    group.add_argument("--coordinator", metavar="HOST:PORT", default=None, help="process 0's address")
    group.add_argument("--num-processes", type=int, default=None, help="processes in the run")
    group.add_argument("--process-id", type=int, default=None, help="this process's index, 0 writes the run")


def join_processes(args: argparse.Namespace) -> None:
    """Start or join a multi-process run if the flags ask for one; before any JAX computation."""
    from mjx_safe_sac.training import distributed

    try:
        wanted = distributed.check_flags(args.coordinator, args.num_processes, args.process_id)
    except distributed.DistributedError as exc:
        fail(str(exc))
    if not wanted:
        return
    if args.resume is None and args.out is None:  # a default name holds the time, which differs
        fail("--out: a multi-process run needs it (every process must name the same run directory)")
    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except Exception as exc:  # jax raises RuntimeError/XlaRuntimeError with a long status text
        fail(f"--coordinator {args.coordinator}: cannot join the run ({str(exc).splitlines()[0]})")


def fail(message: str, code: int = EXIT_BAD_INPUT) -> NoReturn:
    print(f"train.py: error: {message}", file=sys.stderr)
    raise SystemExit(code)


def _check_writable(out: Path, what: str) -> None:
    try:
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        fail(f"{what} {out}: cannot write there ({exc.strerror or exc})")


def prepare_run_dir(out: Path) -> None:
    """Refuse to write into a directory that already holds a run: earlier results are never overwritten."""
    if out.exists() and not out.is_dir():
        fail(f"--out {out}: exists and is not a directory")
    if (out / CONFIG_FILE).exists():
        fail(f"--out {out}: already holds a run (config.json); choose another directory or --resume it")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(f"--out {out}: cannot write there ({exc.strerror or exc})")
    _check_writable(out, "--out")


def check_devices(cfg: Config) -> None:
    """Refuse, before anything is written, a --devices this machine does not have; a multi-process run
    uses every process's devices (each process steps its own share)."""
    import jax

    if jax.process_count() > 1 and cfg.train.devices != jax.device_count():
        fail(
            f"--devices: a run over {jax.process_count()} processes uses all {jax.device_count()} of their "
            f"devices, got {cfg.train.devices}"
        )
    if cfg.train.devices == 1:
        return
    from mjx_safe_sac.training.train import device_mesh

    try:
        device_mesh(cfg.train.devices)
    except ValueError as exc:
        fail(f"--devices: {exc}")


def read_run_config(run_dir: Path) -> Config:
    """The config.json of an existing run, validated like flags are."""
    path = run_dir / CONFIG_FILE
    if not run_dir.is_dir():
        fail(f"--resume {run_dir}: no such run directory")
    if not path.is_file():
        fail(f"--resume {run_dir}: not a run directory (no {CONFIG_FILE})")
    try:
        values = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        fail(f"{path}: unreadable ({exc})")
    if not isinstance(values, dict):
        fail(f"{path}: expected a JSON object, got {type(values).__name__}")
    try:
        return Config.from_dict(values)
    except ConfigError as exc:
        fail(f"{path}: {exc}")
    except (TypeError, AttributeError) as exc:  # a section that is not an object, a misspelt key...
        fail(f"{path}: malformed config ({exc})")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.resume is not None:
            return resume(args)
        try:
            base = config_file_base(args)
        except ConfigError as exc:
            fail(str(exc))
        try:
            cfg = config_from_args(args, base=base)
        except ConfigError as exc:
            fail(config_error_message(exc))
        out = (
            args.out
            or Path("runs") / f"{cfg.sac.method}-seed{cfg.train.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
        )
        wandb = wandb_settings(args, cfg, out)
        join_processes(args)
        check_devices(cfg)
        if _is_main_process():
            prepare_run_dir(out)
        return run(
            cfg,
            out,
            tensorboard=not args.no_tensorboard,
            quiet=args.quiet,
            wandb=wandb,
        )
    except KeyboardInterrupt:
        where = args.resume or args.out
        hint = f"; continue with: python train.py --resume {where}" if where else ""
        fail(f"interrupted{hint}", EXIT_INTERRUPTED)


def _is_main_process() -> bool:
    from mjx_safe_sac.training import distributed

    return distributed.is_main_process()


def wandb_settings(args: argparse.Namespace, cfg: Config, out: Path) -> dict[str, Any] | None:
    """``wandb.init``'s arguments under ``--wandb`` (None without it); fails at once if wandb is missing."""
    if not args.wandb:
        return None
    import importlib.util

    if importlib.util.find_spec("wandb") is None:
        fail("--wandb: needs wandb (pip install -e '.[wandb]')")
    return {"project": args.wandb_project, "name": Path(out).name, "config": cfg.to_dict()}


def run(
    cfg: Config,
    out: Path,
    tensorboard: bool = True,
    quiet: bool = False,
    wandb: dict[str, Any] | None = None,
) -> int:
    """Train from scratch into ``out`` (which must exist on process 0). JAX computes only from here on,
    after validation."""
    import jax

    from mjx_safe_sac.training.checkpoint import atomic_write_bytes
    from mjx_safe_sac.training.train import make_trainer

    main_process = _is_main_process()
    if main_process:
        _write_config(out, cfg, atomic_write_bytes)
    trainer = make_trainer(cfg)
    train_cfg = cfg.train
    if not quiet and main_process:
        print(f"devices: {_devices_line(train_cfg.devices)}", flush=True)
        print(
            f"training {cfg.sac.method} on {train_cfg.num_envs} envs for {train_cfg.total_steps:,} env steps "
            f"({train_cfg.num_iterations} iterations of {train_cfg.env_steps_per_iteration} steps and "
            f"{train_cfg.updates_per_iteration} updates{_update_ratio(train_cfg)}; lambda's Adam rate {cfg.lambda_learning_rate_per_step:g} per "
            f"lambda step on the {cfg.sac.lambda_clock} clock){_early_phase(cfg)}{_stop(train_cfg)}; "
            "compiling...",
            flush=True,
        )
    state = jax.jit(trainer.init, out_shardings=trainer.state_sharding)(jax.random.PRNGKey(train_cfg.seed))
    if trainer.state_sharding is None:
        # Committed to the device, as a restored checkpoint's arrays are: the iteration then compiles to
        # the same program from scratch and on resume, so JAX_COMPILATION_CACHE_DIR serves a resumed run.
        state = jax.device_put(state, jax.local_devices()[0])
    return train_loop(cfg, out, trainer, state, tensorboard=tensorboard, quiet=quiet, wandb=wandb)


def _devices_line(used: int) -> str:
    import jax

    devices = jax.devices()
    kinds = sorted({d.device_kind for d in devices[:used]})
    split = f", the run split over {used}" if used > 1 else ""
    processes = f" in {jax.process_count()} processes" if jax.process_count() > 1 else ""
    return (
        f"{used} of {len(devices)} {jax.default_backend()} device(s){processes} ({', '.join(kinds)}){split}"
    )


def _update_ratio(train_cfg: TrainConfig) -> str:
    if train_cfg.updates_per_iteration == 0:
        return ""
    return f", one per {train_cfg.env_steps_per_iteration / train_cfg.updates_per_iteration:g} env steps"


def _early_phase(cfg: Config) -> str:
    early = cfg.early_phase()
    if early is None:
        return ""
    return (
        f"; the first {cfg.train.early_env_steps:,} env steps with {early.train.updates_per_iteration} "
        f"updates per iteration{_update_ratio(early.train)} (lambda's rate {early.lambda_learning_rate_per_step:g})"
    )


def _stop(train_cfg: TrainConfig) -> str:
    if not train_cfg.stops_on_evaluations:
        return ""
    return f"; evaluating every {train_cfg.eval_every:,}, stopping once {stop_reason(train_cfg)}"


def _write_config(out: Path, cfg: Config, atomic_write_bytes: Any) -> None:
    path = out / CONFIG_FILE
    try:
        atomic_write_bytes(path, json.dumps(cfg.to_dict(), indent=2).encode())
    except OSError as exc:
        fail(f"{path}: cannot write ({exc.strerror or exc})", EXIT_WRITE_FAILED)


def resume(args: argparse.Namespace) -> int:
    """Continue the run in ``args.resume`` from its newest checkpoint; every check comes before the first
    write, so a refused resume leaves the run directory as it was."""
    run_dir: Path = args.resume
    if args.out is not None:
        fail("--out: cannot be combined with --resume (a resumed run continues in its own directory)")
    if args.protocol is not None:
        fail("--protocol: cannot be combined with --resume (the run's settings come from its config.json)")
    if args.config is not None:
        fail("--config: cannot be combined with --resume (the run's settings come from its config.json)")
    try:
        cfg = config_from_args(args, base=read_run_config(run_dir))
    except ConfigError as exc:
        fail(config_error_message(exc))
    wandb = wandb_settings(args, cfg, run_dir)
    join_processes(args)
    main_process = _is_main_process()
    if main_process:
        _check_writable(run_dir, "--resume")
    check_devices(cfg)

    import jax

    from mjx_safe_sac.training import checkpoint, distributed, metrics
    from mjx_safe_sac.training.train import make_trainer

    try:
        steps = checkpoint.checkpoint_steps(run_dir)
        if not steps:
            fail(
                f"--resume {run_dir}: no complete checkpoint in {checkpoint.CHECKPOINT_DIR}/ (the run stopped "
                "before its first one); start it again"
            )
        step = steps[-1]
        meta = checkpoint.read_meta(run_dir, step)
        where = checkpoint.checkpoint_dir(run_dir) / str(step)
        try:
            saved = Config.from_dict(meta["config"])
        except (ConfigError, TypeError, AttributeError) as exc:
            fail(f"{where}: the checkpoint's config is unusable ({exc})")
        try:
            check_resumable(saved, cfg, meta["env_steps"])
        except ConfigError as exc:
            fail(config_error_message(exc))
        keep_metrics = metrics.metrics_rows_to_keep(run_dir, step)
        passing = _passing_streak(run_dir / metrics.METRICS_FILE, keep_metrics, cfg.train.stop_episode_length)
        if cfg.train.stops_on_evaluations and passing >= cfg.train.stop_after_passing:
            if not args.quiet and main_process:
                print(
                    f"{run_dir} stopped at {meta['env_steps']:,} env steps: {stop_reason(cfg.train)}; nothing "
                    "to do (--stop-after-passing 0 trains on to --total-steps)",
                    flush=True,
                )
            return 0
        keep_episodes = metrics.episode_rows_to_keep(
            run_dir, meta["env_steps"], meta["episodes"], metrics.episode_columns(cfg.env.cost_noise)
        )
        trainer = make_trainer(cfg)
        template = jax.eval_shape(trainer.init, jax.random.PRNGKey(cfg.train.seed))
        state = checkpoint.restore_checkpoint(run_dir, step, template, meta)
        if trainer.state_sharding is not None:  # a run split over devices: each gets its shard back
            state = distributed.place(state, trainer.state_sharding)
        else:  # every leaf committed (the zero-size ones come back uncommitted), as in run()
            state = jax.device_put(state, jax.local_devices()[0])
    except (checkpoint.CheckpointError, metrics.RunFilesError) as exc:
        fail(str(exc))
    if (int(state.iteration), int(state.env_steps)) != (step, meta["env_steps"]):
        fail(f"{where}: holds iteration {int(state.iteration)}, its metadata says {step}")

    # Everything checked: from here on the run directory changes (process 0 alone writes it).
    if main_process:
        _write_config(run_dir, cfg, checkpoint.atomic_write_bytes)
        metrics.truncate(run_dir / metrics.METRICS_FILE, keep_metrics)
        metrics.truncate(run_dir / metrics.EPISODES_FILE, keep_episodes)
    if not args.quiet and main_process:
        print(f"devices: {_devices_line(cfg.train.devices)}", flush=True)
        print(
            f"resuming {run_dir} from checkpoint {step} ({meta['env_steps']:,} env steps) to "
            f"{cfg.train.total_steps:,} env steps; compiling...",
            flush=True,
        )
    # TensorBoard forgets the earlier session's points after the checkpoint: they are logged again.
    return train_loop(
        cfg,
        run_dir,
        trainer,
        state,
        tensorboard=not args.no_tensorboard,
        quiet=args.quiet,
        purge_step=meta["env_steps"] + 1,
        wandb=wandb,
        passing=passing,
    )


def _passing_streak(path: Path, size: int, max_length: float) -> int:
    """The passing evaluations in a row at the end of the first ``size`` bytes of metrics.jsonl (the rows
    a resume keeps, already checked readable)."""
    from mjx_safe_sac.training import periodic_eval

    with open(path, "rb") as f:
        rows = [json.loads(line) for line in f.read(size).splitlines() if line.strip()]
    return periodic_eval.passing_streak(rows, max_length)


def train_loop(
    cfg: Config,
    out: Path,
    trainer: Any,
    state: Any,
    tensorboard: bool = True,
    quiet: bool = False,
    purge_step: int | None = None,
    wandb: dict[str, Any] | None = None,
    passing: int = 0,
) -> int:
    """Run iterations ``state.iteration + 1 .. num_iterations`` (``loop.run_loop``): log each, stop on a
    non-finite one, checkpoint every ``checkpoint_every`` and at the end (or at the stop after
    ``stop_after_passing`` passing evaluations in a row, ``passing`` of them before ``state``), then write
    params.msgpack."""
    from mjx_safe_sac.training import checkpoint, distributed
    from mjx_safe_sac.training.loop import NonFiniteError, run_loop
    from mjx_safe_sac.training.metrics import RunLogger, episode_columns

    train_cfg = cfg.train
    # In a multi-process run the others compute, take part in gathering each checkpoint, and write nothing.
    main_process = distributed.is_main_process()
    quiet = quiet or not main_process
    manager, logger = _NoWrites(), _NoWrites()
    try:
        if main_process:
            manager = checkpoint.open_manager(out, keep=train_cfg.keep_checkpoints)
            logger = RunLogger(
                out,
                tensorboard=tensorboard,
                purge_step=purge_step,
                wandb=wandb,
                columns=episode_columns(cfg.env.cost_noise),
            )
    except (checkpoint.CheckpointError, OSError) as exc:
        fail(str(exc), EXIT_WRITE_FAILED)
    hooks = _OneRun(
        cfg, manager, logger, start_steps=int(state.env_steps), quiet=quiet, run_dir=out, passing=passing
    )
    try:
        try:
            state, _ = run_loop(
                cfg,
                trainer,
                state,
                hooks,
                start=int(state.iteration),
                checkpoint_every=train_cfg.checkpoint_every,
                checkpoint_at_end=True,
            )
        except NonFiniteError as exc:
            last_saved = hooks.last_saved
            kept = f"the last good checkpoint is {checkpoint.checkpoint_dir(out) / str(last_saved)}"
            fail(
                f"{exc}: training stopped, nothing saved from it; "
                + (kept if last_saved is not None else "no checkpoint had been written yet"),
                EXIT_NONFINITE,
            )
        if main_process:
            checkpoint.save_params(out / checkpoint.PARAMS_FILE, state.agent)
        logger.close()
    except checkpoint.CheckpointError as exc:
        fail(str(exc), EXIT_WRITE_FAILED)
    except OSError as exc:
        fail(f"{exc.filename or out}: cannot write ({exc.strerror or exc})", EXIT_WRITE_FAILED)
    finally:
        manager.close()
        _close_quietly(logger)
    if not quiet:
        print(f"done: {out}", flush=True)
    return 0


class _OneRun(Hooks):
    """``loop.run_loop``'s hooks for one run: one program per phase (jitted, compiled at its first call),
    one logger, one progress line, and a checkpoint of the whole state (gathered on every process of a
    multi-process run, written by process 0)."""

    def __init__(
        self,
        cfg: Config,
        manager: Any,
        logger: Any,
        start_steps: int,
        quiet: bool,
        run_dir: Path | None = None,
        passing: int = 0,
    ) -> None:
        import jax

        from mjx_safe_sac.training import distributed, periodic_eval
        from mjx_safe_sac.training.metrics import Progress

        self.cfg, self.manager, self.logger, self.quiet = cfg, manager, logger, quiet
        self.run_dir = run_dir  # where the best evaluated policy goes (RUN_DIR/best)
        train_cfg = cfg.train
        self._programs: dict[Any, Any] = {}
        self.compiler_options = xla_flags.iteration_compiler_options(cfg.env.control)
        self._evaluate = jax.jit(periodic_eval.make_evaluate(cfg)) if train_cfg.eval_every else None
        self._saved_config = cfg.to_dict()
        self._main_process = distributed.is_main_process()
        early = train_cfg.early_env_steps if cfg.early_phase() else 0
        self.progress = Progress(train_cfg.total_steps, start_steps=start_steps, early_env_steps=early)
        self.last_saved = manager.latest_step()  # the newest checkpoint on disk, for a non-finite stop
        self._row: dict[str, Any] = {}
        self.passing = passing  # the passing evaluations in a row so far (stop_after_passing)

    def program(self, iteration: Any, state: Any) -> tuple[Any, Any]:
        import jax

        if iteration not in self._programs:
            # Donating the state lets XLA update the replay buffer in place instead of copying it each
            # iteration.
            self._programs[iteration] = jax.jit(
                iteration, donate_argnums=0, compiler_options=self.compiler_options
            )
        return self._programs[iteration], state

    def to_host(self, tree: Any) -> Any:
        import jax

        return jax.device_get(tree)

    def evaluate(self, state: Any, env_steps: int) -> dict[str, Any]:
        import jax

        from mjx_safe_sac.training import periodic_eval

        key = periodic_eval.eval_key(self.cfg.train.seed, env_steps)
        evaluation = jax.device_get(self._evaluate(state.agent.actor_params, key))
        if self._main_process and self.run_dir is not None:  # the best evaluated policy so far, kept
            periodic_eval.keep_best(self.run_dir, state.agent, env_steps, evaluation)
            if self.cfg.train.keep_eval_policies:
                periodic_eval.keep_policy(self.run_dir, state.agent, env_steps)
        return evaluation

    def on_early_phase_end(self, env_steps: int) -> None:
        self.progress.restart(env_steps)  # the main phase's pace, not the early one's

    def on_row(self, record: Record) -> None:
        from mjx_safe_sac.training.train import completed_episodes

        episodes = completed_episodes(record.episodes, record.env_steps_before, self.cfg.train.num_envs)
        self._row = self.logger.log(record.row(), episodes)

    def on_progress(self, record: Record) -> None:
        if not self.quiet:
            self.progress.line(self._row, self._row["env_steps_per_s"], self._row["updates_per_s"])

    def stops(self, state: Any, record: Record) -> bool:
        from mjx_safe_sac.training import periodic_eval

        train_cfg = self.cfg.train
        if not train_cfg.stops_on_evaluations:
            return False
        self.passing = periodic_eval.streak_after(
            self.passing, record.evaluation, train_cfg.stop_episode_length
        )
        if self.passing < train_cfg.stop_after_passing or record.last:
            return False
        if not self.quiet:
            print(
                f"stopped at {record.env_steps:,} env steps: {stop_reason(train_cfg)} "
                "(--stop-after-passing 0 trains for --total-steps)",
                flush=True,
            )
        return True

    def sync_logs(self) -> None:
        self.logger.sync()

    def on_checkpoint(self, state: Any, record: Record) -> Any:
        from mjx_safe_sac.training import checkpoint, distributed

        host_state = distributed.host_copy(state)  # on every process: it gathers the shards
        if self._main_process:
            self.last_saved = checkpoint.save_checkpoint(self.manager, host_state, self._saved_config)
        return state


def stop_reason(train_cfg: TrainConfig) -> str:
    """Why a run stops (``stop_after_passing`` passing evaluations in a row), in words."""
    from mjx_safe_sac.training.periodic_eval import PASS_GOAL_RATE

    n = train_cfg.stop_after_passing
    return (
        f"{n} evaluation{'s' if n > 1 else ''} in a row reached >= {PASS_GOAL_RATE:.0%} goals with every "
        f"episode collision-free in at most {train_cfg.stop_episode_length:,} steps per episode"
    )


class _NoWrites:
    """The logger and checkpoint manager of a process other than 0: it writes nothing."""

    def log(self, row: dict, episodes: list) -> dict:
        return row

    def sync(self) -> None:
        pass

    def latest_step(self) -> None:
        return None

    def close(self) -> None:
        pass


def _close_quietly(logger: Any) -> None:
    """Close the log files on the way out of a failed run without hiding the error that stopped it."""
    try:
        logger.close()
    except (OSError, ValueError):
        pass
