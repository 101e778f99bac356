"""The documentation's code examples work: every fenced ```bash and ```python block of README.md and
docs/*.md, so that an example that breaks fails CI.

Markers: comment lines at the top of a block, before its first command.

  # long-running[: why]   not executed (a full training run, a sweep, a server, an install); still checked
                          as below.
  # needs: NAME           needs an optional extra or a system library: gym, brax, bench, export, wandb (their imports) or
                          gl (an OpenGL backend for rendering, as tests/conftest.py decides). Where it is
                          missing, the block's run (and a python block's package imports) is skipped, with
                          the reason. A block may carry both markers.

Every block is checked, marked or not, without running anything long:
  - python: it parses (ast.parse), and every ``import mjx_safe_sac...`` / ``from mjx_safe_sac... import
    NAME`` in it resolves;
  - bash: it parses (``bash -n``), and each of the project's commands in it is accepted by that command's
    own parser: train.py (whose flags must also make a valid config), eval.py, ``python -m
    mjx_safe_sac.experiments`` (expanded into its runs, as ``--dry-run`` does), ``-m mjx_safe_sac.plots``,
    ``-m mjx_safe_sac.evaluation.competence`` and the five console scripts; ``python FILE.py`` and ``bash
    FILE`` must name a file of the checkout, ``python -m MODULE`` an importable module, and ``pip install
    ".[EXTRA]"`` extras that pyproject.toml defines.

Unmarked blocks are executed: a page's blocks in their order, in one temporary directory per page (so a
block can use the run directory an earlier block of its page wrote), each under BLOCK_TIMEOUT_S. They run
as written, except that this test puts its own ``python`` first on PATH, which adds tiny settings to the
project's long commands before running them with this interpreter (later flags win):
  - train.py:  TINY_TRAIN (4 envs, 2,000 env steps, no early phase, tiny networks and buffer, 200-step
    episodes), or RESUME_TINY with --resume;
  - eval.py:   TINY_EVAL (4 episodes on 2 envs), and TINY_VIDEO when it renders.
Everything else runs unchanged, so an experiment in an unmarked block must be a --dry-run. train.py,
eval.py and scripts/ are linked into the page's directory, so ``python train.py`` works there as in the
checkout.
Beside the blocks: README.md's shape (at most README_MAX_LINES lines, no dates or commit hashes, the two
set-up lines CI runs), fences tagged so that no command escapes these checks, and every relative link of
these pages resolving (files, and anchors into markdown headings).
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import importlib
import importlib.util
import io
import os
import re
import shlex
import subprocess
import sys
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from unittest import mock

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 250
SETUP_LINES = (
    'pip install -c constraints.txt -e . && python train.py     # install, then train scalarized SAC on the defaults',
    'pip install -c constraints.txt -e ".[test]" && python -m pytest -q -n 2 --dist loadfile tests   # the tests',
)  # fmt: skip
BLOCK_TIMEOUT_S = 150

TINY_TRAIN = [
    "--num-envs", "4", "--total-steps", "2000", "--warmup-steps", "256", "--early-env-steps", "0",
    "--batch-size", "32", "--buffer-size", "4096", "--max-episode-steps", "200", "--eval-batch", "4",
    "--hidden-sizes", "16", "16",
]  # fmt: skip
RESUME_TINY = ["--total-steps", "3072"]  # one more iteration of 1,024 env steps after TINY_TRAIN's two
TINY_EVAL = ["--episodes", "4", "--num-envs", "2"]
TINY_VIDEO = ["--video-episodes", "1", "--max-frames", "10", "--video-size", "160", "120"]

CODE_LANGUAGES = ("bash", "python")
# Fences that hold no command (output, trees, formulas, data); anything else must be bash or python.
TEXT_LANGUAGES = ("text", "json", "csv", "markdown")
LONG = "# long-running"
NEEDS = "# needs:"
NEEDS_MODULES = {
    "gym": "gymnasium",
    "brax": "brax",
    "bench": "stable_baselines3",
    "export": "onnx",
    "wandb": "wandb",
}  # and "gl"

# The project's command lines: how a block names them, and which CLI each is.
SCRIPTS = {"train.py": "train", "eval.py": "eval"}
MODULES = {
    "mjx_safe_sac.experiments": "experiments",
    "mjx_safe_sac.plots": "plots",
    "mjx_safe_sac.evaluation.competence": "competence",
}
CONSOLE_SCRIPTS = {
    "mjx-safe-sac-train": "train",
    "mjx-safe-sac-eval": "eval",
    "mjx-safe-sac-experiments": "experiments",
    "mjx-safe-sac-plots": "plots",
    "mjx-safe-sac-export": "export",
}


# -- the blocks ------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Block:
    page: Path
    line: int  # of the opening fence
    language: str
    text: str

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"

    def header(self) -> list[str]:
        """The block's leading comment lines (where its markers are)."""
        lines = []
        for line in self.text.splitlines():
            if not line.startswith("#"):
                break
            lines.append(line)
        return lines

    @property
    def long_running(self) -> bool:
        return any(line.startswith(LONG) for line in self.header())

    @property
    def needs(self) -> list[str]:
        names: list[str] = []
        for line in self.header():
            if line.startswith(NEEDS):
                names += line[len(NEEDS) :].replace(",", " ").split()
        return names


