"""The interpretable skill learning model of paper section 3.2, and the paper's four
baselines (section 4.2.1), one class per ``model.kind`` (:data:`MODEL_KINDS`).

fedskill: window (m x d) -> segment encoder -> r (h) -> prototype layer -> skill embedding e (h)
                                                            |
                               s_t (the window's last row) -+-> contextual policy -> action logits
convbc:   window (m x d) -> segment encoder -> r (h) -------+-> contextual policy -> action logits
bc:       s_t (the window's last row) ---------------------------> policy MLP -> action logits
gail:     bc's policy, and a discriminator MLP D(s, a) (acil: and a second one), trained
          adversarially on the policy's rollouts (fedskill.gail_acil)

They share their parts: the same encoder, the same 3-layer MLP of width
``model.hidden`` and activation ``model.activation`` (the paper's "same 3-layer MLP with the
same neuron size and activation function"), for the discriminators too. Only FedSkill has prototypes; a model kind
says so in ``has_prototypes``, and a run of a kind without them has no prototype step
(no alignment, no projection, nothing to explain).

The encoder is the paper's 2-D convolution with h kernels of size m x d. A kernel that
covers the whole window produces a single output, so the layer is exactly a linear map of
the flattened window followed by tanh; we write it that way (nn.Linear), which also gives
DP-SGD a layer with a simple per-unit gradient rule (``privacy.dp.grad_sample``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from fedskill.config import ModelConfig


@dataclass(frozen=True)
class ModelOutput:
    logits: torch.Tensor  # (..., n_actions)
    representation: torch.Tensor | None  # r, (..., h); None: the model has no encoder (bc)
    distance: torch.Tensor | None  # ||r - p_i||^2, (..., k); None: the model has no prototypes
    similarity: torch.Tensor | None  # the weights that combine prototypes into e, (..., k); None: likewise


class SegmentEncoder(nn.Module):
    """r_t = tanh(CAT_i(W_i * s_{t-m+1:t} + b_i)): h full-window kernels."""

    def __init__(self, window: int, state_dim: int, dim: int) -> None:
        super().__init__()
        self.kernels = nn.Linear(window * state_dim, dim)

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.kernels(windows.flatten(-2)))


class PrototypeLayer(nn.Module):
    """k learnable vectors P; sim = softmax(-||r - p_i||^2); e = sim^T P.

    Soft combination by default. With ``hard=True`` training uses straight-through
    Gumbel-Softmax over the same logits, and evaluation picks the most similar prototype.
    """

    def __init__(self, n_prototypes: int, dim: int, hard: bool = False, tau: float = 1.0) -> None:
        super().__init__()
        # Representations live in (-1, 1)^h (tanh), so prototypes start there too.
        self.prototypes = nn.Parameter(torch.empty(n_prototypes, dim).uniform_(-1.0, 1.0))
        self.hard = hard
        self.tau = tau

    def distances(self, representation: torch.Tensor) -> torch.Tensor:
        diff = representation.unsqueeze(-2) - self.prototypes
        return (diff * diff).sum(-1)

    def forward(self, representation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        distance = self.distances(representation)
        if not self.hard:
            similarity = F.softmax(-distance, dim=-1)
        elif self.training:
            similarity = F.gumbel_softmax(-distance, tau=self.tau, hard=True, dim=-1)
        else:
            similarity = F.one_hot(distance.argmin(-1), distance.shape[-1]).to(distance.dtype)
        return similarity @ self.prototypes, distance, similarity


# The policy's nonlinearity (``model.activation``, ``dp.activation``); the paper leaves it open.
ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh}


def policy_mlp(inputs: int, hidden: int, n_actions: int, activation: str) -> nn.Sequential:
    """The policy network of every model kind: a 3-layer MLP, ``inputs`` -> actions' logits."""
    nonlinearity = ACTIVATIONS[activation]
    return nn.Sequential(
        nn.Linear(inputs, hidden),
        nonlinearity(),
        nn.Linear(hidden, hidden),
        nonlinearity(),
        nn.Linear(hidden, n_actions),
    )


