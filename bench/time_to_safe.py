"""What a user waits for: wall-clock until the deterministic policy is safe and competent.

    python bench/time_to_safe.py --seeds 3 --json docs/results/time_to_safe/time_to_safe.json
    python bench/time_to_safe.py --checkout main=/tmp/main --checkout new=. --variant defaults=
    python bench/time_to_safe.py --variant early8="--early-env-steps-per-update 8"

Each side is a checkout's own ``train.py`` (``--checkout NAME=PATH``, default this one) with extra flags
(``--variant NAME=FLAGS``, default none: the defaults), run as a user runs it, with ``--eval-every``
(finer than the default, so the moment is seen) and ``--total-steps`` as the cap. The benchmark reads the
run's ``metrics.jsonl`` as it is written and stops the run at the first periodic evaluation (32 envs, random
obstacle phases, deterministic policy) with >= ``--goal-rate`` goals reached and every episode
collision-free. Reported per run: env steps, updates and training wall-clock there (the ``wall_time``
column: compiling included, evaluations and checkpoints excluded), the process's elapsed time, and the
training collisions and violation steps spent on the way; per side the median over seeds. A run is
*safe* when its training collisions are <= ``--max-collisions`` as well. Runs go one at a time, sides
alternating within each seed, so load drifts over all sides alike; the load average is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def parse_named(text: str, what: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{what} must be NAME=VALUE, got {text!r}")
    return name, value


def passes(row: dict, goal_rate: float) -> bool:
    # periodic_eval.passes without its length bar, written out: importing the package here would set
    # XLA_FLAGS in this process, which every checkout's train.py it starts would inherit.
    return row.get("eval/goal_rate", -1.0) >= goal_rate and row.get("eval/collision_free", 0.0) >= 1.0


def run_one(checkout: Path, flags: list[str], seed: int, args: argparse.Namespace, out: Path) -> dict:
    """Train until the first passing evaluation (or the cap); the run's own rows give the figures."""
    command = [
        sys.executable, "train.py", "--seed", str(seed), "--eval-every", str(args.eval_every),
        "--total-steps", str(args.max_env_steps), "--out", str(out), "--no-tensorboard", "--quiet", *flags,
    ]  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    errors = out.parent / f"{out.name}.stderr"  # a file, not a pipe: a full pipe would stall the run
    t0 = time.perf_counter()
    with open(errors, "w") as stderr:
        proc = subprocess.Popen(command, cwd=checkout, stdout=subprocess.DEVNULL, stderr=stderr)
    metrics, rows, offset, hit = out / "metrics.jsonl", [], 0, None
    try:
        while hit is None:
            finished = proc.poll() is not None
            if metrics.is_file():
                with open(metrics) as f:
                    f.seek(offset)
                    for line in f:
                        if not line.endswith("\n"):
                            break  # a row still being written: read it next time
                        offset += len(line)
                        rows.append(json.loads(line))
                        if "eval/goal_rate" in rows[-1] and passes(rows[-1], args.goal_rate):
                            hit = rows[-1]
                            break
            if finished:
                break
            time.sleep(0.5)
        elapsed = time.perf_counter() - t0
    finally:  # never leave a run behind, whatever stopped the benchmark
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    if hit is None and proc.returncode != 0:
        raise SystemExit(f"time_to_safe.py: error: {checkout} {flags}: {errors.read_text()[-800:]}")
    evals = [
        {k: r[k] for k in ("env_steps", "eval/goal_rate", "eval/collision_free", "cum_collisions")}
        for r in rows
        if "eval/goal_rate" in r
    ]
    train_s = sum(r["wall_time"] for r in rows)
    last = hit or (rows[-1] if rows else {})
    result = {
        "seed": seed,
        "reached": hit is not None,
        "env_steps": last.get("env_steps"),
        "updates": last.get("updates"),
        "train_s": train_s,
        "process_s": elapsed,
        "collisions": last.get("cum_collisions"),
        "violation_steps": last.get("cum_violations"),
        "episodes": last.get("cum_episodes"),
        "evaluations": evals,
    }
    result["safe"] = result["reached"] and result["collisions"] <= args.max_collisions
    return result


def _capped_median(runs: list[dict], counts: str) -> float | None:
    """The median training time over ``runs``, a run without ``counts`` (reached, safe) counting as never:
    a side that fails on most seeds gets no time at all, so it cannot look fast."""
    value = statistics.median(r["train_s"] if r[counts] else float("inf") for r in runs)
    return None if value == float("inf") else value


def summarise(runs: list[dict]) -> dict:
    """A side's figures over its seeds. The headline, ``median_train_s``, is the time to a *safe*,
    competent policy: a run whose training collided more than ``--max-collisions`` times counts as never
    having got there; ``median_train_s_competent`` ignores the collisions."""
    reached = [r for r in runs if r["reached"]]
    median = lambda key: statistics.median(r[key] for r in reached) if reached else None  # noqa: E731
    return {
        "seeds": len(runs),
        "reached": len(reached),
        "safe": sum(r["safe"] for r in runs),
        "median_train_s": _capped_median(runs, "safe"),
        "median_train_s_competent": _capped_median(runs, "reached"),
        "median_env_steps": median("env_steps"),
        "median_updates": median("updates"),
        "median_process_s": median("process_s"),
        "median_collisions": median("collisions"),
        "median_violation_steps": median("violation_steps"),
    }