def fences(page: Path) -> Iterator[tuple[int, str, str]]:
    """(line of the opening fence, language tag, body) of every fenced block of a markdown page."""
    lines = page.read_text().splitlines()
    i = 0
    while i < len(lines):
        match = re.match(r"^(\s*)(```+)\s*(\S*)", lines[i])
        if not match:
            i += 1
            continue
        start, fence, language = i, match.group(2), match.group(3)
        body = []
        i += 1
        while i < len(lines) and not lines[i].strip().startswith(fence):
            body.append(lines[i][len(match.group(1)) :])
            i += 1
        yield start + 1, language, "\n".join(body) + "\n"
        i += 1


def collect() -> list[Block]:
    return [
        Block(page, line, language, body)
        for page in PAGES
        for line, language, body in fences(page)
        if language in CODE_LANGUAGES
    ]


BLOCKS = collect()


# -- checking a bash block's commands --------------------------------------------------------------------


class CommandError(Exception):
    pass


def shell_commands(text: str) -> Iterator[tuple[int, list[str]]]:
    """(line, argv) of each simple command: continuation lines joined; split at && || ; | & and
    parentheses; comments, variable assignments in front and redirections dropped."""
    joined: list[tuple[int, str]] = []
    pending, first = "", 0
    for number, line in enumerate(text.splitlines(), 1):
        if not pending:
            first = number
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        joined.append((first, pending + line))
        pending = ""
    for number, line in joined:
        lex = shlex.shlex(line, posix=True, punctuation_chars=True)
        lex.whitespace_split = True
        lex.commenters = "#"
        command: list[str] = []
        skip_next = False
        for token in [*lex, ";"]:
            if skip_next:
                skip_next = False
                continue
            if set(token) <= set("();<>|&"):
                if ">" in token or "<" in token:  # a redirection: its target is no command
                    if command and command[-1].isdigit():
                        command.pop()
                    skip_next = True
                    continue
                while command and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=.*", command[0]):
                    command.pop(0)
                if command:
                    yield number, command
                command = []
            else:
                command.append(token)


def _quiet_call(function: Callable[[], object]) -> object:
    """Call ``function`` with stdout and stderr captured; a SystemExit other than 0 is a CommandError with
    what it printed."""
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            return function()
    except SystemExit as exc:
        if exc.code in (0, None):  # --help
            return None
        raise CommandError((err.getvalue() or out.getvalue()).strip() or f"exit code {exc.code}") from None


class _Parsed(Exception):
    pass


