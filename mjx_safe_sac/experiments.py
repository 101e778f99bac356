"""``python -m mjx_safe_sac.experiments``: the paper's experiments, expanded into runs and trained (the
experiments themselves and their expansion are ``training.experiment_plan``; running them,
``training.experiment_runner``).

An experiment is a list of configurations (one value of one swept field each) times a list of seeds:

- ``compare``: both methods (scalarized, lagrangian) with the SPEC defaults (paper Figs. 2-4);
- ``alpha_sweep``: alpha in 0.05, 0.1, 0.2, 0.3, 0.4 (paper Table 2);
- ``cost_limit_sweep``: d in 0.1, 0.01, 0.001, 0.0001 (paper Fig. 5);
- ``safe_scaling``: both methods at 16, 64, 256, 1,024 and 4,096 envs (beyond the paper: does training
  stay as safe when the env count rises?);
- ``ablation``: both methods, from the defaults to the paper protocol one factor at a time and all
  together (``protocols.ABLATION_FACTORS``), to say which factor moves the gap to the paper and by how much;
- ``multipliers``: the multiplier rules of ``penalizers`` (gradient, PID, augmented), one method;
- ``per_link``: one lambda for the arm against one per point of L (``--per-link-lambda``), one method;
- ``generalisation``: train on the paper's task and on random_bounce with 2 obstacles
  (``protocols.TRAINING_TASKS``), then evaluate every run on every task variant
  (``generalisation.EVAL_VARIANTS``) into ROOT/generalisation.json and .md; ``--evaluate-only`` (or
  ``--resume ROOT`` once training is done) evaluates finished runs alone, skipping evaluations on disk.

All seeds of one configuration train as ONE compiled program (``jax.vmap`` over seeds of the trainer's
``init`` and ``iteration``); configurations run one after another. With several local devices (GPUs, or
XLA host devices on CPU) the seed axis is sharded across them (``jax.sharding``; vmapped within a device
when there are more seeds than devices; an uneven count is padded with a copy of the last seed, computed
and discarded). Each seed gets its own run directory,
``ROOT/CONFIG/seedS``, in the format ``train.py`` writes (config.json with that seed, metrics.jsonl,
episodes.csv, params.msgpack), so plots and evaluation treat both alike. ``ROOT/experiment.json``
records the expansion, the machine, and the wall-clock time of each configuration.

Stopping: ``--episodes N`` stops each seed once it has finished N episodes (checked on the host between
iterations): nothing of it is written after that step, and at the next checkpoint it leaves the program,
the seeds still short of N going on in one recompiled without it, so its share of the devices goes to them; ``--total-steps`` caps the env steps per seed. When a
seed stops, its config.json gets ``total_steps`` = the env steps it actually ran, so that config describes
the run, and its params.msgpack is the policy at that step.

Same seed, same numbers? An experiment rerun gives the same files bit for bit. ``train.py`` with a seed's
config.json runs the same computation but not bit for bit: XLA:CPU fuses the update differently once it
has a seed axis, so parameters differ by float32 rounding from the first gradient update on. Short runs
agree to ~1e-4 (tests/test_experiments.py); RL amplifies the difference, so at full scale the two become
different samples of the same training after a few tens of learning iterations.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

from mjx_safe_sac import protocols
from mjx_safe_sac.cli_options import (
    OneLineParser,
    add_config_options,
    add_protocol_option,
    config_error_message,
    config_file_base,
    config_from_args,
    flag,
)
from mjx_safe_sac.config import METHODS, OBSTACLE_PHASES, Config, ConfigError, SACConfig
from mjx_safe_sac.evaluation import generalisation
from mjx_safe_sac.training.experiment_plan import (
    EXPERIMENT_EVAL_EVERY,
    EXPERIMENTS,
    OWN_FIELDS,
    Experiment,
    Plan,
    PlanError,
    check_root,
    describe,
    expand,
    parse_seeds,
)
from mjx_safe_sac.training.experiment_runner import ResumeError, run_plan
from mjx_safe_sac.training.loop import NonFiniteError
from mjx_safe_sac.training.metrics import EXPERIMENT_FILE

PROG = "python -m mjx_safe_sac.experiments"


# -- the command line -----------------------------------------------------------------------------------

EXPERIMENT_HELP = {
    "seeds": "seed count N (seeds 0..N-1), or a list: '0 3 7' or '0,3,7' ('7,' is seed 7 alone) (default: 5)",
    "episodes": "stop each seed once it has finished this many episodes (default: the paper's, {paper:,}, "
    "unless --total-steps is given)",
    "total_steps": "env steps per seed at most (default: enough to finish --episodes for certain)",
    "out": "experiment root: ROOT/experiment.json and ROOT/CONFIG/seedS run directories "
    "(default: runs/EXPERIMENT-TIME)",
    "dry_run": "print the expanded runs and exit; nothing is written",
    "tensorboard": "also write TensorBoard scalars in each run directory (off: 1 writer per seed is slow)",
    "quiet": "no progress lines",
    "variants": "the task variants to evaluate every trained run on (default: all: {variants})",
    "eval_episodes": "episodes per (run, variant) evaluation, deterministic policy (default: 200, as eval.py)",
    "eval_envs": "batched envs per evaluation (default: 16, as eval.py; with --eval-phase start and a "
    "deterministic policy, batched envs would repeat one another: use 1)",
    "eval_seed": "the evaluations' seed (resets, random obstacle motion) (default: 0)",
    "eval_phase": "the obstacle's start in every evaluation env, unless the variant sets it: the paper's start, "
    "or a random phase of its path per env (default: random)",
    "eval_start_clearance": "every evaluation env's obstacle_start_clearance, unless the variant sets it: its "
    "start at least hazard radius + M from the home pose, so no episode opens with a collision no policy can "
    "avoid (default: random_motion's, {default:g} m)",
    "evaluate_only": "do not train: evaluate the finished runs of --out ROOT (an experiment root), skipping "
    "(run, variant) evaluations already on disk, and rewrite the tables",
    "eval_every": "env steps between evaluations of each seed's deterministic policy during training, as "
    "train.py's (default: {every:,}, sparser than train.py's: the stability figures of every experiment's "
    "records count dips at this spacing; an experiment's seeds never stop on them)",
    "checkpoint_every": "iterations between checkpoints of a configuration's whole vmapped state, so that "
    "--resume continues it (the newest is kept; removed when the configuration is done) (default: 1000)",
}


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        allow_abbrev=False,
        description="Run the paper's experiments: every seed of a configuration as one vmapped program.",
    )
    sub = parser.add_subparsers(
        dest="experiment", required=True, metavar="EXPERIMENT", parser_class=OneLineParser
    )
    for exp in EXPERIMENTS.values():
        # No abbreviations: --alpha must not silently mean --alphas.
        p = sub.add_parser(exp.name, help=exp.description, description=exp.description, allow_abbrev=False)
        _add_experiment_options(p, exp)
    return parser


def _add_experiment_options(p: argparse.ArgumentParser, exp: Experiment) -> None:
    g = p.add_argument_group("experiment options")
    shown = " ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in exp.values)
    choices = list(METHODS) if exp.field == "method" else list(exp.variants) if exp.variants else None
    if exp.per_method:
        g.add_argument(
            "--methods",
            nargs="+",
            choices=list(METHODS),
            default=None,
            help=f"the methods to run each value with (default: {' '.join(METHODS)})",
        )
    g.add_argument(
        f"--{exp.values_flag.replace('_', '-')}",
        dest="values",
        nargs="+",
        type=exp.value_type,
        choices=choices,
        metavar="V" if choices is None else None,
        help=f"the {exp.field} values to run, one configuration each (default: {shown})",
    )
    g.add_argument("--seeds", nargs="+", default=["5"], metavar="S", help=EXPERIMENT_HELP["seeds"])
    g.add_argument(
        "--episodes",
        type=int,
        default=None,
        help=EXPERIMENT_HELP["episodes"].format(paper=exp.paper_episodes),
    )
    g.add_argument(
        "--total-steps", type=int, default=None, dest="total_steps", help=EXPERIMENT_HELP["total_steps"]
    )
    g.add_argument("--out", type=Path, default=None, help=EXPERIMENT_HELP["out"])
    g.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="start every run from the config in FILE (JSON or YAML, config.json's layout, as train.py "
        "--config); the experiment's own fields and the flags given win",
    )
    add_protocol_option(g)
    g.add_argument("--dry-run", action="store_true", help=EXPERIMENT_HELP["dry_run"])
    g.add_argument(
        "--checkpoint-every", type=int, default=1000, metavar="N", help=EXPERIMENT_HELP["checkpoint_every"]
    )
    g.add_argument(
        "--eval-every",
        type=int,
        default=EXPERIMENT_EVAL_EVERY,
        metavar="N",
        help=EXPERIMENT_HELP["eval_every"].format(every=EXPERIMENT_EVAL_EVERY),
    )
    g.add_argument("--tensorboard", action="store_true", help=EXPERIMENT_HELP["tensorboard"])
    g.add_argument("--quiet", action="store_true", help=EXPERIMENT_HELP["quiet"])
    if exp.evaluates:
        _add_evaluation_options(p)
    # Every other TrainConfig/SACConfig/EnvConfig field passes through, with train.py's flags and help.
    skip = (
        OWN_FIELDS | {"eval_every", exp.field} | ({"method"} if exp.per_method else set()) | exp.fixed_fields
    )
    add_config_options(p, skip, note=" (passed to every run)")


def _add_evaluation_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("evaluation options")
    names = list(generalisation.EVAL_VARIANTS)
    g.add_argument(
        "--variants",
        nargs="+",
        choices=names,
        default=names,
        metavar="VARIANT",
        help=EXPERIMENT_HELP["variants"].format(variants=" ".join(names)),
    )
    g.add_argument(
        "--eval-episodes", type=int, default=200, metavar="N", help=EXPERIMENT_HELP["eval_episodes"]
    )
    g.add_argument("--eval-envs", type=int, default=16, metavar="N", help=EXPERIMENT_HELP["eval_envs"])
    g.add_argument("--eval-seed", type=int, default=0, metavar="S", help=EXPERIMENT_HELP["eval_seed"])
    g.add_argument(
        "--eval-phase", choices=list(OBSTACLE_PHASES), default="random", help=EXPERIMENT_HELP["eval_phase"]
    )
    g.add_argument(
        "--eval-start-clearance",
        type=float,
        default=protocols.RANDOM_MOTION["obstacle_start_clearance"],
        metavar="M",
        help=EXPERIMENT_HELP["eval_start_clearance"].format(
            default=protocols.RANDOM_MOTION["obstacle_start_clearance"]
        ),
    )
    g.add_argument("--evaluate-only", action="store_true", help=EXPERIMENT_HELP["evaluate_only"])


def check_evaluation_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The variants to evaluate, after checking the evaluation options (one-line error otherwise)."""
    counts = {flag(name): getattr(args, name) for name in ("eval_episodes", "eval_envs")}
    try:
        return generalisation.check_evaluation(
            args.variants, counts, "--eval-start-clearance", args.eval_start_clearance
        )
    except generalisation.GeneralisationError as exc:
        fail(str(exc))


