"""Running an experiment's plan (``experiments.py`` expands it): every configuration in turn, all seeds of
one as one vmapped (and, over several devices, seed-sharded) program, checkpointed so that a stopped
experiment resumes; ``ROOT/experiment.json`` records the machine and each configuration's wall-clock."""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import shutil
import subprocess
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mjx_safe_sac import xla_flags
from mjx_safe_sac.training.loop import Hooks, NonFiniteError, Record
from mjx_safe_sac.training.metrics import CONFIG_FILE, EXPERIMENT_FILE, Pace, duration, eval_text

if TYPE_CHECKING:
    from mjx_safe_sac.training.experiment_plan import Group, Plan


class ResumeError(RuntimeError):
    """An unusable checkpoint or run file met when resuming; the message is one line."""


# -- running --------------------------------------------------------------------------------------------


# Vector instruction sets XLA:CPU may compile for. The same configuration and seeds gave other bits on two
# machines of this project (RESULTS.md); these tell two runs' machines apart.
SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_bf16", "amx_tile")


def cpu_info(cpuinfo: str | None = None) -> dict[str, Any]:
    """The first CPU's model name and SIMD flags in ``/proc/cpuinfo`` (or in ``cpuinfo``). Where there is
    no such file (macOS, Windows) or no model line, the model is ``platform``'s and the flags are empty."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip(), value.strip())
    flags = set(fields.get("flags", "").split())
    return {
        "cpu_model": fields.get("model name") or platform.processor() or platform.machine(),
        "cpu_simd": [f for f in SIMD_FLAGS if f in flags],
    }


def code_version() -> str | None:
    """``git describe --always --dirty`` of the package's checkout (None outside one, e.g. a wheel)."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"], capture_output=True, text=True, check=True,
            cwd=Path(__file__).resolve().parent,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return out or None