def _parse_through_main(main: Callable[[list[str]], object], args: list[str]) -> argparse.Namespace | None:
    """What ``main``'s own parser makes of ``args``, stopping main right after it parses (for a CLI without
    a build_parser of its own)."""
    original = argparse.ArgumentParser.parse_args

    def parse_args(self, args=None, namespace=None):
        raise _Parsed(original(self, args, namespace))

    with mock.patch.object(argparse.ArgumentParser, "parse_args", parse_args):
        try:
            _quiet_call(lambda: main(args))
        except _Parsed as parsed:
            return parsed.args[0]
    return None


def check_cli(cli: str, args: list[str]) -> None:
    """Raise CommandError unless the project's CLI ``cli`` accepts ``args`` (nothing is run)."""
    if cli == "train":
        from mjx_safe_sac.cli_options import config_error_message, config_from_args
        from mjx_safe_sac.config import ConfigError
        from mjx_safe_sac.train_cli import build_parser

        ns = _quiet_call(lambda: build_parser().parse_args(args))
        if ns is not None and ns.resume is None:
            try:
                config_from_args(ns)
            except ConfigError as exc:
                raise CommandError(f"train.py: error: {config_error_message(exc)}") from None
    elif cli == "eval":
        from mjx_safe_sac import eval_cli

        ns = _quiet_call(lambda: eval_cli.build_parser().parse_args(args))
        if ns is not None:
            _quiet_call(lambda: eval_cli._check_args(ns))
    elif cli == "experiments":
        from mjx_safe_sac import experiments

        if args[:1] == ["--resume"]:
            if len(args) < 2 or set(args[2:]) - {"--quiet", "--tensorboard"}:
                raise CommandError("experiments --resume ROOT takes only --quiet and --tensorboard")
            return
        ns = _quiet_call(lambda: experiments.build_parser().parse_args(args))
        if ns is not None and not getattr(ns, "evaluate_only", False):
            ns.dry_run = True  # expand the plan; touch nothing
            _quiet_call(lambda: experiments.plan_from_args(ns))
    elif cli == "plots":
        from mjx_safe_sac import plots

        _quiet_call(lambda: plots.build_parser().parse_args(args))
    elif cli == "competence":
        from mjx_safe_sac.evaluation import competence

        _parse_through_main(competence.main, args)
    elif cli == "export":
        from mjx_safe_sac import export

        _quiet_call(lambda: export.build_parser().parse_args(args))
    else:
        raise AssertionError(cli)


def extras() -> set[str]:
    return set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"])


def check_command(argv: list[str]) -> None:
    """Raise CommandError if a command of a bash block names a flag, file, module or extra that is not
    there; commands that are not the project's pass."""
    while argv and argv[0] in ("nice", "time", "env", "exec"):
        argv = argv[3:] if argv[:2] == ["nice", "-n"] else argv[1:]
    if not argv:
        return
    program, rest = argv[0], argv[1:]
    if program in CONSOLE_SCRIPTS:
        check_cli(CONSOLE_SCRIPTS[program], rest)
    elif program in ("python", "python3"):
        if rest[:1] == ["-m"] and len(rest) > 1:
            module, args = rest[1], rest[2:]
            if module in MODULES:
                check_cli(MODULES[module], args)
            elif importlib.util.find_spec(module.split(".")[0]) is None:
                raise CommandError(f"python -m {module}: no such module")
            if module == "pip":
                check_command(["pip", *args])
        elif rest and not rest[0].startswith("-"):
            script = rest[0]
            if script in SCRIPTS:
                check_cli(SCRIPTS[script], rest[1:])
            elif not (ROOT / script).is_file():
                raise CommandError(f"python {script}: no such file in the checkout")
    elif program == "bash" and rest and not rest[0].startswith("-"):
        if not (ROOT / rest[0]).is_file():
            raise CommandError(f"bash {rest[0]}: no such file in the checkout")
    elif program in ("pip", "pip3") and "install" in rest:
        for arg in rest:
            match = re.fullmatch(r"[^\[\]]*\[([^\]]+)\]", arg)
            if match:
                unknown = set(match.group(1).split(",")) - extras()
                if unknown:
                    raise CommandError(
                        f"pip install {arg}: no extra {', '.join(sorted(unknown))} in pyproject.toml"
                    )


