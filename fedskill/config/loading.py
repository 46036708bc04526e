"""Loading a configuration from YAML or a dict, overriding it, and saving it.

Every key is checked as it is read: an unknown key, a wrong type, a value its rules refuse
(``fedskill.config.rules``); then the whole configuration's consistency
(``fedskill.config.checks``). Whatever is wrong raises ``ConfigError`` with one line that
names the key and the file, or the flag on the command line.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from fedskill.config.checks import check_consistency
from fedskill.config.errors import ConfigError, SettingsOrigin
from fedskill.config.schema import Config


def _check_type(value: Any, expected: Any, where: str) -> Any:
    if get_origin(expected) in (Union, types.UnionType):  # ``X | None``: optional value
        if value is None:
            return None
        (expected,) = [t for t in get_args(expected) if t is not type(None)]
    if get_origin(expected) is Literal:
        choices = get_args(expected)
        # Equal is not enough: True == 1 and 64.0 == 64, and neither is the choice.
        if not any(value == choice and type(value) is type(choice) for choice in choices):
            raise ConfigError(f"{where} must be one of {', '.join(map(str, choices))}, got {value!r}")
        return value
    # bool is an int in Python; a YAML `true` for a count is a mistake, not a 1.
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, bool) != (expected is bool) or not isinstance(value, expected):
        raise ConfigError(f"{where} must be {expected.__name__}, got {value!r}")
    # No setting has a meaning at infinity, and NaN would pass every range check as False.
    if expected is float and not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    return value


def _build(cls: type, raw: dict[str, Any], prefix: str, origin: SettingsOrigin) -> Any:
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, value in raw.items():
        path = f"{prefix}{key}"
        if key not in fields:
            raise ConfigError(f"{origin}: unknown key '{path}'")
        expected = hints[key]
        if isinstance(expected, type) and dataclasses.is_dataclass(expected):
            if not isinstance(value, dict):
                raise ConfigError(f"{origin}: '{path}' must be a mapping, got {value!r}")
            values[key] = _build(expected, value, f"{path}.", origin)
            continue
        name = origin.name(path)
        values[key] = _check_type(value, expected, f"{origin}: {name}")
        if values[key] is None:
            continue
        for rule in fields[key].metadata.get("rules", ()):
            if not rule.holds(values[key]):
                why = f": {rule.why.format(name=name)}" if rule.why else ""
                raise ConfigError(f"{origin}: {name} must be {rule.text}, got {value!r}{why}")
    return cls(**values)


def config_from_dict(raw: dict[str, Any], source: str = "<config>") -> Config:
    """Validate ``raw`` as a config file's contents; ``source`` names the file in the errors."""
    return _config_from_dict(raw, SettingsOrigin(source))


def _config_from_dict(raw: dict[str, Any], origin: SettingsOrigin) -> Config:
    config = _build(Config, raw, "", origin)
    check_consistency(config, origin)
    return config


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, with YAML 1.2's floats: YAML 1.1 wants a dot in a float, so
    ``delta: 1e-5`` would be the string '1e-5' (and its error "must be float, got '1e-5'")."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+.0123456789"),
)


def load_config(path: str | Path | None) -> Config:
    """Load and validate a YAML config; ``None`` gives the built-in defaults."""
    if path is None:
        return Config()
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        raw = yaml.load(path.read_text(), Loader=_Loader)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: malformed YAML{where}") from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections")
    return config_from_dict(raw, str(path))


def override(config: Config, changes: dict[str, Any]) -> Config:
    """Apply dotted-key overrides (``{"federation.rounds": 5}``) through the file's validation.

    They are the command line's: the errors name them as flags, and a key given (not None)
    counts as set even where its value is the default (``--max-grad-norm 1`` needs
    ``--epsilon`` as much as ``--max-grad-norm 2`` does).
    """
    raw = config_to_dict(config)
    for dotted, value in changes.items():
        if value is None:
            continue
        *sections, key = dotted.split(".")
        node = raw
        for section in sections:
            node = node[section]
        node[key] = value
    given = frozenset(dotted for dotted, value in changes.items() if value is not None)
    return _config_from_dict(raw, SettingsOrigin("command line", frozenset(changes), given))


def config_to_dict(config: Config) -> dict[str, Any]:
    return dataclasses.asdict(config)


def save_config(config: Config, path: Path) -> None:
    path.write_text(yaml.safe_dump(config_to_dict(config), sort_keys=False))
