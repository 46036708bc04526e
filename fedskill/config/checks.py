"""The rules that span several keys, checked once every key has passed its own.

Each refuses a configuration whose settings contradict one another or that would make a
claim the run does not keep: a setting the selected data source or algorithm does not
read, a model kind the source cannot serve, DP settings without DP, a DP run whose
figures (delta, the least certifiable epsilon) cannot hold. The DP figures come from
``fedskill.config.dp_plan``, as the trainer will compute them.
"""

from __future__ import annotations

from fedskill.config.dp_plan import public_units, run_delta, training_plan
from fedskill.config.errors import ConfigError, SettingsOrigin
from fedskill.config.schema import (
    MISSING_OFFER,
    MODEL_NEEDS,
    SOURCE_KEYS,
    Config,
    DataConfig,
    DPConfig,
    FederationConfig,
)
from fedskill.data.source import SOURCES
from fedskill.data.types import SourceUnavailable
from privacy.dp.calibration import SIGMA_MAX, default_delta, least_epsilon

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


def _check_data_source(data: DataConfig, origin: SettingsOrigin) -> None:
    """A setting of a source the run does not read is a mistake (``data.sepsis`` with the
    grid-world, ``data.exploration`` with sepsis): refused unless it keeps its default. The
    selected source must be readable here (its package installed)."""
    defaults = DataConfig()
    read = SOURCE_KEYS[data.source]
    for name, keys in SOURCE_KEYS.items():
        for key in (key for key in keys if key not in read):
            path = f"data.{key}"
            if path in origin.given or getattr(data, key) != getattr(defaults, key):
                raise ConfigError(
                    f"{origin}: {origin.name(path)} is read only with data.source {name}, and data.source is "
                    f"{data.source}; remove it or select that source"
                )
    try:
        SOURCES[data.source](**data.source_settings()).check_available()
    except SourceUnavailable as err:
        raise ConfigError(f"{origin}: data.source {data.source}: {err}") from None


def _check_model_kind(config: Config, origin: SettingsOrigin) -> None:
    """The source offers what the model kind needs."""
    kind, data = config.model.kind, config.data
    offers = SOURCES[data.source].offers
    for need in MODEL_NEEDS.get(kind, ()):
        if need not in offers:
            flag = origin.name("model.kind")
            why = MISSING_OFFER[need].format(kind=kind, flag=flag)
            raise ConfigError(f"{origin}: {flag} {kind} with data.source {data.source}: {why}")