def check_python_imports(tree: ast.AST) -> None:
    """Every import of the package in the block resolves: the module, and each name taken from it."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "mjx_safe_sac":
                    importlib.import_module(alias.name)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] != "mjx_safe_sac":
                continue
            module = importlib.import_module(node.module)
            for alias in node.names:
                if not hasattr(module, alias.name):
                    try:
                        importlib.import_module(f"{node.module}.{alias.name}")
                    except ModuleNotFoundError:
                        raise ImportError(f"cannot import name {alias.name!r} from {node.module!r}") from None


# -- what a block needs ----------------------------------------------------------------------------------


def missing(block: Block) -> list[str]:
    """Why the block's needs are not met here (one reason per missing need); unknown names fail."""
    reasons = []
    for name in block.needs:
        if name == "gl":
            from conftest import gl_failure

            why = gl_failure()
            if why is not None:
                reasons.append(f"gl: no OpenGL backend for rendering ({why})")
        elif name in NEEDS_MODULES:
            if importlib.util.find_spec(NEEDS_MODULES[name]) is None:
                reasons.append(f'{name}: {NEEDS_MODULES[name]} is not installed (pip install -e ".[{name}]")')
        else:
            pytest.fail(f"{block.where}: unknown need {name!r} (known: gl, {', '.join(NEEDS_MODULES)})")
    return reasons


# -- the tests -------------------------------------------------------------------------------------------


