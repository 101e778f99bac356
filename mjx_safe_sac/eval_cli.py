"""The command line behind ``python eval.py`` (and ``mjx-safe-sac-eval``): flags, their checks, and the
order of work; what each step does lives in ``evaluate.py``."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

from mjx_safe_sac.cli_options import OneLineParser
from mjx_safe_sac.config import OBSTACLE_PHASES
from mjx_safe_sac.evaluation.evaluate import (
    DEFAULT_EPISODES,
    DEFAULT_NUM_ENVS,
    DEFAULT_OBSTACLE_PHASE,
    EPISODES_FILE,
    SUMMARY_FILE,
    EvalError,
    RolloutResult,
    Run,
    auto_stride,
    checkpoint_arg,
    eval_dir,
    evaluate_run,
    format_summary,
    format_table,
    load_run,
    one_line,
    render_still,
    render_video,
    write_outputs,
)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="eval.py",
        description="Evaluate a trained run: success, violations, collisions; optionally render episodes.",
    )
    parser.add_argument("run_dir", nargs="?", type=Path, help="run directory written by train.py")
    parser.add_argument(
        "--checkpoint",
        type=checkpoint_arg,
        default="final",
        metavar="WHICH",
        help="the policy to evaluate: final (params.msgpack, written when training ends), best (the best "
        "evaluation during training, RUN/best), latest (the newest whole-state checkpoint: a stopped run too), "
        "eval:ENV_STEPS (the policy of that evaluation during training, kept by --keep-eval-policies) "
        "or a checkpoint's iteration; results other than final's go to RUN/eval/checkpoint_WHICH (default: "
        "final)",
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=DEFAULT_EPISODES,
        metavar="N",
        help=f"episodes to count (default: {DEFAULT_EPISODES})",
    )
    parser.add_argument(
        "--num-envs",
        type=int,
        default=DEFAULT_NUM_ENVS,
        metavar="M",
        help="batched environments, each at its own obstacle phase under --obstacle-phase random "
        f"(default: {DEFAULT_NUM_ENVS})",
    )
    parser.add_argument(
        "--seed", type=int, default=0, metavar="S", help="reset and sampling seed (default: 0)"
    )
    parser.add_argument(
        "--stochastic", action="store_true", help="sample the policy instead of tanh of its mean"
    )
    parser.add_argument(
        "--obstacle-phase",
        choices=(*OBSTACLE_PHASES, "trained"),
        default=DEFAULT_OBSTACLE_PHASE,
        help="where each env's obstacle starts: random (the default: each env at its own phase of the "
        "path, so the episodes sample the obstacle's motion instead of repeating one phase), start (the "
        "paper's start; with the deterministic policy every env then runs the same episodes), or trained "
        "(as the run's config says)",
    )
    parser.add_argument(
        "--compare",
        nargs="+",
        type=Path,
        default=[],
        metavar="RUN",
        help="evaluate these runs too, on the same seeds, and print one table",
    )
    video = parser.add_argument_group("rendering")
    video.add_argument(
        "--video",
        type=Path,
        default=None,
        metavar="PATH",
        help="write the first episodes to PATH.mp4 or .gif",
    )
    video.add_argument(
        "--video-episodes",
        type=int,
        default=1,
        metavar="K",
        help="first episodes to render (video, still; default: 1)",
    )
    video.add_argument(
        "--frame-stride",
        type=int,
        default=None,
        metavar="K",
        help="render every k-th step (written at fps/k; default: the smallest k within --max-frames)",
    )
    video.add_argument(
        "--max-frames",
        type=int,
        default=400,
        metavar="N",
        help="frame budget for the automatic stride (default: 400)",
    )
    video.add_argument(
        "--video-size", type=int, nargs=2, default=(480, 360), metavar=("W", "H"), help="(default: 480 360)"
    )
    video.add_argument(
        "--fps", type=float, default=None, metavar="F", help="frames/s at stride 1 (default: 1/control_dt)"
    )
    video.add_argument(
        "--still",
        type=Path,
        default=None,
        metavar="PATH",
        help="write the closest-approach frame to PATH.png",
    )
    parser.add_argument("--quiet", action="store_true", help="print only the summary or table")
    return parser


def fail(message: str) -> NoReturn:
    print(f"eval.py: error: {one_line(message)}", file=sys.stderr)
    raise SystemExit(2)


def _check_args(args: argparse.Namespace) -> list[Path]:
    runs = ([args.run_dir] if args.run_dir is not None else []) + list(args.compare)
    if not runs:
        fail("give a run directory (or --compare RUN_A RUN_B ...)")
    for name in ("episodes", "num_envs", "video_episodes", "max_frames"):
        if getattr(args, name) < 1:
            fail(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    if args.frame_stride is not None and args.frame_stride < 1:
        fail(f"--frame-stride: must be >= 1, got {args.frame_stride}")
    if args.fps is not None and not (math.isfinite(args.fps) and args.fps > 0):
        fail(f"--fps: must be a positive number, got {args.fps}")
    if min(args.video_size) < 1:
        fail(f"--video-size: must be positive, got {args.video_size}")
    if args.seed < 0:
        fail(f"--seed: must be >= 0, got {args.seed}")
    rendering = args.video is not None or args.still is not None
    if rendering and len(runs) > 1:
        fail("--video and --still render one run: drop --compare")
    if rendering and args.video_episodes > args.episodes:
        fail(f"--video-episodes ({args.video_episodes}) must not exceed --episodes ({args.episodes})")
    if args.video is not None and args.video.suffix.lower() not in (".mp4", ".gif"):
        fail(f"--video {args.video}: use a .mp4 or .gif path")
    if args.still is not None and args.still.suffix.lower() != ".png":
        fail(f"--still {args.still}: use a .png path")
    return runs


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    run_dirs = _check_args(args)
    rendering = args.video is not None or args.still is not None
    if rendering:
        _pick_gl_backend()
    try:
        runs = [load_run(d, args.checkpoint) for d in run_dirs]  # all checked before anything runs
    except EvalError as exc:
        fail(str(exc))
    summaries = []
    for run in runs:
        t0 = time.perf_counter()
        summary, result = evaluate_run(
            run,
            args.episodes,
            args.num_envs,
            args.seed,
            args.stochastic,
            record_episodes=args.video_episodes if rendering else 0,
            obstacle_phase=None if args.obstacle_phase == "trained" else args.obstacle_phase,
        )
        try:
            out = write_outputs(run.path, summary, result.episodes, run.checkpoint)
        except OSError as exc:
            fail(f"{eval_dir(run.path, run.checkpoint)}: cannot write the results ({exc.strerror or exc})")
        summaries.append(summary)
        if len(runs) == 1:
            print(format_summary(summary))
        if not args.quiet:
            print(
                f"wrote {out / SUMMARY_FILE} and {EPISODES_FILE} "
                f"({result.env_steps:,} env steps in {time.perf_counter() - t0:.1f} s)"
            )
            _note_identical_envs(summary)
        if rendering:
            try:
                _render(args, run, summary, result)
            except (RuntimeError, OSError) as exc:  # RenderError, a codec or a write failing
                print(f"eval.py: error: rendering failed: {one_line(exc)}", file=sys.stderr)
                return 1
    if len(runs) > 1:
        print(format_table(summaries))
    return 0


def _pick_gl_backend() -> None:
    """Choose the GL backend now: its EGL probe runs a subprocess, which is safe only before JAX has
    started its threads, and a missing GL library is better reported before a long rollout."""
    from mjx_safe_sac.envs import render

    try:
        render.gl_backend()
    except render.RenderError as exc:
        fail(f"cannot render: {exc}")


def _note_identical_envs(summary: dict[str, Any]) -> None:
    if (
        summary["policy"] == "deterministic"
        and summary["obstacle_phase"] == "start"
        and summary["num_envs"] > 1
    ):
        print(
            "note: deterministic policy and obstacle phase 'start': every env runs the same episodes; "
            "--obstacle-phase random gives each env its own"
        )


def _render(args: argparse.Namespace, run: Run, summary: dict[str, Any], result: RolloutResult) -> None:
    env_cfg = dataclasses.replace(run.cfg.env, obstacle_phase=summary["obstacle_phase"])
    size = tuple(args.video_size)
    if args.video is not None:
        stride = args.frame_stride or auto_stride(result.recordings, args.max_frames)
        fps = (args.fps or 1.0 / env_cfg.control_dt) / stride
        n = render_video(env_cfg, result.recordings, args.video, stride, size, fps)
        print(
            f"wrote {args.video} ({n} frames, {len(result.recordings)} episodes, stride {stride}, {fps:g} fps)"
        )
    if args.still is not None:
        what = render_still(env_cfg, result.recordings, args.still, size)
        print(f"wrote {args.still} ({what})")
