"""A new user's path: relative output paths, refused flag abbreviations, and the package installed from a
wheel (not editable) used from another directory through its console scripts.

Every other test writes under pytest's ``tmp_path``, which is absolute: a relative ``--out`` (the default
``runs/...``) crashed at the first checkpoint, because orbax refuses relative paths, and nothing caught it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

import mjx_safe_sac  # noqa: F401  (XLA flags before JAX starts)
from mjx_safe_sac import eval_cli, experiments, plots
from mjx_safe_sac.train_cli import build_parser
from mjx_safe_sac.train_cli import main as train_main
from mjx_safe_sac.training import checkpoint
from mjx_safe_sac.training.metrics import read_metrics

ROOT = Path(__file__).resolve().parent.parent
# 8 iterations of 64 env steps, 4 updates each after the 128-step warm-up; a checkpoint every iteration.
TINY = [
    "--num-envs", "4", "--steps-per-iteration", "16", "--updates-per-step", "0.25", "--buffer-size", "1024",
    "--warmup-steps", "128", "--batch-size", "16", "--hidden-sizes", "8", "--max-episode-steps", "40",
    "--checkpoint-every", "1", "--no-tensorboard", "--quiet",
]  # fmt: skip


def test_default_relative_out_checkpoints_and_resumes(tmp_path: Path, monkeypatch) -> None:
    """``train.py`` with the default ``--out`` (``runs/METHOD-seedS-TIME``, relative) from a scratch
    working directory: checkpoints every iteration, then ``--resume`` on the relative path extends it."""
    monkeypatch.chdir(tmp_path)
    assert train_main([*TINY, "--total-steps", "320"]) == 0  # 5 iterations
    (run,) = Path("runs").iterdir()
    assert not run.is_absolute()
    assert checkpoint.checkpoint_steps(run) == [3, 4, 5]  # the newest 3 of 5 (--keep-checkpoints 3)
    assert (run / checkpoint.PARAMS_FILE).is_file()

    assert train_main(["--resume", str(run), "--total-steps", "512", "--quiet", "--no-tensorboard"]) == 0
    assert checkpoint.checkpoint_steps(run) == [6, 7, 8]
    assert [int(r["iteration"]) for r in read_metrics(run)] == list(range(1, 9))


@pytest.mark.parametrize(
    ("parser", "argv", "typo"),
    [
        (build_parser, ["--control-d", "0.1"], "--control-d"),  # a prefix of --control-dt
        (build_parser, ["--lambda-learning", "0.1"], "--lambda-learning"),
        (eval_cli.build_parser, ["run", "--episode", "3"], "--episode"),  # a prefix of --episodes
        (experiments.build_parser, ["compare", "--seed", "1"], "--seed"),  # a prefix of --seeds
        (plots.build_parser, ["runs", "--wind", "3"], "--wind"),  # a prefix of --window
    ],
)
def test_abbreviated_flags_are_refused(parser, argv, typo, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        parser().parse_args(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and typo in err, err


# -- a wheel in a fresh virtual environment ----------------------------------------------------------------


def _copy_sources(dest: Path) -> Path:
    """The project's files without its run outputs and build leftovers (the build writes into its tree)."""
    ignore = shutil.ignore_patterns(".git", "runs", "build", "*.egg-info", "__pycache__", ".pytest_cache")
    return Path(shutil.copytree(ROOT, dest, symlinks=True, ignore=ignore))


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A wheel of the project installed (no deps) into a fresh venv; returns the venv's bin directory.

    The venv sees this environment's packages (jax, mujoco, ...) through a .pth file, which adds their
    directory to sys.path after the venv's own: its ``mjx_safe_sac`` is the wheel's, not this checkout's
    (a path added by a .pth file does not run that directory's own .pth files, such as an editable
    install's)."""
    base = tmp_path_factory.mktemp("wheel")
    src = _copy_sources(base / "src")
    dist = base / "dist"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist), str(src)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    (wheel,) = dist.glob("mjx_safe_sac-*.whl")

    env_dir = base / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import site; print(site.getsitepackages()[0])"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    parent_dirs = [p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir()]
    (Path(site) / "_parent_env.pth").write_text("\n".join(parent_dirs) + "\n")
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert install.returncode == 0, install.stderr
    return env_dir / "bin"


def test_wheel_ships_the_model_and_console_scripts(installed: Path, tmp_path: Path) -> None:
    where = subprocess.run(
        [str(installed / "python"), "-c",
         "import mjx_safe_sac, mjx_safe_sac.config as c; print(mjx_safe_sac.__file__); print(c.SCENE_XML)"],
        capture_output=True, text=True, cwd=tmp_path, check=True,
    ).stdout.split()  # fmt: skip
    venv_dir = installed.parent.resolve()
    assert Path(where[0]).resolve().is_relative_to(venv_dir), where  # the wheel's copy, not the checkout
    scene = Path(where[1])
    assert scene.is_relative_to(venv_dir) and not scene.is_symlink() and scene.is_file()
    for name in ("train", "eval", "experiments", "plots"):
        proc = subprocess.run(
            [str(installed / f"mjx-safe-sac-{name}"), "--help"], capture_output=True, text=True
        )
        assert proc.returncode == 0 and "usage:" in proc.stdout, proc.stderr


def test_wheel_trains_and_evaluates_from_another_directory(installed: Path, tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    train = subprocess.run(
        [str(installed / "mjx-safe-sac-train"), *TINY, "--total-steps", "256", "--out", "rel"],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr
    config = json.loads((tmp_path / "rel" / "config.json").read_text())
    assert config["env"]["model_path"] == "models/ur5/scene.xml"  # portable: relative to the package
    assert checkpoint.checkpoint_steps(tmp_path / "rel") == [2, 3, 4]

    evaluation = subprocess.run(
        [str(installed / "mjx-safe-sac-eval"), "rel", "--episodes", "4", "--quiet"],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600,
    )  # fmt: skip
    assert evaluation.returncode == 0, evaluation.stderr
    summary = json.loads((tmp_path / "rel" / "eval" / "summary.json").read_text())
    assert summary["episodes"] == 4