def machine_info() -> dict[str, Any]:
    import jax

    return {
        "code_version": code_version(),
        "host": platform.node(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        **cpu_info(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "local_devices": jax.local_device_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _write_json(path: Path, value: dict[str, Any]) -> None:
    from mjx_safe_sac.training import checkpoint

    checkpoint.atomic_write_bytes(path, (json.dumps(value, indent=2) + "\n").encode())


def experiment_record(plan: Plan, command: list[str]) -> dict[str, Any]:
    return {
        "experiment": plan.experiment.name,
        "description": plan.experiment.description,
        "command": command,
        "created": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "status": "running",
        "field": f"{plan.experiment.section}.{plan.experiment.field}".lstrip("."),
        "seeds": list(plan.groups[0].seeds),
        "stop": {"episodes": plan.episodes, "total_steps": plan.total_steps},
        "machine": machine_info(),
        "configurations": [
            {
                "name": g.name,
                "value": g.value,
                "runs": [str(g.run_dir(plan.root, s).relative_to(plan.root)) for s in g.seeds],
                "status": "pending",
            }
            for g in plan.groups
        ],
    }


def run_plan(
    plan: Plan,
    command: list[str] | None = None,
    tensorboard: bool = False,
    quiet: bool = False,
    checkpoint_every: int = 1000,
    record: dict[str, Any] | None = None,
) -> int:
    """Train every configuration of the plan in turn, recording each one's wall-clock time. With the
    ``record`` of an earlier, stopped session (``--resume``), finished configurations are skipped and the
    others continue from their checkpoints."""
    plan.root.mkdir(parents=True, exist_ok=True)
    resuming = record is not None
    if record is None:
        record = experiment_record(plan, command or [])
    earlier_s = float(record.get("wall_clock_s", 0.0)) if resuming else 0.0
    record["status"] = "running"
    path = plan.root / EXPERIMENT_FILE
    _write_json(path, record)
    t0 = time.perf_counter()
    try:
        for i, group in enumerate(plan.groups):
            entry = record["configurations"][i]
            if entry["status"] == "done":
                continue
            entry["status"] = "running"
            _write_json(path, record)
            label = f"{plan.experiment.name} {group.name} ({i + 1}/{len(plan.groups)})"
            entry.update(
                run_group(
                    group, plan, label, tensorboard=tensorboard, quiet=quiet,
                    checkpoint_every=checkpoint_every, resume=resuming,
                )
            )  # fmt: skip
            entry["status"] = "done"
            record["wall_clock_s"] = earlier_s + time.perf_counter() - t0
            _write_json(path, record)
        record["status"] = "done"
    except KeyboardInterrupt:
        record["status"] = "interrupted"
        raise
    except Exception:
        record["status"] = "failed"
        raise
    finally:
        record["wall_clock_s"] = earlier_s + time.perf_counter() - t0
        _write_json(path, record)
    if not quiet:
        print(f"done: {plan.root} ({record['wall_clock_s']:.0f} s)", flush=True)
    return 0


def _seed_slice(tree: Any, i: int) -> Any:
    import jax

    return jax.tree.map(lambda x: x[i], tree)


def seed_sharding(num_seeds: int) -> tuple[int, Any]:
    """How many seed slots to run (``num_seeds`` padded to a multiple of the devices used) and the sharding
    of the seed axis over the local devices (None on one device: the plain single-device program)."""
    import jax
    import numpy as np

    devices = jax.local_devices()[: min(jax.local_device_count(), num_seeds)]
    if len(devices) <= 1:
        return num_seeds, None
    slots = -(-num_seeds // len(devices)) * len(devices)
    mesh = jax.sharding.Mesh(np.asarray(devices), ("seeds",))
    return slots, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seeds"))


def _start_afresh(group: Group, dirs: list[Path]) -> None:
    """Each seed's run directory with its config.json and nothing else of an earlier, unfinished session."""
    from mjx_safe_sac.training import metrics as metrics_lib

    for seed, d in zip(group.seeds, dirs):
        d.mkdir(parents=True, exist_ok=True)
        for name in (metrics_lib.METRICS_FILE, metrics_lib.EPISODES_FILE):
            (d / name).unlink(missing_ok=True)
        shutil.rmtree(d / "tensorboard", ignore_errors=True)
        _write_json(d / CONFIG_FILE, group.seed_config(seed).to_dict())


def _check_same_configs(group: Group, dirs: list[Path], done_env_steps: int) -> None:
    """Refuse to continue a configuration whose seeds' config.json (written when it started) differs from
    what the experiment expands to now (a changed default, an edited file) in a field a resume may not
    change (``config.check_resumable``, train.py's check): the run would not be the one its checkpoint
    came from. Fields the file lacks read as their defaults, as everywhere."""
    from mjx_safe_sac.config import Config, ConfigError, check_resumable

    for seed, d in zip(group.seeds, dirs):
        path = d / CONFIG_FILE
        try:
            written = Config.from_dict(json.loads(path.read_text()))
        except (OSError, ValueError, ConfigError, TypeError) as exc:
            raise ResumeError(f"--resume: {path}: unreadable ({exc})") from None
        try:
            check_resumable(written, group.seed_config(seed), done_env_steps)
        except ConfigError as exc:
            raise ResumeError(f"--resume: {path}: {exc}") from None


def run_group(
    group: Group,
    plan: Plan,
    label: str,
    tensorboard: bool = False,
    quiet: bool = False,
    checkpoint_every: int = 1000,
    resume: bool = False,
) -> dict:
    """Train all seeds of one configuration as one vmapped, jitted program (``loop.run_loop`` with the
    hooks of ``_SeedGroup``); write one run dir per seed.

    With an episode stop, a seed that has finished its episodes stops there (its parameters and
    config.json written at that step, no rows after it) and leaves the program at the next checkpoint,
    where the others go on recompiled for the smaller seed axis: its slots go to the seeds still short,
    instead of to training that no table counts. Every ``checkpoint_every`` iterations the seeds still
    training are checkpointed in ROOT/CONFIG/checkpoints (the newest kept, all removed once the
    configuration is done). With ``resume``, a configuration with a checkpoint continues from it, its
    seeds' rows cut back to it; one without starts afresh."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_safe_sac.training import checkpoint
    from mjx_safe_sac.training import metrics as metrics_lib
    from mjx_safe_sac.training.loop import run_loop
    from mjx_safe_sac.training.train import make_trainer

    t_start = time.perf_counter()
    train_cfg = group.config.train
    columns = metrics_lib.episode_columns(group.config.env.cost_noise)  # of episodes.csv
    dirs = [group.run_dir(plan.root, s) for s in group.seeds]
    group_dir = plan.root / group.name
    saved = checkpoint.checkpoint_steps(group_dir) if resume else []
    if not saved:
        shutil.rmtree(checkpoint.checkpoint_dir(group_dir), ignore_errors=True)
        _start_afresh(group, dirs)

    trainer = make_trainer(group.config)
    # Positions (in group.seeds) of the seeds still training, and what each finished seed ran.
    active = list(range(len(group.seeds)))
    finished: dict[int, dict[str, int]] = {}
    episodes = {i: 0 for i in active}  # each seed's episodes so far
    # Training and wall-clock time of earlier sittings, carried in the checkpoint, so that a configuration
    # resumed across sessions reports its whole cost.
    done_iterations, earlier_train_s, earlier_wall_s = 0, 0.0, 0.0
    if saved:
        step = saved[-1]
        _check_same_configs(group, dirs, step * train_cfg.env_steps_per_iteration)
        try:
            meta = checkpoint.read_meta(group_dir, step)
            active = [int(i) for i in meta["config"].get("active", active)]
            finished = {int(i): v for i, v in meta["config"].get("finished", {}).items()}
            # A checkpoint holds the seeds still training only, so it resumes on any device count: the
            # padding slots are made again.
            template = jax.eval_shape(
                lambda: jax.tree.map(
                    lambda *xs: jnp.stack(xs),
                    *[trainer.init(jax.random.PRNGKey(group.seeds[i])) for i in active],
                )
            )
            state = checkpoint.restore_checkpoint(group_dir, step, template, meta)
            for j, i in enumerate(active):
                episodes[i] = meta["episodes"][j]
                keep_metrics = metrics_lib.metrics_rows_to_keep(dirs[i], step)
                keep_episodes = metrics_lib.episode_rows_to_keep(
                    dirs[i], meta["env_steps"], meta["episodes"][j], columns
                )
                metrics_lib.truncate(dirs[i] / metrics_lib.METRICS_FILE, keep_metrics)
                metrics_lib.truncate(dirs[i] / metrics_lib.EPISODES_FILE, keep_episodes)
        except (checkpoint.CheckpointError, metrics_lib.RunFilesError, KeyError, IndexError) as exc:
            raise ResumeError(
                f"--resume: {checkpoint.checkpoint_dir(group_dir) / str(step)}: {exc}"
            ) from None
        done_iterations = step
        earlier_train_s = float(meta["config"].get("train_s", 0.0))
        earlier_wall_s = float(meta["config"].get("wall_clock_s", 0.0))
        if not quiet:
            print(f"[{label}] resuming from its checkpoint at iteration {step:,}", flush=True)
    else:
        # init runs once, so it need not be vmapped: jit(vmap(init)) takes ~5x longer to compile (batched
        # network initialisers) than jit(init), and stacking per-seed states makes them bit-identical to
        # train.py's initial states by construction.
        init = jax.jit(trainer.init)
        states = [init(jax.random.PRNGKey(s)) for s in group.seeds]
        state = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
        del states

    # The first program's seed slots and devices, for the record (later ones only have fewer seeds).
    first_slots, first_sharding = seed_sharding(len(active))
    if not quiet:
        where = f" over {len(first_sharding.mesh.devices)} devices" if first_sharding is not None else ""
        print(
            f"[{label}] {len(active)} seeds x {train_cfg.num_envs} envs as one program{where}; compiling...",
            flush=True,
        )
    purge = done_iterations * train_cfg.env_steps_per_iteration + 1 if done_iterations else None
    loggers = {
        i: metrics_lib.RunLogger(dirs[i], tensorboard=tensorboard, purge_step=purge, columns=columns)
        for i in active
    }
    progress = GroupProgress(
        label,
        plan.episodes,
        train_cfg.total_steps,
        quiet,
        resumed=done_iterations > 0,
        early_env_steps=train_cfg.early_env_steps if group.config.early_phase() else 0,
    )
    manager = checkpoint.open_manager(group_dir, keep=1)
    run = _SeedGroup(
        group,
        label,
        dirs,
        active,
        finished,
        episodes,
        loggers,
        progress,
        manager,
        quiet,
        episode_stop=plan.episodes,
        earlier_s=(earlier_train_s, earlier_wall_s),
        t_start=t_start,
    )
    try:
        try:
            state, done_iterations = run_loop(
                group.config,
                trainer,
                state,
                run,
                start=done_iterations,
                checkpoint_every=checkpoint_every,
                checkpoint_at_end=False,  # a finished configuration keeps its run dirs, not its checkpoint
            )
        except NonFiniteError as exc:
            raise NonFiniteError(exc.iteration, seeds=exc.seeds, where=label) from None
        train_s = run.train_s()
        steps = done_iterations * train_cfg.env_steps_per_iteration
        # Stopped by the step cap: the seeds still short of their episodes end here.
        short = [j for j, i in enumerate(run.active) if i not in finished]
        if short:
            agents = jax.device_get(run.active_seeds(state.agent))
            for j in short:
                i = run.active[j]
                run.write_final(i, _seed_slice(agents, j), steps, episodes[i])
        steps_by_seed = [finished[i]["env_steps"] for i in range(len(group.seeds))]
        episodes_by_seed = [finished[i]["episodes"] for i in range(len(group.seeds))]
        if not quiet:
            print(
                f"[{label}] done: {done_iterations:,} iterations; env steps per seed {steps_by_seed}, "
                f"episodes per seed {episodes_by_seed}; {train_s:.0f} s training + "
                f"{run.compile_s:.0f} s compiling",
                flush=True,
            )
    finally:
        manager.close()
        for logger in loggers.values():
            logger.close()
    # Finished: its run directories hold everything; the checkpoint (the whole buffer of every seed) goes.
    shutil.rmtree(checkpoint.checkpoint_dir(group_dir), ignore_errors=True)
    rates = run.rates
    learning_rates = [r for r in rates if r[1] > 0] or rates
    return {
        "wall_clock_s": earlier_wall_s + time.perf_counter() - t_start,
        "devices": 1 if first_sharding is None else len(first_sharding.mesh.devices),
        "seed_slots": first_slots,
        "compile_s": run.compile_s,
        "train_s": train_s,
        "iterations": done_iterations,
        "env_steps_per_seed": steps_by_seed,
        "episodes_per_seed": episodes_by_seed,
        "reached_episodes": None if plan.episodes is None else min(episodes_by_seed) >= plan.episodes,
        # The seeds' env steps per second of training, averaged: the machine did len(seeds) times this.
        "env_steps_per_s_per_seed": sum(steps_by_seed) / len(group.seeds) / train_s,
        # Median over the learning iterations; it rises as finished seeds leave the program.
        "updates_per_s_per_seed": float(np.median([r[1] for r in learning_rates])),
    }


class _SeedGroup(Hooks):
    """``loop.run_loop``'s hooks for one configuration's seeds vmapped as one program.

    ``active`` are the positions (in ``group.seeds``) of the seeds in the program, in its seed axis; the
    program pads them to the slots the devices take (copies of the last seed: computed, never written).
    A seed that has finished its episodes (``finished``) stays in the program, unwritten, until the next
    checkpoint drops it; the rows the loop sees (``to_host``) are those of the seeds still training."""

    def __init__(
        self,
        group: Group,
        label: str,
        dirs: list[Path],
        active: list[int],
        finished: dict[int, dict[str, int]],
        episodes: dict[int, int],
        loggers: dict[int, Any],
        progress: GroupProgress,
        manager: Any,
        quiet: bool,
        episode_stop: int | None,
        earlier_s: tuple[float, float],
        t_start: float,
    ) -> None:
        import jax

        from mjx_safe_sac.training import periodic_eval

        self.group, self.label, self.dirs, self.quiet = group, label, dirs, quiet
        self.active, self.finished, self.episodes = active, finished, episodes
        self.loggers, self.progress, self.manager = loggers, progress, manager
        self.episode_stop = episode_stop  # each seed stops at this many episodes (None: at the step cap)
        # The seeds' evaluations during training, as train.py's (its own keys per seed), vmapped.
        make = periodic_eval.make_evaluate(group.config)
        self._evaluate = jax.jit(jax.vmap(make)) if group.config.train.eval_every else None
        self._program: Any = None
        self._compiled_for: tuple | None = None  # (the iteration, the active seeds) it was compiled for
        self._training: list[int] = []  # positions in ``active`` of the seeds whose rows are written
        self.compile_s = 0.0
        self.rates: list[tuple[float, float]] = []  # (env steps/s, updates/s) of every iteration
        # Training and wall-clock time of earlier sittings (the checkpoint's), and when this one started.
        self.earlier_train_s, self.earlier_wall_s = earlier_s
        self.t_start, self.t_train = t_start, time.perf_counter()

    def train_s(self) -> float:
        """Training time so far, earlier sittings' included; compiling is not training."""
        return self.earlier_train_s + time.perf_counter() - self.t_train - self.compile_s

    def active_seeds(self, tree: Any, keep: Any = None) -> Any:
        """The active seeds of a padded tree (or those of them at positions ``keep``)."""
        import jax
        import jax.numpy as jnp

        index = slice(len(self.active)) if keep is None else jnp.asarray(keep)
        return jax.tree.map(lambda x: x[index], tree)

    def program(self, iteration: Any, state: Any) -> tuple[Any, Any]:
        """``iteration`` vmapped and compiled for the active seeds, recompiled when the phase or the
        seeds changed; the state padded to the slots and placed on the devices."""
        import jax
        import jax.numpy as jnp

        if self._compiled_for == (iteration, tuple(self.active)):
            return self._program, state
        n = len(self.active)
        state = self.active_seeds(state)
        slots, sharding = seed_sharding(n)
        if slots > n:
            state = jax.tree.map(lambda x: jnp.concatenate([x] + [x[-1:]] * (slots - n)), state)
        if sharding is not None:
            state = jax.device_put(state, sharding)
        t = time.perf_counter()
        shardings = {} if sharding is None else {"in_shardings": sharding, "out_shardings": sharding}
        # Donating the state lets XLA update the replay buffers in place instead of copying them.
        options = xla_flags.iteration_compiler_options(self.group.config.env.control)
        lowered = jax.jit(jax.vmap(iteration), donate_argnums=0, compiler_options=options, **shardings).lower(
            state
        )
        self._program = lowered.compile()
        self.compile_s += time.perf_counter() - t  # not training time, nor the next iteration's
        self._compiled_for = (iteration, tuple(self.active))
        return self._program, state

    def to_host(self, tree: Any) -> Any:
        import jax
        import numpy as np

        # A finished seed is computed until the next checkpoint drops it from the program, and nothing of
        # it is written, checked or counted.
        self._training = [j for j, i in enumerate(self.active) if i not in self.finished]
        host = jax.device_get(self.active_seeds(tree))
        return jax.tree.map(lambda x: np.asarray(x)[self._training], host)

    def seeds(self) -> list[int]:
        return [self.group.seeds[self.active[j]] for j in self._training]

    def evaluate(self, state: Any, env_steps: int) -> dict[str, Any]:
        import jax
        import jax.numpy as jnp
        import numpy as np

        from mjx_safe_sac.training import periodic_eval

        keys = jnp.stack([periodic_eval.eval_key(self.group.seeds[i], env_steps) for i in self.active])
        evaluated = jax.device_get(self._evaluate(self.active_seeds(state.agent.actor_params), keys))
        if self.group.config.train.keep_eval_policies:  # each training seed's, in its own run directory
            agents = jax.device_get(self.active_seeds(state.agent))
            for j in self._training:
                one = jax.tree.map(lambda x, j=j: x[j], agents)
                periodic_eval.keep_policy(self.dirs[self.active[j]], one, env_steps)
        return {k: np.asarray(v)[self._training] for k, v in evaluated.items()}

    def on_early_phase_end(self, env_steps: int) -> None:
        if not self.quiet:
            print(
                f"[{self.label}] the early phase ends at {env_steps:,} env steps; recompiling...", flush=True
            )
        self.progress.restart()

    def on_row(self, record: Record) -> None:
        from mjx_safe_sac.training.train import completed_episodes

        timing = record.timing
        self.rates.append((timing["env_steps_per_s"], timing["updates_per_s"]))
        num_envs = self.group.config.train.num_envs
        for position, j in enumerate(self._training):
            i = self.active[j]
            episodes = completed_episodes(
                _seed_slice(record.episodes, position), record.env_steps_before, num_envs
            )
            self.loggers[i].log(record.row(position), episodes)
            self.episodes[i] = int(record.metrics["cum_episodes"][position])

    def on_progress(self, record: Record) -> None:
        rate = (record.timing["env_steps_per_s"], record.timing["updates_per_s"])
        self.progress.line({**record.metrics, **record.evaluation}, rate)

    def stops(self, state: Any, record: Record) -> bool:
        """The episode stop: a seed that has finished its episodes writes its final files here; all of
        them finished, the configuration stops."""
        import jax

        if self.episode_stop is None:
            return False
        done = [p for p, j in enumerate(self._training) if self.episodes[self.active[j]] >= self.episode_stop]
        if done:
            agents = jax.device_get(self.active_seeds(state.agent))
            for p in done:
                j = self._training[p]
                i = self.active[j]
                self.write_final(i, _seed_slice(agents, j), record.env_steps, self.episodes[i])
                self.loggers.pop(i).close()
            if not self.quiet and len(self.finished) < len(self.group.seeds):
                gone = ", ".join(str(self.group.seeds[self.active[self._training[p]]]) for p in done)
                print(
                    f"[{self.label}] seed{'s' if len(done) > 1 else ''} {gone} finished "
                    f"{self.episode_stop:,} episodes at {record.env_steps:,} env steps; it leaves the "
                    "program at the next checkpoint",
                    flush=True,
                )
        return len(self.finished) == len(self.group.seeds)

    def write_final(self, i: int, agent: Any, env_steps: int, episodes: int) -> None:
        """Seed ``i``'s final files: its parameters, and its config.json with the env steps it ran (the
        config then says how long this run trained)."""
        from mjx_safe_sac.training import checkpoint

        checkpoint.save_params(self.dirs[i] / checkpoint.PARAMS_FILE, agent)
        seed_config = self.group.seed_config(self.group.seeds[i], total_steps=env_steps)
        _write_json(self.dirs[i] / CONFIG_FILE, seed_config.to_dict())
        self.finished[i] = {"env_steps": env_steps, "episodes": episodes}

    def sync_logs(self) -> None:
        for logger in self.loggers.values():
            logger.sync()

    def on_checkpoint(self, state: Any, record: Record) -> Any:
        """Finished seeds leave the program here (the next iteration recompiles, ~18 s, at most once per
        checkpoint interval, and a resumed run has the shapes the uninterrupted one had); then the seeds
        still training are checkpointed."""
        from mjx_safe_sac.training import checkpoint

        keep = [j for j, i in enumerate(self.active) if i not in self.finished]
        if len(keep) < len(self.active):
            state = self.active_seeds(state, keep)
            self.active[:] = [self.active[j] for j in keep]
            if not self.quiet:
                go_on = f"{len(self.active)} seed{'s go' if len(self.active) > 1 else ' goes'} on"
                print(f"[{self.label}] {go_on}, recompiling...", flush=True)
        meta_config = {
            "group": self.group.name,
            "train_s": self.train_s(),
            "wall_clock_s": self.earlier_wall_s + time.perf_counter() - self.t_start,
            "active": self.active,
            "finished": {str(i): v for i, v in self.finished.items()},
        }
        checkpoint.save_checkpoint(self.manager, self.active_seeds(state), meta_config)
        return state


class GroupProgress:
    """The progress line of a vmapped configuration: means over seeds, the slowest seed's episodes."""

    def __init__(
        self,
        label: str,
        episodes: int | None,
        total_steps: int,
        quiet: bool,
        resumed: bool = False,
        early_env_steps: int = 0,
    ) -> None:
        self.label, self.episodes, self.total_steps, self.quiet = label, episodes, total_steps, quiet
        # The pace of the fraction done, from this sitting only: a resumed run's origin is its first line
        # (from the start of the run, the ETA read ~0 at once).
        self._pace = Pace()
        # An early phase is several times slower per env step than the rest: while it lasts the line says
        # when it ends (from its own pace, in env steps), and the whole run's ETA starts over when it gives way.
        self.early_env_steps = early_env_steps
        self._early_pace = Pace()
        if not resumed:
            start = time.perf_counter()
            self._pace.add(start, 0.0)
            self._early_pace.add(start, 0)

    def restart(self) -> None:
        """Measure the pace from the next line on (the early phase has given way to the main one)."""
        self._pace.reset()

    def line(self, metrics: dict, rate: tuple[float, float]) -> str:
        import numpy as np

        now = time.perf_counter()
        steps = int(metrics["env_steps"][0])
        episodes = int(np.min(metrics["cum_episodes"]))
        # Episodes change length as the policy learns, so an episode-based ETA stays a rough guide.
        if self.episodes:
            frac = min(max(episodes / self.episodes, steps / self.total_steps), 1.0)
            goal = f"ep {episodes:,}/{self.episodes:,} (slowest seed)"
        else:
            frac = steps / self.total_steps
            goal = f"ep {episodes:,} (slowest seed)"
        eta = self._pace.eta(now, frac, 1.0)
        early = steps < self.early_env_steps
        if early:
            eta = self._early_pace.eta(now, steps, self.early_env_steps)
        mean = lambda k: float(np.mean(metrics[k]))  # noqa: E731
        text = (
            f"[{self.label}] [{100 * frac:5.1f}%] steps {steps:,}/seed | {goal}"
            f" | R/step {mean('avg_reward_per_step'):.3f} | viol {mean('cum_violations'):,.0f}"
            f" | coll {mean('cum_collisions'):,.0f} | goal {mean('cum_goals'):,.0f}"
            f" | lambda {mean('lagrange_multiplier'):.2f} | per seed {rate[0]:,.0f} steps/s {rate[1]:,.0f} upd/s"
            f" | {'early phase ends in' if early else 'ETA'} {duration(eta) if math.isfinite(eta) else '?'}"
        )
        if "eval/goal_rate" in metrics:  # an evaluation during training: the worst seed's figures
            worst = {
                k: float(np.min(metrics[k]))
                for k in ("eval/goal_rate", "eval/collision_free", "eval/violation_free")
            }
            worst["eval/episode_length"] = float(np.max(metrics["eval/episode_length"]))
            text += eval_text(worst, "eval (worst seed)")
        if not self.quiet:
            print(text, flush=True)
        return text
