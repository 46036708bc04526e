"""Run configuration: typed sections, loaded from YAML and validated before anything runs.

A config file may set any subset of keys; everything else keeps the defaults below, which
are the grid-world values of the paper (Table 2) and mirror ``configs/gridworld.yaml``.
Every user mistake (missing file, bad YAML, unknown key, wrong type, out-of-range value, a
setting the others make meaningless) raises ``ConfigError`` with one line that names the
key and the file, or the flag on the command line. The CLI creates no run directory
before the whole configuration has passed.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from fedskill.data.sepsis import DEFAULT_MAX_STEPS as SEPSIS_MAX_STEPS
from fedskill.data.sepsis import DEFAULT_N_TRAJECTORIES as SEPSIS_N_TRAJECTORIES
from fedskill.data.sepsis import SepsisActions
from fedskill.data.source import SOURCES
from fedskill.data.types import SourceOffer, SourceUnavailable
from privacy.clustering import MatchRule
from privacy.dp.calibration import MAX_EPSILON, SIGMA_MAX, default_delta, least_epsilon
from privacy.secagg import SecAggParams


class ConfigError(ValueError):
    """A configuration problem the user can fix; the CLI prints it and exits with code 2."""


# --- constraints, declared on the fields they constrain ----------------------------------


@dataclass(frozen=True)
class Rule:
    holds: Callable[[Any], bool]
    text: str  # what the value must be, as the error says it: "at least 1"
    why: str = ""  # appended to the error; "{name}" stands for the key or flag


def at_least(bound: int) -> Rule:
    return Rule(lambda v: v >= bound, f"at least {bound}")


POSITIVE = Rule(lambda v: v > 0, "positive")
NON_NEGATIVE = Rule(lambda v: v >= 0, "non-negative")
PROBABILITY_BELOW_ONE = Rule(lambda v: 0.0 <= v < 1.0, "in [0, 1)")
OPEN_UNIT_INTERVAL = Rule(lambda v: 0.0 < v < 1.0, "in (0, 1)")
STRICT_MAJORITY = Rule(lambda v: 0.5 < v <= 1.0, "in (0.5, 1] (a strict majority)")
SEED = Rule(lambda v: 0 <= v < 2**64, "in [0, 2^64)")  # what numpy and torch.manual_seed both take

# Why: privacy.dp.calibration.MAX_EPSILON.
MEANINGFUL_EPSILON = Rule(
    lambda v: v <= MAX_EPSILON,
    f"at most {MAX_EPSILON:g}",
    f"above {MAX_EPSILON:g} there is no meaningful privacy (e^{MAX_EPSILON:g} = {math.exp(MAX_EPSILON):.1e}); "
    "train without {name} instead",
)


def _distinct_strings(values: list) -> bool:
    return bool(values) and all(isinstance(v, str) and v for v in values) and len(set(values)) == len(values)


def _scaling_constants(scaling: dict) -> bool:
    """{name: [mean, std]}: finite numbers, std positive (a bool is no number here either)."""

    def number(x: Any) -> bool:
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    return all(
        isinstance(name, str) and isinstance(pair, list) and len(pair) == 2 and all(map(number, pair)) and pair[1] > 0
        for name, pair in scaling.items()
    )


def checked(default: Any, *rules: Rule) -> Any:
    """A field whose value, when set in a config, must satisfy ``rules`` (None always may,
    for the optional fields); the first one it breaks is the error."""
    return field(default=default, metadata={"rules": rules})


# The names of fedskill.model.ACTIVATIONS (that module imports this one, not the reverse;
# a test keeps the two equal). Choice fields are Literal types: the loader checks them.
Activation = Literal["relu", "tanh"]


# The names of fedskill.model.MODEL_KINDS (a test keeps the two equal): FedSkill, and the
# paper's baselines behaviour cloning, ConvBC, GAIL and ACIL (docs/fedskill.md, "Model kinds").
ModelKind = Literal["fedskill", "bc", "convbc", "gail", "acil"]

# What a model kind needs from data.source beyond trajectories (``DataSource.offers``): the
# adversarial baselines play their policy in the source's world, and ACIL learns from its
# negative trajectories too (fedskill.adversarial).
MODEL_NEEDS: dict[ModelKind, tuple[SourceOffer, ...]] = {"gail": ("dynamics",), "acil": ("dynamics", "negatives")}
# Why, and what to use instead, as the error says it: "{kind}" stands for the model kind,
# "{flag}" for how the user set it (--model or 'model.kind').
MISSING_OFFER: dict[SourceOffer, str] = {
    "dynamics": (
        "{kind} plays its policy in the source's dynamics, and this source has none (recorded trajectories "
        "only); use {flag} bc or convbc with these data, or a simulated source (gridworld, sepsis)"
    ),
    "negatives": (
        "{kind} also learns from negative trajectories (stays that ended in death), and this source has none, "
        "as in the paper; use {flag} gail with it"
    ),
}


# The names of fedskill.data.source.SOURCES (a test keeps the two equal).
SourceName = Literal["gridworld", "sepsis", "files"]


@dataclass(frozen=True)
class SepsisDataConfig:
    """``data.sepsis``: the fields of ``fedskill.data.sepsis.SepsisSource``."""

    n_trajectories: int = checked(SEPSIS_N_TRAJECTORIES, at_least(10))
    actions: SepsisActions = "iv"  # iv: the 5 IV-fluid levels | joint: 25 fluid x vasopressor levels
    max_steps: int = checked(SEPSIS_MAX_STEPS, at_least(1))  # actions recorded per stay


@dataclass(frozen=True)
class DataConfig:
    source: SourceName = "gridworld"
    sepsis: SepsisDataConfig = field(default_factory=SepsisDataConfig)  # read with source: sepsis
    n_trajectories: int = checked(14195, at_least(10))  # the grid-world's (SOURCE_KEYS)
    seed: int = checked(0, SEED)
    exploration: float = checked(0.05, PROBABILITY_BELOW_ONE)  # the grid-world expert's chance of a random action
    segment_length: int = checked(8, at_least(1))  # m

    # --- data.source files: each site's own files (fedskill/data/files.py, docs/data_files.md) ---
    # Plain list and dict types: the loader checks their type, the rules their contents.
    paths: list | None = checked(  # one file per site, or one for all
        None, Rule(_distinct_strings, "a non-empty list of distinct file paths")
    )
    features: list | None = checked(  # None: every numeric column but the reserved ones
        None, Rule(_distinct_strings, "a non-empty list of distinct column names")
    )
    # {feature: [mean, std]}: used as (x - mean) / std. None: no scaling. Never computed from
    # the data: a site's statistics would leave it, and DP-SGD does not cover them.
    scaling: dict | None = checked(
        None, Rule(_scaling_constants, "a mapping of feature names to [mean, std] with std positive")
    )
    actions: list | None = checked(  # the action labels in id order (None: the files' labels, sorted)
        None, Rule(_distinct_strings, "a non-empty list of distinct action labels")
    )
    # --- end of data.source files ---

    def source_settings(self) -> dict[str, Any]:
        """The selected source's settings: the keyword arguments of ``SOURCES[self.source]``."""
        settings: dict[str, Any] = {}
        for key in SOURCE_KEYS[self.source]:
            value = getattr(self, key)
            if dataclasses.is_dataclass(value) and not isinstance(value, type):  # a section: its fields
                settings.update(dataclasses.asdict(value))
            else:
                settings[key] = value
        return settings

    @property
    def planned_trajectories(self) -> int:
        """How many trajectories the configuration asks the selected source for."""
        return int(self.source_settings()["n_trajectories"])


