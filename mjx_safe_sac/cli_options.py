"""The config's fields as command-line options, shared by train.py, eval.py and experiments.py.

Every field of ``TrainConfig``, ``SACConfig`` and ``EnvConfig`` is a flag (``num_envs`` is ``--num-envs``)
whose help text is written beside the field in config.py (its ``metadata["help"]``); a flag not given
leaves the field at its base value, so a ConfigError names a field, which ``config_error_message`` maps
back to the flag the user typed. Errors are one line with exit code 2, and flags must be typed in full.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Collection
from pathlib import Path
from typing import Any, NoReturn

from mjx_safe_sac import protocols
from mjx_safe_sac.config import CONTROLS, Config, ConfigError, EnvConfig, SACConfig, TrainConfig

SECTIONS = (("train", TrainConfig), ("sac", SACConfig), ("env", EnvConfig))
# Fields whose None default is chosen from the others (see TrainConfig).
AUTO_FIELDS = ("steps_per_iteration", "updates_per_step", "target_entropy", "lambda_window")
# The flag type of fields whose default is None (automatic or unset); the others are floats.
OPTIONAL_TYPES = {"steps_per_iteration": int, "lambda_window": int}
# Fields whose default is None but whose value is several numbers: how many, and their names.
OPTIONAL_TUPLES = {"obstacle_speed_range": ("LO", "HI")}
# Fields that may be unset (None) although their default is a number: the flag takes "none" for that.
NONE_TEXT = "none"
UNSETTABLE = ("lambda_min",)
# Every field's help text, by name (each written beside its field in config.py).
HELP = {field.name: field.metadata["help"] for _, cls in SECTIONS for field in dataclasses.fields(cls)}


def float_or_none(text: str) -> float | str:
    """A number, or "none" (kept as that text until config_from_args sets the field to None)."""
    if text.strip().lower() == NONE_TEXT:
        return NONE_TEXT
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or {NONE_TEXT}, got {text!r}") from None


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def parse_bool(text: str) -> bool:
    value = text.strip().lower()
    if value in ("true", "1", "yes"):
        return True
    if value in ("false", "0", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


class OneLineParser(argparse.ArgumentParser):
    """argparse, but errors are a single line (no usage block) with exit code 2, and no abbreviated
    flags: a typo that is a prefix of a real flag (``--control-d`` for ``--control-dt``) is an error, not
    silently that flag."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_field(group: argparse._ArgumentGroup, field: dataclasses.Field, default: Any) -> None:
    shown = " ".join(str(v) for v in default) if isinstance(default, tuple) else default
    shown = "auto" if default is None and field.name in AUTO_FIELDS else shown
    shown = "unset" if default is None and field.name in OPTIONAL_TUPLES else shown
    kwargs: dict[str, Any] = {
        "dest": field.name,
        "default": None,
        "help": f"{field.metadata['help']} (default: {shown})",
    }
    if isinstance(default, tuple):
        kwargs["type"] = type(default[0])
        kwargs["nargs"] = "+" if field.name == "hidden_sizes" else len(default)
        kwargs["metavar"] = {"hidden_sizes": "N", "home_qpos": "Q", "torque_limit": "NM"}.get(
            field.name, ("X", "Y", "Z")
        )
    elif field.name in OPTIONAL_TUPLES:
        kwargs["type"] = float
        kwargs["metavar"] = OPTIONAL_TUPLES[field.name]
        kwargs["nargs"] = len(OPTIONAL_TUPLES[field.name])
    elif field.name == "control":
        kwargs["choices"] = CONTROLS
    elif field.name == "model_path":
        # A path the user types is relative to where they stand: store it absolute.
        kwargs["type"] = lambda text: str(Path(text).resolve())
    elif isinstance(default, bool):
        kwargs["type"] = parse_bool
        kwargs["metavar"] = "{true,false}"
        kwargs["nargs"], kwargs["const"] = "?", True  # the bare flag means true
    elif field.name in UNSETTABLE:
        kwargs["type"] = float_or_none
    else:
        kwargs["type"] = OPTIONAL_TYPES.get(field.name, float) if default is None else type(default)
    group.add_argument(flag(field.name), **kwargs)


