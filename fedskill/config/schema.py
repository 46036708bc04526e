"""The configuration's schema: its sections and keys, their types, defaults and rules.

The defaults are the grid-world values of the paper (Table 2) and mirror
``configs/gridworld.yaml``. Each key's type is what the loader accepts (a ``Literal`` is
a choice), and its rules (``fedskill.config.rules``) what values it may take; the rules
that span several keys are ``fedskill.config.checks``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from fedskill.config.rules import (
    MEANINGFUL_EPSILON,
    NON_NEGATIVE,
    OPEN_UNIT_INTERVAL,
    POSITIVE,
    PROBABILITY_BELOW_ONE,
    SCALING_CONSTANTS,
    SEED,
    STRICT_MAJORITY,
    at_least,
    checked,
    distinct_strings,
)
from fedskill.data.sepsis import DEFAULT_MAX_STEPS as SEPSIS_MAX_STEPS
from fedskill.data.sepsis import DEFAULT_N_TRAJECTORIES as SEPSIS_N_TRAJECTORIES
from fedskill.data.sepsis import SepsisActions
from fedskill.data.types import SourceOffer
from privacy.clustering import MatchRule
from privacy.secagg import SecAggParams

# The names of fedskill.model.ACTIVATIONS (that module imports this one, not the reverse;
# a test keeps the two equal). Choice fields are Literal types: the loader checks them.
Activation = Literal["relu", "tanh"]


# The names of fedskill.model.MODEL_KINDS (a test keeps the two equal): FedSkill, and the
# paper's baselines behaviour cloning, ConvBC, GAIL and ACIL (docs/fedskill.md, "Model kinds").
ModelKind = Literal["fedskill", "bc", "convbc", "gail", "acil"]

# What a model kind needs from data.source beyond trajectories (``DataSource.offers``): the
# adversarial baselines play their policy in the source's world, and ACIL learns from its
# negative trajectories too (fedskill.gail_acil).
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
    paths: list | None = checked(None, distinct_strings("file paths"))  # one file per site, or one for all
    # None: every numeric column but the reserved ones
    features: list | None = checked(None, distinct_strings("column names"))
    # {feature: [mean, std]}: used as (x - mean) / std. None: no scaling. Never computed from
    # the data: a site's statistics would leave it, and DP-SGD does not cover them.
    scaling: dict | None = checked(None, SCALING_CONSTANTS)
    # The action labels in id order (None: the files' labels, sorted)
    actions: list | None = checked(None, distinct_strings("action labels"))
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
    # --- read by gail and acil only (fedskill.gail_acil) ---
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
    # units only; see fedskill.config.dp_plan.public_units).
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