# Each source's keys in ``data``: plain keys are settings, a section's fields are settings.
# The grid-world's and the files source's keys are data's own; the sepsis source has a section.
# The keys of a source that is not selected must keep their defaults (_check_data_source).
SOURCE_KEYS: dict[SourceName, tuple[str, ...]] = {
    "gridworld": ("n_trajectories", "exploration"),
    "sepsis": ("sepsis",),
    "files": ("paths", "features", "scaling", "actions"),
}


@dataclass(frozen=True)
class ModelConfig:
    kind: ModelKind = "fedskill"  # only fedskill has prototypes: the other kinds do not read the prototype keys
    prototypes: int = checked(20, at_least(1))  # k
    dim: int = checked(4, at_least(1))  # h, the number of encoder kernels
    hidden: int = checked(128, at_least(1))  # width of the policy MLP's two hidden layers
    activation: Activation = "relu"  # the policy MLP's nonlinearity
    hard_selection: bool = False  # Gumbel-Softmax hard skill selection instead of soft combination
    gumbel_tau: float = checked(1.0, POSITIVE)
    # --- read by gail and acil only (fedskill.adversarial) ---
    rollouts: int = checked(64, at_least(1))  # episodes the policy plays per local step
    discount: float = checked(0.9, PROBABILITY_BELOW_ONE)  # gamma of the policy gradient's reward-to-go
    policy_lr: float = checked(0.001, POSITIVE)  # Adam's step for the policy (the discriminators': federation.lr)