def add_config_options(parser: argparse.ArgumentParser, skip: Collection[str] = (), note: str = "") -> None:
    """One option group per config section (titled "SECTION options" + ``note``), a flag per field but
    those in ``skip``."""
    for section, cls in SECTIONS:
        group = parser.add_argument_group(f"{section} options{note}")
        for field in dataclasses.fields(cls):
            if field.name in skip:
                continue
            default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
            add_field(group, field, default)


def add_protocol_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--protocol",
        choices=protocols.PROTOCOLS,
        default=None,
        help="a named set of settings under the flags given: default, or paper (the original code's: LM "
        "x10, entropy in joint units, its goal region and time limits, no warm-up, 3 x 128 Xavier networks, "
        "lambda on the env-step clock from -10 with no floor, no early phase; see README)",
    )


def config_from_args(args: argparse.Namespace, base: Config | None = None) -> Config:
    """Build and validate the config from ``base`` (default: the defaults, under ``--protocol`` if given)
    and the flags given, which win; a ConfigError names the field, which maps back to its flag. A field
    the parser has no flag for (experiments.py leaves out the ones it sets itself) keeps ``base``'s value."""
    if base is None and getattr(args, "protocol", None):
        method = getattr(args, "method", None) or SACConfig().method
        base = protocols.apply(Config(), args.protocol, method)
    parts = {}
    for section, cls in SECTIONS:
        values = dataclasses.asdict(getattr(base, section)) if base is not None else {}
        for field in dataclasses.fields(cls):
            value = getattr(args, field.name, None)
            if value == NONE_TEXT:
                values[field.name] = None
            elif value is not None:
                values[field.name] = tuple(value) if isinstance(value, list) else value
        parts[section] = cls(**values)
    return Config(**parts)


CONFIG_FILE_SUFFIXES = (".json", ".yaml", ".yml")


def read_config_file(path: Path) -> Config:
    """The config in a JSON or YAML file (``Config.to_dict``'s layout: sections env, sac, train, each
    optional; a run's own config.json is one). A field the file leaves out takes today's default. Any
    problem is a ConfigError naming the file."""
    if path.suffix.lower() not in CONFIG_FILE_SUFFIXES:
        raise ConfigError(f"{path}: expected a {', '.join(CONFIG_FILE_SUFFIXES)} file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        if path.suffix.lower() == ".json":
            values = json.loads(text)
        else:
            try:
                import yaml
            except ImportError:
                raise ConfigError(f"{path}: a YAML config needs PyYAML (pip install pyyaml)") from None
            values = yaml.safe_load(text)
    except ConfigError:
        raise
    except Exception as exc:  # json's and yaml's parse errors
        raise ConfigError(
            f"{path}: not valid {path.suffix[1:].upper()} ({str(exc).splitlines()[0]})"
        ) from None
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: expected a mapping of sections (env, sac, train)")
    try:
        return Config.from_dict(values, legacy=False)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except (TypeError, AttributeError) as exc:  # a section that is not a mapping, a misspelt key...
        raise ConfigError(f"{path}: malformed config ({exc})") from None


def config_file_base(args: argparse.Namespace) -> Config | None:
    """``--config``'s file as the base config (None without the flag); a ConfigError when it is unusable
    or given with ``--protocol`` (the file's values are the base, so the two cannot both be)."""
    if getattr(args, "config", None) is None:
        return None
    if getattr(args, "protocol", None) is not None:
        raise ConfigError("--protocol: cannot be combined with --config (the file's values are the base)")
    return read_config_file(args.config)


def config_error_message(exc: ConfigError) -> str:
    field, _, rest = str(exc).partition(": ")
    return f"{flag(field)}: {rest}" if field in HELP else str(exc)
