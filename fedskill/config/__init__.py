"""Run configuration: typed sections, loaded from YAML and validated before anything runs.

A config file may set any subset of keys; everything else keeps the defaults of
``schema``, which are the grid-world values of the paper (Table 2) and mirror
``configs/gridworld.yaml``. Every user mistake (missing file, bad YAML, unknown key, wrong
type, out-of-range value, a setting the others make meaningless) raises ``ConfigError``
with one line that names the key and the file, or the flag on the command line. The CLI
creates no run directory before the whole configuration has passed.

The package, in the order a config is read:

- ``schema``: the sections and keys, their types, defaults and per-key rules;
- ``rules``: the rules a key's value must meet (``checked``, ``at_least``, ...);
- ``loading``: YAML and dicts in (each key checked as read), overrides, YAML out;
- ``checks``: the rules that span several keys, the DP run's figures among them;
- ``errors``: ``ConfigError``, and how an error names a key (file) or flag (command line).

Import from ``fedskill.config`` itself: every public name is here.
"""

from fedskill.config.checks import GUARANTEE_SETTINGS
from fedskill.config.errors import FLAG_NAMES, ConfigError
from fedskill.config.loading import config_from_dict, config_to_dict, load_config, override, save_config
from fedskill.config.rules import (
    MEANINGFUL_EPSILON,
    NON_NEGATIVE,
    OPEN_UNIT_INTERVAL,
    POSITIVE,
    PROBABILITY_BELOW_ONE,
    SEED,
    STRICT_MAJORITY,
    Rule,
    at_least,
    checked,
)
from fedskill.config.schema import (
    MISSING_OFFER,
    MODEL_NEEDS,
    SOURCE_KEYS,
    Activation,
    Config,
    DataConfig,
    DPConfig,
    FederationConfig,
    LossConfig,
    ModelConfig,
    ModelKind,
    SecAggConfig,
    SepsisDataConfig,
    SourceName,
    dp_loss_settings,
    dp_model_settings,
)

__all__ = [
    "FLAG_NAMES",
    "GUARANTEE_SETTINGS",
    "MEANINGFUL_EPSILON",
    "MISSING_OFFER",
    "MODEL_NEEDS",
    "NON_NEGATIVE",
    "OPEN_UNIT_INTERVAL",
    "POSITIVE",
    "PROBABILITY_BELOW_ONE",
    "SEED",
    "SOURCE_KEYS",
    "STRICT_MAJORITY",
    "Activation",
    "Config",
    "ConfigError",
    "DPConfig",
    "DataConfig",
    "FederationConfig",
    "LossConfig",
    "ModelConfig",
    "ModelKind",
    "Rule",
    "SecAggConfig",
    "SepsisDataConfig",
    "SourceName",
    "at_least",
    "checked",
    "config_from_dict",
    "config_to_dict",
    "dp_loss_settings",
    "dp_model_settings",
    "load_config",
    "override",
    "save_config",
]