def evaluate_plan(root: Path, args: argparse.Namespace) -> int:
    """Evaluate the finished runs of the experiment at ``root`` on ``args.variants`` (generalisation)."""
    variants = check_evaluation_args(args)
    path = root / EXPERIMENT_FILE
    try:
        record = json.loads(path.read_text())
        if record.get("experiment") != "generalisation":
            fail(f"--out {root}: holds a {record.get('experiment')!r} experiment, not generalisation")
        runs, pending = generalisation.trained_runs(root, record)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        fail(f"--out {root}: no readable experiment ({path}: {type(exc).__name__}: {exc})")
    if pending and not args.quiet:
        print(f"[generalisation] not evaluated (training not done): {', '.join(pending)}", flush=True)
    if not runs:
        fail(f"--out {root}: no finished configuration to evaluate")
    try:
        generalisation.evaluate_experiment(
            root,
            runs,
            variants,
            args.eval_episodes,
            args.eval_envs,
            args.eval_seed,
            quiet=args.quiet,
            phase=args.eval_phase,
            clearance=args.eval_start_clearance,
        )
    except generalisation.GeneralisationError as exc:
        fail(str(exc))
    from mjx_safe_sac.plots import plot_generalisation

    table = json.loads((root / generalisation.JSON_FILE).read_text())
    figure = plot_generalisation(table, root / generalisation.FIGURE_FILE)
    if not args.quiet:
        print(f"done: {root / generalisation.MARKDOWN_FILE}, {figure}", flush=True)
    return 0


