"""``train.py --config FILE``: a run's own config.json reproduces it bit for bit; a partial JSON or YAML
file fills in today's defaults; flags win over the file; bad files are one-line errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from tiny_runs import tiny_flags

from mjx_safe_sac.cli_options import read_config_file
from mjx_safe_sac.config import Config, ConfigError
from mjx_safe_sac.train_cli import WALL_CLOCK_COLUMNS

ROOT = Path(__file__).resolve().parent.parent
SHORT = tiny_flags(
    1024, "--eval-every", "512", "--eval-batch", "4", "--seed", "3", "--no-tensorboard", "--quiet"
)


def train(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *args], capture_output=True, text=True, timeout=600
    )


def rows_without_clock(run: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in WALL_CLOCK_COLUMNS} for r in rows]


def test_a_runs_config_reproduces_it_bit_for_bit(tmp_path):
    first, again = tmp_path / "first", tmp_path / "again"
    result = train(*SHORT, "--out", str(first))
    assert result.returncode == 0, result.stderr
    result = train("--config", str(first / "config.json"), "--out", str(again), "--no-tensorboard", "--quiet")
    assert result.returncode == 0, result.stderr
    assert (again / "config.json").read_bytes() == (first / "config.json").read_bytes()
    assert (again / "params.msgpack").read_bytes() == (first / "params.msgpack").read_bytes()
    assert rows_without_clock(again) == rows_without_clock(first)
    assert (again / "episodes.csv").read_bytes() == (first / "episodes.csv").read_bytes()
    # A flag wins over the file: another seed is another run, the rest as the file says.
    result = train("--config", str(first / "config.json"), "--seed", "4", "--out", str(tmp_path / "seed4"),
                   "--no-tensorboard", "--quiet", "--total-steps", "128")  # fmt: skip
    assert result.returncode == 0, result.stderr
    written = json.loads((tmp_path / "seed4" / "config.json").read_text())
    assert written["train"]["seed"] == 4 and written["train"]["num_envs"] == 4
    assert written["sac"]["hidden_sizes"] == [16, 16]


def test_a_partial_file_takes_todays_defaults(tmp_path):
    yaml_file = tmp_path / "lm.yaml"
    yaml_file.write_text("sac:\n  method: lagrangian\n  hidden_sizes: [64, 64]\ntrain:\n  num_envs: 8\n")
    cfg = read_config_file(yaml_file)
    default = Config()
    assert (cfg.sac.method, cfg.sac.hidden_sizes, cfg.train.num_envs) == ("lagrangian", (64, 64), 8)
    # Not the values an old run's file without these fields ran with (config.LEGACY_VALUES): today's.
    assert cfg.sac.entropy_units == default.sac.entropy_units
    assert cfg.train.early_env_steps == default.train.early_env_steps
    assert cfg.env == default.env
    json_file = tmp_path / "lm.json"
    json_file.write_text(
        json.dumps({"sac": {"method": "lagrangian", "hidden_sizes": [64, 64]}, "train": {"num_envs": 8}})
    )
    assert read_config_file(json_file) == cfg


@pytest.mark.parametrize(
    "name, text, message",
    [
        ("bad.json", "{not json", "not valid JSON"),
        ("list.yaml", "- 1\n- 2\n", "expected a mapping of sections"),
        ("typo.json", '{"sac": {"learning_rat": 1}}', "learning_rat: unknown field"),
        ("section.json", '{"sacc": {}}', "sacc: unknown config section"),
        ("range.yaml", "train:\n  num_envs: 0\n", "num_envs"),
        ("config.toml", "", "expected a .json, .yaml, .yml file"),
    ],
)
def test_a_bad_file_is_a_one_line_error(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        read_config_file(path)
    result = train("--config", str(path), "--out", str(tmp_path / "never"))
    assert result.returncode == 2 and message in result.stderr and str(path) in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "never").exists()


def test_config_does_not_combine_with_protocol_or_resume(tmp_path):
    path = tmp_path / "c.json"
    path.write_text("{}")
    result = train("--config", str(path), "--protocol", "paper", "--out", str(tmp_path / "never"))
    assert result.returncode == 2 and "--protocol: cannot be combined with --config" in result.stderr
    result = train("--config", str(path), "--resume", str(tmp_path))
    assert result.returncode == 2 and "--config: cannot be combined with --resume" in result.stderr


def test_an_experiment_starts_from_the_file_too(tmp_path):
    from mjx_safe_sac import experiments

    path = tmp_path / "small.yaml"
    path.write_text("sac:\n  hidden_sizes: [32, 32]\n  method: lagrangian\ntrain:\n  num_envs: 8\n")
    args = experiments.build_parser().parse_args(
        ["compare", "--config", str(path), "--seeds", "2", "--num-envs", "16", "--out", str(tmp_path / "x")]
    )
    plan = experiments.plan_from_args(args)
    cfgs = {g.config.sac.method: g.config for g in plan.groups}
    assert set(cfgs) == {"scalarized", "lagrangian"}  # the experiment's own field wins over the file's
    for cfg in cfgs.values():
        assert cfg.sac.hidden_sizes == (32, 32)  # from the file
        assert cfg.train.num_envs == 16  # a flag wins over the file
    with pytest.raises(SystemExit):
        experiments.plan_from_args(
            experiments.build_parser().parse_args(["compare", "--config", str(path), "--protocol", "paper"])
        )