@dataclass(frozen=True)
class LossConfig:
    l1: float = checked(0.25, NON_NEGATIVE)  # clustering term L_c
    l2: float = checked(0.25, NON_NEGATIVE)  # evidence term L_e
    l3: float = checked(0.15, NON_NEGATIVE)  # diversity term L_d
    d_min: float = checked(1.0, NON_NEGATIVE)
    # How each term is reduced over its index set (steps, segments, prototypes, pairs):
    # "sum" is the paper's formulas verbatim; "mean" divides each term by its count.
    reduction: Literal["sum", "mean"] = "mean"


@dataclass(frozen=True)
class FederationConfig:
    clients: int = checked(3, at_least(1))
    rounds: int = checked(40, at_least(1))
    local_epochs: int = checked(3, at_least(1))
    batch_size: int = checked(256, at_least(1))  # segments per batch
    lr: float = checked(0.01, POSITIVE)
    algorithm: Literal["fedavg", "fedprox"] = "fedavg"
    mu: float = checked(0.01, NON_NEGATIVE)  # FedProx proximal weight
    prototype_aggregation: Literal["cluster", "average"] = (
        "cluster"  # cluster (FedSkill) | average (FedSkill_Avg/_Prox)
    )
    clustering: Literal["kmeans", "gmm"] = "kmeans"
    clusters: int = checked(20, at_least(1))  # K; the paper uses K = k
    # How a client matches its prototypes to the aligned clusters: one_to_one keeps them
    # distinct (docs/secure_clustering.md); nearest is the paper's rule.
    match: MatchRule = "one_to_one"
    clustering_max_iter: int = checked(100, at_least(1))  # read with alignment loop
    # Aggregation instances per round (docs/secure_clustering.md). loop: one for the weights,
    # then the clustering run to convergence (up to clustering_max_iter), one instance per
    # iteration. single: exactly one instance per round, holding the weights and one
    # warm-started clustering step against the previous round's centroids.
    alignment: Literal["loop", "single"] = "loop"
    # Simulation: each client vanishes in a round with this probability, at a random
    # secure-aggregation stage.
    dropout_rate: float = checked(0.0, PROBABILITY_BELOW_ONE)
    # Simulation: how a pool of trajectories (a source that assigns no sites) is dealt to the
    # clients. iid: at random, equal sizes; dirichlet: label skew, each mean-action bin dealt
    # in Dirichlet(dirichlet_alpha) shares (fedskill.data.splits.dirichlet_partition).
    partition: Literal["iid", "dirichlet"] = "iid"
    dirichlet_alpha: float = checked(0.4, POSITIVE)  # the paper's section 4.5 value; read with dirichlet


@dataclass(frozen=True)
class SecAggConfig:
    """Secure aggregation of every upload (docs/secagg.md); off = the plaintext reference."""

    enabled: bool = True
    threshold: float = checked(2 / 3, STRICT_MAJORITY)  # fraction of an instance's clients needed to unmask
    graph: Literal["complete", "sparse"] = "complete"  # sparse: SecAgg+
    degree: int | None = checked(None, at_least(2))  # sparse graph degree; None = about 3 log2 n
    clip: float = checked(1.0e6, POSITIVE)  # fixed-point range [-clip, clip] of every uploaded coordinate
    bits: Literal[32, 64] = 64  # ring modulus 2^bits

    def params(self) -> SecAggParams:
        """The protocol parameters these settings stand for (whether to use them is ``enabled``)."""
        return SecAggParams(
            threshold=self.threshold, graph=self.graph, degree=self.degree, clip=self.clip, bits=self.bits
        )