def check_consistency(config: Config, origin: SettingsOrigin) -> None:
    """Every rule that spans several keys, in turn; the first one ``config`` breaks is the error."""
    _check_data_source(config.data, origin)
    _check_model_kind(config, origin)
    if config.secagg.enabled and config.federation.clients < 2:
        raise ConfigError(
            f"{origin}: federation.clients must be at least 2 with secure aggregation "
            "(a sum of one client is that client's upload); use secagg.enabled: false to run one client"
        )
    dp = config.dp
    if dp.epsilon is None:
        defaults = DPConfig()
        for key, what in GUARANTEE_SETTINGS.items():
            path = f"dp.{key}"
            if path in origin.given or getattr(dp, key) != getattr(defaults, key):
                raise ConfigError(
                    f"{origin}: {origin.name(path)} needs {origin.name('dp.epsilon')}: without DP there is no {what}"
                )
    if dp.epsilon is not None and config.model.hard_selection:
        raise ConfigError(
            f"{origin}: model.hard_selection cannot be used with dp.epsilon: its Gumbel noise is drawn "
            "for the whole batch at once, so one unit's gradient depends on the others and DP-SGD's "
            "per-unit sensitivity does not hold"
        )
    if dp.epsilon is not None and dp.privacy_unit == "segment" and dp.public_units is None:
        raise ConfigError(
            f"{origin}: dp.privacy_unit segment needs dp.public_units (the number of segments "
            "each site declares public); it cannot be derived from the configuration"
        )
    if dp.epsilon is not None and config.data.source == "files" and dp.public_units is None:
        raise ConfigError(
            f"{origin}: data.source files with dp.epsilon needs dp.public_units (the number of training "
            "trajectories each site declares public): the files' own counts are not public"
        )
    if dp.epsilon is not None and config.data.source == "files" and config.data.actions is None:
        raise ConfigError(
            f"{origin}: data.source files with dp.epsilon needs {origin.name('data.actions')} (the action labels "
            "in id order, agreed by the sites): labels read from the files would make the model's size, the "
            "uploads' length and data.json depend on a site's data"
        )
    alpha = "federation.dirichlet_alpha"
    if config.federation.partition != "dirichlet" and (
        alpha in origin.given or config.federation.dirichlet_alpha != FederationConfig().dirichlet_alpha
    ):
        raise ConfigError(
            f"{origin}: {origin.name(alpha)} is read only with federation.partition dirichlet, and "
            f"federation.partition is {config.federation.partition}; remove it or set federation.partition: dirichlet"
        )
    if config.federation.dropout_rate > 0 and not config.secagg.enabled:
        raise ConfigError(
            f"{origin}: federation.dropout_rate simulates secure-aggregation dropouts; it needs secagg.enabled"
        )
    _check_alignment(config.federation, origin)
    if config.model.prototypes < config.federation.clusters:
        raise ConfigError(
            f"{origin}: model.prototypes ({config.model.prototypes}) is below "
            f"federation.clusters ({config.federation.clusters})"
        )
    if config.federation.match == "one_to_one" and config.model.prototypes != config.federation.clusters:
        raise ConfigError(
            f"{origin}: federation.match one_to_one gives each of a client's {config.model.prototypes} prototypes "
            f"its own cluster, so federation.clusters must equal model.prototypes "
            f"(got {config.federation.clusters}); use federation.match: nearest for fewer clusters"
        )
    if dp.epsilon is not None:
        _check_dp_figures(config, dp.epsilon, origin)


def _check_alignment(federation: FederationConfig, origin: SettingsOrigin) -> None:
    if federation.alignment != "single":
        return
    max_iter = "federation.clustering_max_iter"
    if max_iter in origin.given or federation.clustering_max_iter != FederationConfig().clustering_max_iter:
        raise ConfigError(
            f"{origin}: {origin.name(max_iter)} is read only with federation.alignment loop, and "
            "federation.alignment is single (one clustering step per round); remove it or set "
            "federation.alignment: loop"
        )
    if federation.prototype_aggregation == "cluster" and federation.clustering == "gmm":
        raise ConfigError(
            f"{origin}: federation.alignment single runs one K-means step per round; federation.clustering gmm "
            "needs federation.alignment: loop (its warm start needs the previous round's variances and weights)"
        )


def _check_dp_figures(config: Config, epsilon: float, origin: SettingsOrigin) -> None:
    """What a DP run derives from its config, checked before it writes anything: a delta
    that means something for the site's public size, and a target epsilon the accountant
    can calibrate the noise for (``calibrate_noise_multiplier``; ``least_epsilon`` is one
    accountant call at SIGMA_MAX, tenths of a second, cached)."""
    dp = config.dp
    units = public_units(config)
    if dp.delta is not None and dp.delta >= 1 / units:
        raise ConfigError(
            f"{origin}: {origin.name('dp.delta')} {dp.delta:g} is not below 1/{units}, one over each site's "
            f"public size in privacy units ({origin.name('dp.public_units')}): publishing one of the {units} "
            f"units, chosen at random, outright is (0, 1/{units})-DP; leave it unset for the default "
            f"{default_delta(units):g}"
        )
    delta = run_delta(config)
    plan = training_plan(config)
    floor = least_epsilon(delta, plan.sample_rate, plan.total_steps, dp.accountant)
    if epsilon < floor:
        raise ConfigError(
            f"{origin}: {origin.name('dp.epsilon')} {epsilon:g} is below {floor:.3g}, the least the "
            f"{dp.accountant} accountant can certify for this run (DP-SGD steps: {plan.total_steps}, delta "
            f"{delta:g}) even with noise multiplier {SIGMA_MAX:g}; ask for at least {floor * 1.01:.3g}"
        )