def test_readme_is_a_short_guide() -> None:
    text = (ROOT / "README.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"
    for line in SETUP_LINES:  # CI runs the second; a newcomer types both
        assert line in lines, f"README.md lost its set-up line: {line}"
    dates = re.findall(r"20[0-9][0-9]-[0-9][0-9]-[0-9][0-9]", text)
    assert not dates, (
        f"README.md holds dates {dates}: measurements and their dates belong in RESULTS.md or docs/"
    )
    hashes = re.findall(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", text)
    assert not hashes, f"README.md names commits {hashes}: say what is true now (the history is git's)"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_fences_are_tagged(page: Path) -> None:
    """A fence is bash or python (checked here) or one of the text kinds: an untagged or ```sh block would
    escape the checks."""
    for line, language, _ in fences(page):
        assert language in CODE_LANGUAGES + TEXT_LANGUAGES, (
            f"{page.relative_to(ROOT)}:{line}: fence tagged {language!r}; use one of "
            f"{', '.join(CODE_LANGUAGES + TEXT_LANGUAGES)}"
        )


def github_anchor(heading: str) -> str:
    """GitHub's anchor for a markdown heading: lower case, punctuation but - and _ dropped, spaces to -."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(page: Path) -> set[str]:
    found: set[str] = set()
    in_fence = False
    for line in page.read_text().splitlines():
        if line.lstrip().startswith("```"):
            in_fence = not in_fence
        elif not in_fence and (match := re.match(r"^#{1,6}\s+(.*)", line)):
            anchor = github_anchor(match.group(1))
            n = 0
            while (anchor if n == 0 else f"{anchor}-{n}") in found:
                n += 1
            found.add(anchor if n == 0 else f"{anchor}-{n}")
    return found


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve(page: Path) -> None:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and file.suffix == ".md" and anchor not in anchors(file):
            broken.append(f"{target} (no such heading in {file.relative_to(ROOT)})")
    assert not broken, f"{page.relative_to(ROOT)}: broken links: {'; '.join(broken)}"


@pytest.mark.parametrize("block", BLOCKS, ids=lambda b: b.where)
def test_block_parses_and_names_what_exists(block: Block) -> None:
    """Marked or not: the block parses, and its commands' flags, files, modules and extras exist."""
    reasons = missing(block)
    if block.language == "python":
        tree = ast.parse(block.text, filename=block.where)
        if reasons:
            pytest.skip(f"{block.where}: its imports need {'; '.join(reasons)}")
        check_python_imports(tree)
        return
    syntax = subprocess.run(["bash", "-n"], input=block.text, capture_output=True, text=True)
    assert syntax.returncode == 0, f"{block.where}: bash cannot parse it: {syntax.stderr.strip()}"
    errors = []
    for line, argv in shell_commands(block.text):
        try:
            check_command(argv)
        except CommandError as exc:
            errors.append(f"line {block.line + line}: {shlex.join(argv)}\n    {exc}")
    assert not errors, f"{block.where}:\n" + "\n".join(errors)


SHIM = """#!{python}
# tests/test_docs.py's python: the project's long commands get tiny settings, then this interpreter runs.
import os, sys
args = sys.argv[1:]
script = os.path.basename(args[0]) if args else ""
if script == "train.py" or args[:2] == ["-m", "mjx_safe_sac.train_cli"]:
    args += {resume} if "--resume" in args else {train}
elif script == "eval.py":
    args += {evaluate} + ({video} if "--video" in args or "--still" in args else [])
os.execv({python!r}, [{python!r}, *args])
"""


@pytest.fixture(scope="module")
def workdirs(tmp_path_factory: pytest.TempPathFactory) -> dict[Path, tuple[Path, dict[str, str], list]]:
    """Per page: its temporary directory, the environment its blocks run in, and its failed blocks."""
    bin_dir = tmp_path_factory.mktemp("bin")
    shim = SHIM.format(
        python=sys.executable, train=TINY_TRAIN, resume=RESUME_TINY, evaluate=TINY_EVAL, video=TINY_VIDEO
    )
    for name in ("python", "python3"):
        (bin_dir / name).write_text(shim)
        (bin_dir / name).chmod(0o755)
    dirs = {}
    for page in PAGES:
        work = tmp_path_factory.mktemp(page.stem)
        for name in (*SCRIPTS, "scripts"):
            (work / name).symlink_to(ROOT / name)
        env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "MPLBACKEND": "Agg"}
        dirs[page] = (work, env, [])
    return dirs


RUN_BLOCKS = [b for b in BLOCKS if not b.long_running]


@pytest.mark.parametrize("block", RUN_BLOCKS, ids=lambda b: b.where)
def test_block_runs(block: Block, workdirs) -> None:
    """An unmarked block runs, with the tiny settings above, in its page's directory."""
    reasons = missing(block)
    if "gl" in block.needs:
        from conftest import require_gl

        require_gl()  # skips, or fails under MJX_SAFE_SAC_REQUIRE_GL=1, with conftest's reason
    if reasons:
        pytest.skip(f"{block.where} needs {'; '.join(reasons)}")
    work, env, failed = workdirs[block.page]
    if block.language == "python":
        path = work / f"block_{block.line}.py"
        path.write_text(block.text)
        command = [sys.executable, str(path)]
    else:
        command = ["bash", "-e", "-o", "pipefail", "-c", block.text]
    try:
        result = subprocess.run(
            command, cwd=work, env=env, capture_output=True, text=True, timeout=BLOCK_TIMEOUT_S
        )
    except subprocess.TimeoutExpired:
        failed.append(block.where)
        pytest.fail(f"{block.where}: still running after {BLOCK_TIMEOUT_S} s; mark it '{LONG}' or shrink it")
    if result.returncode != 0:
        earlier = f" (earlier blocks of this page failed: {', '.join(failed)})" if failed else ""
        failed.append(block.where)
        tail = "\n".join((result.stdout + result.stderr).splitlines()[-25:])
        pytest.fail(f"{block.where}: exit code {result.returncode}{earlier}\n{tail}")