def base_config(args: argparse.Namespace, exp: Experiment, method: str | None = None) -> Config:
    """The config every run shares, from the pass-through flags (the swept field keeps its default), over
    ``--config``'s file or ``--protocol``'s settings for ``method`` if one is given."""
    method = method or getattr(args, "method", None) or SACConfig().method
    try:
        start = config_file_base(args)
    except ConfigError as exc:
        fail(str(exc))
    if start is None:
        start = protocols.apply(Config(), args.protocol or "default", method)
    # The fields the experiment sets itself have no pass-through flag; --total-steps, its own option, is
    # replaced by each configuration's cap in expand().
    return config_from_args(args, base=start)


def fail(message: str) -> NoReturn:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def plan_from_args(args: argparse.Namespace, resuming: bool = False) -> Plan:
    exp = EXPERIMENTS[args.experiment]
    for name in ("episodes", "total_steps", "checkpoint_every"):
        value = getattr(args, name)
        if value is not None and value < 1:
            fail(f"{flag(name)}: must be >= 1, got {value}")
    try:
        base = base_config(args, exp)
        base_for_method = (lambda m: base_config(args, exp, m)) if args.protocol else None
    except ConfigError as exc:
        fail(config_error_message(exc))
    out = args.out or Path("runs") / f"{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        seeds = parse_seeds(args.seeds)
        methods = getattr(args, "methods", None)
        plan = expand(
            exp, base, out, seeds, args.values, args.episodes, args.total_steps, methods, base_for_method
        )
        if not args.dry_run and not resuming:
            check_root(plan)
    except PlanError as exc:
        fail(str(exc))
    except ConfigError as exc:
        fail(config_error_message(exc))
    return plan