@dataclass(frozen=True)
class DPConfig:
    """DP-SGD per client (docs/dp.md); ``epsilon: None`` trains without privacy."""

    epsilon: float | None = checked(None, POSITIVE, MEANINGFUL_EPSILON)  # each client's target for the whole run
    delta: float | None = checked(None, OPEN_UNIT_INTERVAL)  # None: 1 / (10 public_units), one significant digit
    max_grad_norm: float = checked(1.0, POSITIVE)  # clipping norm C of one unit's gradient
    privacy_unit: Literal["trajectory", "segment"] = "trajectory"  # segment: a weaker guarantee
    # Each site's size in privacy units, declared public: it sets the FedAvg weight, the
    # Poisson rate, the steps per epoch and the default delta, so that none of them is
    # computed from a site's data. None: derived from the configuration alone (trajectory
    # units only; see fedskill.dp_client.public_units).
    public_units: int | None = checked(None, at_least(1))
    expected_batch_units: float = checked(256.0, at_least(1))  # Poisson sampling rate = this / public_units
    # Where DP-SGD wants other values than non-private training (measured sweep in
    # docs/dp.md); None keeps the non-private setting. Read through ``dp_model_settings``
    # and ``dp_loss_settings``, and ``lr`` by the DP trainer.
    lr: float | None = checked(
        0.03, POSITIVE
    )  # Adam's step (None: federation.lr); clipped, noised gradients want a larger one
    hidden: int | None = checked(
        64, at_least(1)
    )  # policy width (None: model.hidden); fewer weights take less total noise
    activation: Activation | None = "tanh"  # policy nonlinearity (None: model.activation); bounded, it suits clipping
    evidence_weight: float | None = checked(0.5, NON_NEGATIVE)  # l2 of the per-unit L_e (None: loss.l2)
    accountant: Literal["prv", "rdp"] = "prv"  # prv (tight, agrees with a PLD audit) | rdp (a looser bound)


@dataclass(frozen=True)
class Config:
    seed: int = checked(0, SEED)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    federation: FederationConfig = field(default_factory=FederationConfig)
    secagg: SecAggConfig = field(default_factory=SecAggConfig)
    dp: DPConfig = field(default_factory=DPConfig)


# The DP settings that make up the privacy guarantee, and what there is none of without DP:
# set without dp.epsilon, each is a claim the run will not make. (dp.lr, hidden, activation
# and evidence_weight only tune what a DP run trains; a file may keep them for its DP runs.)
GUARANTEE_SETTINGS = {
    "delta": "delta",
    "max_grad_norm": "gradient clipping",
    "privacy_unit": "privacy unit",
    "public_units": "public size",
    "expected_batch_units": "Poisson sampling",
    "accountant": "privacy accounting",
}


def dp_model_settings(config: Config) -> ModelConfig:
    """The model a run trains: ``model``, with ``dp.hidden`` and ``dp.activation`` as the
    policy's width and nonlinearity in a DP run (where set)."""
    dp = config.dp
    if dp.epsilon is None:
        return config.model
    return dataclasses.replace(
        config.model,
        hidden=config.model.hidden if dp.hidden is None else dp.hidden,
        activation=config.model.activation if dp.activation is None else dp.activation,
    )


def dp_loss_settings(config: Config) -> LossConfig:
    """The DP trainer's loss weights: ``loss``, with ``dp.evidence_weight`` as l2 when set."""
    if config.dp.evidence_weight is None:
        return config.loss
    return dataclasses.replace(config.loss, l2=config.dp.evidence_weight)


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


# The command line's flags that are not spelled after their key's last part.
FLAG_NAMES = {"model.kind": "--model"}


@dataclass(frozen=True)
class _Source:
    """Where settings come from, as the errors name it: a file's keys by their dotted path,
    the command line's by the flag (``override``'s keys, ``--max-grad-norm`` for
    ``dp.max_grad_norm``, the spelling of ``fedskill-secure train``'s options)."""

    label: str
    flags: frozenset[str] = frozenset()  # the dotted keys the command line has a flag for
    given: frozenset[str] = frozenset()  # those of them the user gave

    def __str__(self) -> str:
        return self.label

    def name(self, path: str) -> str:
        if path in self.flags:
            return FLAG_NAMES.get(path, "--" + path.rsplit(".", 1)[-1].replace("_", "-"))
        return f"'{path}'"


