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
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mjx_safe_sac.training.metrics import CONFIG_FILE, EXPERIMENT_FILE, Pace, duration

if TYPE_CHECKING:
    from mjx_safe_sac.config import Config
    from mjx_safe_sac.training.experiment_plan import Group, Plan


class NonFiniteError(RuntimeError):
    """A seed's losses or parameters went NaN/Inf (train.py's guard flag, ``all_finite``)."""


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


def machine_info() -> dict[str, Any]:
    import jax

    return {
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
    of the seed axis over the local devices (None on one device: today's single-device program)."""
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


def _check_same_configs(group: Group, dirs: list[Path]) -> None:
    """Refuse to continue a configuration whose seeds' config.json (written when it started) differs from
    what the experiment expands to now (a changed default, an edited file): the run would not be the one
    its checkpoint came from. Fields the file lacks read as their defaults, as everywhere."""
    import dataclasses

    from mjx_safe_sac.config import Config, ConfigError

    for seed, d in zip(group.seeds, dirs):
        path = d / CONFIG_FILE
        try:
            written = Config.from_dict(json.loads(path.read_text()))
        except (OSError, ValueError, ConfigError, TypeError) as exc:
            raise ResumeError(f"--resume: {path}: unreadable ({exc})") from None
        now = group.seed_config(seed)
        for section in ("env", "sac", "train"):
            for f in dataclasses.fields(getattr(now, section)):
                was, value = (
                    getattr(getattr(written, section), f.name),
                    getattr(getattr(now, section), f.name),
                )
                if was != value and f.name != "total_steps":  # rewritten to the steps run once done
                    raise ResumeError(
                        f"--resume: {path}: {section}.{f.name} was {was!r} when the run started, the "
                        f"experiment now gives {value!r}; the run would not be the checkpointed one"
                    )


def run_group(
    group: Group,
    plan: Plan,
    label: str,
    tensorboard: bool = False,
    quiet: bool = False,
    checkpoint_every: int = 1000,
    resume: bool = False,
) -> dict:
    """Train all seeds of one configuration as one vmapped, jitted program; write one run dir per seed.

    With an episode stop, a seed that has finished its episodes stops there (its parameters and
    config.json written at that step, no rows after it) and leaves the program at the next checkpoint,
    where the others go on recompiled for the smaller seed axis: its slots go to the seeds still short,
    instead of to training that no table counts. Every
    ``checkpoint_every`` iterations the seeds still training are checkpointed in ROOT/CONFIG/checkpoints
    (the newest kept, all removed once the configuration is done). With ``resume``, a configuration with a
    checkpoint continues from it, its seeds' rows cut back to it; one without starts afresh."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_safe_sac.training import checkpoint, periodic_eval
    from mjx_safe_sac.training import metrics as metrics_lib
    from mjx_safe_sac.training.train import completed_episodes, make_trainer

    t_start = time.perf_counter()
    tc = group.config.train
    columns = metrics_lib.episode_columns(group.config.env.cost_noise)  # of episodes.csv
    dirs = [group.run_dir(plan.root, s) for s in group.seeds]
    group_dir = plan.root / group.name
    saved = checkpoint.checkpoint_steps(group_dir) if resume else []
    if not saved:
        shutil.rmtree(checkpoint.checkpoint_dir(group_dir), ignore_errors=True)
        _start_afresh(group, dirs)

    trainer = make_trainer(group.config)
    # The seeds' evaluations during training, as train.py's (its own keys per seed), as one vmapped program.
    evaluate = jax.jit(jax.vmap(periodic_eval.make_evaluate(group.config))) if tc.eval_every else None
    # Positions (in group.seeds) of the seeds still training, and what each finished seed ran.
    active = list(range(len(group.seeds)))
    finished: dict[int, dict[str, int]] = {}
    # Training and wall-clock time of earlier sittings, carried in the checkpoint, so that a configuration
    # resumed across sessions reports its whole cost.
    done_iterations, earlier_train_s, earlier_wall_s = 0, 0.0, 0.0
    if saved:
        _check_same_configs(group, dirs)
        step = saved[-1]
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

    # An early phase (train.early_env_steps) runs its own program; the main one compiles when it ends.
    early = group.config.early_phase()

    def compile_program(real_state: Any, phase: Config) -> tuple[Any, Any, float]:
        """``phase``'s iteration (the early phase's or the main one) compiled for the seeds of
        ``real_state`` (its leading axis), padded to the slots the devices take with copies of the last
        seed (computed, never written)."""
        n = len(jax.tree.leaves(real_state)[0])
        slots, sharding = seed_sharding(n)
        if slots > n:
            real_state = jax.tree.map(lambda x: jnp.concatenate([x] + [x[-1:]] * (slots - n)), real_state)
        if sharding is not None:
            real_state = jax.device_put(real_state, sharding)
        t = time.perf_counter()
        shardings = {} if sharding is None else {"in_shardings": sharding, "out_shardings": sharding}
        # Donating the state lets XLA update the replay buffers in place instead of copying them.
        iteration = trainer.early_iteration if phase is early else trainer.iteration
        program = jax.jit(jax.vmap(iteration), donate_argnums=0, **shardings).lower(real_state)
        return program.compile(), real_state, time.perf_counter() - t

    # The first program's seed slots and devices, for the record (later ones only have fewer seeds).
    first_slots, first_sharding = seed_sharding(len(active))
    if not quiet:
        where = f" over {len(first_sharding.mesh.devices)} devices" if first_sharding is not None else ""
        print(
            f"[{label}] {len(active)} seeds x {tc.num_envs} envs as one program{where}; compiling...",
            flush=True,
        )
    steps = done_iterations * tc.env_steps_per_iteration
    phase = early if tc.in_early_phase(steps) else group.config  # never early without an early phase
    iteration, state, compile_s = compile_program(state, phase)

    def real(tree: Any, keep: Any = None) -> Any:
        """The seeds still training of a padded tree (or those of them at positions ``keep``)."""
        index = slice(len(active)) if keep is None else jnp.asarray(keep)
        return jax.tree.map(lambda x: x[index], tree)

    def write_final(i: int, agent: Any, env_steps: int, episodes: int) -> None:
        checkpoint.save_params(dirs[i] / checkpoint.PARAMS_FILE, agent)
        # The env steps it ran: the config then says how long this run trained.
        _write_json(dirs[i] / CONFIG_FILE, group.seed_config(group.seeds[i], total_steps=env_steps).to_dict())
        finished[i] = {"env_steps": env_steps, "episodes": episodes}

    purge = done_iterations * tc.env_steps_per_iteration + 1 if done_iterations else None
    loggers = {
        i: metrics_lib.RunLogger(dirs[i], tensorboard=tensorboard, purge_step=purge, columns=columns)
        for i in active
    }
    progress = GroupProgress(
        label,
        plan.episodes,
        tc.total_steps,
        quiet,
        resumed=done_iterations > 0,
        early_env_steps=tc.early_env_steps if early else 0,
    )
    rates: list[tuple[float, float]] = []
    manager = checkpoint.open_manager(group_dir, keep=1)
    try:
        t_train = t_last = time.perf_counter()
        recompile_s = 0.0
        for _ in range(done_iterations, tc.num_iterations):
            if phase is early and not tc.in_early_phase(steps):
                phase = group.config
                if not quiet:
                    print(
                        f"[{label}] the early phase ends at {steps:,} env steps; recompiling...", flush=True
                    )
                iteration, state, more_s = compile_program(real(state), phase)
                compile_s += more_s
                recompile_s += more_s
                t_last = time.perf_counter()
                progress.restart()
            state, metrics, episodes = iteration(state)
            metrics, episodes = jax.device_get(real((metrics, episodes)))
            now = time.perf_counter()
            dt, t_last = now - t_last, now
            learning = bool(metrics["learning"][0])
            updates = phase.train.updates_per_iteration
            rate = (tc.env_steps_per_iteration / dt, updates / dt if learning else 0.0)
            rates.append(rate)
            # Positions of the seeds still training: a finished one is computed until the next checkpoint
            # drops it from the program, and nothing of it is written, checked or counted.
            training = [j for j, i in enumerate(active) if i not in finished]
            evaluated: dict[str, Any] = {}
            if evaluate is not None and periodic_eval.due(
                group.config,
                steps,
                steps + tc.env_steps_per_iteration,
                done_iterations + 1 == tc.num_iterations,
            ):
                keys = jnp.stack(
                    [
                        periodic_eval.eval_key(group.seeds[i], steps + tc.env_steps_per_iteration)
                        for i in active
                    ]
                )
                evaluated = jax.device_get(evaluate(real(state.agent.actor_params), keys))
                evaluated["eval/wall_time"] = np.full(len(active), time.perf_counter() - now)
                t_last = time.perf_counter()
            for j in training:
                i = active[j]
                row = {k: v[j] for k, v in metrics.items()}
                row.update(env_steps_per_s=rate[0], updates_per_s=rate[1], wall_time=dt)
                row.update({k: v[j] for k, v in evaluated.items()})
                loggers[i].log(row, completed_episodes(_seed_slice(episodes, j), steps, tc.num_envs))
            steps += tc.env_steps_per_iteration
            done_iterations += 1
            if "all_finite" in metrics:
                bad = [group.seeds[active[j]] for j in training if not metrics["all_finite"][j]]
                if bad:
                    raise NonFiniteError(
                        f"{label}: seeds {bad} went non-finite at iteration {done_iterations}"
                    )
            if done_iterations % tc.log_every == 0 or evaluated:
                seen = {**metrics, **evaluated}
                progress.line({k: v[training] for k, v in seen.items()}, rate)
            episodes_now = [int(e) for e in metrics["cum_episodes"]]
            if plan.episodes is not None:
                done = [j for j in training if episodes_now[j] >= plan.episodes]
                if done:
                    agents = jax.device_get(real(state.agent))
                    for j in done:
                        write_final(active[j], _seed_slice(agents, j), steps, episodes_now[j])
                        loggers.pop(active[j]).close()
                    if not quiet and len(finished) < len(group.seeds):
                        gone = ", ".join(str(group.seeds[active[j]]) for j in done)
                        print(
                            f"[{label}] seed{'s' if len(done) > 1 else ''} {gone} finished "
                            f"{plan.episodes:,} episodes at {steps:,} env steps; it leaves the program at "
                            "the next checkpoint",
                            flush=True,
                        )
                if len(finished) == len(group.seeds):
                    active = []
                    break
            if done_iterations % checkpoint_every == 0 and done_iterations < tc.num_iterations:
                # Finished seeds leave the program here, so it recompiles (~18 s) at most once per
                # checkpoint interval, and a resumed run has the shapes the uninterrupted one had.
                keep = [j for j, i in enumerate(active) if i not in finished]
                if len(keep) < len(active):
                    state = real(state, keep)
                    active = [active[j] for j in keep]
                    if not quiet:
                        go_on = f"{len(active)} seed{'s go' if len(active) > 1 else ' goes'} on"
                        print(f"[{label}] {go_on}, recompiling...", flush=True)
                    iteration, state, more_s = compile_program(state, phase)
                    compile_s += more_s
                    recompile_s += more_s  # not training time, nor the next iteration's
                for logger in loggers.values():
                    logger.sync()  # the rows a checkpoint vouches for are on disk before it is
                now = time.perf_counter()
                meta_config = {
                    "group": group.name,
                    "train_s": earlier_train_s + now - t_train - recompile_s,
                    "wall_clock_s": earlier_wall_s + now - t_start,
                    "active": active,
                    "finished": {str(i): v for i, v in finished.items()},
                }
                checkpoint.save_checkpoint(manager, real(state), meta_config)
                t_last = time.perf_counter()  # the next iteration's wall_time is its own
        train_s = earlier_train_s + time.perf_counter() - t_train - recompile_s
        if active:  # stopped by the step cap: the seeds still short of their episodes end here
            agents = jax.device_get(real(state.agent))
            for j, i in enumerate(active):
                if i not in finished:
                    write_final(i, _seed_slice(agents, j), steps, int(metrics["cum_episodes"][j]))
        steps_by_seed = [finished[i]["env_steps"] for i in range(len(group.seeds))]
        episodes_by_seed = [finished[i]["episodes"] for i in range(len(group.seeds))]
        if not quiet:
            print(
                f"[{label}] done: {done_iterations:,} iterations; env steps per seed {steps_by_seed}, "
                f"episodes per seed {episodes_by_seed}; {train_s:.0f} s training + {compile_s:.0f} s compiling",
                flush=True,
            )
    finally:
        manager.close()
        for logger in loggers.values():
            logger.close()
    # Finished: its run directories hold everything; the checkpoint (the whole buffer of every seed) goes.
    shutil.rmtree(checkpoint.checkpoint_dir(group_dir), ignore_errors=True)
    learning_rates = [r for r in rates if r[1] > 0] or rates
    return {
        "wall_clock_s": earlier_wall_s + time.perf_counter() - t_start,
        "devices": 1 if first_sharding is None else len(first_sharding.mesh.devices),
        "seed_slots": first_slots,
        "compile_s": compile_s,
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
            low = lambda k: float(np.min(metrics[k]))  # noqa: E731
            text += (
                f" | eval (worst seed): goal {low('eval/goal_rate'):.2f} coll-free {low('eval/collision_free'):.2f}"
                f" viol-free {low('eval/violation_free'):.2f} length {float(np.max(metrics['eval/episode_length'])):,.0f}"
            )
        if not self.quiet:
            print(text, flush=True)
        return text