class ContextualPolicy(nn.Module):
    """pi_theta(a | e_t, s_t): a 3-layer MLP on the concatenation of context and state."""

    def __init__(self, dim: int, state_dim: int, hidden: int, n_actions: int, activation: str) -> None:
        super().__init__()
        self.layers = policy_mlp(dim + state_dim, hidden, n_actions, activation)

    def forward(self, skill: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.layers(torch.cat([skill, state], dim=-1))


class ImitationModel(nn.Module):
    """What training, federation and evaluation use of a model kind: windows (..., m, d),
    the current state in the last row, to a ``ModelOutput``; and its prototypes, if any.

    Every parameter outside ``prototype_layer`` is shared (``fedskill.weights``)."""

    has_prototypes: ClassVar[bool]

    @property
    def prototypes(self) -> nn.Parameter | None:
        """The client-specific prototypes P (k, h); None for a kind without them."""
        return None

    def load_prototypes(self, prototypes: np.ndarray | None) -> None:
        """Set P to a client's prototypes (a kind without prototypes takes None)."""
        if prototypes is not None:
            raise ValueError(f"{type(self).__name__} has no prototypes to load")

    def trained_prototypes(self) -> np.ndarray | None:
        """A copy of P as trained, for the client's upload; None for a kind without them."""
        return None

    def parameter_groups(self, lr: float) -> list[dict]:
        """The optimizer's parameter groups: every parameter at ``lr`` (``federation.lr``)."""
        return [{"params": list(self.parameters()), "lr": lr}]

    def action_probabilities(self, windows: torch.Tensor, batch_size: int = 65536) -> torch.Tensor:
        was_training = self.training
        self.eval()
        with torch.no_grad():
            probs = torch.cat(
                [F.softmax(self(windows[i : i + batch_size]).logits, -1) for i in range(0, len(windows), batch_size)]
            )
        self.train(was_training)
        return probs


class FedSkillModel(ImitationModel):
    """FedSkill (paper section 3.2): the policy's context is the skill embedding e."""

    has_prototypes = True

    def __init__(self, config: ModelConfig, window: int, state_dim: int, n_actions: int) -> None:
        super().__init__()
        self.encoder = SegmentEncoder(window, state_dim, config.dim)
        self.prototype_layer = PrototypeLayer(config.prototypes, config.dim, config.hard_selection, config.gumbel_tau)
        self.policy = ContextualPolicy(config.dim, state_dim, config.hidden, n_actions, config.activation)

    @property
    def prototypes(self) -> nn.Parameter:
        return self.prototype_layer.prototypes

    def load_prototypes(self, prototypes: np.ndarray | None) -> None:
        if prototypes is None:
            raise ValueError("FedSkillModel needs a client's prototypes")
        with torch.no_grad():
            self.prototypes.copy_(torch.from_numpy(prototypes))

    def trained_prototypes(self) -> np.ndarray:
        return self.prototypes.detach().numpy().copy()

    def forward(self, windows: torch.Tensor) -> ModelOutput:
        """``windows``: (..., m, d) with the current state in the last row."""
        representation = self.encoder(windows)
        skill, distance, similarity = self.prototype_layer(representation)
        logits = self.policy(skill, windows[..., -1, :])
        return ModelOutput(logits, representation, distance, similarity)


class ConvBCModel(ImitationModel):
    """ConvBC (paper section 4.2.1): FedSkill without the prototype layer; the policy's
    context is the segment's own representation r."""

    has_prototypes = False

    def __init__(self, config: ModelConfig, window: int, state_dim: int, n_actions: int) -> None:
        super().__init__()
        self.encoder = SegmentEncoder(window, state_dim, config.dim)
        self.policy = ContextualPolicy(config.dim, state_dim, config.hidden, n_actions, config.activation)

    def forward(self, windows: torch.Tensor) -> ModelOutput:
        representation = self.encoder(windows)
        logits = self.policy(representation, windows[..., -1, :])
        return ModelOutput(logits, representation, None, None)


class BCModel(ImitationModel):
    """Behaviour cloning (paper section 4.2.1): the policy MLP on the current state alone."""

    has_prototypes = False

    def __init__(self, config: ModelConfig, window: int, state_dim: int, n_actions: int) -> None:
        super().__init__()
        self.policy = policy_mlp(state_dim, config.hidden, n_actions, config.activation)

    def forward(self, windows: torch.Tensor) -> ModelOutput:
        return ModelOutput(self.policy(windows[..., -1, :]), None, None, None)


def discriminator_mlp(state_dim: int, hidden: int, n_actions: int, activation: str) -> nn.Sequential:
    """D(s, a): the policy's 3-layer MLP on the state and the action's one-hot, to one logit."""
    return policy_mlp(state_dim + n_actions, hidden, 1, activation)


class GAILModel(ImitationModel):
    """GAIL (paper section 4.2.1; Ho and Ermon, 2016): BC's policy, and a discriminator
    telling the expert's (state, action) steps from the policy's own (``fedskill.gail_acil``
    trains both). Evaluation, like BC's, reads the policy alone."""

    has_prototypes = False

    def __init__(self, config: ModelConfig, window: int, state_dim: int, n_actions: int) -> None:
        super().__init__()
        self.policy = policy_mlp(state_dim, config.hidden, n_actions, config.activation)
        self.discriminator = discriminator_mlp(state_dim, config.hidden, n_actions, config.activation)
        self.n_actions = n_actions
        self.policy_lr = config.policy_lr

    def parameter_groups(self, lr: float) -> list[dict]:
        """The discriminators at ``lr``, the policy at its own ``model.policy_lr``."""
        policy = set(self.policy.parameters())
        return [
            {"params": list(self.policy.parameters()), "lr": self.policy_lr},
            {"params": [p for p in self.parameters() if p not in policy], "lr": lr},
        ]

    def forward(self, windows: torch.Tensor) -> ModelOutput:
        return ModelOutput(self.policy(windows[..., -1, :]), None, None, None)

    def discriminator_input(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """What a discriminator reads of steps (..., d) and their actions (...): (..., d + A)."""
        return torch.cat([states, F.one_hot(actions, self.n_actions).to(states.dtype)], dim=-1)

    def logit(self, discriminator: nn.Module, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """A discriminator's logit (N,) for steps (N, d) and their actions (N,)."""
        return discriminator(self.discriminator_input(states, actions)).squeeze(-1)

    def discriminators(self) -> nn.Module:
        """The networks that read the site's data, as one module whose output holds each
        one's logit (..., 1 for GAIL's D; 2 for ACIL's D and C): what DP-SGD trains."""
        return self.discriminator


class StackedLogits(nn.ModuleList):
    """Networks of one input, called together: their logits side by side (..., n)."""

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        return torch.cat([network(inputs) for network in self], dim=-1)


class ACILModel(GAILModel):
    """ACIL (paper section 4.2.1; Wang et al., 2020): GAIL, and a second, cooperative
    discriminator telling the policy's steps from those of negative trajectories."""

    def __init__(self, config: ModelConfig, window: int, state_dim: int, n_actions: int) -> None:
        super().__init__(config, window, state_dim, n_actions)
        self.cooperative_discriminator = discriminator_mlp(state_dim, config.hidden, n_actions, config.activation)

    def discriminators(self) -> nn.Module:
        # Made on each call, never an attribute: the networks' weights stay registered once,
        # under their own names, in the model's state (the shared vector W).
        return StackedLogits([self.discriminator, self.cooperative_discriminator])


# ``model.kind`` -> its class (fedskill.config.ModelKind names the same; a test keeps them equal).
MODEL_KINDS: dict[str, type[ImitationModel]] = {
    "fedskill": FedSkillModel,
    "bc": BCModel,
    "convbc": ConvBCModel,
    "gail": GAILModel,
    "acil": ACILModel,
}


def build_model(config: ModelConfig, window: int, state_dim: int, n_actions: int) -> ImitationModel:
    """The model of kind ``config.kind``, freshly initialised from torch's global generator."""
    return MODEL_KINDS[config.kind](config, window, state_dim, n_actions)