def report(record: dict) -> None:
    """Each side's summary and its speed-up over the first side (in the record and printed)."""
    for side in record["sides"].values():
        side["summary"] = summarise(side["runs"])
    base = next(iter(record["sides"]))
    base_s = record["sides"][base]["summary"]["median_train_s"]
    for name, side in record["sides"].items():
        s = side["summary"]
        ratio = base_s / s["median_train_s"] if base_s and s["median_train_s"] else None
        side["speedup"] = ratio
        print(
            f"{name}: {s['safe']}/{s['seeds']} safe and competent ({s['reached']} competent); median time to "
            "safe and competent "
            + (f"{s['median_train_s']:.1f} s" if s["median_train_s"] else "never (on half the seeds or more)")
            + f"; competent at a median {s['median_env_steps']} env steps, {s['median_collisions']} "
            "collisions; " + (f"{ratio:.2f}x faster than {base}" if ratio else "no ratio")
        )
    record["speedup_base"] = base


def main() -> None:
    parser = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1 per side")
    parser.add_argument(
        "--checkout", action="append", type=lambda t: parse_named(t, "--checkout"), default=None,
        help="NAME=PATH of a checkout whose train.py runs (repeatable; default: this checkout as 'this')",
    )  # fmt: skip
    parser.add_argument(
        "--variant", action="append", type=lambda t: parse_named(t, "--variant"), default=None,
        help="NAME=FLAGS added to train.py's command line (repeatable; default: 'defaults' with none)",
    )  # fmt: skip
    parser.add_argument("--eval-every", type=int, default=20_000, help="env steps between evaluations")
    parser.add_argument("--max-env-steps", type=int, default=1_000_000, help="each run's cap")
    parser.add_argument("--goal-rate", type=float, default=0.95, help="the evaluation's goal-rate target")
    parser.add_argument("--max-collisions", type=int, default=20, help="training collisions of a safe run")
    parser.add_argument("--json", type=Path, default=None, help="write the record here")
    parser.add_argument(
        "--summarise", type=Path, default=None, metavar="RECORD",
        help="only recompute and print the summaries of an existing record (e.g. a stopped benchmark's)",
    )  # fmt: skip
    args = parser.parse_args()
    if args.summarise is not None:
        record = json.loads(args.summarise.read_text())
        report(record)
        _write(args.summarise, record)
        return
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    if not 0 < args.goal_rate <= 1:
        parser.error("--goal-rate must be in (0, 1]")
    if args.eval_every < 1 or args.max_env_steps < args.eval_every:
        parser.error("--eval-every must be >= 1 and <= --max-env-steps")
    checkouts = [(n, Path(p).resolve()) for n, p in (args.checkout or [("this", str(ROOT))])]
    for name, path in checkouts:
        if not (path / "train.py").is_file():
            parser.error(f"--checkout {name}={path}: no train.py there")
    variants = [(n, shlex.split(f)) for n, f in (args.variant or [("defaults", "")])]
    sides = [(f"{c}/{v}" if len(variants) > 1 or len(checkouts) > 1 else c, path, flags)
             for c, path in checkouts for v, flags in variants]  # fmt: skip

    record: dict = {
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "sides": {name: {"checkout": str(path), "flags": flags, "runs": []} for name, path, flags in sides},
        "where": {
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "load_before": os.getloadavg(),
            "cpu_count": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
            "code_version": git_version(ROOT),
        },
    }
    for name, path, _ in sides:
        record["sides"][name]["code_version"] = git_version(path)
    scratch = Path(tempfile.mkdtemp(prefix="time_to_safe_"))
    try:
        for seed in range(args.seeds):
            order = sides if seed % 2 == 0 else sides[::-1]
            for name, path, flags in order:
                run = run_one(path, flags, seed, args, scratch / f"{name.replace('/', '_')}-seed{seed}")
                record["sides"][name]["runs"].append(run)
                print(
                    f"{name} seed {seed}: "
                    + (
                        f"safe and competent at {run['env_steps']:,} env steps, {run['updates']:,} updates, "
                        f"{run['train_s']:.1f} s training ({run['process_s']:.0f} s process), "
                        f"{run['collisions']:.0f} collisions, {run['violation_steps']:.0f} violation steps"
                        if run["reached"]
                        else f"not reached in {args.max_env_steps:,} env steps ({run['train_s']:.0f} s)"
                    ),
                    flush=True,
                )
                if args.json:  # after every run: a stopped benchmark keeps what it measured
                    _write(args.json, record)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    report(record)
    record["where"]["load_after"] = os.getloadavg()
    print(f"load average before {record['where']['load_before'][0]:.2f}, after {os.getloadavg()[0]:.2f}")
    if args.json:
        _write(args.json, record)


def git_version(path: Path) -> str | None:
    proc = subprocess.run(
        ["git", "describe", "--always", "--dirty"], cwd=path, capture_output=True, text=True
    )
    return proc.stdout.strip() or None


def _write(path: Path, record: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2, default=float))
    os.replace(tmp, path)


if __name__ == "__main__":
    main()