def _build(cls: type, raw: dict[str, Any], prefix: str, source: _Source) -> Any:
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, value in raw.items():
        path = f"{prefix}{key}"
        if key not in fields:
            raise ConfigError(f"{source}: unknown key '{path}'")
        expected = hints[key]
        if isinstance(expected, type) and dataclasses.is_dataclass(expected):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: '{path}' must be a mapping, got {value!r}")
            values[key] = _build(expected, value, f"{path}.", source)
            continue
        name = source.name(path)
        values[key] = _check_type(value, expected, f"{source}: {name}")
        if values[key] is None:
            continue
        for rule in fields[key].metadata.get("rules", ()):
            if not rule.holds(values[key]):
                why = f": {rule.why.format(name=name)}" if rule.why else ""
                raise ConfigError(f"{source}: {name} must be {rule.text}, got {value!r}{why}")
    return cls(**values)


def _check_data_source(data: DataConfig, source: _Source) -> None:
    """A setting of a source the run does not read is a mistake (``data.sepsis`` with the
    grid-world, ``data.exploration`` with sepsis): refused unless it keeps its default. The
    selected source must be readable here (its package installed)."""
    defaults = DataConfig()
    read = SOURCE_KEYS[data.source]
    for name, keys in SOURCE_KEYS.items():
        for key in (key for key in keys if key not in read):
            path = f"data.{key}"
            if path in source.given or getattr(data, key) != getattr(defaults, key):
                raise ConfigError(
                    f"{source}: {source.name(path)} is read only with data.source {name}, and data.source is "
                    f"{data.source}; remove it or select that source"
                )
    try:
        SOURCES[data.source](**data.source_settings()).check_available()
    except SourceUnavailable as err:
        raise ConfigError(f"{source}: data.source {data.source}: {err}") from None


def _check_model_kind(config: Config, source: _Source) -> None:
    """The source offers what the model kind needs."""
    kind, data = config.model.kind, config.data
    offers = SOURCES[data.source].offers
    for need in MODEL_NEEDS.get(kind, ()):
        if need not in offers:
            flag = source.name("model.kind")
            why = MISSING_OFFER[need].format(kind=kind, flag=flag)
            raise ConfigError(f"{source}: {flag} {kind} with data.source {data.source}: {why}")


def _check_consistency(config: Config, source: _Source) -> None:
    _check_data_source(config.data, source)
    _check_model_kind(config, source)
    if config.secagg.enabled and config.federation.clients < 2:
        raise ConfigError(
            f"{source}: federation.clients must be at least 2 with secure aggregation "
            "(a sum of one client is that client's upload); use secagg.enabled: false to run one client"
        )
    dp = config.dp
    if dp.epsilon is None:
        defaults = DPConfig()
        for key, what in GUARANTEE_SETTINGS.items():
            path = f"dp.{key}"
            if path in source.given or getattr(dp, key) != getattr(defaults, key):
                raise ConfigError(
                    f"{source}: {source.name(path)} needs {source.name('dp.epsilon')}: without DP there is no {what}"
                )
    if dp.epsilon is not None and config.model.hard_selection:
        raise ConfigError(
            f"{source}: model.hard_selection cannot be used with dp.epsilon: its Gumbel noise is drawn "
            "for the whole batch at once, so one unit's gradient depends on the others and DP-SGD's "
            "per-unit sensitivity does not hold"
        )
    if dp.epsilon is not None and dp.privacy_unit == "segment" and dp.public_units is None:
        raise ConfigError(
            f"{source}: dp.privacy_unit segment needs dp.public_units (the number of segments "
            "each site declares public); it cannot be derived from the configuration"
        )
    if dp.epsilon is not None and config.data.source == "files" and dp.public_units is None:
        raise ConfigError(
            f"{source}: data.source files with dp.epsilon needs dp.public_units (the number of training "
            "trajectories each site declares public): the files' own counts are not public"
        )
    alpha = "federation.dirichlet_alpha"
    if config.federation.partition != "dirichlet" and (
        alpha in source.given or config.federation.dirichlet_alpha != FederationConfig().dirichlet_alpha
    ):
        raise ConfigError(
            f"{source}: {source.name(alpha)} is read only with federation.partition dirichlet, and "
            f"federation.partition is {config.federation.partition}; remove it or set federation.partition: dirichlet"
        )
    if config.federation.dropout_rate > 0 and not config.secagg.enabled:
        raise ConfigError(
            f"{source}: federation.dropout_rate simulates secure-aggregation dropouts; it needs secagg.enabled"
        )
    _check_alignment(config.federation, source)
    if config.model.prototypes < config.federation.clusters:
        raise ConfigError(
            f"{source}: model.prototypes ({config.model.prototypes}) is below "
            f"federation.clusters ({config.federation.clusters})"
        )
    if config.federation.match == "one_to_one" and config.model.prototypes != config.federation.clusters:
        raise ConfigError(
            f"{source}: federation.match one_to_one gives each of a client's {config.model.prototypes} prototypes "
            f"its own cluster, so federation.clusters must equal model.prototypes "
            f"(got {config.federation.clusters}); use federation.match: nearest for fewer clusters"
        )
    if dp.epsilon is not None:
        _check_dp_figures(config, dp.epsilon, source)