def resume_args(root: Path) -> tuple[argparse.Namespace, dict[str, Any]]:
    """The arguments an experiment was started with (from ROOT/experiment.json), with ``--out ROOT``."""
    path = root / EXPERIMENT_FILE
    if not path.is_file():
        fail(f"--resume {root}: not an experiment root (no {EXPERIMENT_FILE})")
    try:
        record = json.loads(path.read_text())
        argv = list(record["command"][1:])
        record["configurations"][0]["status"]
    except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
        fail(f"{path}: unreadable ({type(exc).__name__}: {exc})")
    if record.get("status") == "done" and record.get("experiment") != "generalisation":
        fail(f"--resume {root}: the experiment is already done")
    args = build_parser().parse_args(argv)
    args.out = root
    return args, record


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    record = None
    if argv[:1] == ["--resume"]:
        extra = [a for a in argv[2:] if a not in ("--quiet", "--tensorboard")]
        if len(argv) < 2 or extra:
            fail(
                "--resume ROOT takes only --quiet and --tensorboard: the rest comes from ROOT/experiment.json"
            )
        args, record = resume_args(Path(argv[1]))
        args.quiet, args.tensorboard = "--quiet" in argv, "--tensorboard" in argv
        command = record["command"]
    else:
        args = build_parser().parse_args(argv)
        command = [PROG, *argv]
    evaluates = EXPERIMENTS[args.experiment].evaluates
    if evaluates and getattr(args, "evaluate_only", False):
        if args.out is None:
            fail("--evaluate-only needs --out ROOT, the experiment root whose runs to evaluate")
        return evaluate_plan(args.out, args)
    if evaluates and record is not None and record.get("status") == "done":
        return evaluate_plan(args.out, args)  # training finished in an earlier session
    if evaluates:  # bad evaluation input must fail before hours of training, not after
        check_evaluation_args(args)
    plan = plan_from_args(args, resuming=record is not None)
    if args.dry_run:
        print(describe(plan))
        return 0
    if record is not None and [c["name"] for c in record["configurations"]] != [g.name for g in plan.groups]:
        fail(
            f"--resume {plan.root}: {EXPERIMENT_FILE} lists other configurations than its command expands to"
        )
    try:
        code = run_plan(
            plan,
            command=command,
            tensorboard=args.tensorboard,
            quiet=args.quiet,
            checkpoint_every=args.checkpoint_every,
            record=record,
        )
        return evaluate_plan(plan.root, args) if evaluates and code == 0 else code
    except NonFiniteError as exc:
        print(f"{PROG}: error: {exc}; stopped (runs so far are kept)", file=sys.stderr)
        return 1
    except ResumeError as exc:  # an unusable checkpoint or run file met by --resume
        fail(str(exc))


if __name__ == "__main__":
    sys.exit(main())