def _check_alignment(federation: FederationConfig, source: _Source) -> None:
    if federation.alignment != "single":
        return
    max_iter = "federation.clustering_max_iter"
    if max_iter in source.given or federation.clustering_max_iter != FederationConfig().clustering_max_iter:
        raise ConfigError(
            f"{source}: {source.name(max_iter)} is read only with federation.alignment loop, and "
            "federation.alignment is single (one clustering step per round); remove it or set "
            "federation.alignment: loop"
        )
    if federation.prototype_aggregation == "cluster" and federation.clustering == "gmm":
        raise ConfigError(
            f"{source}: federation.alignment single runs one K-means step per round; federation.clustering gmm "
            "needs federation.alignment: loop (its warm start needs the previous round's variances and weights)"
        )


def _check_dp_figures(config: Config, epsilon: float, source: _Source) -> None:
    """What a DP run derives from its config, checked before it writes anything: a delta
    that means something for the site's public size, and a target epsilon the accountant
    can calibrate the noise for (``calibrate_noise_multiplier``; ``least_epsilon`` is one
    accountant call at SIGMA_MAX, tenths of a second, cached)."""
    # Imported here: fedskill.dp_client imports this module.
    from fedskill.dp_client import public_units, run_delta, training_plan

    dp = config.dp
    units = public_units(config)
    if dp.delta is not None and dp.delta >= 1 / units:
        raise ConfigError(
            f"{source}: {source.name('dp.delta')} {dp.delta:g} is not below 1/{units}, one over each site's "
            f"public size in privacy units ({source.name('dp.public_units')}): publishing one of the {units} "
            f"units, chosen at random, outright is (0, 1/{units})-DP; leave it unset for the default "
            f"{default_delta(units):g}"
        )
    delta = run_delta(config)
    plan = training_plan(config)
    floor = least_epsilon(delta, plan.sample_rate, plan.total_steps, dp.accountant)
    if epsilon < floor:
        raise ConfigError(
            f"{source}: {source.name('dp.epsilon')} {epsilon:g} is below {floor:.3g}, the least the "
            f"{dp.accountant} accountant can certify for this run (DP-SGD steps: {plan.total_steps}, delta "
            f"{delta:g}) even with noise multiplier {SIGMA_MAX:g}; ask for at least {floor * 1.01:.3g}"
        )


def config_from_dict(raw: dict[str, Any], source: str = "<config>") -> Config:
    return _config_from_dict(raw, _Source(source))


def _config_from_dict(raw: dict[str, Any], source: _Source) -> Config:
    config = _build(Config, raw, "", source)
    _check_consistency(config, source)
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
    return _config_from_dict(raw, _Source("command line", frozenset(changes), given))


def config_to_dict(config: Config) -> dict[str, Any]:
    return dataclasses.asdict(config)


def save_config(config: Config, path: Path) -> None:
    path.write_text(yaml.safe_dump(config_to_dict(config), sort_keys=False))
